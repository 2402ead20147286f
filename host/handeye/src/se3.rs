//! Small SO(3)/SE(3) helpers shared by the solvers: exponential and
//! logarithm maps, the projection of a 3x3 matrix onto SO(3) with the
//! determinant sign fixed, and conversions between `Isometry3` and a
//! rotation matrix plus translation.

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// `[v]x`, the cross-product matrix.
pub fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Rodrigues: the rotation by `|w|` rad about `w`.
pub fn exp_so3(w: &Vector3<f64>) -> Matrix3<f64> {
    Rotation3::new(*w).into_inner()
}

/// The rotation vector (axis times angle, rad) of a rotation matrix.
pub fn log_so3(r: &Matrix3<f64>) -> Vector3<f64> {
    // Via the quaternion (Shepperd's method): accurate at every angle,
    // including near pi where the trace formula loses digits.
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(*r));
    q.scaled_axis()
}

/// Angle of a rotation matrix, deg.
pub fn angle_deg(r: &Matrix3<f64>) -> f64 {
    log_so3(r).norm().to_degrees()
}

/// Inverse of the left Jacobian of SO(3) at `r`:
/// `Exp(a) Exp(r) = Exp(r + J_l^-1(r) a)` to first order in `a`.
pub fn left_jacobian_inv(r: &Vector3<f64>) -> Matrix3<f64> {
    let theta = r.norm();
    let k = skew(r);
    if theta < 1e-6 {
        return Matrix3::identity() - 0.5 * k + k * k / 12.0;
    }
    let c = 1.0 / (theta * theta) - (1.0 + theta.cos()) / (2.0 * theta * theta.sin());
    Matrix3::identity() - 0.5 * k + c * k * k
}

/// The rotation nearest to `m` (Frobenius norm) after fixing its sign by
/// the determinant (a solution vector is only known up to sign and scale:
/// `m` and `-m` span the same null space). `None` when `m` is (nearly)
/// singular or not finite, i.e. it carries no rotation.
pub fn project_to_so3(m: &Matrix3<f64>) -> Option<Matrix3<f64>> {
    if !m.iter().all(|x| x.is_finite()) {
        return None;
    }
    let det = m.determinant();
    if det.abs() < 1e-12 * m.norm().powi(3).max(f64::MIN_POSITIVE) {
        return None;
    }
    let m = if det < 0.0 { -m } else { *m };
    let svd = m.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let mut r = u * vt;
    if r.determinant() < 0.0 {
        // m had det > 0 but is far from a rotation (a reflection is nearer):
        // flip the axis of the smallest singular value.
        let mut u = u;
        let (imin, _) = svd
            .singular_values
            .iter()
            .enumerate()
            .min_by(|a, b| a.1.total_cmp(b.1))?;
        u.column_mut(imin).neg_mut();
        r = u * vt;
    }
    Some(r)
}

/// Rotation matrix and translation (mm) of a pose.
pub fn parts(p: &Isometry3<f64>) -> (Matrix3<f64>, Vector3<f64>) {
    (
        p.rotation.to_rotation_matrix().into_inner(),
        p.translation.vector,
    )
}

/// A pose from a rotation matrix (assumed orthonormal) and a translation.
pub fn from_parts(r: &Matrix3<f64>, t: &Vector3<f64>) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::from(*t),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(*r)),
    )
}

/// The pose as a row-major 4x4 homogeneous matrix (the JSON output form).
pub fn to_rows(p: &Isometry3<f64>) -> [[f64; 4]; 4] {
    let m = p.to_homogeneous();
    let mut out = [[0.0; 4]; 4];
    for (i, row) in out.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = m[(i, j)];
        }
    }
    out
}

/// Rotation angle (deg) and translation distance (mm) between two poses.
pub fn pose_distance(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
    let rot = a.rotation.angle_to(&b.rotation).to_degrees();
    let trans = (a.translation.vector - b.translation.vector).norm();
    (rot, trans)
}

/// Chordal mean of rotations (the projection of their sum onto SO(3)).
pub fn mean_rotation(rs: impl Iterator<Item = Matrix3<f64>>) -> Option<Matrix3<f64>> {
    let sum = rs.fold(Matrix3::zeros(), |acc, r| acc + r);
    project_to_so3(&sum)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_log_round_trip_and_projection_fixes_sign() {
        for w in [
            Vector3::new(0.1, -0.2, 0.3),
            Vector3::new(3.0, 0.1, 0.0),
            Vector3::new(0.0, 0.0, 1e-9),
        ] {
            let r = exp_so3(&w);
            assert!((log_so3(&r) - w).norm() < 1e-12);
            let p = project_to_so3(&(-2.5 * r)).unwrap();
            assert!((p - r).norm() < 1e-12);
        }
        assert!(project_to_so3(&Matrix3::zeros()).is_none());
    }

    #[test]
    fn left_jacobian_inverse_is_first_order_exact() {
        let r = Vector3::new(0.4, -0.7, 0.2);
        let a = Vector3::new(1e-6, 2e-6, -1e-6);
        let lhs = log_so3(&(exp_so3(&a) * exp_so3(&r)));
        let rhs = r + left_jacobian_inv(&r) * a;
        assert!((lhs - rhs).norm() < 1e-11, "{}", (lhs - rhs).norm());
    }
}
