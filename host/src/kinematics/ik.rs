//! Inverse kinematics: closed form for the nominal geometry (every branch),
//! Levenberg-Marquardt refinement on the calibrated model seeded by it, and the
//! 5-DoF needle alignment that picks the free roll about the needle axis.

use super::model::{KinematicsError, NaviModel, NominalGeometry, NAVI_GEOMETRY};
use super::types::{
    rot_x, rot_y, rot_z, rotation_log, wrap_angle_rad, JointLimits, JointVector, Pose, JOINTS,
};
use core::f64::consts::{FRAC_PI_2, PI};
use core::fmt;
use nalgebra::{Matrix3, SMatrix, SVector, Vector3};

/// Most branches the closed form can return: 2 (q1) x 2 (elbow) x 2 (wrist).
pub const MAX_BRANCHES: usize = 8;

/// How far outside the joint limits a closed-form seed may lie and still be
/// refined (the calibrated solution differs from the nominal one by less).
pub const SEED_LIMIT_SLACK_RAD: f64 = 0.1;

/// Seeds keep the elbow at least this far from straight: next to the
/// straight elbow the calibrated solutions of both elbow branches lie within
/// a few hundredths of a radian of zero and a seed on zero converges to
/// whichever is nearer, losing a branch.
pub const ELBOW_SEED_MIN_RAD: f64 = 0.1;

/// asin/acos arguments this little beyond +-1 count as reachable (rounding at
/// a straight elbow or an extreme crank angle).
const REACH_TOLERANCE: f64 = 1e-9;

/// Tuning of the numerical refinement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IkOptions {
    pub max_iterations: usize,
    /// Stop iterating below these residuals.
    pub stop_position_mm: f64,
    pub stop_rotation_rad: f64,
    /// A refined solution is accepted as reaching the pose below these.
    pub accept_position_mm: f64,
    pub accept_rotation_rad: f64,
    /// Weight of rotation residuals against position residuals: a rotation
    /// error of 1 rad counts like this many mm (about the tool's lever arm).
    pub rotation_weight_mm_per_rad: f64,
}

impl Default for IkOptions {
    fn default() -> Self {
        Self {
            max_iterations: 60,
            stop_position_mm: 1e-7,
            // The position stop in rotation: 1e-9 rad at the 100 mm
            // rotation weight is 1e-7 mm (1e-10 cost an iteration in 1 of
            // 3 solves for nothing a joint can resolve).
            stop_rotation_rad: 1e-9,
            accept_position_mm: 1e-3,
            accept_rotation_rad: 1e-6,
            rotation_weight_mm_per_rad: 100.0,
        }
    }
}

/// One inverse kinematics solution with its residual on the model used.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IkSolution {
    pub q_rad: JointVector,
    pub position_error_mm: f64,
    pub rotation_error_rad: f64,
    pub iterations: usize,
}

/// Why a pose has no inverse kinematics solution.
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub enum IkError {
    /// No configuration reaches the pose; the residual of the best attempt.
    Unreachable {
        position_error_mm: f64,
        rotation_error_deg: f64,
    },
    /// The pose is reachable only with joint `joint` (1-based) outside its limits.
    OutsideJointLimits {
        joint: usize,
        value_rad: f64,
        lower_rad: f64,
        upper_rad: f64,
    },
    Kinematics(KinematicsError),
}

impl fmt::Display for IkError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Unreachable {
                position_error_mm,
                rotation_error_deg,
            } => write!(
                f,
                "pose unreachable: best residual {position_error_mm:.4} mm, {rotation_error_deg:.4} deg"
            ),
            Self::OutsideJointLimits {
                joint,
                value_rad,
                lower_rad,
                upper_rad,
            } => write!(
                f,
                "pose needs q{joint} = {value_rad:.4} rad, outside its limits [{lower_rad:.4}, {upper_rad:.4}] rad"
            ),
            Self::Kinematics(e) => write!(f, "{e}"),
        }
    }
}

impl std::error::Error for IkError {}

impl From<KinematicsError> for IkError {
    fn from(e: KinematicsError) -> Self {
        Self::Kinematics(e)
    }
}

/// Tool frame in frame 6 (after `Rz(q6)`), nominal: `Dz(c6) Dy(b6) Ry(5pi/4) Dz(-a6)`.
fn tool_in_frame6(g: &NominalGeometry) -> Pose {
    let r = rot_y(5.0 * PI / 4.0);
    Pose::new(
        r,
        Vector3::new(0.0, g.b6_mm, g.c6_mm) + r * Vector3::new(0.0, 0.0, -g.a6_mm),
    )
}

