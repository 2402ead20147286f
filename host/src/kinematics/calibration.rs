//! Kinematic calibration (thesis section 2.8): identify the 36 error
//! parameters from measured tool poses by Levenberg-Marquardt on the SVD of
//! the column-scaled identification Jacobian. Parameters the data cannot
//! separate (rank deficiency) are detected, fixed at their initial value
//! (zero) and reported.

use super::model::{KinematicsError, NaviModel};
use super::types::{rotation_log, ErrorParams, JointVector, ERROR_PARAMS};
use core::fmt;
use nalgebra::{DMatrix, DVector, Matrix3, Vector3};

/// One measured pose: encoder angles and the measured tool position (and,
/// for full-pose data, orientation) in the base frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Measurement {
    pub q_rad: JointVector,
    pub position_mm: Vector3<f64>,
    /// `tool_in_base` rotation when the orientation was measured.
    pub rotation: Option<Matrix3<f64>>,
}

/// Rotation rows are weighted by the ratio of the measurement noises of the
/// thesis-like setup (0.05 mm per axis against 0.01 deg per axis), so both
/// kinds of residual count by their accuracy.
pub const DEFAULT_ROTATION_WEIGHT_MM_PER_RAD: f64 = 0.05 / (0.01 * core::f64::consts::PI / 180.0);

/// Tuning of the identification.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CalibrationOptions {
    pub max_iterations: usize,
    pub rotation_weight_mm_per_rad: f64,
    /// A singular value of the column-scaled Jacobian below this fraction of
    /// the largest counts as zero (the parameter direction is not identifiable).
    pub rank_tolerance: f64,
    /// Identify what the data allows even when it is rank deficient against
    /// a well-spread pose set (default: refuse with the reason).
    pub allow_rank_deficient: bool,
}

impl Default for CalibrationOptions {
    fn default() -> Self {
        Self {
            max_iterations: 30,
            rotation_weight_mm_per_rad: DEFAULT_ROTATION_WEIGHT_MM_PER_RAD,
            rank_tolerance: 1e-6,
            allow_rank_deficient: false,
        }
    }
}

/// Statistics of the per-pose position error |measured - model| (mm).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ResidualStats {
    pub mean_mm: f64,
    pub std_mm: f64,
    pub max_mm: f64,
}

impl ResidualStats {
    pub fn of(errors_mm: &[f64]) -> Self {
        if errors_mm.is_empty() {
            return Self::default();
        }
        let n = errors_mm.len() as f64;
        let mean = errors_mm.iter().sum::<f64>() / n;
        let var = errors_mm.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / n;
        Self {
            mean_mm: mean,
            std_mm: var.sqrt(),
            max_mm: errors_mm.iter().copied().fold(0.0, f64::max),
        }
    }
}

/// Result of a calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationReport {
    pub params: ErrorParams,
    /// Identified parameter numbers (1-based, dk order).
    pub identified: Vec<usize>,
    /// Parameters fixed at their initial value because the data cannot identify them (1-based).
    pub fixed: Vec<usize>,
    /// Rank of the column-scaled identification Jacobian.
    pub rank: usize,
    /// Condition number of the column-scaled Jacobian of the identified parameters.
    pub condition: f64,
    pub before: ResidualStats,
    pub after: ResidualStats,
    pub iterations: usize,
}

