//! `navi sim` (the emulated arm on a pseudo-terminal) and `navi demo` (the
//! end-to-end job: handshake, active mode, a synchronised move, read-back
//! with the tool pose, lock), on a real master or on the emulator.

use std::io::{IsTerminal, Read, Write};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc};
use std::time::{Duration, Instant};

use anyhow::Context as _;
use navi_hil::arm::{ArmConfig, Clock, EmulatedArm};
use navi_protocol::i2c::JointMode;
use navi_protocol::link::MasterToHost;
use serde::Serialize;

use super::arm::{
    connect, joint_targets_counts, joint_views, move_duration_ms, next_move_id, parse_list,
    NumberList, MODE_TIMEOUT, MOVE_DONE_SLACK,
};
use super::Context;
use crate::arm::event_text;
use crate::kinematics::{JointVector, NaviModel, JOINTS};
use crate::link::{counts_to_rad, ArmClient, ClientError, Transport};

/// Fault specs accepted by `navi sim --fault` (joints numbered from 1, as
/// everywhere on the command line). Kept in step with
/// [`navi_hil::arm::FAULT_SPEC_HELP`] by a test.
pub const SIM_FAULT_HELP: &str = "\
Faults (--fault SPEC, repeatable; J = joint 1..N, TIME = emulated time like
2.5, 2.5s or 2500ms (default 0), RATE = probability in [0, 1]):
  bus-bit-error=RATE   (alias bus-ber)     flip each bus bit with probability RATE
  bus-nak=RATE         (alias nak-rate)    NAK each bus byte with probability RATE
  silent=J[@TIME]      (alias silent-joint) joint stops answering on the bus
  stall=J[@TIME]       (alias stall-joint) joint's motor jams (every step missed)
  overload=J:NM[@TIME]                     extra load torque, N*m (missed steps)
  weak-brake=J[:MA]    (alias brake-weak)  brake current plateaus at MA (default 300):
                                           never reaches its threshold
  weak-clutch=J[:MA]   (alias clutch-weak) the same for the clutch
  encoder-error=J[@TIME]                   encoder reports its error flag
  encoder-glitch=J[:RATE]                  random encoder readings (default RATE 0.01 per read)
  reversed-motor=J                         motor wired reversed: turns against DIR, the encoder
                                           moves the wrong way (the joint faults WrongDirection)
  estop-button=TIME                        the master board's E-stop button is pressed at TIME
                                           and stays pressed
  link-garbage=RATE                        random byte before a link byte (both ways)
  link-drop=RATE                           drop each link byte (both ways)
  link-disappear=TIME  (alias link-vanish-s) the pty closes at TIME

Examples: navi sim --fault bus-ber=1e-4 --fault stall-joint=2@1.5s
          navi sim --fault brake-weak=4 --fault link-drop=0.001";

/// Faults whose value starts with a joint number.
const JOINT_FAULTS: &[&str] = &[
    "silent",
    "stall",
    "overload",
    "weak-brake",
    "weak-clutch",
    "encoder-error",
    "encoder-glitch",
    "reversed-motor",
];

/// Glitch probability per encoder read when `encoder-glitch=J` names none:
/// frequent enough to be seen every few ms, rare enough that the joint's
/// three-in-a-row rule tolerates them.
const DEFAULT_GLITCH_RATE: &str = "0.01";

/// Translates one `navi sim` fault spec (aliases, joints from 1) into the
/// emulator's syntax (joints from 0).
pub fn hil_fault_spec(spec: &str, joints: usize) -> Result<String, String> {
    let (name, value) = spec.split_once('=').unwrap_or((spec, ""));
    let name = match name.trim() {
        "bus-ber" => "bus-bit-error",
        "nak-rate" => "bus-nak",
        "silent-joint" => "silent",
        "stall-joint" => "stall",
        "brake-weak" => "weak-brake",
        "clutch-weak" => "weak-clutch",
        "link-vanish-s" => "link-disappear",
        other => other,
    };
    if !JOINT_FAULTS.contains(&name) {
        return Ok(format!("{name}={value}"));
    }
    let split = value.find([':', '@']).unwrap_or(value.len());
    let (joint_txt, rest) = value.split_at(split);
    let joint: usize = joint_txt.trim().parse().map_err(|_| {
        format!("fault `{spec}`: `{joint_txt}` is not a joint number (1..={joints})")
    })?;
    if joint == 0 || joint > joints {
        return Err(format!(
            "fault `{spec}`: joint {joint} does not exist; joints are numbered 1..={joints}"
        ));
    }
    let rest = if name == "encoder-glitch" && !rest.starts_with(':') {
        format!(":{DEFAULT_GLITCH_RATE}{rest}")
    } else {
        rest.to_string()
    };
    Ok(format!("{name}={}{rest}", joint - 1))
}

