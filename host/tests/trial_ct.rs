//! The CT trials of issue 11 section 5 (thesis Table 7), reduced: 4 trials
//! per strategy on 2 mm beads, the whole workflow on the in-process
//! emulated arm (phantom, marker detection, touch or localizer
//! registration, plan, move, tip from the true geometry). The full
//! 24-trial numbers are in the report / README, not asserted here.

use std::process::Command;

use navi::workflow::ct_trial::{self, CtTrialConfig, CtTrialReport, Stage, Strategy};

const NAVI: &str = env!("CARGO_BIN_EXE_navi");

/// Multiple of the predicted RMS error a single trial's error may reach
/// (for a 3D Gaussian of that RMS, |e| > 3.5 RMS has probability < 1e-8),
/// plus what the arm adds on top of the registration (calibration
/// residual and encoder counts, measured about 0.25 mm; allowed 0.6 mm).
const TRE_MULTIPLE: f64 = 3.5;
const ARM_ALLOWANCE_MM: f64 = 0.6;

fn run(strategy: Strategy, trials: usize) -> CtTrialReport {
    let cfg = CtTrialConfig::thesis(strategy, 2.0, trials, 3);
    ct_trial::run(&cfg).unwrap_or_else(|e| panic!("{e}"))
}

fn check_report(r: &CtTrialReport) {
    let n = r.per_trial.len();
    assert_eq!(n, r.config.trials);
    assert_eq!(r.summary.trials, n);
    // Hits are computed from the errors, nothing else.
    let hits = r
        .per_trial
        .iter()
        .filter(|t| t.error_mm <= r.config.sphere_mm / 2.0)
        .count();
    assert_eq!(r.summary.hits, hits);
    for t in &r.per_trial {
        assert_eq!(t.hit, t.error_mm <= 1.0, "{t:?}");
        assert!(t.error_mm.is_finite() && t.error_mm > 0.0, "{t:?}");
        // The detector found the markers to a fraction of a voxel.
        assert!(t.ct_marker_error_mm < 0.2, "{t:?}");
        let bound = TRE_MULTIPLE * t.predicted_tre_mm + ARM_ALLOWANCE_MM;
        assert!(
            t.error_mm <= bound,
            "trial {}: error {:.3} mm beyond {TRE_MULTIPLE} x predicted {:.3} mm + {ARM_ALLOWANCE_MM}",
            t.trial,
            t.error_mm,
            t.predicted_tre_mm
        );
        assert!(t.arm_error_mm < ARM_ALLOWANCE_MM, "{t:?}");
        assert!(t.depth_mm > 10.0, "{t:?}");
    }
    let errors: Vec<f64> = r.per_trial.iter().map(|t| t.error_mm).collect();
    let mean = errors.iter().sum::<f64>() / n as f64;
    let max = errors.iter().copied().fold(0.0, f64::max);
    assert!((r.summary.error_mm.mean - mean).abs() < 1e-12);
    assert!((r.summary.error_mm.max - max).abs() < 1e-12);
    // The calibrated model is not the true arm (the residual is in play).
    assert!(
        r.calibration_residual_mm > 0.02 && r.calibration_residual_mm < 1.0,
        "{}",
        r.calibration_residual_mm
    );
    eprintln!(
        "strategy {}: {}/{} hits, error mean {:.3} rms {:.3} max {:.3} mm, predicted {:.3} mm vs radius {:.1} mm, {:.0} s emulated",
        r.config.strategy.number(),
        r.summary.hits,
        n,
        r.summary.error_mm.mean,
        r.summary.error_mm.rms,
        r.summary.error_mm.max,
        r.predicted_tre_mean_mm,
        r.sphere_radius_mm,
        r.emulated_s
    );
}

#[test]
fn strategy_one_hits_the_2mm_beads_and_strategy_two_misses_by_its_predicted_error() {
    let one = run(Strategy::TouchProbe, 4);
    check_report(&one);
    for t in &one.per_trial {
        // The tremor left a touching error, and it stayed small.
        let touch = t
            .touch_error_mm
            .expect("strategy I records its touching error");
        assert!(touch > 0.01 && touch < 1.0, "{t:?}");
        assert!(t.registration_error_mm < 0.8, "{t:?}");
    }
    // The thesis's strategy I result on 2 mm beads: every trial a hit.
    assert_eq!(one.summary.hits, 4, "{:?}", one.per_trial);

    let two = run(Strategy::Localizer, 4);
    check_report(&two);
    assert!(two.per_trial.iter().all(|t| t.touch_error_mm.is_none()));
    // Strategy II at 0.7 mm localizer noise: the predicted error at the
    // target exceeds the 2 mm bead's radius, so 100 % cannot be expected.
    assert!(
        two.predicted_tre_mean_mm > two.sphere_radius_mm,
        "{}",
        two.predicted_tre_mean_mm
    );
    assert!(two.predicted_hit_rate < 0.6, "{}", two.predicted_hit_rate);
    assert!(
        two.summary.error_mm.mean > one.summary.error_mm.mean,
        "strategy II {:?} vs I {:?}",
        two.summary.error_mm,
        one.summary.error_mm
    );
    assert!(two.predicted_tre_mean_mm > 2.0 * one.predicted_tre_mean_mm);
}

#[test]
fn a_bad_configuration_is_refused_before_anything_runs() {
    for cfg in [
        CtTrialConfig::thesis(Strategy::TouchProbe, 0.0, 4, 1),
        CtTrialConfig::thesis(Strategy::TouchProbe, f64::NAN, 4, 1),
        CtTrialConfig::thesis(Strategy::Localizer, 2.0, 0, 1),
        CtTrialConfig {
            localizer_std_mm: -1.0,
            ..CtTrialConfig::thesis(Strategy::Localizer, 2.0, 4, 1)
        },
        CtTrialConfig {
            tremor_rad: 1.0,
            ..CtTrialConfig::thesis(Strategy::TouchProbe, 2.0, 4, 1)
        },
    ] {
        let e = ct_trial::run(&cfg).unwrap_err();
        assert_eq!(e.stage, Stage::Config, "{e}");
        assert_eq!(e.trial, None);
    }
    let out = Command::new(NAVI)
        .args(["trial", "ct", "--strategy", "3", "--trials", "1"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("strategy"));
}

#[test]
fn the_cli_prints_the_table_7_line_as_json() {
    let out = Command::new(NAVI)
        .args([
            "trial",
            "ct",
            "--strategy",
            "2",
            "--sphere-mm",
            "4",
            "--trials",
            "1",
            "--seed",
            "5",
            "--json",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["strategy"], 2);
    assert_eq!(v["sphere_mm"], 4.0);
    assert_eq!(v["trials"], 1);
    let hits = v["hits"].as_u64().unwrap();
    let mean = v["error_mm"]["mean"].as_f64().unwrap();
    assert_eq!(hits == 1, mean <= 2.0, "{v}");
    for k in ["mean", "rms", "max"] {
        assert!(v["error_mm"][k].as_f64().unwrap() > 0.0, "{v}");
    }
    assert!(v["predicted_tre_mm"].as_f64().unwrap() > 0.0, "{v}");
}
