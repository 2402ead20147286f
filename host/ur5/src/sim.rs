//! The emulated UR controller. [`Controller`] is the pure core: it runs
//! URScript programs of the [`crate::urscript`] subset and integrates the
//! joints every 2 ms (500 Hz) within the UR5's speed and acceleration
//! limits, with time passed in as steps. [`Sim`] serves it: RTDE on one
//! port (30004 by default), URScript on another (30002), an integrator
//! thread at 500 Hz, and fault injection (protective stop, emergency stop,
//! dropped connections, a late data package).
//!
//! Safety: a protective or emergency stop aborts the program, decelerates
//! every joint at the hard limit and refuses new programs until cleared
//! ([`Controller::unlock_protective_stop`], [`Controller::power_on`]).

use crate::kinematics::{self, JointLimits, Pose};
use crate::primary::PrimaryMessage;
use crate::rtde::{RobotMode, RuntimeState, SafetyMode};
use crate::urscript::{self, Command, Target};
use nalgebra::{Matrix6, Vector6};
use std::collections::VecDeque;
use std::f64::consts::{FRAC_PI_2, PI};
use std::io::{self, Read, Write};
use std::net::{IpAddr, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Control period: 500 Hz, as an e-Series controller.
pub const CONTROL_PERIOD_S: f64 = 0.002;
/// UR5 joint speed limit, every joint: 180 deg/s (datasheet).
pub const MAX_JOINT_SPEED_RAD_S: f64 = PI;
/// Joint acceleration limit. Not in the datasheet: an assumption of this
/// emulator (URScript's own defaults are 1.4 rad/s^2 for movej).
pub const MAX_JOINT_ACCEL_RAD_S2: f64 = 15.0;
/// Controller version answered on RTDE `v` (major > 3: 500 Hz clients).
pub const CONTROLLER_VERSION: [u32; 4] = [5, 11, 1, 108318];

/// Everything the RTDE server publishes, one per control step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Snapshot {
    pub timestamp_s: f64,
    pub target_q: [f64; 6],
    pub target_qd: [f64; 6],
    pub target_qdd: [f64; 6],
    pub actual_q: [f64; 6],
    pub actual_qd: [f64; 6],
    /// TCP (= flange) pose `[m, rotation vector]` in base.
    pub tcp_pose: [f64; 6],
    /// TCP speed `[m/s, rad/s]` in base.
    pub tcp_speed: [f64; 6],
    pub robot_mode: RobotMode,
    pub safety_mode: SafetyMode,
    pub runtime_state: RuntimeState,
}

/// What happened to a submitted program, or a fault the controller hit.
#[derive(Debug, Clone, PartialEq)]
pub enum ControllerEvent {
    /// The program did not parse (controller text in `message`).
    ScriptError(urscript::ScriptError),
    /// Parsed, but the controller refused to run it (safety/robot mode).
    Refused { reason: String },
    /// A running program failed (e.g. movel through an unreachable pose).
    RuntimeException { text: String },
    /// A safety event (protective stop, emergency stop) at this time.
    Safety { mode: SafetyMode, at_s: f64 },
}

#[derive(Debug, Clone, Copy)]
struct Trapezoid {
    distance: f64,
    a: f64,
    v: f64,
    ta: f64,
    total: f64,
    /// Time stretch: the profile runs over `total * stretch` seconds.
    stretch: f64,
}

impl Trapezoid {
    fn new(distance: f64, v: f64, a: f64, min_time_s: f64) -> Self {
        let a = a.max(1e-6);
        let v = v.max(1e-6);
        let (ta, total, v) = if distance < v * v / a {
            let ta = (distance / a).sqrt();
            (ta, 2.0 * ta, a * ta)
        } else {
            (v / a, distance / v + v / a, v)
        };
        let stretch = if min_time_s > total && total > 0.0 {
            min_time_s / total
        } else {
            1.0
        };
        Trapezoid {
            distance,
            a,
            v,
            ta,
            total,
            stretch,
        }
    }

    /// Fraction of the path done at `t_s` after the start.
    fn fraction(&self, t_s: f64) -> f64 {
        if self.distance <= 0.0 {
            return 1.0;
        }
        let t = t_s / self.stretch;
        let s = if t <= 0.0 {
            0.0
        } else if t < self.ta {
            0.5 * self.a * t * t
        } else if t < self.total - self.ta {
            0.5 * self.a * self.ta * self.ta + self.v * (t - self.ta)
        } else if t < self.total {
            self.distance - 0.5 * self.a * (self.total - t).powi(2)
        } else {
            self.distance
        };
        (s / self.distance).clamp(0.0, 1.0)
    }

    fn duration_s(&self) -> f64 {
        self.total * self.stretch
    }
}

#[derive(Debug, Clone, Copy)]
enum Active {
    Speedj {
        target: [f64; 6],
        a: f64,
        cmd: [f64; 6],
        until_s: Option<f64>,
    },
    Speedl {
        target: [f64; 6],
        a: f64,
        cmd: [f64; 6],
        until_s: Option<f64>,
    },
    Movej {
        start: [f64; 6],
        goal: [f64; 6],
        profile: Trapezoid,
        t0_s: f64,
    },
    Movel {
        start: Pose,
        goal: Pose,
        profile: Trapezoid,
        t0_s: f64,
    },
    Stopj {
        a: f64,
    },
    Servoj {
        q: [f64; 6],
        until_s: f64,
    },
}