/// Why a calibration could not run.
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub enum CalibrationError {
    /// Fewer residual rows than parameters to identify.
    TooFewMeasurements { rows: usize, needed: usize },
    /// The model has no pose for measurement `index` (0-based).
    Kinematics {
        index: usize,
        error: KinematicsError,
    },
    /// A measurement contains a non-finite number.
    NonFinite { index: usize },
    /// The SVD did not converge.
    Svd,
    /// Measurement `index` (0-based) has a rotation that is not orthonormal
    /// (`error` = max |R^T R - I|), e.g. from a non-unit quaternion.
    NotARotation { index: usize, error: f64 },
    /// Every position is within `max_mm` of the base origin, far inside an
    /// arm that reaches `reach_mm`: the positions are almost surely metres.
    PositionsLookLikeMetres { max_mm: f64, reach_mm: f64 },
    /// The poses cannot identify what a well-spread pose set identifies:
    /// the identification Jacobian has rank `rank` where `expected_rank`
    /// is reached with poses spread over the joint ranges.
    RankDeficient {
        rank: usize,
        expected_rank: usize,
        /// Bit `n - 1` set for each dk`n` that well-spread poses identify
        /// but these do not separate (see [`CalibrationError::unidentified`]).
        unidentified_mask: u64,
        /// Distinct joint configurations in the data (to the encoder count).
        distinct_poses: usize,
        /// Fewest distinct poses that can reach `expected_rank`.
        needed_poses: usize,
    },
    /// The needle data cannot identify what its kind identifies (tip
    /// positions: dn1..dn3; full poses: dn1..dn6).
    NeedleRankDeficient {
        rank: usize,
        expected_rank: usize,
        /// Bit `n - 1` set for each unidentified dn`n`.
        unidentified_mask: u8,
    },
}

impl CalibrationError {
    /// The dk numbers (1-based) of [`CalibrationError::RankDeficient`]'s mask.
    pub fn unidentified(&self) -> Vec<usize> {
        match self {
            Self::RankDeficient {
                unidentified_mask, ..
            } => (0..ERROR_PARAMS)
                .filter(|i| unidentified_mask & (1 << i) != 0)
                .map(|i| i + 1)
                .collect(),
            _ => Vec::new(),
        }
    }
}

impl fmt::Display for CalibrationError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::TooFewMeasurements { rows, needed } => write!(
                f,
                "too few measurements: {rows} residual rows for {needed} parameters; add poses"
            ),
            Self::Kinematics { index, error } => {
                write!(f, "measurement {}: {error}", index + 1)
            }
            Self::NonFinite { index } => {
                write!(f, "measurement {} contains a non-finite value", index + 1)
            }
            Self::Svd => write!(f, "SVD of the identification Jacobian did not converge"),
            Self::NotARotation { index, error } => write!(
                f,
                "measurement {}: the rotation is not orthonormal (|R^T R - I| = {error:.2e}); give a unit quaternion",
                index + 1
            ),
            Self::PositionsLookLikeMetres { max_mm, reach_mm } => write!(
                f,
                "positions look like metres; give millimetres (every position is within {max_mm:.3} mm of the base origin, the arm reaches {reach_mm:.0} mm)"
            ),
            Self::NeedleRankDeficient {
                rank,
                expected_rank,
                unidentified_mask,
            } => {
                let names: Vec<String> = (0..6)
                    .filter(|i| unidentified_mask & (1 << i) != 0)
                    .map(|i| format!("dn{}", i + 1))
                    .collect();
                write!(
                    f,
                    "the needle poses cannot identify {}: rank {rank} where {expected_rank} is needed; \
                     place the needle tip at poses spread over every joint's range (at least 3 \
                     distinct orientations)",
                    names.join(", ")
                )
            }
            Self::RankDeficient {
                rank,
                expected_rank,
                distinct_poses,
                needed_poses,
                ..
            } => {
                let names: Vec<String> =
                    self.unidentified().iter().map(|n| format!("dk{n}")).collect();
                write!(
                    f,
                    "the poses cannot identify the error parameters: rank {rank} of {ERROR_PARAMS} \
                     where well-spread poses give {expected_rank}, so {} parameter combinations \
                     are not identifiable (among {}); the data has {distinct_poses} distinct \
                     pose(s): give at least {needed_poses} distinct poses spread over every \
                     joint's range (the thesis uses 180)",
                    expected_rank - rank,
                    names.join(", ")
                )
            }
        }
    }
}

impl std::error::Error for CalibrationError {}

/// Per-pose position errors (mm) of `params` on `measurements`.
pub fn position_errors_mm(
    params: &ErrorParams,
    measurements: &[Measurement],
) -> Result<Vec<f64>, CalibrationError> {
    let model = NaviModel::new(params);
    measurements
        .iter()
        .enumerate()
        .map(|(index, m)| {
            model
                .tool_in_base(&m.q_rad)
                .map(|t| (m.position_mm - t.translation_mm).norm())
                .map_err(|error| CalibrationError::Kinematics { index, error })
        })
        .collect()
}

