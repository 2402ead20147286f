//! The trial simulation without the arm: noise-free it is exact, the same
//! seed gives the same trials, and the error budget has one line per source.

use navi_fluoro::trial::{self, EeSource, Rig, Sources, TrialConfig, TrialSummary};

#[test]
fn noise_free_trials_hit_exactly() {
    let rig = Rig::default();
    for baseline in [20.0, 30.0, 40.0] {
        let cfg = TrialConfig {
            sources: Sources::NONE,
            ..TrialConfig::thesis(baseline, 4.0, 24, 7)
        };
        let e = trial::run_ideal_robot(&rig, &cfg).unwrap();
        let max = e.iter().fold(0.0f64, |m, v| m.max(*v));
        assert!(max < 1e-6, "baseline {baseline}: max error {max} mm");
    }
}

#[test]
fn same_seed_same_trials_other_seed_other_trials() {
    let rig = Rig::default();
    let cfg = TrialConfig::thesis(30.0, 4.0, 6, 11);
    let a = trial::run_ideal_robot(&rig, &cfg).unwrap();
    let b = trial::run_ideal_robot(&rig, &cfg).unwrap();
    assert_eq!(a, b);
    let c = trial::run_ideal_robot(&rig, &TrialConfig { seed: 12, ..cfg }).unwrap();
    assert_ne!(a, c);
}

#[test]
fn error_budget_prints() {
    let rig = Rig::default();
    for ee in [EeSource::Fluoro, EeSource::Localizer] {
        for baseline in [20.0, 30.0, 40.0] {
            let cfg = TrialConfig {
                ee_source: ee,
                ..TrialConfig::thesis(baseline, 4.0, 24, 1)
            };
            for line in trial::error_budget(&rig, &cfg, &[]).unwrap() {
                println!(
                    "{ee:?} {baseline} {:>18} mean {:.3} rms {:.3} max {:.3} hits {}",
                    line.source,
                    line.error_mm.mean,
                    line.error_mm.rms,
                    line.error_mm.max,
                    line.hits
                );
            }
        }
    }
    let s = TrialSummary::of(&[1.0, 3.0], 4.0);
    assert_eq!(s.hits, 1);
}

#[test]
fn averaging_marker_readings_shrinks_the_localizer_share() {
    let rig = Rig::default();
    let one = TrialConfig {
        sources: Sources {
            localizer: true,
            ..Sources::NONE
        },
        ..TrialConfig::thesis(30.0, 4.0, 24, 2)
    };
    let many = TrialConfig {
        marker_readings: 25,
        ..one
    };
    let rms = |c: &TrialConfig| {
        TrialSummary::of(&trial::run_ideal_robot(&rig, c).unwrap(), 4.0)
            .error_mm
            .rms
    };
    let (a, b) = (rms(&one), rms(&many));
    // sqrt(25) = 5 times less noise on the marker: about 5 times less error.
    assert!(b < a / 3.0, "1 reading {a} mm, 25 readings {b} mm");
    assert!(trial::check_config(&TrialConfig {
        marker_readings: 0,
        ..one
    })
    .is_err());
}
