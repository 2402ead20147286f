//! Constant-acceleration Kalman filter on the circle centre (thesis eq. 3.2,
//! Algorithm 4): per image axis the state is `[u, u', u'']` with
//! `A = [[1, dt, dt^2/2], [0, 1, dt], [0, 0, 1]]` (`dt` in frames, 1 at the
//! nominal frame rate as in eq. 3.2), `C = [1 0 0]`, `Q = q I` (process
//! variance 0.1, the thesis's "diagonal, normalised"), `R = 1`. The two axes
//! are independent (diagonal Q and R), so they are filtered separately.
//! Initialisation (the thesis leaves it open): the first measurement, zero
//! velocity and acceleration, `P0 = diag(R, 100, 10)`: the velocity is
//! unknown (a vessel may move several pixels per frame), so the first
//! frames learn it quickly instead of lagging behind it.

use nalgebra::{Matrix3, RowVector3, Vector3};

/// Filter parameters.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct KalmanParams {
    /// Diagonal of Q (pixels^2 per frame, normalised as in the thesis).
    pub process_var: f64,
    /// R (pixels^2).
    pub measurement_var: f64,
    /// Nominal frame period (s): `dt = (t - t_prev) / frame_period_s` frames.
    pub frame_period_s: f64,
    /// Diagonal of P0 (position, velocity, acceleration variances) at the
    /// first measurement.
    pub initial_var: [f64; 3],
}

impl Default for KalmanParams {
    fn default() -> Self {
        Self {
            process_var: 0.1,
            measurement_var: 1.0,
            frame_period_s: 0.1,
            initial_var: [1.0, 100.0, 10.0],
        }
    }
}

/// One axis: state `[x, x', x'']` (pixels, per frame, per frame^2).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Axis {
    pub x: Vector3<f64>,
    pub p: Matrix3<f64>,
}

impl Axis {
    fn new(z: f64, p0: [f64; 3]) -> Self {
        Self {
            x: Vector3::new(z, 0.0, 0.0),
            p: Matrix3::from_diagonal(&Vector3::from(p0)),
        }
    }

    /// Transition matrix of eq. 3.2 for a step of `dt` frames.
    pub fn transition(dt: f64) -> Matrix3<f64> {
        Matrix3::new(1.0, dt, 0.5 * dt * dt, 0.0, 1.0, dt, 0.0, 0.0, 1.0)
    }

    fn predict(&mut self, dt: f64, q: f64) {
        let a = Self::transition(dt);
        self.x = a * self.x;
        self.p = a * self.p * a.transpose() + Matrix3::identity() * q;
    }

    fn update(&mut self, z: f64, r: f64) {
        let c = RowVector3::new(1.0, 0.0, 0.0);
        let s = (c * self.p * c.transpose())[0] + r;
        let k = self.p * c.transpose() / s;
        let residual = z - self.x[0];
        self.x += k * residual;
        self.p = (Matrix3::identity() - k * c) * self.p;
    }
}

/// Step in frames between two timestamps. A repeated or out-of-order
/// timestamp is a zero step, never a backwards extrapolation; a non-finite
/// one (bad period) is one nominal frame.
fn dt_frames(period_s: f64, t_prev: f64, t_s: f64) -> f64 {
    let dt = (t_s - t_prev) / period_s;
    if dt.is_finite() {
        dt.max(0.0)
    } else {
        1.0
    }
}

/// The filter on `(u, v)`.
#[derive(Debug, Clone, PartialEq)]
pub struct CentreFilter {
    params: KalmanParams,
    state: Option<([Axis; 2], f64)>,
}

impl CentreFilter {
    pub fn new(params: KalmanParams) -> Self {
        Self {
            params,
            state: None,
        }
    }

    /// Whether a measurement has initialised the filter.
    pub fn is_initialised(&self) -> bool {
        self.state.is_some()
    }

    /// Forgets the track (the next measurement initialises again).
    pub fn reset(&mut self) {
        self.state = None;
    }

    /// The state predicted at `t_s` without changing the filter (the crop
    /// centre of the next frame); `None` before initialisation.
    pub fn peek(&self, t_s: f64) -> Option<[f64; 2]> {
        let (axes, t_prev) = self.state.as_ref()?;
        let a = Axis::transition(dt_frames(self.params.frame_period_s, *t_prev, t_s));
        Some([(a * axes[0].x)[0], (a * axes[1].x)[0]])
    }

