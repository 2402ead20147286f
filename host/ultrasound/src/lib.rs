//! Ultrasound image processing for visual servoing (UR5 thesis 3.4): the
//! circle tracker (threshold, Gaussian smoothing, gradient magnitude, circle
//! Hough transform with a smoothed accumulator, cropping around the last
//! detection, constant-acceleration Kalman filter on the centre) and
//! synthetic B-mode-like sequences with their ground truth.
//!
//! Layers: [`image`] (pixels, PNG in/out) -> [`threshold`], [`gaussian`],
//! [`gradient`] (pure filters on slices) -> [`hough`] (one circle search) ->
//! [`kalman`] (the centre filter) -> [`tracker`] (the per-frame pipeline and
//! its track state, the API a servo loop calls: [`Tracker::process`] gives
//! the filtered centre). [`render`] makes test sequences with ground truth,
//! [`sequence`] reads PNG folders and runs the tracker over them.
#![forbid(unsafe_code)]

pub mod gaussian;
pub mod gradient;
pub mod hough;
pub mod image;
pub mod kalman;
pub mod render;
pub mod sequence;
pub mod threshold;
pub mod tracker;

pub use image::{GreyImage, ImageError, Rect};
pub use tracker::{FrameResult, NoDetection, ParamError, TrackState, Tracker, TrackerParams};
