//! The needle end-effector's six parameters dn1..dn6 against synthetic
//! ground truth: calibration with the arm fixed (tip positions and full
//! poses), the identifiability report, and targeting with the needle.

use nalgebra::Vector3;
use navi::kinematics::calibration::{CalibrationError, CalibrationOptions, Measurement};
use navi::kinematics::dataset::{random_params, SplitMix64};
use navi::kinematics::ik::IkOptions;
use navi::kinematics::needle::{calibrate_needle, identifiability, needle_in_base};
use navi::kinematics::targeting::{plan, plan_with_needle};
use navi::kinematics::{JointLimits, JointVector, NaviModel, NeedleParams};

fn true_arm() -> NaviModel {
    let mut rng = SplitMix64::new(31);
    NaviModel::new(&random_params(&mut rng, 0.5, 0.2f64.to_radians()))
}

/// A needle end-effector off by about a millimetre and half a degree.
const TRUE_NEEDLE: NeedleParams = NeedleParams([0.8, -1.1, 0.6, 0.009, -0.007, 0.012]);

/// Tip noise 0.05 mm per axis, rotation noise 0.01 deg per axis (the
/// thesis-like measurement of the arm calibration).
fn measurements(n: usize, full_pose: bool, seed: u64) -> Vec<Measurement> {
    let arm = true_arm();
    let limits = JointLimits::default();
    let mut rng = SplitMix64::new(seed);
    let mut out = Vec::new();
    while out.len() < n {
        let q = JointVector(core::array::from_fn(|i| {
            0.9 * (limits.lower_rad[i]
                + (limits.upper_rad[i] - limits.lower_rad[i]) * rng.uniform())
        }));
        let Ok(p) = needle_in_base(&arm, &TRUE_NEEDLE, &q) else {
            continue;
        };
        let noise = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.05;
        let rotation = full_pose.then(|| {
            let a = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.01f64.to_radians();
            nalgebra::Rotation3::new(a).into_inner() * p.rotation
        });
        out.push(Measurement {
            q_rad: q,
            position_mm: p.translation_mm + noise,
            rotation,
        });
    }
    out
}

#[test]
fn full_poses_identify_all_six_needle_parameters() {
    let m = measurements(180, true, 5);
    let r = calibrate_needle(
        &true_arm(),
        &m,
        &NeedleParams::NOMINAL,
        &CalibrationOptions::default(),
    )
    .expect("calibrates");
    assert_eq!(r.identified, vec![1, 2, 3, 4, 5, 6]);
    assert!(r.fixed.is_empty());
    for i in 0..3 {
        let e = (r.params.0[i] - TRUE_NEEDLE.0[i]).abs();
        assert!(e < 0.02, "dn{} off by {e} mm: {:?}", i + 1, r.params);
    }
    for i in 3..6 {
        let e = (r.params.0[i] - TRUE_NEEDLE.0[i]).abs().to_degrees();
        assert!(e < 0.005, "dn{} off by {e} deg: {:?}", i + 1, r.params);
    }
    // Before: the needle offset (about 1.5 mm); after: the noise.
    assert!(r.before.mean_mm > 1.0, "{:?}", r.before);
    assert!(r.after.mean_mm < 0.15, "{:?}", r.after);
    assert!(
        r.condition.is_finite() && r.condition < 100.0,
        "{}",
        r.condition
    );
}

#[test]
fn tip_positions_identify_the_tip_offset_and_fix_the_rotations() {
    let m = measurements(180, false, 6);
    let r = calibrate_needle(
        &true_arm(),
        &m,
        &NeedleParams::NOMINAL,
        &CalibrationOptions::default(),
    )
    .expect("calibrates");
    assert_eq!(r.identified, vec![1, 2, 3]);
    assert_eq!(r.fixed, vec![4, 5, 6]);
    for i in 0..3 {
        let e = (r.params.0[i] - TRUE_NEEDLE.0[i]).abs();
        assert!(e < 0.02, "dn{} off by {e} mm: {:?}", i + 1, r.params);
    }
    // Not seen: kept at the initial value, not fitted to noise.
    assert_eq!(&r.params.0[3..], &[0.0; 3]);
    assert!(r.after.mean_mm < 0.15, "{:?}", r.after);
}