/// Arguments of `navi sim`.
#[derive(Debug, clap::Args)]
#[command(after_help = SIM_FAULT_HELP)]
pub struct SimArgs {
    /// Seed of every random stream (noise, faults): same seed, same run.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Number of joints.
    #[arg(long, default_value_t = 6, value_parser = clap::value_parser!(u8).range(1..=6))]
    pub joints: u8,
    /// Run as fast as the CPU allows instead of in real time. Clients whose
    /// timeouts are in wall time (the `navi` commands) then see the master's
    /// 200 ms heartbeat watchdog expire quickly: use it for throughput tests.
    #[arg(long)]
    pub fast: bool,
    /// Inject a fault (repeatable); see below.
    #[arg(long = "fault", value_name = "SPEC")]
    pub faults: Vec<String>,
}

/// `navi sim [OPTIONS]` (serve an emulated arm) or `navi sim ACTION`
/// (script the emulated arm of a running `navi serve --emulated`).
#[derive(Debug, clap::Args)]
#[command(after_help = SIM_FAULT_HELP, args_conflicts_with_subcommands = true)]
pub struct SimCommand {
    #[command(flatten)]
    pub args: SimArgs,
    #[command(subcommand)]
    pub action: Option<SimAction>,
}

/// Runs `navi sim`: an action, or the emulated arm on a pty.
pub fn run_sim_command(cmd: &SimCommand, ctx: &Context) -> anyhow::Result<()> {
    match &cmd.action {
        Some(SimAction::Hand(h)) => run_hand(h, ctx),
        None => run_sim(&cmd.args, ctx),
    }
}

/// `navi sim` actions on a running emulated arm.
#[derive(Debug, clap::Subcommand)]
pub enum SimAction {
    /// A simulated hand guides the free joints of the passive emulated arm
    /// (run `navi mode passive` first) to --q-rad, then lets go.
    Hand(HandArgs),
}

/// Arguments of `navi sim hand`.
#[derive(Debug, clap::Args)]
pub struct HandArgs {
    /// Joint targets, rad, one per joint (q1,...,q6; may start with '-').
    #[arg(long, allow_hyphen_values = true, value_parser = parse_list)]
    pub q_rad: NumberList,
    /// Speed of the hand, deg/s (default 17.2 deg/s = 0.3 rad/s; the
    /// emulated joint caps a hand at 57.3 deg/s).
    #[arg(long)]
    pub speed_deg_s: Option<f64>,
    /// Tremor amplitude per joint, deg (default 0: a steady hand).
    #[arg(long, default_value_t = 0.0)]
    pub tremor_deg: f64,
    /// Tremor frequency, Hz.
    #[arg(long, default_value_t = 9.0)]
    pub tremor_hz: f64,
    /// Seed of the tremor's phases.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// `navi sim hand`: one `hand` request to the running server.
pub fn run_hand(args: &HandArgs, ctx: &Context) -> anyhow::Result<()> {
    let socket = match super::arm::route(ctx).resolve() {
        Ok(crate::arm::route::Target::Server(p)) => p,
        _ => anyhow::bail!(
            "navi sim hand scripts the emulated arm of a running server: start `navi serve --emulated` first"
        ),
    };
    let mut client = crate::server::client::ServerClient::connect(&socket, "navi sim hand")?;
    if let Some(q) = args.q_rad.0.iter().find(|q| !q.is_finite()) {
        anyhow::bail!("--q-rad: {q} is not a finite number");
    }
    let result = client.call(serde_json::json!({
        "cmd": "hand",
        "q_rad": args.q_rad.0,
        "speed_rad_s": args.speed_deg_s.map(f64::to_radians),
        "tremor_rad": args.tremor_deg.to_radians(),
        "tremor_hz": args.tremor_hz,
        "seed": args.seed,
    }))?;
    if ctx.json {
        println!("{result}");
    } else {
        for j in result["joints"].as_array().into_iter().flatten() {
            println!(
                "q{}: {} (shaft {:+.5} rad)",
                j["joint"],
                j["outcome"].as_str().unwrap_or("?"),
                j["shaft_rad"].as_f64().unwrap_or(f64::NAN)
            );
        }
    }
    Ok(())
}

/// The emulator configuration for `navi sim` arguments.
pub fn sim_config(args: &SimArgs) -> anyhow::Result<ArmConfig> {
    let mut config = ArmConfig {
        joints: usize::from(args.joints),
        seed: args.seed,
        clock: if args.fast {
            Clock::AsFastAsPossible
        } else {
            Clock::RealTime
        },
        ..ArmConfig::default()
    };
    for spec in &args.faults {
        let hil = hil_fault_spec(spec, config.joints).map_err(anyhow::Error::msg)?;
        config
            .apply_fault_spec(&hil)
            .with_context(|| format!("--fault {spec}"))?;
    }
    Ok(config)
}

pub use crate::arm::emulated::settle_discovery;

/// Why `navi sim` stopped serving.
#[derive(Debug)]
enum StopReason {
    Signal(nix::sys::signal::Signal),
    StdinClosed,
    ArmEnded,
}

impl std::fmt::Display for StopReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Signal(s) => write!(f, "{s}"),
            Self::StdinClosed => write!(f, "end of stdin"),
            Self::ArmEnded => write!(f, "emulator loop ended"),
        }
    }
}

