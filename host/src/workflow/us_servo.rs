//! Ultrasound visual servoing (UR5 thesis 3.4-3.5, eq. 3.3, Algorithm 5):
//! the tracked circle centre in each B-mode frame becomes a probe-frame
//! twist that centres the probe over the structure while keeping the axial
//! distance; `navi_ur5::servo` turns it into `qdot = J^-1(q) nu` (damped)
//! with its speed and acceleration limits, its deadman (no fresh image with
//! a detection within the bound: stop) and its stop on any robot safety
//! event.
//!
//! Layers: [`ProbeGeometry`] maps image pixels to the probe (flange) frame;
//! [`CentringLaw`] is the pure proportional law; [`UsServoSource`] is the
//! `TwistSource` that pulls frames from an [`ImageSource`] at the frame
//! rate, tracks them and emits twists; [`DirImages`] plays a PNG folder
//! (`navi ur5 servo`); [`ClosedLoopProbe`] renders each frame from the
//! structure's true position relative to the current emulated probe pose
//! (`navi trial ur5-us`, [`run_trial`]).
//!
//! Geometry (chosen here; the issue is silent): the image plane is the
//! probe's x-z plane, the transducer face at the flange origin. Image
//! columns `u` run along probe +x (lateral), rows `v` along probe +z
//! (axial, depth into the tissue); the lateral origin is the image's middle
//! column `(W - 1) / 2`, the axial origin row 0 (the face). Square pixels of
//! `pixel_mm` (0.2 mm: 256 px = 51.2 mm).

use nalgebra::Vector3;
use navi_ur5::kinematics::{flange_in_base, Pose, Twist};
use navi_ur5::rtde::RobotState;
use navi_ur5::servo::{self, ServoConfig, StopReason, TwistSample, TwistSource};
use navi_us::render::{render_sequence, RenderParams, Rng};
use navi_us::{GreyImage, Tracker, TrackerParams};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Where the image sits in the probe (flange) frame.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ProbeGeometry {
    pub pixel_mm: f64,
    pub width_px: usize,
    pub height_px: usize,
    /// Distance from the flange origin to the transducer face along probe z.
    pub face_offset_mm: f64,
}

impl ProbeGeometry {
    /// Lateral origin: the middle column.
    fn u0(&self) -> f64 {
        (self.width_px as f64 - 1.0) / 2.0
    }

    /// Image point (pixels) to the probe frame (mm, y = 0: the image plane).
    pub fn image_to_probe_mm(&self, center_px: [f64; 2]) -> Vector3<f64> {
        Vector3::new(
            (center_px[0] - self.u0()) * self.pixel_mm,
            0.0,
            self.face_offset_mm + center_px[1] * self.pixel_mm,
        )
    }

    /// Probe-frame point (mm) to the image (pixels; its y is dropped).
    pub fn probe_to_image_px(&self, p_in_probe_mm: &Vector3<f64>) -> [f64; 2] {
        [
            self.u0() + p_in_probe_mm.x / self.pixel_mm,
            (p_in_probe_mm.z - self.face_offset_mm) / self.pixel_mm,
        ]
    }
}

/// Proportional centring: the probe moves along its x and z with
/// `gain_per_s` times the structure's lateral offset and its depth error,
/// capped at `max_speed_mm_s`; no rotation, no motion out of the plane.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct CentringLaw {
    pub gain_per_s: f64,
    pub max_speed_mm_s: f64,
    /// Axial distance to keep; `None`: the depth at the first detection.
    pub target_depth_mm: Option<f64>,
}

impl Default for CentringLaw {
    fn default() -> Self {
        // 2/s: error halves in 0.35 s, a tenth of the 25 Hz frame rate's
        // bandwidth (one-frame delay stays harmless: k T = 0.08 << 1).
        CentringLaw {
            gain_per_s: 2.0,
            max_speed_mm_s: 20.0,
            target_depth_mm: None,
        }
    }
}