/// The controller core (no clock, no sockets).
#[derive(Debug, Clone)]
pub struct Controller {
    steps: u64,
    q: [f64; 6],
    qd: [f64; 6],
    qdd: [f64; 6],
    target_q: [f64; 6],
    target_qd: [f64; 6],
    program: VecDeque<Command>,
    active: Option<Active>,
    /// Deceleration when a program ends or stops (rad/s^2).
    stop_decel: f64,
    robot_mode: RobotMode,
    safety_mode: SafetyMode,
    runtime_state: RuntimeState,
    limits: JointLimits,
    events: VecDeque<ControllerEvent>,
    /// Print every event on stderr (the emulator CLI's log lines).
    pub log: bool,
}

/// Most events kept for [`Controller::take_events`].
const MAX_EVENTS: usize = 256;

fn max_abs(v: &[f64; 6]) -> f64 {
    v.iter().fold(0.0, |m, x| m.max(x.abs()))
}

/// Moves `from` towards `to` by at most `step` (max-norm, direction kept).
fn ramp(from: &[f64; 6], to: &[f64; 6], step: f64) -> [f64; 6] {
    let d: [f64; 6] = core::array::from_fn(|i| to[i] - from[i]);
    let m = max_abs(&d);
    let k = if m > step { step / m } else { 1.0 };
    core::array::from_fn(|i| from[i] + d[i] * k)
}

/// Damped least-squares solve `J^T (J J^T + lambda^2 I)^-1 nu`, lambda
/// growing near singularities (manipulability below `w0`).
pub fn dls_solve(jac: &Matrix6<f64>, nu: &Vector6<f64>, lambda_max: f64, w0: f64) -> Vector6<f64> {
    let w = jac.determinant().abs();
    let lambda2 = if w < w0 {
        (1.0 - (w / w0).powi(2)) * lambda_max * lambda_max
    } else {
        0.0
    };
    let jjt = jac * jac.transpose() + Matrix6::identity() * lambda2;
    match jjt.cholesky() {
        Some(ch) => jac.transpose() * ch.solve(nu),
        None => Vector6::zeros(),
    }
}

/// Manipulability below which the emulator's speedl damps (mm^3-scaled |det J|).
const SIM_DLS_W0: f64 = 1e5;
const SIM_DLS_LAMBDA: f64 = 50.0;

impl Controller {
    /// A powered, running robot at rest at `q_rad`.
    pub fn new(q_rad: [f64; 6]) -> Self {
        Controller {
            steps: 0,
            q: q_rad,
            qd: [0.0; 6],
            qdd: [0.0; 6],
            target_q: q_rad,
            target_qd: [0.0; 6],
            program: VecDeque::new(),
            active: None,
            stop_decel: MAX_JOINT_ACCEL_RAD_S2,
            robot_mode: RobotMode::Running,
            safety_mode: SafetyMode::Normal,
            runtime_state: RuntimeState::Stopped,
            limits: JointLimits::default(),
            events: VecDeque::new(),
            log: false,
        }
    }

    pub fn time_s(&self) -> f64 {
        self.steps as f64 * CONTROL_PERIOD_S
    }

    fn push_event(&mut self, e: ControllerEvent) {
        if self.log {
            eprintln!("ur5 sim: {}", event_text(&e));
        }
        if self.events.len() == MAX_EVENTS {
            self.events.pop_front();
        }
        self.events.push_back(e);
    }

    /// Events since the last call.
    pub fn take_events(&mut self) -> Vec<ControllerEvent> {
        self.events.drain(..).collect()
    }

    /// Parses and runs a program, replacing the running one. A refused
    /// program (syntax error, safety stop) changes nothing but the event log.
    pub fn submit_script(&mut self, src: &str) -> Result<(), ControllerEvent> {
        let program = match urscript::parse(src) {
            Ok(p) => p,
            Err(e) => {
                let ev = ControllerEvent::ScriptError(e);
                self.push_event(ev.clone());
                return Err(ev);
            }
        };
        self.submit(program)
    }

    /// Runs parsed commands, replacing the running program.
    pub fn submit(&mut self, program: Vec<Command>) -> Result<(), ControllerEvent> {
        let refuse = if !self.safety_mode.allows_motion() {
            Some(format!(
                "safety mode is {}: clear it (unlock the protective stop / reset the emergency stop) first",
                self.safety_mode
            ))
        } else if !self.robot_mode.allows_motion() {
            Some(format!(
                "robot mode is {}: power on and release the brakes first",
                self.robot_mode
            ))
        } else {
            None
        };
        if let Some(reason) = refuse {
            let ev = ControllerEvent::Refused { reason };
            self.push_event(ev.clone());
            return Err(ev);
        }
        self.program = program.into();
        self.active = None;
        self.runtime_state = if self.program.is_empty() {
            RuntimeState::Stopped
        } else {
            RuntimeState::Playing
        };
        Ok(())
    }

