//! The thesis's threshold (eq. 2.26, Algorithm 3): the threshold is the mean
//! of the non-zero pixels, pixels above it keep their value, the rest become
//! zero (`I x S_tau`). It removes low-intensity speckle before smoothing.

/// Mean of the non-zero pixels; `None` when every pixel is zero (a dropout
/// frame: nothing to threshold, nothing to detect).
pub fn nonzero_mean(pixels: &[f32]) -> Option<f32> {
    let (mut sum, mut n) = (0.0f64, 0usize);
    for &p in pixels {
        if p != 0.0 {
            sum += f64::from(p);
            n += 1;
        }
    }
    (n > 0).then(|| (sum / n as f64) as f32)
}

/// Zeroes every pixel not strictly above `tau` (values above keep theirs).
pub fn apply(pixels: &mut [f32], tau: f32) {
    for p in pixels {
        if *p <= tau {
            *p = 0.0;
        }
    }
}

/// [`nonzero_mean`] then [`apply`]; returns the threshold used.
pub fn threshold_at_nonzero_mean(pixels: &mut [f32]) -> Option<f32> {
    let tau = nonzero_mean(pixels)?;
    apply(pixels, tau);
    Some(tau)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn threshold_is_the_mean_of_the_non_zero_pixels() {
        // Zeros do not pull the mean down: (10 + 20 + 60 + 30) / 4 = 30, not
        // 20; 30 itself is not strictly above it and goes too.
        let mut p = [0.0, 10.0, 0.0, 20.0, 60.0, 30.0];
        assert_eq!(threshold_at_nonzero_mean(&mut p), Some(30.0));
        assert_eq!(p, [0.0, 0.0, 0.0, 0.0, 60.0, 0.0]);
    }

    #[test]
    fn all_zero_image_has_no_threshold() {
        let mut p = [0.0f32; 16];
        assert_eq!(threshold_at_nonzero_mean(&mut p), None);
    }
}
