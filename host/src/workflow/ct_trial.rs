//! CT-guided biopsy trials like the thesis's Table 7 (issue 11, section 5):
//! the whole chapter 5 workflow, many times, on the in-process emulated arm
//! in emulated time ([`super::emulated_run`]), with every error source of
//! the real procedure simulated and the needle tip compared with the truth.
//!
//! One trial:
//! 1. **CT**: a phantom ([`navi_ct::phantom::generate`]: soft tissue, table,
//!    bone, contrast, the 2/4/10 mm target board, three holed 12 mm skin
//!    markers; partial volume, 15 HU noise), its seed different per trial;
//!    the markers found in the volume by [`navi_ct::markers::find_markers`]
//!    (unordered, as a detector gives them).
//! 2. **Patient on the table**: a random `rcs_from_ct` (the truth) that
//!    lays the patient's anterior skin under the needle's home direction,
//!    turned and shifted at random, and redrawn until the probe reaches
//!    every marker's hole and the planned path is feasible on the true arm.
//! 3. **Target and entry**: the target is the centre of the bead of the
//!    given diameter (the user's pick, exact); the entry is where a ray
//!    from the target leaves the skin, tilted from anterior by up to
//!    [`CtTrialConfig::max_entry_tilt_deg`] in a random azimuth.
//! 4. **Registration**: strategy I touches each marker's hole with the
//!    probe, the simulated hand ([`navi_hil::arm::SimHand`]) placing it
//!    with tremor (the touching error), the encoders of the real joint
//!    firmware quantising, the pose through the *calibrated* model (which
//!    differs from the arm's true geometry by the calibration residual);
//!    strategy II reads the end-effector marker spheres and the skin
//!    markers with the localizer's noise ([`navi_register::strategy2`],
//!    least-squares frame fits). Both match the CT markers to the measured
//!    ones by inter-marker distances ([`navi_register::find_correspondence`]).
//! 5. **Plan and place**: [`super::ct::plan_from_ct`] on the calibrated
//!    model, the move on the emulated arm, locked.
//! 6. **Measure**: the needle tip from the arm's TRUE geometry at the
//!    encoders' final angles, pushed the planned depth along the true
//!    needle axis, against the bead's true centre in RCS. A hit is a tip
//!    within the bead (`error <= D / 2`).

use std::fmt;

use nalgebra::{Isometry3, Rotation3, Translation3, UnitQuaternion, Vector3};
use navi_ct::markers::{find_markers, MarkerParams};
use navi_ct::phantom::{self, MarkerPlacement, PhantomSpec, PhantomTruth};
use navi_fluoro::trial::TrialSummary;
use navi_hil::arm::{HandMotion, JointHandOutcome, Tremor};
use navi_protocol::i2c::JointMode;
use navi_register::noise::GaussianRng;
use navi_register::{
    find_correspondence, predicted_target_error_mm, FrameFit, MatchOptions, Point, SimulatedScene,
    StrategyTwo, StrategyTwoInput,
};
use serde::Serialize;

use super::ct::{self, fitzpatrick_tre_mm, TouchSample, TOUCH_SAMPLES};
use super::emulated_run::EmulatedRun;
use crate::arm_config::{ArmConfig, ProbeSettings};
use crate::kinematics::dataset::{random_params, SplitMix64};
use crate::kinematics::{ErrorParams, JointLimits, JointVector, NaviModel, JOINTS};

/// Which registration the trial uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Strategy {
    /// I (5.2): the arm as a touch probe in each marker's hole.
    TouchProbe,
    /// II (5.3): an optical localizer sees the end-effector marker and the
    /// skin markers.
    Localizer,
}

impl Strategy {
    /// 1 or 2, as the thesis numbers them.
    pub fn number(self) -> u8 {
        match self {
            Self::TouchProbe => 1,
            Self::Localizer => 2,
        }
    }

    /// From 1 or 2.
    pub fn from_number(n: u8) -> Option<Self> {
        match n {
            1 => Some(Self::TouchProbe),
            2 => Some(Self::Localizer),
            _ => None,
        }
    }
}

/// Everything a trial run depends on. [`CtTrialConfig::thesis`] holds the
/// stated defaults; every number is in the report.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CtTrialConfig {
    #[serde(serialize_with = "ser_strategy")]
    pub strategy: Strategy,
    /// Target bead diameter, mm (a hit: tip within D/2 of its centre).
    pub sphere_mm: f64,
    pub trials: usize,
    /// Seed of the run: trial i uses phantom seed `seed * 1000 + i` and its
    /// own random placement, entry, tremor and localizer noise.
    pub seed: u64,
    /// Phantom grid, voxels (i, j, k).
    pub phantom_dims: [usize; 3],
    /// CT voxel size (pixel, pixel, slice), mm. The thesis does not state
    /// its scanner's; 0.8 x 0.8 x 2 mm is a common abdominal protocol.
    pub voxel_mm: [f64; 3],
    /// CT noise, HU (white, per voxel).
    pub noise_std_hu: f64,
    /// Skin marker diameter, mm.
    pub marker_diameter_mm: f64,
    /// Spread of the arm's true geometry about the nominal one (the
    /// uncalibrated robot; the kinematic calibration's dataset spread).
    pub true_length_sigma_mm: f64,
    pub true_angle_sigma_deg: f64,
    /// Calibration residual: the calibrated model's parameters differ from
    /// the true ones by N(0, these) per parameter.
    pub residual_length_sigma_mm: f64,
    pub residual_angle_sigma_deg: f64,
    /// Strategy I: the hand's tremor amplitude per joint, rad (what it
    /// leaves when it lets go is the touching error).
    pub tremor_rad: f64,
    /// Strategy I: hand speed, rad/s.
    pub hand_speed_rad_s: f64,
    /// Strategy II: localizer noise per coordinate of every sphere and skin
    /// marker, mm (Table 3: 0.7 mm).
    pub localizer_std_mm: f64,
    /// Largest tilt of the needle path from the anterior direction, deg.
    pub max_entry_tilt_deg: f64,
    /// Strategy II: how far before the entry (along the path) the operator
    /// guides the needle before the localizer is read, mm (the marker
    /// frame's lever to the target grows with it).
    pub reading_standoff_mm: f64,
    /// A new phantom (CT scan) per trial (seed `seed * 1000 + trial`);
    /// false: one scan per run (seed `seed * 1000`), as the thesis scanned
    /// its board once for 24 trials. Placement, entry, tremor and
    /// localizer noise differ per trial either way.
    pub phantom_per_trial: bool,
}

