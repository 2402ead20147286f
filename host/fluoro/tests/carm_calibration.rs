//! C-arm calibration (eq. 56) and the quaternion mean (eq. 60).

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use navi_fluoro::carm::{self, CalibrationView, CarmError};
use navi_fluoro::quat_mean::{mean_rotation, QuatMeanError};
use navi_fluoro::trial::{Rig, Rng, Sources, TrialConfig};

#[test]
fn eq_60_matches_the_direct_sum_with_sign_flips() {
    let qs = [
        UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3),
        UnitQuaternion::from_euler_angles(0.12, 0.18, 0.33),
        UnitQuaternion::from_euler_angles(0.08, 0.22, 0.27),
    ];
    // The second one given as its antipode -q (the same rotation).
    let given = [
        qs[0],
        UnitQuaternion::new_unchecked(-qs[1].into_inner()),
        qs[2],
    ];
    let m = mean_rotation(&given).unwrap();
    let s: Quaternion<f64> = qs
        .iter()
        .map(|q| q.into_inner())
        .fold(Quaternion::new(0.0, 0.0, 0.0, 0.0), |a, b| a + b);
    let direct = s / s.norm();
    assert!((m.coords - direct.coords).norm() < 1e-15 || (m.coords + direct.coords).norm() < 1e-15);
    // Without the sign alignment the flipped one would pull the mean away.
    let naive = given
        .iter()
        .map(|q| q.into_inner())
        .fold(Quaternion::new(0.0, 0.0, 0.0, 0.0), |a, b| a + b);
    assert!(UnitQuaternion::from_quaternion(naive).angle_to(&m) > 0.05);
}

#[test]
fn eq_60_is_exact_for_symmetric_spread() {
    let mean = UnitQuaternion::from_euler_angles(-0.7, 0.4, 2.0);
    let mut qs = Vec::new();
    for axis in [Vector3::x(), Vector3::y(), Vector3::z()] {
        for s in [-1.0, 1.0] {
            qs.push(mean * UnitQuaternion::from_scaled_axis(axis * 0.05 * s));
        }
    }
    let m = mean_rotation(&qs).unwrap();
    assert!(m.angle_to(&mean) < 1e-12, "{}", m.angle_to(&mean));
    assert_eq!(mean_rotation(&[]), Err(QuatMeanError::Empty));
    let opposite = [
        UnitQuaternion::identity(),
        UnitQuaternion::from_scaled_axis(Vector3::x() * std::f64::consts::PI),
    ];
    // Identity and a half turn: 90 deg from both; the mean exists (the sum is not zero).
    assert!(mean_rotation(&opposite).is_ok());
}

fn pose(t: [f64; 3], r: [f64; 3]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::from(Vector3::from(t)),
        UnitQuaternion::from_euler_angles(r[0], r[1], r[2]),
    )
}

#[test]
fn eq_56_recovers_the_camera_in_marker_exactly() {
    let camera_in_marker = pose([40.0, -150.0, 60.0], [0.3, -0.2, 0.5]);
    let board_in_localizer = pose([10.0, 20.0, 1500.0], [3.0, 0.1, -0.2]);
    let views: Vec<CalibrationView> = (0..8)
        .map(|i| {
            let marker_in_localizer = pose(
                [300.0 * f64::from(i), 50.0, 800.0],
                [0.1 * f64::from(i), 0.3, -0.1],
            );
            let camera_in_localizer = marker_in_localizer * camera_in_marker;
            CalibrationView {
                marker_in_localizer,
                board_in_camera: camera_in_localizer.inverse() * board_in_localizer,
            }
        })
        .collect();
    let c = carm::calibrate(&board_in_localizer, &views).unwrap();
    assert!(
        (c.camera_in_marker.translation.vector - camera_in_marker.translation.vector).norm() < 1e-9
    );
    assert!(
        c.camera_in_marker
            .rotation
            .angle_to(&camera_in_marker.rotation)
            < 1e-12
    );
    assert!(c.position_error_mm.iter().all(|s| s.max < 1e-9));
    assert!(c.rotation_error_deg.max < 1e-9);
    assert_eq!(
        carm::calibrate(&board_in_localizer, &views[..1]),
        Err(CarmError::TooFewImages { given: 1, min: 2 })
    );
}

#[test]
fn noisy_calibration_spread_is_like_table_4() {
    let rig = Rig::default();
    let cfg = TrialConfig::thesis(30.0, 4.0, 1, 3);
    let c = rig.calibrate(&cfg, &mut Rng::new(3)).unwrap();
    for s in c.position_error_mm {
        // Thesis: 0.78-0.92 mm mean; ours with 0.7 mm per sphere coordinate.
        assert!(s.mean > 0.1 && s.mean < 3.0, "{s:?}");
        assert!(s.max >= s.mean);
    }
    let quiet = TrialConfig {
        sources: Sources::NONE,
        ..cfg
    };
    let c = rig.calibrate(&quiet, &mut Rng::new(3)).unwrap();
    assert!(
        (c.camera_in_marker.translation.vector - rig.camera_in_marker.translation.vector).norm()
            < 1e-9
    );
}
