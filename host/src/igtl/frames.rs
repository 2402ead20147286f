//! The coordinate frames the bridge converts between, in one place.
//! The arm works in its robot frame (RCS, mm); a CT and its registration are
//! in DICOM **LPS** (x to the patient's left, y posterior, z superior; the
//! registration file's `fixed_from_moving` is `rcs_from_ct`, CT in LPS);
//! 3D Slicer's scene is **RAS** (x right, y anterior, z superior). LPS and RAS
//! differ by the sign of x and y: [`ras_from_lps`] is the only place that
//! flip is written. The matrices on the wire are `f32` rows of the upper 3x4
//! of the homogeneous transform ([`Transform`]).

use nalgebra::{Matrix3, Matrix4, Vector3};

use super::codec::Transform;
use crate::kinematics::Pose;

/// RAS from LPS (also LPS from RAS: the flip is its own inverse):
/// `diag(-1, -1, 1, 1)`, a half turn about z, so still a rigid transform.
pub fn ras_from_lps() -> Matrix4<f64> {
    Matrix4::from_diagonal(&nalgebra::Vector4::new(-1.0, -1.0, 1.0, 1.0))
}

/// A point given in RAS (a Slicer markup) as DICOM LPS.
pub fn lps_from_ras_point(p_ras_mm: &Vector3<f64>) -> Vector3<f64> {
    let h = ras_from_lps() * p_ras_mm.push(1.0);
    Vector3::new(h.x, h.y, h.z)
}

/// A robot-frame pose (FK) as a homogeneous matrix.
pub fn pose_matrix(pose: &Pose) -> Matrix4<f64> {
    let mut m = Matrix4::identity();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(&pose.rotation);
    m.fixed_view_mut::<3, 1>(0, 3)
        .copy_from(&pose.translation_mm);
    m
}

/// `NeedleToImage`: the needle in Slicer's RAS image frame,
/// `ras_from_lps * inv(rcs_from_ct) * needle_in_rcs`.
pub fn needle_in_image_ras(
    rcs_from_ct: &nalgebra::Isometry3<f64>,
    needle_in_rcs: &Matrix4<f64>,
) -> Matrix4<f64> {
    ras_from_lps() * rcs_from_ct.inverse().to_homogeneous() * needle_in_rcs
}

/// The wire form of a rigid homogeneous transform.
pub fn to_wire(m: &Matrix4<f64>) -> Transform {
    let mut matrix = [[0f32; 4]; 3];
    for (r, row) in matrix.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = m[(r, c)] as f32;
        }
    }
    Transform { matrix }
}

/// Largest deviation from an orthonormal rotation a received TRANSFORM may
/// have (`f32` on the wire: a few ulps of 1 after the sender's arithmetic).
pub const RIGID_TOLERANCE: f64 = 1e-4;

/// Why a received TRANSFORM is not a pose.
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub enum NotRigid {
    /// An entry is NaN or infinite.
    NonFinite,
    /// The rotation part is off orthonormal by `off` (or a reflection).
    NotARotation { off: f64, det: f64 },
}

impl std::fmt::Display for NotRigid {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            NotRigid::NonFinite => write!(f, "the matrix has a NaN or infinite entry"),
            NotRigid::NotARotation { off, det } => write!(
                f,
                "the rotation part is not a rotation (off orthonormal by {off:.2e}, det {det:.4}); \
                 check the sender's tool calibration"
            ),
        }
    }
}

/// The rotation and translation (mm) of a received TRANSFORM, refused unless
/// it is rigid within [`RIGID_TOLERANCE`].
pub fn from_wire(t: &Transform) -> Result<(Matrix3<f64>, Vector3<f64>), NotRigid> {
    let m = &t.matrix;
    if m.iter().flatten().any(|v| !v.is_finite()) {
        return Err(NotRigid::NonFinite);
    }
    let r = Matrix3::from_fn(|i, j| f64::from(m[i][j]));
    let off = (r.transpose() * r - Matrix3::identity()).abs().max();
    let det = r.determinant();
    if off > RIGID_TOLERANCE || det < 0.0 {
        return Err(NotRigid::NotARotation { off, det });
    }
    let p = Vector3::new(f64::from(m[0][3]), f64::from(m[1][3]), f64::from(m[2][3]));
    Ok((r, p))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Isometry3, Translation3, UnitQuaternion};

    #[test]
    fn lps_and_ras_differ_by_the_sign_of_x_and_y() {
        let p = lps_from_ras_point(&Vector3::new(10.0, -20.0, 30.0));
        assert_eq!(p, Vector3::new(-10.0, 20.0, 30.0));
        assert_eq!(ras_from_lps() * ras_from_lps(), Matrix4::identity());
        assert_eq!(ras_from_lps().determinant(), 1.0);
    }

    #[test]
    fn needle_in_image_maps_the_tip_back_to_the_ct_point() {
        let rcs_from_ct = Isometry3::from_parts(
            Translation3::new(1500.0, -40.0, 200.0),
            UnitQuaternion::from_euler_angles(0.3, -0.2, 1.1),
        );
        let tip_ct_lps = Vector3::new(12.0, -7.0, 55.0);
        let tip_rcs = rcs_from_ct.transform_point(&tip_ct_lps.into()).coords;
        let mut needle = Matrix4::identity();
        needle.fixed_view_mut::<3, 1>(0, 3).copy_from(&tip_rcs);
        let img = needle_in_image_ras(&rcs_from_ct, &needle);
        let tip_ras = Vector3::new(img[(0, 3)], img[(1, 3)], img[(2, 3)]);
        assert!((lps_from_ras_point(&tip_ras) - tip_ct_lps).norm() < 1e-9);
    }

    #[test]
    fn a_received_matrix_must_be_rigid() {
        let mut t = to_wire(&Matrix4::identity());
        assert!(from_wire(&t).is_ok());
        t.matrix[0][0] = -1.0; // a reflection
        assert!(matches!(from_wire(&t), Err(NotRigid::NotARotation { .. })));
        t.matrix[0][0] = 2.0;
        assert!(matches!(from_wire(&t), Err(NotRigid::NotARotation { .. })));
        t.matrix[0][0] = f32::NAN;
        assert_eq!(from_wire(&t), Err(NotRigid::NonFinite));
    }
}