fn ser_strategy<S: serde::Serializer>(s: &Strategy, ser: S) -> Result<S::Ok, S::Error> {
    ser.serialize_u8(s.number())
}

impl CtTrialConfig {
    /// The stated defaults for `strategy`, `sphere_mm`, `trials`, `seed`.
    pub fn thesis(strategy: Strategy, sphere_mm: f64, trials: usize, seed: u64) -> Self {
        Self {
            strategy,
            sphere_mm,
            trials,
            seed,
            phantom_dims: [256, 256, 60],
            voxel_mm: [0.8, 0.8, 2.0],
            noise_std_hu: 15.0,
            marker_diameter_mm: 12.0,
            true_length_sigma_mm: 0.5,
            true_angle_sigma_deg: 0.2,
            residual_length_sigma_mm: 0.05,
            residual_angle_sigma_deg: 0.005,
            tremor_rad: 1e-4,
            hand_speed_rad_s: 0.5,
            localizer_std_mm: 0.7,
            max_entry_tilt_deg: 20.0,
            reading_standoff_mm: 60.0,
            phantom_per_trial: false,
        }
    }

    /// Refuses numbers a run cannot use (nothing runs).
    pub fn check(&self) -> Result<(), CtTrialError> {
        let bad = |what: &str| {
            Err(CtTrialError::new(
                None,
                Stage::Config,
                format!("{what}: give a finite, sensible value"),
            ))
        };
        if !(self.sphere_mm.is_finite() && self.sphere_mm > 0.0 && self.sphere_mm <= 20.0) {
            return bad("--sphere-mm must be in (0, 20] mm");
        }
        if self.trials == 0 || self.trials > 1000 {
            return bad("--trials must be 1..=1000");
        }
        for (v, what) in [
            (self.noise_std_hu, "noise_std_hu"),
            (self.true_length_sigma_mm, "true_length_sigma_mm"),
            (self.true_angle_sigma_deg, "true_angle_sigma_deg"),
            (self.residual_length_sigma_mm, "residual_length_sigma_mm"),
            (self.residual_angle_sigma_deg, "residual_angle_sigma_deg"),
            (self.tremor_rad, "tremor_rad"),
            (self.localizer_std_mm, "--localizer-std-mm"),
            (self.max_entry_tilt_deg, "max_entry_tilt_deg"),
            (self.reading_standoff_mm, "reading_standoff_mm"),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(what);
            }
        }
        if self.tremor_rad > navi_hil::arm::hand::MAX_TREMOR_RAD {
            return bad("tremor_rad exceeds the simulated hand's maximum");
        }
        if self.max_entry_tilt_deg > 45.0 {
            return bad("max_entry_tilt_deg above 45 deg");
        }
        Ok(())
    }
}

/// Where a trial stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    Config,
    Phantom,
    Markers,
    Placement,
    Arm,
    Registration,
    Plan,
}

/// Why a run stopped (the arm is left locked or passive, never moving).
#[derive(Debug, Clone, PartialEq)]
pub struct CtTrialError {
    /// Trial, 1-based (None: before the first).
    pub trial: Option<usize>,
    pub stage: Stage,
    pub reason: String,
}

impl CtTrialError {
    fn new(trial: Option<usize>, stage: Stage, reason: impl Into<String>) -> Self {
        Self {
            trial,
            stage,
            reason: reason.into(),
        }
    }
}

impl fmt::Display for CtTrialError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let stage = match self.stage {
            Stage::Config => "configuration",
            Stage::Phantom => "phantom",
            Stage::Markers => "marker detection",
            Stage::Placement => "patient placement",
            Stage::Arm => "emulated arm",
            Stage::Registration => "registration",
            Stage::Plan => "needle plan",
        };
        match self.trial {
            Some(t) => write!(f, "trial {t}, {stage}: {}", self.reason),
            None => write!(f, "{stage}: {}", self.reason),
        }
    }
}

impl std::error::Error for CtTrialError {}