/// Whether stdin is something whose end means "stop" (a pipe from a parent
/// process, a socket, a terminal's Ctrl-D); `/dev/null` (a shell's
/// background job) or a file is not watched.
fn stdin_is_watchable() -> bool {
    use std::os::fd::AsFd;
    use std::os::unix::fs::FileTypeExt;
    let stdin = std::io::stdin();
    if stdin.is_terminal() {
        return true;
    }
    let Ok(fd) = stdin.as_fd().try_clone_to_owned() else {
        return false;
    };
    match std::fs::File::from(fd).metadata() {
        Ok(m) => m.file_type().is_fifo() || m.file_type().is_socket(),
        Err(_) => false,
    }
}

pub fn run_sim(args: &SimArgs, _ctx: &Context) -> anyhow::Result<()> {
    let config = sim_config(args)?;
    // Block the stop signals before any thread starts (threads inherit the
    // mask), so only the waiter thread below receives them.
    let signals = super::block_stop_signals()?;
    let mut arm = EmulatedArm::new(config).context("building the emulated arm")?;
    settle_discovery(&mut arm)?;
    let pty = arm.serve_pty().context("serving the pty")?;
    {
        let mut out = std::io::stdout().lock();
        writeln!(out, "port {}", pty.path.display())?;
        out.flush()?;
    }
    eprintln!(
        "navi sim: {} joints, seed {}, {} clock{}; stop with Ctrl-C, SIGTERM or end of stdin",
        args.joints,
        args.seed,
        if args.fast {
            "as-fast-as-possible"
        } else {
            "real-time"
        },
        if args.faults.is_empty() {
            String::new()
        } else {
            format!(", faults: {}", args.faults.join(" "))
        }
    );

    let (tx, rx) = mpsc::channel::<StopReason>();
    {
        let tx = tx.clone();
        std::thread::Builder::new()
            .name("navi-sim-signals".into())
            .spawn(move || {
                if let Ok(sig) = signals.wait() {
                    let _ = tx.send(StopReason::Signal(sig));
                }
            })?;
    }
    if stdin_is_watchable() {
        let tx = tx.clone();
        std::thread::Builder::new()
            .name("navi-sim-stdin".into())
            .spawn(move || {
                let mut sink = [0u8; 256];
                let mut stdin = std::io::stdin();
                while matches!(stdin.read(&mut sink), Ok(n) if n > 0) {}
                let _ = tx.send(StopReason::StdinClosed);
            })?;
    }
    let stop = Arc::new(AtomicBool::new(false));
    let arm_thread = {
        let stop = stop.clone();
        std::thread::Builder::new()
            .name("navi-sim-arm".into())
            .spawn(move || {
                let r = arm.run_until(&stop);
                let _ = tx.send(StopReason::ArmEnded);
                (arm, r)
            })?
    };
    let reason = rx.recv().unwrap_or(StopReason::ArmEnded);
    stop.store(true, Ordering::Relaxed);
    let (arm, result) = arm_thread
        .join()
        .map_err(|_| anyhow::anyhow!("the emulator thread panicked"))?;
    eprintln!(
        "navi sim: stopped ({reason}) after {:.3} s emulated; bus {:?}; link {:?}",
        arm.now_ns() as f64 / 1e9,
        arm.bus().stats(),
        arm.pty().map(|p| p.stats()),
    );
    // The arm's final state, so whoever ran it sees where the host left it.
    for line in crate::arm::emulated::joint_summary(&arm) {
        eprintln!("navi sim: {line}");
    }
    result.context("emulator loop")?;
    Ok(())
}

