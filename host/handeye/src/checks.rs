//! Degeneracy checks run before any solver: too few poses, too few
//! distinct poses, rotations about (nearly) one axis. A pose set that fails
//! is refused with the reason rather than solved poorly.

use crate::error::HandEyeError;
use crate::se3::{log_so3, mean_rotation, parts, pose_distance};
use nalgebra::{Isometry3, Matrix3, SymmetricEigen};

/// Fewest poses of `A X = Y B` (the thesis: "n > 3 measurements").
pub const MIN_POSES: usize = 4;
/// Two poses closer than both of these count as one.
pub const DISTINCT_ROT_DEG: f64 = 1.0;
pub const DISTINCT_TRANS_MM: f64 = 1.0;
/// Least RMS spread of the rotations about their second principal axis:
/// below it the rotation about the first axis is nearly all there is, and
/// the component of the unknowns along it is lost in the tracker noise.
pub const MIN_SECOND_AXIS_SPREAD_DEG: f64 = 3.0;

/// Checks `poses` (the robot's or the pointer's) for `min_poses` distinct
/// poses whose rotations span two axes.
pub fn check_pose_set(poses: &[Isometry3<f64>], min_poses: usize) -> Result<(), HandEyeError> {
    if let Some(i) = poses.iter().position(|p| {
        !(p.translation.vector.iter().all(|v| v.is_finite())
            && p.rotation.coords.iter().all(|v| v.is_finite()))
    }) {
        return Err(HandEyeError::NonFinite { pose: i });
    }
    if poses.len() < min_poses {
        return Err(HandEyeError::TooFewPoses {
            got: poses.len(),
            min: min_poses,
        });
    }
    let mut distinct: Vec<&Isometry3<f64>> = Vec::new();
    for p in poses {
        if distinct.iter().all(|d| {
            let (r, t) = pose_distance(d, p);
            r > DISTINCT_ROT_DEG || t > DISTINCT_TRANS_MM
        }) {
            distinct.push(p);
            if distinct.len() >= min_poses {
                break;
            }
        }
    }
    if distinct.len() < min_poses {
        return Err(HandEyeError::NearIdenticalPoses {
            distinct: distinct.len(),
            total: poses.len(),
            min: min_poses,
            min_rot_deg: DISTINCT_ROT_DEG,
            min_trans_mm: DISTINCT_TRANS_MM,
        });
    }
    let rs: Vec<Matrix3<f64>> = poses.iter().map(|p| parts(p).0).collect();
    let mean = mean_rotation(rs.iter().copied()).unwrap_or_else(Matrix3::identity);
    let mut scatter = Matrix3::zeros();
    for r in &rs {
        let w = log_so3(&(mean.transpose() * r));
        scatter += w * w.transpose();
    }
    scatter /= rs.len() as f64;
    let eig = SymmetricEigen::new(scatter);
    let mut order: Vec<usize> = (0..3).collect();
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let second = eig.eigenvalues[order[1]].max(0.0).sqrt().to_degrees();
    if second < MIN_SECOND_AXIS_SPREAD_DEG {
        let a = eig.eigenvectors.column(order[0]);
        return Err(HandEyeError::SingleRotationAxis {
            axis: [a[0], a[1], a[2]],
            second_axis_spread_deg: second,
            min_deg: MIN_SECOND_AXIS_SPREAD_DEG,
        });
    }
    Ok(())
}
