//! UR5 kinematics as pure functions: forward kinematics on the standard-DH
//! table of the second thesis (Table 2.1, the same table as
//! `navi::kinematics::dh::UR5`, cross-checked in `host/tests/ur5_dh.rs`),
//! the geometric Jacobian, and the closed-form inverse kinematics with all
//! eight branches (shoulder left/right x wrist flip/no flip x elbow up/down).
//!
//! Millimetres and radians throughout; the pose is the flange (tool0, no TCP
//! offset) in the DH base frame. Unreachable branches and joint-limit
//! violations are reported as [`IkError`]s, singularities as
//! [`Singularities`] on each solution: the solver never returns NaN.

use nalgebra::{Matrix3, Matrix6, Rotation3, Vector3, Vector6};
use std::f64::consts::{FRAC_PI_2, PI};

/// Number of joints.
pub const JOINTS: usize = 6;
/// DH offsets `d_i` (mm), Table 2.1.
pub const DH_D_MM: [f64; JOINTS] = [89.16, 0.0, 0.0, 109.15, 94.65, 82.30];
/// DH lengths `a_i` (mm), Table 2.1.
pub const DH_A_MM: [f64; JOINTS] = [0.0, -425.00, -392.25, 0.0, 0.0, 0.0];
/// DH twists `alpha_i` (rad), Table 2.1.
pub const DH_ALPHA_RAD: [f64; JOINTS] = [FRAC_PI_2, 0.0, 0.0, FRAC_PI_2, -FRAC_PI_2, 0.0];

const D1: f64 = DH_D_MM[0];
const A2: f64 = DH_A_MM[1];
const A3: f64 = DH_A_MM[2];
const D4: f64 = DH_D_MM[3];
const D5: f64 = DH_D_MM[4];
const D6: f64 = DH_D_MM[5];

/// |sin q5| below this: wrist singularity (axes 4 and 6 parallel) reported.
pub const WRIST_SINGULAR_SIN: f64 = 1e-3;
/// |sin q3| below this: elbow singularity (arm stretched or folded) reported.
pub const ELBOW_SINGULAR_SIN: f64 = 1e-3;
/// Horizontal distance (mm) of the wrist point (frame 5 origin) from the
/// base axis below this: shoulder singularity reported.
pub const SHOULDER_SINGULAR_MM: f64 = 1.0;
/// Slack (in cosine units, and mm for the shoulder cylinder) within which a
/// boundary pose is clamped onto the boundary instead of rejected.
const BOUNDARY_SLACK: f64 = 1e-10;

/// Rigid transform: a rotation and a translation in mm. Name instances by
/// their frames (`flange_in_base`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub rotation: Matrix3<f64>,
    pub translation_mm: Vector3<f64>,
}

impl Pose {
    pub const IDENTITY: Pose = Pose {
        rotation: Matrix3::new(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0),
        translation_mm: Vector3::new(0.0, 0.0, 0.0),
    };

    /// `self * other` (post-multiplication: `other` is in `self`'s frame).
    pub fn then(&self, other: &Pose) -> Pose {
        Pose {
            rotation: self.rotation * other.rotation,
            translation_mm: self.translation_mm + self.rotation * other.translation_mm,
        }
    }

    /// The inverse transform.
    pub fn inverse(&self) -> Pose {
        let rt = self.rotation.transpose();
        Pose {
            rotation: rt,
            translation_mm: -(rt * self.translation_mm),
        }
    }

    /// The UR controller's pose vector `[x, y, z, rx, ry, rz]` (metres, and
    /// the rotation vector in rad), as in `actual_TCP_pose` and `p[...]`.
    pub fn to_ur_vector(&self) -> [f64; 6] {
        let rv = rotation_vector(&self.rotation);
        let t = self.translation_mm / 1000.0;
        [t.x, t.y, t.z, rv.x, rv.y, rv.z]
    }

    /// Inverse of [`Pose::to_ur_vector`].
    pub fn from_ur_vector(v: &[f64; 6]) -> Pose {
        Pose {
            rotation: *Rotation3::new(Vector3::new(v[3], v[4], v[5])).matrix(),
            translation_mm: Vector3::new(v[0], v[1], v[2]) * 1000.0,
        }
    }