/// The wrist-centre stage of the nominal closed form: frame 6 in base and
/// the q1 branches (one or two), or `None` when the height is out of reach
/// (and not clamped) or not finite.
struct WristStage {
    frame6_in_base: Pose,
    q1s: [f64; 2],
    n_q1: usize,
    height_exact: bool,
}

/// Frame 6 in the tool frame: for Table 1's geometry computed once (its
/// sin/cos and inverse were a few percent of every closed-form stage).
fn frame6_in_tool(g: &NominalGeometry) -> Pose {
    static NAVI: std::sync::OnceLock<Pose> = std::sync::OnceLock::new();
    if *g == NAVI_GEOMETRY {
        return *NAVI.get_or_init(|| tool_in_frame6(&NAVI_GEOMETRY).inverse());
    }
    tool_in_frame6(g).inverse()
}

fn wrist_stage(tool_in_base: &Pose, g: &NominalGeometry, clamp: bool) -> Option<WristStage> {
    let frame6_in_base = tool_in_base.then(&frame6_in_tool(g));
    let w = frame6_in_base.translation_mm;
    // Wrist-centre height depends on q1 only (the coupler translates on a circle).
    let mut s1 = (w.z - (g.d0_mm - g.l2_mm - g.d4_mm)) / g.l1_mm;
    if !s1.is_finite() {
        return None;
    }
    let height_exact = s1.abs() <= 1.0 + REACH_TOLERANCE;
    if s1.abs() > 1.0 {
        if !clamp {
            return None;
        }
        s1 = s1.clamp(-1.0, 1.0);
    }
    let a = s1.asin();
    let q1s = [a, wrap_angle_rad(PI - a)];
    let n_q1 = if (q1s[0] - q1s[1]).abs() < 1e-12 {
        1
    } else {
        2
    };
    Some(WristStage {
        frame6_in_base,
        q1s,
        n_q1,
        height_exact,
    })
}

/// The planar stage for one q1: `(u, v, cos q3, reach exact)`, or `None`
/// when out of reach and not clamped.
fn planar_stage(
    frame6_in_base: &Pose,
    q1: f64,
    g: &NominalGeometry,
    clamp: bool,
) -> Option<(f64, f64, f64, bool)> {
    let w = frame6_in_base.translation_mm;
    let axis_x = g.a0_mm + g.l1_mm * q1.cos() + g.a1_mm;
    let (u, v) = (w.x - axis_x, w.y);
    let mut c3 =
        (u * u + v * v - g.a2_mm * g.a2_mm - g.a3_mm * g.a3_mm) / (2.0 * g.a2_mm * g.a3_mm);
    let reach_exact = c3.abs() <= 1.0 + REACH_TOLERANCE;
    if c3.abs() > 1.0 {
        if !clamp {
            return None;
        }
        c3 = c3.clamp(-1.0, 1.0);
    }
    Some((u, v, c3, reach_exact))
}

/// Both wrist branches for one q1 and elbow sign.
fn elbow_branches(
    frame6_in_base: &Pose,
    q1: f64,
    (u, v, c3): (f64, f64, f64),
    elbow: f64,
    g: &NominalGeometry,
    min_elbow_rad: f64,
) -> [JointVector; 2] {
    let q3 = elbow * c3.acos().max(min_elbow_rad);
    let q2 = v.atan2(u) - (g.a3_mm * q3.sin()).atan2(g.a2_mm + g.a3_mm * q3.cos());
    // Rz(q2 + q3)^T R6 = Rz(q4) Ry(pi/2 - q5) Rz(q6): ZYZ angles.
    let m = rot_z(q2 + q3).transpose() * frame6_in_base.rotation;
    zyz_branches(&m).map(|(a4, b, c6)| {
        JointVector([
            q1,
            wrap_angle_rad(q2),
            wrap_angle_rad(q3),
            wrap_angle_rad(a4),
            wrap_angle_rad(FRAC_PI_2 - b),
            wrap_angle_rad(c6),
        ])
    })
}

