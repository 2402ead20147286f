//! Needle targeting (thesis section 4.7, eqs. 69-79): from an entry point E
//! and a target T in robot coordinates (RCS) to the needle pose, insertion
//! depth, phi/theta adjustments and the joint angles on the calibrated model.

use super::ik::{self, IkError, IkOptions};
use super::model::{KinematicsError, NaviModel};
use super::types::{rot_x, rot_y, JointLimits, JointVector, Pose};
use core::fmt;
use nalgebra::Vector3;

/// Shortest entry-to-target path the needle guide can drive: below this the
/// needle direction is ill-defined and the guide cannot grip the needle.
pub const MIN_PATH_LENGTH_MM: f64 = 10.0;

/// A planned needle placement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NeedlePlan {
    /// Needle (tool) frame with the tip at E and +x along E->T (NCS convention).
    pub needle_in_rcs: Pose,
    /// Insertion depth |ET|.
    pub depth_mm: f64,
    /// Eq. 74: tip translation from the initial needle pose.
    pub translation_mm: Vector3<f64>,
    /// Eqs. 75-77: rotation about the initial NCS x axis, then about the NCS y axis.
    pub phi_rad: f64,
    pub theta_rad: f64,
    /// Free roll about the needle axis chosen for joint-limit margin.
    pub roll_rad: f64,
    /// Joint angles on the calibrated model.
    pub q_rad: JointVector,
    /// Predicted errors of the calibrated model at q (eq. 79 terms).
    pub entry_error_mm: f64,
    pub target_error_mm: f64,
    pub axis_error_deg: f64,
}

/// Why a needle path is refused.
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub enum TargetError {
    /// Entry and target too close together.
    PathTooShort { length_mm: f64, min_mm: f64 },
    /// A coordinate is not finite.
    NonFinite,
    /// The needle pose cannot be reached by the arm.
    Unreachable {
        position_error_mm: f64,
        rotation_error_deg: f64,
    },
    /// Reaching the pose needs a joint outside its limits (1-based joint).
    OutsideJointLimits {
        joint: usize,
        value_rad: f64,
        lower_rad: f64,
        upper_rad: f64,
    },
    /// The initial configuration has no pose.
    Kinematics(KinematicsError),
}

impl fmt::Display for TargetError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::PathTooShort { length_mm, min_mm } => write!(
                f,
                "entry-to-target path {length_mm:.3} mm is shorter than the needle guide's minimum {min_mm} mm"
            ),
            Self::NonFinite => write!(f, "entry or target coordinate is not a finite number"),
            Self::Unreachable {
                position_error_mm,
                rotation_error_deg,
            } => write!(
                f,
                "needle pose out of reach: best residual {position_error_mm:.3} mm, {rotation_error_deg:.3} deg"
            ),
            Self::OutsideJointLimits {
                joint,
                value_rad,
                lower_rad,
                upper_rad,
            } => write!(
                f,
                "needle pose needs q{joint} = {value_rad:.4} rad, beyond its limits [{lower_rad:.4}, {upper_rad:.4}] rad"
            ),
            Self::Kinematics(e) => write!(f, "{e}"),
        }
    }
}

impl std::error::Error for TargetError {}

impl From<IkError> for TargetError {
    fn from(e: IkError) -> Self {
        match e {
            IkError::Unreachable {
                position_error_mm,
                rotation_error_deg,
            } => Self::Unreachable {
                position_error_mm,
                rotation_error_deg,
            },
            IkError::OutsideJointLimits {
                joint,
                value_rad,
                lower_rad,
                upper_rad,
            } => Self::OutsideJointLimits {
                joint,
                value_rad,
                lower_rad,
                upper_rad,
            },
            IkError::Kinematics(k) => Self::Kinematics(k),
        }
    }
}

/// phi, theta of eqs. 75-77: `R_init Rx(phi) Ry(theta)` has its x axis along
/// `direction_in_needle` (unit, in initial NCS coordinates).
pub fn phi_theta(direction_in_needle: &Vector3<f64>) -> (f64, f64) {
    // Rx(phi) Ry(theta) x = (cos t, sin t sin phi, -sin t cos phi).
    let d = direction_in_needle;
    let theta = d.x.clamp(-1.0, 1.0).acos();
    let phi = if d.y.hypot(d.z) < 1e-12 {
        0.0
    } else {
        d.y.atan2(-d.z)
    };
    (phi, theta)
}

/// Plans the needle placement from entry `entry_mm` to `target_mm` (RCS),
/// starting from the configuration `initial_q`.
pub fn plan(
    model: &NaviModel,
    entry_mm: &Vector3<f64>,
    target_mm: &Vector3<f64>,
    initial_q: &JointVector,
    limits: &JointLimits,
    opts: &IkOptions,
) -> Result<NeedlePlan, TargetError> {
    if !(entry_mm
        .iter()
        .chain(target_mm.iter())
        .all(|v| v.is_finite()))
    {
        return Err(TargetError::NonFinite);
    }
    let path = target_mm - entry_mm;
    let depth_mm = path.norm();
    if depth_mm < MIN_PATH_LENGTH_MM {
        return Err(TargetError::PathTooShort {
            length_mm: depth_mm,
            min_mm: MIN_PATH_LENGTH_MM,
        });
    }
    let axis = path / depth_mm;
    let initial_needle_in_rcs = model
        .tool_in_base(initial_q)
        .map_err(TargetError::Kinematics)?;
    let translation_mm = entry_mm - initial_needle_in_rcs.translation_mm;
    let (phi_rad, theta_rad) = phi_theta(&(initial_needle_in_rcs.rotation.transpose() * axis));
    let adjusted = initial_needle_in_rcs.rotation * rot_x(phi_rad) * rot_y(theta_rad);
    let alignment = ik::align_needle(model, &adjusted, entry_mm, limits, opts)?;
    let q_rad = alignment.solution.q_rad;
    // Predicted errors (eq. 79 terms) from the calibrated model at q.
    let reached = model
        .tool_in_base(&q_rad)
        .map_err(TargetError::Kinematics)?;
    let reached_axis = reached.rotation.column(0).into_owned();
    let entry_error_mm = (reached.translation_mm - entry_mm).norm();
    let target_error_mm = (reached.translation_mm + reached_axis * depth_mm - target_mm).norm();
    let axis_error_deg = reached_axis.dot(&axis).clamp(-1.0, 1.0).acos().to_degrees();
    Ok(NeedlePlan {
        needle_in_rcs: alignment.tool_in_base,
        depth_mm,
        translation_mm,
        phi_rad,
        theta_rad,
        roll_rad: alignment.roll_rad,
        q_rad,
        entry_error_mm,
        target_error_mm,
        axis_error_deg,
    })
}