fn rows_of(measurements: &[Measurement]) -> usize {
    measurements
        .iter()
        .map(|m| if m.rotation.is_some() { 6 } else { 3 })
        .sum()
}

/// Stacked weighted residual (measured - model) and full 36-column Jacobian.
fn linearise(
    params: &ErrorParams,
    measurements: &[Measurement],
    w: f64,
    want_jacobian: bool,
) -> Result<(DVector<f64>, DMatrix<f64>), CalibrationError> {
    let model = NaviModel::new(params);
    let rows = rows_of(measurements);
    let mut r = DVector::zeros(rows);
    let mut jac = DMatrix::zeros(if want_jacobian { rows } else { 0 }, ERROR_PARAMS);
    let mut row = 0;
    for (index, m) in measurements.iter().enumerate() {
        let (tool, j) = if want_jacobian {
            let (t, j) = model
                .identification_jacobian(&m.q_rad)
                .map_err(|error| CalibrationError::Kinematics { index, error })?;
            (t, Some(j))
        } else {
            let t = model
                .tool_in_base(&m.q_rad)
                .map_err(|error| CalibrationError::Kinematics { index, error })?;
            (t, None)
        };
        let dp = m.position_mm - tool.translation_mm;
        let n = if m.rotation.is_some() { 6 } else { 3 };
        for k in 0..3 {
            r[row + k] = dp[k];
        }
        if let Some(rm) = m.rotation {
            let dr = rotation_log(&(rm * tool.rotation.transpose())) * w;
            for k in 0..3 {
                r[row + 3 + k] = dr[k];
            }
        }
        if let Some(j) = j {
            for k in 0..n {
                let scale = if k >= 3 { w } else { 1.0 };
                for c in 0..ERROR_PARAMS {
                    jac[(row + k, c)] = j[(k, c)] * scale;
                }
            }
        }
        row += n;
    }
    Ok((r, jac))
}

/// Picks the identifiable columns of a column-normalised Jacobian: greedy
/// column-pivoted Gram-Schmidt, stopping when the largest remaining column
/// norm falls below `tol`. Returns the chosen columns in pivot order.
pub(crate) fn select_columns(scaled: &DMatrix<f64>, candidates: &[usize], tol: f64) -> Vec<usize> {
    let mut remaining: Vec<(usize, DVector<f64>)> = candidates
        .iter()
        .map(|&c| (c, scaled.column(c).into_owned()))
        .collect();
    let mut chosen = Vec::new();
    while !remaining.is_empty() {
        let (best, norm) = remaining
            .iter()
            .enumerate()
            .map(|(i, (_, v))| (i, v.norm()))
            .fold((0, -1.0), |a, b| if b.1 > a.1 { b } else { a });
        if norm < tol {
            break;
        }
        let (col, v) = remaining.swap_remove(best);
        let u = v / norm;
        for (_, w) in remaining.iter_mut() {
            let d = u.dot(w);
            w.axpy(-d, &u, 1.0);
        }
        chosen.push(col);
    }
    chosen
}

/// Largest |R^T R - I| accepted for a measured rotation (a quaternion of
/// norm 1 +- 1e-3 normalised by the reader gives far less).
pub const ROTATION_TOLERANCE: f64 = 1e-3;

/// Every position closer to the base origin than this fraction of the
/// reach means metres: no tool position of the Navi arm is within 30 mm of
/// its base origin, and 2.5 m in metres reads as 2.5 mm.
pub const METRES_FRACTION_OF_REACH: f64 = 0.01;

/// Poses of the reference set the data's rank is compared with.
const REFERENCE_POSES: usize = 60;