    fn abort(&mut self, decel: f64) {
        self.program.clear();
        self.active = None;
        self.stop_decel = decel;
        self.runtime_state = RuntimeState::Stopped;
    }

    /// Protective stop (category 2): motion stops at the hard deceleration
    /// limit, the program is aborted, programs are refused until unlocked.
    pub fn protective_stop(&mut self) {
        if self.safety_mode == SafetyMode::Normal {
            self.safety_mode = SafetyMode::ProtectiveStop;
            self.abort(MAX_JOINT_ACCEL_RAD_S2);
            let at_s = self.time_s();
            self.push_event(ControllerEvent::Safety {
                mode: SafetyMode::ProtectiveStop,
                at_s,
            });
        }
    }

    /// Emergency stop (category 1: stop at the hard limit, then power off).
    pub fn emergency_stop(&mut self) {
        self.safety_mode = SafetyMode::RobotEmergencyStop;
        self.robot_mode = RobotMode::PowerOff;
        self.abort(MAX_JOINT_ACCEL_RAD_S2);
        let at_s = self.time_s();
        self.push_event(ControllerEvent::Safety {
            mode: SafetyMode::RobotEmergencyStop,
            at_s,
        });
    }

    /// Clears a protective stop (the dashboard's "unlock protective stop");
    /// refused while the robot still moves.
    pub fn unlock_protective_stop(&mut self) -> bool {
        if self.safety_mode == SafetyMode::ProtectiveStop && max_abs(&self.qd) < 1e-9 {
            self.safety_mode = SafetyMode::Normal;
            true
        } else {
            false
        }
    }

    /// Resets an emergency stop and powers on (robot mode running).
    pub fn power_on(&mut self) -> bool {
        if max_abs(&self.qd) < 1e-9 {
            self.safety_mode = SafetyMode::Normal;
            self.robot_mode = RobotMode::Running;
            true
        } else {
            false
        }
    }

    fn start(&mut self, c: Command) -> Result<Active, String> {
        let now = self.time_s();
        Ok(match c {
            Command::Speedj { qd, a, t } => {
                let lim = MAX_JOINT_SPEED_RAD_S;
                self.stop_decel = a.clamp(1e-3, MAX_JOINT_ACCEL_RAD_S2);
                Active::Speedj {
                    target: qd.map(|v| v.clamp(-lim, lim)),
                    a: self.stop_decel,
                    cmd: self.qd,
                    until_s: t.map(|t| now + t),
                }
            }
            Command::Speedl { xd, a, t } => {
                let (_, jac) = kinematics::jacobian(&self.q);
                let v = jac * Vector6::from_column_slice(&self.qd);
                self.stop_decel = MAX_JOINT_ACCEL_RAD_S2;
                Active::Speedl {
                    target: xd,
                    a: a.max(1e-3),
                    cmd: [
                        v[0] / 1000.0,
                        v[1] / 1000.0,
                        v[2] / 1000.0,
                        v[3],
                        v[4],
                        v[5],
                    ],
                    until_s: t.map(|t| now + t),
                }
            }
            Command::Movej {
                target, a, v, t, ..
            } => {
                let goal = match target {
                    Target::Joints(q) => q,
                    Target::Pose(p) => {
                        kinematics::inverse_nearest(
                            &Pose::from_ur_vector(&p),
                            &self.q,
                            &self.limits,
                        )
                        .map_err(|e| format!("movej: {e}"))?
                        .q_rad
                    }
                };
                self.limits
                    .check(&goal)
                    .map_err(|e| format!("movej: {e}"))?;
                let d: [f64; 6] = core::array::from_fn(|i| goal[i] - self.q[i]);
                Active::Movej {
                    start: self.q,
                    goal,
                    profile: Trapezoid::new(
                        max_abs(&d),
                        v.min(MAX_JOINT_SPEED_RAD_S),
                        a.min(MAX_JOINT_ACCEL_RAD_S2),
                        t,
                    ),
                    t0_s: now,
                }
            }
            Command::Movel {
                target, a, v, t, ..
            } => {
                let start = kinematics::flange_in_base(&self.q);
                let goal = match target {
                    Target::Pose(p) => Pose::from_ur_vector(&p),
                    Target::Joints(q) => kinematics::flange_in_base(&q),
                };
                let (dp_mm, dr) = start.distance_to(&goal);
                let dist = if dp_mm > 1e-3 { dp_mm / 1000.0 } else { dr };
                Active::Movel {
                    start,
                    goal,
                    profile: Trapezoid::new(dist, v, a, t),
                    t0_s: now,
                }
            }
            Command::Stopj { a } => {
                self.stop_decel = a.clamp(1e-3, MAX_JOINT_ACCEL_RAD_S2);
                Active::Stopj { a: self.stop_decel }
            }
            Command::Servoj { q, t, .. } => {
                self.limits.check(&q).map_err(|e| format!("servoj: {e}"))?;
                self.stop_decel = MAX_JOINT_ACCEL_RAD_S2;
                Active::Servoj {
                    q,
                    until_s: now + t.max(CONTROL_PERIOD_S),
                }
            }
        })
    }

