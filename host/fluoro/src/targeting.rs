//! From points seen in the two views to the robot frame (thesis 4.6, eqs.
//! 69-73, and the spec's "Frames"): the end-effector marker frame M from its
//! 4 spheres (origin at their centroid, x normal to their best-fit plane, z
//! along the end-effector's symmetry axis, y = z x x), the needle frame NCS
//! at the fixed CMM offset from M, and the mapping of a world point (the
//! localizer / C-arm reconstruction) into RCS:
//!
//! `point_in_rcs = needle_in_rcs * inv(needle_in_world) * point_in_world`
//!
//! where `needle_in_world = marker_in_world * needle_in_marker` comes from
//! the spheres and `needle_in_rcs` from the encoders and the kinematic model.
//! Also a least-squares rigid fit (Kabsch) of a known sphere layout, for the
//! localizer's tracking of the C-arm marker and the board.
// `!(x > min)` is meant: a NaN must fail every check, and it does not
// fail `x <= min`.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use core::fmt;
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// Marker to needle-tip offset measured on a CMM (thesis 4.6), mm, in M.
pub const NEEDLE_OFFSET_IN_MARKER_MM: [f64; 3] = [-82.52, -11.58, -38.32];

/// The 4 end-effector spheres in M, mm: symmetric about the z axis (the
/// end-effector's symmetry axis), in the plane x = 0, centroid at the
/// origin; spheres 0, 1 on the +z side, 0 and 3 on +y. The thesis gives no
/// layout; this one (80 x 60 mm, trapezoid so the order is unambiguous)
/// is the project's, used by the trials. Real hardware: measure it on the CMM.
pub const EE_SPHERES_IN_MARKER_MM: [[f64; 3]; 4] = [
    [0.0, 40.0, 30.0],
    [0.0, -40.0, 30.0],
    [0.0, -25.0, -30.0],
    [0.0, 25.0, -30.0],
];

/// Smallest in-plane extent / largest extent of the 4 spheres for a frame.
pub const MIN_SPHERE_SPREAD_RATIO: f64 = 0.05;

/// Why no frame was computed from spheres.
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub enum FrameError {
    /// A coordinate is not finite.
    NonFinite,
    /// Model and measured lists differ in length, or too few points.
    Count { given: usize, needed: usize },
    /// The spheres are (nearly) on a line or a point: no plane, no frame.
    Degenerate { spread_ratio: f64 },
}

impl fmt::Display for FrameError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::NonFinite => write!(f, "a sphere coordinate is not a finite number"),
            Self::Count { given, needed } => {
                write!(f, "{given} spheres given, {needed} needed (in the marker's order)")
            }
            Self::Degenerate { spread_ratio } => write!(
                f,
                "the spheres are (nearly) collinear (spread ratio {spread_ratio:.3}): check that every sphere was found"
            ),
        }
    }
}

impl std::error::Error for FrameError {}

/// `needle_in_marker`: the CMM offset, axes of NCS parallel to M (thesis
/// eq. 69: a pure translation).
pub fn needle_in_marker() -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::from(Vector3::from(NEEDLE_OFFSET_IN_MARKER_MM)),
        UnitQuaternion::identity(),
    )
}

/// The end-effector spheres in M.
pub fn ee_spheres_in_marker() -> [Vector3<f64>; 4] {
    EE_SPHERES_IN_MARKER_MM.map(Vector3::from)
}

