//! The Navi-Robot model of kinematics.md: four-bar, the error-parameter chain
//! (eqs. 2-17), the geometric Jacobian and the identification Jacobian.

use super::types::{rot_x, rot_y, ErrorParams, JointVector, Pose, ERROR_PARAMS, JOINTS};
use core::f64::consts::{FRAC_PI_2, PI};
use core::fmt;
use nalgebra::{Matrix3, SMatrix, Vector3};

/// Nominal geometry, Table 1 of the thesis (mm, rad). The one source of truth
/// for these numbers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NominalGeometry {
    pub d0_mm: f64,
    pub a0_mm: f64,
    pub l1_mm: f64,
    pub l2_mm: f64,
    pub l3_mm: f64,
    pub l4_mm: f64,
    pub a1_mm: f64,
    pub a2_mm: f64,
    pub a3_mm: f64,
    pub d4_mm: f64,
    pub a6_mm: f64,
    pub b6_mm: f64,
    pub c6_mm: f64,
    pub delta_rad: f64,
}

/// Table 1.
pub const NAVI_GEOMETRY: NominalGeometry = NominalGeometry {
    d0_mm: 670.0,
    a0_mm: 60.0,
    l1_mm: 400.0,
    l2_mm: 300.0,
    l3_mm: 400.0,
    l4_mm: 300.0,
    a1_mm: 300.0,
    a2_mm: 470.0,
    a3_mm: 470.0,
    d4_mm: 250.0,
    a6_mm: 70.0,
    b6_mm: 0.0,
    c6_mm: 60.0,
    delta_rad: 3.0 * PI / 2.0,
};

/// Why a configuration has no pose.
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub enum KinematicsError {
    /// The four-bar cannot close for this crank angle: the acos argument of
    /// eq. 4 left [-1, 1] (crank too far, or link errors too large).
    FourBarOpen { q1_rad: f64, acos_arg: f64 },
    /// A non-finite joint angle was given.
    NonFiniteJoint { joint: usize },
}

impl fmt::Display for KinematicsError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::FourBarOpen { q1_rad, acos_arg } => write!(
                f,
                "four-bar cannot close at q1 = {q1_rad:.6} rad (acos argument {acos_arg:.6} outside [-1, 1]): reduce q1 or check dk6..dk10"
            ),
            Self::NonFiniteJoint { joint } => {
                write!(f, "joint q{} is not a finite number", joint + 1)
            }
        }
    }
}

impl std::error::Error for KinematicsError {}

/// Solution of the four-bar (eqs. 2-5) with its partial derivatives.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FourBar {
    /// Coupler angle `beta` in frame 0 (rad).
    pub beta_rad: f64,
    /// d beta / d (q1', L1', L2', L3', L4', delta').
    pub d_beta: [f64; 6],
}

/// Solves eqs. 2-5 ('+' assembly mode) for primed values.
pub fn four_bar(
    q1p: f64,
    l1: f64,
    l2: f64,
    l3: f64,
    l4: f64,
    delta: f64,
) -> Result<FourBar, KinematicsError> {
    let (sq, cq) = q1p.sin_cos();
    let (sd, cd) = delta.sin_cos();
    let fy = l4 * sd - l1 * sq;
    let fx = l4 * cd - l1 * cq;
    let f2 = fx * fx + fy * fy;
    let f = f2.sqrt();
    let c = (l2 * l2 + f2 - l3 * l3) / (2.0 * f * l2);
    // NaN (degenerate f = 0) must be refused too, hence the explicit check.
    if c.is_nan() || c.abs() > 1.0 {
        return Err(KinematicsError::FourBarOpen {
            q1_rad: q1p,
            acos_arg: c,
        });
    }
    let xi = fy.atan2(fx);
    let theta = c.acos();
    // Partials in the order (q1', L1', L2', L3', L4', delta').
    let dfx = [l1 * sq, -cq, 0.0, 0.0, cd, -l4 * sd];
    let dfy = [-l1 * cq, -sq, 0.0, 0.0, sd, l4 * cd];
    let dc_df = 1.0 / (2.0 * l2) - (l2 * l2 - l3 * l3) / (2.0 * f2 * l2);
    let dc_dl2 = 1.0 / (2.0 * f) - (f2 - l3 * l3) / (2.0 * f * l2 * l2);
    let dc_dl3 = -l3 / (f * l2);
    // At c = +-1 the linkage is at a dead point and dtheta is unbounded; keep
    // it finite so Jacobians stay usable next to it.
    let s_theta = (1.0 - c * c).sqrt().max(1e-12);
    let mut d_beta = [0.0; 6];
    for i in 0..6 {
        let df = (fx * dfx[i] + fy * dfy[i]) / f;
        let dxi = (fx * dfy[i] - fy * dfx[i]) / f2;
        let mut dc = dc_df * df;
        if i == 2 {
            dc += dc_dl2;
        } else if i == 3 {
            dc += dc_dl3;
        }
        d_beta[i] = dxi - dc / s_theta;
    }
    Ok(FourBar {
        beta_rad: xi + theta,
        d_beta,
    })
}

