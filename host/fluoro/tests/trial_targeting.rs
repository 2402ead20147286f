//! The end-effector marker frame from its 4 spheres, the rigid fit, and the
//! mapping of world points into RCS (eqs. 69-73).

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use navi_fluoro::targeting::{self, FrameError};

fn pose() -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(120.0, -40.0, 700.0),
        UnitQuaternion::from_euler_angles(0.4, -1.1, 2.5),
    )
}

fn world(iso: &Isometry3<f64>, p: &Vector3<f64>) -> Vector3<f64> {
    (iso * Point3::from(*p)).coords
}

#[test]
fn marker_frame_from_exact_spheres_is_the_marker_pose() {
    let marker_in_world = pose();
    let spheres = targeting::ee_spheres_in_marker().map(|s| world(&marker_in_world, &s));
    let m = targeting::marker_frame_from_spheres(&spheres).unwrap();
    assert!((m.translation.vector - marker_in_world.translation.vector).norm() < 1e-9);
    assert!(
        m.rotation.angle_to(&marker_in_world.rotation) < 1e-12,
        "{}",
        m.rotation.angle_to(&marker_in_world.rotation)
    );
    // The layout's own frame: centroid at the origin, x normal to the plane.
    let local = targeting::ee_spheres_in_marker();
    let c = local.iter().fold(Vector3::zeros(), |a, p| a + p) / 4.0;
    assert!(c.norm() < 1e-12);
    assert!(local.iter().all(|p| p.x == 0.0));
}

#[test]
fn degenerate_spheres_are_refused() {
    let line = [0.0, 1.0, 2.0, 3.0].map(|t| Vector3::new(10.0, 20.0, 30.0) * t);
    assert!(matches!(
        targeting::marker_frame_from_spheres(&line),
        Err(FrameError::Degenerate { .. })
    ));
    let mut nan = targeting::ee_spheres_in_marker();
    nan[2].y = f64::NAN;
    assert_eq!(
        targeting::marker_frame_from_spheres(&nan),
        Err(FrameError::NonFinite)
    );
    assert!(matches!(
        targeting::fit_rigid(&[Vector3::zeros(); 2], &[Vector3::zeros(); 2]),
        Err(FrameError::Count { .. })
    ));
}

#[test]
fn rigid_fit_recovers_a_pose_and_rcs_mapping_round_trips() {
    let frame_in_world = pose();
    let model = [
        Vector3::new(75.0, 0.0, 0.0),
        Vector3::new(-37.5, 64.95, 0.0),
        Vector3::new(-37.5, -64.95, 0.0),
    ];
    let measured: Vec<_> = model.iter().map(|p| world(&frame_in_world, p)).collect();
    let fit = targeting::fit_rigid(&model, &measured).unwrap();
    assert!((fit.translation.vector - frame_in_world.translation.vector).norm() < 1e-9);
    assert!(fit.rotation.angle_to(&frame_in_world.rotation) < 1e-12);
    // RCS placed somewhere in the world; the needle seen in both.
    let rcs_in_world = Isometry3::from_parts(
        Translation3::new(-1700.0, 50.0, -150.0),
        UnitQuaternion::from_euler_angles(0.0, 0.0, 0.25),
    );
    let needle_in_rcs = Isometry3::from_parts(
        Translation3::new(1650.0, -60.0, 140.0),
        UnitQuaternion::from_euler_angles(0.2, 0.3, -0.1),
    );
    let needle_in_world = rcs_in_world * needle_in_rcs;
    let p_rcs = Vector3::new(1720.0, -40.0, 180.0);
    let p_world = world(&rcs_in_world, &p_rcs);
    let back = targeting::world_point_in_rcs(&needle_in_rcs, &needle_in_world, &p_world);
    assert!((back - p_rcs).norm() < 1e-9);
    // The CMM offset is the needle tip in M.
    let tip_in_marker = targeting::needle_in_marker().translation.vector;
    assert_eq!(tip_in_marker, Vector3::new(-82.52, -11.58, -38.32));
}

#[test]
fn eq_64_is_the_rms_of_the_six_distance_errors() {
    let truth = targeting::ee_spheres_in_marker();
    assert_eq!(
        navi_fluoro::trial::sphere_distance_rms_mm(&truth, &truth),
        0.0
    );
    // Scaled by 1 %: every distance 1 % longer.
    let scaled = truth.map(|p| p * 1.01);
    let mut sq = 0.0;
    for i in 0..4 {
        for j in i + 1..4 {
            sq += ((truth[i] - truth[j]).norm() * 0.01).powi(2);
        }
    }
    let expected = (sq / 6.0).sqrt();
    let got = navi_fluoro::trial::sphere_distance_rms_mm(&scaled, &truth);
    assert!((got - expected).abs() < 1e-12, "{got} vs {expected}");
}