/// One trial's outcome.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CtTrialRecord {
    /// 1-based.
    pub trial: usize,
    pub phantom_seed: u64,
    /// Needle tip (true geometry) to the bead's true centre, mm.
    pub error_mm: f64,
    pub hit: bool,
    /// Worst detected CT marker centre vs its truth, mm.
    pub ct_marker_error_mm: f64,
    /// Strategy I: worst touched marker centre vs its truth (RCS), mm;
    /// strategy II: None.
    pub touch_error_mm: Option<f64>,
    /// RMS residual of the registration fit, mm.
    pub fre_mm: f64,
    /// The registration's own error at the target: estimated vs true
    /// `rcs_from_ct` applied to the target, mm.
    pub registration_error_mm: f64,
    /// Predicted RMS error at the target, mm (strategy I: Fitzpatrick-West
    /// from the touching error this trial measured; strategy II:
    /// [`predicted_target_error_mm`] at the stated localizer noise).
    pub predicted_tre_mm: f64,
    /// Tip (true geometry) vs the planned target in the estimated RCS:
    /// what the arm adds (calibration residual, encoder counts), mm.
    pub arm_error_mm: f64,
    pub depth_mm: f64,
}

/// A run's outcome.
#[derive(Debug, Clone, Serialize)]
pub struct CtTrialReport {
    pub config: CtTrialConfig,
    pub summary: TrialSummary,
    pub per_trial: Vec<CtTrialRecord>,
    /// Bead radius, mm.
    pub sphere_radius_mm: f64,
    /// Predicted RMS error at the target, mean over the trials, mm.
    pub predicted_tre_mean_mm: f64,
    /// Expected hit rate for an isotropic Gaussian 3D error of that RMS
    /// (Maxwell distribution): P(|e| <= D/2).
    pub predicted_hit_rate: f64,
    /// The calibrated model vs the true arm at the tool tip over the
    /// touched and planned poses, mean, mm.
    pub calibration_residual_mm: f64,
    /// Emulated time the run took, s.
    pub emulated_s: f64,
}

/// The three skin markers: two superior (the clavicles), one inferior
/// midline (the pelvis, index 2), set asymmetrically so that their
/// distances differ (an isosceles layout would be ambiguous unordered).
fn marker_layout(z_max_mm: f64) -> Vec<MarkerPlacement> {
    vec![
        MarkerPlacement {
            angle_deg: -40.0,
            z_mm: z_max_mm,
        },
        MarkerPlacement {
            angle_deg: 30.0,
            z_mm: 0.4 * z_max_mm,
        },
        MarkerPlacement {
            angle_deg: 0.0,
            z_mm: -z_max_mm,
        },
    ]
}

/// The phantom of trial `trial_seed`.
pub fn phantom_spec(cfg: &CtTrialConfig, trial_seed: u64) -> PhantomSpec {
    let mut spec =
        PhantomSpec::for_grid(cfg.phantom_dims, cfg.voxel_mm, phantom::Orientation::Axial);
    let fov_k = cfg.phantom_dims[2] as f64 * cfg.voxel_mm[2];
    let z_max = (0.5 * fov_k - cfg.marker_diameter_mm).max(0.0) * 0.6;
    spec.markers = marker_layout(z_max);
    spec.marker_diameter_mm = cfg.marker_diameter_mm;
    spec.noise_std_hu = cfg.noise_std_hu;
    spec.seed = trial_seed;
    let mut beads = vec![2.0, 4.0, 10.0];
    if !beads.iter().any(|d: &f64| (d - cfg.sphere_mm).abs() < 1e-9) {
        beads.push(cfg.sphere_mm);
        beads.sort_by(f64::total_cmp);
    }
    spec.target_diameters_mm = beads;
    spec
}

/// The probe: the needle guide's tip (NCS origin) seated at the bottom of
/// the marker's conical hole, `radius - hole depth` short of the centre.
pub fn probe_for(spec: &PhantomSpec) -> ProbeSettings {
    let depth = spec.marker_hole.as_ref().map_or(0.0, |h| h.depth_mm);
    ProbeSettings {
        tip_in_tool_mm: [0.0; 3],
        hole_depth_mm: spec.marker_diameter_mm / 2.0 - depth,
    }
}

fn v3(a: [f64; 3]) -> Vector3<f64> {
    Vector3::from(a)
}

fn iso_of(pose: &crate::kinematics::Pose) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::from(pose.translation_mm),
        UnitQuaternion::from_matrix(&pose.rotation),
    )
}

fn uniform(rng: &mut SplitMix64, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * rng.uniform()
}

/// Where the entry lies: the ray from `target` along `dir` (in the axial
/// plane and along z) leaves the body's elliptic cylinder (semi-axes `a`,
/// `b` about `centre`), mm along the ray.
fn exit_distance_mm(
    target: &Vector3<f64>,
    dir: &Vector3<f64>,
    centre: &Vector3<f64>,
    a: f64,
    b: f64,
) -> Option<f64> {
    let p = target - centre;
    // (px + s dx)^2 / a^2 + (py + s dy)^2 / b^2 = 1, the positive root.
    let qa = dir.x * dir.x / (a * a) + dir.y * dir.y / (b * b);
    let qb = 2.0 * (p.x * dir.x / (a * a) + p.y * dir.y / (b * b));
    let qc = p.x * p.x / (a * a) + p.y * p.y / (b * b) - 1.0;
    let disc = qb * qb - 4.0 * qa * qc;
    if qa <= 0.0 || disc < 0.0 {
        return None;
    }
    let s = (-qb + disc.sqrt()) / (2.0 * qa);
    (s > 0.0).then_some(s)
}