    /// Largest position difference (mm) and rotation angle (rad) to `other`.
    pub fn distance_to(&self, other: &Pose) -> (f64, f64) {
        let dp = (self.translation_mm - other.translation_mm).norm();
        let r = self.rotation.transpose() * other.rotation;
        let c = ((r.trace() - 1.0) / 2.0).clamp(-1.0, 1.0);
        // acos loses precision near 0: take the skew part's norm there.
        let s = Vector3::new(
            r[(2, 1)] - r[(1, 2)],
            r[(0, 2)] - r[(2, 0)],
            r[(1, 0)] - r[(0, 1)],
        )
        .norm()
            / 2.0;
        (dp, s.atan2(c))
    }
}

/// The rotation vector (axis times angle in [0, pi]) of a rotation matrix,
/// exact at and near 180 degrees too, where the skew part vanishes (a UR's
/// usual tool-down poses are there; nalgebra's `scaled_axis` returns zero).
pub fn rotation_vector(r: &Matrix3<f64>) -> Vector3<f64> {
    let c = ((r.trace() - 1.0) / 2.0).clamp(-1.0, 1.0);
    let skew = Vector3::new(
        r[(2, 1)] - r[(1, 2)],
        r[(0, 2)] - r[(2, 0)],
        r[(1, 0)] - r[(0, 1)],
    ) / 2.0;
    let s = skew.norm();
    let angle = s.atan2(c);
    if c > 0.0 {
        // Small to 90 degrees: the skew part is well conditioned.
        if s < 1e-300 {
            return Vector3::zeros();
        }
        return skew * (angle / s);
    }
    // Beyond 90 degrees: the axis from the symmetric part
    // (R + R^T)/2 - c I = (1 - c) a a^T, sign from the skew part.
    let sym = (r + r.transpose()) / 2.0 - Matrix3::identity() * c;
    let k = (0..3)
        .max_by(|&i, &j| sym[(i, i)].total_cmp(&sym[(j, j)]))
        .unwrap_or(0);
    let mut axis = sym.column(k).into_owned();
    let n = axis.norm();
    if n < 1e-300 {
        return Vector3::zeros();
    }
    axis /= n;
    if axis.dot(&skew) < 0.0 {
        axis = -axis;
    }
    axis * angle
}

/// `link_in_previous` of DH link `i` at joint angle `theta_rad`
/// (`Rz(theta) Dz(d) Dx(a) Rx(alpha)`).
pub fn link_transform(i: usize, theta_rad: f64) -> Pose {
    let i = i.min(JOINTS - 1);
    let (st, ct) = theta_rad.sin_cos();
    let (sa, ca) = DH_ALPHA_RAD[i].sin_cos();
    let a = DH_A_MM[i];
    Pose {
        rotation: Matrix3::new(ct, -st * ca, st * sa, st, ct * ca, -ct * sa, 0.0, sa, ca),
        translation_mm: Vector3::new(a * ct, a * st, DH_D_MM[i]),
    }
}

/// Forward kinematics: `flange_in_base` for joint angles `q_rad`.
pub fn flange_in_base(q_rad: &[f64; JOINTS]) -> Pose {
    (0..JOINTS).fold(Pose::IDENTITY, |t, i| t.then(&link_transform(i, q_rad[i])))
}

/// Geometric Jacobian in the base frame (rows 0-2: flange linear velocity in
/// mm/s per rad/s; rows 3-5: angular velocity), with the flange pose.
pub fn jacobian(q_rad: &[f64; JOINTS]) -> (Pose, Matrix6<f64>) {
    let mut axes = [(Vector3::zeros(), Vector3::zeros()); JOINTS];
    let mut t = Pose::IDENTITY;
    for (i, axis) in axes.iter_mut().enumerate() {
        *axis = (t.rotation.column(2).into_owned(), t.translation_mm);
        t = t.then(&link_transform(i, q_rad[i]));
    }
    let p = t.translation_mm;
    let mut jac = Matrix6::zeros();
    for (j, (z, o)) in axes.iter().enumerate() {
        jac.fixed_view_mut::<3, 1>(0, j)
            .copy_from(&z.cross(&(p - o)));
        jac.fixed_view_mut::<3, 1>(3, j).copy_from(z);
    }
    (t, jac)
}

/// Shoulder branch: sign taken in `q1 = psi + pi/2 +- acos(d4 / rho)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum Shoulder {
    /// `+acos`.
    Left,
    /// `-acos`.
    Right,
}

/// Wrist branch: sign of `q5` (`q5 = +-acos(...)`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum Wrist {
    /// `q5 >= 0`.
    NoFlip,
    /// `q5 < 0`.
    Flip,
}

