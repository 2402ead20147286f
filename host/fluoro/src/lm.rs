//! A dense Levenberg-Marquardt solver (Marquardt's diagonal scaling, the
//! damping raised on a rejected step and lowered on an accepted one) for the
//! calibration's bundle of intrinsics, distortion and board poses. The
//! caller supplies the residuals and their Jacobian.

use nalgebra::{DMatrix, DVector};

/// Outcome of a solve.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LmReport {
    pub iterations: usize,
    /// Sum of squared residuals at the start and the end.
    pub initial_cost: f64,
    pub final_cost: f64,
    /// The last step was below the tolerance or the cost stopped falling.
    pub converged: bool,
}

/// Minimises `|r(p)|^2` from `params`. `residuals(p)` returns `None` when
/// `p` is outside the model's domain (the step is then rejected);
/// `jacobian(p)` returns `dr/dp` (rows: residuals).
pub fn minimise<R, J>(
    params: &mut DVector<f64>,
    residuals: R,
    jacobian: J,
    max_iterations: usize,
) -> Option<LmReport>
where
    R: Fn(&DVector<f64>) -> Option<DVector<f64>>,
    J: Fn(&DVector<f64>) -> DMatrix<f64>,
{
    let mut r = residuals(params)?;
    let initial_cost = r.norm_squared();
    let mut cost = initial_cost;
    let mut lambda = 1e-3;
    let mut converged = false;
    let mut iterations = 0;
    let n = params.len();
    while iterations < max_iterations {
        iterations += 1;
        let j = jacobian(params);
        let jtj = j.transpose() * &j;
        let jtr = j.transpose() * &r;
        let mut accepted = false;
        for _ in 0..12 {
            let mut a = jtj.clone();
            for i in 0..n {
                a[(i, i)] += lambda * jtj[(i, i)].max(1e-12);
            }
            let Some(step) = a.cholesky().map(|c| c.solve(&(-&jtr))) else {
                lambda *= 10.0;
                continue;
            };
            let trial = &*params + &step;
            match residuals(&trial) {
                Some(rt) if rt.norm_squared() < cost => {
                    let new_cost = rt.norm_squared();
                    let small_step = step.norm() <= 1e-12 * (params.norm() + 1e-12);
                    let small_gain = cost - new_cost <= 1e-14 * cost;
                    *params = trial;
                    r = rt;
                    cost = new_cost;
                    lambda = (lambda / 5.0).max(1e-12);
                    accepted = true;
                    if small_step || small_gain {
                        converged = true;
                    }
                    break;
                }
                _ => lambda *= 10.0,
            }
        }
        if !accepted {
            // No step lowers the cost: a minimum to working precision.
            converged = true;
        }
        if converged {
            break;
        }
    }
    Some(LmReport {
        iterations,
        initial_cost,
        final_cost: cost,
        converged,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fits_an_exponential_curve() {
        // y = a exp(b x) sampled without noise.
        let xs: Vec<f64> = (0..20).map(|i| i as f64 * 0.1).collect();
        let ys: Vec<f64> = xs.iter().map(|x| 2.5 * (-1.3 * x).exp()).collect();
        let res = |p: &DVector<f64>| {
            Some(DVector::from_iterator(
                xs.len(),
                xs.iter().zip(&ys).map(|(x, y)| p[0] * (p[1] * x).exp() - y),
            ))
        };
        let jac = |p: &DVector<f64>| {
            DMatrix::from_fn(xs.len(), 2, |i, k| {
                let e = (p[1] * xs[i]).exp();
                if k == 0 {
                    e
                } else {
                    p[0] * xs[i] * e
                }
            })
        };
        let mut p = DVector::from_vec(vec![1.0, 0.0]);
        let rep = minimise(&mut p, res, jac, 200).unwrap();
        assert!(rep.converged && rep.final_cost < 1e-20, "{rep:?}");
        assert!((p[0] - 2.5).abs() < 1e-9 && (p[1] + 1.3).abs() < 1e-9);
    }
}