/// The home direction of the needle (tool x at q = 0, nominal model) and
/// the tool y there: the patient is laid with posterior (+y in LPS) along
/// the former, so the needle enters anteriorly in its natural orientation.
fn home_axes() -> (Vector3<f64>, Vector3<f64>) {
    let r = NaviModel::nominal()
        .tool_in_base(&JointVector::ZERO)
        .map(|p| p.rotation)
        .unwrap_or_else(|_| nalgebra::Matrix3::identity());
    (r.column(0).into_owned(), r.column(1).into_owned())
}

/// One random patient placement: LPS +y along the needle's home direction,
/// +z (superior) along the home tool y, then turned about the vertical by
/// up to 30 deg and tilted by up to 5 deg, the target put within +-60 mm
/// of a point in the middle of the calibration volume.
fn random_rcs_from_ct(rng: &mut SplitMix64, target_ct: &Vector3<f64>) -> Isometry3<f64> {
    let (h, g) = home_axes();
    let r0 = nalgebra::Matrix3::from_columns(&[h.cross(&g), h, g]);
    let yaw =
        Rotation3::from_axis_angle(&Vector3::z_axis(), uniform(rng, -30.0, 30.0).to_radians());
    let tilt = Rotation3::from_euler_angles(
        uniform(rng, -5.0, 5.0).to_radians(),
        0.0,
        uniform(rng, -5.0, 5.0).to_radians(),
    );
    let r = yaw.into_inner() * r0 * tilt.into_inner();
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    let target_rcs = Vector3::new(
        1300.0 + uniform(rng, -60.0, 60.0),
        uniform(rng, -60.0, 60.0),
        60.0 + uniform(rng, -60.0, 60.0),
    );
    let t = target_rcs - rotation * target_ct;
    Isometry3::from_parts(Translation3::from(t), rotation)
}

fn maxwell_cdf(x: f64, rms: f64) -> f64 {
    if rms <= 0.0 {
        return 1.0;
    }
    // |e| of an isotropic 3D Gaussian with per-axis sigma = rms / sqrt(3).
    let s = rms / 3f64.sqrt();
    let u = x / s;
    erf(u / std::f64::consts::SQRT_2)
        - (2.0 / std::f64::consts::PI).sqrt() * u * (-u * u / 2.0).exp()
}

/// Abramowitz-Stegun 7.1.26 (|error| < 1.5e-7), enough for a rate.
fn erf(x: f64) -> f64 {
    let t = 1.0 / (1.0 + 0.327_591_1 * x.abs());
    let y = 1.0
        - (((((1.061_405_429 * t - 1.453_152_027) * t) + 1.421_413_741) * t - 0.284_496_736) * t
            + 0.254_829_592)
            * t
            * (-x * x).exp();
    y.copysign(x)
}

/// A CT scan as the workflow uses it: the phantom's truth and the markers
/// detected in its volume (the volume itself is dropped after detection).
#[derive(Debug, Clone)]
struct Scan {
    spec: PhantomSpec,
    truth: PhantomTruth,
    /// Markers as detected in CT (unordered), LPS mm.
    detected_ct: Vec<Vector3<f64>>,
    ct_marker_error_mm: f64,
}

fn scan(cfg: &CtTrialConfig, trial: usize, phantom_seed: u64) -> Result<Scan, CtTrialError> {
    let spec = phantom_spec(cfg, phantom_seed);
    let (volume, truth) = phantom::generate(&spec)
        .map_err(|e| CtTrialError::new(Some(trial), Stage::Phantom, e.to_string()))?;
    let found = find_markers(&volume, &MarkerParams::new(cfg.marker_diameter_mm))
        .map_err(|e| CtTrialError::new(Some(trial), Stage::Markers, e.to_string()))?;
    drop(volume);
    if found.len() != truth.markers.len() {
        return Err(CtTrialError::new(
            Some(trial),
            Stage::Markers,
            format!(
                "found {} markers, the phantom has {}",
                found.len(),
                truth.markers.len()
            ),
        ));
    }
    let detected_ct: Vec<Vector3<f64>> = found.iter().map(|m| m.center_lps_mm).collect();
    let ct_marker_error_mm = marker_error(&detected_ct, &truth);
    Ok(Scan {
        spec,
        truth,
        detected_ct,
        ct_marker_error_mm,
    })
}

/// Everything of one trial that is fixed before the arm moves.
struct Scene {
    truth: PhantomTruth,
    /// Markers as detected in CT (unordered), LPS mm.
    detected_ct: Vec<Vector3<f64>>,
    ct_marker_error_mm: f64,
    rcs_from_ct: Isometry3<f64>,
    target_ct: Vector3<f64>,
    entry_ct: Vector3<f64>,
    /// The probe's joint angles for each marker on the true arm (strategy I).
    aimed: Vec<JointVector>,
}

fn marker_error(detected: &[Vector3<f64>], truth: &PhantomTruth) -> f64 {
    truth
        .markers
        .iter()
        .map(|m| {
            detected
                .iter()
                .map(|d| (d - v3(m.center_lps_mm)).norm())
                .fold(f64::INFINITY, f64::min)
        })
        .fold(0.0, f64::max)
}

/// Attempts at a reachable placement before a trial gives up.
pub const PLACEMENT_ATTEMPTS: usize = 60;