/// Refuses data whose identifiable set is smaller than that of a
/// well-spread pose set of the same kind (positions only, or full poses).
fn check_rank(
    measurements: &[Measurement],
    initial: &ErrorParams,
    w: f64,
    tol: f64,
    identified_cols: &[usize],
) -> Result<(), CalibrationError> {
    use super::dataset::SplitMix64;
    use super::types::JointLimits;
    let full_pose = measurements.iter().all(|m| m.rotation.is_some());
    let model = NaviModel::new(initial);
    let limits = JointLimits::NAVI_DEFAULT;
    let mut rng = SplitMix64::new(0x5EED);
    let mut reference = Vec::with_capacity(REFERENCE_POSES);
    while reference.len() < REFERENCE_POSES {
        let mut q = [0.0; super::types::JOINTS];
        for (i, v) in q.iter_mut().enumerate() {
            *v = limits.lower_rad[i] + (limits.upper_rad[i] - limits.lower_rad[i]) * rng.uniform();
        }
        let q = JointVector(q);
        if let Ok(t) = model.tool_in_base(&q) {
            reference.push(Measurement {
                q_rad: q,
                position_mm: t.translation_mm,
                rotation: full_pose.then_some(t.rotation),
            });
        }
    }
    let (_, jac) = linearise(initial, &reference, w, true)?;
    let norms: Vec<f64> = (0..ERROR_PARAMS).map(|c| jac.column(c).norm()).collect();
    let max_norm = norms.iter().copied().fold(0.0, f64::max);
    let moving: Vec<usize> = (0..ERROR_PARAMS)
        .filter(|&c| norms[c] > 1e-12 * max_norm.max(1e-300))
        .collect();
    let mut scaled = jac;
    for &c in &moving {
        scaled.column_mut(c).scale_mut(1.0 / norms[c]);
    }
    let expected = select_columns(&scaled, &moving, tol.sqrt());
    if identified_cols.len() >= expected.len() {
        return Ok(());
    }
    let unidentified_mask = expected
        .iter()
        .filter(|c| !identified_cols.contains(c))
        .fold(0u64, |m, &c| m | (1 << c));
    let distinct_poses = measurements
        .iter()
        .map(|m| {
            m.q_rad
                .0
                .map(|v| (v / crate::arm_config::RAD_PER_COUNT).round() as i64)
        })
        .collect::<std::collections::HashSet<_>>()
        .len();
    let rows_per_pose = if full_pose { 6 } else { 3 };
    Err(CalibrationError::RankDeficient {
        rank: identified_cols.len(),
        expected_rank: expected.len(),
        unidentified_mask,
        distinct_poses,
        needed_poses: expected.len().div_ceil(rows_per_pose),
    })
}

/// The checks every calibration makes before using its data: finite
/// numbers, orthonormal rotations, millimetres (not metres).
pub(crate) fn validate_measurements(
    measurements: &[Measurement],
    reach_mm: f64,
) -> Result<(), CalibrationError> {
    for (index, m) in measurements.iter().enumerate() {
        let finite = m.q_rad.0.iter().all(|v| v.is_finite())
            && m.position_mm.iter().all(|v| v.is_finite())
            && m.rotation.is_none_or(|r| r.iter().all(|v| v.is_finite()));
        if !finite {
            return Err(CalibrationError::NonFinite { index });
        }
    }
    for (index, m) in measurements.iter().enumerate() {
        if let Some(r) = m.rotation {
            let error = (r.transpose() * r - Matrix3::identity()).abs().max();
            if error > ROTATION_TOLERANCE || r.determinant() <= 0.0 {
                return Err(CalibrationError::NotARotation { index, error });
            }
        }
    }
    let max_mm = measurements
        .iter()
        .map(|m| m.position_mm.norm())
        .fold(0.0, f64::max);
    if !measurements.is_empty() && max_mm < METRES_FRACTION_OF_REACH * reach_mm {
        return Err(CalibrationError::PositionsLookLikeMetres { max_mm, reach_mm });
    }
    Ok(())
}