impl CentringLaw {
    /// The base-frame twist for a structure at `structure_in_probe_mm`
    /// seen from `flange_in_base`, with the depth setpoint `target_depth_mm`.
    pub fn twist(
        &self,
        flange_in_base: &Pose,
        structure_in_probe_mm: &Vector3<f64>,
        target_depth_mm: f64,
    ) -> (Twist, Vector3<f64>) {
        // Moving the probe towards the structure reduces the error: the
        // velocity has the error's sign.
        let err = Vector3::new(
            structure_in_probe_mm.x,
            0.0,
            structure_in_probe_mm.z - target_depth_mm,
        );
        let mut v_probe = err * self.gain_per_s;
        let n = v_probe.norm();
        if n > self.max_speed_mm_s && n > 0.0 {
            v_probe *= self.max_speed_mm_s / n;
        }
        let v_base = flange_in_base.rotation * v_probe;
        (
            Twist {
                linear_mm_s: [v_base.x, v_base.y, v_base.z],
                angular_rad_s: [0.0; 3],
            },
            v_probe,
        )
    }
}

/// A stream of B-mode frames. `next_frame` is called at the frame rate with
/// the probe pose at acquisition; `Ok(None)`: no new image now.
pub trait ImageSource {
    fn next_frame(&mut self, t_s: f64, flange_in_base: &Pose) -> Result<Option<GreyImage>, String>;
    /// True when the stream has ended for good.
    fn ended(&self) -> bool;
}

/// One frame as the servo saw it.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct FrameLog {
    pub frame: usize,
    pub t_s: f64,
    pub detected: bool,
    pub filtered_center_px: Option<[f64; 2]>,
    /// Commanded probe-frame velocity (x, y, z), zero without a detection.
    pub probe_velocity_mm_s: [f64; 3],
    pub flange_in_base_mm: [f64; 3],
}

/// The `TwistSource` of the image-based loop.
pub struct UsServoSource<S: ImageSource> {
    pub source: S,
    pub tracker: Tracker,
    pub geometry: ProbeGeometry,
    pub law: CentringLaw,
    pub frame_period_s: f64,
    start: Option<Instant>,
    next_frame_s: f64,
    frame: usize,
    target_depth_mm: Option<f64>,
    pub log: Vec<FrameLog>,
    /// A source error (bad file): the loop ends and reports it.
    pub error: Option<String>,
    /// Largest |joint speed| seen in the robot states (rad/s).
    pub peak_joint_speed_rad_s: f64,
}

impl<S: ImageSource> UsServoSource<S> {
    pub fn new(
        source: S,
        tracker: Tracker,
        geometry: ProbeGeometry,
        law: CentringLaw,
        frame_period_s: f64,
    ) -> Self {
        UsServoSource {
            source,
            tracker,
            geometry,
            law,
            frame_period_s,
            start: None,
            next_frame_s: 0.0,
            frame: 0,
            target_depth_mm: law.target_depth_mm,
            log: Vec::new(),
            error: None,
            peak_joint_speed_rad_s: 0.0,
        }
    }

    /// The depth setpoint in use (after the first detection when not given).
    pub fn target_depth_mm(&self) -> Option<f64> {
        self.target_depth_mm
    }
}

impl<S: ImageSource> TwistSource for UsServoSource<S> {
    fn sample(&mut self, now: Instant, state: &RobotState) -> Option<TwistSample> {
        let start = *self.start.get_or_insert(now);
        for v in state.actual_qd_rad_s {
            self.peak_joint_speed_rad_s = self.peak_joint_speed_rad_s.max(v.abs());
        }
        let t_s = now.saturating_duration_since(start).as_secs_f64();
        if t_s < self.next_frame_s || self.error.is_some() {
            return None;
        }
        // Keep the cadence; after a stall skip to the next slot.
        while self.next_frame_s <= t_s {
            self.next_frame_s += self.frame_period_s.max(1e-3);
        }
        let pose = flange_in_base(&state.actual_q_rad);
        let img = match self.source.next_frame(t_s, &pose) {
            Ok(Some(img)) => img,
            Ok(None) => return None,
            Err(e) => {
                self.error = Some(e);
                return None;
            }
        };
        let r = self.tracker.process(&img, t_s);
        let frame = self.frame;
        self.frame += 1;
        let mut log = FrameLog {
            frame,
            t_s,
            detected: r.detection.is_some(),
            filtered_center_px: r.filtered_center_px,
            probe_velocity_mm_s: [0.0; 3],
            flange_in_base_mm: pose.translation_mm.into(),
        };
        // Only a frame with a detection feeds the servo: a coasting Kalman
        // prediction is no measurement, so a dropout burst runs into the
        // deadman instead of steering blind.
        let sample = match (r.detection, r.filtered_center_px) {
            (Some(det), filtered) => {
                let c = filtered.unwrap_or(det.center_px);
                let p = self.geometry.image_to_probe_mm(c);
                let target = *self.target_depth_mm.get_or_insert(p.z);
                let (twist, v_probe) = self.law.twist(&pose, &p, target);
                log.probe_velocity_mm_s = v_probe.into();
                Some(TwistSample { twist, stamp: now })
            }
            _ => None,
        };
        self.log.push(log);
        sample
    }