/// Elbow branch: sign of `q3` (`q3 = +-acos(...)`; with the UR5's negative
/// `a2, a3`, `q3 > 0` bends the elbow up for the right shoulder).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum Elbow {
    /// `q3 >= 0`.
    Up,
    /// `q3 < 0`.
    Down,
}

/// One of the eight IK branches. `index()` = shoulder*4 + wrist*2 + elbow.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct Branch {
    pub shoulder: Shoulder,
    pub wrist: Wrist,
    pub elbow: Elbow,
}

impl Branch {
    /// All eight, in `index()` order.
    pub const ALL: [Branch; 8] = {
        let mut all = [Branch {
            shoulder: Shoulder::Left,
            wrist: Wrist::NoFlip,
            elbow: Elbow::Up,
        }; 8];
        let mut i = 0;
        while i < 8 {
            all[i] = Branch {
                shoulder: if i & 4 == 0 {
                    Shoulder::Left
                } else {
                    Shoulder::Right
                },
                wrist: if i & 2 == 0 {
                    Wrist::NoFlip
                } else {
                    Wrist::Flip
                },
                elbow: if i & 1 == 0 { Elbow::Up } else { Elbow::Down },
            };
            i += 1;
        }
        all
    };

    pub fn index(&self) -> usize {
        (self.shoulder as usize) * 4 + (self.wrist as usize) * 2 + self.elbow as usize
    }
}

/// Singularity measures of a joint configuration, with the flags they set.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Singularities {
    /// `|sin q5|`.
    pub wrist_sin: f64,
    /// `|sin q3|`.
    pub elbow_sin: f64,
    /// Horizontal distance of the wrist point from the base axis (mm):
    /// `|a2 c2 + a3 c23 + d5 s234|`.
    pub shoulder_mm: f64,
    pub wrist: bool,
    pub elbow: bool,
    pub shoulder: bool,
}

impl Singularities {
    /// Measures for joint angles `q_rad` (the Jacobian's determinant is
    /// `a2 a3 s3 s5 (a2 c2 + a3 c23 + d5 s234)` up to sign).
    pub fn of(q_rad: &[f64; JOINTS]) -> Self {
        let wrist_sin = q_rad[4].sin().abs();
        let elbow_sin = q_rad[2].sin().abs();
        let q23 = q_rad[1] + q_rad[2];
        let q234 = q23 + q_rad[3];
        let shoulder_mm = (A2 * q_rad[1].cos() + A3 * q23.cos() + D5 * q234.sin()).abs();
        Singularities {
            wrist_sin,
            elbow_sin,
            shoulder_mm,
            wrist: wrist_sin < WRIST_SINGULAR_SIN,
            elbow: elbow_sin < ELBOW_SINGULAR_SIN,
            shoulder: shoulder_mm < SHOULDER_SINGULAR_MM,
        }
    }

    pub fn any(&self) -> bool {
        self.wrist || self.elbow || self.shoulder
    }

    /// Words for a person: "wrist, elbow" or "none".
    pub fn describe(&self) -> String {
        let names: Vec<&str> = [
            (self.shoulder, "shoulder"),
            (self.elbow, "elbow"),
            (self.wrist, "wrist"),
        ]
        .iter()
        .filter(|(on, _)| *on)
        .map(|(_, n)| *n)
        .collect();
        if names.is_empty() {
            "none".into()
        } else {
            names.join(", ")
        }
    }
}

/// One IK solution.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct IkSolution {
    /// Joint angles, each in (-pi, pi].
    pub q_rad: [f64; JOINTS],
    pub branch: Branch,
    pub singularities: Singularities,
}

/// Why a branch (or a whole pose) has no solution.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
#[non_exhaustive]
pub enum IkError {
    /// The wrist point lies inside the cylinder of radius d4 around the
    /// base axis: no shoulder angle reaches it. Move the target outwards.
    InsideShoulderCylinder { rho_mm: f64, d4_mm: f64 },
    /// The wrist-centre distance is beyond |a2|+|a3| or below ||a2|-|a3||:
    /// out of reach for this shoulder/wrist branch.
    OutOfReach { cos_q3: f64 },
    /// A solution exists but joint `joint` (0-based) cannot be brought
    /// inside its limits by a 2 pi shift.
    JointLimit { joint: usize, q_rad: f64 },
    /// The pose contains a non-finite number.
    NotFinite,
}

