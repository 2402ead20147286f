//! A generic serial chain in standard Denavit-Hartenberg convention
//! (`T_{i-1,i} = Rz(theta_i) Dz(d_i) Dx(a_i) Rx(alpha_i)`), with forward
//! kinematics and the geometric Jacobian; the UR5 of the second thesis
//! (Table 2.1) as the reference instance.

use super::types::{rot_x, JointVector, Pose, JOINTS};
use nalgebra::{SMatrix, Vector3};

/// One standard-DH link.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DhLink {
    pub d_mm: f64,
    pub a_mm: f64,
    pub alpha_rad: f64,
    /// Constant added to the joint angle.
    pub theta_offset_rad: f64,
}

/// A six-joint revolute DH chain.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DhChain {
    pub links: [DhLink; JOINTS],
}

const fn link(d_mm: f64, a_mm: f64, alpha_rad: f64) -> DhLink {
    DhLink {
        d_mm,
        a_mm,
        alpha_rad,
        theta_offset_rad: 0.0,
    }
}

/// UR5, Table 2.1 of the second thesis (mm, rad).
pub const UR5: DhChain = DhChain {
    links: [
        link(89.16, 0.0, core::f64::consts::FRAC_PI_2),
        link(0.0, -425.00, 0.0),
        link(0.0, -392.25, 0.0),
        link(109.15, 0.0, core::f64::consts::FRAC_PI_2),
        link(94.65, 0.0, -core::f64::consts::FRAC_PI_2),
        link(82.30, 0.0, 0.0),
    ],
};

impl DhChain {
    /// `link_in_previous` of link `i` at joint angle `theta_rad`.
    pub fn link_transform(&self, i: usize, theta_rad: f64) -> Pose {
        let l = self.links[i.min(JOINTS - 1)];
        let mut t = Pose::IDENTITY;
        let (s, c) = (theta_rad + l.theta_offset_rad).sin_cos();
        t.rotate_z_sc(s, c);
        t.translation_mm.z += l.d_mm;
        t.translate_x(l.a_mm);
        t.rotation *= rot_x(l.alpha_rad);
        t
    }

    /// `flange_in_base`.
    pub fn flange_in_base(&self, q: &JointVector) -> Pose {
        (0..JOINTS).fold(Pose::IDENTITY, |t, i| {
            t.then(&self.link_transform(i, q.0[i]))
        })
    }

    /// Geometric Jacobian (rows: linear mm/rad, angular rad/rad; base frame).
    pub fn jacobian(&self, q: &JointVector) -> (Pose, SMatrix<f64, 6, JOINTS>) {
        let mut axes = [(Vector3::zeros(), Vector3::zeros()); JOINTS];
        let mut t = Pose::IDENTITY;
        for (i, axis) in axes.iter_mut().enumerate() {
            *axis = (t.rotation.column(2).into_owned(), t.translation_mm);
            t = t.then(&self.link_transform(i, q.0[i]));
        }
        let p = t.translation_mm;
        let mut jac = SMatrix::<f64, 6, JOINTS>::zeros();
        for (j, (z, o)) in axes.iter().enumerate() {
            jac.fixed_view_mut::<3, 1>(0, j)
                .copy_from(&z.cross(&(p - o)));
            jac.fixed_view_mut::<3, 1>(3, j).copy_from(z);
        }
        (t, jac)
    }
}
