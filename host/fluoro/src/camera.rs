//! The calibrated camera (thesis eq. 62 with the distortion of eqs. 63-65)
//! and its file: what `navi fluoro calibrate --out cam.json` writes and every
//! later step (DLT check, two-view geometry, C-arm calibration) reads.
//!
//! Pixels: `u` right, `v` down, the centre of the top-left pixel is `(0, 0)`.
//! "Ideal" pixels are the undistorted pinhole projection `K [x, y, 1]` of the
//! normalised point; "observed" pixels are `K [x', y', 1]` of its distorted
//! point (what the image shows).

use crate::distortion::Distortion;
use nalgebra::{Matrix3, Matrix3x4, Matrix4};
use serde::{Deserialize, Serialize};
use std::fmt;
use std::path::Path;

/// A camera: intrinsics, distortion, and what the calibration measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[allow(non_snake_case)]
pub struct Camera {
    /// `[width, height]` in pixels of the calibration images.
    pub image_size: [u32; 2],
    /// Intrinsic matrix `[[fx, skew, cx], [0, fy, cy], [0, 0, 1]]`, row major, pixels.
    pub K: [[f64; 3]; 3],
    /// Lens distortion on normalised coordinates.
    pub distortion: Distortion,
    /// RMS reprojection error of the calibration, pixels (0 if not calibrated from images).
    pub reprojection_rms_px: f64,
    /// Pose of the board in the camera frame for each calibration image
    /// (`camera_T_board`, row-major 4x4, translation in mm), in image order.
    #[serde(default)]
    pub board_in_camera: Vec<[[f64; 4]; 4]>,
    /// Optional extrinsics `camera_T_world` (row-major 4x4, mm) for the
    /// projection matrix of the two-view geometry.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera_from_world: Option<[[f64; 4]; 4]>,
}

/// Why a camera file or a camera operation was refused.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum CameraError {
    /// The file could not be read or written.
    Io { path: String, reason: String },
    /// The file is not a camera JSON file.
    Parse { path: String, reason: String },
    /// The camera's values are unusable (named field and reason).
    Invalid { field: &'static str, reason: String },
    /// The iterative undistortion did not converge for this observed pixel
    /// (outside the range the distortion coefficients describe).
    UndistortDiverged { u_px: f64, v_px: f64 },
}

impl fmt::Display for CameraError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            CameraError::Io { path, reason } => write!(f, "{path}: {reason}"),
            CameraError::Parse { path, reason } => write!(
                f,
                "{path}: not a camera file ({reason}); write one with `navi fluoro calibrate --out`"
            ),
            CameraError::Invalid { field, reason } => {
                write!(f, "camera field `{field}` unusable: {reason}")
            }
            CameraError::UndistortDiverged { u_px, v_px } => write!(
                f,
                "cannot undistort pixel ({u_px:.3}, {v_px:.3}): outside the range the distortion \
                 model describes (pick a point inside the calibrated image area)"
            ),
        }
    }
}

impl std::error::Error for CameraError {}

fn finite4(m: &[[f64; 4]; 4]) -> bool {
    m.iter().flatten().all(|v| v.is_finite())
}

impl Camera {
    /// A camera with no distortion and no calibration record.
    pub fn pinhole(image_size: [u32; 2], k: [[f64; 3]; 3]) -> Camera {
        Camera {
            image_size,
            K: k,
            distortion: Distortion::default(),
            reprojection_rms_px: 0.0,
            board_in_camera: Vec::new(),
            camera_from_world: None,
        }
    }