    /// Desired joint speeds of the active command for the next step, and
    /// whether the command is done after it.
    fn desired(&mut self, act: &mut Active) -> Result<([f64; 6], bool), String> {
        let dt = CONTROL_PERIOD_S;
        let now = self.time_s();
        Ok(match act {
            Active::Speedj {
                target,
                a,
                cmd,
                until_s,
            } => {
                *cmd = ramp(cmd, target, *a * dt);
                (*cmd, until_s.is_some_and(|u| now + dt >= u))
            }
            Active::Speedl {
                target,
                a,
                cmd,
                until_s,
            } => {
                *cmd = ramp(cmd, target, *a * dt);
                let (_, jac) = kinematics::jacobian(&self.q);
                let nu = Vector6::new(
                    cmd[0] * 1000.0,
                    cmd[1] * 1000.0,
                    cmd[2] * 1000.0,
                    cmd[3],
                    cmd[4],
                    cmd[5],
                );
                let qd = dls_solve(&jac, &nu, SIM_DLS_LAMBDA, SIM_DLS_W0);
                (
                    core::array::from_fn(|i| qd[i]),
                    until_s.is_some_and(|u| now + dt >= u),
                )
            }
            Active::Movej {
                start,
                goal,
                profile,
                t0_s,
            } => {
                let s = profile.fraction(now + dt - *t0_s);
                let qd = core::array::from_fn(|i| {
                    (start[i] + s * (goal[i] - start[i]) - self.q[i]) / dt
                });
                let err: [f64; 6] = core::array::from_fn(|i| goal[i] - self.q[i]);
                (
                    qd,
                    now + dt - *t0_s >= profile.duration_s() && max_abs(&err) < 1e-6,
                )
            }
            Active::Movel {
                start,
                goal,
                profile,
                t0_s,
            } => {
                let s = profile.fraction(now + dt - *t0_s);
                let rel =
                    kinematics::rotation_vector(&(start.rotation.transpose() * goal.rotation));
                let pose = Pose {
                    rotation: start.rotation * nalgebra::Rotation3::new(rel * s).matrix(),
                    translation_mm: start.translation_mm
                        + (goal.translation_mm - start.translation_mm) * s,
                };
                let q = kinematics::inverse_nearest(&pose, &self.q, &self.limits)
                    .map_err(|e| format!("movel: {e}"))?
                    .q_rad;
                let qd = core::array::from_fn(|i| (q[i] - self.q[i]) / dt);
                let (dp, dr) = kinematics::flange_in_base(&self.q).distance_to(goal);
                (qd, s >= 1.0 && dp < 1e-3 && dr < 1e-6)
            }
            Active::Stopj { a } => {
                let qd = ramp(&self.qd, &[0.0; 6], *a * dt);
                (qd, max_abs(&qd) < 1e-12)
            }
            Active::Servoj { q, until_s } => {
                let left = (*until_s - now).max(dt);
                (
                    core::array::from_fn(|i| (q[i] - self.q[i]) / left),
                    now + dt >= *until_s,
                )
            }
        })
    }

    /// One control period (2 ms).
    pub fn step(&mut self) {
        let dt = CONTROL_PERIOD_S;
        let mut accel_limit = MAX_JOINT_ACCEL_RAD_S2;
        let mut desired = [0.0; 6];
        if self.active.is_none() {
            if let Some(c) = self.program.pop_front() {
                match self.start(c) {
                    Ok(a) => self.active = Some(a),
                    Err(text) => {
                        self.push_event(ControllerEvent::RuntimeException { text });
                        self.abort(MAX_JOINT_ACCEL_RAD_S2);
                    }
                }
            }
        }
        if let Some(mut act) = self.active.take() {
            match self.desired(&mut act) {
                Ok((qd, done)) => {
                    desired = qd;
                    if !done {
                        self.active = Some(act);
                    } else if self.program.is_empty() {
                        self.runtime_state = RuntimeState::Stopped;
                    }
                }
                Err(text) => {
                    self.push_event(ControllerEvent::RuntimeException { text });
                    self.abort(MAX_JOINT_ACCEL_RAD_S2);
                    desired = [0.0; 6];
                }
            }
        } else {
            // Idle or stopped: come to rest at the last command's deceleration.
            accel_limit = self.stop_decel;
            if self.program.is_empty() {
                self.runtime_state = RuntimeState::Stopped;
            }
        }
        // Hard limits: speed, then acceleration (direction kept).
        let m = max_abs(&desired);
        if m > MAX_JOINT_SPEED_RAD_S {
            desired = desired.map(|v| v * MAX_JOINT_SPEED_RAD_S / m);
        }
        let new_qd = ramp(
            &self.qd,
            &desired,
            accel_limit.min(MAX_JOINT_ACCEL_RAD_S2) * dt,
        );
        for (i, &v) in new_qd.iter().enumerate() {
            self.qdd[i] = (v - self.qd[i]) / dt;
            // Explicit in the new speed: an unclamped position command is met exactly.
            self.q[i] += v * dt;
        }
        self.qd = new_qd;
        self.target_qd = desired;
        self.target_q = core::array::from_fn(|i| self.q[i] + desired[i] * dt);
        self.steps += 1;
    }

    pub fn q(&self) -> [f64; 6] {
        self.q
    }

    pub fn qd(&self) -> [f64; 6] {
        self.qd
    }

