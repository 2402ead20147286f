//! The rotation average of the C-arm calibration (thesis 4.3, eq. 60): the
//! sign-aligned, normalised sum of unit quaternions, `q = sum q_i / |sum q_i|`,
//! an approximation of the Frobenius (eq. 59) and Riemannian (eq. 61) means
//! that is exact for rotations spread symmetrically about their mean.
//!
//! `q` and `-q` are the same rotation: every quaternion is first flipped into
//! the hemisphere of the first one, or the sum of two nearly equal rotations
//! could cancel to nothing.
// `!(x > min)` is meant: a NaN must fail every check, and it does not
// fail `x <= min`.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use core::fmt;
use nalgebra::{Quaternion, UnitQuaternion};

/// Smallest norm of the aligned sum, per quaternion, below which the
/// rotations are spread too widely (around the sphere) to have a mean.
pub const MIN_MEAN_NORM_PER_ROTATION: f64 = 1e-6;

/// Why no mean rotation was computed.
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub enum QuatMeanError {
    /// No rotations given.
    Empty,
    /// A quaternion has a non-finite component (0-based index).
    NonFinite { index: usize },
    /// The aligned quaternions sum to (nearly) zero.
    NoMean { sum_norm: f64 },
}

impl fmt::Display for QuatMeanError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Empty => write!(f, "no rotations to average"),
            Self::NonFinite { index } => write!(f, "rotation {index} is not finite"),
            Self::NoMean { sum_norm } => write!(
                f,
                "the rotations are spread around the sphere (aligned sum norm {sum_norm:.2e}): they have no mean; check the poses"
            ),
        }
    }
}

impl std::error::Error for QuatMeanError {}

/// Eq. 60 with sign alignment to the first rotation.
pub fn mean_rotation(
    rotations: &[UnitQuaternion<f64>],
) -> Result<UnitQuaternion<f64>, QuatMeanError> {
    let Some(first) = rotations.first() else {
        return Err(QuatMeanError::Empty);
    };
    let mut sum = Quaternion::new(0.0, 0.0, 0.0, 0.0);
    for (index, q) in rotations.iter().enumerate() {
        if !q.coords.iter().all(|v| v.is_finite()) {
            return Err(QuatMeanError::NonFinite { index });
        }
        let aligned = if q.coords.dot(&first.coords) < 0.0 {
            -q.into_inner()
        } else {
            q.into_inner()
        };
        sum += aligned;
    }
    let sum_norm = sum.norm();
    if !(sum_norm > MIN_MEAN_NORM_PER_ROTATION * rotations.len() as f64) {
        return Err(QuatMeanError::NoMean { sum_norm });
    }
    Ok(UnitQuaternion::new_unchecked(sum / sum_norm))
}