    /// Predicts to `t_s` and corrects with the measured centre `z` (or
    /// initialises with it); returns the filtered centre.
    pub fn update(&mut self, z: [f64; 2], t_s: f64) -> [f64; 2] {
        let (q, r) = (self.params.process_var, self.params.measurement_var);
        match self.state.as_mut() {
            None => {
                let p0 = self.params.initial_var;
                self.state = Some(([Axis::new(z[0], p0), Axis::new(z[1], p0)], t_s));
            }
            Some((axes, t_prev)) => {
                let dt = dt_frames(self.params.frame_period_s, *t_prev, t_s);
                for (axis, zi) in axes.iter_mut().zip(z) {
                    axis.predict(dt, q);
                    axis.update(zi, r);
                }
                *t_prev = t_s;
            }
        }
        self.centre().unwrap_or(z)
    }

    /// Predicts to `t_s` without a measurement (a frame with no detection);
    /// returns the prediction, `None` before initialisation.
    pub fn predict(&mut self, t_s: f64) -> Option<[f64; 2]> {
        let q = self.params.process_var;
        let (axes, t_prev) = self.state.as_mut()?;
        let dt = dt_frames(self.params.frame_period_s, *t_prev, t_s);
        for axis in axes.iter_mut() {
            axis.predict(dt, q);
        }
        *t_prev = t_s;
        self.centre()
    }

    /// Current estimate of the centre.
    pub fn centre(&self) -> Option<[f64; 2]> {
        self.state.as_ref().map(|(a, _)| [a[0].x[0], a[1].x[0]])
    }

    /// Current per-axis states (for inspection and tests).
    pub fn axes(&self) -> Option<&[Axis; 2]> {
        self.state.as_ref().map(|(a, _)| a)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_step_matches_the_hand_computation() {
        // P0 = I (set here; the default is diag(1, 100, 10)), Q = 0.1 I,
        // dt = 1: P- = A A^T + Q
        //   = [[2.35, 1.5, 0.5], [1.5, 2.1, 1.0], [0.5, 1.0, 1.1]];
        // K = P-[:, 0] / (2.35 + 1) = [2.35, 1.5, 0.5] / 3.35;
        // x = [10, 0, 0] + K * (13.35 - 10) = [12.35, 1.5, 0.5].
        let mut f = CentreFilter::new(KalmanParams {
            initial_var: [1.0; 3],
            ..KalmanParams::default()
        });
        f.update([10.0, -4.0], 0.0);
        let out = f.update([13.35, -4.0], 0.1);
        assert!((out[0] - 12.35).abs() < 1e-12, "{out:?}");
        assert!((out[1] + 4.0).abs() < 1e-12, "{out:?}");
        let u = &f.axes().unwrap()[0];
        assert!((u.x[1] - 1.5).abs() < 1e-12 && (u.x[2] - 0.5).abs() < 1e-12);
        // P+ = (I - K C) P-: P+[0][0] = 2.35 * (1 - 2.35 / 3.35) = 2.35 / 3.35.
        assert!((u.p[(0, 0)] - 2.35 / 3.35).abs() < 1e-12);
        assert!((u.p[(1, 1)] - (2.1 - 1.5 * 1.5 / 3.35)).abs() < 1e-12);
    }

    #[test]
    fn prediction_follows_eq_3_2() {
        let mut f = CentreFilter::new(KalmanParams::default());
        f.update([0.0, 0.0], 0.0);
        f.update([1.0, 0.0], 0.1);
        let x = f.axes().unwrap()[0].x;
        let expect = x[0] + x[1] + 0.5 * x[2];
        assert!((f.peek(0.2).unwrap()[0] - expect).abs() < 1e-12);
        assert!((f.predict(0.2).unwrap()[0] - expect).abs() < 1e-12);
        f.reset();
        assert!(f.predict(0.3).is_none() && !f.is_initialised());
    }

    #[test]
    fn a_constant_velocity_track_converges() {
        let mut f = CentreFilter::new(KalmanParams::default());
        let mut out = [0.0; 2];
        for k in 0..200 {
            out = f.update([2.0 * k as f64, 5.0], k as f64 * 0.1);
        }
        assert!((out[0] - 398.0).abs() < 1e-3, "{out:?}");
    }
}