/// One elementary transform of the chain.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Elem {
    Rx,
    Ry,
    Rz,
    Dx,
    Dy,
    Dz,
}

/// What an elementary transform's value depends on (for the identification Jacobian).
#[derive(Debug, Clone, Copy, PartialEq)]
enum Dep {
    /// Constant (or a joint only).
    None,
    /// `dk<index+1>` enters with coefficient 1.
    Dk(usize),
    /// The coupler rotation `beta - q1 - dk5`: depends on dk5..dk10 through the four-bar.
    Beta,
}

/// Elementary transforms in T_Bt (eqs. 6-17).
const CHAIN_LEN: usize = 35;

/// The Navi-Robot with one set of error parameters, with the constant parts of
/// the chain premultiplied so `tool_in_base` costs 7 sin/cos, one four-bar
/// solve and 8 small products.
#[derive(Debug, Clone, PartialEq)]
pub struct NaviModel {
    params: ErrorParams,
    geometry: NominalGeometry,
    /// T_B0.
    frame0_in_base: Pose,
    /// Primed four-bar values.
    l1p: f64,
    l2p: f64,
    l3p: f64,
    l4p: f64,
    deltap: f64,
    /// `L4' sin delta'`, `L4' cos delta'`: constant per model, kept so the
    /// FK does not recompute them.
    l4_sd: f64,
    l4_cd: f64,
    /// Dx(L2') T_B1: from the coupler rotation to the q2 rotation.
    frame1_in_coupler: Pose,
    /// Constant parts after the rotations of q2..q6.
    after_q: [Pose; 5],
    /// Offsets added to q1..q6 inside their Rz.
    joint_offset_rad: [f64; JOINTS],
}

fn pose_of(ops: &[(Elem, f64)]) -> Pose {
    let mut p = Pose::IDENTITY;
    for &(e, v) in ops {
        apply(&mut p, e, v);
    }
    p
}

fn apply(p: &mut Pose, e: Elem, v: f64) {
    match e {
        Elem::Rx => p.rotation *= rot_x(v),
        Elem::Ry => p.rotation *= rot_y(v),
        Elem::Rz => {
            let (s, c) = v.sin_cos();
            p.rotate_z_sc(s, c)
        }
        Elem::Dx => p.translation_mm += p.rotation.column(0) * v,
        Elem::Dy => p.translation_mm += p.rotation.column(1) * v,
        Elem::Dz => p.translation_mm += p.rotation.column(2) * v,
    }
}

fn local_axis(e: Elem) -> usize {
    match e {
        Elem::Rx | Elem::Dx => 0,
        Elem::Ry | Elem::Dy => 1,
        Elem::Rz | Elem::Dz => 2,
    }
}

impl Default for NaviModel {
    fn default() -> Self {
        Self::nominal()
    }
}

impl NaviModel {
    /// The nominal robot (all dk zero).
    pub fn nominal() -> Self {
        Self::new(&ErrorParams::NOMINAL)
    }

    /// The robot with error parameters `params`.
    pub fn new(params: &ErrorParams) -> Self {
        Self::with_geometry(NAVI_GEOMETRY, params)
    }

