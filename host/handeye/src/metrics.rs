//! Error metrics of the thesis (2.4.3), per pose and summarised.
//!
//! Per pose: `eps_i = (tool_in_ref predicted)^-1 tool_in_ref measured`,
//! predicted `= base_in_ref * ee_in_base_i * tool_in_ee`; rotation error is
//! the angle of `R_eps` (the Euler-vector norm), translation error is
//! `|t_eps|`, the distance between the predicted and the measured tool
//! origin; `dx, dy, dz` are that offset's components in the reference frame
//! (Table 4.1's rows). Summaries: the sums of squares `E_rot = sum
//! |R_A R_X - R_Y R_B|_F^2`, `E_trans = sum |R_A t_X + t_A - R_Y t_B -
//! t_Y|^2` and the relative error `sqrt(E_trans / sum |R_A t_X + t_A|^2)`
//! in the thesis's `A, B, X, Y` (see [`crate::closed_form`]).

use crate::data::PosePair;
use crate::se3::parts;
use crate::Calibration;
use serde::Serialize;

/// Errors of one pose.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PoseError {
    pub rot_deg: f64,
    pub trans_mm: f64,
    /// Components of the tool-origin offset (measured - predicted) in the reference frame.
    pub dx_mm: f64,
    pub dy_mm: f64,
    pub dz_mm: f64,
}

/// Mean, standard deviation (population), RMS and maximum of a list.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Default)]
pub struct Stats {
    pub mean: f64,
    pub std: f64,
    pub rms: f64,
    pub max: f64,
}

impl Stats {
    pub fn of(v: impl Iterator<Item = f64> + Clone) -> Self {
        let n = v.clone().count().max(1) as f64;
        let mean = v.clone().sum::<f64>() / n;
        let var = v.clone().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n;
        let rms = (v.clone().map(|x| x * x).sum::<f64>() / n).sqrt();
        let max = v.fold(0.0, f64::max);
        Self {
            mean,
            std: var.sqrt(),
            rms,
            max,
        }
    }
}

/// The metrics of 2.4.3 for one calibration on one pose set.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Metrics {
    pub rot_deg: Stats,
    pub trans_mm: Stats,
    /// |dx|, |dy|, |dz| statistics (Table 4.1's component rows).
    pub dx_mm: Stats,
    pub dy_mm: Stats,
    pub dz_mm: Stats,
    /// Sum of squares of the Frobenius norm, `sum |R_A R_X - R_Y R_B|_F^2`.
    pub frobenius_sum_sq: f64,
    /// `sum |R_A t_X + t_A - R_Y t_B - t_Y|^2`, mm^2.
    pub trans_sum_sq_mm2: f64,
    /// The relative translation error of 2.4.3.
    pub relative_error: f64,
}

/// Per-pose errors of `cal` on `poses`.
pub fn pose_errors(poses: &[PosePair], cal: &Calibration) -> Vec<PoseError> {
    poses
        .iter()
        .map(|p| {
            let predicted = cal.base_in_ref * p.ee_in_base * cal.tool_in_ee;
            let eps = predicted.inverse() * p.tool_in_ref;
            let d = p.tool_in_ref.translation.vector - predicted.translation.vector;
            PoseError {
                rot_deg: eps.rotation.angle().to_degrees(),
                trans_mm: eps.translation.vector.norm(),
                dx_mm: d.x,
                dy_mm: d.y,
                dz_mm: d.z,
            }
        })
        .collect()
}

/// Every metric of 2.4.3.
pub fn metrics(poses: &[PosePair], cal: &Calibration) -> Metrics {
    let e = pose_errors(poses, cal);
    let (rx, tx) = parts(&cal.base_in_ref);
    let (ry, ty) = parts(&cal.tool_in_ee.inverse());
    let (mut fro, mut tss, mut den) = (0.0, 0.0, 0.0);
    for p in poses {
        let (ra, ta) = parts(&p.tool_in_ref.inverse());
        let (rb, tb) = parts(&p.ee_in_base.inverse());
        fro += (ra * rx - ry * rb).norm_squared();
        let lhs = ra * tx + ta;
        tss += (lhs - ry * tb - ty).norm_squared();
        den += lhs.norm_squared();
    }
    Metrics {
        rot_deg: Stats::of(e.iter().map(|x| x.rot_deg)),
        trans_mm: Stats::of(e.iter().map(|x| x.trans_mm)),
        dx_mm: Stats::of(e.iter().map(|x| x.dx_mm.abs())),
        dy_mm: Stats::of(e.iter().map(|x| x.dy_mm.abs())),
        dz_mm: Stats::of(e.iter().map(|x| x.dz_mm.abs())),
        frobenius_sum_sq: fro,
        trans_sum_sq_mm2: tss,
        relative_error: if den > 0.0 { (tss / den).sqrt() } else { 0.0 },
    }
}

/// Error of an estimate against the truth (synthetic data): rotation angle
/// (deg) and translation distance (mm) of each unknown.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TruthError {
    pub base_in_ref_rot_deg: f64,
    pub base_in_ref_trans_mm: f64,
    pub tool_in_ee_rot_deg: f64,
    pub tool_in_ee_trans_mm: f64,
}

/// [`TruthError`] of `est` against `truth`.
pub fn truth_error(est: &Calibration, truth: &Calibration) -> TruthError {
    let (b_rot, b_t) = crate::se3::pose_distance(&est.base_in_ref, &truth.base_in_ref);
    let (t_rot, t_t) = crate::se3::pose_distance(&est.tool_in_ee, &truth.tool_in_ee);
    TruthError {
        base_in_ref_rot_deg: b_rot,
        base_in_ref_trans_mm: b_t,
        tool_in_ee_rot_deg: t_rot,
        tool_in_ee_trans_mm: t_t,
    }
}
