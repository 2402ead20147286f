//! Host side of the Navi-Robot control stack: the `navi` library and CLI.
//!
//! Layers, bottom up:
//! - [`navi_protocol`] (re-exported as [`protocol`]): the wire formats;
//! - [`kinematics`]: the robot model, Jacobians, IK, calibration, targeting;
//! - [`link`]: the USB link client (handshake, retransmission, heartbeats);
//! - [`arm_config`]: the arm configuration file (per-joint limits, thresholds);
//! - `cli`: the `navi` command-line tool, one module per command group.

pub use navi_protocol as protocol;

pub mod arm_config;
pub mod cli;
pub mod kinematics;
pub mod link;
