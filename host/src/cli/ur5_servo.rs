//! `navi ur5 servo` (image-based servoing of a UR5 holding an ultrasound
//! probe, over RTDE + URScript) and `navi trial ur5-us` (the same loop
//! against the in-process emulated controller with frames rendered from the
//! probe's pose). A thin layer over `navi::workflow::us_servo`.

use super::Context;
use crate::workflow::us_servo::{
    run_trial, CentringLaw, DirImages, ProbeGeometry, TrialConfig, UsServoSource,
};
use anyhow::{bail, Context as _};
use navi_ur5::client::{resolve, Ur5Client};
use navi_ur5::servo::{self, ServoConfig, StopReason};
use navi_us::{GreyImage, Tracker, TrackerParams};
use serde_json::json;
use std::path::PathBuf;
use std::time::Duration;

/// `navi ur5 servo`.
#[derive(Debug, clap::Args)]
pub struct Ur5ServoArgs {
    /// Controller host (real UR or `navi ur5 sim`).
    #[arg(long, default_value = "127.0.0.1")]
    pub host: String,
    #[arg(long, default_value_t = navi_ur5::rtde::RTDE_PORT)]
    pub rtde_port: u16,
    #[arg(long, default_value_t = navi_ur5::primary::SCRIPT_PORT)]
    pub script_port: u16,
    /// Folder of PNG frames, taken in name order, one per frame period.
    #[arg(long)]
    pub images: PathBuf,
    /// Keep rescanning --images for new frames (live acquisition); the
    /// deadman stops the robot when they stop coming.
    #[arg(long)]
    pub follow: bool,
    /// Radius interval of the tracked circle, mm: R1,R2.
    #[arg(long, default_value = "3.5,4.5")]
    pub radius_mm: String,
    /// Pixel size, mm (square pixels).
    #[arg(long, default_value_t = 0.2)]
    pub pixel_mm: f64,
    /// Flange origin to transducer face along the probe's z, mm.
    #[arg(long, default_value_t = 0.0)]
    pub face_offset_mm: f64,
    #[arg(long, default_value_t = 40.0)]
    pub frame_period_ms: f64,
    /// Proportional gain, 1/s.
    #[arg(long, default_value_t = 2.0)]
    pub gain: f64,
    /// Probe speed cap, mm/s.
    #[arg(long, default_value_t = 20.0)]
    pub max_speed_mm_s: f64,
    /// Axial distance to keep, mm (default: the depth at the first detection).
    #[arg(long)]
    pub target_depth_mm: Option<f64>,
    /// Stop after this long, s.
    #[arg(long, default_value_t = 60.0)]
    pub max_duration_s: f64,
}

/// `navi trial ur5-us`.
#[derive(Debug, clap::Args)]
pub struct TrialUr5UsArgs {
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    #[arg(long, default_value_t = 75)]
    pub frames: usize,
    #[arg(long, default_value_t = 40.0)]
    pub frame_period_ms: f64,
    /// Structure's start offset from the goal in the probe frame, mm: LATERAL,AXIAL.
    #[arg(long, default_value = "8,-4")]
    pub start_offset_mm: String,
    #[arg(long, default_value_t = 25.0)]
    pub target_depth_mm: f64,
    #[arg(long, default_value_t = 2.0)]
    pub gain: f64,
    /// Probability of single dropout frames.
    #[arg(long, default_value_t = 0.05)]
    pub dropout: f64,
    /// A burst of dropout frames FIRST:LEN (repeatable).
    #[arg(long)]
    pub dropout_burst: Vec<String>,
    /// Inject a protective stop on the emulator before this frame.
    #[arg(long)]
    pub protective_stop_at_frame: Option<usize>,
    /// Settled: the centring error stays within this, mm.
    #[arg(long, default_value_t = 0.5)]
    pub settle_mm: f64,
    /// Breathing-like motion of the structure, amplitude in the start probe
    /// frame, mm: LATERAL,AXIAL (with --motion-period-s).
    #[arg(long)]
    pub motion_mm: Option<String>,
    #[arg(long, default_value_t = 6.0)]
    pub motion_period_s: f64,
}

fn parse_pair(s: &str, what: &str) -> anyhow::Result<(f64, f64)> {
    let mut it = s.split(',').map(|x| x.trim().parse::<f64>());
    match (it.next(), it.next(), it.next()) {
        (Some(Ok(a)), Some(Ok(b)), None) if a.is_finite() && b.is_finite() => Ok((a, b)),
        _ => bail!("{what}: expected two numbers A,B, got {s:?}"),
    }
}

fn period_s(ms: f64) -> anyhow::Result<f64> {
    if !(ms > 0.0 && ms.is_finite()) {
        bail!("--frame-period-ms must be > 0, got {ms}");
    }
    Ok(ms / 1000.0)
}

