//! Relating a robot to a tracker: robot-world/hand-eye calibration
//! `A_i X = Y B_i` (separable and simultaneous closed forms of the UR5
//! thesis, then a weighted refinement on SE(3)), classic hand-eye
//! `A_i X = X B_i` (Park-Martin, then the same refinement), pivot
//! calibration of a tracked pointer, the error metrics and the degeneracy
//! checks that refuse a pose set which cannot determine the unknowns.
//!
//! Model (issue 14): `tool_in_ref = base_in_ref * ee_in_base * tool_in_ee`,
//! with `tool_in_ref` from the tracker (the marker "tool" in the
//! patient-reference frame) and `ee_in_base` from the robot. Layers:
//! - [`data`]: [`PosePair`] and the CSV formats;
//! - [`checks`]: degeneracy checks (too few, near-identical, one axis);
//! - [`closed_form`]: separable (Algorithm 1), simultaneous (Algorithm 2),
//!   Park-Martin;
//! - [`refine`]: maximum likelihood under the stated [`NoiseModel`];
//! - [`metrics`]: 2.4.3's errors per pose and summarised;
//! - [`pivot`]: pointer tip calibration;
//! - [`sim`]: seeded synthetic data; [`collect`]: the pose planner and the
//!   data-collection loop (robot and tracker behind traits), with the
//!   simulated tracker.
//!
//! ```
//! use navi_handeye::{calibrate, sim::Scenario, Method, NoiseModel};
//! let scenario = Scenario::thesis_like();
//! let (noisy, _) = scenario.draw(30, 1);
//! let report = calibrate(&noisy, Method::Refined, &NoiseModel::default()).unwrap();
//! let err = navi_handeye::metrics::truth_error(&report.calibration, &scenario.truth);
//! assert!(err.tool_in_ee_trans_mm < 1.0 && err.base_in_ref_rot_deg < 0.1);
//! ```
#![forbid(unsafe_code)]

pub mod checks;
pub mod closed_form;
pub mod collect;
pub mod data;
pub mod error;
pub mod metrics;
pub mod pivot;
pub mod refine;
pub mod se3;
pub mod sim;

pub use data::PosePair;
pub use error::HandEyeError;

use nalgebra::Isometry3;
use serde::Serialize;

/// The two unknowns of `A X = Y B`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Calibration {
    /// The robot base in the patient-reference frame.
    pub base_in_ref: Isometry3<f64>,
    /// The tracked tool (marker) on the end-effector.
    pub tool_in_ee: Isometry3<f64>,
}

/// Stated noise of the measurements: standard deviation of each position
/// component (mm) and of each rotation-vector component (deg).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct NoiseModel {
    pub tracker_mm: f64,
    pub tracker_deg: f64,
    pub robot_mm: f64,
    pub robot_deg: f64,
}

impl Default for NoiseModel {
    /// Tracker 0.25 mm / 0.1 deg (an optical tracker such as the thesis's
    /// Polaris Spectra); robot 0.05 mm / 0.01 deg (the Navi-Robot's
    /// kinematic calibration weighting, `navi::kinematics::calibration`).
    fn default() -> Self {
        Self {
            tracker_mm: 0.25,
            tracker_deg: 0.1,
            robot_mm: 0.05,
            robot_deg: 0.01,
        }
    }
}

/// The calibration methods.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Method {
    /// `A X = Y B`, Algorithm 1 (Kronecker/SVD, then the translations).
    Separable,
    /// `A X = Y B`, Algorithm 2 (one linear system).
    Simultaneous,
    /// The better (lower weighted cost) of the two closed forms, refined.
    Refined,
    /// `A X = X B`, Park-Martin on every pose pair; `base_in_ref` by averaging.
    ParkMartin,
    /// Park-Martin, refined.
    ParkMartinRefined,
}

