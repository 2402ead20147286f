//! Host side of the Navi-Robot control stack: the `navi` library and CLI.
//!
//! Layers, bottom up:
//! - [`navi_protocol`] (re-exported as [`protocol`]): the wire formats;
//! - [`kinematics`]: the robot model, Jacobians, IK, calibration, targeting;
//! - [`link`]: the USB link client (handshake, retransmission, heartbeats);
//! - [`arm_config`]: the arm configuration file (per-joint limits, thresholds);
//! - [`arm`]: the arm logic (session, checked moves, modes, recovery) shared
//!   by the server, `navi demo` and the CLI;
//! - [`server`]: `navi serve`, the one process that owns the link, and its
//!   socket API (`host/docs/API.md`) with the client the CLI uses;
//! - [`igtl`]: OpenIGTLink codec and `navi igtl serve`, the bridge to 3D
//!   Slicer and other navigation software (`host/docs/IGTL.md`);
//! - [`web`]: `navi web`, the live view in a browser, attached to the server;
//! - [`report`]: `navi report`, HTML reports with SVG figures (calibration,
//!   trials, bus cycle, hand-eye);
//! - [`workflow`]: clinical workflows (CT-guided biopsy: touch probe, plan
//!   and place from CT coordinates);
//! - `cli`: the `navi` command-line tool, one module per command group.

pub use navi_protocol as protocol;

pub mod arm;
pub mod arm_config;
pub mod cli;
pub mod igtl;
pub mod kinematics;
pub mod link;
pub mod report;
pub mod server;
pub mod web;
pub mod workflow;
