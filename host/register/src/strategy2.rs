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
use crate::noise::GaussianRng;
use crate::rigid::register_paired;
use crate::tracker::{mean_of, TrackerError, TrackerSource};
use crate::tre::predicted_tre_mm;
use crate::Point;
use nalgebra::{Isometry3, Vector3};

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

/// How the localizer-side frames are built from measured marker positions.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameFit {
    /// The thesis's construction on the measured points: [`marker_frame`]
    /// on the 4 spheres, [`patient_frame`] on the 3 skin markers.
    Constructive,
    /// Least-squares (Horn) fit of the known geometry to the measured
    /// points: the spheres as the tool definition gives them in M, the skin
    /// markers in Pat_CS (from CT). Same result on exact data, less noise,
    /// and the error follows [`predicted_target_error_mm`].
    LeastSquares,
}

/// Raw marker positions of one strategy II reading.
#[derive(Debug, Clone, PartialEq)]
pub struct MarkerReadings {
    /// The 3 skin markers in CT, in the same order as `patient_markers_in_loc`.
    pub patient_markers_in_ct: [Point; 3],
    /// The same 3 markers as the localizer sees them.
    pub patient_markers_in_loc: [Point; 3],
    /// Index of the pelvis marker (0, 1, 2).
    pub pelvis: usize,
    /// The end-effector marker's sphere centres in M (tool definition,
    /// [`marker_geometry_in_m`]).
    pub m_spheres_in_m: [Point; 4],
    /// The same spheres as the localizer sees them, same order.
    pub m_spheres_in_loc: [Point; 4],
}

impl StrategyTwoInput {
    /// Builds the frames from raw marker positions (`ct_from_pat` always by
    /// the Pat_CS construction on the CT markers; the localizer side by `fit`).
    pub fn from_markers(
        readings: &MarkerReadings,
        fit: FrameFit,
        rcs_from_needle: Isometry3<f64>,
        m_from_needle: Isometry3<f64>,
    ) -> Result<Self, RegistrationError> {
        let r = readings;
        let ct_from_pat = patient_frame(&r.patient_markers_in_ct, r.pelvis)?;
        let (loc_from_pat, loc_from_m) = match fit {
            FrameFit::Constructive => (
                patient_frame(&r.patient_markers_in_loc, r.pelvis)?,
                marker_frame(&r.m_spheres_in_loc)?,
            ),
            FrameFit::LeastSquares => {
                let pat_from_ct = ct_from_pat.inverse();
                let in_pat = r.patient_markers_in_ct.map(|p| pat_from_ct * p);
                (
                    register_paired(&r.patient_markers_in_loc, &in_pat)?.fixed_from_moving,
                    register_paired(&r.m_spheres_in_loc, &r.m_spheres_in_m)?.fixed_from_moving,
                )
            }
        };
        Ok(StrategyTwoInput {
            ct_from_pat,
            loc_from_pat,
            loc_from_m,
            rcs_from_needle,
            m_from_needle,
        })
    }
}

/// First-order RMS error (mm) of a CT target mapped to the robot by
/// strategy II with [`FrameFit::LeastSquares`], for a localizer error of
/// `localizer_fle_mm` (RMS 3D, per sphere and per skin marker): the
/// Fitzpatrick-West TRE of the marker fit at the target (expressed in M)
/// and of the patient fit at the target (in Pat_CS), added in quadrature.
/// CT marker localisation and the robot's own error are not included.
pub fn predicted_target_error_mm(
    readings: &MarkerReadings,
    input: &StrategyTwoInput,
    target_ct: &Point,
    localizer_fle_mm: f64,
) -> Result<f64, RegistrationError> {
    let pat_from_ct = input.ct_from_pat.inverse();
    let target_pat = pat_from_ct * target_ct;
    let target_m = input.loc_from_m.inverse() * input.loc_from_pat * target_pat;
    let markers_pat = readings.patient_markers_in_ct.map(|p| pat_from_ct * p);
    let tre_m = predicted_tre_mm(&readings.m_spheres_in_m, &target_m, localizer_fle_mm)?;
    let tre_pat = predicted_tre_mm(&markers_pat, &target_pat, localizer_fle_mm)?;
    Ok(tre_m.hypot(tre_pat))
}