    pub fn with_geometry(geometry: NominalGeometry, params: &ErrorParams) -> Self {
        let k = &params.0;
        let g = &geometry;
        use Elem::*;
        let frame0_in_base = pose_of(&[
            (Rz, k[0]),
            (Dz, g.d0_mm + k[1]),
            (Dx, g.a0_mm + k[2]),
            (Rx, FRAC_PI_2 + k[3]),
        ]);
        let frame1_in_coupler = pose_of(&[
            (Dx, g.l2_mm + k[6]),
            (Rz, FRAC_PI_2 + k[10]),
            (Dz, k[11]),
            (Dx, g.a1_mm + k[12]),
            (Rx, -FRAC_PI_2 + k[13]),
        ]);
        let after_q = [
            pose_of(&[(Dx, g.a2_mm + k[15]), (Rx, k[16]), (Ry, k[17])]),
            pose_of(&[(Dx, g.a3_mm + k[19]), (Rx, k[20]), (Ry, k[21])]),
            pose_of(&[(Dz, -g.d4_mm + k[23]), (Dx, k[24]), (Rx, FRAC_PI_2 + k[25])]),
            pose_of(&[(Dz, k[27]), (Dx, k[28]), (Rx, -FRAC_PI_2 + k[29])]),
            pose_of(&[
                (Dz, g.c6_mm + k[30]),
                (Dy, g.b6_mm + k[31]),
                (Ry, 5.0 * PI / 4.0 + k[32]),
                (Dz, -g.a6_mm + k[33]),
                (Rx, k[34]),
                (Rz, k[35]),
            ]),
        ];
        NaviModel {
            params: *params,
            geometry,
            frame0_in_base,
            l1p: g.l1_mm + k[5],
            l2p: g.l2_mm + k[6],
            l3p: g.l3_mm + k[7],
            l4p: g.l4_mm + k[8],
            deltap: g.delta_rad + k[9],
            l4_sd: (g.l4_mm + k[8]) * (g.delta_rad + k[9]).sin(),
            l4_cd: (g.l4_mm + k[8]) * (g.delta_rad + k[9]).cos(),
            frame1_in_coupler,
            after_q,
            joint_offset_rad: [k[4], k[14], k[18], k[22], k[26] - FRAC_PI_2, 0.0],
        }
    }

    pub fn params(&self) -> &ErrorParams {
        &self.params
    }

    /// The farthest any tool position can lie from the base origin, mm: the
    /// sum of the chain's translations (triangle inequality, every joint
    /// angle allowed), 3050 mm nominally. A point beyond it is out of reach
    /// for every configuration; inputs are bounded against it.
    pub fn reach_mm(&self) -> f64 {
        self.frame0_in_base.translation_mm.norm()
            + self.l1p.abs()
            + self.frame1_in_coupler.translation_mm.norm()
            + self
                .after_q
                .iter()
                .map(|p| p.translation_mm.norm())
                .sum::<f64>()
    }

    pub fn geometry(&self) -> &NominalGeometry {
        &self.geometry
    }

    /// The four-bar at joint angle `q1_rad` (dk5 included).
    pub fn four_bar(&self, q1_rad: f64) -> Result<FourBar, KinematicsError> {
        four_bar(
            q1_rad + self.joint_offset_rad[0],
            self.l1p,
            self.l2p,
            self.l3p,
            self.l4p,
            self.deltap,
        )
    }

    /// Forward kinematics `T_Bt` (eq. 17).
    pub fn tool_in_base(&self, q: &JointVector) -> Result<Pose, KinematicsError> {
        self.walk(q, |_, _| {}).map(|(t, _)| t)
    }

    /// Walks the fast chain, calling `visit(joint, frame)` with the frame whose
    /// z axis is that joint's rotation axis (joint 0 = O1, 6 = hinge A).
    /// The four-bar for the FK and the geometric Jacobian: `(sin, cos)` of
    /// the coupler rotation `beta - q1'` and `d beta / d q1'`, from
    /// `(sin, cos)` of `q1'`, with no inverse trigonometry (same equations
    /// as [`four_bar`]: beta = xi + theta, expanded by the angle sum).
    #[inline(always)]
    fn coupler_sc(&self, q1p: f64, sq: f64, cq: f64) -> Result<(f64, f64, f64), KinematicsError> {
        let (l1, l2, l3) = (self.l1p, self.l2p, self.l3p);
        let fy = self.l4_sd - l1 * sq;
        let fx = self.l4_cd - l1 * cq;
        let f2 = fx * fx + fy * fy;
        let f = f2.sqrt();
        let c = (l2 * l2 + f2 - l3 * l3) / (2.0 * f * l2);
        if c.is_nan() || c.abs() > 1.0 {
            return Err(KinematicsError::FourBarOpen {
                q1_rad: q1p,
                acos_arg: c,
            });
        }
        let st = (1.0 - c * c).sqrt();
        let (sxi, cxi) = (fy / f, fx / f);
        // beta = xi + theta.
        let (sb, cb) = (sxi * c + cxi * st, cxi * c - sxi * st);
        // d beta / d q1' exactly as four_bar computes it.
        let (dfx, dfy) = (l1 * sq, -l1 * cq);
        let dc_df = 1.0 / (2.0 * l2) - (l2 * l2 - l3 * l3) / (2.0 * f2 * l2);
        let df = (fx * dfx + fy * dfy) / f;
        let dxi = (fx * dfy - fy * dfx) / f2;
        let d_beta_q1 = dxi - dc_df * df / st.max(1e-12);
        // beta - q1'.
        Ok((sb * cq - cb * sq, cb * cq + sb * sq, d_beta_q1))
    }