    fn finished(&self) -> bool {
        self.error.is_some() || self.source.ended()
    }
}

/// PNG frames of a folder in name order, one per frame slot. With
/// `follow`, a folder being written (live acquisition) is rescanned when
/// exhausted and the stream never ends by itself (the deadman stops the
/// robot when frames stop coming); without, the stream ends after the last.
pub struct DirImages {
    dir: PathBuf,
    files: Vec<PathBuf>,
    next: usize,
    follow: bool,
}

impl DirImages {
    pub fn open(dir: &Path, follow: bool) -> Result<Self, String> {
        let mut d = DirImages {
            dir: dir.to_path_buf(),
            files: Vec::new(),
            next: 0,
            follow,
        };
        d.rescan()?;
        if d.files.is_empty() && !follow {
            return Err(format!(
                "no .png frames in {} (write them with `navi us render --out DIR`)",
                dir.display()
            ));
        }
        Ok(d)
    }

    fn rescan(&mut self) -> Result<(), String> {
        let rd = std::fs::read_dir(&self.dir)
            .map_err(|e| format!("cannot read {}: {e}", self.dir.display()))?;
        let mut files: Vec<PathBuf> = rd
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x.eq_ignore_ascii_case("png")))
            .collect();
        files.sort();
        self.files = files;
        Ok(())
    }
}

impl ImageSource for DirImages {
    fn next_frame(&mut self, _t_s: f64, _pose: &Pose) -> Result<Option<GreyImage>, String> {
        if self.next >= self.files.len() {
            if !self.follow {
                return Ok(None);
            }
            self.rescan()?;
            if self.next >= self.files.len() {
                return Ok(None);
            }
        }
        let path = &self.files[self.next];
        self.next += 1;
        GreyImage::read_png(path)
            .map(Some)
            .map_err(|e| format!("{}: {e}", path.display()))
    }

    fn ended(&self) -> bool {
        !self.follow && self.next >= self.files.len()
    }
}

/// Truth of one rendered frame.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct TruthLog {
    pub frame: usize,
    pub t_s: f64,
    pub true_center_px: [f64; 2],
    /// In-plane distance of the structure from the goal (middle column at
    /// the target depth).
    pub centring_error_mm: f64,
    /// Distance of the structure's axis from the image plane (should stay 0).
    pub out_of_plane_mm: f64,
    pub dropout: bool,
}

/// Frames rendered from where the structure really is relative to the
/// current probe pose. The structure is a vessel along the probe's y axis
/// at start (its cross-section is the circle of the image), fixed in the
/// base frame. One B-mode field twice the image's size is rendered once
/// (`navi_us::render::render_sequence`, one frame, its vessel near the
/// middle); each frame is the window of that field (bilinear, sub-pixel)
/// that puts the vessel where the probe would see it: the tissue and its
/// speckle move with the structure, as under an in-plane translation of a
/// real probe. Parts of the window outside the field are black.
pub struct ClosedLoopProbe<'a> {
    field: GreyImage,
    field_center_px: [f64; 2],
    pub geometry: ProbeGeometry,
    structure_in_base_mm: Vector3<f64>,
    /// Sinusoidal motion of the structure (breathing): amplitude in the
    /// start probe frame (mm, base-frame vector after rotation) and period.
    motion_in_base_mm: Option<(Vector3<f64>, f64)>,
    target_depth_mm: f64,
    dropout: Vec<bool>,
    frames: usize,
    k: usize,
    /// Called with the frame index before each frame (fault injection).
    pub on_frame: Option<Box<dyn FnMut(usize) + 'a>>,
    pub truth: Vec<TruthLog>,
}

/// Why the trial could not run.
#[derive(Debug)]
#[non_exhaustive]
pub enum TrialError {
    Render(String),
    Emulator(std::io::Error),
    Connect(navi_ur5::client::Ur5Error),
    Tracker(String),
    Config(String),
}

