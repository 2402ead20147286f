//! Pivot calibration of a tracked pointer: the tip offset in the pointer's
//! frame and the fixed pivot point in the reference frame from poses
//! pivoting about that point (`R_i tip + t_i = pivot`), by linear least
//! squares, then refined by generalised least squares with each residual's
//! covariance `st^2 I + sr^2 R_i [tip]x [tip]x^T R_i^T` (the tracker's
//! rotation noise moves the tip through the lever `|tip|`), iterated to
//! convergence. Reports the RMS pivot error `sqrt(mean |R_i tip + t_i - pivot|^2)`.

use crate::checks::check_pose_set;
use crate::error::HandEyeError;
use crate::se3::{parts, skew};
use crate::NoiseModel;
use nalgebra::{Cholesky, DMatrix, DVector, Isometry3, Matrix3, SMatrix, SVector, Vector3};
use serde::Serialize;

/// Fewest pivot poses accepted.
pub const MIN_PIVOT_POSES: usize = 4;

/// Result of a pivot calibration.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PivotResult {
    pub method: &'static str,
    /// Tip position in the pointer (tool) frame, mm.
    pub tip_in_tool_mm: [f64; 3],
    /// Pivot point in the reference frame, mm.
    pub pivot_in_ref_mm: [f64; 3],
    pub rms_mm: f64,
    pub max_mm: f64,
    pub poses: usize,
}

fn errors(poses: &[Isometry3<f64>], tip: &Vector3<f64>, pivot: &Vector3<f64>) -> Vec<f64> {
    poses
        .iter()
        .map(|p| (p.transform_point(&(*tip).into()).coords - pivot).norm())
        .collect()
}

fn result(
    method: &'static str,
    poses: &[Isometry3<f64>],
    tip: Vector3<f64>,
    pivot: Vector3<f64>,
) -> PivotResult {
    let e = errors(poses, &tip, &pivot);
    PivotResult {
        method,
        tip_in_tool_mm: [tip.x, tip.y, tip.z],
        pivot_in_ref_mm: [pivot.x, pivot.y, pivot.z],
        rms_mm: (e.iter().map(|x| x * x).sum::<f64>() / e.len() as f64).sqrt(),
        max_mm: e.iter().copied().fold(0.0, f64::max),
        poses: poses.len(),
    }
}

/// Linear least squares `[R_i  -I] [tip; pivot] = -t_i`.
pub fn pivot_linear(poses: &[Isometry3<f64>]) -> Result<PivotResult, HandEyeError> {
    check_pose_set(poses, MIN_PIVOT_POSES)?;
    let n = poses.len();
    let mut m = DMatrix::zeros(3 * n, 6);
    let mut b = DVector::zeros(3 * n);
    for (i, p) in poses.iter().enumerate() {
        let (r, t) = parts(p);
        m.view_mut((3 * i, 0), (3, 3)).copy_from(&r);
        m.view_mut((3 * i, 3), (3, 3))
            .copy_from(&(-Matrix3::identity()));
        b.rows_mut(3 * i, 3).copy_from(&(-t));
    }
    let svd = m.svd(true, true);
    if svd.singular_values.min() < 1e-9 * svd.singular_values.max() {
        return Err(HandEyeError::Singular {
            what: "the pivot system",
        });
    }
    let x = svd.solve(&b, 0.0).map_err(|_| HandEyeError::Singular {
        what: "the pivot system",
    })?;
    Ok(result(
        "linear",
        poses,
        Vector3::new(x[0], x[1], x[2]),
        Vector3::new(x[3], x[4], x[5]),
    ))
}

/// [`pivot_linear`], then generalised least squares under `noise`'s tracker
/// standard deviations (see the module doc).
pub fn pivot_refined(
    poses: &[Isometry3<f64>],
    noise: &NoiseModel,
) -> Result<PivotResult, HandEyeError> {
    crate::refine::check_noise(noise)?;
    let lin = pivot_linear(poses)?;
    let mut tip = Vector3::from(lin.tip_in_tool_mm);
    let mut pivot = Vector3::from(lin.pivot_in_ref_mm);
    let (st, sr) = (noise.tracker_mm, noise.tracker_deg.to_radians());
    for _ in 0..20 {
        let mut h = SMatrix::<f64, 6, 6>::zeros();
        let mut g = SVector::<f64, 6>::zeros();
        for p in poses {
            let (r, t) = parts(p);
            let rs = r * skew(&tip);
            let cov = st * st * Matrix3::identity() + sr * sr * rs * rs.transpose();
            let w = cov.try_inverse().ok_or(HandEyeError::Singular {
                what: "a pivot covariance",
            })?;
            let mut j = SMatrix::<f64, 3, 6>::zeros();
            j.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
            j.fixed_view_mut::<3, 3>(0, 3)
                .copy_from(&(-Matrix3::identity()));
            h += j.transpose() * w * j;
            g += j.transpose() * w * (-t);
        }
        let x = Cholesky::new(h)
            .ok_or(HandEyeError::Singular {
                what: "the pivot system",
            })?
            .solve(&g);
        let (new_tip, new_pivot) = (
            Vector3::new(x[0], x[1], x[2]),
            Vector3::new(x[3], x[4], x[5]),
        );
        let moved = (new_tip - tip).norm() + (new_pivot - pivot).norm();
        tip = new_tip;
        pivot = new_pivot;
        if moved < 1e-12 * (1.0 + pivot.norm()) {
            break;
        }
    }
    Ok(result("refined", poses, tip, pivot))
}