    pub fn safety_mode(&self) -> SafetyMode {
        self.safety_mode
    }

    pub fn snapshot(&self) -> Snapshot {
        let (pose, jac) = kinematics::jacobian(&self.q);
        let v = jac * Vector6::from_column_slice(&self.qd);
        Snapshot {
            timestamp_s: self.time_s(),
            target_q: self.target_q,
            target_qd: self.target_qd,
            target_qdd: self.qdd,
            actual_q: self.q,
            actual_qd: self.qd,
            tcp_pose: pose.to_ur_vector(),
            tcp_speed: [
                v[0] / 1000.0,
                v[1] / 1000.0,
                v[2] / 1000.0,
                v[3],
                v[4],
                v[5],
            ],
            robot_mode: self.robot_mode,
            safety_mode: self.safety_mode,
            runtime_state: self.runtime_state,
        }
    }
}

/// Emulator options.
#[derive(Debug, Clone)]
pub struct SimConfig {
    pub listen: IpAddr,
    /// 0: any free port (tests).
    pub rtde_port: u16,
    pub script_port: u16,
    pub initial_q_rad: [f64; 6],
    pub version: [u32; 4],
    /// Log refused programs and faults on stderr.
    pub log: bool,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            listen: IpAddr::from([127, 0, 0, 1]),
            rtde_port: crate::rtde::RTDE_PORT,
            script_port: crate::primary::SCRIPT_PORT,
            // A typical home pose, away from the singularities.
            initial_q_rad: [0.0, -FRAC_PI_2, FRAC_PI_2, -FRAC_PI_2, -FRAC_PI_2, 0.0],
            version: CONTROLLER_VERSION,
            log: false,
        }
    }
}

pub(crate) struct Published {
    pub tick: u64,
    /// The newest ticks (oldest first): a session that fell behind sends
    /// every package in order, as the controller's output buffer would.
    pub recent: VecDeque<(u64, Snapshot)>,
}

/// Ticks kept for sessions that fell behind (0.5 s at 500 Hz).
const RECENT_TICKS: usize = 250;

/// State shared by the emulator's threads.
pub(crate) struct Shared {
    pub ctl: Mutex<Controller>,
    pub published: Mutex<Published>,
    pub tick: Condvar,
    pub stop: AtomicBool,
    /// Incremented to drop every connection open at that moment.
    pub drop_generation: AtomicU64,
    /// (generation, delay): each RTDE session delays its next package once per generation.
    pub late: Mutex<(u64, Duration)>,
    pub version: [u32; 4],
}

impl Shared {
    /// Waits (bounded) for ticks after `after`; returns those still kept, oldest first.
    pub fn wait_ticks(&self, after: u64, timeout: Duration) -> Vec<(u64, Snapshot)> {
        let Ok(g) = self.published.lock() else {
            return Vec::new();
        };
        let Ok((g, _)) = self.tick.wait_timeout_while(g, timeout, |p| {
            p.tick <= after && !self.stop.load(Ordering::Relaxed)
        }) else {
            return Vec::new();
        };
        g.recent
            .iter()
            .filter(|(t, _)| *t > after)
            .copied()
            .collect()
    }
}

/// A running emulator; dropping it stops every thread and closes every socket.
pub struct Sim {
    shared: Arc<Shared>,
    rtde_addr: SocketAddr,
    script_addr: SocketAddr,
    threads: Vec<JoinHandle<()>>,
}

impl Sim {
    /// Binds both ports and starts serving.
    pub fn start(config: SimConfig) -> io::Result<Sim> {
        let rtde = TcpListener::bind((config.listen, config.rtde_port))?;
        let script = TcpListener::bind((config.listen, config.script_port))?;
        let mut ctl = Controller::new(config.initial_q_rad);
        ctl.log = config.log;
        let snapshot = ctl.snapshot();
        let shared = Arc::new(Shared {
            ctl: Mutex::new(ctl),
            published: Mutex::new(Published {
                tick: 0,
                recent: VecDeque::from([(0, snapshot)]),
            }),
            tick: Condvar::new(),
            stop: AtomicBool::new(false),
            drop_generation: AtomicU64::new(0),
            late: Mutex::new((0, Duration::ZERO)),
            version: config.version,
        });
        let rtde_addr = rtde.local_addr()?;
        let script_addr = script.local_addr()?;
        let mut threads = Vec::new();
        let s = shared.clone();
        threads.push(
            std::thread::Builder::new()
                .name("ur5-sim-integrator".into())
                .spawn(move || integrate(&s))?,
        );
        let s = shared.clone();
        threads.push(
            std::thread::Builder::new()
                .name("ur5-sim-rtde".into())
                .spawn(move || {
                    accept_loop(rtde, &s, |stream, s| {
                        crate::rtde::server::session(stream, s)
                    })
                })?,
        );
        let s = shared.clone();
        threads.push(
            std::thread::Builder::new()
                .name("ur5-sim-script".into())
                .spawn(move || accept_loop(script, &s, script_session))?,
        );
        Ok(Sim {
            shared,
            rtde_addr,
            script_addr,
            threads,
        })
    }

    pub fn rtde_addr(&self) -> SocketAddr {
        self.rtde_addr
    }

