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
fn error_budget_has_every_source_and_a_wider_baseline_helps() {
    let rig = Rig::default();
    let mut all_rms = Vec::new();
    for baseline in [20.0, 40.0] {
        let cfg = TrialConfig::thesis(baseline, 4.0, 12, 1);
        let lines = trial::error_budget(&rig, &cfg, &[]).unwrap();
        let names: Vec<&str> = lines.iter().map(|l| l.source).collect();
        assert_eq!(
            names,
            [
                "localizer",
                "carm_calibration",
                "triangulation",
                "robot",
                "all"
            ]
        );
        for l in &lines {
            println!(
                "{baseline} {:>17} mean {:.3} rms {:.3} max {:.3} hits {}",
                l.source, l.error_mm.mean, l.error_mm.rms, l.error_mm.max, l.hits
            );
            assert!(l.error_mm.rms > 0.0, "{} contributes nothing", l.source);
        }
        let all = lines.last().unwrap().error_mm.rms;
        // Independent sources: the total is at least the largest one (minus sampling).
        let largest = lines[..4]
            .iter()
            .map(|l| l.error_mm.rms)
            .fold(0.0, f64::max);
        assert!(all > 0.8 * largest, "all {all} < largest {largest}");
        all_rms.push(all);
    }
    assert!(
        all_rms[1] < all_rms[0],
        "40 deg {} vs 20 deg {}",
        all_rms[1],
        all_rms[0]
    );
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

#[test]
fn end_effector_seen_in_the_same_views_cancels_the_carm_pose_error() {
    // With the spheres triangulated in the two views, an error of the
    // C-arm's pose moves target and spheres alike; tracked by the localizer
    // instead, it goes straight into the target (thesis 4.7's choice).
    let rig = Rig::default();
    let fluoro = TrialConfig::thesis(30.0, 4.0, 12, 4);
    let localizer = TrialConfig {
        ee_source: EeSource::Localizer,
        ..fluoro
    };
    let rms = |c: &TrialConfig| {
        TrialSummary::of(&trial::run_ideal_robot(&rig, c).unwrap(), 4.0)
            .error_mm
            .rms
    };
    let (f, l) = (rms(&fluoro), rms(&localizer));
    assert!(l > 3.0 * f, "fluoro {f} mm, localizer {l} mm");
}