/// Candidate joint vectors of the nominal closed form, limits not applied.
/// With `clamp`, out-of-reach acos/asin arguments are clamped so there is
/// always a nearest-configuration seed. Branch `k` is q1 branch `k / 4`,
/// elbow `+` for `k % 4 < 2`, wrist branch `k % 2` (with `clamp`, always).
fn closed_form_candidates(
    tool_in_base: &Pose,
    g: &NominalGeometry,
    clamp: bool,
    min_elbow_rad: f64,
    out: &mut [JointVector; MAX_BRANCHES],
    exact: &mut [bool; MAX_BRANCHES],
) -> usize {
    let Some(ws) = wrist_stage(tool_in_base, g, clamp) else {
        return 0;
    };
    let mut n = 0;
    for &q1 in &ws.q1s[..ws.n_q1] {
        let Some((u, v, c3, reach_exact)) = planar_stage(&ws.frame6_in_base, q1, g, clamp) else {
            continue;
        };
        for elbow in [1.0, -1.0] {
            for q in elbow_branches(&ws.frame6_in_base, q1, (u, v, c3), elbow, g, min_elbow_rad) {
                if n < MAX_BRANCHES {
                    out[n] = q;
                    exact[n] = ws.height_exact && reach_exact;
                    n += 1;
                }
            }
        }
    }
    n
}

/// Branch `k` alone of [`closed_form_candidates`] with `clamp` (the same
/// numbers, a quarter of the work): `None` unless the pose has `n_q1` q1
/// branches (the caller's branch layout) and branch `k` exists.
fn closed_form_branch(
    tool_in_base: &Pose,
    g: &NominalGeometry,
    min_elbow_rad: f64,
    k: usize,
    n_q1: usize,
) -> Option<(JointVector, bool)> {
    let ws = wrist_stage(tool_in_base, g, true)?;
    if ws.n_q1 != n_q1 || k / 4 >= ws.n_q1 {
        return None;
    }
    let q1 = ws.q1s[k / 4];
    let (u, v, c3, reach_exact) = planar_stage(&ws.frame6_in_base, q1, g, true)?;
    let elbow = if k % 4 < 2 { 1.0 } else { -1.0 };
    let q = elbow_branches(&ws.frame6_in_base, q1, (u, v, c3), elbow, g, min_elbow_rad)[k % 2];
    Some((q, ws.height_exact && reach_exact))
}

/// The two ZYZ Euler solutions `(a, b, c)` of `m = Rz(a) Ry(b) Rz(c)`.
fn zyz_branches(m: &Matrix3<f64>) -> [(f64, f64, f64); 2] {
    let sb = m[(0, 2)].hypot(m[(1, 2)]);
    let b = sb.atan2(m[(2, 2)]);
    let (a, c) = if sb > 1e-9 {
        (m[(1, 2)].atan2(m[(0, 2)]), m[(2, 1)].atan2(-m[(2, 0)]))
    } else if m[(2, 2)] > 0.0 {
        // b = 0: only a + c is defined; put it all on c.
        (0.0, m[(1, 0)].atan2(m[(0, 0)]))
    } else {
        // b = pi: only c - a is defined.
        (0.0, m[(1, 0)].atan2(-m[(0, 0)]))
    };
    [(a, b, c), (a + PI, -b, c + PI)]
}

/// Every closed-form solution of the nominal geometry within `limits`.
pub fn closed_form_nominal(
    tool_in_base: &Pose,
    g: &NominalGeometry,
    limits: &JointLimits,
) -> Vec<JointVector> {
    let mut c = [JointVector::ZERO; MAX_BRANCHES];
    let n = closed_form_candidates(
        tool_in_base,
        g,
        false,
        0.0,
        &mut c,
        &mut [false; MAX_BRANCHES],
    );
    c[..n]
        .iter()
        .map(|q| limits.wrap_into(q))
        .filter(|q| limits.violation(q).is_none())
        .map(|q| limits.clamp(&q))
        .collect()
}

/// Weighted 6-vector residual `target - actual` (position mm; rotation vector
/// in base, scaled by the rotation weight).
fn residual(target: &Pose, actual: &Pose, w: f64) -> (SVector<f64, 6>, f64, f64) {
    let dp = target.translation_mm - actual.translation_mm;
    let dr = rotation_log(&(target.rotation * actual.rotation.transpose()));
    let e = SVector::<f64, 6>::new(dp.x, dp.y, dp.z, w * dr.x, w * dr.y, w * dr.z);
    (e, dp.norm(), dr.norm())
}