    pub fn script_addr(&self) -> SocketAddr {
        self.script_addr
    }

    fn with<R>(&self, f: impl FnOnce(&mut Controller) -> R) -> R {
        let mut g = self.shared.ctl.lock().unwrap_or_else(|p| p.into_inner());
        f(&mut g)
    }

    /// Fault injection: protective stop now.
    pub fn protective_stop(&self) {
        self.with(|c| c.protective_stop());
    }
    /// Fault injection: emergency stop now.
    pub fn emergency_stop(&self) {
        self.with(|c| c.emergency_stop());
    }
    pub fn unlock_protective_stop(&self) -> bool {
        self.with(|c| c.unlock_protective_stop())
    }
    pub fn power_on(&self) -> bool {
        self.with(|c| c.power_on())
    }
    /// Fault injection: every open RTDE and script connection is closed.
    pub fn drop_connections(&self) {
        self.shared.drop_generation.fetch_add(1, Ordering::SeqCst);
    }
    /// Fault injection: each RTDE session's next data package is held back by `delay`.
    pub fn late_packet(&self, delay: Duration) {
        let mut g = self.shared.late.lock().unwrap_or_else(|p| p.into_inner());
        *g = (g.0 + 1, delay);
    }
    /// Runs a program as if it came over the script port.
    pub fn submit_script(&self, src: &str) -> Result<(), ControllerEvent> {
        self.with(|c| c.submit_script(src))
    }
    pub fn snapshot(&self) -> Snapshot {
        self.with(|c| c.snapshot())
    }
    pub fn take_events(&self) -> Vec<ControllerEvent> {
        self.with(|c| c.take_events())
    }
}

