//! Arm commands: `navi status`, `navi move`, `navi mode`, `navi estop`.

use std::time::Duration;

use anyhow::Context as _;
use navi_protocol::i2c::{BrakeState, JointMode, JointState};
use navi_protocol::link::{JointReport, MasterToHost};
use serde::Serialize;

use super::Context;
use crate::link::{counts_to_rad, rad_to_counts, ArmClient, ClientOptions, SerialTransport};

/// A comma-separated list of numbers on the command line (`-0.2,0.1,...`).
#[derive(Debug, Clone, PartialEq)]
pub struct NumberList(pub Vec<f64>);

/// Parses a [`NumberList`].
pub fn parse_list(s: &str) -> Result<NumberList, String> {
    s.split(',')
        .map(|v| v.trim().parse::<f64>().map_err(|e| format!("'{v}': {e}")))
        .collect::<Result<Vec<_>, _>>()
        .map(NumberList)
}

/// Arguments of `navi move`.
#[derive(Debug, clap::Args)]
pub struct MoveArgs {
    /// Target joint angles, rad, one per joint: q1,q2,...,q6 (may start with '-').
    #[arg(long, allow_hyphen_values = true, value_parser = parse_list)]
    pub q_rad: NumberList,
    /// Move duration, s: every joint arrives at this time.
    #[arg(long)]
    pub time_s: f64,
    /// Mode to leave the arm in after the move ("locked" is the safe default;
    /// "active" only lasts while a host sends heartbeats).
    #[arg(long, value_enum, default_value_t = ModeArg::Locked)]
    pub then: ModeArg,
}

/// Arguments of `navi mode`.
#[derive(Debug, clap::Args)]
pub struct ModeArgs {
    /// locked | active | passive
    #[arg(value_enum)]
    pub mode: ModeArg,
    /// Keep the link (and so the mode) alive this long, s. Active mode ends
    /// when the host stops sending heartbeats: the master's watchdog then
    /// stops the arm and locks the brakes.
    #[arg(long, default_value_t = 0.0)]
    pub hold_s: f64,
}

/// Joint mode as typed on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ModeArg {
    Locked,
    Active,
    Passive,
}

impl From<ModeArg> for JointMode {
    fn from(m: ModeArg) -> Self {
        match m {
            ModeArg::Locked => JointMode::Locked,
            ModeArg::Active => JointMode::Active,
            ModeArg::Passive => JointMode::Passive,
        }
    }
}

/// Opens the master: `--port`, else the first USB device with the master's id.
pub fn open(ctx: &Context) -> anyhow::Result<ArmClient<SerialTransport>> {
    let path = match &ctx.port {
        Some(p) => p.clone(),
        None => crate::link::find_master().ok_or(crate::link::ClientError::NoArm)?,
    };
    connect(&path)
}

/// Opens the serial port at `path` and does the handshake with the master.
pub fn connect(path: &std::path::Path) -> anyhow::Result<ArmClient<SerialTransport>> {
    let io = SerialTransport::open(path)?;
    ArmClient::connect(io, ClientOptions::default())
        .with_context(|| format!("handshake with the chain master on {}", path.display()))
}

/// One joint as `navi status` prints it.
#[derive(Debug, Clone, Serialize)]
pub struct JointView {
    /// 1-based joint number (q1..q6).
    pub joint: u8,
    pub angle_rad: Option<f64>,
    pub angle_counts: Option<u16>,
    pub mode: Option<String>,
    pub state: Option<String>,
    pub brake: Option<String>,
    pub clutch: Option<String>,
    pub fault: Option<String>,
    pub move_id: Option<u8>,
    pub answering: bool,
}

fn mode_of(state: JointState, brake: BrakeState, clutch: BrakeState) -> &'static str {
    match state {
        JointState::Faulted => "faulted",
        JointState::Passive => "passive",
        JointState::Locked => "locked",
        JointState::Active | JointState::Prepared | JointState::Moving | JointState::Stopping => {
            "active"
        }
        _ if brake == BrakeState::Locked => "locked",
        _ if clutch == BrakeState::Released && brake == BrakeState::Released => "passive",
        _ => "transition",
    }
}