/// Arguments of `navi serve`.
#[derive(Debug, clap::Args)]
#[command(after_help = SIM_FAULT_HELP)]
pub struct ServeArgs {
    /// Socket path (default: $XDG_RUNTIME_DIR/navi.sock, else /tmp/navi-$UID.sock).
    #[arg(long)]
    pub socket: Option<PathBuf>,
    /// Serve an emulated arm even when a chain master is attached (the
    /// default when --port is not given and none is found).
    #[arg(long)]
    pub emulated: bool,
    /// Seed of the emulated arm.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Joints of the emulated arm.
    #[arg(long, default_value_t = 6, value_parser = clap::value_parser!(u8).range(1..=6))]
    pub joints: u8,
    /// Fault of the emulated arm (repeatable), as for `navi sim`.
    #[arg(long = "fault", value_name = "SPEC")]
    pub faults: Vec<String>,
}

pub fn run_serve(args: &ServeArgs, ctx: &Context) -> anyhow::Result<()> {
    use crate::server::{serve, ArmSource, ServeOptions};
    let arm_config = crate::arm_config::ArmConfig::load_or_default(ctx.arm_config.as_deref())?;
    let port = if args.emulated {
        None
    } else {
        ctx.port.clone().or_else(crate::link::find_master)
    };
    let source = match port {
        Some(p) => ArmSource::Port(p),
        None => {
            let config = sim_config(&SimArgs {
                seed: args.seed,
                joints: args.joints,
                fast: false,
                faults: args.faults.clone(),
            })?;
            ArmSource::Emulated(Box::new(config))
        }
    };
    let stop = super::stop_on_signals("navi-serve-signals")?;
    serve(ServeOptions {
        socket: args.socket.clone(),
        source,
        arm_config,
        stop,
    })?;
    Ok(())
}

/// Arguments of `navi demo`.
#[derive(Debug, clap::Args)]
pub struct DemoArgs {
    /// Target joint angles, rad (one per joint).
    #[arg(long, allow_hyphen_values = true, value_parser = parse_list,
          default_value = "0.2,-0.3,0.4,0.1,-0.2,0.3")]
    pub q_rad: NumberList,
    /// Move duration, s.
    #[arg(long, default_value_t = 2.0)]
    pub time_s: f64,
    /// Largest accepted arrival error per joint, encoder counts (1 count = 0.096 mrad).
    #[arg(long, default_value_t = 10)]
    pub tolerance_counts: u16,
    /// Seed of the emulated arm (when no arm is attached).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Use the emulator even when a real master is attached.
    #[arg(long)]
    pub emulated: bool,
}

/// Per-joint result of the demo move.
#[derive(Debug, Clone, Serialize)]
pub struct JointArrival {
    pub joint: u8,
    pub target_rad: f64,
    pub measured_rad: f64,
    pub error_counts: i32,
}

/// What `navi demo --json` prints at the end.
#[derive(Debug, Serialize)]
pub struct DemoSummary {
    pub port: String,
    pub emulated: bool,
    pub move_id: u8,
    pub move_wall_s: f64,
    pub joints: Vec<JointArrival>,
    /// Tool position from the measured angles (nominal model), mm.
    pub tool_position_mm: Option<[f64; 3]>,
    /// Distance between the tool positions of the target and measured angles, mm.
    pub tool_position_error_mm: Option<f64>,
    pub total_wall_s: f64,
}

/// Progress lines go to stdout, or to stderr when stdout carries `--json`.
struct Progress {
    json: bool,
    t0: Instant,
}

impl Progress {
    fn say(&self, line: &str) {
        let t = self.t0.elapsed().as_secs_f64();
        if self.json {
            eprintln!("[{t:6.2} s] {line}");
        } else {
            println!("[{t:6.2} s] {line}");
        }
    }
}

