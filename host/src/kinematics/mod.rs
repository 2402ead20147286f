//! Navi-Robot mathematics: forward kinematics with the 36 geometric error
//! parameters, exact Jacobians, inverse kinematics, a generic DH chain (UR5),
//! kinematic calibration with a dataset generator, and needle targeting
//! (kinematics.md and workflows.md of the spec).
//!
//! Everything is a pure function over typed values: [`Pose`] values are named
//! after their frames (`tool_in_base`), joint angles are a [`JointVector`] in
//! rad, lengths are mm.
//!
//! - [`model`]: [`NaviModel`] (FK with dk1..dk36, the four-bar, the exact
//!   geometric Jacobian and the 6x36 identification Jacobian; rows are
//!   `[linear mm; angular rad]` in the base frame);
//! - [`ik`]: nominal closed form (every branch), Levenberg-Marquardt refinement
//!   on the calibrated model, 5-DoF needle alignment;
//! - [`dh`]: generic standard-DH chain, [`dh::UR5`];
//! - [`calibration`] and [`dataset`]: identification with rank detection, and
//!   the seeded thesis-like data generator;
//! - [`needle`]: the needle end-effector's six parameters dn1..dn6, their
//!   calibration with the arm fixed and the identifiability report;
//! - [`targeting`]: eqs. 69-79, entry/target to needle pose and joints, and
//!   the approach along the needle axis.
//!
//! ```
//! use navi::kinematics::{ik, JointLimits, JointVector, NaviModel};
//!
//! let model = NaviModel::nominal();
//! let q = JointVector([0.2, 0.3, -0.4, 0.1, 0.5, -0.2]);
//! let tool_in_base = model.tool_in_base(&q).unwrap();
//! let solutions = ik::solve(&model, &tool_in_base, &JointLimits::default(), &Default::default()).unwrap();
//! assert!(solutions.iter().any(|s| s.q_rad.0.iter().zip(q.0).all(|(a, b)| (a - b).abs() < 1e-6)));
//! ```

pub mod approach;
pub mod calibration;
pub mod dataset;
pub mod dh;
pub mod ik;
pub mod model;
pub mod needle;
pub mod targeting;
pub mod types;

pub use model::{four_bar, FourBar, KinematicsError, NaviModel, NominalGeometry, NAVI_GEOMETRY};
pub use needle::{NeedleParams, NEEDLE_PARAMS};
pub use types::{
    rotation_angle_rad, ErrorParams, JointLimits, JointVector, ParamKind, Pose, ERROR_PARAMS,
    JOINTS, PARAM_KINDS,
};