/// Turns the master's per-joint reports into the printed view.
pub fn joint_views(reports: &[JointReport]) -> Vec<JointView> {
    reports
        .iter()
        .map(|r| JointView {
            joint: r.joint + 1,
            angle_rad: r.latched.map(|l| counts_to_rad(l.angle_counts)),
            angle_counts: r.latched.map(|l| l.angle_counts),
            mode: r
                .status
                .map(|s| mode_of(s.state, s.brake, s.clutch).to_string()),
            state: r.status.map(|s| format!("{:?}", s.state)),
            brake: r.status.map(|s| format!("{:?}", s.brake)),
            clutch: r.status.map(|s| format!("{:?}", s.clutch)),
            fault: r.status.map(|s| format!("{:?}", s.fault)),
            move_id: r.status.map(|s| s.move_id),
            answering: r.status.is_some() || r.latched.is_some(),
        })
        .collect()
}

/// What `navi status` (and the other arm commands) print.
#[derive(Debug, Serialize)]
pub struct StatusOut {
    pub joint_count: u8,
    pub firmware_build_id: u32,
    pub bus_clock_hz: u32,
    pub joints: Vec<JointView>,
    /// Unsolicited reports seen during this session (a watchdog trip of an
    /// earlier session, joint faults), so a reconnecting host is told.
    pub events: Vec<String>,
}

/// One unsolicited message as text, `None` for the routine ones.
pub fn event_text(msg: &MasterToHost) -> Option<String> {
    match msg {
        MasterToHost::WatchdogTripped { master_time_us, .. } => Some(format!(
            "watchdog tripped at {:.3} s (no heartbeat): arm stopped, brakes locked",
            *master_time_us as f64 / 1e6
        )),
        MasterToHost::Fault {
            joint,
            code,
            master_time_us,
        } => Some(format!(
            "joint {} fault {code:?} at {:.3} s",
            joint + 1,
            *master_time_us as f64 / 1e6
        )),
        _ => None,
    }
}

pub fn print_joints(ctx: &Context, out: &StatusOut) -> anyhow::Result<()> {
    if ctx.json {
        println!("{}", serde_json::to_string(out)?);
        return Ok(());
    }
    println!(
        "master build {:#x}, {} joints, I2C {} Hz",
        out.firmware_build_id, out.joint_count, out.bus_clock_hz
    );
    for e in &out.events {
        println!("note: {e}");
    }
    for j in &out.joints {
        let show = |v: &Option<String>| v.clone().unwrap_or_else(|| "-".into());
        println!(
            "q{}: {:>9} rad  mode {:<10} brake {:<9} clutch {:<9} fault {}",
            j.joint,
            j.angle_rad.map_or("-".into(), |a| format!("{a:+.5}")),
            show(&j.mode),
            show(&j.brake),
            show(&j.clutch),
            if j.answering {
                show(&j.fault)
            } else {
                "not answering".into()
            },
        );
    }
    Ok(())
}

pub fn status_out<T: crate::link::Transport>(arm: &mut ArmClient<T>) -> anyhow::Result<StatusOut> {
    let info = arm.info();
    let joints = joint_views(&arm.status()?);
    let events = arm.take_events().iter().filter_map(event_text).collect();
    Ok(StatusOut {
        joint_count: info.joint_count,
        firmware_build_id: info.firmware_build_id,
        bus_clock_hz: info.bus_clock_hz,
        joints,
        events,
    })
}

pub fn status(ctx: &Context) -> anyhow::Result<()> {
    let mut arm = open(ctx)?;
    let out = status_out(&mut arm)?;
    print_joints(ctx, &out)
}

/// Next move id after every joint's last one (ids 1..=255; 0 means none),
/// so a new host process never reuses the id a joint would treat as a retry.
pub fn next_move_id(reports: &[JointReport]) -> u8 {
    let last = reports
        .iter()
        .filter_map(|r| r.status.map(|s| s.move_id))
        .max()
        .unwrap_or(0);
    match last.wrapping_add(1) {
        0 => 1,
        id => id,
    }
}

/// Longest move the protocol's millisecond field (u16) can carry, s.
pub const MAX_MOVE_TIME_S: f64 = u16::MAX as f64 / 1000.0;

