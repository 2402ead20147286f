//! Non-linear refinement on SE(3): the maximum-likelihood `base_in_ref` and
//! `tool_in_ee` under the stated noise of the tracker and the robot.
//!
//! Residual of pose `i`: `r_i = [Log(R_p^T R_m); t_m - t_p]` with the
//! measured tool pose `(R_m, t_m)` and the predicted one
//! `base_in_ref * ee_in_base_i * tool_in_ee`. Noise model: the tracker's
//! rotation `R_m Exp(w)` and position `t_m + n`, the robot's `R_B Exp(w_B)`
//! and `t_B + n_B`, each component independent Gaussian with the stated
//! standard deviations. To first order `r_i` has covariance
//! `S_i = diag(sr_A^2 I, (st_A^2 + st_B^2) I) + sr_B^2 G G^T`, with
//! `G = [-R_Z^T; R_X R_B [t_Z]x]` (the robot's rotation noise moves the
//! tool origin through the lever `t_Z` of `tool_in_ee`). Levenberg-Marquardt
//! minimises `sum r_i^T S_i^-1 r_i` over the 12 parameters (right-multiplied
//! rotation increments and additive translations of both unknowns), with
//! the analytic Jacobian and `S_i` re-evaluated at every iterate.

use crate::data::PosePair;
use crate::error::HandEyeError;
use crate::se3::{exp_so3, from_parts, left_jacobian_inv, log_so3, parts, skew};
use crate::{Calibration, NoiseModel};
use nalgebra::{Cholesky, Matrix3, SMatrix, SVector, Vector3};

type M6 = SMatrix<f64, 6, 6>;
type M6x12 = SMatrix<f64, 6, 12>;
type M12 = SMatrix<f64, 12, 12>;
type V12 = SVector<f64, 12>;

/// Most Levenberg-Marquardt iterations.
pub const MAX_ITERATIONS: usize = 100;

/// What the refinement did.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct RefineInfo {
    pub iterations: usize,
    /// `sum r^T S^-1 r` at the start and at the end (dimensionless; about
    /// `6 n - 12` when the stated noise is right).
    pub start_cost: f64,
    pub final_cost: f64,
}

struct State {
    rx: Matrix3<f64>,
    tx: Vector3<f64>,
    rz: Matrix3<f64>,
    tz: Vector3<f64>,
}

impl State {
    fn of(c: &Calibration) -> Self {
        let (rx, tx) = parts(&c.base_in_ref);
        let (rz, tz) = parts(&c.tool_in_ee);
        Self { rx, tx, rz, tz }
    }

    fn calibration(&self) -> Calibration {
        Calibration {
            base_in_ref: from_parts(&self.rx, &self.tx),
            tool_in_ee: from_parts(&self.rz, &self.tz),
        }
    }

    fn step(&self, d: &V12) -> Self {
        let phx = Vector3::new(d[0], d[1], d[2]);
        let rhx = Vector3::new(d[3], d[4], d[5]);
        let phz = Vector3::new(d[6], d[7], d[8]);
        let rhz = Vector3::new(d[9], d[10], d[11]);
        Self {
            rx: self.rx * exp_so3(&phx),
            tx: self.tx + rhx,
            rz: self.rz * exp_so3(&phz),
            tz: self.tz + rhz,
        }
    }
}

/// Stated standard deviations in rad and mm.
struct Sigmas {
    rot_a: f64,
    trans_a: f64,
    rot_b: f64,
    trans_b: f64,
}

pub(crate) fn check_noise(n: &NoiseModel) -> Result<(), HandEyeError> {
    for (what, v, positive) in [
        ("tracker noise (mm)", n.tracker_mm, true),
        ("tracker noise (deg)", n.tracker_deg, true),
        ("robot noise (mm)", n.robot_mm, false),
        ("robot noise (deg)", n.robot_deg, false),
    ] {
        if !v.is_finite() || v < 0.0 || (positive && v <= 0.0) {
            return Err(HandEyeError::BadNoise { what, value: v });
        }
    }
    Ok(())
}