pub fn run_demo(args: &DemoArgs, ctx: &Context) -> anyhow::Result<()> {
    let progress = Progress {
        json: ctx.json,
        t0: Instant::now(),
    };
    // The number first, before any arm is opened or started.
    move_duration_ms(args.time_s)?;
    // A real master: --port, else a detected one, unless --emulated.
    let attached = if args.emulated {
        None
    } else {
        ctx.port.clone().or_else(|| {
            let p = crate::link::find_master()?;
            progress.say(&format!("arm: chain master found on {}", p.display()));
            Some(p)
        })
    };
    // Kept alive for the whole job; dropping it stops the emulator thread.
    let mut emulator = None;
    let path: PathBuf = match attached {
        Some(p) => p,
        None => {
            let mut arm = EmulatedArm::new(ArmConfig {
                joints: args.q_rad.0.len().clamp(1, navi_protocol::MAX_JOINTS),
                seed: args.seed,
                clock: Clock::RealTime,
                ..ArmConfig::default()
            })
            .context("building the emulated arm")?;
            settle_discovery(&mut arm)?;
            let running = arm.spawn().context("starting the emulated arm")?;
            let p = running.pty.path.clone();
            progress.say(&format!(
                "arm: none attached; emulated arm (seed {}) on {}",
                args.seed,
                p.display()
            ));
            emulator = Some(running);
            p
        }
    };
    let emulated = emulator.is_some();
    // The library session: the arm configuration written to the joints,
    // then the move checked against every joint's limits before anything
    // moves (a refusal changes nothing).
    let result = (|| {
        let config = crate::arm_config::ArmConfig::load_or_default(ctx.arm_config.as_deref())?;
        let mut session =
            crate::arm::Arm::start(connect(&path)?, &config, crate::arm::ConfigWrite::Write)?;
        for n in session.notes.drain(..) {
            progress.say(&format!("note: {n}"));
        }
        let plan = session.plan(&args.q_rad.0, Some(args.time_s))?;
        demo_job(
            session.client,
            args,
            plan.duration_ms,
            &progress,
            &path,
            emulated,
        )
    })();
    if let Some(running) = emulator {
        if let Some((_arm, loop_result)) = running.stop() {
            loop_result.context("emulator loop")?;
        }
    }
    let summary = result?;
    if ctx.json {
        println!("{}", serde_json::to_string(&summary)?);
    }
    Ok(())
}