/// Solves `a x = b` for a symmetric positive definite 6x6 `a` by an
/// unrolled LDL^T factorisation (the LM step; nalgebra's generic Cholesky
/// costs about twice as much at this size). `None` if `a` is not positive
/// definite. Reads only the lower triangle of `a`.
// Index loops read like the textbook factorisation; iterators would not.
#[allow(clippy::needless_range_loop)]
#[inline]
fn solve_spd6(a: &SMatrix<f64, 6, 6>, b: &SVector<f64, 6>) -> Option<SVector<f64, 6>> {
    // LDL^T with the reciprocal pivots kept: 6 divisions and no square
    // root, where L L^T with divisions in both substitutions put 6 sqrt and
    // 18 divisions on one dependency chain (a fifth of the refinement).
    const N: usize = 6;
    let mut l = [[0.0f64; N]; N];
    let mut dd = [0.0f64; N];
    let mut inv_d = [0.0f64; N];
    // ld[k] = l[j][k] * d[k] for the current row j.
    for j in 0..N {
        let mut ld = [0.0f64; N];
        let mut d = a[(j, j)];
        for k in 0..j {
            ld[k] = l[j][k] * dd[k];
            d -= l[j][k] * ld[k];
        }
        if d.is_nan() || d <= 0.0 {
            return None;
        }
        let inv = 1.0 / d;
        dd[j] = d;
        inv_d[j] = inv;
        for i in j + 1..N {
            let mut v = a[(i, j)];
            for k in 0..j {
                v -= l[i][k] * ld[k];
            }
            l[i][j] = v * inv;
        }
    }
    let mut y = [0.0f64; N];
    for i in 0..N {
        let mut v = b[i];
        for k in 0..i {
            v -= l[i][k] * y[k];
        }
        y[i] = v;
    }
    let mut x = SVector::<f64, 6>::zeros();
    for i in (0..N).rev() {
        let mut v = y[i] * inv_d[i];
        for k in i + 1..N {
            v -= l[k][i] * x[k];
        }
        x[i] = v;
    }
    Some(x)
}

/// The Gauss-Newton normal equations `(Jw^T Jw, Jw^T e)` of the weighted
/// Jacobian `Jw` (rotation rows times `w`; `e` is weighted already), lower
/// triangle only (all [`solve_spd6`] reads): half the products of nalgebra's
/// `jt * jw`, which was a fifth of the refinement's time.
// Index loops read like the sums they compute.
#[allow(clippy::needless_range_loop)]
#[inline]
fn normal_equations(
    jac: &SMatrix<f64, 6, 6>,
    e: &SVector<f64, 6>,
    w: f64,
) -> (SMatrix<f64, 6, 6>, SVector<f64, 6>) {
    let w2 = w * w;
    let mut a = SMatrix::<f64, 6, 6>::zeros();
    let mut g = SVector::<f64, 6>::zeros();
    for i in 0..JOINTS {
        let ci = jac.column(i);
        for j in 0..=i {
            let cj = jac.column(j);
            let lin = ci[0] * cj[0] + ci[1] * cj[1] + ci[2] * cj[2];
            let ang = ci[3] * cj[3] + ci[4] * cj[4] + ci[5] * cj[5];
            a[(i, j)] = lin + w2 * ang;
        }
        g[i] = ci[0] * e[0]
            + ci[1] * e[1]
            + ci[2] * e[2]
            + w * (ci[3] * e[3] + ci[4] * e[4] + ci[5] * e[5]);
    }
    (a, g)
}

/// Refines `seed` onto the model by Levenberg-Marquardt. Always returns the best
/// configuration found with its residual; the caller decides acceptance.
pub fn refine(
    model: &NaviModel,
    tool_in_base: &Pose,
    seed: &JointVector,
    opts: &IkOptions,
) -> Result<IkSolution, KinematicsError> {
    let w = opts.rotation_weight_mm_per_rad;
    let mut q = *seed;
    let (tool, mut jac) = model.jacobian(&q)?;
    let (mut e, mut ep, mut er) = residual(tool_in_base, &tool, w);
    let mut cost = e.norm_squared();
    let mut lambda = 1e-6;
    let mut iterations = 0;
    // Cost at the start of the last STALL_WINDOW iterations (ring buffer).
    let mut history = [f64::INFINITY; STALL_WINDOW];
    let accept_cost = opts.accept_position_mm * opts.accept_position_mm;
    while iterations < opts.max_iterations {
        if ep < opts.stop_position_mm && er < opts.stop_rotation_rad {
            break;
        }
        // A stalled refinement (a local minimum off the pose, next to the
        // reach boundary of a branch that cannot get there) would run to
        // the iteration cap: stop it when the last STALL_WINDOW iterations
        // did not halve the cost, or did not lower it at all once accepted.
        let old = history[iterations % STALL_WINDOW];
        let stalled = if cost > accept_cost {
            cost > STALL_FACTOR * old
        } else {
            cost >= old
        };
        if stalled {
            break;
        }
        history[iterations % STALL_WINDOW] = cost;
        iterations += 1;
        let (mut a, g) = normal_equations(&jac, &e, w);
        let scale = a.diagonal().max().max(1.0);
        for i in 0..JOINTS {
            a[(i, i)] += lambda * scale;
        }
        let Some(dq) = solve_spd6(&a, &g) else {
            lambda *= 10.0;
            continue;
        };
        let mut qn = q;
        for i in 0..JOINTS {
            qn.0[i] += dq[i];
        }
        // A step can push q1 past the four-bar's dead point: a failed step.
        let accepted = match model.jacobian(&qn) {
            Ok((tn, jn)) => {
                let (en, epn, ern) = residual(tool_in_base, &tn, w);
                let cn = en.norm_squared();
                if cn < cost {
                    q = qn;
                    jac = jn;
                    (e, ep, er, cost) = (en, epn, ern, cn);
                    true
                } else {
                    false
                }
            }
            Err(_) => false,
        };
        if accepted {
            lambda = (lambda * 0.1).max(1e-15);
        } else {
            lambda *= 10.0;
            if lambda > 1e6 {
                break;
            }
        }
    }
    for v in q.0.iter_mut() {
        *v = wrap_angle_rad(*v);
    }
    Ok(IkSolution {
        q_rad: q,
        position_error_mm: ep,
        rotation_error_rad: er,
        iterations,
    })
}