impl core::fmt::Display for TrialError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            TrialError::Render(e) => write!(f, "rendering the B-mode field: {e}"),
            TrialError::Emulator(e) => write!(f, "starting the emulated controller: {e}"),
            TrialError::Connect(e) => write!(f, "connecting to the emulated controller: {e}"),
            TrialError::Tracker(e) => write!(f, "tracker parameters: {e}"),
            TrialError::Config(e) => write!(f, "trial configuration: {e}"),
        }
    }
}

impl std::error::Error for TrialError {}

impl<'a> ClosedLoopProbe<'a> {
    /// Renders the field for `seed` and places the structure at
    /// `structure_in_probe_mm` relative to `flange_in_base` (start pose).
    pub fn new(
        geometry: ProbeGeometry,
        radius_mm: f64,
        seed: u64,
        flange_in_base: &Pose,
        structure_in_probe_mm: Vector3<f64>,
        target_depth_mm: f64,
        dropout: Vec<bool>,
    ) -> Result<Self, TrialError> {
        let (w, h) = (geometry.width_px, geometry.height_px);
        // The renderer draws the vessel's path from the first three uniforms
        // of its seeded generator; pick a seed whose first centre is near
        // the field's middle (checked against the returned truth below).
        let near_middle = |s: u64| {
            let mut rng = Rng::new(s);
            let ph: [f64; 3] = core::array::from_fn(|_| rng.uniform() * std::f64::consts::TAU);
            ph[0].sin().abs() < 0.4 && (ph[1].sin() + 0.2 * ph[2].sin()).abs() < 0.6
        };
        let mut tries = 0u64;
        loop {
            let s = seed.wrapping_mul(1000).wrapping_add(tries);
            tries += 1;
            if tries > 10_000 {
                return Err(TrialError::Render("no usable seed".into()));
            }
            if !near_middle(s) {
                continue;
            }
            let p = RenderParams {
                width: 2 * w,
                height: 2 * h,
                frames: 1,
                seed: s,
                pixel_mm: geometry.pixel_mm,
                radius_mm,
                dropout_probability: 0.0,
                ..RenderParams::default()
            };
            let (mut frames, truth) =
                render_sequence(&p).map_err(|e| TrialError::Render(e.to_string()))?;
            let c = truth.frames[0].center_px;
            let ok = (c[0] - w as f64).abs() < 0.3 * w as f64
                && (c[1] - h as f64).abs() < 0.3 * h as f64;
            if !ok {
                continue;
            }
            let field = frames.remove(0);
            return Ok(ClosedLoopProbe {
                field,
                field_center_px: c,
                geometry,
                structure_in_base_mm: flange_in_base.translation_mm
                    + flange_in_base.rotation * structure_in_probe_mm,
                motion_in_base_mm: None,
                target_depth_mm,
                frames: dropout.len(),
                dropout,
                k: 0,
                on_frame: None,
                truth: Vec::new(),
            });
        }
    }

    /// Moves the structure by `amplitude_in_probe_mm * sin(2 pi t / period_s)`
    /// (amplitude in the start probe frame of `flange_in_base`).
    pub fn with_motion(
        mut self,
        flange_in_base: &Pose,
        amplitude_in_probe_mm: Vector3<f64>,
        period_s: f64,
    ) -> Self {
        if period_s > 0.0 && period_s.is_finite() {
            self.motion_in_base_mm =
                Some((flange_in_base.rotation * amplitude_in_probe_mm, period_s));
        }
        self
    }

    fn window(&self, center_px: [f64; 2]) -> Result<GreyImage, String> {
        let (w, h) = (self.geometry.width_px, self.geometry.height_px);
        let (fw, fh) = (self.field.width(), self.field.height());
        let ox = self.field_center_px[0] - center_px[0];
        let oy = self.field_center_px[1] - center_px[1];
        let f = self.field.pixels();
        let at = |x: i64, y: i64| -> f32 {
            if x < 0 || y < 0 || x >= fw as i64 || y >= fh as i64 {
                0.0
            } else {
                f[x as usize + fw * y as usize]
            }
        };
        let mut px = Vec::with_capacity(w * h);
        for v in 0..h {
            let y = v as f64 + oy;
            let (y0, fy) = (y.floor(), (y - y.floor()) as f32);
            for u in 0..w {
                let x = u as f64 + ox;
                let (x0, fx) = (x.floor(), (x - x.floor()) as f32);
                let (xi, yi) = (x0 as i64, y0 as i64);
                let top = at(xi, yi) * (1.0 - fx) + at(xi + 1, yi) * fx;
                let bot = at(xi, yi + 1) * (1.0 - fx) + at(xi + 1, yi + 1) * fx;
                px.push(top * (1.0 - fy) + bot * fy);
            }
        }
        GreyImage::from_pixels(w, h, px).map_err(|e| e.to_string())
    }
}