    /// Walks the chain, calling `visit` with each joint frame; returns the
    /// tool pose and `d beta / d q1'`.
    #[inline(always)]
    fn walk(
        &self,
        q: &JointVector,
        mut visit: impl FnMut(usize, &Pose),
    ) -> Result<(Pose, f64), KinematicsError> {
        if let Some(joint) = q.0.iter().position(|v| !v.is_finite()) {
            return Err(KinematicsError::NonFiniteJoint { joint });
        }
        let q1p = q.0[0] + self.joint_offset_rad[0];
        let (sq, cq) = q1p.sin_cos();
        let (s_coupler, c_coupler, d_beta_q1) = self.coupler_sc(q1p, sq, cq)?;
        let mut t = self.frame0_in_base;
        visit(0, &t);
        t.rotate_z_sc(sq, cq);
        t.translate_x(self.l1p);
        visit(6, &t);
        t.rotate_z_sc(s_coupler, c_coupler);
        t = t.then(&self.frame1_in_coupler);
        for j in 1..JOINTS {
            visit(j, &t);
            let (s, c) = (q.0[j] + self.joint_offset_rad[j]).sin_cos();
            t.rotate_z_sc(s, c);
            t = t.then(&self.after_q[j - 1]);
        }
        Ok((t, d_beta_q1))
    }

    /// Geometric Jacobian at `q`: rows 0-2 the tool-origin velocity (mm/rad),
    /// rows 3-5 the angular velocity (rad/rad), both in the base frame.
    /// Exact: the q1 column combines the rotations at O1 and A with the
    /// four-bar's analytic d beta / d q1.
    pub fn jacobian(&self, q: &JointVector) -> Result<(Pose, SMatrix<f64, 6, 6>), KinematicsError> {
        let mut axes = [(Vector3::zeros(), Vector3::zeros()); 7];
        let (tool, d_beta_q1) = self.walk(q, |j, f| {
            axes[j] = (f.rotation.column(2).into_owned(), f.translation_mm)
        })?;
        let p = tool.translation_mm;
        let mut jac = SMatrix::<f64, 6, 6>::zeros();
        let twist = |(z, o): (Vector3<f64>, Vector3<f64>)| (z.cross(&(p - o)), z);
        for j in 0..JOINTS {
            let (v, w) = twist(axes[j]);
            let (v, w) = if j == 0 {
                let (va, wa) = twist(axes[6]);
                let k = d_beta_q1 - 1.0;
                (v + va * k, w + wa * k)
            } else {
                (v, w)
            };
            jac.fixed_view_mut::<3, 1>(0, j).copy_from(&v);
            jac.fixed_view_mut::<3, 1>(3, j).copy_from(&w);
        }
        Ok((tool, jac))
    }

