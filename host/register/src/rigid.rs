//! Paired-point rigid registration: the least-squares rotation and
//! translation taking the moving points onto the fixed points (Horn 1987 /
//! Umeyama 1991 / Kabsch), through the SVD of the cross-covariance with the
//! reflection guard, and the fiducial registration error it leaves.
//!
//! Refused before any fit: fewer than 3 pairs, different counts, NaN/inf,
//! coincident points, and near-collinear layouts. The collinearity criterion
//! is on the singular values s1 >= s2 >= s3 of the centred points (the RMS
//! extents along their principal axes): `s2 / s1 < MIN_SPREAD_RATIO` refuses,
//! because the rotation about the line is then set by noise alone.

use crate::error::RegistrationError;
use crate::Point;
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// Smallest accepted ratio of the second to the first singular value of the
/// centred points: at 0.05 the markers' RMS distance from their best-fit line
/// is 5 % of their RMS extent along it.
pub const MIN_SPREAD_RATIO: f64 = 0.05;

/// Points closer together than this (RMS about their centroid) are one point.
const COINCIDENT_MM: f64 = 1e-6;

/// Result of a rigid registration.
#[derive(Debug, Clone, PartialEq)]
pub struct PointRegistration {
    /// Maps moving coordinates to fixed coordinates (`p_fixed = T * p_moving`).
    pub fixed_from_moving: Isometry3<f64>,
    /// RMS over the pairs of |fixed_i - T moving_j| (mm).
    pub fre_mm: f64,
    /// |fixed_i - T moving_j| for every pair, in the order of `pairs` (mm).
    pub fre_per_marker_mm: Vec<f64>,
    /// (fixed index, moving index) of every pair used.
    pub pairs: Vec<(usize, usize)>,
}

/// Checks one point set: finite, at least 3 points, spread, not collinear.
/// Returns the singular values of the centred points (descending), divided
/// by sqrt(n) so they are RMS extents in mm.
pub fn check_layout(points: &[Point], set: &'static str) -> Result<[f64; 3], RegistrationError> {
    if let Some(index) = points
        .iter()
        .position(|p| !p.coords.iter().all(|c| c.is_finite()))
    {
        return Err(RegistrationError::NotFinite { set, index });
    }
    if points.len() < 3 {
        return Err(RegistrationError::TooFewPoints {
            got: points.len(),
            need: 3,
        });
    }
    let s = principal_extents(points);
    if s[0] < COINCIDENT_MM {
        return Err(RegistrationError::Coincident {
            set,
            spread_mm: s[0],
        });
    }
    let ratio = s[1] / s[0];
    if ratio < MIN_SPREAD_RATIO {
        return Err(RegistrationError::NearCollinear {
            set,
            ratio,
            min_ratio: MIN_SPREAD_RATIO,
        });
    }
    Ok(s)
}

/// Centroid of a non-empty point set.
pub fn centroid(points: &[Point]) -> Point {
    let sum: Vector3<f64> = points.iter().map(|p| p.coords).sum();
    Point::from(sum / points.len() as f64)
}

/// Scatter matrix sum (p - c)(p - c)^T of the points about their centroid.
pub fn scatter(points: &[Point]) -> Matrix3<f64> {
    let c = centroid(points);
    points.iter().map(|p| (p - c) * (p - c).transpose()).sum()
}

/// RMS extents of the points along their principal axes, descending (mm).
fn principal_extents(points: &[Point]) -> [f64; 3] {
    let eig = scatter(points).symmetric_eigen();
    let mut ev: Vec<f64> = eig.eigenvalues.iter().map(|v| v.max(0.0)).collect();
    ev.sort_by(|a, b| b.total_cmp(a));
    let n = points.len() as f64;
    [(ev[0] / n).sqrt(), (ev[1] / n).sqrt(), (ev[2] / n).sqrt()]
}

/// Registers ordered pairs: `fixed[i]` and `moving[i]` are the same marker.
pub fn register_paired(
    fixed: &[Point],
    moving: &[Point],
) -> Result<PointRegistration, RegistrationError> {
    if fixed.len() != moving.len() {
        return Err(RegistrationError::CountMismatch {
            fixed: fixed.len(),
            moving: moving.len(),
        });
    }
    check_layout(fixed, "fixed")?;
    check_layout(moving, "moving")?;
    let pairs: Vec<(usize, usize)> = (0..fixed.len()).map(|i| (i, i)).collect();
    Ok(fit_pairs(fixed, moving, pairs))
}

/// The SVD fit for already checked pairs (at least 3, not collinear).
pub(crate) fn fit_pairs(
    fixed: &[Point],
    moving: &[Point],
    pairs: Vec<(usize, usize)>,
) -> PointRegistration {
    let f: Vec<Point> = pairs.iter().map(|&(i, _)| fixed[i]).collect();
    let m: Vec<Point> = pairs.iter().map(|&(_, j)| moving[j]).collect();
    let fixed_from_moving = fit_rigid(&f, &m);
    let fre_per_marker_mm: Vec<f64> = f
        .iter()
        .zip(&m)
        .map(|(fi, mi)| (fi - fixed_from_moving * mi).norm())
        .collect();
    let fre_mm = (fre_per_marker_mm.iter().map(|e| e * e).sum::<f64>() / f.len() as f64).sqrt();
    PointRegistration {
        fixed_from_moving,
        fre_mm,
        fre_per_marker_mm,
        pairs,
    }
}