#[allow(clippy::too_many_arguments)]
fn build_scene(
    cfg: &CtTrialConfig,
    trial: usize,
    scan: Scan,
    rng: &mut SplitMix64,
    true_model: &NaviModel,
    model: &NaviModel,
    limits: &JointLimits,
    probe: &ProbeSettings,
    from_q: &JointVector,
) -> Result<Scene, CtTrialError> {
    let Scan {
        spec,
        truth,
        detected_ct,
        ct_marker_error_mm,
    } = scan;
    let bead = truth
        .targets
        .iter()
        .find(|t| (t.diameter_mm - cfg.sphere_mm).abs() < 1e-9)
        .ok_or_else(|| {
            CtTrialError::new(Some(trial), Stage::Phantom, "no bead of that diameter")
        })?;
    let target_ct = v3(bead.center_lps_mm);
    let centre = v3(spec.center_lps_mm);
    let [a, b] = spec.body_semi_axes_mm;
    let mut last = String::from("no attempt");
    for _ in 0..PLACEMENT_ATTEMPTS {
        // Entry: anterior (-y), tilted by up to the stated angle.
        let tilt = uniform(rng, 0.0, cfg.max_entry_tilt_deg).to_radians();
        let azimuth = uniform(rng, 0.0, std::f64::consts::TAU);
        let out = Vector3::new(
            tilt.sin() * azimuth.cos(),
            -tilt.cos(),
            tilt.sin() * azimuth.sin(),
        );
        let Some(s) = exit_distance_mm(&target_ct, &out, &centre, a, b) else {
            last = "the entry ray does not leave the body".into();
            continue;
        };
        let entry_ct = target_ct + out * s;
        let rcs_from_ct = random_rcs_from_ct(rng, &target_ct);
        let mut aimed = Vec::new();
        if cfg.strategy == Strategy::TouchProbe {
            for (i, m) in truth.markers.iter().enumerate() {
                let marker_rcs = rcs_from_ct
                    .transform_point(&v3(m.center_lps_mm).into())
                    .coords;
                let axis = rcs_from_ct.rotation * -v3(m.outward_normal_lps);
                match ct::probe_joints_for_marker(true_model, probe, &marker_rcs, &axis, limits) {
                    Ok(q) => aimed.push(q),
                    Err(e) => {
                        last = format!("marker {}: {e}", i + 1);
                        break;
                    }
                }
            }
            if aimed.len() != truth.markers.len() {
                continue;
            }
        }
        // The path must be feasible on both models (the plan uses the
        // calibrated one; the placement is judged on the true one).
        let e = rcs_from_ct.transform_point(&entry_ct.into()).coords;
        let t = rcs_from_ct.transform_point(&target_ct.into()).coords;
        let start = aimed.last().unwrap_or(from_q);
        let opts = crate::kinematics::ik::IkOptions::default();
        let ok = crate::kinematics::targeting::plan(true_model, &e, &t, start, limits, &opts)
            .and_then(|_| crate::kinematics::targeting::plan(model, &e, &t, start, limits, &opts));
        match ok {
            Ok(_) => {
                return Ok(Scene {
                    truth,
                    detected_ct,
                    ct_marker_error_mm,
                    rcs_from_ct,
                    target_ct,
                    entry_ct,
                    aimed,
                })
            }
            Err(e) => last = format!("path: {e}"),
        }
    }
    Err(CtTrialError::new(
        Some(trial),
        Stage::Placement,
        format!("no reachable placement in {PLACEMENT_ATTEMPTS} draws (last: {last})"),
    ))
}

fn arm_err(trial: usize) -> impl Fn(anyhow::Error) -> CtTrialError {
    move |e| CtTrialError::new(Some(trial), Stage::Arm, format!("{e:#}"))
}

/// Emulated time the hand may take to seat the probe.
const HAND_TIMEOUT_S: f64 = 20.0;

/// Times the hand is asked to seat the probe before the touch gives up.
const HAND_ATTEMPTS: u64 = 3;

enum SeatError {
    /// Joint (1-based) the hand reported blocked.
    Blocked(usize),
    Other(anyhow::Error),
}

impl From<anyhow::Error> for SeatError {
    fn from(e: anyhow::Error) -> Self {
        Self::Other(e)
    }
}

impl From<crate::arm::ArmError> for SeatError {
    fn from(e: crate::arm::ArmError) -> Self {
        Self::Other(e.into())
    }
}

/// One hand motion to `aimed` with tremor, waited for until the hand lets go.
fn seat_probe(
    run: &mut EmulatedRun,
    aimed: &JointVector,
    cfg: &CtTrialConfig,
    tremor_seed: u64,
) -> Result<(), SeatError> {
    let id = run
        .hand
        .guide(HandMotion {
            targets_rad: aimed.0.iter().map(|v| Some(*v)).collect(),
            speed_rad_s: cfg.hand_speed_rad_s,
            tremor: Tremor {
                amplitude_rad: cfg.tremor_rad,
                frequency_hz: navi_hil::arm::hand::TREMOR_HZ_DEFAULT,
                seed: tremor_seed,
            },
        })
        .map_err(|e| SeatError::Other(e.into()))?;
    let started = run.now();
    loop {
        run.arm.hold(std::time::Duration::from_millis(20))?;
        let st = run.hand.state();
        if st.motion_id == id && st.done() {
            if let Some(j) = st
                .joints
                .iter()
                .position(|j| j.outcome == JointHandOutcome::Blocked)
            {
                return Err(SeatError::Blocked(j + 1));
            }
            return Ok(());
        }
        if (run.now() - started).as_secs_f64() > HAND_TIMEOUT_S {
            return Err(SeatError::Other(anyhow::anyhow!(
                "the hand did not seat the probe in {HAND_TIMEOUT_S} s"
            )));
        }
    }
}