impl Method {
    pub fn name(self) -> &'static str {
        match self {
            Self::Separable => "separable",
            Self::Simultaneous => "simultaneous",
            Self::Refined => "refined",
            Self::ParkMartin => "park",
            Self::ParkMartinRefined => "park-refined",
        }
    }
}

/// A calibration with its metrics.
#[derive(Debug, Clone, PartialEq)]
pub struct Report {
    pub method: Method,
    pub calibration: Calibration,
    pub metrics: metrics::Metrics,
    /// For the refined methods: where the refinement started and ended.
    pub refine: Option<refine::RefineInfo>,
    /// For [`Method::Refined`]: the closed form it started from.
    pub started_from: Option<Method>,
    /// Number of poses used.
    pub poses: usize,
}

/// Checks `poses` ([`checks::check_pose_set`] on the robot poses) and
/// calibrates with `method`; `noise` weights the refinement.
pub fn calibrate(
    poses: &[PosePair],
    method: Method,
    noise: &NoiseModel,
) -> Result<Report, HandEyeError> {
    let ee: Vec<_> = poses.iter().map(|p| p.ee_in_base).collect();
    checks::check_pose_set(&ee, checks::MIN_POSES)?;
    if let Some(i) = poses.iter().position(|p| {
        !p.tool_in_ref
            .translation
            .vector
            .iter()
            .all(|v| v.is_finite())
            || !p.tool_in_ref.rotation.coords.iter().all(|v| v.is_finite())
    }) {
        return Err(HandEyeError::NonFinite { pose: i });
    }
    refine::check_noise(noise)?;
    let (calibration, refine, started_from) = match method {
        Method::Separable => (closed_form::separable(poses)?, None, None),
        Method::Simultaneous => (closed_form::simultaneous(poses)?, None, None),
        Method::ParkMartin => (closed_form::park_martin(poses)?, None, None),
        Method::Refined => {
            // Either closed form may fail alone (a rank test); start from
            // whichever exists with the lower weighted cost.
            let candidates: Vec<(Method, Calibration)> = [Method::Separable, Method::Simultaneous]
                .into_iter()
                .filter_map(|m| {
                    let c = match m {
                        Method::Separable => closed_form::separable(poses),
                        _ => closed_form::simultaneous(poses),
                    };
                    c.ok().map(|c| (m, c))
                })
                .collect();
            let (m, start) = candidates
                .into_iter()
                .min_by(|a, b| {
                    refine::weighted_cost(poses, &a.1, noise)
                        .total_cmp(&refine::weighted_cost(poses, &b.1, noise))
                })
                .map_or_else(
                    || closed_form::separable(poses).map(|c| (Method::Separable, c)),
                    Ok,
                )?;
            let (c, info) = refine::refine(poses, &start, noise)?;
            (c, Some(info), Some(m))
        }
        Method::ParkMartinRefined => {
            let start = closed_form::park_martin(poses)?;
            let (c, info) = refine::refine(poses, &start, noise)?;
            (c, Some(info), Some(Method::ParkMartin))
        }
    };
    Ok(Report {
        method,
        metrics: metrics::metrics(poses, &calibration),
        calibration,
        refine,
        started_from,
        poses: poses.len(),
    })
}

/// The JSON output of `navi handeye` (the issue's keys first; `poses`,
/// `metrics` and `refine` add detail).
pub fn report_json(r: &Report) -> serde_json::Value {
    serde_json::json!({
        "method": r.method.name(),
        "base_in_ref": se3::to_rows(&r.calibration.base_in_ref),
        "tool_in_ee": se3::to_rows(&r.calibration.tool_in_ee),
        "residual": {
            "rot_deg": {"mean": r.metrics.rot_deg.mean, "max": r.metrics.rot_deg.max},
            "trans_mm": {"mean": r.metrics.trans_mm.mean, "max": r.metrics.trans_mm.max},
        },
        "poses": r.poses,
        "metrics": r.metrics,
        "refine": r.refine,
        "started_from": r.started_from.map(Method::name),
    })
}