/// Iterations over which a refinement must make progress.
const STALL_WINDOW: usize = 5;
/// Progress required over [`STALL_WINDOW`] iterations while the residual is
/// above acceptance: the cost must fall below this fraction (converging
/// refinements fall by orders of magnitude).
const STALL_FACTOR: f64 = 0.5;

fn accepted(s: &IkSolution, opts: &IkOptions) -> bool {
    s.position_error_mm <= opts.accept_position_mm
        && s.rotation_error_rad <= opts.accept_rotation_rad
}

/// Seeds within this |cos q5| of the wrist singularity get the retry along
/// the q4/q6 valley when nothing else converged.
const WRIST_SINGULAR_COS: f64 = 0.05;
/// Seeds spread around the q4/q6 valley in that retry.
const WRIST_RETRY_SEEDS: usize = 12;

/// Keeps the violation `(joint, value)` that is least beyond its limit: the
/// one a person can most likely fix (and independent of the seed order).
fn note_violation(slot: &mut Option<(usize, f64)>, v: (usize, f64), limits: &JointLimits) {
    let excess = |(j, x): (usize, f64)| (limits.lower_rad[j] - x).max(x - limits.upper_rad[j]);
    if slot.is_none_or(|old| excess(v) < excess(old)) {
        *slot = Some(v);
    }
}

/// Refined solutions and the reasons seeds failed, while trying seeds.
struct Collector {
    found: Vec<IkSolution>,
    best_residual: Option<IkSolution>,
    /// First seed outside the limits (before refinement).
    limit_violation: Option<(usize, f64)>,
    /// First pose-reaching solution outside the limits: the better reason
    /// to report, whatever order the seeds were tried in.
    solution_violation: Option<(usize, f64)>,
}

impl Collector {
    /// Refines `seed`; returns the refined configuration when it reaches
    /// the pose (inside the limits or not).
    fn try_seed(
        &mut self,
        model: &NaviModel,
        tool_in_base: &Pose,
        seed: &JointVector,
        seed_exact: bool,
        limits: &JointLimits,
        opts: &IkOptions,
    ) -> Option<JointVector> {
        // The error parameters move a solution by far less than this, so a
        // seed this far outside the limits cannot refine into them (a
        // clamped seed says nothing about the limits: the pose is out of reach).
        let seed = &limits.wrap_into(seed);
        if let Some(v) = limits.violation_beyond(seed, SEED_LIMIT_SLACK_RAD) {
            if seed_exact {
                note_violation(&mut self.limit_violation, v, limits);
            }
            return None;
        }
        let Ok(mut s) = refine(model, tool_in_base, seed, opts) else {
            return None;
        };
        // The refinement wraps to (-pi, pi]; bring each angle by a whole
        // turn into its range where the joint has one (q6 = pi is -pi).
        s.q_rad = limits.wrap_into(&s.q_rad);
        if !accepted(&s, opts) {
            if self
                .best_residual
                .is_none_or(|b| s.position_error_mm < b.position_error_mm)
            {
                self.best_residual = Some(s);
            }
            return None;
        }
        if let Some(v) = limits.violation(&s.q_rad) {
            note_violation(&mut self.solution_violation, v, limits);
            return Some(s.q_rad);
        }
        // Within the rounding slack of a limit: put it exactly inside.
        s.q_rad = limits.clamp(&s.q_rad);
        let duplicate = self.found.iter().any(|f| {
            f.q_rad
                .0
                .iter()
                .zip(s.q_rad.0.iter())
                .all(|(a, b)| wrap_angle_rad(a - b).abs() < 1e-6)
        });
        if !duplicate {
            self.found.push(s);
        }
        Some(s.q_rad)
    }
}

