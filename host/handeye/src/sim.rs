//! Seeded synthetic data: a hidden truth (`base_in_ref`, `tool_in_ee`),
//! robot poses spread over a workspace, and tracker and robot noise drawn
//! from the [`NoiseModel`] (each rotation-vector and position component
//! independent Gaussian: `R Exp(w)`, `t + n`). Used by the tests, the
//! OpenCV comparison, the Table 4.1 example and the simulated tracker.

use crate::data::PosePair;
use crate::se3::exp_so3;
use crate::{Calibration, NoiseModel};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

/// SplitMix64 with a Box-Muller normal: small, seeded, the same on every
/// platform (no dependency).
#[derive(Debug, Clone)]
pub struct Rng {
    state: u64,
    spare: Option<f64>,
}

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self {
            state: seed ^ 0x9E37_79B9_7F4A_7C15,
            spare: None,
        }
    }

    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// Standard normal.
    pub fn normal(&mut self) -> f64 {
        if let Some(s) = self.spare.take() {
            return s;
        }
        let u1 = self.uniform().max(1e-300);
        let u2 = self.uniform();
        let r = (-2.0 * u1.ln()).sqrt();
        let a = 2.0 * core::f64::consts::PI * u2;
        self.spare = Some(r * a.sin());
        r * a.cos()
    }

    pub fn normal3(&mut self, sigma: f64) -> Vector3<f64> {
        Vector3::new(self.normal(), self.normal(), self.normal()) * sigma
    }

    /// A uniformly distributed unit vector.
    pub fn unit3(&mut self) -> Vector3<f64> {
        loop {
            let v = Vector3::new(
                self.range(-1.0, 1.0),
                self.range(-1.0, 1.0),
                self.range(-1.0, 1.0),
            );
            let n = v.norm();
            if n > 0.1 && n <= 1.0 {
                return v / n;
            }
        }
    }
}

/// `p` with rotation noise `Exp(w)` (right, sigma deg per component) and
/// position noise (sigma mm per component).
pub fn perturb(p: &Isometry3<f64>, rng: &mut Rng, sigma_mm: f64, sigma_deg: f64) -> Isometry3<f64> {
    let w = rng.normal3(sigma_deg.to_radians());
    let n = rng.normal3(sigma_mm);
    let r = p.rotation * UnitQuaternion::from_scaled_axis(w);
    Isometry3::from_parts(Translation3::from(p.translation.vector + n), r)
}

/// A synthetic set-up like the thesis's (a UR5-sized arm, about 6 dm^3 of
/// workspace, the reference about 1 m from the base).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scenario {
    pub truth: Calibration,
    /// Centre of the end-effector poses.
    pub centre_ee_in_base: Isometry3<f64>,
    /// Positions uniform in a cube of this half side around the centre.
    pub half_side_mm: f64,
    /// Rotations about uniform random axes, angle uniform up to this.
    pub max_rot_deg: f64,
    pub noise: NoiseModel,
}

impl Scenario {
    /// The default scenario: 180 mm cube (5.8 dm^3), rotations up to 30 deg,
    /// the marker at the spec's CMM offset from the end-effector, tracker
    /// noise 0.25 mm / 0.1 deg, robot noise 0.05 mm / 0.01 deg.
    pub fn thesis_like() -> Self {
        Self {
            truth: Calibration {
                base_in_ref: Isometry3::new(
                    Vector3::new(-650.0, 320.0, 780.0),
                    Vector3::new(0.35, -0.25, 1.9),
                ),
                tool_in_ee: Isometry3::new(
                    Vector3::new(-82.52, -11.58, -38.32),
                    Vector3::new(0.2, 0.45, -0.3),
                ),
            },
            centre_ee_in_base: Isometry3::new(
                Vector3::new(450.0, -120.0, 350.0),
                Vector3::new(3.0, 0.2, 0.1),
            ),
            half_side_mm: 90.0,
            max_rot_deg: 30.0,
            noise: NoiseModel::default(),
        }
    }

    /// `n` poses of seed `seed`: noisy measurements, and the same poses
    /// without noise.
    pub fn draw(&self, n: usize, seed: u64) -> (Vec<PosePair>, Vec<PosePair>) {
        let mut rng = Rng::new(seed);
        let mut noisy = Vec::with_capacity(n);
        let mut exact = Vec::with_capacity(n);
        for _ in 0..n {
            let axis = rng.unit3();
            let angle = rng.range(0.0, self.max_rot_deg).to_radians();
            let d = Vector3::new(
                rng.range(-1.0, 1.0),
                rng.range(-1.0, 1.0),
                rng.range(-1.0, 1.0),
            ) * self.half_side_mm;
            let c = self.centre_ee_in_base;
            let ee_in_base = Isometry3::from_parts(
                Translation3::from(c.translation.vector + d),
                c.rotation
                    * UnitQuaternion::from_rotation_matrix(
                        &nalgebra::Rotation3::from_matrix_unchecked(exp_so3(&(axis * angle))),
                    ),
            );
            let tool_in_ref = self.truth.base_in_ref * ee_in_base * self.truth.tool_in_ee;
            exact.push(PosePair {
                tool_in_ref,
                ee_in_base,
            });
            noisy.push(PosePair {
                tool_in_ref: perturb(
                    &tool_in_ref,
                    &mut rng,
                    self.noise.tracker_mm,
                    self.noise.tracker_deg,
                ),
                ee_in_base: perturb(
                    &ee_in_base,
                    &mut rng,
                    self.noise.robot_mm,
                    self.noise.robot_deg,
                ),
            });
        }
        (noisy, exact)
    }
}
