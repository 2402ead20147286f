//! Registration strategy II (thesis 5.3-5.4, eqs. 80-86): an optical
//! localizer sees the end-effector marker frame M and the patient's skin
//! markers, the robot's encoders give the needle pose at the same instant,
//! and the chain of transforms maps CT points to the robot.
//!
//! The thesis writes the chain with rotations `R` and loose inverses; here
//! every transform is a full rigid transform named `a_from_b`
//! (`p_a = a_from_b * p_b`):
//! - (80, 81) `pat_from_ct = ct_from_pat^-1`, with Pat_CS built from the 3
//!   skin markers in CT ([`crate::patient_frame`]);
//! - (82) `loc_from_needle = loc_from_m * m_from_needle` (the CMM offset);
//! - (83) `rcs_from_pat = rcs_from_needle * loc_from_needle^-1 * loc_from_pat`,
//!   with `loc_from_pat` the same Pat_CS construction on the markers as the
//!   localizer sees them, and `rcs_from_needle` from the calibrated forward
//!   kinematics;
//! - (84, 85) `p_rcs = rcs_from_pat * pat_from_ct * p_ct`, so
//!   `rcs_from_ct = rcs_from_pat * pat_from_ct`;
//! - (86) `adj_needle_from_init_needle = rcs_from_adj_needle^-1 * rcs_from_init_needle`.
//!
//! Pat_CS only has to be the *same* frame in CT and in the localizer: with
//! more than 3 patient markers a paired-point `loc_from_ct` can stand in for
//! it (`ct_from_pat = identity`, `loc_from_pat = loc_from_ct`).

use crate::error::RegistrationError;
use crate::frames::{marker_frame, patient_frame};
use crate::Point;
use nalgebra::Isometry3;

/// The measured inputs of strategy II, each transform named by its frames.
#[derive(Debug, Clone, PartialEq)]
pub struct StrategyTwoInput {
    /// Pat_CS in CT (from the skin markers found in the CT series).
    pub ct_from_pat: Isometry3<f64>,
    /// Pat_CS in the localizer (the same markers as the localizer sees them).
    pub loc_from_pat: Isometry3<f64>,
    /// The end-effector marker frame M in the localizer.
    pub loc_from_m: Isometry3<f64>,
    /// The needle (NCS) in the robot frame at the instant of the localizer
    /// reading, from the encoders and the calibrated model.
    pub rcs_from_needle: Isometry3<f64>,
    /// The needle in M (CMM calibration; [`crate::frames::m_from_needle`]).
    pub m_from_needle: Isometry3<f64>,
}

impl StrategyTwoInput {
    /// Builds the frames from raw marker positions: the 3 skin markers in CT
    /// and in the localizer (same order in both, `pelvis` indexes the pelvis
    /// marker) and the 4 end-effector spheres in the localizer (in their
    /// tool-definition order, see [`marker_frame`]).
    pub fn from_markers(
        patient_markers_in_ct: &[Point; 3],
        patient_markers_in_loc: &[Point; 3],
        pelvis: usize,
        m_spheres_in_loc: &[Point; 4],
        rcs_from_needle: Isometry3<f64>,
        m_from_needle: Isometry3<f64>,
    ) -> Result<Self, RegistrationError> {
        Ok(StrategyTwoInput {
            ct_from_pat: patient_frame(patient_markers_in_ct, pelvis)?,
            loc_from_pat: patient_frame(patient_markers_in_loc, pelvis)?,
            loc_from_m: marker_frame(m_spheres_in_loc)?,
            rcs_from_needle,
            m_from_needle,
        })
    }
}

/// Every intermediate transform of the chain and the result `rcs_from_ct`.
#[derive(Debug, Clone, PartialEq)]
pub struct StrategyTwo {
    /// Eqs. 80-81.
    pub pat_from_ct: Isometry3<f64>,
    /// Eq. 82.
    pub loc_from_needle: Isometry3<f64>,
    /// Eq. 83.
    pub rcs_from_pat: Isometry3<f64>,
    /// Eqs. 84-85 as one transform: CT (LPS) to the robot.
    pub rcs_from_ct: Isometry3<f64>,
}

impl StrategyTwo {
    /// Evaluates eqs. 80-85.
    pub fn compute(input: &StrategyTwoInput) -> StrategyTwo {
        let pat_from_ct = input.ct_from_pat.inverse();
        let loc_from_needle = input.loc_from_m * input.m_from_needle;
        let rcs_from_pat = input.rcs_from_needle * loc_from_needle.inverse() * input.loc_from_pat;
        let rcs_from_ct = rcs_from_pat * pat_from_ct;
        StrategyTwo {
            pat_from_ct,
            loc_from_needle,
            rcs_from_pat,
            rcs_from_ct,
        }
    }

    /// A CT point (entry, target) in Pat_CS (eqs. 80, 81).
    pub fn pat_point_from_ct(&self, p_ct: &Point) -> Point {
        self.pat_from_ct * p_ct
    }

    /// A CT point in the robot frame (eqs. 84, 85).
    pub fn rcs_point_from_ct(&self, p_ct: &Point) -> Point {
        self.rcs_from_ct * p_ct
    }
}

/// Eq. 86: the motion from the current needle pose to the planned one,
/// expressed in the planned needle frame.
pub fn adj_needle_from_init_needle(
    rcs_from_adj_needle: &Isometry3<f64>,
    rcs_from_init_needle: &Isometry3<f64>,
) -> Isometry3<f64> {
    rcs_from_adj_needle.inverse() * rcs_from_init_needle
}