impl core::fmt::Display for IkError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            IkError::InsideShoulderCylinder { rho_mm, d4_mm } => write!(
                f,
                "wrist point {rho_mm:.3} mm from the base axis, inside the {d4_mm} mm shoulder cylinder: move the target outwards"
            ),
            IkError::OutOfReach { cos_q3 } => write!(
                f,
                "wrist centre out of the arm's reach (cos q3 = {cos_q3:.6}): move the target closer or further"
            ),
            IkError::JointLimit { joint, q_rad } => write!(
                f,
                "joint {} would be at {:.2} deg, outside its limits: choose another branch or widen the limits",
                joint + 1,
                q_rad.to_degrees()
            ),
            IkError::NotFinite => write!(f, "pose contains NaN or infinity"),
        }
    }
}

impl std::error::Error for IkError {}

/// The eight branches' results, indexed by [`Branch::index`].
pub type IkBranches = [Result<IkSolution, IkError>; 8];

fn wrap(a: f64) -> f64 {
    // Into (-pi, pi]: one step suffices for the sums formed here (|a| < 5 pi).
    let mut a = a;
    while a > PI {
        a -= 2.0 * PI;
    }
    while a <= -PI {
        a += 2.0 * PI;
    }
    a
}

/// Closed-form IK of `flange_in_base`: all eight branches. `q6_ref_rad` is
/// taken for q6 when the wrist is exactly singular (q6 and q4 then only
/// matter through their sum; the solution is still exact).
pub fn inverse(flange_in_base: &Pose, q6_ref_rad: f64) -> IkBranches {
    let r = &flange_in_base.rotation;
    let p = flange_in_base.translation_mm;
    if !(r.iter().all(|v| v.is_finite()) && p.iter().all(|v| v.is_finite())) {
        return [Err(IkError::NotFinite); 8];
    }
    let x6 = Vector3::new(r[(0, 0)], r[(1, 0)], r[(2, 0)]);
    let y6 = Vector3::new(r[(0, 1)], r[(1, 1)], r[(2, 1)]);
    let z6 = Vector3::new(r[(0, 2)], r[(1, 2)], r[(2, 2)]);
    // Wrist point: frame 5's origin, d6 back along the flange axis.
    let o5 = p - z6 * D6;
    let rho = o5.x.hypot(o5.y);
    if rho < D4 - BOUNDARY_SLACK {
        return [Err(IkError::InsideShoulderCylinder {
            rho_mm: rho,
            d4_mm: D4,
        }); 8];
    }
    let phi = (D4 / rho).min(1.0).acos();
    let shoulder_mm = (rho * rho - D4 * D4).max(0.0).sqrt();
    let psi = o5.y.atan2(o5.x);
    let mut out: IkBranches = [Err(IkError::NotFinite); 8];
    for (si, shoulder_sign) in [(0usize, 1.0f64), (1, -1.0)] {
        let q1 = psi + FRAC_PI_2 + shoulder_sign * phi;
        let (s1, c1) = q1.sin_cos();
        // n = (s1, -c1, 0): the normal of the arm plane (z1 = z2 = z3 = y4).
        let c5 = (s1 * z6.x - c1 * z6.y).clamp(-1.0, 1.0);
        let q5_abs = c5.acos();
        let nx6 = s1 * x6.x - c1 * x6.y; // = s5 c6
        let ny6 = s1 * y6.x - c1 * y6.y; // = -s5 s6
        for (wi, wrist_sign) in [(0usize, 1.0f64), (1, -1.0)] {
            let q5 = wrist_sign * q5_abs;
            // sin(+-acos(c5)) without another sine.
            let s5 = wrist_sign * (1.0 - c5 * c5).max(0.0).sqrt();
            let h6 = nx6.hypot(ny6);
            let (q6, s6, c6) = if h6 < 1e-12 {
                let (s, c) = q6_ref_rad.sin_cos();
                (q6_ref_rad, s, c)
            } else {
                // atan2(-ny6 / s5, nx6 / s5) without the division; its sine
                // and cosine by normalisation.
                let (y, x) = (-ny6 * wrist_sign, nx6 * wrist_sign);
                (y.atan2(x), y / h6, x / h6)
            };
            // y5 = s6 x6 + c6 y6 = -z4; frame 4's origin is d5 back along z4.
            let y5 = x6 * s6 + y6 * c6;
            let o4 = o5 + y5 * D5;
            let px = c1 * o4.x + s1 * o4.y;
            let py = o4.z - D1;
            // x4 = c5 x5 - s5 z5, x5 = c6 x6 - s6 y6: its angle in the arm plane is q2+q3+q4.
            let x4 = (x6 * c6 - y6 * s6) * c5 - z6 * s5;
            let q234 = x4.z.atan2(c1 * x4.x + s1 * x4.y);
            let c3 = (px * px + py * py - A2 * A2 - A3 * A3) / (2.0 * A2 * A3);
            if c3.abs() > 1.0 + BOUNDARY_SLACK {
                for ei in 0..2 {
                    out[si * 4 + wi * 2 + ei] = Err(IkError::OutOfReach { cos_q3: c3 });
                }
                continue;
            }
            let c3 = c3.clamp(-1.0, 1.0);
            let q3_abs = c3.acos();
            let s3_abs = (1.0 - c3 * c3).max(0.0).sqrt();
            let wrist_dir = py.atan2(px);
            for (ei, elbow_sign) in [(0usize, 1.0f64), (1, -1.0)] {
                let q3 = elbow_sign * q3_abs;
                let s3 = elbow_sign * s3_abs;
                let q2 = wrist_dir - (A3 * s3).atan2(A2 + A3 * c3);
                let q4 = q234 - q2 - q3;
                let q_rad = [wrap(q1), wrap(q2), q3, wrap(q4), q5, wrap(q6)];
                let idx = si * 4 + wi * 2 + ei;
                // The measures from quantities at hand (no further trig):
                // the wrist point's horizontal reach is sqrt(rho^2 - d4^2).
                let (wrist_sin, elbow_sin) = (s5.abs(), s3.abs());
                out[idx] = Ok(IkSolution {
                    q_rad,
                    branch: Branch::ALL[idx],
                    singularities: Singularities {
                        wrist_sin,
                        elbow_sin,
                        shoulder_mm,
                        wrist: wrist_sin < WRIST_SINGULAR_SIN,
                        elbow: elbow_sin < ELBOW_SINGULAR_SIN,
                        shoulder: shoulder_mm < SHOULDER_SINGULAR_MM,
                    },
                });
            }
        }
    }
    out
}