/// M from the 4 measured spheres (in their layout order): origin at the
/// centroid, x the best-fit plane's normal, z the in-plane direction from
/// the middle of spheres 2, 3 to the middle of 0, 1, y = z x x, with x's
/// sign chosen so sphere 0 has y > 0 (as in [`EE_SPHERES_IN_MARKER_MM`]).
pub fn marker_frame_from_spheres(
    spheres: &[Vector3<f64>; 4],
) -> Result<Isometry3<f64>, FrameError> {
    if !spheres.iter().all(|p| p.iter().all(|v| v.is_finite())) {
        return Err(FrameError::NonFinite);
    }
    let c = spheres.iter().fold(Vector3::zeros(), |a, p| a + p) / 4.0;
    let scatter = spheres
        .iter()
        .fold(Matrix3::zeros(), |a, p| a + (p - c) * (p - c).transpose());
    let eig = scatter.symmetric_eigen();
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
    let (l_min, l_mid, l_max) = (
        eig.eigenvalues[order[0]],
        eig.eigenvalues[order[1]],
        eig.eigenvalues[order[2]],
    );
    let spread_ratio = (l_mid.max(0.0) / l_max.max(f64::MIN_POSITIVE)).sqrt();
    if !(l_max > 0.0 && spread_ratio >= MIN_SPHERE_SPREAD_RATIO && l_min.is_finite()) {
        return Err(FrameError::Degenerate { spread_ratio });
    }
    let mut x = eig.eigenvectors.column(order[0]).into_owned().normalize();
    let toward_top = (spheres[0] + spheres[1]) / 2.0 - (spheres[2] + spheres[3]) / 2.0;
    let z_in_plane = toward_top - x * x.dot(&toward_top);
    if !(z_in_plane.norm() > 1e-9 * l_max.sqrt()) {
        return Err(FrameError::Degenerate { spread_ratio: 0.0 });
    }
    let z = z_in_plane.normalize();
    let mut y = z.cross(&x);
    if y.dot(&(spheres[0] - c)) < 0.0 {
        x = -x;
        y = -y;
    }
    let r = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));
    Ok(Isometry3::from_parts(
        Translation3::from(c),
        UnitQuaternion::from_rotation_matrix(&r),
    ))
}

/// Least-squares rigid fit (Kabsch): the pose `frame_in_world` that best
/// maps `model` (points in the frame) onto `measured` (world).
pub fn fit_rigid(
    model: &[Vector3<f64>],
    measured: &[Vector3<f64>],
) -> Result<Isometry3<f64>, FrameError> {
    if model.len() != measured.len() || model.len() < 3 {
        return Err(FrameError::Count {
            given: measured.len(),
            needed: model.len().max(3),
        });
    }
    if !model
        .iter()
        .chain(measured)
        .all(|p| p.iter().all(|v| v.is_finite()))
    {
        return Err(FrameError::NonFinite);
    }
    let n = model.len() as f64;
    let cm = model.iter().fold(Vector3::zeros(), |a, p| a + p) / n;
    let cw = measured.iter().fold(Vector3::zeros(), |a, p| a + p) / n;
    let h = model
        .iter()
        .zip(measured)
        .fold(Matrix3::zeros(), |a, (m, w)| {
            a + (w - cw) * (m - cm).transpose()
        });
    let svd = h.svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Err(FrameError::Degenerate { spread_ratio: 0.0 });
    };
    let s = &svd.singular_values;
    let spread_ratio = s[1] / s[0].max(f64::MIN_POSITIVE);
    if !(s[0] > 0.0 && spread_ratio >= MIN_SPHERE_SPREAD_RATIO) {
        return Err(FrameError::Degenerate { spread_ratio });
    }
    let d = (u * v_t).determinant().signum();
    let r = u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * v_t;
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    let t = cw - rotation * cm;
    Ok(Isometry3::from_parts(Translation3::from(t), rotation))
}

/// Eqs. 70-73: a world point in RCS, through the needle frame seen in the
/// world (from the spheres) and the same frame in RCS (from the encoders).
pub fn world_point_in_rcs(
    needle_in_rcs: &Isometry3<f64>,
    needle_in_world: &Isometry3<f64>,
    point_in_world: &Vector3<f64>,
) -> Vector3<f64> {
    let p = nalgebra::Point3::from(*point_in_world);
    (needle_in_rcs * needle_in_world.inverse() * p).coords
}
