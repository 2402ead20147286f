//! Ultrasound image processing for visual servoing (UR5 thesis 3.4): the
//! circle tracker (threshold, Gaussian smoothing, gradient magnitude, circle
//! Hough transform with a smoothed accumulator, cropping around the last
//! detection, constant-acceleration Kalman filter on the centre) and
//! synthetic B-mode-like sequences with their ground truth.
#![forbid(unsafe_code)]