/// Joint limits (rad). The UR5's are +-360 deg on every joint.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct JointLimits {
    pub lower_rad: [f64; JOINTS],
    pub upper_rad: [f64; JOINTS],
}

impl Default for JointLimits {
    fn default() -> Self {
        JointLimits {
            lower_rad: [-2.0 * PI; JOINTS],
            upper_rad: [2.0 * PI; JOINTS],
        }
    }
}

impl JointLimits {
    /// The first joint outside the limits.
    pub fn check(&self, q_rad: &[f64; JOINTS]) -> Result<(), IkError> {
        for (j, &v) in q_rad.iter().enumerate() {
            if !(self.lower_rad[j]..=self.upper_rad[j]).contains(&v) {
                return Err(IkError::JointLimit { joint: j, q_rad: v });
            }
        }
        Ok(())
    }
}

/// The solution of `solution` closest to `q_ref_rad` joint by joint (each
/// joint shifted by a multiple of 2 pi), within `limits`.
pub fn shift_near(
    solution: &[f64; JOINTS],
    q_ref_rad: &[f64; JOINTS],
    limits: &JointLimits,
) -> Result<[f64; JOINTS], IkError> {
    let mut q = *solution;
    for j in 0..JOINTS {
        let k = ((q_ref_rad[j] - q[j]) / (2.0 * PI)).round();
        let mut best: Option<f64> = None;
        for dk in [-1.0, 0.0, 1.0] {
            let v = q[j] + (k + dk) * 2.0 * PI;
            if (limits.lower_rad[j]..=limits.upper_rad[j]).contains(&v)
                && best.is_none_or(|b| (v - q_ref_rad[j]).abs() < (b - q_ref_rad[j]).abs())
            {
                best = Some(v);
            }
        }
        q[j] = best.ok_or(IkError::JointLimit {
            joint: j,
            q_rad: solution[j],
        })?;
    }
    Ok(q)
}