#[test]
fn with_the_arm_fixed_few_poses_suffice_and_bad_data_is_refused() {
    // One full pose fixes all six (tip offset from the position, the rest
    // from the rotation); tip positions need two rows more than one pose has.
    let one = measurements(1, true, 7);
    let r = calibrate_needle(
        &true_arm(),
        &one,
        &NeedleParams::NOMINAL,
        &CalibrationOptions::default(),
    )
    .expect("one full pose");
    assert_eq!(r.identified, vec![1, 2, 3, 4, 5, 6]);
    let one = measurements(1, false, 7);
    let e = calibrate_needle(
        &true_arm(),
        &one,
        &NeedleParams::NOMINAL,
        &CalibrationOptions::default(),
    )
    .expect_err("3 rows");
    assert!(
        matches!(
            e,
            CalibrationError::TooFewMeasurements { rows: 3, needed: 6 }
        ),
        "{e:?}"
    );
    // Metres and non-finite values are refused as for the arm.
    let mut metres = measurements(20, false, 8);
    for x in metres.iter_mut() {
        x.position_mm /= 1000.0;
    }
    let e = calibrate_needle(
        &true_arm(),
        &metres,
        &NeedleParams::NOMINAL,
        &CalibrationOptions::default(),
    )
    .expect_err("metres");
    assert!(matches!(
        e,
        CalibrationError::PositionsLookLikeMetres { .. }
    ));
}

#[test]
fn identifiability_says_what_each_kind_of_data_sees() {
    let arm = true_arm();
    let pos = identifiability(&arm, false);
    assert_eq!(pos.identified, vec![1, 2, 3]);
    // The three unseen combinations are the rotations about the tip.
    assert_eq!(pos.unobservable.len(), 3, "{pos}");
    for c in &pos.unobservable {
        assert!(c[..3].iter().all(|v| v.abs() < 1e-6), "{c:?}");
    }
    let full = identifiability(&arm, true);
    assert_eq!(full.identified, vec![1, 2, 3, 4, 5, 6]);
    assert!(full.unobservable.is_empty(), "{full}");
    // Together with the arm's 36 they add nothing: each is a combination of
    // the tool-frame parameters (dk31..dk36).
    for o in [&pos, &full] {
        assert_eq!(o.rank_added_to_arm, 0, "{o}");
        assert!(!o.aliased_arm_params.is_empty(), "{o}");
        assert!(
            o.aliased_arm_params.iter().all(|&k| (31..=36).contains(&k)),
            "{o}"
        );
    }
    eprintln!("{pos}\n{full}");
    let text = pos.to_string();
    assert!(
        text.starts_with("tip positions: identifies dn1, dn2, dn3"),
        "{text}"
    );
}

#[test]
fn targeting_puts_the_calibrated_needle_on_the_path() {
    let arm = true_arm();
    let limits = JointLimits::default();
    let (entry, target) = (
        Vector3::new(1700.0, -50.0, 150.0),
        Vector3::new(1760.0, -40.0, 200.0),
    );
    let axis = (target - entry).normalize();
    let opts = IkOptions::default();
    let p = plan_with_needle(
        &arm,
        &TRUE_NEEDLE,
        &entry,
        &target,
        &JointVector::ZERO,
        &limits,
        &opts,
    )
    .expect("plan");
    // The true needle (the one the measurements came from) at the plan's joints.
    let n = needle_in_base(&arm, &TRUE_NEEDLE, &p.q_rad).unwrap();
    assert!(
        (n.translation_mm - entry).norm() < 1e-3,
        "{:?}",
        n.translation_mm
    );
    let along = n.rotation.column(0).dot(&axis);
    assert!(along > 1.0 - 1e-10, "axis off by {} rad", along.acos());
    assert!(p.entry_error_mm < 1e-3 && p.axis_error_deg < 1e-3, "{p:?}");
    // The tool frame of the plan is the needle frame moved back by the needle's offset.
    let back = p.needle_in_rcs.then(&TRUE_NEEDLE.tool_in_needle());
    assert!((back.translation_mm - p.tool_in_rcs.translation_mm).norm() < 1e-9);
    // Planning for the nominal needle leaves the real one off by its offset.
    let nominal = plan(&arm, &entry, &target, &JointVector::ZERO, &limits, &opts).expect("plan");
    let miss = needle_in_base(&arm, &TRUE_NEEDLE, &nominal.q_rad).unwrap();
    assert!((miss.translation_mm - entry).norm() > 1.0);
}
