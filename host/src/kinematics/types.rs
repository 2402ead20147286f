//! Typed values shared by every kinematics module: rigid poses, joint
//! vectors, the 36 error parameters and the joint limits.

use crate::arm_config::{ArmConfig, RAD_PER_COUNT};
use nalgebra::{Matrix3, Vector3};
use navi_protocol::limits::{deg_to_counts, DEFAULT_ANGLE_RANGES_DEG};

/// Number of joints of the Navi-Robot (and of the generic chains we test).
pub const JOINTS: usize = 6;
/// Number of geometric error parameters `dk1..dk36` (kinematics.md).
pub const ERROR_PARAMS: usize = 36;

/// A rigid transform `child_in_parent`: maps child coordinates to parent
/// coordinates. Name every value after its two frames (`tool_in_base`).
///
/// Hand-rolled 3x3 + translation instead of `Isometry3` so the forward
/// kinematics can post-multiply elementary rotations column by column.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub rotation: Matrix3<f64>,
    pub translation_mm: Vector3<f64>,
}

impl Default for Pose {
    fn default() -> Self {
        Self::IDENTITY
    }
}

impl Pose {
    pub const IDENTITY: Pose = Pose {
        rotation: Matrix3::new(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0),
        translation_mm: Vector3::new(0.0, 0.0, 0.0),
    };

    pub fn new(rotation: Matrix3<f64>, translation_mm: Vector3<f64>) -> Self {
        Self {
            rotation,
            translation_mm,
        }
    }

    /// `self * other` (composition: `a_in_b * c_in_a = c_in_b`).
    #[inline]
    pub fn then(&self, other: &Pose) -> Pose {
        Pose {
            rotation: self.rotation * other.rotation,
            translation_mm: self.translation_mm + self.rotation * other.translation_mm,
        }
    }

    /// The inverse transform (`b_in_a` from `a_in_b`).
    pub fn inverse(&self) -> Pose {
        let rt = self.rotation.transpose();
        Pose {
            rotation: rt,
            translation_mm: -(rt * self.translation_mm),
        }
    }

    /// Post-multiplies by `Rz(angle)` given as `(sin, cos)`: only the first two
    /// columns change, which is what makes the joint steps of the FK cheap.
    #[inline]
    pub fn rotate_z_sc(&mut self, s: f64, c: f64) {
        let x = self.rotation.column(0).into_owned();
        let y = self.rotation.column(1).into_owned();
        self.rotation.set_column(0, &(x * c + y * s));
        self.rotation.set_column(1, &(y * c - x * s));
    }

    /// Post-multiplies by `Dx(d)`.
    #[inline]
    pub fn translate_x(&mut self, d_mm: f64) {
        self.translation_mm += self.rotation.column(0) * d_mm;
    }

    /// Applies `p` (in this pose's child frame) and returns it in the parent frame.
    pub fn transform_point(&self, p_mm: &Vector3<f64>) -> Vector3<f64> {
        self.translation_mm + self.rotation * p_mm
    }

    /// Position distance and rotation angle between two poses.
    pub fn error_to(&self, other: &Pose) -> (f64, f64) {
        let dp = (self.translation_mm - other.translation_mm).norm();
        (
            dp,
            rotation_angle_rad(&(self.rotation.transpose() * other.rotation)),
        )
    }
}

/// Angle of a rotation matrix (rad, in [0, pi]); robust for tiny angles.
pub fn rotation_angle_rad(r: &Matrix3<f64>) -> f64 {
    rotation_log(r).norm()
}