/// All inverse kinematics solutions of `tool_in_base` on `model` within
/// `limits`: the nominal closed-form branches refined on the model, deduplicated,
/// best joint-limit margin first.
pub fn solve(
    model: &NaviModel,
    tool_in_base: &Pose,
    limits: &JointLimits,
    opts: &IkOptions,
) -> Result<Vec<IkSolution>, IkError> {
    solve_seeds(model, tool_in_base, limits, opts, false)
}

/// Seeds whose closed-form value lies this far outside the limits are not
/// corrected at all: the correction moves a seed by the error parameters'
/// effect (hundredths of a radian), so it cannot come back within
/// [`SEED_LIMIT_SLACK_RAD`]. (The elbow floor [`ELBOW_SEED_MIN_RAD`] moves
/// q3 only next to 0, far inside its limits.)
pub const SEED_SKIP_RAD: f64 = SEED_LIMIT_SLACK_RAD + 0.1;

/// [`solve`] and [`solve_best`]: with `first_only`, seeds are refined in
/// order of joint-limit margin and the first accepted solution ends it.
fn solve_seeds(
    model: &NaviModel,
    tool_in_base: &Pose,
    limits: &JointLimits,
    opts: &IkOptions,
    first_only: bool,
) -> Result<Vec<IkSolution>, IkError> {
    let mut seeds = [JointVector::ZERO; MAX_BRANCHES];
    let mut exact = [false; MAX_BRANCHES];
    // Clamped: next to the nominal reach boundary (elbow straight) the
    // calibrated robot may reach poses the nominal one cannot; the clamped
    // configuration is still the right seed.
    let g = model.geometry();
    let mut acc = Collector {
        found: Vec::with_capacity(MAX_BRANCHES),
        best_residual: None,
        limit_violation: None,
        solution_violation: None,
    };
    // Which seeds are worth refining at all.
    let mut live = [false; MAX_BRANCHES];
    // The limit violation of each skipped exact seed, reported in seed order.
    let mut skipped: [Option<(usize, f64)>; MAX_BRANCHES] = [None; MAX_BRANCHES];
    // The closed form of closed_form_candidates (clamped, same branch
    // layout), but a q1 branch far outside q1's limits (the second q1
    // branch, almost always) stops before its planar and wrist stages.
    let (n, n_q1) = match wrist_stage(tool_in_base, g, true) {
        None => (0, 0),
        Some(ws) => {
            for a in 0..ws.n_q1 {
                let q1 = ws.q1s[a];
                let Some((u, v, c3, reach_exact)) = planar_stage(&ws.frame6_in_base, q1, g, true)
                else {
                    continue;
                };
                let ex = ws.height_exact && reach_exact;
                // q1 alone, the other joints centred: only q1 can be flagged.
                let mut probe = JointVector(core::array::from_fn(|i| {
                    0.5 * (limits.lower_rad[i] + limits.upper_rad[i])
                }));
                probe.0[0] = q1;
                let q1_outside = limits.violation_beyond(&limits.wrap_into(&probe), SEED_SKIP_RAD);
                for (e, elbow) in [1.0, -1.0].into_iter().enumerate() {
                    let k = 4 * a + 2 * e;
                    exact[k] = ex;
                    exact[k + 1] = ex;
                    if let Some(v) = q1_outside {
                        seeds[k].0[0] = q1;
                        seeds[k + 1].0[0] = q1;
                        skipped[k] = ex.then_some(v);
                        skipped[k + 1] = ex.then_some(v);
                        continue;
                    }
                    let [s0, s1] =
                        elbow_branches(&ws.frame6_in_base, q1, (u, v, c3), elbow, g, 0.0);
                    seeds[k] = s0;
                    seeds[k + 1] = s1;
                    for i in [k, k + 1] {
                        match limits.violation_beyond(&limits.wrap_into(&seeds[i]), SEED_SKIP_RAD) {
                            Some(v) => skipped[i] = exact[i].then_some(v),
                            None => live[i] = true,
                        }
                    }
                }
            }
            (4 * ws.n_q1, ws.n_q1)
        }
    };
    let mut order: [usize; MAX_BRANCHES] = core::array::from_fn(|i| i);
    let order = &mut order[..n];
    if first_only {
        // Best margin first: the first accepted one is almost always the
        // solution `solve` ranks first, at a fraction of the work.
        let mut margin = [f64::NEG_INFINITY; MAX_BRANCHES];
        for i in 0..n {
            margin[i] = limits.margin(&limits.wrap_into(&seeds[i]));
        }
        order.sort_by(|&a, &b| margin[b].total_cmp(&margin[a]));
    }
    let mut refined: [Option<JointVector>; MAX_BRANCHES] = [None; MAX_BRANCHES];
    for &i in order.iter() {
        if !live[i] {
            if let Some(v) = skipped[i] {
                note_violation(&mut acc.limit_violation, v, limits);
            }
            continue;
        }
        // One correction of the seed by the calibrated model: if the model
        // puts CF(X) at E X, solve the closed form again for
        // X = E^-1 T = T P^-1 T. Base tilts of 0.2 deg move the tool by
        // millimetres, enough to send a near-straight elbow to the wrong
        // branch without this. Only the seed's own branch is recomputed,
        // and only when the seed is about to be refined.
        // The other wrist branch of a refined solution: the calibrated
        // solution flipped at the wrist (q4 + pi, pi - q5, q6 + pi) is as
        // close to it as the corrected nominal seed, without its FK and
        // closed form (a fifth of `solve`'s time).
        let flipped = (i % 2 == 1).then(|| refined[i - 1]).flatten().map(|q| {
            JointVector([
                q.0[0],
                q.0[1],
                q.0[2],
                wrap_angle_rad(q.0[3] + PI),
                wrap_angle_rad(PI - q.0[4]),
                wrap_angle_rad(q.0[5] + PI),
            ])
        });
        if let Some(q) = flipped {
            seeds[i] = q;
        } else {
            let corrected = model
                .tool_in_base(&seeds[i])
                .ok()
                .and_then(|p| {
                    let x = tool_in_base.then(&p.inverse()).then(tool_in_base);
                    // Same branch layout (same number of q1 branches): same index.
                    closed_form_branch(&x, g, ELBOW_SEED_MIN_RAD, i, n_q1)
                })
                .or_else(|| closed_form_branch(tool_in_base, g, ELBOW_SEED_MIN_RAD, i, n_q1));
            if let Some((q, corrected_exact)) = corrected {
                seeds[i] = q;
                exact[i] = exact[i] || corrected_exact;
            }
        }
        refined[i] = acc.try_seed(model, tool_in_base, &seeds[i], exact[i], limits, opts);
        if first_only && !acc.found.is_empty() {
            break;
        }
    }
    if acc.found.is_empty() {
        // Next to the wrist singularity (q5 = +-pi/2) only q6 -+ q4 is fixed
        // by the nominal closed form; the calibrated solution can lie far
        // along that nearly flat valley. Only on failure: retry along it.
        'retry: for &i in order.iter() {
            let (seed, seed_exact) = (&seeds[i], exact[i]);
            if !live[i] || seed.0[4].cos().abs() > WRIST_SINGULAR_COS {
                continue;
            }
            let sign = if seed.0[4].sin() > 0.0 { -1.0 } else { 1.0 };
            for k in 1..WRIST_RETRY_SEEDS {
                let t = 2.0 * PI * k as f64 / WRIST_RETRY_SEEDS as f64;
                let mut q = *seed;
                q.0[3] = wrap_angle_rad(q.0[3] + t);
                q.0[5] = wrap_angle_rad(q.0[5] + sign * t);
                acc.try_seed(model, tool_in_base, &q, seed_exact, limits, opts);
                if first_only && !acc.found.is_empty() {
                    break 'retry;
                }
            }
        }
    }
    let Collector {
        mut found,
        best_residual,
        limit_violation,
        solution_violation,
    } = acc;
    if found.is_empty() {
        if let Some((joint, value_rad)) = solution_violation.or(limit_violation) {
            return Err(IkError::OutsideJointLimits {
                joint: joint + 1,
                value_rad,
                lower_rad: limits.lower_rad[joint],
                upper_rad: limits.upper_rad[joint],
            });
        }
        let (position_error_mm, rotation_error_deg) = best_residual
            .map(|b| (b.position_error_mm, b.rotation_error_rad.to_degrees()))
            .unwrap_or((f64::INFINITY, f64::INFINITY));
        return Err(IkError::Unreachable {
            position_error_mm,
            rotation_error_deg,
        });
    }
    found.sort_by(|a, b| limits.margin(&b.q_rad).total_cmp(&limits.margin(&a.q_rad)));
    Ok(found)
}

