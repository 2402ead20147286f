//! Two-view geometry: eq. 54's F satisfies x_b^T F x_a = 0, epipolar lines
//! pass through the corresponding pixel and cross the image, triangulation
//! is exact on noise-free pixels, the refinement lowers the reprojection
//! error, and degenerate baselines are refused.

use nalgebra::{Isometry3, Matrix3, Vector2, Vector3};
use navi_fluoro::carm::projection_in_world;
use navi_fluoro::dlt::project;
use navi_fluoro::stereo::{self, StereoError};
use navi_fluoro::trial::Rig;

fn cameras(baseline_deg: f64) -> (Matrix3<f64>, Isometry3<f64>, Isometry3<f64>) {
    let rig = Rig::default();
    (
        rig.k,
        rig.camera_in_world(-baseline_deg / 2.0),
        rig.camera_in_world(baseline_deg / 2.0),
    )
}

fn points() -> Vec<Vector3<f64>> {
    let mut v = Vec::new();
    for i in -2..=2 {
        for j in -2..=2 {
            v.push(Vector3::new(
                25.0 * f64::from(i),
                30.0 * f64::from(j),
                11.0 * f64::from(i * j),
            ));
        }
    }
    v
}

#[test]
fn fundamental_matrix_satisfies_the_epipolar_constraint() {
    let (k, a, b) = cameras(30.0);
    let (pa, pb) = (projection_in_world(&k, &a), projection_in_world(&k, &b));
    let f = stereo::fundamental_matrix(&pa, &pb).unwrap();
    assert!(f.determinant().abs() < 1e-12, "rank 2");
    for x in points() {
        let (ua, ub) = (project(&pa, &x).unwrap(), project(&pb, &x).unwrap());
        let line = stereo::epipolar_line(&f, &ua).unwrap();
        assert!(
            line.distance_px(&ub).abs() < 1e-6,
            "{}",
            line.distance_px(&ub)
        );
        let [p, q] = line.clip([1290, 960]).expect("crosses image b");
        for e in [p, q] {
            assert!(line.distance_px(&e).abs() < 1e-6);
            assert!((0.0..=1290.0).contains(&e.x) && (0.0..=960.0).contains(&e.y));
        }
    }
    // A line that misses the image.
    let off = stereo::ImageLine {
        a: 1.0,
        b: 0.0,
        c: 5000.0,
    };
    assert!(off.clip([1290, 960]).is_none());
}

#[test]
fn triangulation_is_exact_on_noise_free_pixels() {
    for baseline in [20.0, 30.0, 40.0] {
        let (k, a, b) = cameras(baseline);
        let (pa, pb) = (projection_in_world(&k, &a), projection_in_world(&k, &b));
        for x in points() {
            let (ua, ub) = (project(&pa, &x).unwrap(), project(&pb, &x).unwrap());
            let lin = stereo::triangulate_linear(&pa, &pb, &ua, &ub).unwrap();
            assert!((lin - x).norm() < 1e-9, "linear {}", (lin - x).norm());
            let t = stereo::triangulate(&pa, &pb, &ua, &ub).unwrap();
            assert!((t.point_mm - x).norm() < 1e-9);
            assert!(t.reprojection_px[0] < 1e-9 && t.reprojection_px[1] < 1e-9);
            assert!((t.ray_angle_deg - baseline).abs() < 10.0);
        }
    }
}