/// The job itself, on any connected arm.
fn demo_job<T: Transport>(
    mut arm: ArmClient<T>,
    args: &DemoArgs,
    duration_ms: u16,
    progress: &Progress,
    path: &std::path::Path,
    emulated: bool,
) -> anyhow::Result<DemoSummary> {
    let info = arm.info();
    progress.say(&format!(
        "handshake: protocol v{}, master build {:#010x}, {} joints, I2C {} Hz",
        info.protocol_version, info.firmware_build_id, info.joint_count, info.bus_clock_hz
    ));
    let targets = joint_targets_counts(&args.q_rad.0, usize::from(info.joint_count))?;
    let reports = arm.status()?;
    for v in joint_views(&reports) {
        progress.say(&format!(
            "status: q{} {} rad, {}, brake {}, clutch {}, fault {}",
            v.joint,
            v.angle_rad.map_or("-".into(), |a| format!("{a:+.4}")),
            v.mode.as_deref().unwrap_or("not answering"),
            v.brake.as_deref().unwrap_or("-"),
            v.clutch.as_deref().unwrap_or("-"),
            v.fault.as_deref().unwrap_or("-"),
        ));
    }
    for e in arm.take_events() {
        if let Some(text) = event_text(&e, |us| arm.master_time_to_wall(us)) {
            progress.say(&format!("note: {text}"));
        }
    }

    progress.say("active mode: releasing brakes, locking clutches");
    let t = Instant::now();
    if let Err(e) = arm.set_mode_and_wait(JointMode::Active, MODE_TIMEOUT) {
        progress.say(&format!(
            "active mode failed ({e}); emergency stop, locking brakes"
        ));
        let _ = arm.estop_and_wait(MODE_TIMEOUT);
        return Err(e.into());
    }
    progress.say(&format!(
        "active mode: every joint active after {:.2} s",
        t.elapsed().as_secs_f64()
    ));

    let move_id = next_move_id(&arm.status()?);
    progress.say(&format!(
        "move {move_id}: every joint to {} in {:.2} s",
        fmt_q(&args.q_rad.0),
        args.time_s
    ));
    let t_move = Instant::now();
    let moved = run_move_with_progress(&mut arm, move_id, duration_ms, &targets, progress);
    let move_wall_s = t_move.elapsed().as_secs_f64();
    if let Err(e) = moved {
        progress.say(&format!(
            "move failed ({e}); emergency stop, locking brakes"
        ));
        let _ = arm.estop_and_wait(MODE_TIMEOUT);
        return Err(e.into());
    }
    progress.say(&format!("move {move_id}: done after {move_wall_s:.2} s"));

    let reports = arm.status()?;
    let mut arrivals = Vec::new();
    let mut measured = Vec::new();
    for (i, (&target, &q)) in targets.iter().zip(&args.q_rad.0).enumerate() {
        let counts = reports
            .iter()
            .find(|r| usize::from(r.joint) == i)
            .and_then(|r| r.latched)
            .map(|l| l.angle_counts)
            .ok_or_else(|| anyhow::anyhow!("joint {} did not report its angle", i + 1))?;
        let error_counts = i32::from(counts as i16) - i32::from(target as i16);
        let measured_rad = counts_to_rad(counts);
        measured.push(measured_rad);
        progress.say(&format!(
            "arrival: q{} target {q:+.5} rad, measured {measured_rad:+.5} rad, error {error_counts:+} counts ({:+.3} mrad)",
            i + 1,
            f64::from(error_counts) * std::f64::consts::TAU / crate::link::COUNTS_PER_REV * 1e3
        ));
        arrivals.push(JointArrival {
            joint: i as u8 + 1,
            target_rad: q,
            measured_rad,
            error_counts,
        });
    }
    let (tool_position_mm, tool_position_error_mm) = tool_pose(&measured, &args.q_rad.0, progress);

    progress.say("lock: closing brakes");
    arm.set_mode_and_wait(JointMode::Locked, MODE_TIMEOUT)?;
    progress.say("lock: every joint locked");
    if let Some(bad) = arrivals
        .iter()
        .find(|a| a.error_counts.unsigned_abs() > u32::from(args.tolerance_counts))
    {
        anyhow::bail!(
            "joint {} arrived {} counts off target (tolerance {}): check its load and stepper current",
            bad.joint,
            bad.error_counts,
            args.tolerance_counts
        );
    }
    let stats = arm.stats();
    progress.say(&format!(
        "done: {} frames, {} telemetry samples, {} bad frames, {} retransmissions",
        stats.frames, stats.samples, stats.bad_frames, stats.retransmits
    ));
    Ok(DemoSummary {
        port: path.display().to_string(),
        emulated,
        move_id,
        move_wall_s,
        joints: arrivals,
        tool_position_mm,
        tool_position_error_mm,
        total_wall_s: progress.t0.elapsed().as_secs_f64(),
    })
}

fn fmt_q(q: &[f64]) -> String {
    let parts: Vec<String> = q.iter().map(|v| format!("{v:+.3}")).collect();
    format!("({}) rad", parts.join(", "))
}

/// Starts the move and waits for `MoveDone`, printing the telemetry angles
/// every half second.
fn run_move_with_progress<T: Transport>(
    arm: &mut ArmClient<T>,
    move_id: u8,
    duration_ms: u16,
    targets: &[u16],
    progress: &Progress,
) -> Result<(), ClientError> {
    arm.start_move(move_id, duration_ms, targets)?;
    let start = arm.now();
    let timeout = Duration::from_millis(u64::from(duration_ms)) + MOVE_DONE_SLACK;
    let mut next_print = start + Duration::from_millis(500);
    loop {
        arm.check_events()?;
        let done = arm
            .take_events()
            .iter()
            .any(|m| matches!(m, MasterToHost::MoveDone { move_id: id } if *id == move_id));
        if done {
            return Ok(());
        }
        let now = arm.now();
        if now >= start + timeout {
            return Err(ClientError::Timeout {
                request: "MoveDone",
                attempts: 1,
            });
        }
        if now >= next_print {
            next_print += Duration::from_millis(500);
            if let Some(s) = arm.latest_sample() {
                let n = usize::from(s.joint_count).min(s.angles_counts.len());
                let q: Vec<f64> = s
                    .angles_counts
                    .iter()
                    .take(n)
                    .map(|&c| counts_to_rad(c))
                    .collect();
                progress.say(&format!(
                    "move {move_id}: t = {:.2} s, q = {}",
                    (now - start).as_secs_f64(),
                    fmt_q(&q)
                ));
            }
        }
        arm.keep_alive()?;
        arm.pump(Duration::from_millis(10))?;
    }
}