impl ImageSource for ClosedLoopProbe<'_> {
    fn next_frame(&mut self, t_s: f64, flange_in_base: &Pose) -> Result<Option<GreyImage>, String> {
        if self.k >= self.frames {
            return Ok(None);
        }
        let k = self.k;
        self.k += 1;
        if let Some(f) = self.on_frame.as_mut() {
            f(k);
        }
        let p = flange_in_base.inverse();
        let mut s_base = self.structure_in_base_mm;
        if let Some((a, period)) = self.motion_in_base_mm {
            s_base += a * (std::f64::consts::TAU * t_s / period).sin();
        }
        let s = p.translation_mm + p.rotation * s_base;
        let c = self.geometry.probe_to_image_px(&s);
        let dropout = self.dropout[k];
        self.truth.push(TruthLog {
            frame: k,
            t_s,
            true_center_px: c,
            centring_error_mm: s.x.hypot(s.z - self.target_depth_mm),
            out_of_plane_mm: s.y.abs(),
            dropout,
        });
        if dropout {
            // Lost acoustic contact: a black frame.
            let (w, h) = (self.geometry.width_px, self.geometry.height_px);
            return GreyImage::filled(w, h, 0.0)
                .map(Some)
                .map_err(|e| e.to_string());
        }
        self.window(c).map(Some)
    }

    fn ended(&self) -> bool {
        self.k >= self.frames
    }
}

/// One run of `navi trial ur5-us`.
#[derive(Debug, Clone)]
pub struct TrialConfig {
    pub seed: u64,
    pub geometry: ProbeGeometry,
    pub radius_mm: f64,
    /// Tracker radius interval.
    pub radius_interval_mm: (f64, f64),
    pub frame_period_s: f64,
    pub frames: usize,
    /// Structure at start, probe frame: lateral (x) and axial (z) offsets
    /// from the goal (middle column at `target_depth_mm`).
    pub start_offset_mm: [f64; 2],
    pub target_depth_mm: f64,
    pub law: CentringLaw,
    pub servo: ServoConfig,
    /// Single dropout frames at this probability (seeded).
    pub dropout_probability: f64,
    /// Bursts of dropout frames: (first frame, length).
    pub dropout_bursts: Vec<(usize, usize)>,
    /// Protective stop injected on the emulator before this frame.
    pub protective_stop_at_frame: Option<usize>,
    /// Settled: the true centring error stays at or below this to the end.
    pub settle_mm: f64,
    /// Structure motion: (lateral, axial) amplitude in the start probe
    /// frame (mm) and period (s); `None`: static.
    pub structure_motion: Option<([f64; 2], f64)>,
}

impl Default for TrialConfig {
    fn default() -> Self {
        TrialConfig {
            seed: 1,
            geometry: ProbeGeometry {
                pixel_mm: 0.2,
                width_px: 256,
                height_px: 256,
                face_offset_mm: 0.0,
            },
            radius_mm: 4.0,
            radius_interval_mm: (3.5, 4.5),
            frame_period_s: 0.04,
            frames: 75,
            start_offset_mm: [8.0, -4.0],
            target_depth_mm: 25.0,
            law: CentringLaw::default(),
            servo: ServoConfig::default(),
            dropout_probability: 0.05,
            dropout_bursts: Vec::new(),
            protective_stop_at_frame: None,
            settle_mm: 0.5,
            structure_motion: None,
        }
    }
}

/// Error statistics over the frames.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ErrorStats {
    pub mean: f64,
    pub max: f64,
    #[serde(rename = "final")]
    pub last: f64,
}

/// One frame of the trial's series.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct TrialFrame {
    pub frame: usize,
    pub t_s: f64,
    pub centring_error_mm: f64,
    pub true_center_px: [f64; 2],
    pub tracked_center_px: Option<[f64; 2]>,
    pub detected: bool,
    pub dropout: bool,
    pub probe_velocity_mm_s: [f64; 3],
}