#[test]
fn refinement_does_not_raise_the_reprojection_error() {
    let (k, a, b) = cameras(20.0);
    let (pa, pb) = (projection_in_world(&k, &a), projection_in_world(&k, &b));
    let mut s = 7u64;
    let mut noise = || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((s >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 2.0
    };
    let mut improved = 0;
    for x in points() {
        let ua = project(&pa, &x).unwrap() + Vector2::new(noise(), noise());
        let ub = project(&pb, &x).unwrap() + Vector2::new(noise(), noise());
        let t = stereo::triangulate(&pa, &pb, &ua, &ub).unwrap();
        let cost = |p: &Vector3<f64>| {
            stereo::reprojection_error_px(&pa, p, &ua).powi(2)
                + stereo::reprojection_error_px(&pb, p, &ub).powi(2)
        };
        assert!(cost(&t.point_mm) <= cost(&t.linear_mm) + 1e-12);
        // The refined point minimises the reprojection cost (HZ's optimal
        // triangulation's cost): no small step lowers it.
        for axis in 0..3 {
            for h in [-1e-4, 1e-4] {
                let mut q = t.point_mm;
                q[axis] += h;
                assert!(
                    cost(&t.point_mm) <= cost(&q) + 1e-12,
                    "not a minimum along {axis}"
                );
            }
        }
        if cost(&t.point_mm) < cost(&t.linear_mm) - 1e-9 {
            improved += 1;
        }
        // The Sampson-corrected pixels satisfy the epipolar constraint to first order.
        let f = stereo::fundamental_matrix(&pa, &pb).unwrap();
        let (sa, sb) = stereo::sampson_correct(&f, &ua, &ub);
        let before = stereo::epipolar_line(&f, &ua)
            .unwrap()
            .distance_px(&ub)
            .abs();
        let after = stereo::epipolar_line(&f, &sa)
            .unwrap()
            .distance_px(&sb)
            .abs();
        assert!(
            after < 1e-3 * before.max(1e-6) + 1e-6,
            "{before} -> {after}"
        );
    }
    assert!(improved > 0, "refinement never helped");
}

#[test]
fn degenerate_baselines_are_refused() {
    let (k, a, _) = cameras(30.0);
    let pa = projection_in_world(&k, &a);
    // Same place, same direction.
    assert!(matches!(
        stereo::fundamental_matrix(&pa, &pa),
        Err(StereoError::NoBaseline { .. })
    ));
    let u = Vector2::new(600.0, 500.0);
    assert!(matches!(
        stereo::triangulate(&pa, &pa, &u, &u),
        Err(StereoError::NoBaseline { .. })
    ));
    // Tiny baseline (0.1 deg): rays nearly parallel.
    let (k, a, b) = cameras(0.1);
    let (pa, pb) = (projection_in_world(&k, &a), projection_in_world(&k, &b));
    let x = Vector3::new(10.0, 20.0, 5.0);
    let e = stereo::triangulate(
        &pa,
        &pb,
        &project(&pa, &x).unwrap(),
        &project(&pb, &x).unwrap(),
    )
    .unwrap_err();
    assert!(matches!(e, StereoError::RaysNearlyParallel { .. }), "{e:?}");
    assert!(e.to_string().contains("wider angle"));
    // Non-finite pixels.
    let (_, _, b) = cameras(30.0);
    let pb = projection_in_world(&k, &b);
    assert_eq!(
        stereo::triangulate_linear(&pa, &pb, &Vector2::new(f64::NAN, 1.0), &u),
        Err(StereoError::NonFinite)
    );
}

#[test]
fn hz_optimal_correction_is_the_reprojection_minimum() {
    let (k, a, b) = cameras(25.0);
    let (pa, pb) = (projection_in_world(&k, &a), projection_in_world(&k, &b));
    let f = stereo::fundamental_matrix(&pa, &pb).unwrap();
    let mut s = 3u64;
    let mut noise = || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((s >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 3.0
    };
    for x in points() {
        let ua = project(&pa, &x).unwrap() + Vector2::new(noise(), noise());
        let ub = project(&pb, &x).unwrap() + Vector2::new(noise(), noise());
        let (ca, cb) = stereo::optimal_correction(&f, &ua, &ub).unwrap();
        // On the epipolar constraint exactly.
        let d = stereo::epipolar_line(&f, &ca).unwrap().distance_px(&cb);
        assert!(d.abs() < 1e-6, "{d}");
        // The corrected rays meet at the minimiser of the reprojection cost.
        let t = stereo::triangulate(&pa, &pb, &ua, &ub).unwrap();
        let p = stereo::triangulate_linear(&pa, &pb, &ca, &cb).unwrap();
        assert!(
            (p - t.point_mm).norm() < 1e-6,
            "{}",
            (p - t.point_mm).norm()
        );
        let moved = (ca - ua).norm_squared() + (cb - ub).norm_squared();
        let reproj = t.reprojection_px[0].powi(2) + t.reprojection_px[1].powi(2);
        assert!(
            (moved - reproj).abs() < 1e-9 * (1.0 + reproj),
            "{moved} vs {reproj}"
        );
        // Sampson's is close but not better.
        let (sa, sb) = stereo::sampson_correct(&f, &ua, &ub);
        assert!((sa - ua).norm_squared() + (sb - ub).norm_squared() >= moved - 1e-6);
    }
    // Noise-free pixels need no correction.
    let x = Vector3::new(5.0, 6.0, 7.0);
    let (ua, ub) = (project(&pa, &x).unwrap(), project(&pb, &x).unwrap());
    let (ca, cb) = stereo::optimal_correction(&f, &ua, &ub).unwrap();
    assert!((ca - ua).norm() < 1e-6 && (cb - ub).norm() < 1e-6);
}