/// One solution of [`solve`], the one farthest from the joint limits as
/// far as the seeds tell: seeds are refined in order of their limit margin
/// and the first accepted solution is returned (the rest are not computed).
pub fn solve_best(
    model: &NaviModel,
    tool_in_base: &Pose,
    limits: &JointLimits,
    opts: &IkOptions,
) -> Result<IkSolution, IkError> {
    let all = solve_seeds(model, tool_in_base, limits, opts, true)?;
    all.first().copied().ok_or(IkError::Unreachable {
        position_error_mm: f64::INFINITY,
        rotation_error_deg: f64::INFINITY,
    })
}

/// Coarse roll grid of the needle alignment (about the needle axis).
pub const ROLL_GRID_STEPS: usize = 36;

/// A needle alignment: tool pose, roll chosen about the needle axis and its IK solution.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NeedleAlignment {
    /// The tool pose the solution reaches.
    pub tool_in_base: Pose,
    /// The needle pose (equal to `tool_in_base` for the nominal needle).
    pub needle_in_base: Pose,
    /// Rotation about the needle (tool x) axis applied to `needle_in_base`.
    pub roll_rad: f64,
    pub solution: IkSolution,
}

/// 5-DoF needle alignment: tool origin at `tip_mm`, tool x axis along the x axis
/// of `needle_in_base` (its rotation), free roll about that axis chosen to
/// maximise the joint-limit margin (nominal closed form on a roll grid, then a
/// local search), finally refined on the calibrated model.
pub fn align_needle(
    model: &NaviModel,
    needle_rotation_in_base: &Matrix3<f64>,
    tip_mm: &Vector3<f64>,
    limits: &JointLimits,
    opts: &IkOptions,
) -> Result<NeedleAlignment, IkError> {
    align_needle_with(
        model,
        &Pose::IDENTITY,
        needle_rotation_in_base,
        tip_mm,
        limits,
        opts,
    )
}