impl Drop for Sim {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        self.shared.drop_generation.fetch_add(1, Ordering::SeqCst);
        self.shared.tick.notify_all();
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// 500 Hz integration against the wall clock; after a stall (loaded
/// machine) it catches up at most 50 ms of steps, then resynchronises.
fn integrate(shared: &Shared) {
    let period = Duration::from_secs_f64(CONTROL_PERIOD_S);
    let mut next = Instant::now() + period;
    while !shared.stop.load(Ordering::Relaxed) {
        let now = Instant::now();
        if next > now {
            std::thread::sleep(next - now);
        }
        let mut steps = 0;
        while Instant::now() >= next && steps < 25 {
            let snap = {
                let mut c = shared.ctl.lock().unwrap_or_else(|p| p.into_inner());
                c.step();
                c.snapshot()
            };
            let mut p = shared.published.lock().unwrap_or_else(|p| p.into_inner());
            p.tick += 1;
            let t = p.tick;
            if p.recent.len() == RECENT_TICKS {
                p.recent.pop_front();
            }
            p.recent.push_back((t, snap));
            drop(p);
            shared.tick.notify_all();
            next += period;
            steps += 1;
        }
        if steps == 25 {
            next = Instant::now() + period;
        }
    }
}

/// Words for an event (log lines and primary messages).
pub fn event_text(e: &ControllerEvent) -> String {
    match e {
        ControllerEvent::ScriptError(s) => format!("program refused: {s}"),
        ControllerEvent::Refused { reason } => format!("program refused: {reason}"),
        ControllerEvent::RuntimeException { text } => format!("program aborted: {text}"),
        ControllerEvent::Safety { mode, at_s } => format!("{mode} at {at_s:.3} s"),
    }
}

fn accept_loop(listener: TcpListener, shared: &Arc<Shared>, serve: fn(TcpStream, Arc<Shared>)) {
    if listener.set_nonblocking(true).is_err() {
        return;
    }
    let mut sessions: Vec<JoinHandle<()>> = Vec::new();
    while !shared.stop.load(Ordering::Relaxed) {
        match listener.accept() {
            Ok((stream, _)) => {
                let _ = stream.set_nonblocking(false);
                let _ = stream.set_nodelay(true);
                let s = shared.clone();
                if let Ok(h) = std::thread::Builder::new()
                    .name("ur5-sim-session".into())
                    .spawn(move || serve(stream, s))
                {
                    sessions.push(h);
                }
            }
            Err(e) if e.kind() == io::ErrorKind::WouldBlock => {
                std::thread::sleep(Duration::from_millis(5))
            }
            Err(_) => std::thread::sleep(Duration::from_millis(5)),
        }
        sessions.retain(|h| !h.is_finished());
    }
    for h in sessions {
        let _ = h.join();
    }
}

/// One URScript connection: a version message first; each line, or each
/// `def ... end` block, is one program; refusals come back as runtime
/// exception messages.
fn script_session(mut stream: TcpStream, shared: Arc<Shared>) {
    let generation = shared.drop_generation.load(Ordering::SeqCst);
    let v = shared.version;
    let hello = PrimaryMessage::Version {
        project: "URControl".into(),
        major: v[0] as u8,
        minor: v[1] as u8,
        bugfix: v[2] as i32,
        build: v[3] as i32,
    };
    if stream.write_all(&hello.encode(0)).is_err() {
        return;
    }
    let _ = stream.set_read_timeout(Some(Duration::from_millis(20)));
    let mut pending = Vec::new();
    let mut block: Option<String> = None;
    let mut chunk = [0u8; 4096];
    loop {
        if shared.stop.load(Ordering::Relaxed)
            || shared.drop_generation.load(Ordering::SeqCst) != generation
        {
            let _ = stream.shutdown(std::net::Shutdown::Both);
            return;
        }
        match stream.read(&mut chunk) {
            Ok(0) => return,
            Ok(n) => pending.extend_from_slice(&chunk[..n]),
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut
                ) =>
            {
                continue
            }
            Err(_) => return,
        }
        while let Some(nl) = pending.iter().position(|&b| b == b'\n') {
            let line: Vec<u8> = pending.drain(..=nl).collect();
            let line = String::from_utf8_lossy(&line).into_owned();
            let trimmed = line.trim();
            let program = match block.as_mut() {
                Some(b) => {
                    b.push_str(&line);
                    if trimmed == "end" {
                        block.take()
                    } else {
                        if b.len() > urscript::MAX_PROGRAM_BYTES {
                            block.take()
                        } else {
                            None
                        }
                    }
                }
                None if trimmed.is_empty() => None,
                None if trimmed.starts_with("def ") => {
                    block = Some(line.clone());
                    None
                }
                None => Some(line.clone()),
            };
            let Some(program) = program else { continue };
            let result = {
                let mut c = shared.ctl.lock().unwrap_or_else(|p| p.into_inner());
                c.submit_script(&program)
            };
            if let Err(ev) = result {
                let (line, column, text) = match &ev {
                    ControllerEvent::ScriptError(e) => {
                        (e.line as i32, e.column as i32, e.controller_text())
                    }
                    other => (0, 0, event_text(other)),
                };
                let msg = PrimaryMessage::RuntimeException { line, column, text };
                if stream.write_all(&msg.encode(0)).is_err() {
                    return;
                }
            }
        }
        if pending.len() > urscript::MAX_PROGRAM_BYTES {
            pending.clear();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(c: &mut Controller, seconds: f64) -> (f64, f64) {
        // Returns the largest speed and acceleration seen.
        let (mut vmax, mut amax) = (0.0f64, 0.0f64);
        for _ in 0..(seconds / CONTROL_PERIOD_S) as usize {
            c.step();
            vmax = vmax.max(max_abs(&c.qd));
            amax = amax.max(max_abs(&c.qdd));
        }
        (vmax, amax)
    }

    #[test]
    fn movej_reaches_the_goal_within_the_limits() {
        let mut c = Controller::new([0.0; 6]);
        c.submit_script("movej([1.0, -0.5, 0.3, 0.2, -0.1, 2.0], a=20, v=10)")
            .unwrap();
        let (vmax, amax) = run(&mut c, 3.0);
        assert!(vmax <= MAX_JOINT_SPEED_RAD_S + 1e-9, "{vmax}");
        assert!(amax <= MAX_JOINT_ACCEL_RAD_S2 + 1e-6, "{amax}");
        let want = [1.0, -0.5, 0.3, 0.2, -0.1, 2.0];
        assert!((0..6).all(|i| (c.q[i] - want[i]).abs() < 1e-5), "{:?}", c.q);
        assert_eq!(c.runtime_state, RuntimeState::Stopped);
    }

    #[test]
    fn speedj_ramps_at_its_acceleration_and_stops_after_t() {
        let mut c = Controller::new([0.0; 6]);
        c.submit_script("speedj([0.5,0,0,0,0,0], a=1.0, t=1.0)")
            .unwrap();
        run(&mut c, 0.25);
        assert!((c.qd[0] - 0.25).abs() < 0.01, "{:?}", c.qd);
        run(&mut c, 0.75);
        assert!((c.qd[0] - 0.5).abs() < 0.01);
        run(&mut c, 1.0);
        assert!(c.qd[0].abs() < 1e-9, "stopped after t at a: {:?}", c.qd);
    }

    #[test]
    fn protective_stop_stops_and_refuses_until_unlocked() {
        let mut c = Controller::new([0.0; 6]);
        c.submit_script("speedj([1,1,0,0,0,0], 5)").unwrap();
        run(&mut c, 0.5);
        c.protective_stop();
        let (_, amax) = run(&mut c, 0.3);
        assert!(amax <= MAX_JOINT_ACCEL_RAD_S2 + 1e-6);
        assert_eq!(max_abs(&c.qd), 0.0);
        let q = c.q;
        assert!(matches!(
            c.submit_script("movej([0,0,0,0,0,0])"),
            Err(ControllerEvent::Refused { .. })
        ));
        run(&mut c, 0.1);
        assert_eq!(c.q, q, "a refused program changes nothing");
        assert!(c.unlock_protective_stop());
        c.submit_script("movej([0,0,0,0,0,0])").unwrap();
        run(&mut c, 4.0);
        assert!(max_abs(&c.q) < 1e-5);
    }

    #[test]
    fn emergency_stop_powers_off_until_reset() {
        let mut c = Controller::new([0.0; 6]);
        c.submit_script("speedj([0.5,0,0,0,0,0], 5)").unwrap();
        run(&mut c, 0.3);
        c.emergency_stop();
        let snap = c.snapshot();
        assert_eq!(snap.robot_mode, RobotMode::PowerOff);
        assert_eq!(snap.safety_mode, SafetyMode::RobotEmergencyStop);
        assert!(!c.power_on(), "refused while still moving");
        let (_, amax) = run(&mut c, 0.2);
        assert!(amax <= MAX_JOINT_ACCEL_RAD_S2 + 1e-6);
        assert_eq!(max_abs(&c.qd), 0.0);
        assert!(matches!(
            c.submit_script("stopj(1)"),
            Err(ControllerEvent::Refused { ref reason }) if reason.contains("emergency stop")
        ));
        assert!(c.power_on());
        c.submit_script("stopj(1)").unwrap();
    }

    #[test]
    fn syntax_errors_are_reported_not_ignored() {
        let mut c = Controller::new([0.0; 6]);
        c.submit_script("speedj([0.1,0,0,0,0,0], 1)").unwrap();
        assert!(matches!(
            c.submit_script("set_digital_out(0, True)"),
            Err(ControllerEvent::ScriptError(_))
        ));
        assert!(matches!(
            c.take_events()[..],
            [ControllerEvent::ScriptError(_)]
        ));
        // The running program is untouched by the refused one.
        run(&mut c, 0.5);
        assert!(c.qd[0] > 0.09);
    }

    #[test]
    fn speedl_moves_the_tool_at_the_commanded_speed() {
        let q0 = SimConfig::default().initial_q_rad;
        let mut c = Controller::new(q0);
        let p0 = kinematics::flange_in_base(&q0).translation_mm;
        c.submit_script("speedl([0.05, 0, 0, 0, 0, 0], a=0.5, t=1.0)")
            .unwrap();
        run(&mut c, 0.5);
        let p1 = kinematics::flange_in_base(&c.q).translation_mm;
        run(&mut c, 0.2);
        let p2 = kinematics::flange_in_base(&c.q).translation_mm;
        // 50 mm/s along x after the 0.1 s ramp.
        assert!(((p2.x - p1.x) / 0.2 - 50.0).abs() < 0.5, "{p0} {p1} {p2}");
        assert!((p2.y - p1.y).abs() < 0.1 && (p2.z - p1.z).abs() < 0.1);
        run(&mut c, 1.0);
        assert!(max_abs(&c.qd) < 1e-9);
    }

    #[test]
    fn servoj_tracks_its_target_and_movej_takes_poses() {
        let mut c = Controller::new([0.0, -1.5, 1.5, -1.5, -1.5, 0.0]);
        c.submit_script("servoj([0.05, -1.5, 1.5, -1.5, -1.5, 0.0], t=0.1)")
            .unwrap();
        run(&mut c, 0.1);
        assert!((c.q[0] - 0.05).abs() < 0.01, "{:?}", c.q);
        let goal_q = [0.4, -1.3, 1.2, -1.5, -1.4, 0.3];
        let v = kinematics::flange_in_base(&goal_q).to_ur_vector();
        c.submit_script(&format!(
            "def p():\n movej(p[{}, {}, {}, {}, {}, {}], a=3, v=2)\nend\n",
            v[0], v[1], v[2], v[3], v[4], v[5]
        ))
        .unwrap();
        run(&mut c, 4.0);
        let (dp, dr) = kinematics::flange_in_base(&c.q).distance_to(&Pose::from_ur_vector(&v));
        assert!(dp < 1e-4 && dr < 1e-6, "{dp} {dr}");
    }

    #[test]
    fn unreachable_movel_aborts_with_a_runtime_exception() {
        let mut c = Controller::new(SimConfig::default().initial_q_rad);
        c.submit_script("movel(p[2.0, 0, 0.3, 0, 3.14, 0], a=1, v=0.5)")
            .unwrap();
        run(&mut c, 3.0);
        let ev = c.take_events();
        assert!(ev.iter().any(|e| matches!(e, ControllerEvent::RuntimeException { text } if text.starts_with("movel"))), "{ev:?}");
        assert!(max_abs(&c.qd) < 1e-9);
        assert_eq!(c.runtime_state, RuntimeState::Stopped);
    }

    #[test]
    fn movel_moves_in_a_line() {
        let q0 = SimConfig::default().initial_q_rad;
        let mut c = Controller::new(q0);
        let start = kinematics::flange_in_base(&q0);
        let mut goal = start;
        goal.translation_mm.x += 100.0;
        let v = goal.to_ur_vector();
        c.submit_script(&format!(
            "movel(p[{}, {}, {}, {}, {}, {}], a=0.5, v=0.1)",
            v[0], v[1], v[2], v[3], v[4], v[5]
        ))
        .unwrap();
        let mut off_line = 0.0f64;
        for _ in 0..1500 {
            c.step();
            let p = kinematics::flange_in_base(&c.q).translation_mm;
            off_line = off_line.max(
                (p.y - start.translation_mm.y)
                    .abs()
                    .max((p.z - start.translation_mm.z).abs()),
            );
        }
        let (dp, _) = kinematics::flange_in_base(&c.q).distance_to(&goal);
        assert!(dp < 1e-3, "{dp} {:?} {:?}", c.take_events(), c.q);
        assert!(off_line < 0.01, "{off_line}");
    }
}