/// IK nearest to `q_ref_rad` (sum of squared joint differences) among all
/// branches, each shifted into `limits`; the error of the first branch when
/// none is admissible.
pub fn inverse_nearest(
    flange_in_base: &Pose,
    q_ref_rad: &[f64; JOINTS],
    limits: &JointLimits,
) -> Result<IkSolution, IkError> {
    let mut best: Option<(f64, IkSolution)> = None;
    let mut first_err = None;
    for res in inverse(flange_in_base, q_ref_rad[5]) {
        match res.and_then(|s| {
            shift_near(&s.q_rad, q_ref_rad, limits).map(|q| IkSolution { q_rad: q, ..s })
        }) {
            Ok(s) => {
                let d: f64 = (0..JOINTS)
                    .map(|j| (s.q_rad[j] - q_ref_rad[j]).powi(2))
                    .sum();
                if best.is_none_or(|(b, _)| d < b) {
                    best = Some((d, s));
                }
            }
            Err(e) => {
                first_err.get_or_insert(e);
            }
        }
    }
    best.map(|(_, s)| s)
        .ok_or(first_err.unwrap_or(IkError::NotFinite))
}

/// A spatial velocity in the base frame: flange linear velocity (mm/s) and
/// angular velocity (rad/s).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Twist {
    pub linear_mm_s: [f64; 3],
    pub angular_rad_s: [f64; 3],
}

