//! A small seeded random source (SplitMix64 and Box-Muller) for the simulated
//! tracker and the Monte Carlo tests: deterministic for a seed on every
//! platform, and no dependency for two functions.

/// Seeded generator of uniform and Gaussian numbers.
#[derive(Debug, Clone)]
pub struct GaussianRng {
    state: u64,
    spare: Option<f64>,
}

impl GaussianRng {
    /// A generator whose sequence depends only on `seed`.
    pub fn new(seed: u64) -> Self {
        GaussianRng {
            state: seed ^ 0x9E37_79B9_7F4A_7C15,
            spare: None,
        }
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        (z >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Standard normal (mean 0, std 1).
    pub fn normal(&mut self) -> f64 {
        if let Some(s) = self.spare.take() {
            return s;
        }
        // 1 - uniform is in (0, 1], so the log is finite.
        let r = (-2.0 * (1.0 - self.uniform()).ln()).sqrt();
        let phi = 2.0 * std::f64::consts::PI * self.uniform();
        self.spare = Some(r * phi.sin());
        r * phi.cos()
    }

    /// A vector of three independent normals with standard deviation `std`.
    pub fn normal3(&mut self, std: f64) -> nalgebra::Vector3<f64> {
        nalgebra::Vector3::new(
            self.normal() * std,
            self.normal() * std,
            self.normal() * std,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn moments_are_standard_normal() {
        let mut rng = GaussianRng::new(7);
        let n = 200_000;
        let xs: Vec<f64> = (0..n).map(|_| rng.normal()).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n as f64;
        assert!(mean.abs() < 0.01, "{mean}");
        assert!((var - 1.0).abs() < 0.01, "{var}");
        let again: Vec<f64> = {
            let mut r = GaussianRng::new(7);
            (0..4).map(|_| r.normal()).collect()
        };
        assert_eq!(&xs[..4], &again[..]);
    }
}
