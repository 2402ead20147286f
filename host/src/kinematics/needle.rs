//! The needle end-effector's own geometry (thesis 2.8, last paragraph): after
//! the arm is calibrated with the cube end-effector (dk1..dk36, which fix the
//! nominal tool frame {t} of kinematics.md), the needle end-effector is
//! mounted and its manufacturing errors are six further parameters
//! `dn1..dn6`, the needle frame NCS in the tool frame:
//!
//! `needle_in_tool = Dx(dn1) Dy(dn2) Dz(dn3) Rz(dn4) Ry(dn5) Rx(dn6)`
//!
//! (all zero: the needle tip at the tool origin, the needle axis along tool
//! x, as the targeting of workflows.md assumes). The translations come first
//! so the rotations turn the frame about the needle tip: that makes the
//! identifiability plain, see [`identifiability`]:
//! - tip positions alone identify `dn1..dn3` only (a rotation about the tip
//!   does not move it);
//! - full poses identify all six;
//! - for targeting only `dn1..dn5` matter: `dn6` rolls about the needle axis,
//!   which the 5-DoF alignment leaves free anyway;
//! - identified together with the arm's 36, the six are not separable from
//!   the tool-frame parameters dk31..dk36 (each is a combination of them), so
//!   they are identified with the arm parameters held fixed, as the thesis did.
//!
//! [`calibrate_needle`] is that second stage: Levenberg-Marquardt on the six
//! (column-scaled, rank checked like [`super::calibration::calibrate`]), with
//! the tool poses of the fixed arm computed once.

use super::calibration::{
    select_columns, validate_measurements, CalibrationError, CalibrationOptions, Measurement,
    ResidualStats,
};
use super::model::{KinematicsError, NaviModel};
use super::types::{rot_x, rot_y, rot_z, rotation_log, JointLimits, JointVector, Pose};
use core::fmt;
use nalgebra::{DMatrix, SMatrix, SVector, Vector3};

/// Number of needle end-effector parameters `dn1..dn6`.
pub const NEEDLE_PARAMS: usize = 6;

/// `dn1..dn6` (index 0 = dn1): translations mm, then rotations rad.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct NeedleParams(pub [f64; NEEDLE_PARAMS]);

impl NeedleParams {
    /// All zero: the needle frame is the nominal tool frame.
    pub const NOMINAL: NeedleParams = NeedleParams([0.0; NEEDLE_PARAMS]);

    /// The needle frame in the tool frame (see the module doc).
    pub fn needle_in_tool(&self) -> Pose {
        let d = &self.0;
        Pose::new(
            rot_z(d[3]) * rot_y(d[4]) * rot_x(d[5]),
            Vector3::new(d[0], d[1], d[2]),
        )
    }

    /// The tool frame in the needle frame (what the IK must reach for a
    /// needle pose: `tool_in_base = needle_in_base * tool_in_needle`).
    pub fn tool_in_needle(&self) -> Pose {
        self.needle_in_tool().inverse()
    }
}

/// The arm with its needle end-effector.
pub fn needle_in_base(
    model: &NaviModel,
    needle: &NeedleParams,
    q: &JointVector,
) -> Result<Pose, KinematicsError> {
    Ok(model.tool_in_base(q)?.then(&needle.needle_in_tool()))
}

/// d(needle pose)/d(dn1..dn6) at `tool_in_base`: rows 0-2 the needle-tip
/// displacement (mm per unit), rows 3-5 the small rotation (rad per unit),
/// both in the base frame (the layout of the identification Jacobian).
pub fn needle_jacobian(tool_in_base: &Pose, needle: &NeedleParams) -> SMatrix<f64, 6, 6> {
    let r = tool_in_base.rotation;
    let d = &needle.0;
    let mut j = SMatrix::<f64, 6, 6>::zeros();
    for k in 0..3 {
        j.fixed_view_mut::<3, 1>(0, k).copy_from(&r.column(k));
    }
    // Rz(dn4) about tool z, Ry(dn5) about the z-turned y, Rx(dn6) about the needle x.
    let rz = r * rot_z(d[3]);
    let rzy = rz * rot_y(d[4]);
    j.fixed_view_mut::<3, 1>(3, 3).copy_from(&r.column(2));
    j.fixed_view_mut::<3, 1>(3, 4).copy_from(&rz.column(1));
    j.fixed_view_mut::<3, 1>(3, 5).copy_from(&rzy.column(0));
    j
}