/// Sphere centres of a marker expressed in its own frame M (what a tracker
/// tool definition holds): `m_from_space * s` for the frame
/// [`marker_frame`] builds from `spheres`.
pub fn marker_geometry_in_m(spheres: &[Point; 4]) -> Result<[Point; 4], RegistrationError> {
    let m_from_space = marker_frame(spheres)?.inverse();
    Ok(spheres.map(|s| m_from_space * s))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frames::m_from_needle;
    use crate::noise::GaussianRng;
    use nalgebra::Vector3;

    /// A bench scene: localizer 1.6 m away, patient on the table, needle
    /// held above the entry point.
    struct Scene {
        rcs_from_loc: Isometry3<f64>,
        rcs_from_ct: Isometry3<f64>,
        rcs_from_needle: Isometry3<f64>,
        spheres_in_m: [Point; 4],
        markers_in_ct: [Point; 3],
        target_ct: Point,
    }

    fn scene() -> Scene {
        let spheres_in_m = marker_geometry_in_m(&[
            Point::new(0.0, 0.0, 55.0),
            Point::new(0.0, 50.0, -5.0),
            Point::new(0.0, -10.0, -40.0),
            Point::new(0.0, -45.0, 10.0),
        ])
        .unwrap();
        Scene {
            rcs_from_loc: Isometry3::new(
                Vector3::new(1400.0, 900.0, 700.0),
                Vector3::new(0.2, -0.4, 2.4),
            ),
            rcs_from_ct: Isometry3::new(
                Vector3::new(800.0, -200.0, -300.0),
                Vector3::new(1.5, 0.1, -0.2),
            ),
            rcs_from_needle: Isometry3::new(
                Vector3::new(780.0, -150.0, -120.0),
                Vector3::new(0.1, 1.4, 0.3),
            ),
            spheres_in_m,
            // Clavicles and pelvis on the anterior skin (LPS: y posterior, z superior).
            markers_in_ct: [
                Point::new(150.0, -110.0, 0.0),
                Point::new(-150.0, -110.0, 0.0),
                Point::new(0.0, -90.0, -450.0),
            ],
            target_ct: Point::new(30.0, -20.0, -200.0),
        }
    }

    fn input(s: &Scene, rng: Option<(&mut GaussianRng, f64)>) -> StrategyTwoInput {
        let loc_from_rcs = s.rcs_from_loc.inverse();
        let loc_from_m = loc_from_rcs * s.rcs_from_needle * m_from_needle().inverse();
        let loc_from_ct = loc_from_rcs * s.rcs_from_ct;
        let mut spheres = s.spheres_in_m.map(|p| loc_from_m * p);
        let mut markers = s.markers_in_ct.map(|p| loc_from_ct * p);
        if let Some((rng, sigma)) = rng {
            for p in spheres.iter_mut().chain(markers.iter_mut()) {
                *p += rng.normal3(sigma);
            }
        }
        StrategyTwoInput::from_markers(
            &s.markers_in_ct,
            &markers,
            2,
            &spheres,
            s.rcs_from_needle,
            m_from_needle(),
        )
        .unwrap()
    }

    #[test]
    fn exact_data_recovers_rcs_from_ct() {
        let s = scene();
        let chain = StrategyTwo::compute(&input(&s, None));
        let err = (chain.rcs_from_ct.to_homogeneous() - s.rcs_from_ct.to_homogeneous())
            .abs()
            .max();
        assert!(err < 1e-9, "{err}");
        let t = chain.rcs_point_from_ct(&s.target_ct);
        assert!((t - s.rcs_from_ct * s.target_ct).norm() < 1e-9);
        // eq. 82 equals the localizer's view of the needle.
        let loc_from_needle = s.rcs_from_loc.inverse() * s.rcs_from_needle;
        assert!(
            (chain.loc_from_needle.to_homogeneous() - loc_from_needle.to_homogeneous())
                .abs()
                .max()
                < 1e-9
        );
        // eq. 86 is the identity when the needle already sits at the plan.
        let same = adj_needle_from_init_needle(&s.rcs_from_needle, &s.rcs_from_needle);
        assert!(
            (same.to_homogeneous() - Isometry3::identity().to_homogeneous())
                .abs()
                .max()
                < 1e-12
        );
        let rcs_from_adj = s.rcs_from_needle * Isometry3::translation(10.0, 0.0, 0.0);
        let adj = adj_needle_from_init_needle(&rcs_from_adj, &s.rcs_from_needle);
        assert!((adj.translation.vector - Vector3::new(-10.0, 0.0, 0.0)).norm() < 1e-9);
    }

    /// 0.7 mm localizer noise: RMS target error in the robot frame over 4000
    /// draws, for a per-axis std of 0.7 mm and for an RMS 3D error of 0.7 mm.
    #[test]
    fn localizer_noise_error_at_the_target() {
        let s = scene();
        let truth = s.rcs_from_ct * s.target_ct;
        let mut rng = GaussianRng::new(53);
        for (label, sigma) in [
            ("per-axis 0.7 mm", 0.7),
            ("3D RMS 0.7 mm", 0.7 / 3f64.sqrt()),
        ] {
            let n = 4000;
            let mut sum2 = 0.0;
            let mut max: f64 = 0.0;
            for _ in 0..n {
                let chain = StrategyTwo::compute(&input(&s, Some((&mut rng, sigma))));
                let e = (chain.rcs_point_from_ct(&s.target_ct) - truth).norm();
                sum2 += e * e;
                max = max.max(e);
            }
            let rms = (sum2 / n as f64).sqrt();
            println!("strategy II, localizer noise {label}: target error RMS {rms:.2} mm, max {max:.2} mm");
            // The marker spans about 50 mm and sits about 200 mm from the
            // target: its orientation error dominates (~ sigma/50 rad * 200 mm).
            assert!(rms > 0.5 * sigma && rms < 12.0 * sigma, "{label}: {rms}");
        }
    }
}