/// Strategy I's touch on the in-process arm: the hand seats the probe at
/// `aimed` (with tremor) and lets go; the encoders are sampled like
/// [`ct::touch`] does (a still window of [`TOUCH_SAMPLES`] at 100 Hz, the
/// same [`ct::average_samples`]). Returns the averaged angles.
fn touch_in_process(
    run: &mut EmulatedRun,
    aimed: &JointVector,
    cfg: &CtTrialConfig,
    tremor_seed: u64,
) -> anyhow::Result<JointVector> {
    // A joint the hand reports blocked is guided again (a person tries
    // again): the hand model calls a joint blocked when it has not moved
    // 1e-4 rad 50 ms into a motion, which a very short move can trip.
    let mut attempt = 0;
    loop {
        attempt += 1;
        match seat_probe(run, aimed, cfg, tremor_seed.wrapping_add(attempt)) {
            Ok(()) => break,
            Err(SeatError::Blocked(_)) if attempt < HAND_ATTEMPTS => {}
            Err(SeatError::Blocked(j)) => anyhow::bail!(
                "the hand could not move joint {j} in {HAND_ATTEMPTS} attempts (blocked: check that the arm is passive)"
            ),
            Err(SeatError::Other(e)) => return Err(e),
        }
    }
    let mut window = std::collections::VecDeque::with_capacity(TOUCH_SAMPLES);
    let started = run.now();
    loop {
        let reports = run.arm.client.status()?;
        let mut s = TouchSample {
            angles_counts: Vec::with_capacity(JOINTS),
            moving: Vec::new(),
            fault: Vec::new(),
            brake_locked: Vec::new(),
            clutch_locked: Vec::new(),
        };
        for r in reports.iter().take(JOINTS) {
            let l = r
                .latched
                .ok_or_else(|| anyhow::anyhow!("joint {} did not answer", r.joint + 1))?;
            s.angles_counts.push(i32::from(l.angle_counts as i16));
            s.moving.push(l.status.moving());
            s.fault.push(l.status.fault());
            s.brake_locked.push(l.status.brake_locked());
            s.clutch_locked.push(l.status.clutch_locked());
        }
        if window.len() == TOUCH_SAMPLES {
            window.pop_front();
        }
        window.push_back(s);
        if window.len() == TOUCH_SAMPLES {
            match ct::average_samples(window.make_contiguous()) {
                Ok((q, _)) => return Ok(q),
                Err(ct::TouchError::Moving { .. }) if run.now() - started < ct::TOUCH_SETTLE => {}
                Err(e) => anyhow::bail!("{e}"),
            }
        }
        run.arm
            .hold(std::time::Duration::from_secs_f64(1.0 / ct::TOUCH_RATE_HZ))?;
    }
}

fn pts(v: &[Vector3<f64>]) -> Vec<Point> {
    v.iter().map(|p| Point::from(*p)).collect()
}