/// Result of [`calibrate_needle`].
#[derive(Debug, Clone, PartialEq)]
pub struct NeedleCalibrationReport {
    pub params: NeedleParams,
    /// Identified `dn` numbers (1-based).
    pub identified: Vec<usize>,
    /// `dn` numbers kept at their initial value: the data cannot see them.
    pub fixed: Vec<usize>,
    pub rank: usize,
    /// Condition number of the column-scaled Jacobian of the identified ones.
    pub condition: f64,
    /// Needle-tip position errors before and after (mm).
    pub before: ResidualStats,
    pub after: ResidualStats,
    pub iterations: usize,
}

/// The `dn` numbers each kind of data identifies with the arm fixed:
/// tip positions `dn1..dn3`, full poses all six.
pub fn expected_identified(full_pose: bool) -> &'static [usize] {
    if full_pose {
        &[1, 2, 3, 4, 5, 6]
    } else {
        &[1, 2, 3]
    }
}

/// Stacked weighted residual `measured - model` of the needle frame.
fn needle_residual(
    tools: &[Pose],
    measurements: &[Measurement],
    needle: &NeedleParams,
    w: f64,
    out: &mut Vec<f64>,
) {
    out.clear();
    let nt = needle.needle_in_tool();
    for (t, m) in tools.iter().zip(measurements) {
        let n = t.then(&nt);
        let dp = m.position_mm - n.translation_mm;
        out.extend_from_slice(dp.as_slice());
        if let Some(rm) = m.rotation {
            let dr = rotation_log(&(rm * n.rotation.transpose())) * w;
            out.extend_from_slice(dr.as_slice());
        }
    }
}

/// `J^T J` and `J^T r` of the weighted needle Jacobian over every measurement.
fn needle_normal(
    tools: &[Pose],
    measurements: &[Measurement],
    needle: &NeedleParams,
    w: f64,
    r: &[f64],
) -> (SMatrix<f64, 6, 6>, SVector<f64, 6>) {
    let mut a = SMatrix::<f64, 6, 6>::zeros();
    let mut g = SVector::<f64, 6>::zeros();
    let mut row = 0;
    for (t, m) in tools.iter().zip(measurements) {
        let mut j = needle_jacobian(t, needle);
        let n = if m.rotation.is_some() { 6 } else { 3 };
        for rr in 3..6 {
            for c in 0..6 {
                j[(rr, c)] *= if n == 6 { w } else { 0.0 };
            }
        }
        let mut e = SVector::<f64, 6>::zeros();
        e.as_mut_slice()[..n].copy_from_slice(&r[row..row + n]);
        a += j.transpose() * j;
        g += j.transpose() * e;
        row += n;
    }
    (a, g)
}