    /// The full chain as elementary transforms with their parameter dependency.
    fn elementary_chain(&self, q: &JointVector, beta: f64) -> [(Elem, f64, Dep); CHAIN_LEN] {
        use Dep::{Beta, Dk, None as N};
        use Elem::*;
        let k = &self.params.0;
        let g = &self.geometry;
        let q1p = q.0[0] + k[4];
        [
            (Rz, k[0], Dk(0)),
            (Dz, g.d0_mm + k[1], Dk(1)),
            (Dx, g.a0_mm + k[2], Dk(2)),
            (Rx, FRAC_PI_2 + k[3], Dk(3)),
            (Rz, q1p, Dk(4)),
            (Dx, self.l1p, Dk(5)),
            (Rz, beta - q1p, Beta),
            (Dx, self.l2p, Dk(6)),
            (Rz, FRAC_PI_2 + k[10], Dk(10)),
            (Dz, k[11], Dk(11)),
            (Dx, g.a1_mm + k[12], Dk(12)),
            (Rx, -FRAC_PI_2 + k[13], Dk(13)),
            (Rz, q.0[1] + k[14], Dk(14)),
            (Dx, g.a2_mm + k[15], Dk(15)),
            (Rx, k[16], Dk(16)),
            (Ry, k[17], Dk(17)),
            (Rz, q.0[2] + k[18], Dk(18)),
            (Dx, g.a3_mm + k[19], Dk(19)),
            (Rx, k[20], Dk(20)),
            (Ry, k[21], Dk(21)),
            (Rz, q.0[3] + k[22], Dk(22)),
            (Dz, -g.d4_mm + k[23], Dk(23)),
            (Dx, k[24], Dk(24)),
            (Rx, FRAC_PI_2 + k[25], Dk(25)),
            (Rz, q.0[4] - FRAC_PI_2 + k[26], Dk(26)),
            (Dz, k[27], Dk(27)),
            (Dx, k[28], Dk(28)),
            (Rx, -FRAC_PI_2 + k[29], Dk(29)),
            (Rz, q.0[5], N),
            (Dz, g.c6_mm + k[30], Dk(30)),
            (Dy, g.b6_mm + k[31], Dk(31)),
            (Ry, 5.0 * PI / 4.0 + k[32], Dk(32)),
            (Dz, -g.a6_mm + k[33], Dk(33)),
            (Rx, k[34], Dk(34)),
            (Rz, k[35], Dk(35)),
        ]
    }

    /// Forward kinematics by multiplying every elementary transform (slow;
    /// the independent oracle for [`Self::tool_in_base`]).
    pub fn tool_in_base_elementary(&self, q: &JointVector) -> Result<Pose, KinematicsError> {
        let fb = self.four_bar(q.0[0])?;
        let mut t = Pose::IDENTITY;
        for (e, v, _) in self.elementary_chain(q, fb.beta_rad) {
            apply(&mut t, e, v);
        }
        Ok(t)
    }

    /// Identification Jacobian: d(tool pose)/d(dk1..dk36), rows 0-2 the
    /// tool-origin displacement (mm per unit dk), rows 3-5 the small rotation
    /// (rad per unit dk) in the base frame. Columns in dk order.
    pub fn identification_jacobian(
        &self,
        q: &JointVector,
    ) -> Result<(Pose, SMatrix<f64, 6, ERROR_PARAMS>), KinematicsError> {
        let fb = self.four_bar(q.0[0])?;
        let chain = self.elementary_chain(q, fb.beta_rad);
        // First pass: frame (before each element) of every element with a dependency.
        let mut frames = [(Matrix3::<f64>::zeros(), Vector3::<f64>::zeros()); CHAIN_LEN];
        let mut t = Pose::IDENTITY;
        for (i, &(e, v, _)) in chain.iter().enumerate() {
            frames[i] = (t.rotation, t.translation_mm);
            apply(&mut t, e, v);
        }
        let p = t.translation_mm;
        let mut jac = SMatrix::<f64, 6, ERROR_PARAMS>::zeros();
        let mut add = |col: usize, v: Vector3<f64>, w: Vector3<f64>, k: f64| {
            let mut c = jac.fixed_view_mut::<6, 1>(0, col);
            for r in 0..3 {
                c[r] += v[r] * k;
                c[r + 3] += w[r] * k;
            }
        };
        for (i, &(e, _, dep)) in chain.iter().enumerate() {
            let (r, o) = frames[i];
            let axis = r.column(local_axis(e)).into_owned();
            let (v, w) = match e {
                Elem::Rx | Elem::Ry | Elem::Rz => (axis.cross(&(p - o)), axis),
                Elem::Dx | Elem::Dy | Elem::Dz => (axis, Vector3::zeros()),
            };
            match dep {
                Dep::None => {}
                Dep::Dk(col) => add(col, v, w, 1.0),
                Dep::Beta => {
                    // beta - q1' with q1' = q1 + dk5; beta(q1', L1', L2', L3', L4', delta').
                    add(4, v, w, fb.d_beta[0] - 1.0);
                    for (n, &d) in fb.d_beta.iter().enumerate().skip(1) {
                        add(4 + n, v, w, d);
                    }
                }
            }
        }
        Ok((t, jac))
    }
}