/// Least-squares rigid transform with `fixed[i] ~ T * moving[i]` (equal,
/// non-empty lengths; no checks). Kabsch/Umeyama: H = sum (m - m̄)(f - f̄)^T
/// = U S V^T, R = V diag(1, 1, d) U^T with d = sign det(V U^T), so a
/// reflection is never returned even for planar or noisy layouts.
pub fn fit_rigid(fixed: &[Point], moving: &[Point]) -> Isometry3<f64> {
    let cf = centroid(fixed);
    let cm = centroid(moving);
    let h: Matrix3<f64> = fixed
        .iter()
        .zip(moving)
        .map(|(f, m)| (m - cm) * (f - cf).transpose())
        .sum();
    let svd = h.svd(true, true);
    // Both are requested above, so both are present.
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Isometry3::identity();
    };
    let v = v_t.transpose();
    let d = (v * u.transpose()).determinant().signum();
    let r = v * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * u.transpose();
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    let t = cf.coords - rotation * cm.coords;
    Isometry3::from_parts(Translation3::from(t), rotation)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    fn layout() -> Vec<Point> {
        vec![
            Point::new(0.0, 0.0, 0.0),
            Point::new(120.0, 10.0, 5.0),
            Point::new(30.0, 200.0, -8.0),
            Point::new(-40.0, 80.0, 60.0),
        ]
    }

    fn some_pose() -> Isometry3<f64> {
        Isometry3::new(
            Vector3::new(10.0, -250.0, 40.0),
            Vector3::new(0.3, -1.1, 2.0),
        )
    }

    #[test]
    fn exact_data_recovers_the_transform() {
        let moving = layout();
        let t = some_pose();
        let fixed: Vec<Point> = moving.iter().map(|p| t * p).collect();
        let reg = register_paired(&fixed, &moving).unwrap();
        assert!((reg.fixed_from_moving.to_homogeneous() - t.to_homogeneous()).norm() < 1e-9);
        assert!(reg.fre_mm < 1e-9);
        assert_eq!(reg.pairs, vec![(0, 0), (1, 1), (2, 2), (3, 3)]);
        assert_eq!(reg.fre_per_marker_mm.len(), 4);
    }

    #[test]
    fn planar_three_points_never_give_a_reflection() {
        // A mirrored layout cannot be fit by a rotation; the guard keeps det = +1.
        let moving = layout()[..3].to_vec();
        let fixed: Vec<Point> = moving.iter().map(|p| Point::new(-p.x, p.y, p.z)).collect();
        let reg = register_paired(&fixed, &moving).unwrap();
        let r = reg.fixed_from_moving.rotation.to_rotation_matrix();
        assert!((r.matrix().determinant() - 1.0).abs() < 1e-12);
        // Three points in a plane: its mirror is a rotation (a flip), so it fits exactly.
        assert!(reg.fre_mm < 1e-9, "{}", reg.fre_mm);
        let moving4 = layout();
        let fixed4: Vec<Point> = moving4.iter().map(|p| Point::new(-p.x, p.y, p.z)).collect();
        let reg4 = register_paired(&fixed4, &moving4).unwrap();
        assert!(
            (reg4
                .fixed_from_moving
                .rotation
                .to_rotation_matrix()
                .matrix()
                .determinant()
                - 1.0)
                .abs()
                < 1e-12
        );
        assert!(reg4.fre_mm > 1.0, "a 3D mirror image leaves a residual");
    }

    #[test]
    fn refusals() {
        let p = layout();
        assert_eq!(
            register_paired(&p[..2], &p[..2]),
            Err(RegistrationError::TooFewPoints { got: 2, need: 3 })
        );
        assert_eq!(
            register_paired(&p[..3], &p),
            Err(RegistrationError::CountMismatch {
                fixed: 3,
                moving: 4
            })
        );
        let mut nan = p.clone();
        nan[2].y = f64::NAN;
        assert_eq!(
            register_paired(&nan, &p),
            Err(RegistrationError::NotFinite {
                set: "fixed",
                index: 2
            })
        );
        let mut inf = p.clone();
        inf[1].z = f64::INFINITY;
        assert_eq!(
            register_paired(&p, &inf),
            Err(RegistrationError::NotFinite {
                set: "moving",
                index: 1
            })
        );
        let line: Vec<Point> = (0..4)
            .map(|k| Point::new(k as f64 * 50.0, 0.5 * (k % 2) as f64, 0.0))
            .collect();
        match register_paired(&line, &line) {
            Err(RegistrationError::NearCollinear { ratio, .. }) => assert!(ratio < 0.05),
            other => panic!("expected NearCollinear, got {other:?}"),
        }
        let same = vec![Point::new(1.0, 2.0, 3.0); 3];
        assert!(matches!(
            register_paired(&same, &same),
            Err(RegistrationError::Coincident { .. })
        ));
        // Just off the line is accepted (the criterion is a ratio, not exact rank).
        let bent: Vec<Point> = (0..4)
            .map(|k| Point::new(k as f64 * 50.0, 10.0 * (k % 2) as f64, 0.0))
            .collect();
        assert!(register_paired(&bent, &bent).is_ok());
    }
}