/// Identifies `dn1..dn6` from needle measurements (tip position, and the
/// needle frame's rotation for full poses) with the arm's parameters fixed
/// at `arm`. Refuses data that cannot identify what its kind identifies
/// (see [`expected_identified`]), like the arm calibration.
pub fn calibrate_needle(
    arm: &NaviModel,
    measurements: &[Measurement],
    initial: &NeedleParams,
    opts: &CalibrationOptions,
) -> Result<NeedleCalibrationReport, CalibrationError> {
    validate_measurements(measurements, arm.reach_mm())?;
    if !initial.0.iter().all(|v| v.is_finite()) {
        return Err(CalibrationError::NonFinite { index: 0 });
    }
    let tools = measurements
        .iter()
        .enumerate()
        .map(|(index, m)| {
            arm.tool_in_base(&m.q_rad)
                .map_err(|error| CalibrationError::Kinematics { index, error })
        })
        .collect::<Result<Vec<Pose>, _>>()?;
    let w = opts.rotation_weight_mm_per_rad;
    let rows: usize = measurements
        .iter()
        .map(|m| if m.rotation.is_some() { 6 } else { 3 })
        .sum();
    if rows < NEEDLE_PARAMS {
        return Err(CalibrationError::TooFewMeasurements {
            rows,
            needed: NEEDLE_PARAMS,
        });
    }
    let full_pose = measurements.iter().all(|m| m.rotation.is_some());
    // Column selection on the column-normalised Jacobian, as for the arm.
    let jac = stacked_jacobian(&tools, measurements, initial, w);
    let norms: Vec<f64> = (0..NEEDLE_PARAMS).map(|c| jac.column(c).norm()).collect();
    let max_norm = norms.iter().copied().fold(0.0, f64::max);
    let moving: Vec<usize> = (0..NEEDLE_PARAMS)
        .filter(|&c| norms[c] > 1e-12 * max_norm.max(1e-300))
        .collect();
    let mut scaled = jac.clone();
    for &c in &moving {
        scaled.column_mut(c).scale_mut(1.0 / norms[c]);
    }
    let mut cols = select_columns(&scaled, &moving, opts.rank_tolerance.sqrt());
    cols.sort_unstable();
    let expected = expected_identified(full_pose);
    if !opts.allow_rank_deficient && cols.len() < expected.len() {
        let unidentified_mask = expected
            .iter()
            .filter(|&&n| !cols.contains(&(n - 1)))
            .fold(0u8, |m, &n| m | (1 << (n - 1)));
        return Err(CalibrationError::NeedleRankDeficient {
            rank: cols.len(),
            expected_rank: expected.len(),
            unidentified_mask,
        });
    }
    let condition = {
        let mut sub = DMatrix::zeros(scaled.nrows(), cols.len());
        for (k, &c) in cols.iter().enumerate() {
            sub.column_mut(k).copy_from(&scaled.column(c));
        }
        let s = sub.singular_values();
        let (smax, smin) = (s.max(), s.min());
        if smin > 0.0 {
            smax / smin
        } else {
            f64::INFINITY
        }
    };
    let tip_errors = |p: &NeedleParams| -> Vec<f64> {
        let nt = p.needle_in_tool();
        tools
            .iter()
            .zip(measurements)
            .map(|(t, m)| (m.position_mm - t.then(&nt).translation_mm).norm())
            .collect()
    };
    let before = ResidualStats::of(&tip_errors(initial));
    let mut params = *initial;
    let mut r = Vec::with_capacity(rows);
    needle_residual(&tools, measurements, &params, w, &mut r);
    let mut cost: f64 = r.iter().map(|v| v * v).sum();
    let mut trial_r = Vec::with_capacity(rows);
    let mut lambda = 1e-9;
    let mut iterations = 0;
    while iterations < opts.max_iterations && !cols.is_empty() {
        iterations += 1;
        let (a, g) = needle_normal(&tools, measurements, &params, w, &r);
        // The identified columns only, scaled like the selection.
        let k = cols.len();
        let mut improved = false;
        for _ in 0..10 {
            let mut m = DMatrix::<f64>::zeros(k, k);
            let mut b = nalgebra::DVector::<f64>::zeros(k);
            for (i, &ci) in cols.iter().enumerate() {
                for (j, &cj) in cols.iter().enumerate() {
                    m[(i, j)] = a[(ci, cj)] / (norms[ci] * norms[cj]);
                }
                m[(i, i)] *= 1.0 + lambda;
                b[i] = g[ci] / norms[ci];
            }
            let Some(z) = m.cholesky().map(|c| c.solve(&b)) else {
                lambda = (lambda * 10.0).max(1e-9);
                continue;
            };
            let mut trial = params;
            for (i, &c) in cols.iter().enumerate() {
                trial.0[c] += z[i] / norms[c];
            }
            needle_residual(&tools, measurements, &trial, w, &mut trial_r);
            let tc: f64 = trial_r.iter().map(|v| v * v).sum();
            if tc < cost {
                improved = cost - tc > 1e-12 * cost.max(1e-30);
                params = trial;
                cost = tc;
                std::mem::swap(&mut r, &mut trial_r);
                lambda = (lambda * 0.1).max(1e-12);
                break;
            }
            lambda = (lambda * 10.0).max(1e-9);
        }
        if !improved {
            break;
        }
    }
    let after = ResidualStats::of(&tip_errors(&params));
    Ok(NeedleCalibrationReport {
        params,
        identified: cols.iter().map(|c| c + 1).collect(),
        fixed: (0..NEEDLE_PARAMS)
            .filter(|c| !cols.contains(c))
            .map(|c| c + 1)
            .collect(),
        rank: cols.len(),
        condition,
        before,
        after,
        iterations,
    })
}