/// Tool pose from the measured angles (nominal model) and its distance from
/// the target's; `None` when the arm is not the 6-joint Navi-Robot.
fn tool_pose(
    measured: &[f64],
    target: &[f64],
    progress: &Progress,
) -> (Option<[f64; 3]>, Option<f64>) {
    let (Ok(m), Ok(t)) = (
        <[f64; JOINTS]>::try_from(measured),
        <[f64; JOINTS]>::try_from(target),
    ) else {
        progress.say("tool pose: skipped (not a 6-joint arm)");
        return (None, None);
    };
    let model = NaviModel::nominal();
    match (
        model.tool_in_base(&JointVector(m)),
        model.tool_in_base(&JointVector(t)),
    ) {
        (Ok(tool_in_base), Ok(target_in_base)) => {
            let p = tool_in_base.translation_mm;
            let axis = tool_in_base.rotation.column(2);
            let err = (p - target_in_base.translation_mm).norm();
            progress.say(&format!(
                "tool pose (nominal model): position ({:.2}, {:.2}, {:.2}) mm, needle axis ({:.4}, {:.4}, {:.4}), {err:.3} mm from the target pose",
                p.x, p.y, p.z, axis.x, axis.y, axis.z
            ));
            (Some([p.x, p.y, p.z]), Some(err))
        }
        (Err(e), _) | (_, Err(e)) => {
            progress.say(&format!("tool pose: not computable ({e})"));
            (None, None)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fault_aliases_and_joint_numbers_translate_to_the_emulator() {
        let t = |s| hil_fault_spec(s, 6);
        assert_eq!(t("bus-ber=1e-4").as_deref(), Ok("bus-bit-error=1e-4"));
        assert_eq!(t("nak-rate=0.01").as_deref(), Ok("bus-nak=0.01"));
        assert_eq!(t("silent-joint=3").as_deref(), Ok("silent=2"));
        assert_eq!(t("stall-joint=2@1.5s").as_deref(), Ok("stall=1@1.5s"));
        assert_eq!(t("brake-weak=4").as_deref(), Ok("weak-brake=3"));
        assert_eq!(t("overload=6:17@1").as_deref(), Ok("overload=5:17@1"));
        assert_eq!(
            t("encoder-glitch=1").as_deref(),
            Ok("encoder-glitch=0:0.01")
        );
        assert_eq!(
            t("encoder-glitch=1:0.5").as_deref(),
            Ok("encoder-glitch=0:0.5")
        );
        assert_eq!(t("link-vanish-s=5").as_deref(), Ok("link-disappear=5"));
        assert_eq!(t("link-drop=0.001").as_deref(), Ok("link-drop=0.001"));
        assert!(t("stall=0").unwrap_err().contains("numbered 1..=6"));
        assert!(t("stall=7").is_err());
        assert!(t("silent=x").is_err());
    }

    #[test]
    fn every_task_example_builds_an_arm_config() {
        for spec in [
            "bus-ber=1e-4",
            "nak-rate=0.01",
            "silent-joint=3",
            "stall-joint=2",
            "brake-weak=4",
            "encoder-glitch=1",
            "link-garbage=0.001",
            "link-drop=0.001",
            "link-vanish-s=5",
        ] {
            let args = SimArgs {
                seed: 1,
                joints: 6,
                fast: true,
                faults: vec![spec.into()],
            };
            let c = sim_config(&args).unwrap_or_else(|e| panic!("{spec}: {e:#}"));
            let plain = ArmConfig {
                seed: 1,
                clock: Clock::AsFastAsPossible,
                ..ArmConfig::default()
            };
            assert_ne!(c, plain, "{spec} applied");
        }
        let bad = SimArgs {
            seed: 1,
            joints: 6,
            fast: true,
            faults: vec!["gremlins=1".into()],
        };
        assert!(sim_config(&bad).is_err());
    }

    #[test]
    fn help_names_every_emulator_fault() {
        for line in navi_hil::arm::FAULT_SPEC_HELP.lines() {
            let name = line.split(['=', ' ']).next().unwrap_or("");
            assert!(
                SIM_FAULT_HELP.contains(&format!("{name}=")),
                "`navi sim --help` misses {name}"
            );
        }
    }
}
