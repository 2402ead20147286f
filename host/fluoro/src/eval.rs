//! Comparison of a calibrated camera with the ground truth of a render:
//! the numbers the tests, the OpenCV comparison and the README report.

use crate::board::{pose_from_array, Pattern};
use crate::camera::Camera;
use crate::render::project_board_point;
use serde::Serialize;

/// Errors of an estimate against the truth.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CameraErrors {
    /// `|fx - fx*|, |fy - fy*|, |cx - cx*|, |cy - cy*|`, pixels.
    pub fx_px: f64,
    pub fy_px: f64,
    pub cx_px: f64,
    pub cy_px: f64,
    /// RMS over a grid filling the image of the difference between the two
    /// distortion fields (observed pixel minus its undistorted pixel, each
    /// camera its own): the distortion as pixels, whatever coefficients
    /// carry it. A principal-point error shows here too, scaled by the
    /// field's gradient.
    pub distortion_field_rms_px: f64,
    /// RMS over every view and circle of the projection of the true board
    /// points through the estimated pose and camera vs the truth.
    pub projection_rms_px: f64,
    /// Worst pose errors over the views.
    pub max_translation_mm: f64,
    pub max_rotation_deg: f64,
}

/// RMS distortion-field difference (see [`CameraErrors::distortion_field_rms_px`]).
pub fn distortion_field_rms_px(est: &Camera, truth: &Camera) -> f64 {
    let (w, h) = (truth.image_size[0] as f64, truth.image_size[1] as f64);
    let (mut s, mut n) = (0.0, 0.0);
    for j in 0..=24 {
        for i in 0..=32 {
            let px = [i as f64 * (w - 1.0) / 32.0, j as f64 * (h - 1.0) / 24.0];
            let (Ok(a), Ok(b)) = (est.undistort_px(px), truth.undistort_px(px)) else {
                continue;
            };
            s += (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2);
            n += 1.0;
        }
    }
    if n == 0.0 {
        f64::NAN
    } else {
        (s / n).sqrt()
    }
}

/// All errors of an estimate whose `board_in_camera` matches the truth's views.
pub fn camera_errors(est: &Camera, truth: &Camera, pattern: &Pattern) -> CameraErrors {
    let (mut s, mut n) = (0.0, 0.0);
    let (mut dt_max, mut da_max) = (0.0f64, 0.0f64);
    for (pe, pt) in est.board_in_camera.iter().zip(&truth.board_in_camera) {
        let (pe, pt) = (pose_from_array(pe), pose_from_array(pt));
        dt_max = dt_max.max((pe.translation.vector - pt.translation.vector).norm());
        da_max = da_max.max(pe.rotation.angle_to(&pt.rotation).to_degrees());
        for p in pattern.points() {
            if let (Some(a), Some(b)) = (
                project_board_point(est, &pe, p),
                project_board_point(truth, &pt, p),
            ) {
                s += (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2);
                n += 1.0;
            }
        }
    }
    CameraErrors {
        fx_px: (est.K[0][0] - truth.K[0][0]).abs(),
        fy_px: (est.K[1][1] - truth.K[1][1]).abs(),
        cx_px: (est.K[0][2] - truth.K[0][2]).abs(),
        cy_px: (est.K[1][2] - truth.K[1][2]).abs(),
        distortion_field_rms_px: distortion_field_rms_px(est, truth),
        projection_rms_px: if n > 0.0 { (s / n).sqrt() } else { f64::NAN },
        max_translation_mm: dt_max,
        max_rotation_deg: da_max,
    }
}