/// Identifies the error parameters from `measurements`, starting at `initial`.
pub fn calibrate(
    measurements: &[Measurement],
    initial: &ErrorParams,
    opts: &CalibrationOptions,
) -> Result<CalibrationReport, CalibrationError> {
    validate_measurements(measurements, NaviModel::new(initial).reach_mm())?;
    let w = opts.rotation_weight_mm_per_rad;
    let before = ResidualStats::of(&position_errors_mm(initial, measurements)?);
    let (mut r, jac) = linearise(initial, measurements, w, true)?;

    // Column scaling: parameters in mm and rad, rows in mm; normalise so the
    // SVD compares directions, not units.
    let norms: Vec<f64> = (0..ERROR_PARAMS).map(|c| jac.column(c).norm()).collect();
    let max_norm = norms.iter().copied().fold(0.0, f64::max);
    let moving: Vec<usize> = (0..ERROR_PARAMS)
        .filter(|&c| norms[c] > 1e-12 * max_norm.max(1e-300))
        .collect();
    let mut scaled = jac.clone();
    for &c in &moving {
        let n = norms[c];
        scaled.column_mut(c).scale_mut(1.0 / n);
    }
    let identified_cols = {
        let mut v = select_columns(&scaled, &moving, opts.rank_tolerance.sqrt());
        v.sort_unstable();
        v
    };
    let rank = identified_cols.len();
    let rows = r.len();
    // With fewer rows than parameters the rank test itself is meaningless
    // (every subset of `rows` columns looks independent).
    if rows < ERROR_PARAMS {
        return Err(CalibrationError::TooFewMeasurements {
            rows,
            needed: ERROR_PARAMS,
        });
    }

    if !opts.allow_rank_deficient {
        check_rank(
            measurements,
            initial,
            w,
            opts.rank_tolerance,
            &identified_cols,
        )?;
    }

    let sub = |full: &DMatrix<f64>| {
        let mut s = DMatrix::zeros(full.nrows(), rank);
        for (k, &c) in identified_cols.iter().enumerate() {
            s.column_mut(k).copy_from(&(full.column(c) / norms[c]));
        }
        s
    };
    let mut params = *initial;
    let mut a = sub(&jac);
    let mut cost = r.norm_squared();
    let mut lambda = 1e-6;
    let mut iterations = 0;
    let mut condition = f64::INFINITY;
    while iterations < opts.max_iterations && rank > 0 {
        iterations += 1;
        let svd = a
            .clone()
            .try_svd(true, true, f64::EPSILON, 200)
            .ok_or(CalibrationError::Svd)?;
        let (Some(u), Some(vt)) = (svd.u.as_ref(), svd.v_t.as_ref()) else {
            return Err(CalibrationError::Svd);
        };
        let s = &svd.singular_values;
        let smax = s.max();
        let smin = s.min();
        condition = if smin > 0.0 {
            smax / smin
        } else {
            f64::INFINITY
        };
        let utr = u.transpose() * &r;
        let mut improved = false;
        // Inner LM loop: raise the damping until the step lowers the cost.
        for _ in 0..10 {
            let l2 = lambda * smax * smax;
            let mut z = DVector::zeros(rank);
            for i in 0..rank {
                z[i] = s[i] / (s[i] * s[i] + l2) * utr[i];
            }
            let step = vt.transpose() * z;
            let mut trial = params;
            for (k, &c) in identified_cols.iter().enumerate() {
                trial.0[c] += step[k] / norms[c];
            }
            match linearise(&trial, measurements, w, false) {
                Ok((rt, _)) if rt.norm_squared() < cost => {
                    let gain = cost - rt.norm_squared();
                    params = trial;
                    cost = rt.norm_squared();
                    lambda = (lambda * 0.1).max(1e-12);
                    improved = gain > 1e-12 * cost.max(1e-30);
                    break;
                }
                _ => lambda *= 10.0,
            }
        }
        if !improved {
            break;
        }
        let (rn, jn) = linearise(&params, measurements, w, true)?;
        r = rn;
        a = sub(&jn);
    }
    let after = ResidualStats::of(&position_errors_mm(&params, measurements)?);
    let fixed = (0..ERROR_PARAMS)
        .filter(|c| !identified_cols.contains(c))
        .map(|c| c + 1)
        .collect();
    Ok(CalibrationReport {
        params,
        identified: identified_cols.iter().map(|c| c + 1).collect(),
        fixed,
        rank,
        condition,
        before,
        after,
        iterations,
    })
}
