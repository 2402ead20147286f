//! Calibration on generated thesis-like data: accuracy on held-out poses,
//! identifiability report, position-only data.

use navi::kinematics::calibration::{
    calibrate, position_errors_mm, CalibrationError, CalibrationOptions, ResidualStats,
};
use navi::kinematics::dataset::{generate, DatasetSpec};
use navi::kinematics::{ErrorParams, JointLimits, NaviModel};

fn held_out_errors(params: &ErrorParams, d: &navi::kinematics::dataset::Dataset) -> ResidualStats {
    let model = NaviModel::new(params);
    let e: Vec<f64> = d
        .held_out
        .iter()
        .zip(&d.held_out_true_mm)
        .map(|(m, t)| (model.tool_in_base(&m.q_rad).unwrap().translation_mm - t).norm())
        .collect();
    ResidualStats::of(&e)
}

#[test]
fn full_pose_calibration_meets_the_accuracy_target_on_held_out_poses() {
    for seed in [1u64, 2, 3] {
        let d = generate(
            &DatasetSpec {
                seed,
                ..Default::default()
            },
            &JointLimits::default(),
        );
        assert_eq!(d.measurements.len(), 180);
        assert_eq!(d.held_out.len(), 180);
        let report = calibrate(
            &d.measurements,
            &ErrorParams::NOMINAL,
            &CalibrationOptions::default(),
        )
        .unwrap();
        let before = held_out_errors(&ErrorParams::NOMINAL, &d);
        let after = held_out_errors(&report.params, &d);
        eprintln!(
            "seed {seed}: rank {} cond {:.3e} fixed {:?} iters {}",
            report.rank, report.condition, report.fixed, report.iterations
        );
        eprintln!(
            "  fit before {:?}\n  fit after {:?}",
            report.before, report.after
        );
        eprintln!("  held-out before {before:?}\n  held-out after {after:?}");
        assert!(
            before.mean_mm > 1.0,
            "the random robot should be visibly off: {before:?}"
        );
        assert!(after.mean_mm < 0.1, "held-out mean {after:?}");
        assert!(after.max_mm < 0.3, "held-out max {after:?}");
        assert!(report.after.mean_mm < report.before.mean_mm);
        assert_eq!(report.identified.len() + report.fixed.len(), 36);
        assert_eq!(report.rank, report.identified.len());
        assert!(report.condition.is_finite() && report.condition >= 1.0);
    }
}

#[test]
fn position_only_calibration_fixes_the_tool_roll_parameters() {
    let d = generate(
        &DatasetSpec {
            seed: 7,
            with_rotation: false,
            ..Default::default()
        },
        &JointLimits::default(),
    );
    assert!(d.measurements.iter().all(|m| m.rotation.is_none()));
    let report = calibrate(
        &d.measurements,
        &ErrorParams::NOMINAL,
        &CalibrationOptions::default(),
    )
    .unwrap();
    eprintln!(
        "position only: rank {} cond {:.3e} fixed {:?}",
        report.rank, report.condition, report.fixed
    );
    // dk35, dk36 do not move the tool tip: never identifiable from positions.
    assert!(
        report.fixed.contains(&35) && report.fixed.contains(&36),
        "{:?}",
        report.fixed
    );
    assert_eq!(report.params.0[34], 0.0);
    assert_eq!(report.params.0[35], 0.0);
    let after = held_out_errors(&report.params, &d);
    eprintln!("  held-out after {after:?}");
    assert!(after.mean_mm < 0.1 && after.max_mm < 0.3, "{after:?}");
}

#[test]
fn too_few_measurements_are_refused() {
    let d = generate(
        &DatasetSpec {
            seed: 3,
            poses: 2,
            ..Default::default()
        },
        &JointLimits::default(),
    );
    match calibrate(
        &d.measurements,
        &ErrorParams::NOMINAL,
        &CalibrationOptions::default(),
    ) {
        Err(CalibrationError::TooFewMeasurements { rows, needed }) => assert!(rows < needed),
        other => panic!("expected TooFewMeasurements, got {other:?}"),
    }
}