/// The rotation vector (axis * angle, rad) of a rotation matrix.
///
/// Uses `atan2(|vee|, cos)` rather than `acos`, so angles of 1e-9 rad keep
/// full precision (finite-difference checks and IK convergence depend on it).
pub fn rotation_log(r: &Matrix3<f64>) -> Vector3<f64> {
    // vee of the skew part = axis * sin(angle).
    let v = Vector3::new(
        r[(2, 1)] - r[(1, 2)],
        r[(0, 2)] - r[(2, 0)],
        r[(1, 0)] - r[(0, 1)],
    ) * 0.5;
    let c = ((r.trace() - 1.0) * 0.5).clamp(-1.0, 1.0);
    let s = v.norm();
    if c > 0.0 && s <= 1e-6 {
        // Near identity: angle / sin(angle) = 1 + angle^2 / 6 with angle =
        // s to 1e-12 relative, without the atan2 (every converging IK
        // iteration ends here).
        return v * (1.0 + s * s / 6.0);
    }
    let angle = s.atan2(c);
    if s > 1e-6 {
        return v * (angle / s);
    }
    // Near a half turn: the axis from the symmetric part (1 - c) a a^T.
    let m = (r + r.transpose()) * 0.5 - Matrix3::identity() * c;
    let k = (0..3)
        .max_by(|&a, &b| m[(a, a)].total_cmp(&m[(b, b)]))
        .unwrap_or(0);
    let norm = (m[(k, k)] * (1.0 - c)).sqrt();
    if norm <= 0.0 {
        return Vector3::zeros();
    }
    let mut axis = m.column(k).into_owned() / norm * (1.0 - c);
    axis /= axis.norm();
    if axis.dot(&v) < 0.0 {
        axis = -axis;
    }
    axis * angle
}

/// Elementary rotations and translations of kinematics.md (`Rx, Ry, Rz, Dx, Dy, Dz`).
pub fn rot_x(t: f64) -> Matrix3<f64> {
    let (s, c) = t.sin_cos();
    Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c)
}
pub fn rot_y(t: f64) -> Matrix3<f64> {
    let (s, c) = t.sin_cos();
    Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c)
}
pub fn rot_z(t: f64) -> Matrix3<f64> {
    let (s, c) = t.sin_cos();
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}

/// Joint angles `q1..q6` in radians.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct JointVector(pub [f64; JOINTS]);

impl JointVector {
    pub const ZERO: JointVector = JointVector([0.0; JOINTS]);
    pub fn rad(&self) -> &[f64; JOINTS] {
        &self.0
    }
}

/// Wraps an angle to (-pi, pi].
pub fn wrap_angle_rad(a: f64) -> f64 {
    let two_pi = core::f64::consts::TAU;
    // Already wrapped (the common case in the IK): no fmod.
    if a > -core::f64::consts::PI && a <= core::f64::consts::PI {
        return a;
    }
    let mut w = a % two_pi;
    if w > core::f64::consts::PI {
        w -= two_pi;
    } else if w <= -core::f64::consts::PI {
        w += two_pi;
    }
    w
}

/// Physical kind of an error parameter, for scaling and for the generator.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ParamKind {
    /// Length in millimetres.
    LengthMm,
    /// Angle in radians.
    AngleRad,
}

/// Kind of `dk1..dk36` (index 0 = dk1), read off the chain in kinematics.md.
/// The one place that says which parameters are lengths.
pub const PARAM_KINDS: [ParamKind; ERROR_PARAMS] = {
    use ParamKind::{AngleRad as A, LengthMm as L};
    [
        A, L, L, A, // dk1..dk4: T_B0
        A, L, L, L, L, A, // dk5..dk10: four-bar (q1 offset, L1..L4, delta)
        A, L, L, A, // dk11..dk14: T_B1
        A, L, A, A, // dk15..dk18: T_12
        A, L, A, A, // dk19..dk22: T_23
        A, L, L, A, // dk23..dk26: T_34
        A, L, L, A, // dk27..dk30: T_45
        L, L, A, L, A, A, // dk31..dk36: T_5t
    ]
};

/// The 36 geometric error parameters, index 0 = dk1 (lengths mm, angles rad).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ErrorParams(pub [f64; ERROR_PARAMS]);

impl Default for ErrorParams {
    fn default() -> Self {
        Self::NOMINAL
    }
}

impl ErrorParams {
    /// All zero: the nominal geometry of Table 1.
    pub const NOMINAL: ErrorParams = ErrorParams([0.0; ERROR_PARAMS]);

    /// `dk<n>` with the spec's 1-based numbering (`None` outside 1..=36).
    pub fn dk(&self, n: usize) -> Option<f64> {
        n.checked_sub(1).and_then(|i| self.0.get(i).copied())
    }
}

