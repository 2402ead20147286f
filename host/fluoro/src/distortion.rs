//! The lens distortion model of the thesis (eqs. 63-65), applied to
//! normalised image coordinates `(x, y) = (X/Z, Y/Z)` in the camera frame:
//!
//! ```text
//! r2 = x^2 + y^2
//! x' = (1 + a0 r2 + a1 r2^2 + a2 r2^3) x + (p0 + p2 r2)(r2 + 2 x^2) + 2 (p1 + p3 r2) x y + s0 r2
//! y' = (1 + a0 r2 + a1 r2^2 + a2 r2^3) y + (p1 + p3 r2)(r2 + 2 y^2) + 2 (p0 + p2 r2) x y + s1 r2
//! ```
//!
//! How the thesis is read: eq. 64 multiplies the radial factor by `u` where
//! it must be `v` (a typo). The tangential terms of eqs. 63-64 print only the
//! `(r2 + 2u^2)` part of each decentring term; the decentring distortion the
//! model comes from (Brown-Conrady, as in the CIMLab paper the thesis cites)
//! also has the cross term `2 p x y` of the other coefficient, so it is
//! included here. With `p2 = p3 = 0` this is exactly OpenCV's model:
//! `a0, a1, a2 = k1, k2, k3`; `p0 = p2(OpenCV)`, `p1 = p1(OpenCV)`;
//! `s0 = s1(OpenCV)`, `s1 = s3(OpenCV)` with OpenCV's `s2 = s4 = 0`
//! (`CALIB_THIN_PRISM_MODEL`, no rational terms `k4..k6`). `p2, p3` scale the
//! decentring terms by `r2` and have no OpenCV counterpart.

use serde::{Deserialize, Serialize};

/// Distortion coefficients (thesis names): radial `a0, a1, a2`, tangential
/// `p0..p3`, thin prism `s0, s1`. All zero is the ideal pinhole.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Distortion {
    /// `[a0, a1, a2]`: coefficients of `r^2, r^4, r^6`.
    pub radial: [f64; 3],
    /// `[p0, p1, p2, p3]`: decentring, `p2, p3` its `r^2` scaling.
    pub tangential: [f64; 4],
    /// `[s0, s1]`: thin prism, `x' += s0 r^2`, `y' += s1 r^2`.
    pub prism: [f64; 2],
}

/// Number of distortion coefficients in [`Distortion::to_array`].
pub const N_DISTORTION: usize = 9;

impl Distortion {
    /// Coefficients in the order `a0 a1 a2 p0 p1 p2 p3 s0 s1`.
    pub fn to_array(&self) -> [f64; N_DISTORTION] {
        let [a0, a1, a2] = self.radial;
        let [p0, p1, p2, p3] = self.tangential;
        let [s0, s1] = self.prism;
        [a0, a1, a2, p0, p1, p2, p3, s0, s1]
    }

    /// Inverse of [`Distortion::to_array`].
    pub fn from_array(c: &[f64; N_DISTORTION]) -> Self {
        Distortion {
            radial: [c[0], c[1], c[2]],
            tangential: [c[3], c[4], c[5], c[6]],
            prism: [c[7], c[8]],
        }
    }

    /// Every coefficient is finite.
    pub fn is_finite(&self) -> bool {
        self.to_array().iter().all(|c| c.is_finite())
    }

    /// Distorted normalised point `(x', y')` of the ideal normalised `(x, y)`.
    pub fn apply(&self, x: f64, y: f64) -> [f64; 2] {
        let [a0, a1, a2] = self.radial;
        let [p0, p1, p2, p3] = self.tangential;
        let [s0, s1] = self.prism;
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (a0 + r2 * (a1 + r2 * a2));
        let t0 = p0 + p2 * r2;
        let t1 = p1 + p3 * r2;
        [
            radial * x + t0 * (r2 + 2.0 * x * x) + 2.0 * t1 * x * y + s0 * r2,
            radial * y + t1 * (r2 + 2.0 * y * y) + 2.0 * t0 * x * y + s1 * r2,
        ]
    }

    /// Jacobian `d(x', y') / d(x, y)` of [`Distortion::apply`], row major.
    pub fn jacobian(&self, x: f64, y: f64) -> [[f64; 2]; 2] {
        let [a0, a1, a2] = self.radial;
        let [p0, p1, p2, p3] = self.tangential;
        let [s0, s1] = self.prism;
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (a0 + r2 * (a1 + r2 * a2));
        let d_radial = a0 + r2 * (2.0 * a1 + 3.0 * a2 * r2);
        let t0 = p0 + p2 * r2;
        let t1 = p1 + p3 * r2;
        let ex = r2 + 2.0 * x * x;
        let ey = r2 + 2.0 * y * y;
        let dxx = radial
            + 2.0 * x * x * d_radial
            + 2.0 * x * p2 * ex
            + 6.0 * x * t0
            + 4.0 * p3 * x * x * y
            + 2.0 * t1 * y
            + 2.0 * s0 * x;
        let dxy = 2.0 * x * y * d_radial
            + 2.0 * y * p2 * ex
            + 2.0 * y * t0
            + 4.0 * p3 * x * y * y
            + 2.0 * t1 * x
            + 2.0 * s0 * y;
        let dyx = 2.0 * x * y * d_radial
            + 2.0 * x * p3 * ey
            + 2.0 * x * t1
            + 4.0 * p2 * x * x * y
            + 2.0 * t0 * y
            + 2.0 * s1 * x;
        let dyy = radial
            + 2.0 * y * y * d_radial
            + 2.0 * y * p3 * ey
            + 6.0 * y * t1
            + 4.0 * p2 * x * y * y
            + 2.0 * t0 * x
            + 2.0 * s1 * y;
        [[dxx, dxy], [dyx, dyy]]
    }