impl Twist {
    pub fn as_vector(&self) -> Vector6<f64> {
        let (l, a) = (self.linear_mm_s, self.angular_rad_s);
        Vector6::new(l[0], l[1], l[2], a[0], a[1], a[2])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lcg(seed: &mut u64) -> f64 {
        *seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (*seed >> 11) as f64 / (1u64 << 53) as f64
    }

    #[test]
    fn zero_configuration_matches_the_dh_table() {
        // q = 0: the arm lies along -x: x = a2 + a3, y = -(d4 + d6), z = d1 - d5.
        let t = flange_in_base(&[0.0; 6]);
        let want = Vector3::new(A2 + A3, -(D4 + D6), D1 - D5);
        assert!((t.translation_mm - want).norm() < 1e-12, "{t:?}");
    }

    #[test]
    fn every_branch_reproduces_the_pose() {
        let mut seed = 11;
        for _ in 0..500 {
            let q: [f64; 6] = core::array::from_fn(|_| (lcg(&mut seed) * 2.0 - 1.0) * PI);
            let pose = flange_in_base(&q);
            let sols = inverse(&pose, q[5]);
            let mut found_original = false;
            for s in sols.iter().flatten() {
                let (dp, dr) = flange_in_base(&s.q_rad).distance_to(&pose);
                assert!(dp < 1e-9 && dr < 1e-9, "{dp} {dr} {s:?}");
                let m = Singularities::of(&s.q_rad);
                assert!((m.shoulder_mm - s.singularities.shoulder_mm).abs() < 1e-6);
                assert!((m.wrist_sin - s.singularities.wrist_sin).abs() < 1e-9);
                assert!((m.elbow_sin - s.singularities.elbow_sin).abs() < 1e-9);
                let diff: f64 = (0..6).map(|j| wrap(s.q_rad[j] - q[j]).abs()).sum();
                found_original |= diff < 1e-7;
            }
            assert!(found_original, "original q not among the branches: {q:?}");
        }
    }

    #[test]
    fn wrist_singularity_is_reported_with_an_exact_solution() {
        let q = [0.3, -1.2, 1.0, 0.4, 0.0, 0.7];
        let pose = flange_in_base(&q);
        let sols = inverse(&pose, 0.2);
        // The original shoulder's two wrist branches both have q5 = 0.
        assert!(
            sols.iter()
                .flatten()
                .filter(|s| s.singularities.wrist)
                .count()
                >= 2
        );
        for s in sols.iter().flatten() {
            assert!(s.q_rad.iter().all(|v| v.is_finite()));
            let (dp, dr) = flange_in_base(&s.q_rad).distance_to(&pose);
            assert!(dp < 1e-9 && dr < 1e-9);
        }
    }

    #[test]
    fn elbow_and_shoulder_singularities_are_reported() {
        // Stretched arm: q3 = 0.
        let q = [0.1, -0.7, 0.0, -1.0, 1.0, 0.3];
        let sols = inverse(&flange_in_base(&q), 0.0);
        assert!(sols.iter().flatten().any(|s| s.singularities.elbow));
        // Wrist point on the base axis's cylinder: a2 c2 + a3 c23 + d5 s234 = 0.
        let q2: f64 = -1.57;
        let q3: f64 = 0.1;
        // Solve s234 for zero horizontal reach.
        let s234 = -(A2 * q2.cos() + A3 * (q2 + q3).cos()) / D5;
        assert!(s234.abs() <= 1.0);
        let q4 = s234.asin() - q2 - q3;
        let q = [0.2, q2, q3, q4, 1.0, 0.5];
        let s = Singularities::of(&q);
        assert!(s.shoulder, "{s:?}");
        for sol in inverse(&flange_in_base(&q), 0.0).iter().flatten() {
            assert!(sol.q_rad.iter().all(|v| v.is_finite()));
            let (dp, _) = flange_in_base(&sol.q_rad).distance_to(&flange_in_base(&q));
            assert!(dp < 1e-6, "{dp}");
        }
    }

    #[test]
    fn unreachable_poses_are_errors_not_nan() {
        let mut pose = flange_in_base(&[0.0; 6]);
        pose.translation_mm = Vector3::new(2000.0, 0.0, 0.0);
        assert!(inverse(&pose, 0.0)
            .iter()
            .all(|r| matches!(r, Err(IkError::OutOfReach { .. }))));
        pose.translation_mm = Vector3::new(0.0, 0.0, 300.0);
        pose.rotation = Matrix3::identity();
        assert!(inverse(&pose, 0.0)
            .iter()
            .all(|r| matches!(r, Err(IkError::InsideShoulderCylinder { .. }))));
        pose.translation_mm.x = f64::NAN;
        assert!(inverse(&pose, 0.0)
            .iter()
            .all(|r| matches!(r, Err(IkError::NotFinite))));
    }

    #[test]
    fn limits_and_nearest() {
        let q = [0.5, -1.0, 1.2, -0.3, 0.8, 3.0];
        let pose = flange_in_base(&q);
        let reference = [0.5, -1.0, 1.2, -0.3, 0.8, 3.0 - 2.0 * PI];
        let s = inverse_nearest(&pose, &reference, &JointLimits::default()).unwrap();
        assert!((s.q_rad[5] - (3.0 - 2.0 * PI)).abs() < 1e-9, "{s:?}");
        let mut tight = JointLimits::default();
        tight.upper_rad[0] = 0.1;
        tight.lower_rad[0] = -0.1;
        let err = inverse_nearest(&pose, &q, &tight);
        // Some branch may still fit by its other shoulder; q1 = 0.5 may not.
        if let Ok(s) = err {
            assert!(s.q_rad[0].abs() <= 0.1);
        }
        assert!(matches!(
            tight.check(&q),
            Err(IkError::JointLimit { joint: 0, .. })
        ));
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let q = [0.3, -1.1, 1.4, -0.6, 0.9, 0.2];
        let (_, j) = jacobian(&q);
        let h = 1e-6;
        for k in 0..6 {
            let mut qp = q;
            qp[k] += h;
            let mut qm = q;
            qm[k] -= h;
            let (tp, tm) = (flange_in_base(&qp), flange_in_base(&qm));
            let dv = (tp.translation_mm - tm.translation_mm) / (2.0 * h);
            for r in 0..3 {
                assert!((j[(r, k)] - dv[r]).abs() < 1e-5, "{k} {r}");
            }
        }
    }

    #[test]
    fn ur_vector_round_trip() {
        let h = FRAC_PI_2;
        // The home pose is a 180 degree rotation: the skew part is zero there.
        for q in [
            [0.3, -1.1, 1.4, -0.6, 0.9, 0.2],
            [0.0, -h, h, -h, -h, 0.0],
            [0.0, -h, h, -h, -h, 1e-9],
            [0.1, -1.0, 1.0, -1.0, -1.2, 3.0],
        ] {
            let pose = flange_in_base(&q);
            let back = Pose::from_ur_vector(&pose.to_ur_vector());
            let (dp, dr) = back.distance_to(&pose);
            assert!(dp < 1e-9 && dr < 1e-9, "{q:?}: {dp} {dr}");
        }
        let mut seed = 5;
        for _ in 0..2000 {
            let v = Vector3::new(
                lcg(&mut seed) - 0.5,
                lcg(&mut seed) - 0.5,
                lcg(&mut seed) - 0.5,
            );
            let rv = v.normalize() * (lcg(&mut seed) * PI);
            let back = rotation_vector(Rotation3::new(rv).matrix());
            assert!((back - rv).norm() < 1e-9, "{rv} {back}");
        }
    }
}