/// Tool names and averaging of a strategy II reading from a tracker stream.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackerReading<'a> {
    /// Tracker tool of the end-effector marker: its pose is `loc_from_m`
    /// (the tool definition's origin and axes must be M's, e.g. built with
    /// [`marker_geometry_in_m`]).
    pub marker_tool: &'a str,
    /// Tracker tool of the skin markers: its pose is `loc_from_pat` (the tool
    /// definition holds the 3 markers in Pat_CS, i.e. `pat_from_ct * p_ct`).
    pub patient_tool: &'a str,
    /// Valid samples averaged per tool (the tools must stay still meanwhile).
    pub samples: usize,
}

impl StrategyTwoInput {
    /// Reads `loc_from_m` and `loc_from_pat` from a tracker stream (mean of
    /// `reading.samples` valid samples of each tool; the stream is read until
    /// both are complete, so a recording must interleave the tools).
    pub fn from_tracker(
        source: &mut dyn TrackerSource,
        reading: &TrackerReading<'_>,
        ct_from_pat: Isometry3<f64>,
        rcs_from_needle: Isometry3<f64>,
        m_from_needle: Isometry3<f64>,
    ) -> Result<Self, TrackerError> {
        let need = reading.samples.max(1);
        let mut m: Vec<Isometry3<f64>> = Vec::with_capacity(need);
        let mut pat: Vec<Isometry3<f64>> = Vec::with_capacity(need);
        while m.len() < need || pat.len() < need {
            let Some(s) = source.next_sample()? else {
                let (name, got) = if m.len() < need {
                    (reading.marker_tool, m.len())
                } else {
                    (reading.patient_tool, pat.len())
                };
                return Err(TrackerError::NotEnoughSamples {
                    name: name.into(),
                    got,
                    need,
                });
            };
            if !s.valid {
                continue;
            }
            if s.name == reading.marker_tool && m.len() < need {
                m.push(s.tool_in_tracker);
            } else if s.name == reading.patient_tool && pat.len() < need {
                pat.push(s.tool_in_tracker);
            }
        }
        Ok(StrategyTwoInput {
            ct_from_pat,
            loc_from_pat: mean_of(&pat),
            loc_from_m: mean_of(&m),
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
    /// The localizer in the robot frame (`rcs_from_needle * loc_from_needle^-1`).
    pub rcs_from_loc: Isometry3<f64>,
    /// The localizer in CT (`ct_from_pat * loc_from_pat^-1`).
    pub ct_from_loc: Isometry3<f64>,
}

impl StrategyTwo {
    /// Evaluates eqs. 80-85.
    pub fn compute(input: &StrategyTwoInput) -> StrategyTwo {
        let pat_from_ct = input.ct_from_pat.inverse();
        let loc_from_needle = input.loc_from_m * input.m_from_needle;
        let rcs_from_loc = input.rcs_from_needle * loc_from_needle.inverse();
        let rcs_from_pat = rcs_from_loc * input.loc_from_pat;
        let rcs_from_ct = rcs_from_pat * pat_from_ct;
        let ct_from_loc = input.ct_from_pat * input.loc_from_pat.inverse();
        StrategyTwo {
            pat_from_ct,
            loc_from_needle,
            rcs_from_pat,
            rcs_from_ct,
            rcs_from_loc,
            ct_from_loc,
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

/// A known scene to simulate strategy II readings from (tests, trials).
#[derive(Debug, Clone, PartialEq)]
pub struct SimulatedScene {
    /// Where the localizer stands.
    pub rcs_from_loc: Isometry3<f64>,
    /// Where the patient (the CT volume) lies.
    pub rcs_from_ct: Isometry3<f64>,
    /// The needle pose when the localizer is read (exact: the encoders).
    pub rcs_from_needle: Isometry3<f64>,
    /// The marker-to-needle calibration.
    pub m_from_needle: Isometry3<f64>,
    /// The end-effector marker's sphere centres in M.
    pub m_spheres_in_m: [Point; 4],
    /// The 3 skin markers in CT; `pelvis` indexes the pelvis marker.
    pub patient_markers_in_ct: [Point; 3],
    pub pelvis: usize,
}

impl SimulatedScene {
    /// A bench scene: localizer about 1.8 m away, patient on the table
    /// (clavicles and pelvis on the anterior skin, LPS), needle held above
    /// the abdomen, an asymmetric planar marker of 4 spheres about 100 mm
    /// across, the spec's needle offset.
    pub fn bench() -> Self {
        let m_spheres_in_m = marker_geometry_in_m(&[
            Point::new(0.0, 0.0, 55.0),
            Point::new(0.0, 50.0, -5.0),
            Point::new(0.0, -10.0, -40.0),
            Point::new(0.0, -45.0, 10.0),
        ])
        .unwrap_or([Point::origin(); 4]);
        SimulatedScene {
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
            m_from_needle: crate::frames::m_from_needle(),
            m_spheres_in_m,
            patient_markers_in_ct: [
                Point::new(150.0, -110.0, 0.0),
                Point::new(-150.0, -110.0, 0.0),
                Point::new(0.0, -90.0, -450.0),
            ],
            pelvis: 2,
        }
    }

    /// The localizer's view of the scene; with `noise = Some((rng, sigma))`
    /// every sphere and skin marker gets independent N(0, sigma^2 I3) (mm).
    pub fn readings(&self, noise: Option<(&mut GaussianRng, f64)>) -> MarkerReadings {
        let loc_from_rcs = self.rcs_from_loc.inverse();
        let loc_from_m = loc_from_rcs * self.rcs_from_needle * self.m_from_needle.inverse();
        let loc_from_ct = loc_from_rcs * self.rcs_from_ct;
        let mut spheres = self.m_spheres_in_m.map(|p| loc_from_m * p);
        let mut markers = self.patient_markers_in_ct.map(|p| loc_from_ct * p);
        if let Some((rng, sigma)) = noise {
            for p in spheres.iter_mut().chain(markers.iter_mut()) {
                *p += rng.normal3(sigma);
            }
        }
        MarkerReadings {
            patient_markers_in_ct: self.patient_markers_in_ct,
            patient_markers_in_loc: markers,
            pelvis: self.pelvis,
            m_spheres_in_m: self.m_spheres_in_m,
            m_spheres_in_loc: spheres,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frames::m_from_needle;
    use crate::noise::GaussianRng;
    use nalgebra::Vector3;

    struct Scene {
        sim: SimulatedScene,
        target_ct: Point,
    }

    impl std::ops::Deref for Scene {
        type Target = SimulatedScene;
        fn deref(&self) -> &SimulatedScene {
            &self.sim
        }
    }

    fn scene() -> Scene {
        Scene {
            sim: SimulatedScene::bench(),
            target_ct: Point::new(30.0, -20.0, -200.0),
        }
    }

    fn readings(s: &Scene, rng: Option<(&mut GaussianRng, f64)>) -> MarkerReadings {
        s.sim.readings(rng)
    }

    fn input(s: &Scene, rng: Option<(&mut GaussianRng, f64)>) -> StrategyTwoInput {
        input_fit(s, rng, FrameFit::Constructive)
    }

    fn input_fit(
        s: &Scene,
        rng: Option<(&mut GaussianRng, f64)>,
        fit: FrameFit,
    ) -> StrategyTwoInput {
        StrategyTwoInput::from_markers(&readings(s, rng), fit, s.rcs_from_needle, m_from_needle())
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

    #[test]
    fn tracker_stream_feeds_the_chain() {
        use crate::tracker::{to_csv, CsvTracker, SimulatedTracker, TrackerNoise};
        let s = scene();
        let exact = input(&s, None);
        let tools = vec![
            ("marker".to_string(), exact.loc_from_m),
            ("patient".to_string(), exact.loc_from_pat),
        ];
        let noise = TrackerNoise {
            position_std_mm: 0.2,
            rotation_std_rad: 0.001,
            dropout_probability: 0.1,
        };
        let mut sim = SimulatedTracker::new(tools, noise, 1.0 / 60.0, 9).with_frames(200);
        let mut recorded = Vec::new();
        while let Some(x) = sim.next_sample().unwrap() {
            recorded.push(x);
        }
        let mut replay = CsvTracker::parse(&to_csv(&recorded)).unwrap();
        let reading = TrackerReading {
            marker_tool: "marker",
            patient_tool: "patient",
            samples: 150,
        };
        let got = StrategyTwoInput::from_tracker(
            &mut replay,
            &reading,
            exact.ct_from_pat,
            s.rcs_from_needle,
            m_from_needle(),
        )
        .unwrap();
        let chain = StrategyTwo::compute(&got);
        let e = (chain.rcs_point_from_ct(&s.target_ct) - s.rcs_from_ct * s.target_ct).norm();
        assert!(e < 1.0, "target error {e} mm from 150 averaged samples");
        // Too short a recording names the tool that ran out.
        let mut short = CsvTracker::parse(&to_csv(&recorded[..40])).unwrap();
        match StrategyTwoInput::from_tracker(
            &mut short,
            &reading,
            exact.ct_from_pat,
            s.rcs_from_needle,
            m_from_needle(),
        ) {
            Err(TrackerError::NotEnoughSamples {
                name, need: 150, ..
            }) => assert_eq!(name, "marker"),
            other => panic!("expected NotEnoughSamples, got {other:?}"),
        }
    }

    /// 0.7 mm localizer noise: RMS target error in the robot frame over 4000
    /// draws, for a per-axis std of 0.7 mm and for an RMS 3D error of 0.7 mm,
    /// with both frame fits; the least-squares one against the prediction.
    #[test]
    fn localizer_noise_error_at_the_target() {
        let s = scene();
        let truth = s.rcs_from_ct * s.target_ct;
        let exact = input_fit(&s, None, FrameFit::LeastSquares);
        let lever_mm = (exact.loc_from_m.inverse()
            * exact.loc_from_pat
            * exact.ct_from_pat.inverse()
            * s.target_ct)
            .coords
            .norm();
        println!("strategy II scene: target {lever_mm:.0} mm from the marker frame origin");
        let mut rng = GaussianRng::new(53);
        for (label, sigma) in [
            ("per-axis 0.7 mm", 0.7),
            ("3D RMS 0.7 mm", 0.7 / 3f64.sqrt()),
        ] {
            let fle = 3f64.sqrt() * sigma;
            let predicted =
                predicted_target_error_mm(&readings(&s, None), &exact, &s.target_ct, fle).unwrap();
            for fit in [FrameFit::Constructive, FrameFit::LeastSquares] {
                let n = 4000;
                let mut sum2 = 0.0;
                let mut max: f64 = 0.0;
                for _ in 0..n {
                    let chain = StrategyTwo::compute(&input_fit(&s, Some((&mut rng, sigma)), fit));
                    let e = (chain.rcs_point_from_ct(&s.target_ct) - truth).norm();
                    sum2 += e * e;
                    max = max.max(e);
                }
                let rms = (sum2 / n as f64).sqrt();
                println!(
                    "strategy II, localizer {label}, {fit:?}: target error RMS {rms:.2} mm, \
                     max {max:.2} mm (predicted {predicted:.2} mm)"
                );
                match fit {
                    FrameFit::LeastSquares => {
                        let rel = (rms - predicted).abs() / predicted;
                        assert!(rel < 0.05, "{label}: simulated {rms} predicted {predicted}");
                    }
                    // The construction takes y from sphere 0 alone: close to
                    // the optimum for this marker, not better than it.
                    FrameFit::Constructive => {
                        assert!(
                            rms > 0.95 * predicted && rms < 1.3 * predicted,
                            "{label}: {rms}"
                        )
                    }
                }
            }
        }
    }
}