    /// Ideal normalised point whose distortion is `(xd, yd)`, by Newton's
    /// method from `(xd, yd)`; `None` when it does not converge (far outside
    /// the range the coefficients describe, or a fold of the model).
    pub fn invert(&self, xd: f64, yd: f64) -> Option<[f64; 2]> {
        if !(xd.is_finite() && yd.is_finite()) {
            return None;
        }
        let (mut x, mut y) = (xd, yd);
        for _ in 0..60 {
            let [fx, fy] = self.apply(x, y);
            let (ex, ey) = (fx - xd, fy - yd);
            if ex.abs() < 1e-14 && ey.abs() < 1e-14 {
                return self.physical(xd, yd, x, y).then_some([x, y]);
            }
            let [[a, b], [c, d]] = self.jacobian(x, y);
            let det = a * d - b * c;
            if !det.is_finite() || det.abs() < 1e-9 {
                return None;
            }
            x -= (d * ex - b * ey) / det;
            y -= (a * ey - c * ex) / det;
            if !(x.is_finite() && y.is_finite()) || x.abs() > 1e3 || y.abs() > 1e3 {
                return None;
            }
        }
        let [fx, fy] = self.apply(x, y);
        ((fx - xd).abs() < 1e-11 && (fy - yd).abs() < 1e-11 && self.physical(xd, yd, x, y))
            .then_some([x, y])
    }

    /// [`Distortion::invert`] with the check that the root is on the
    /// physical branch: same side of the centre as the distorted point and
    /// inside the fold (the map keeps its orientation there).
    fn physical(&self, xd: f64, yd: f64, x: f64, y: f64) -> bool {
        let [[a, b], [c, d]] = self.jacobian(x, y);
        a * d - b * c > 0.0 && x * xd + y * yd >= 0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Distortion {
        Distortion {
            radial: [-0.25, 0.12, -0.03],
            tangential: [1.2e-3, -8e-4, 3e-4, -2e-4],
            prism: [6e-4, -4e-4],
        }
    }

    #[test]
    fn zero_distortion_is_identity() {
        let d = Distortion::default();
        assert_eq!(d.apply(0.3, -0.2), [0.3, -0.2]);
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let d = sample();
        for &(x, y) in &[(0.3, -0.2), (-0.45, 0.33), (0.01, 0.6)] {
            let j = d.jacobian(x, y);
            let h = 1e-6;
            for (k, (dx, dy)) in [(h, 0.0), (0.0, h)].into_iter().enumerate() {
                let p = d.apply(x + dx, y + dy);
                let m = d.apply(x - dx, y - dy);
                for r in 0..2 {
                    let num = (p[r] - m[r]) / (2.0 * h);
                    assert!(
                        (num - j[r][k]).abs() < 1e-7,
                        "J[{r}][{k}] {num} vs {}",
                        j[r][k]
                    );
                }
            }
        }
    }

    #[test]
    fn matches_opencv_form_when_p2_p3_zero() {
        // OpenCV: x' = x k + 2 P1 x y + P2 (r2 + 2x^2) + S1 r2 + S2 r2^2.
        let (k1, k2, k3, cp1, cp2, cs1, cs3) = (-0.2, 0.05, 0.01, 1e-3, -2e-3, 4e-4, -3e-4);
        let d = Distortion {
            radial: [k1, k2, k3],
            tangential: [cp2, cp1, 0.0, 0.0],
            prism: [cs1, cs3],
        };
        let (x, y) = (0.31_f64, -0.27_f64);
        let r2 = x * x + y * y;
        let k = 1.0 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2;
        let xo = x * k + 2.0 * cp1 * x * y + cp2 * (r2 + 2.0 * x * x) + cs1 * r2;
        let yo = y * k + cp1 * (r2 + 2.0 * y * y) + 2.0 * cp2 * x * y + cs3 * r2;
        let [xd, yd] = d.apply(x, y);
        assert!((xd - xo).abs() < 1e-15 && (yd - yo).abs() < 1e-15);
    }

    #[test]
    fn invert_round_trips() {
        let d = sample();
        for &(x, y) in &[(0.0, 0.0), (0.3, -0.2), (-0.45, 0.33), (0.5, 0.4)] {
            let [xd, yd] = d.apply(x, y);
            let [xi, yi] = d.invert(xd, yd).expect("converges");
            assert!((xi - x).abs() < 1e-12 && (yi - y).abs() < 1e-12);
        }
    }

    #[test]
    fn invert_refuses_non_finite_and_folds() {
        let d = sample();
        assert!(d.invert(f64::NAN, 0.0).is_none());
        // Far beyond the fold of a barrel model: no ideal point maps there.
        let strong = Distortion {
            radial: [-0.5, 0.0, 0.0],
            ..Default::default()
        };
        assert!(strong.invert(5.0, 5.0).is_none());
    }
}