/// [`align_needle`] for a needle frame that is not the tool frame:
/// `tool_in_needle` (from [`super::needle::NeedleParams::tool_in_needle`])
/// maps each candidate needle pose to the tool pose the IK must reach.
pub fn align_needle_with(
    model: &NaviModel,
    tool_in_needle: &Pose,
    needle_rotation_in_base: &Matrix3<f64>,
    tip_mm: &Vector3<f64>,
    limits: &JointLimits,
    opts: &IkOptions,
) -> Result<NeedleAlignment, IkError> {
    let g = model.geometry();
    let needle_at = |roll: f64| Pose::new(needle_rotation_in_base * rot_x(roll), *tip_mm);
    let pose_at = |roll: f64| needle_at(roll).then(tool_in_needle);
    let best_margin = |roll: f64| -> f64 {
        closed_form_nominal(&pose_at(roll), g, limits)
            .iter()
            .map(|q| limits.margin(q))
            .fold(f64::NEG_INFINITY, f64::max)
    };
    let step = 2.0 * PI / ROLL_GRID_STEPS as f64;
    let mut best = (f64::NEG_INFINITY, 0.0);
    for i in 0..ROLL_GRID_STEPS {
        let roll = -PI + step * i as f64;
        let m = best_margin(roll);
        if m > best.0 {
            best = (m, roll);
        }
    }
    // Local refinement by successive halving of the step around the best roll.
    let mut h = step / 2.0;
    while h > 1e-3 {
        for cand in [best.1 - h, best.1 + h] {
            let m = best_margin(cand);
            if m > best.0 {
                best = (m, cand);
            }
        }
        h /= 2.0;
    }
    let roll_candidates = if best.0.is_finite() {
        vec![best.1]
    } else {
        // No nominal branch anywhere: let the refinement try every grid roll.
        (0..ROLL_GRID_STEPS)
            .map(|i| -PI + step * i as f64)
            .collect()
    };
    let mut last_err = None;
    for roll in roll_candidates {
        let target = pose_at(roll);
        match solve_best(model, &target, limits, opts) {
            Ok(solution) => {
                return Ok(NeedleAlignment {
                    tool_in_base: target,
                    needle_in_base: needle_at(roll),
                    roll_rad: wrap_angle_rad(roll),
                    solution,
                })
            }
            Err(e) => {
                last_err = Some(match (last_err, e) {
                    // Keep the most informative reason: a limit violation beats
                    // a residual, a smaller residual beats a larger one.
                    (Some(IkError::OutsideJointLimits { .. }), _) => last_err.unwrap_or(e),
                    (
                        Some(IkError::Unreachable {
                            position_error_mm: a,
                            ..
                        }),
                        IkError::Unreachable {
                            position_error_mm: b,
                            ..
                        },
                    ) if a < b => last_err.unwrap_or(e),
                    _ => e,
                })
            }
        }
    }
    Err(last_err.unwrap_or(IkError::Unreachable {
        position_error_mm: f64::INFINITY,
        rotation_error_deg: f64::INFINITY,
    }))
}