/// The weighted `rows x 6` needle Jacobian (rotation rows only for full poses).
fn stacked_jacobian(
    tools: &[Pose],
    measurements: &[Measurement],
    needle: &NeedleParams,
    w: f64,
) -> DMatrix<f64> {
    let rows: usize = measurements
        .iter()
        .map(|m| if m.rotation.is_some() { 6 } else { 3 })
        .sum();
    let mut out = DMatrix::zeros(rows, NEEDLE_PARAMS);
    let mut row = 0;
    for (t, m) in tools.iter().zip(measurements) {
        let j = needle_jacobian(t, needle);
        let n = if m.rotation.is_some() { 6 } else { 3 };
        for k in 0..n {
            let scale = if k >= 3 { w } else { 1.0 };
            for c in 0..NEEDLE_PARAMS {
                out[(row + k, c)] = j[(k, c)] * scale;
            }
        }
        row += n;
    }
    out
}

/// What one kind of needle data can identify (see [`identifiability`]).
#[derive(Debug, Clone, PartialEq)]
pub struct NeedleObservability {
    /// Full poses (true) or tip positions only.
    pub full_pose: bool,
    /// `dn` numbers identified with the arm fixed.
    pub identified: Vec<usize>,
    /// Unit combinations of `dn1..dn6` the data does not see (arm fixed):
    /// the null space of the column-scaled needle Jacobian.
    pub unobservable: Vec<[f64; NEEDLE_PARAMS]>,
    /// Rank the six add to the arm's identified parameters when both are
    /// identified together (0: every needle parameter is a combination of
    /// the arm's, so a joint identification cannot separate them).
    pub rank_added_to_arm: usize,
    /// The arm parameters (dk numbers) whose columns the needle columns lie
    /// in when identified together.
    pub aliased_arm_params: Vec<usize>,
}