/// What `navi trial ur5-us` prints.
#[derive(Debug, Clone, serde::Serialize)]
pub struct TrialReport {
    pub frames: usize,
    pub centring_error_mm: ErrorStats,
    /// Statistics from the settling frame on (`None` when never settled).
    pub after_settling_mm: Option<ErrorStats>,
    /// Time of the first frame after which the error stays within `settle_mm`.
    pub settling_time_s: Option<f64>,
    pub settle_mm: f64,
    /// Why the loop ended, in words.
    pub stopped_by: String,
    /// `finished`, `deadman`, `safety`, `state_lost`, `program`, `time_limit`, `source`.
    pub stop_kind: String,
    /// Largest joint speed during the run (rad/s, from RTDE).
    pub peak_joint_speed_rad_s: f64,
    /// The emulator's largest |actual_qd| after the stop settled.
    pub emulator_final_joint_speed_rad_s: f64,
    /// Time from the stop decision until the emulator showed zero speed.
    pub emulator_stopped_within_s: Option<f64>,
    pub emulator_safety_mode: String,
    pub tracker_detections: usize,
    pub series: Vec<TrialFrame>,
}

fn stats(e: &[f64]) -> Option<ErrorStats> {
    let last = *e.last()?;
    Some(ErrorStats {
        mean: e.iter().sum::<f64>() / e.len() as f64,
        max: e.iter().fold(0.0, |m: f64, v| m.max(*v)),
        last,
    })
}

fn stop_kind(r: &StopReason) -> &'static str {
    match r {
        StopReason::Finished => "finished",
        StopReason::Safety(_) => "safety",
        StopReason::Deadman { .. } => "deadman",
        StopReason::StateLost(_) => "state_lost",
        StopReason::Program(_) => "program",
        StopReason::TimeLimit => "time_limit",
        _ => "other",
    }
}