/// `navi ur5 servo`.
pub fn run_servo(a: &Ur5ServoArgs, ctx: &Context) -> anyhow::Result<()> {
    let (r1, r2) = parse_pair(&a.radius_mm, "--radius-mm")?;
    let tracker = Tracker::new(TrackerParams::from_mm(r1, r2, a.pixel_mm)?)?;
    let frame_period_s = period_s(a.frame_period_ms)?;
    if !(a.gain > 0.0 && a.max_speed_mm_s > 0.0 && a.max_duration_s > 0.0) {
        bail!("--gain, --max-speed-mm-s and --max-duration-s must be > 0");
    }
    let images = DirImages::open(&a.images, a.follow).map_err(anyhow::Error::msg)?;
    // The image size fixes the lateral origin: take it from the first frame.
    let first = std::fs::read_dir(&a.images)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x.eq_ignore_ascii_case("png")))
        .min()
        .with_context(|| format!("no .png frames in {}", a.images.display()))?;
    let img = GreyImage::read_png(&first).with_context(|| first.display().to_string())?;
    let geometry = ProbeGeometry {
        pixel_mm: a.pixel_mm,
        width_px: img.width(),
        height_px: img.height(),
        face_offset_mm: a.face_offset_mm,
    };
    let law = CentringLaw {
        gain_per_s: a.gain,
        max_speed_mm_s: a.max_speed_mm_s,
        target_depth_mm: a.target_depth_mm,
    };
    let rtde = resolve(&a.host, a.rtde_port)?;
    let script = resolve(&a.host, a.script_port)?;
    let mut c = Ur5Client::connect(rtde, script, Duration::from_secs(3))
        .with_context(|| format!("connecting to the UR controller at {}", a.host))?;
    let mut source = UsServoSource::new(images, tracker, geometry, law, frame_period_s);
    let report = servo::run(
        &mut c.rtde,
        &mut c.script,
        &mut source,
        ServoConfig::default(),
        Duration::from_secs_f64(a.max_duration_s),
    );
    let stopped_by = match (&source.error, &report.reason) {
        (Some(e), _) => format!("image source: {e}"),
        (None, StopReason::Finished) => format!("sequence finished ({} frames)", source.log.len()),
        (None, r) => r.to_string(),
    };
    let detections = source.log.iter().filter(|f| f.detected).count();
    if ctx.json {
        println!(
            "{}",
            json!({
                "frames": source.log.len(),
                "detections": detections,
                "target_depth_mm": source.target_depth_mm(),
                "cycles": report.cycles,
                "elapsed_s": report.elapsed.as_secs_f64(),
                "stopped_by": stopped_by,
                "series": source.log,
            })
        );
    } else {
        println!(
            "{} frames ({} with a detection), {} servo cycles in {:.2} s; stopped: {}",
            source.log.len(),
            detections,
            report.cycles,
            report.elapsed.as_secs_f64(),
            stopped_by
        );
    }
    if source.error.is_some() {
        bail!("{stopped_by}");
    }
    Ok(())
}

/// `navi trial ur5-us`.
pub fn run_trial_cmd(a: &TrialUr5UsArgs, ctx: &Context) -> anyhow::Result<()> {
    let (x, z) = parse_pair(&a.start_offset_mm, "--start-offset-mm")?;
    let ok = (0.0..=1.0).contains(&a.dropout) && a.gain > 0.0 && a.gain.is_finite();
    if !ok || a.frames == 0 {
        bail!("--dropout must be in 0..=1, --gain > 0, --frames > 0");
    }
    let mut bursts = Vec::new();
    for b in &a.dropout_burst {
        let parsed = b
            .split_once(':')
            .and_then(|(f, l)| Some((f.trim().parse().ok()?, l.trim().parse().ok()?)));
        match parsed {
            Some(p) => bursts.push(p),
            None => bail!("--dropout-burst: expected FIRST:LEN (frames), got {b:?}"),
        }
    }
    let structure_motion = match &a.motion_mm {
        Some(m) => {
            let (lat, ax) = parse_pair(m, "--motion-mm")?;
            if !(a.motion_period_s > 0.0 && a.motion_period_s.is_finite()) {
                bail!("--motion-period-s must be > 0");
            }
            Some(([lat, ax], a.motion_period_s))
        }
        None => None,
    };
    let d = TrialConfig::default();
    let cfg = TrialConfig {
        seed: a.seed,
        frames: a.frames,
        frame_period_s: period_s(a.frame_period_ms)?,
        start_offset_mm: [x, z],
        target_depth_mm: a.target_depth_mm,
        law: CentringLaw {
            gain_per_s: a.gain,
            ..d.law
        },
        dropout_probability: a.dropout,
        dropout_bursts: bursts,
        protective_stop_at_frame: a.protective_stop_at_frame,
        settle_mm: a.settle_mm,
        structure_motion,
        ..d
    };
    let r = run_trial(&cfg)?;
    if ctx.json {
        println!("{}", serde_json::to_string(&r)?);
    } else {
        let e = r.centring_error_mm;
        println!(
            "{} frames: centring error mean {:.2} mm, max {:.2} mm, final {:.2} mm; settling ({} mm) {}; stopped: {}",
            r.frames,
            e.mean,
            e.max,
            e.last,
            r.settle_mm,
            r.settling_time_s
                .map_or("never".to_string(), |t| format!("{t:.2} s")),
            r.stopped_by
        );
    }
    Ok(())
}
