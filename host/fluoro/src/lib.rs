//! Fluoroscopy geometry (chapters 3-4 of the Navi-Robot thesis): the camera
//! model with radial, tangential and thin-prism distortion, calibration from
//! images of a circle-grid board (Zhang initialisation, Levenberg-Marquardt,
//! control-point refinement), DLT from a 3D object, two-view geometry
//! (fundamental matrix, epipolar lines, triangulation) and the calibration of
//! a C-arm tracked by an optical localizer.
#![forbid(unsafe_code)]
pub mod carm;
pub mod dlt;
pub mod quat_mean;
pub mod stereo;
pub mod targeting;
pub mod trial;

pub mod camera;
pub mod distortion;

pub use camera::{Camera, CameraError};
pub use distortion::Distortion;
pub mod board;
pub mod calib;
pub mod circles;
pub mod eval;
pub mod grid;
pub mod image;
pub mod lm;
pub mod refine;
pub mod render;
pub mod zhang;