/// Runs `cfg.trials` trials. Deterministic for `cfg.seed`.
pub fn run(cfg: &CtTrialConfig) -> Result<CtTrialReport, CtTrialError> {
    cfg.check()?;
    let arm_config = ArmConfig::default();
    let limits = JointLimits::from_arm_config(&arm_config);
    let mut rng = SplitMix64::new(cfg.seed ^ 0x5EED_C7A1);
    // The arm's true geometry and the calibrated model of it.
    let true_params = random_params(
        &mut rng,
        cfg.true_length_sigma_mm,
        cfg.true_angle_sigma_deg.to_radians(),
    );
    let residual = random_params(
        &mut rng,
        cfg.residual_length_sigma_mm,
        cfg.residual_angle_sigma_deg.to_radians(),
    );
    let mut calibrated = true_params;
    for (c, r) in calibrated.0.iter_mut().zip(residual.0) {
        *c += r;
    }
    let true_model = NaviModel::new(&true_params);
    let model = NaviModel::new(&ErrorParams(calibrated.0));
    let probe = probe_for(&phantom_spec(cfg, 0));
    let mut run = EmulatedRun::start(cfg.seed, &arm_config).map_err(arm_err(0))?;
    let mut q = run.encoders().map_err(arm_err(0))?;
    let mut noise = GaussianRng::new(cfg.seed.wrapping_mul(7919).wrapping_add(11));
    let mut records = Vec::with_capacity(cfg.trials);
    let mut shared_scan: Option<Scan> = None;
    let mut residual_sum = 0.0;
    let mut residual_n = 0usize;
    let residual_at = |q: &JointVector| -> Option<f64> {
        let a = true_model.tool_in_base(q).ok()?;
        let b = model.tool_in_base(q).ok()?;
        Some((a.translation_mm - b.translation_mm).norm())
    };
    for i in 0..cfg.trials {
        let trial = i + 1;
        let phantom_seed = cfg
            .seed
            .wrapping_mul(1000)
            .wrapping_add(if cfg.phantom_per_trial { i as u64 } else { 0 });
        let this_scan = match &shared_scan {
            Some(s) => s.clone(),
            None => {
                let s = scan(cfg, trial, phantom_seed)?;
                if !cfg.phantom_per_trial {
                    shared_scan = Some(s.clone());
                }
                s
            }
        };
        let scene = build_scene(
            cfg,
            trial,
            this_scan,
            &mut rng,
            &true_model,
            &model,
            &limits,
            &probe,
            &q,
        )?;
        let reg_err = |e: navi_register::RegistrationError| {
            CtTrialError::new(Some(trial), Stage::Registration, e.to_string())
        };
        let markers_true_rcs: Vec<Vector3<f64>> = scene
            .truth
            .markers
            .iter()
            .map(|m| {
                scene
                    .rcs_from_ct
                    .transform_point(&v3(m.center_lps_mm).into())
                    .coords
            })
            .collect();
        // Registration: rcs_from_ct estimated, the FRE, the predicted TRE.
        let (rcs_from_ct, fre_mm, predicted_tre_mm, touch_error_mm) = match cfg.strategy {
            Strategy::TouchProbe => {
                run.arm
                    .set_mode(JointMode::Passive)
                    .map_err(|e| CtTrialError::new(Some(trial), Stage::Arm, e.to_string()))?;
                let mut touched = Vec::new();
                for (k, aimed) in scene.aimed.iter().enumerate() {
                    let qt = touch_in_process(&mut run, aimed, cfg, phantom_seed * 16 + k as u64)
                        .map_err(|e| {
                        CtTrialError::new(
                            Some(trial),
                            Stage::Registration,
                            format!("touching marker {}: {e:#}", k + 1),
                        )
                    })?;
                    let (_, _, m) = ct::marker_from_joints(&model, &probe, &qt).map_err(|e| {
                        CtTrialError::new(Some(trial), Stage::Registration, e.to_string())
                    })?;
                    if let Some(r) = residual_at(&qt) {
                        residual_sum += r;
                        residual_n += 1;
                    }
                    touched.push(m);
                }
                let c = find_correspondence(
                    &pts(&touched),
                    &pts(&scene.detected_ct),
                    &MatchOptions::default(),
                )
                .map_err(reg_err)?;
                let touch_err: Vec<f64> = touched
                    .iter()
                    .zip(&markers_true_rcs)
                    .map(|(t, m)| (t - m).norm())
                    .collect();
                let fle =
                    (touch_err.iter().map(|e| e * e).sum::<f64>() / touch_err.len() as f64).sqrt();
                let tre = fitzpatrick_tre_mm(&scene.detected_ct, fle, &scene.target_ct)
                    .unwrap_or(f64::NAN);
                (
                    c.registration.fixed_from_moving,
                    c.registration.fre_mm,
                    tre,
                    Some(touch_err.iter().copied().fold(0.0, f64::max)),
                )
            }
            Strategy::Localizer => {
                // The operator guides the end-effector into the scene: the
                // needle `reading_standoff_mm` before the entry, along the
                // path (planned on the true placement: the operator sees
                // the patient), then the localizer is read.
                let entry_rcs = scene
                    .rcs_from_ct
                    .transform_point(&scene.entry_ct.into())
                    .coords;
                let target_rcs = scene
                    .rcs_from_ct
                    .transform_point(&scene.target_ct.into())
                    .coords;
                let along = (target_rcs - entry_rcs).normalize();
                let standoff = crate::kinematics::targeting::plan(
                    &model,
                    &(entry_rcs - along * cfg.reading_standoff_mm),
                    &target_rcs,
                    &q,
                    &limits,
                    &crate::kinematics::ik::IkOptions::default(),
                )
                .map_err(|e| {
                    CtTrialError::new(
                        Some(trial),
                        Stage::Placement,
                        format!("the reading pose before the entry: {e}"),
                    )
                })?;
                q = run
                    .move_to(&q, &standoff, &limits)
                    .map_err(arm_err(trial))?;
                // The needle where the arm is now: true geometry for what
                // the localizer sees, the calibrated model for what the
                // software believes (eq. 83's rcs_from_needle).
                let rcs_from_needle_true = iso_of(
                    &true_model
                        .tool_in_base(&q)
                        .map_err(|e| CtTrialError::new(Some(trial), Stage::Arm, e.to_string()))?,
                );
                let rcs_from_needle = iso_of(
                    &model
                        .tool_in_base(&q)
                        .map_err(|e| CtTrialError::new(Some(trial), Stage::Arm, e.to_string()))?,
                );
                if let Some(r) = residual_at(&q) {
                    residual_sum += r;
                    residual_n += 1;
                }
                let bench = SimulatedScene::bench();
                let true_ct: [Point; 3] =
                    std::array::from_fn(|k| Point::from(v3(scene.truth.markers[k].center_lps_mm)));
                let sim = SimulatedScene {
                    rcs_from_ct: scene.rcs_from_ct,
                    rcs_from_needle: rcs_from_needle_true,
                    patient_markers_in_ct: true_ct,
                    pelvis: 2,
                    ..bench
                };
                let mut readings = sim.readings(Some((&mut noise, cfg.localizer_std_mm)));
                // The CT side: the detected markers, matched to the
                // localizer's by their distances; the pelvis marker is the
                // most inferior one (lowest S).
                // Tolerance as MatchOptions asks: 3 sqrt(2) times the
                // per-axis error (the localizer's; CT's is far smaller),
                // plus 1 mm; the layout's distances differ by 10+ mm.
                let options = MatchOptions {
                    tolerance_mm: (3.0 * std::f64::consts::SQRT_2 * cfg.localizer_std_mm + 1.0)
                        .max(MatchOptions::default().tolerance_mm),
                    ..MatchOptions::default()
                };
                let c = find_correspondence(
                    &readings.patient_markers_in_loc,
                    &pts(&scene.detected_ct),
                    &options,
                )
                .map_err(reg_err)?;
                for &(fixed, moving) in &c.registration.pairs {
                    readings.patient_markers_in_ct[fixed] = Point::from(scene.detected_ct[moving]);
                }
                readings.pelvis = (0..3)
                    .min_by(|&x, &y| {
                        readings.patient_markers_in_ct[x]
                            .z
                            .total_cmp(&readings.patient_markers_in_ct[y].z)
                    })
                    .unwrap_or(2);
                let input = StrategyTwoInput::from_markers(
                    &readings,
                    FrameFit::LeastSquares,
                    rcs_from_needle,
                    sim.m_from_needle,
                )
                .map_err(reg_err)?;
                let two = StrategyTwo::compute(&input);
                let fle_3d = cfg.localizer_std_mm * 3f64.sqrt();
                let tre = predicted_target_error_mm(
                    &readings,
                    &input,
                    &Point::from(scene.target_ct),
                    fle_3d,
                )
                .map_err(reg_err)?;
                (two.rcs_from_ct, c.registration.fre_mm, tre, None)
            }
        };
        let target_true_rcs = scene
            .rcs_from_ct
            .transform_point(&scene.target_ct.into())
            .coords;
        let registration_error_mm =
            (rcs_from_ct.transform_point(&scene.target_ct.into()).coords - target_true_rcs).norm();
        let q_now = run.encoders().map_err(arm_err(trial))?;
        let plan = ct::plan_from_ct(
            &rcs_from_ct,
            &scene.entry_ct,
            &scene.target_ct,
            &model,
            &limits,
            &q_now,
            None,
        )
        .map_err(|e| CtTrialError::new(Some(trial), Stage::Plan, e.to_string()))?;
        q = run
            .move_to(&q_now, &plan.needle, &limits)
            .map_err(arm_err(trial))?;
        if let Some(r) = residual_at(&q) {
            residual_sum += r;
            residual_n += 1;
        }
        let reached = true_model
            .tool_in_base(&q)
            .map_err(|e| CtTrialError::new(Some(trial), Stage::Arm, e.to_string()))?;
        let tip = reached.translation_mm + reached.rotation.column(0) * plan.needle.depth_mm;
        let error_mm = (tip - target_true_rcs).norm();
        records.push(CtTrialRecord {
            trial,
            phantom_seed,
            error_mm,
            hit: error_mm <= cfg.sphere_mm / 2.0,
            ct_marker_error_mm: scene.ct_marker_error_mm,
            touch_error_mm,
            fre_mm,
            registration_error_mm,
            predicted_tre_mm,
            arm_error_mm: (tip - plan.target_rcs_mm).norm(),
            depth_mm: plan.needle.depth_mm,
        });
    }
    let errors: Vec<f64> = records.iter().map(|r| r.error_mm).collect();
    let summary = TrialSummary::of(&errors, cfg.sphere_mm);
    let predicted_tre_mean_mm =
        records.iter().map(|r| r.predicted_tre_mm).sum::<f64>() / records.len().max(1) as f64;
    Ok(CtTrialReport {
        config: cfg.clone(),
        summary,
        sphere_radius_mm: cfg.sphere_mm / 2.0,
        predicted_tre_mean_mm,
        predicted_hit_rate: maxwell_cdf(cfg.sphere_mm / 2.0, predicted_tre_mean_mm),
        calibration_residual_mm: residual_sum / residual_n.max(1) as f64,
        emulated_s: run.now().as_secs_f64(),
        per_trial: records,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn maxwell_cdf_matches_known_values() {
        // P(|e| <= sigma * sqrt(3)) for a 3D Gaussian is about 0.608.
        assert!((maxwell_cdf(3f64.sqrt(), 3f64.sqrt()) - 0.6084).abs() < 1e-3);
        assert!(maxwell_cdf(100.0, 1.0) > 0.999_999);
        assert!(maxwell_cdf(0.0, 1.0).abs() < 1e-6);
    }

    #[test]
    fn the_entry_ray_leaves_the_ellipse_on_the_skin() {
        let c = Vector3::new(1.0, 2.0, 3.0);
        let t = c + Vector3::new(0.0, -10.0, 0.0);
        let s = exit_distance_mm(&t, &Vector3::new(0.0, -1.0, 0.0), &c, 70.0, 50.0).unwrap();
        assert!((s - 40.0).abs() < 1e-9, "{s}");
    }

    #[test]
    fn the_marker_layout_is_not_isosceles() {
        let cfg = CtTrialConfig::thesis(Strategy::TouchProbe, 2.0, 1, 1);
        let spec = phantom_spec(&cfg, 1);
        assert_eq!(spec.markers.len(), 3);
        assert!(spec.target_diameters_mm.contains(&2.0));
        assert!((probe_for(&spec).hole_depth_mm - 2.0).abs() < 1e-12);
    }
}