/// The whole loop against the emulated controller (in-process, ephemeral
/// ports) and frames rendered from the probe's pose.
pub fn run_trial(cfg: &TrialConfig) -> Result<TrialReport, TrialError> {
    if !(cfg.frame_period_s > 0.0 && cfg.frame_period_s.is_finite()) || cfg.frames == 0 {
        return Err(TrialError::Config(
            "frame period must be > 0 and frames > 0".into(),
        ));
    }
    let sim = navi_ur5::sim::Sim::start(navi_ur5::sim::SimConfig {
        rtde_port: 0,
        script_port: 0,
        ..Default::default()
    })
    .map_err(TrialError::Emulator)?;
    let mut client = navi_ur5::client::Ur5Client::connect(
        sim.rtde_addr(),
        sim.script_addr(),
        Duration::from_secs(3),
    )
    .map_err(TrialError::Connect)?;
    let state = client.state().map_err(TrialError::Connect)?;
    let start_pose = flange_in_base(&state.actual_q_rad);

    let mut rng = Rng::new(cfg.seed ^ 0xD80F);
    let mut dropout: Vec<bool> = (0..cfg.frames)
        .map(|k| k >= 3 && rng.uniform() < cfg.dropout_probability)
        .collect();
    for &(first, len) in &cfg.dropout_bursts {
        for d in dropout.iter_mut().skip(first).take(len) {
            *d = true;
        }
    }
    let s0 = Vector3::new(
        cfg.start_offset_mm[0],
        0.0,
        cfg.target_depth_mm + cfg.start_offset_mm[1],
    );
    let mut probe = ClosedLoopProbe::new(
        cfg.geometry,
        cfg.radius_mm,
        cfg.seed,
        &start_pose,
        s0,
        cfg.target_depth_mm,
        dropout,
    )?;
    if let Some((a, period_s)) = cfg.structure_motion {
        probe = probe.with_motion(&start_pose, Vector3::new(a[0], 0.0, a[1]), period_s);
    }
    let pstop = cfg.protective_stop_at_frame;
    let sim_ref = &sim;
    probe.on_frame = Some(Box::new(move |k| {
        if Some(k) == pstop {
            sim_ref.protective_stop();
        }
    }));
    let tracker = TrackerParams::from_mm(
        cfg.radius_interval_mm.0,
        cfg.radius_interval_mm.1,
        cfg.geometry.pixel_mm,
    )
    .and_then(Tracker::new)
    .map_err(|e| TrialError::Tracker(e.to_string()))?;
    let law = CentringLaw {
        target_depth_mm: Some(cfg.target_depth_mm),
        ..cfg.law
    };
    let mut source = UsServoSource::new(probe, tracker, cfg.geometry, law, cfg.frame_period_s);
    let max = Duration::from_secs_f64(cfg.frames as f64 * cfg.frame_period_s + 2.0);
    let report = servo::run(
        &mut client.rtde,
        &mut client.script,
        &mut source,
        cfg.servo,
        max,
    );
    let stopped_at = Instant::now();

    // The emulator's own view: wait (bounded) until every joint is still.
    let mut stopped_within = None;
    let mut snap = sim.snapshot();
    while stopped_at.elapsed() < Duration::from_secs(2) {
        snap = sim.snapshot();
        if snap.actual_qd.iter().all(|v| v.abs() < 1e-9) {
            stopped_within = Some(stopped_at.elapsed().as_secs_f64());
            break;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    let final_speed = snap.actual_qd.iter().fold(0.0, |m: f64, v| m.max(v.abs()));

    let (stopped_by, kind) = match (&source.error, &report.reason) {
        (Some(e), _) => (format!("image source: {e}"), "source".to_string()),
        (None, StopReason::Finished) => (
            format!("sequence finished ({} frames)", source.log.len()),
            "finished".to_string(),
        ),
        (None, r) => (r.to_string(), stop_kind(r).to_string()),
    };
    let truth = &source.source.truth;
    let series: Vec<TrialFrame> = truth
        .iter()
        .zip(source.log.iter())
        .map(|(t, l)| TrialFrame {
            frame: t.frame,
            t_s: t.t_s,
            centring_error_mm: t.centring_error_mm,
            true_center_px: t.true_center_px,
            tracked_center_px: l.filtered_center_px,
            detected: l.detected,
            dropout: t.dropout,
            probe_velocity_mm_s: l.probe_velocity_mm_s,
        })
        .collect();
    let errs: Vec<f64> = series.iter().map(|f| f.centring_error_mm).collect();
    let settle_index = match errs.iter().rposition(|e| *e > cfg.settle_mm) {
        None if !errs.is_empty() => Some(0),
        Some(i) if i + 1 < errs.len() => Some(i + 1),
        _ => None,
    };
    let centring = stats(&errs).unwrap_or(ErrorStats {
        mean: f64::NAN,
        max: f64::NAN,
        last: f64::NAN,
    });
    Ok(TrialReport {
        frames: series.len(),
        centring_error_mm: centring,
        after_settling_mm: settle_index.and_then(|i| stats(&errs[i..])),
        settling_time_s: settle_index.map(|i| series[i].t_s),
        settle_mm: cfg.settle_mm,
        stopped_by,
        stop_kind: kind,
        peak_joint_speed_rad_s: source.peak_joint_speed_rad_s,
        emulator_final_joint_speed_rad_s: final_speed,
        emulator_stopped_within_s: stopped_within,
        emulator_safety_mode: snap.safety_mode.words(),
        tracker_detections: series.iter().filter(|f| f.detected).count(),
        series,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn geometry_round_trips_and_axes_are_as_documented() {
        let g = ProbeGeometry {
            pixel_mm: 0.2,
            width_px: 256,
            height_px: 256,
            face_offset_mm: 1.5,
        };
        let p = g.image_to_probe_mm([127.5 + 10.0, 50.0]);
        assert!((p - Vector3::new(2.0, 0.0, 11.5)).norm() < 1e-12, "{p}");
        let back = g.probe_to_image_px(&p);
        assert!((back[0] - 137.5).abs() < 1e-12 && (back[1] - 50.0).abs() < 1e-12);
    }

    #[test]
    fn law_moves_towards_the_structure_and_caps_speed() {
        let law = CentringLaw::default();
        let (tw, v) = law.twist(&Pose::IDENTITY, &Vector3::new(2.0, 0.0, 23.0), 25.0);
        assert!((v - Vector3::new(4.0, 0.0, -4.0)).norm() < 1e-12);
        assert_eq!(tw.angular_rad_s, [0.0; 3]);
        let (_, v) = law.twist(&Pose::IDENTITY, &Vector3::new(100.0, 0.0, 25.0), 25.0);
        assert!((v.norm() - law.max_speed_mm_s).abs() < 1e-9);
    }
}