#[test]
fn calibrating_exact_data_recovers_the_positions() {
    let d = generate(
        &DatasetSpec {
            seed: 11,
            position_noise_mm: 0.0,
            rotation_noise_rad: 0.0,
            ..Default::default()
        },
        &JointLimits::default(),
    );
    let report = calibrate(
        &d.measurements,
        &ErrorParams::NOMINAL,
        &CalibrationOptions::default(),
    )
    .unwrap();
    let fit = position_errors_mm(&report.params, &d.measurements).unwrap();
    // The fixed (dependent) parameters are absorbed by the others only to
    // first order: the noise-free fit is exact to second order in dk.
    let max = fit.iter().copied().fold(0.0, f64::max);
    assert!(max < 1e-3, "max {max}");
    let mean = fit.iter().sum::<f64>() / fit.len() as f64;
    assert!(mean < 5e-4, "mean {mean}");
}

fn full_pose_dataset(seed: u64) -> navi::kinematics::dataset::Dataset {
    generate(
        &DatasetSpec {
            seed,
            ..Default::default()
        },
        &JointLimits::default(),
    )
}

#[test]
fn identical_poses_are_refused_as_rank_deficient() {
    // Issue 9 #7: 180 copies of one pose gave rank 6 of 36 and a "calibration".
    let d = full_pose_dataset(4);
    let same = vec![d.measurements[0]; 180];
    let e = calibrate(&same, &ErrorParams::NOMINAL, &CalibrationOptions::default()).unwrap_err();
    match e {
        CalibrationError::RankDeficient {
            rank,
            expected_rank,
            distinct_poses,
            needed_poses,
            ..
        } => {
            assert_eq!(rank, 6);
            assert!(expected_rank > 20, "{expected_rank}");
            assert_eq!(distinct_poses, 1);
            assert!(needed_poses >= expected_rank / 6 && needed_poses > 1);
            assert_eq!(e.unidentified().len(), expected_rank - rank);
        }
        other => panic!("{other:?}"),
    }
    let text = e.to_string();
    assert!(text.contains("rank 6 of 36"), "{text}");
    assert!(text.contains("1 distinct"), "{text}");
    assert!(text.contains("dk"), "{text}");
    // The well-spread data of the same kind reaches the expected rank.
    let CalibrationError::RankDeficient { expected_rank, .. } = e else {
        unreachable!()
    };
    let report = calibrate(
        &d.measurements,
        &ErrorParams::NOMINAL,
        &CalibrationOptions::default(),
    )
    .unwrap();
    assert_eq!(report.rank, expected_rank);
    // Opting in still identifies what the data allows.
    let opts = CalibrationOptions {
        allow_rank_deficient: true,
        ..Default::default()
    };
    assert_eq!(
        calibrate(&same, &ErrorParams::NOMINAL, &opts).unwrap().rank,
        6
    );
}

#[test]
fn a_few_distinct_poses_are_refused_position_only_too() {
    let d = generate(
        &DatasetSpec {
            seed: 8,
            with_rotation: false,
            ..Default::default()
        },
        &JointLimits::default(),
    );
    // Three poses repeated: enough rows, too few directions.
    let few: Vec<_> = d.measurements[..3]
        .iter()
        .cycle()
        .take(180)
        .copied()
        .collect();
    let e = calibrate(&few, &ErrorParams::NOMINAL, &CalibrationOptions::default()).unwrap_err();
    assert!(
        matches!(
            e,
            CalibrationError::RankDeficient {
                distinct_poses: 3,
                ..
            }
        ),
        "{e:?}"
    );
}

#[test]
fn positions_in_metres_are_refused() {
    let d = full_pose_dataset(5);
    let metres: Vec<_> = d
        .measurements
        .iter()
        .map(|m| navi::kinematics::calibration::Measurement {
            position_mm: m.position_mm / 1000.0,
            ..*m
        })
        .collect();
    let e = calibrate(
        &metres,
        &ErrorParams::NOMINAL,
        &CalibrationOptions::default(),
    )
    .unwrap_err();
    assert!(
        matches!(e, CalibrationError::PositionsLookLikeMetres { max_mm, .. } if max_mm < 5.0),
        "{e:?}"
    );
    assert!(
        e.to_string()
            .contains("positions look like metres; give millimetres"),
        "{e}"
    );
}

#[test]
fn a_non_orthonormal_rotation_is_refused_naming_the_measurement() {
    let d = full_pose_dataset(6);
    let mut m = d.measurements.clone();
    m[41].rotation = m[41].rotation.map(|r| r * 5.0);
    let e = calibrate(&m, &ErrorParams::NOMINAL, &CalibrationOptions::default()).unwrap_err();
    assert!(
        matches!(e, CalibrationError::NotARotation { index: 41, .. }),
        "{e:?}"
    );
    assert!(e.to_string().starts_with("measurement 42:"), "{e}");
}