/// Lower and upper limit of every joint (rad).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointLimits {
    pub lower_rad: [f64; JOINTS],
    pub upper_rad: [f64; JOINTS],
}

impl Default for JointLimits {
    fn default() -> Self {
        Self::NAVI_DEFAULT
    }
}

/// The default limits, rad, computed exactly as the joints compute theirs:
/// `navi_protocol::limits` degrees -> wire counts -> rad (so +180 deg is
/// 32767 counts, 0.0055 deg short of pi, and -180 deg is -32768 counts = -pi).
const fn default_limits_rad() -> JointLimits {
    let mut lower_rad = [0.0; JOINTS];
    let mut upper_rad = [0.0; JOINTS];
    let mut i = 0;
    while i < JOINTS {
        let r = DEFAULT_ANGLE_RANGES_DEG[i];
        lower_rad[i] = deg_to_counts(r.min_deg) as f64 * RAD_PER_COUNT;
        upper_rad[i] = deg_to_counts(r.max_deg) as f64 * RAD_PER_COUNT;
        i += 1;
    }
    JointLimits {
        lower_rad,
        upper_rad,
    }
}

impl JointLimits {
    /// The project defaults (kinematics.md "Joint limits"), from the same
    /// table and the same degree-to-count rounding as the joint firmware, so
    /// the planner never picks an angle a joint refuses. Equal to
    /// `JointLimits::from_arm_config(&ArmConfig::default())`.
    pub const NAVI_DEFAULT: JointLimits = default_limits_rad();

    /// The limits of an arm configuration (exactly its count limits, in rad).
    pub fn from_arm_config(config: &ArmConfig) -> JointLimits {
        let (lower_rad, upper_rad) = config.limits_rad();
        JointLimits {
            lower_rad,
            upper_rad,
        }
    }

    /// `q` with each revolute angle moved by a whole turn when that brings it
    /// into (or closer to) its joint's range: the closed form and the
    /// refinement return angles in (-pi, pi], but a joint whose range ends
    /// one count short of +pi reaches the same orientation at -pi.
    pub fn wrap_into(&self, q: &JointVector) -> JointVector {
        let tau = core::f64::consts::TAU;
        let mut out = *q;
        for (i, v) in out.0.iter_mut().enumerate() {
            let outside = |x: f64| (self.lower_rad[i] - x).max(x - self.upper_rad[i]).max(0.0);
            let mut best = *v;
            for cand in [*v - tau, *v + tau] {
                if outside(cand) < outside(best) {
                    best = cand;
                }
            }
            *v = best;
        }
        out
    }

    /// `q` clamped into the limits: for solutions within the rounding slack
    /// of [`JointLimits::violation`] so what is sent is inside, not on the
    /// wrong side of a limit by 1e-12 rad.
    pub fn clamp(&self, q: &JointVector) -> JointVector {
        let mut out = *q;
        for (i, v) in out.0.iter_mut().enumerate() {
            *v = v.clamp(self.lower_rad[i], self.upper_rad[i]);
        }
        out
    }

    /// First joint outside its limits, as `(joint index 0-based, value)`.
    pub fn violation(&self, q: &JointVector) -> Option<(usize, f64)> {
        // Tiny slack so a solution refined onto a limit is not refused for
        // rounding.
        self.violation_beyond(q, 1e-9)
    }

    /// First joint more than `slack_rad` outside its limits.
    pub fn violation_beyond(&self, q: &JointVector, slack_rad: f64) -> Option<(usize, f64)> {
        q.0.iter().enumerate().find_map(|(i, &v)| {
            (v < self.lower_rad[i] - slack_rad || v > self.upper_rad[i] + slack_rad)
                .then_some((i, v))
        })
    }

    /// Smallest distance to a limit over all joints, as a fraction of each
    /// joint's range (0 = on a limit, 0.5 = every joint centred; negative = outside).
    pub fn margin(&self, q: &JointVector) -> f64 {
        q.0.iter()
            .enumerate()
            .map(|(i, &v)| {
                let range = self.upper_rad[i] - self.lower_rad[i];
                (v - self.lower_rad[i]).min(self.upper_rad[i] - v) / range
            })
            .fold(f64::INFINITY, f64::min)
    }
}
