//! C-arm calibration from one moving camera (thesis 4.3, eqs. 56-61): an
//! optical marker on the C-arm is tracked by the localizer; the calibration
//! board is fixed and known in the localizer. For each calibration image the
//! camera's pose relative to its marker is
//!
//! `m_T_Cf = inv(loc_T_m) loc_T_co inv(Cf_T_co)`            (eq. 56)
//!
//! i.e. `camera_in_marker = inv(marker_in_localizer) * board_in_localizer *
//! inv(board_in_camera)`. The N estimates are averaged: positions by the
//! mean, rotations by the sign-aligned normalised quaternion mean (eq. 60);
//! the spread is reported per coordinate (mean / max absolute deviation,
//! standard deviation, as the thesis's Table 4) and as rotation angles.
//!
//! With the calibration, any later marker reading gives the camera's pose
//! in the localizer and so its camera matrix ([`projection_in_world`]): two
//! such images are a stereo pair.
// `!(x > min)` is meant: a NaN must fail every check, and it does not
// fail `x <= min`.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use crate::dlt::ProjectionMatrix;
use crate::quat_mean::{mean_rotation, QuatMeanError};
use core::fmt;
use nalgebra::{Isometry3, Matrix3, Matrix3x4, Translation3, Vector3};

/// Fewest calibration images: one gives no spread and no averaging.
pub const MIN_CALIBRATION_IMAGES: usize = 2;

/// One calibration image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CalibrationView {
    /// `loc_T_m`: the C-arm marker in the localizer when the image was taken.
    pub marker_in_localizer: Isometry3<f64>,
    /// `Cf_T_co`: the board in the camera (the camera calibration's extrinsics
    /// of this image).
    pub board_in_camera: Isometry3<f64>,
}

/// Mean, largest and standard deviation of one error, the columns of the
/// thesis's Table 4.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct ErrorStats {
    /// Mean absolute deviation from the average.
    pub mean: f64,
    /// Largest absolute deviation.
    pub max: f64,
    /// Standard deviation (population).
    pub std: f64,
}

impl ErrorStats {
    /// Of signed deviations (from the mean): |.| for mean and max.
    pub fn of(deviations: &[f64]) -> Self {
        if deviations.is_empty() {
            return Self::default();
        }
        let n = deviations.len() as f64;
        let mean_signed = deviations.iter().sum::<f64>() / n;
        Self {
            mean: deviations.iter().map(|d| d.abs()).sum::<f64>() / n,
            max: deviations.iter().fold(0.0, |m: f64, d| m.max(d.abs())),
            std: (deviations
                .iter()
                .map(|d| (d - mean_signed).powi(2))
                .sum::<f64>()
                / n)
                .sqrt(),
        }
    }
}

/// The averaged calibration and its spread.
#[derive(Debug, Clone, PartialEq)]
pub struct CarmCalibration {
    /// `m_T_Cf` averaged.
    pub camera_in_marker: Isometry3<f64>,
    /// Eq. 56 for each image.
    pub per_image: Vec<Isometry3<f64>>,
    /// Spread of the positions along x, y, z of the marker frame, mm.
    pub position_error_mm: [ErrorStats; 3],
    /// Spread of the rotations: angle of each from the mean, deg (mean, max,
    /// and the RMS angle as `std`).
    pub rotation_error_deg: ErrorStats,
}

/// Why the C-arm was not calibrated.
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub enum CarmError {
    /// Fewer images than [`MIN_CALIBRATION_IMAGES`].
    TooFewImages { given: usize, min: usize },
    /// A pose has a non-finite entry (0-based image index).
    NonFinite { index: usize },
    /// The rotations have no mean.
    Rotation(QuatMeanError),
}

impl fmt::Display for CarmError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::TooFewImages { given, min } => write!(
                f,
                "C-arm calibration needs at least {min} images with their marker poses, got {given}; take more images while rotating the C-arm"
            ),
            Self::NonFinite { index } => write!(f, "calibration image {index}: a pose is not finite"),
            Self::Rotation(e) => write!(f, "C-arm calibration: {e}"),
        }
    }
}

impl std::error::Error for CarmError {}

fn finite(iso: &Isometry3<f64>) -> bool {
    iso.translation.vector.iter().all(|v| v.is_finite())
        && iso.rotation.coords.iter().all(|v| v.is_finite())
}

/// Eq. 56 for one image.
pub fn camera_in_marker_of(
    board_in_localizer: &Isometry3<f64>,
    view: &CalibrationView,
) -> Isometry3<f64> {
    view.marker_in_localizer.inverse() * board_in_localizer * view.board_in_camera.inverse()
}

/// Calibrates from N images of the board fixed at `board_in_localizer`.
pub fn calibrate(
    board_in_localizer: &Isometry3<f64>,
    views: &[CalibrationView],
) -> Result<CarmCalibration, CarmError> {
    if views.len() < MIN_CALIBRATION_IMAGES {
        return Err(CarmError::TooFewImages {
            given: views.len(),
            min: MIN_CALIBRATION_IMAGES,
        });
    }
    if !finite(board_in_localizer) {
        return Err(CarmError::NonFinite { index: 0 });
    }
    if let Some(index) = views
        .iter()
        .position(|v| !(finite(&v.marker_in_localizer) && finite(&v.board_in_camera)))
    {
        return Err(CarmError::NonFinite { index });
    }
    let per_image: Vec<Isometry3<f64>> = views
        .iter()
        .map(|v| camera_in_marker_of(board_in_localizer, v))
        .collect();
    let n = per_image.len() as f64;
    let position_mm = per_image
        .iter()
        .fold(Vector3::zeros(), |a, t| a + t.translation.vector)
        / n;
    let rotations: Vec<_> = per_image.iter().map(|t| t.rotation).collect();
    let rotation = mean_rotation(&rotations).map_err(CarmError::Rotation)?;
    let position_error_mm = [0, 1, 2].map(|axis| {
        let d: Vec<f64> = per_image
            .iter()
            .map(|t| t.translation.vector[axis] - position_mm[axis])
            .collect();
        ErrorStats::of(&d)
    });
    let angles: Vec<f64> = rotations
        .iter()
        .map(|r| r.angle_to(&rotation).to_degrees())
        .collect();
    let rms = (angles.iter().map(|a| a * a).sum::<f64>() / n).sqrt();
    let rotation_error_deg = ErrorStats {
        std: rms,
        ..ErrorStats::of(&angles)
    };
    Ok(CarmCalibration {
        camera_in_marker: Isometry3::from_parts(Translation3::from(position_mm), rotation),
        per_image,
        position_error_mm,
        rotation_error_deg,
    })
}

/// The camera matrix `K [R | t]` of a camera at `camera_in_world` (the
/// camera frame: z along the optical axis, x along the pixel rows).
pub fn projection_in_world(k: &Matrix3<f64>, camera_in_world: &Isometry3<f64>) -> ProjectionMatrix {
    let world_in_camera = camera_in_world.inverse();
    let mut rt = Matrix3x4::zeros();
    rt.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(world_in_camera.rotation.to_rotation_matrix().matrix());
    rt.set_column(3, &world_in_camera.translation.vector);
    k * rt
}

/// The camera in the localizer for a marker reading: `loc_T_m * m_T_Cf`.
pub fn camera_in_localizer(
    marker_in_localizer: &Isometry3<f64>,
    camera_in_marker: &Isometry3<f64>,
) -> Isometry3<f64> {
    marker_in_localizer * camera_in_marker
}