    /// Reads and checks a camera file.
    pub fn load(path: impl AsRef<Path>) -> Result<Camera, CameraError> {
        let path = path.as_ref();
        let name = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| CameraError::Io {
            path: name.clone(),
            reason: e.to_string(),
        })?;
        let cam: Camera = serde_json::from_str(&text).map_err(|e| CameraError::Parse {
            path: name,
            reason: e.to_string(),
        })?;
        cam.validate()?;
        Ok(cam)
    }

    /// Writes the camera file (pretty JSON).
    pub fn save(&self, path: impl AsRef<Path>) -> Result<(), CameraError> {
        let path = path.as_ref();
        let text = serde_json::to_string_pretty(self).map_err(|e| CameraError::Invalid {
            field: "camera",
            reason: e.to_string(),
        })?;
        std::fs::write(path, text + "\n").map_err(|e| CameraError::Io {
            path: path.display().to_string(),
            reason: e.to_string(),
        })
    }

    /// Checks that the values describe a usable camera.
    pub fn validate(&self) -> Result<(), CameraError> {
        if self.image_size[0] == 0 || self.image_size[1] == 0 {
            return Err(CameraError::Invalid {
                field: "image_size",
                reason: "width and height must be positive".into(),
            });
        }
        let k = &self.K;
        if !k.iter().flatten().all(|v| v.is_finite()) {
            return Err(CameraError::Invalid {
                field: "K",
                reason: "not finite".into(),
            });
        }
        if !(k[0][0] > 0.0 && k[1][1] > 0.0) {
            return Err(CameraError::Invalid {
                field: "K",
                reason: format!(
                    "focal lengths must be positive (fx {}, fy {})",
                    k[0][0], k[1][1]
                ),
            });
        }
        if k[1][0] != 0.0 || k[2][0] != 0.0 || k[2][1] != 0.0 || k[2][2] != 1.0 {
            return Err(CameraError::Invalid {
                field: "K",
                reason: "must be upper triangular with K[2][2] = 1".into(),
            });
        }
        if !self.distortion.is_finite() {
            return Err(CameraError::Invalid {
                field: "distortion",
                reason: "not finite".into(),
            });
        }
        if !self.reprojection_rms_px.is_finite() || self.reprojection_rms_px < 0.0 {
            return Err(CameraError::Invalid {
                field: "reprojection_rms_px",
                reason: "must be finite and non-negative".into(),
            });
        }
        if !self.board_in_camera.iter().all(finite4) {
            return Err(CameraError::Invalid {
                field: "board_in_camera",
                reason: "not finite".into(),
            });
        }
        if let Some(m) = &self.camera_from_world {
            if !finite4(m) || m[3] != [0.0, 0.0, 0.0, 1.0] {
                return Err(CameraError::Invalid {
                    field: "camera_from_world",
                    reason: "must be a finite rigid transform with last row 0 0 0 1".into(),
                });
            }
        }
        Ok(())
    }

    /// `K` as a matrix.
    pub fn k_matrix(&self) -> Matrix3<f64> {
        Matrix3::from_fn(|r, c| self.K[r][c])
    }

    /// Normalised coordinates of a pixel (inverse of `K`, no distortion).
    pub fn pixel_to_normalised(&self, px: [f64; 2]) -> [f64; 2] {
        let k = &self.K;
        let y = (px[1] - k[1][2]) / k[1][1];
        let x = (px[0] - k[0][2] - k[0][1] * y) / k[0][0];
        [x, y]
    }

    /// Pixel of normalised coordinates (`K [x, y, 1]`).
    pub fn normalised_to_pixel(&self, n: [f64; 2]) -> [f64; 2] {
        let k = &self.K;
        [
            k[0][0] * n[0] + k[0][1] * n[1] + k[0][2],
            k[1][1] * n[1] + k[1][2],
        ]
    }

    /// Observed (distorted) pixel of an ideal pinhole pixel.
    pub fn distort_px(&self, ideal: [f64; 2]) -> [f64; 2] {
        let [x, y] = self.pixel_to_normalised(ideal);
        self.normalised_to_pixel(self.distortion.apply(x, y))
    }

    /// Ideal pinhole pixel of an observed pixel, by Newton iteration on the
    /// distortion model; refuses when it does not converge.
    pub fn undistort_px(&self, observed: [f64; 2]) -> Result<[f64; 2], CameraError> {
        let [xd, yd] = self.pixel_to_normalised(observed);
        self.distortion
            .invert(xd, yd)
            .map(|n| self.normalised_to_pixel(n))
            .ok_or(CameraError::UndistortDiverged {
                u_px: observed[0],
                v_px: observed[1],
            })
    }

    /// Observed pixel of a point in the camera frame (mm); `None` behind the camera.
    pub fn project_camera_point(&self, p_camera: [f64; 3]) -> Option<[f64; 2]> {
        if p_camera[2] <= 0.0 || !p_camera.iter().all(|v| v.is_finite()) {
            return None;
        }
        let (x, y) = (p_camera[0] / p_camera[2], p_camera[1] / p_camera[2]);
        Some(self.normalised_to_pixel(self.distortion.apply(x, y)))
    }

    /// `P = K [R | t]` from `camera_from_world` (maps world mm to ideal
    /// pixels); `None` when the camera has no extrinsics.
    pub fn projection_matrix(&self) -> Option<Matrix3x4<f64>> {
        let t = self.camera_from_world?;
        let m = Matrix4::from_fn(|r, c| t[r][c]);
        let rt: Matrix3x4<f64> = m.fixed_view::<3, 4>(0, 0).into_owned();
        Some(self.k_matrix() * rt)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cam() -> Camera {
        Camera {
            image_size: [640, 480],
            K: [[800.0, 0.5, 320.0], [0.0, 790.0, 240.0], [0.0, 0.0, 1.0]],
            distortion: Distortion {
                radial: [-0.25, 0.1, -0.02],
                tangential: [1e-3, -5e-4, 2e-4, -1e-4],
                prism: [5e-4, -3e-4],
            },
            reprojection_rms_px: 0.01,
            board_in_camera: vec![[
                [1.0, 0.0, 0.0, -50.0],
                [0.0, 1.0, 0.0, -35.0],
                [0.0, 0.0, 1.0, 200.0],
                [0.0, 0.0, 0.0, 1.0],
            ]],
            camera_from_world: None,
        }
    }

    #[test]
    fn distort_undistort_round_trip_over_the_image() {
        let c = cam();
        for u in (0..=640).step_by(80) {
            for v in (0..=480).step_by(60) {
                let ideal = [u as f64, v as f64];
                let obs = c.distort_px(ideal);
                let back = c.undistort_px(obs).unwrap();
                assert!((back[0] - ideal[0]).abs() < 1e-8 && (back[1] - ideal[1]).abs() < 1e-8);
            }
        }
        // The principal point is a fixed point only of the radial part.
        let p = c.distort_px([320.0, 240.0]);
        assert!((p[0] - 320.0).abs() < 1e-9 && (p[1] - 240.0).abs() < 1e-9);
    }

    #[test]
    fn undistort_refuses_far_outside() {
        let mut c = cam();
        c.distortion.radial = [-0.5, 0.0, 0.0];
        let e = c
            .undistort_px([320.0 + 800.0 * 5.0, 240.0 + 790.0 * 5.0])
            .unwrap_err();
        assert!(matches!(e, CameraError::UndistortDiverged { .. }));
        assert!(e.to_string().contains("cannot undistort"));
    }

    #[test]
    fn json_round_trip_and_field_names() {
        let c = cam();
        let text = serde_json::to_string(&c).unwrap();
        for key in [
            "\"image_size\"",
            "\"K\"",
            "\"radial\"",
            "\"tangential\"",
            "\"prism\"",
            "\"reprojection_rms_px\"",
            "\"board_in_camera\"",
        ] {
            assert!(text.contains(key), "{key} in {text}");
        }
        assert!(!text.contains("camera_from_world"));
        let back: Camera = serde_json::from_str(&text).unwrap();
        assert_eq!(back, c);
    }

    #[test]
    fn load_refuses_missing_bad_and_invalid_files() {
        let dir = std::env::temp_dir().join(format!("navi-fluoro-cam-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        assert!(matches!(
            Camera::load(dir.join("none.json")),
            Err(CameraError::Io { .. })
        ));
        let bad = dir.join("bad.json");
        std::fs::write(&bad, "{\"K\": 3}").unwrap();
        assert!(matches!(Camera::load(&bad), Err(CameraError::Parse { .. })));
        let mut c = cam();
        c.K[0][0] = -1.0;
        let neg = dir.join("neg.json");
        c.save(&neg).unwrap();
        assert!(matches!(
            Camera::load(&neg),
            Err(CameraError::Invalid { field: "K", .. })
        ));
        let good = dir.join("good.json");
        cam().save(&good).unwrap();
        assert_eq!(Camera::load(&good).unwrap(), cam());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn projection_matrix_projects_to_ideal_pixels() {
        let mut c = cam();
        assert!(c.projection_matrix().is_none());
        // Rotation of 30 degrees about y, then a translation.
        let (s, co) = (0.5_f64, 0.75_f64.sqrt());
        let t = [
            [co, 0.0, s, 10.0],
            [0.0, 1.0, 0.0, -5.0],
            [-s, 0.0, co, 300.0],
            [0.0, 0.0, 0.0, 1.0],
        ];
        c.camera_from_world = Some(t);
        let p = c.projection_matrix().unwrap();
        let xw = nalgebra::Vector4::new(12.0, -7.0, 30.0, 1.0);
        let h = p * xw;
        let px = [h[0] / h[2], h[1] / h[2]];
        let m = Matrix4::from_fn(|r, cc| t[r][cc]) * xw;
        let n = [m[0] / m[2], m[1] / m[2]];
        let want = c.normalised_to_pixel(n);
        assert!((px[0] - want[0]).abs() < 1e-9 && (px[1] - want[1]).abs() < 1e-9);
        // The observed pixel is the distorted ideal one.
        let obs = c.project_camera_point([m[0], m[1], m[2]]).unwrap();
        let d = c.distort_px(px);
        assert!((obs[0] - d[0]).abs() < 1e-9 && (obs[1] - d[1]).abs() < 1e-9);
    }
}