/// Whitened residual (6) and Jacobian (6x12) of one pose; `None` when the
/// covariance is not positive definite.
fn whitened(s: &State, p: &PosePair, sg: &Sigmas) -> Option<(SVector<f64, 6>, M6x12)> {
    let (rm, tm) = parts(&p.tool_in_ref);
    let (rb, tb) = parts(&p.ee_in_base);
    let rbz = rb * s.rz;
    let rp = s.rx * rbz;
    let w = tb + rb * s.tz;
    let tp = s.tx + s.rx * w;
    let r_rot = log_so3(&(rp.transpose() * rm));
    let r_t = tm - tp;
    let jl = left_jacobian_inv(&r_rot);
    let mut j = M6x12::zeros();
    j.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&(-jl * rbz.transpose()));
    j.fixed_view_mut::<3, 3>(0, 6).copy_from(&(-jl));
    j.fixed_view_mut::<3, 3>(3, 0).copy_from(&(s.rx * skew(&w)));
    j.fixed_view_mut::<3, 3>(3, 3)
        .copy_from(&(-Matrix3::identity()));
    j.fixed_view_mut::<3, 3>(3, 9).copy_from(&(-(s.rx * rb)));
    let mut g = SMatrix::<f64, 6, 3>::zeros();
    g.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&(-s.rz.transpose()));
    g.fixed_view_mut::<3, 3>(3, 0)
        .copy_from(&(s.rx * rb * skew(&s.tz)));
    let mut cov = M6::zeros();
    for k in 0..3 {
        cov[(k, k)] = sg.rot_a * sg.rot_a;
        cov[(k + 3, k + 3)] = sg.trans_a * sg.trans_a + sg.trans_b * sg.trans_b;
    }
    cov += sg.rot_b * sg.rot_b * g * g.transpose();
    let l = Cholesky::new(cov)?.l();
    let mut r = SVector::<f64, 6>::zeros();
    r.fixed_rows_mut::<3>(0).copy_from(&r_rot);
    r.fixed_rows_mut::<3>(3).copy_from(&r_t);
    let rw = l.solve_lower_triangular(&r)?;
    let jw = l.solve_lower_triangular(&j)?;
    Some((rw, jw))
}

fn sigmas(n: &NoiseModel) -> Sigmas {
    Sigmas {
        rot_a: n.tracker_deg.to_radians(),
        trans_a: n.tracker_mm,
        rot_b: n.robot_deg.to_radians(),
        trans_b: n.robot_mm,
    }
}

/// `sum r^T S^-1 r` of `cal` (the refinement's cost; what picks the better
/// closed form to start from).
pub fn weighted_cost(poses: &[PosePair], cal: &Calibration, noise: &NoiseModel) -> f64 {
    let s = State::of(cal);
    let sg = sigmas(noise);
    poses
        .iter()
        .map(|p| whitened(&s, p, &sg).map_or(f64::INFINITY, |(r, _)| r.norm_squared()))
        .sum()
}

fn normal_equations(s: &State, poses: &[PosePair], sg: &Sigmas) -> Option<(M12, V12, f64)> {
    let mut h = M12::zeros();
    let mut g = V12::zeros();
    let mut cost = 0.0;
    for p in poses {
        let (r, j) = whitened(s, p, sg)?;
        h += j.transpose() * j;
        g += j.transpose() * r;
        cost += r.norm_squared();
    }
    Some((h, g, cost))
}

/// Refines `start` (see the module doc).
pub fn refine(
    poses: &[PosePair],
    start: &Calibration,
    noise: &NoiseModel,
) -> Result<(Calibration, RefineInfo), HandEyeError> {
    check_noise(noise)?;
    let sg = sigmas(noise);
    let mut s = State::of(start);
    let singular = HandEyeError::Singular {
        what: "the refinement's normal equations",
    };
    let (mut h, mut g, mut cost) = normal_equations(&s, poses, &sg).ok_or(singular.clone())?;
    let start_cost = cost;
    let mut lambda = 1e-6;
    for it in 1..=MAX_ITERATIONS {
        let mut accepted = false;
        while lambda < 1e12 {
            let mut damped = h;
            for k in 0..12 {
                damped[(k, k)] += lambda * h[(k, k)].max(1e-12);
            }
            let Some(d) = Cholesky::new(damped).map(|c| c.solve(&(-g))) else {
                lambda *= 10.0;
                continue;
            };
            let trial = s.step(&d);
            match normal_equations(&trial, poses, &sg) {
                Some((h2, g2, c2)) if c2 <= cost => {
                    let converged = d.norm() < 1e-13 * (1.0 + s.tx.norm() + s.tz.norm())
                        || (cost - c2) <= 1e-15 * cost.max(1e-300);
                    s = trial;
                    h = h2;
                    g = g2;
                    cost = c2;
                    lambda = (lambda * 0.1).max(1e-12);
                    accepted = true;
                    if converged {
                        return Ok((
                            s.calibration(),
                            RefineInfo {
                                iterations: it,
                                start_cost,
                                final_cost: cost,
                            },
                        ));
                    }
                    break;
                }
                _ => lambda *= 10.0,
            }
        }
        if !accepted {
            // No step reduces the cost: at the minimum to rounding.
            return Ok((
                s.calibration(),
                RefineInfo {
                    iterations: it,
                    start_cost,
                    final_cost: cost,
                },
            ));
        }
    }
    Err(HandEyeError::NoConvergence {
        iterations: MAX_ITERATIONS,
    })
}