impl fmt::Display for NeedleObservability {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let names = |v: &[usize], p: &str| {
            v.iter()
                .map(|n| format!("{p}{n}"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        write!(
            f,
            "{}: identifies {} with the arm fixed",
            if self.full_pose {
                "full poses"
            } else {
                "tip positions"
            },
            names(&self.identified, "dn")
        )?;
        for c in &self.unobservable {
            let terms: Vec<String> = c
                .iter()
                .enumerate()
                .filter(|(_, v)| v.abs() > 1e-3)
                .map(|(i, v)| format!("{v:+.3} dn{}", i + 1))
                .collect();
            write!(f, "; not seen: {}", terms.join(" "))?;
        }
        write!(
            f,
            "; together with the arm they add rank {} (aliased with {})",
            self.rank_added_to_arm,
            names(&self.aliased_arm_params, "dk")
        )
    }
}

/// Poses of the well-spread reference set of [`identifiability`].
const REFERENCE_POSES: usize = 60;

/// Which needle parameters (and combinations) tip-position and full-pose
/// data identify on `model`, over a well-spread pose set, and how the six
/// alias with the arm's parameters when identified together.
pub fn identifiability(model: &NaviModel, full_pose: bool) -> NeedleObservability {
    use super::dataset::SplitMix64;
    let limits = JointLimits::NAVI_DEFAULT;
    let mut rng = SplitMix64::new(0x4EED);
    let mut tools = Vec::with_capacity(REFERENCE_POSES);
    let mut arm_rows = Vec::with_capacity(REFERENCE_POSES);
    while tools.len() < REFERENCE_POSES {
        let q = JointVector(core::array::from_fn(|i| {
            limits.lower_rad[i] + (limits.upper_rad[i] - limits.lower_rad[i]) * rng.uniform()
        }));
        if let Ok((t, j)) = model.identification_jacobian(&q) {
            tools.push(t);
            arm_rows.push(j);
        }
    }
    let n = if full_pose { 6 } else { 3 };
    let w = super::calibration::DEFAULT_ROTATION_WEIGHT_MM_PER_RAD;
    let total = super::types::ERROR_PARAMS + NEEDLE_PARAMS;
    let mut jac = DMatrix::<f64>::zeros(REFERENCE_POSES * n, total);
    for (p, (t, ja)) in tools.iter().zip(&arm_rows).enumerate() {
        let jn = needle_jacobian(t, &NeedleParams::NOMINAL);
        for k in 0..n {
            let scale = if k >= 3 { w } else { 1.0 };
            for c in 0..super::types::ERROR_PARAMS {
                jac[(p * n + k, c)] = ja[(k, c)] * scale;
            }
            for c in 0..NEEDLE_PARAMS {
                jac[(p * n + k, super::types::ERROR_PARAMS + c)] = jn[(k, c)] * scale;
            }
        }
    }
    let norms: Vec<f64> = (0..total).map(|c| jac.column(c).norm()).collect();
    let max_norm = norms.iter().copied().fold(0.0, f64::max);
    for (c, &nrm) in norms.iter().enumerate() {
        if nrm > 1e-12 * max_norm {
            jac.column_mut(c).scale_mut(1.0 / nrm);
        }
    }
    let tol = CalibrationOptions::default().rank_tolerance.sqrt();
    let arm_cols: Vec<usize> = (0..super::types::ERROR_PARAMS)
        .filter(|&c| norms[c] > 1e-12 * max_norm)
        .collect();
    let needle_cols: Vec<usize> = (super::types::ERROR_PARAMS..total)
        .filter(|&c| norms[c] > 1e-12 * max_norm)
        .collect();
    // Needle alone.
    let mut identified: Vec<usize> = select_columns(&jac, &needle_cols, tol)
        .into_iter()
        .map(|c| c - super::types::ERROR_PARAMS + 1)
        .collect();
    identified.sort_unstable();
    let needle_block = jac
        .columns(super::types::ERROR_PARAMS, NEEDLE_PARAMS)
        .into_owned();
    let svd = needle_block.svd(false, true);
    let smax = svd.singular_values.max();
    let mut unobservable = Vec::new();
    if let Some(vt) = svd.v_t {
        for (i, &s) in svd.singular_values.iter().enumerate() {
            if s < tol * smax {
                let mut c = [0.0; NEEDLE_PARAMS];
                for (k, v) in c.iter_mut().enumerate() {
                    *v = vt[(i, k)];
                }
                // Sign: largest entry positive, for a stable report.
                let big = c
                    .iter()
                    .copied()
                    .fold(0.0f64, |a, b| if b.abs() > a.abs() { b } else { a });
                if big < 0.0 {
                    c.iter_mut().for_each(|v| *v = -*v);
                }
                unobservable.push(c);
            }
        }
    }
    // Together with the arm: the arm's identifiable set first, then what
    // the needle columns add after projecting it out.
    let arm_sel = select_columns(&jac, &arm_cols, tol);
    let mut all: Vec<usize> = arm_sel.clone();
    all.extend(&needle_cols);
    let joint = select_columns_ordered(&jac, &all, tol);
    let rank_added_to_arm = joint.saturating_sub(arm_sel.len());
    // Which arm columns the needle columns alias: arm columns whose removal
    // lets the needle columns in (the tool-frame block, dk31..dk36).
    let mut aliased_arm_params: Vec<usize> = arm_sel
        .iter()
        .copied()
        .filter(|&c| {
            let mut without: Vec<usize> = arm_sel.iter().copied().filter(|&x| x != c).collect();
            let base = select_columns_ordered(&jac, &without, tol);
            without.extend(&needle_cols);
            select_columns_ordered(&jac, &without, tol) > base
        })
        .map(|c| c + 1)
        .collect();
    aliased_arm_params.sort_unstable();
    NeedleObservability {
        full_pose,
        identified,
        unobservable,
        rank_added_to_arm,
        aliased_arm_params,
    }
}

/// Rank of the columns `cols` (in that order of preference) by Gram-Schmidt.
fn select_columns_ordered(m: &DMatrix<f64>, cols: &[usize], tol: f64) -> usize {
    let mut basis: Vec<nalgebra::DVector<f64>> = Vec::new();
    for &c in cols {
        let mut v = m.column(c).into_owned();
        for u in &basis {
            let d = u.dot(&v);
            v.axpy(-d, u, 1.0);
        }
        let nrm = v.norm();
        if nrm >= tol {
            basis.push(v / nrm);
        }
    }
    basis.len()
}