/// Wait for `MoveDone` beyond the move's own duration (mode changes of the
/// joints, a loaded emulator).
pub const MOVE_DONE_SLACK: Duration = Duration::from_secs(5);

/// `--time-s` as the move duration the protocol carries (u16 ms), or why not.
pub fn move_duration_ms(time_s: f64) -> anyhow::Result<u16> {
    if !(time_s.is_finite() && time_s > 0.0 && time_s <= MAX_MOVE_TIME_S) {
        anyhow::bail!("--time-s must be in (0, {MAX_MOVE_TIME_S}] s, got {time_s}");
    }
    Ok((time_s * 1000.0).round() as u16)
}

/// `--q-rad` as one target per joint of an arm with `joints` joints, in
/// encoder counts, or why not.
pub fn joint_targets_counts(q_rad: &[f64], joints: usize) -> anyhow::Result<Vec<u16>> {
    if q_rad.len() != joints {
        anyhow::bail!(
            "--q-rad has {} values; the arm has {} joints",
            q_rad.len(),
            joints
        );
    }
    if let Some(q) = q_rad
        .iter()
        .find(|q| !q.is_finite() || q.abs() > std::f64::consts::PI)
    {
        anyhow::bail!("joint angle {q} rad is outside [-pi, pi]");
    }
    Ok(q_rad.iter().map(|&q| rad_to_counts(q)).collect())
}

pub fn run_move(args: &MoveArgs, ctx: &Context) -> anyhow::Result<()> {
    let duration_ms = move_duration_ms(args.time_s)?;
    let mut arm = open(ctx)?;
    let targets = joint_targets_counts(&args.q_rad.0, usize::from(arm.info().joint_count))?;
    let reports = arm.status()?;
    let move_id = next_move_id(&reports);
    let moved = active_move(&mut arm, move_id, duration_ms, &targets);
    // Done: leave the arm in the requested (default: locked) mode. Failed
    // (a fault, a lost joint, a timeout): ESTOP and wait for every brake.
    let settle = match &moved {
        Ok(()) => arm.set_mode_and_wait(args.then.into(), MODE_TIMEOUT),
        Err(_) => arm.estop_and_wait(MODE_TIMEOUT),
    };
    moved?;
    settle?;
    let out = status_out(&mut arm)?;
    if !ctx.json {
        println!("move {move_id} done in {:.3} s", args.time_s);
    }
    print_joints(ctx, &out)
}

/// Puts every joint in ACTIVE mode (a joint takes a move only then: brake
/// released, clutch locked), starts move `move_id` and waits for its
/// `MoveDone`. Leaves the mode as it is: the caller locks or ESTOPs.
pub fn active_move<T: crate::link::Transport>(
    arm: &mut ArmClient<T>,
    move_id: u8,
    duration_ms: u16,
    targets: &[u16],
) -> anyhow::Result<()> {
    arm.set_mode_and_wait(JointMode::Active, MODE_TIMEOUT)?;
    arm.start_move(move_id, duration_ms, targets)?;
    let timeout = Duration::from_millis(u64::from(duration_ms)) + MOVE_DONE_SLACK;
    arm.wait_move_done(move_id, timeout)?;
    Ok(())
}

/// Longest wait for a mode change (brake and clutch take about 1 s each;
/// slack for an emulator on a loaded machine).
pub const MODE_TIMEOUT: Duration = Duration::from_secs(10);

pub fn mode(args: &ModeArgs, ctx: &Context) -> anyhow::Result<()> {
    let mut arm = open(ctx)?;
    arm.set_mode_and_wait(args.mode.into(), MODE_TIMEOUT)?;
    let hold = Duration::from_secs_f64(args.hold_s.max(0.0));
    let until = std::time::Instant::now() + hold;
    while std::time::Instant::now() < until {
        arm.keep_alive()?;
        arm.pump(Duration::from_millis(20))?;
    }
    let out = status_out(&mut arm)?;
    print_joints(ctx, &out)
}

pub fn estop(ctx: &Context) -> anyhow::Result<()> {
    let mut arm = open(ctx)?;
    arm.estop()?;
    let out = status_out(&mut arm)?;
    print_joints(ctx, &out)
}
