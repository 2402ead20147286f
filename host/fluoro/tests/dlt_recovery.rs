//! DLT from a 3D object: exact recovery on noise-free data, decomposition
//! into K, R, C, and the refusals (fewer than 6 points, coplanar, collinear).

use nalgebra::{Matrix3, Rotation3, Vector2, Vector3};
use navi_fluoro::dlt::{self, DltError};

fn camera() -> (Matrix3<f64>, Matrix3<f64>, Vector3<f64>) {
    let k = Matrix3::new(1180.0, 0.7, 640.5, 0.0, 1150.0, 470.25, 0.0, 0.0, 1.0);
    let c = Vector3::new(120.0, -340.0, 910.0);
    // Looking at the origin, rolled by 0.3 rad.
    let z = (-c).normalize();
    let x = z.cross(&Vector3::new(0.0, 0.0, 1.0)).normalize();
    let y = z.cross(&x);
    let camera_in_world =
        Matrix3::from_columns(&[x, y, z]) * *Rotation3::from_euler_angles(0.0, 0.0, 0.3).matrix();
    (k, camera_in_world.transpose(), c)
}

/// A 3D calibration object: spheres at 3 depths on a 100 mm grid.
fn object() -> Vec<Vector3<f64>> {
    let mut v = Vec::new();
    for i in 0..3 {
        for j in 0..3 {
            for l in 0..3 {
                v.push(Vector3::new(
                    100.0 * f64::from(i) - 100.0,
                    100.0 * f64::from(j) - 100.0,
                    60.0 * f64::from(l) + 7.0 * f64::from(i),
                ));
            }
        }
    }
    v
}

#[test]
fn noise_free_dlt_recovers_the_camera_to_1e_9() {
    let (k, r, c) = camera();
    let p = dlt::compose(&k, &r, &c);
    let pts = object();
    let px: Vec<Vector2<f64>> = pts.iter().map(|x| dlt::project(&p, x).unwrap()).collect();
    let est = dlt::dlt(&pts, &px).unwrap();
    let diff = (dlt::normalised(&est) - dlt::normalised(&p)).abs().max();
    assert!(diff < 1e-9, "P differs by {diff:e}");
    let d = dlt::decompose(&est).unwrap();
    assert!((d.k - k).abs().max() / 1180.0 < 1e-9, "K {}", d.k);
    assert!(
        (d.camera_from_world - r).abs().max() < 1e-9,
        "R {}",
        d.camera_from_world
    );
    assert!((d.center_mm - c).norm() < 1e-6, "C {}", d.center_mm);
    assert!((d.camera_from_world.determinant() - 1.0).abs() < 1e-12);
    for x in &pts {
        let e = (dlt::project(&est, x).unwrap() - dlt::project(&p, x).unwrap()).norm();
        assert!(e < 1e-8, "reprojection {e}");
    }
}

#[test]
fn decomposition_survives_sign_and_scale() {
    let (k, r, c) = camera();
    let p = dlt::compose(&k, &r, &c) * -3.7;
    let d = dlt::decompose(&p).unwrap();
    assert!(d.k[(0, 0)] > 0.0 && d.k[(1, 1)] > 0.0);
    assert!((d.k - k).abs().max() < 1e-6);
    assert!((d.camera_from_world - r).abs().max() < 1e-12);
    assert!((d.center_mm - c).norm() < 1e-9);
}

#[test]
fn six_points_are_enough_five_are_refused() {
    let (k, r, c) = camera();
    let p = dlt::compose(&k, &r, &c);
    let pts: Vec<_> = [
        [0.0, 0.0, 0.0],
        [100.0, 0.0, 10.0],
        [0.0, 100.0, 50.0],
        [100.0, 100.0, -30.0],
        [50.0, 20.0, 120.0],
        [-40.0, 70.0, 80.0],
    ]
    .iter()
    .map(|a| Vector3::from(*a))
    .collect();
    let px: Vec<_> = pts.iter().map(|x| dlt::project(&p, x).unwrap()).collect();
    let est = dlt::dlt(&pts, &px).unwrap();
    assert!((dlt::normalised(&est) - dlt::normalised(&p)).abs().max() < 1e-9);
    assert_eq!(
        dlt::dlt(&pts[..5], &px[..5]),
        Err(DltError::TooFewPoints { given: 5, min: 6 })
    );
    assert!(matches!(
        dlt::dlt(&pts, &px[..4]),
        Err(DltError::LengthMismatch { .. })
    ));
    let msg = DltError::TooFewPoints { given: 5, min: 6 }.to_string();
    assert!(msg.contains("at least 6"), "{msg}");
}

#[test]
fn coplanar_and_collinear_objects_are_refused() {
    let (k, r, c) = camera();
    let p = dlt::compose(&k, &r, &c);
    let planar: Vec<_> = object()
        .iter()
        .map(|x| Vector3::new(x.x, x.y, 0.0))
        .collect();
    let px: Vec<_> = planar
        .iter()
        .map(|x| dlt::project(&p, x).unwrap())
        .collect();
    let e = dlt::dlt(&planar, &px).unwrap_err();
    assert!(matches!(e, DltError::Coplanar { .. }), "{e:?}");
    assert!(e.to_string().contains("coplanar"));
    // Nearly planar: 0.01 mm of relief over 200 mm.
    let nearly: Vec<_> = planar
        .iter()
        .enumerate()
        .map(|(i, x)| x + Vector3::new(0.0, 0.0, 0.01 * (i % 2) as f64))
        .collect();
    let px: Vec<_> = nearly
        .iter()
        .map(|x| dlt::project(&p, x).unwrap())
        .collect();
    assert!(matches!(
        dlt::dlt(&nearly, &px),
        Err(DltError::Coplanar { .. })
    ));
    let line: Vec<_> = (0..8)
        .map(|i| Vector3::new(10.0, 20.0, 30.0) * f64::from(i))
        .collect();
    let px: Vec<_> = line.iter().map(|x| dlt::project(&p, x).unwrap()).collect();
    assert!(matches!(
        dlt::dlt(&line, &px),
        Err(DltError::Collinear { .. })
    ));
    let mut bad = object();
    bad[3].y = f64::NAN;
    let px = vec![Vector2::new(1.0, 2.0); bad.len()];
    assert_eq!(dlt::dlt(&bad, &px), Err(DltError::NonFinite { index: 3 }));
}

#[test]
fn normalisation_matters_with_pixel_noise() {
    // With 0.5 px noise the normalised DLT still lands within a few px;
    // a check that the solution is the least-squares one, not only exact.
    let (k, r, c) = camera();
    let p = dlt::compose(&k, &r, &c);
    let pts = object();
    let mut s = 1u64;
    let mut noise = || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((s >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 1.0
    };
    let px: Vec<_> = pts
        .iter()
        .map(|x| dlt::project(&p, x).unwrap() + Vector2::new(noise(), noise()))
        .collect();
    let est = dlt::dlt(&pts, &px).unwrap();
    let rms = (pts
        .iter()
        .zip(&px)
        .map(|(x, u)| (dlt::project(&est, x).unwrap() - u).norm_squared())
        .sum::<f64>()
        / pts.len() as f64)
        .sqrt();
    assert!(rms < 0.5, "rms {rms}");
}
