//! Jacobian velocity servoing (UR5 thesis eq. 3.3, Algorithm 5):
//! `qdot = J^-1(q) nu`, damped least squares near singularities, with
//! joint speed and acceleration limits, a deadman on the twist input (no
//! fresh sample within [`ServoConfig::deadman`]: stop), a bound on the age
//! of the robot state, and a stop on any robot safety event.
//!
//! [`ServoCore`] is the pure decision per cycle (time passed in);
//! [`run`] drives it against a controller: each RTDE state package gives
//! one cycle, the command goes out as `speedj(qd, a, t)` with a short `t`
//! so the controller itself stops if the host goes silent.
//! [`TwistSource`] is where the desired twist comes from: [`PoseTarget`]
//! (Algorithm 5's move from the current pose to a target), or the
//! ultrasound tracker (`navi-us`) centring the probe over a structure.

use crate::kinematics::{self, Pose, Twist};
use crate::primary::{PrimaryMessage, ScriptClient};
use crate::rtde::client::RtdeClient;
use crate::rtde::RobotState;
use crate::sim::dls_solve;
use crate::urscript::Command;
use nalgebra::Vector6;
use std::time::{Duration, Instant};

/// Servo limits and bounds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ServoConfig {
    /// Per-joint speed limit (rad/s), below the UR5's 180 deg/s.
    pub max_joint_speed_rad_s: f64,
    /// Per-joint acceleration limit (rad/s^2).
    pub max_joint_accel_rad_s2: f64,
    /// Twist samples older than this stop the robot.
    pub deadman: Duration,
    /// Robot state packages older than this (host time) stop the robot.
    pub state_timeout: Duration,
    /// Damping: `lambda^2 = (1 - (w/w0)^2) lambda_max^2` when the
    /// manipulability `w = |det J|` is below `w0`.
    pub dls_lambda_max: f64,
    pub dls_w0: f64,
    /// `t` of each `speedj`: the controller stops by itself this long after
    /// the last command.
    pub command_horizon_s: f64,
    /// Deceleration of the final `stopj` (rad/s^2).
    pub stop_decel_rad_s2: f64,
}

impl Default for ServoConfig {
    fn default() -> Self {
        ServoConfig {
            max_joint_speed_rad_s: 1.0,
            max_joint_accel_rad_s2: 4.0,
            deadman: Duration::from_millis(200),
            state_timeout: Duration::from_millis(100),
            dls_lambda_max: 50.0,
            dls_w0: 1e5,
            command_horizon_s: 0.1,
            stop_decel_rad_s2: 4.0,
        }
    }
}

/// A desired twist and when it was measured (host clock).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TwistSample {
    pub twist: Twist,
    pub stamp: Instant,
}

/// Where the desired twist comes from. Called once per cycle with the
/// newest robot state; `None` means no new sample (the last one is kept
/// until the deadman expires).
pub trait TwistSource {
    fn sample(&mut self, now: Instant, state: &RobotState) -> Option<TwistSample>;
    /// True when the task is done (the loop then stops the robot and returns).
    fn finished(&self) -> bool {
        false
    }
}

impl<F: FnMut(Instant, &RobotState) -> Option<TwistSample>> TwistSource for F {
    fn sample(&mut self, now: Instant, state: &RobotState) -> Option<TwistSample> {
        self(now, state)
    }
}

/// Algorithm 5: twist towards `target_flange_in_base`: position error
/// times `gain_per_s`, capped at `max_linear_mm_s`; the rotation error as
/// angle-axis (`R_i^T R_f`, expressed in base) times the gain, capped at
/// `max_angular_rad_s`.
#[derive(Debug, Clone, Copy)]
pub struct PoseTarget {
    pub target_flange_in_base: Pose,
    pub gain_per_s: f64,
    pub max_linear_mm_s: f64,
    pub max_angular_rad_s: f64,
    pub tolerance_mm: f64,
    pub tolerance_rad: f64,
    done: bool,
}

impl PoseTarget {
    pub fn new(target_flange_in_base: Pose) -> Self {
        PoseTarget {
            target_flange_in_base,
            gain_per_s: 2.0,
            max_linear_mm_s: 100.0,
            max_angular_rad_s: 0.5,
            tolerance_mm: 0.5,
            tolerance_rad: 0.005,
            done: false,
        }
    }

    /// The twist for the current flange pose, and whether it is within tolerance.
    pub fn twist_for(&self, flange_in_base: &Pose) -> (Twist, bool) {
        let t = &self.target_flange_in_base;
        let dp = t.translation_mm - flange_in_base.translation_mm;
        let r_rel =
            kinematics::rotation_vector(&(flange_in_base.rotation.transpose() * t.rotation));
        let axis_angle_in_base = flange_in_base.rotation * r_rel;
        let mut v = dp * self.gain_per_s;
        if v.norm() > self.max_linear_mm_s {
            v *= self.max_linear_mm_s / v.norm();
        }
        let mut w = axis_angle_in_base * self.gain_per_s;
        if w.norm() > self.max_angular_rad_s {
            w *= self.max_angular_rad_s / w.norm();
        }
        let done = dp.norm() < self.tolerance_mm && axis_angle_in_base.norm() < self.tolerance_rad;
        (
            Twist {
                linear_mm_s: [v.x, v.y, v.z],
                angular_rad_s: [w.x, w.y, w.z],
            },
            done,
        )
    }
}

impl TwistSource for PoseTarget {
    fn sample(&mut self, now: Instant, state: &RobotState) -> Option<TwistSample> {
        let pose = kinematics::flange_in_base(&state.actual_q_rad);
        let (twist, done) = self.twist_for(&pose);
        self.done = done;
        Some(TwistSample { twist, stamp: now })
    }
    fn finished(&self) -> bool {
        self.done
    }
}

/// Why the loop stopped.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum StopReason {
    /// The source reports its task done.
    Finished,
    /// A robot safety event or a robot mode without motion (words).
    Safety(String),
    /// No twist sample younger than the deadman bound.
    Deadman { age_ms: u64 },
    /// No robot state within the bound, or the state connection broke.
    StateLost(String),
    /// The controller refused a command.
    Program(String),
    /// The caller's duration bound.
    TimeLimit,
}

impl core::fmt::Display for StopReason {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            StopReason::Finished => write!(f, "target reached"),
            StopReason::Safety(s) => write!(f, "robot safety event: {s}"),
            StopReason::Deadman { age_ms } => write!(
                f,
                "deadman: newest twist sample is {age_ms} ms old (tracker or image stream stalled)"
            ),
            StopReason::StateLost(s) => write!(f, "robot state lost: {s}"),
            StopReason::Program(s) => write!(f, "controller refused the servo command: {s}"),
            StopReason::TimeLimit => write!(f, "time limit"),
        }
    }
}

/// One cycle's decision.
#[derive(Debug, Clone, PartialEq)]
pub enum Decision {
    /// Command these joint speeds (rad/s).
    Speed([f64; 6]),
    /// Stop the robot and end the loop.
    Stop(StopReason),
}

/// The pure servo law with its limits and deadman.
#[derive(Debug, Clone)]
pub struct ServoCore {
    pub config: ServoConfig,
    last_qd: [f64; 6],
    last_sample: Option<TwistSample>,
    last_cycle: Option<Instant>,
}

impl ServoCore {
    pub fn new(config: ServoConfig) -> Self {
        ServoCore {
            config,
            last_qd: [0.0; 6],
            last_sample: None,
            last_cycle: None,
        }
    }

    /// `qdot = J^-1(q) nu` (damped), limited. Pure: no limits but the config's.
    pub fn joint_speeds(&self, q_rad: &[f64; 6], twist: &Twist) -> [f64; 6] {
        let (_, jac) = kinematics::jacobian(q_rad);
        let nu: Vector6<f64> = twist.as_vector();
        let qd = dls_solve(&jac, &nu, self.config.dls_lambda_max, self.config.dls_w0);
        core::array::from_fn(|i| if qd[i].is_finite() { qd[i] } else { 0.0 })
    }

    /// One cycle at `now` with the robot's `state` (received at
    /// `state_received`) and a new sample if the source gave one.
    pub fn step(
        &mut self,
        now: Instant,
        state: &RobotState,
        state_received: Instant,
        sample: Option<TwistSample>,
    ) -> Decision {
        if let Some(why) = state.safety_event() {
            return Decision::Stop(StopReason::Safety(why));
        }
        if now.saturating_duration_since(state_received) > self.config.state_timeout {
            return Decision::Stop(StopReason::StateLost(format!(
                "newest state is {} ms old",
                now.saturating_duration_since(state_received).as_millis()
            )));
        }
        if let Some(s) = sample {
            self.last_sample = Some(s);
        }
        let Some(sample) = self.last_sample else {
            return Decision::Stop(StopReason::Deadman { age_ms: u64::MAX });
        };
        let age = now.saturating_duration_since(sample.stamp);
        if age > self.config.deadman {
            return Decision::Stop(StopReason::Deadman {
                age_ms: age.as_millis() as u64,
            });
        }
        let dt = self
            .last_cycle
            .map(|t| now.saturating_duration_since(t).as_secs_f64())
            .unwrap_or(0.002)
            .clamp(0.0005, 0.02);
        self.last_cycle = Some(now);
        let mut qd = self.joint_speeds(&state.actual_q_rad, &sample.twist);
        let vmax = self.config.max_joint_speed_rad_s;
        let m = qd.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        if m > vmax {
            qd = qd.map(|v| v * vmax / m);
        }
        let step = self.config.max_joint_accel_rad_s2 * dt;
        let d: [f64; 6] = core::array::from_fn(|i| qd[i] - self.last_qd[i]);
        let dm = d.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let k = if dm > step { step / dm } else { 1.0 };
        qd = core::array::from_fn(|i| self.last_qd[i] + d[i] * k);
        self.last_qd = qd;
        Decision::Speed(qd)
    }
}

/// What [`run`] did.
#[derive(Debug, Clone)]
pub struct ServoReport {
    pub reason: StopReason,
    pub cycles: u64,
    pub last_state: Option<RobotState>,
    /// Time from start to the stop decision.
    pub elapsed: Duration,
}

/// The loop: one cycle per RTDE state package until `source` finishes, a
/// stop condition hits, or `max_duration` passes; then `stopj`.
pub fn run(
    rtde: &mut RtdeClient,
    script: &mut ScriptClient,
    source: &mut dyn TwistSource,
    config: ServoConfig,
    max_duration: Duration,
) -> ServoReport {
    let mut core = ServoCore::new(config);
    let start = Instant::now();
    let mut cycles = 0;
    let mut last_state = None;
    let reason = loop {
        let state = match rtde.recv_state(config.state_timeout) {
            Ok(s) => s,
            Err(e) => break StopReason::StateLost(e.to_string()),
        };
        let received = Instant::now();
        last_state = Some(state);
        let refusal = script.poll_messages().into_iter().find_map(|m| match m {
            Ok(PrimaryMessage::RuntimeException { text, .. }) => Some(text),
            Ok(_) => None,
            Err(e) => Some(e),
        });
        if let Some(text) = refusal {
            // A command sent just after a safety stop comes back refused
            // before the state package showing the stop: name the cause.
            let reason = match rtde.latest_state(config.state_timeout) {
                Ok(s) => {
                    last_state = Some(s);
                    s.safety_event()
                        .map_or(StopReason::Program(text), StopReason::Safety)
                }
                Err(_) => StopReason::Program(text),
            };
            break reason;
        }
        if source.finished() {
            break StopReason::Finished;
        }
        if start.elapsed() > max_duration {
            break StopReason::TimeLimit;
        }
        let now = Instant::now();
        let sample = source.sample(now, &state);
        match core.step(now, &state, received, sample) {
            Decision::Speed(qd) => {
                let cmd = Command::Speedj {
                    qd,
                    a: config.max_joint_accel_rad_s2,
                    t: Some(config.command_horizon_s),
                };
                if let Err(e) = script.send(&[cmd]) {
                    break StopReason::Program(format!("script port: {e}"));
                }
            }
            Decision::Stop(r) => break r,
        }
        cycles += 1;
    };
    finish(script, &config, reason, cycles, last_state, start)
}

fn finish(
    script: &mut ScriptClient,
    config: &ServoConfig,
    reason: StopReason,
    cycles: u64,
    last_state: Option<RobotState>,
    start: Instant,
) -> ServoReport {
    let elapsed = start.elapsed();
    // Best effort: on a safety stop the controller has stopped already and
    // refuses programs; on a dropped link speedj's short t stops it.
    let _ = script.send(&[Command::Stopj {
        a: config.stop_decel_rad_s2,
    }]);
    ServoReport {
        reason,
        cycles,
        last_state,
        elapsed,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rtde::{RobotMode, RuntimeState, SafetyMode};

    fn state(q: [f64; 6]) -> RobotState {
        RobotState {
            timestamp_s: 0.0,
            actual_q_rad: q,
            actual_qd_rad_s: [0.0; 6],
            actual_tcp_pose: [0.0; 6],
            robot_mode: RobotMode::Running,
            safety_mode: SafetyMode::Normal,
            runtime_state: RuntimeState::Playing,
        }
    }

    const Q: [f64; 6] = [0.2, -1.4, 1.3, -1.2, -1.5, 0.1];

    #[test]
    fn joint_speeds_realise_the_twist() {
        let core = ServoCore::new(ServoConfig::default());
        let tw = Twist {
            linear_mm_s: [10.0, -5.0, 3.0],
            angular_rad_s: [0.01, 0.0, -0.02],
        };
        let qd = core.joint_speeds(&Q, &tw);
        let (_, j) = kinematics::jacobian(&Q);
        let back = j * Vector6::from_column_slice(&qd);
        assert!((back - tw.as_vector()).norm() < 1e-6, "{back}");
    }

    #[test]
    fn singular_pose_gives_finite_bounded_speeds() {
        let mut core = ServoCore::new(ServoConfig::default());
        let q = [0.0, -1.0, 0.0, -1.0, 0.0, 0.0]; // elbow and wrist singular
        let now = Instant::now();
        let tw = Twist {
            linear_mm_s: [50.0, 50.0, 50.0],
            angular_rad_s: [0.3, 0.3, 0.3],
        };
        for i in 0..100 {
            let t = now + Duration::from_millis(2 * i);
            match core.step(
                t,
                &state(q),
                t,
                Some(TwistSample {
                    twist: tw,
                    stamp: t,
                }),
            ) {
                Decision::Speed(qd) => {
                    assert!(qd.iter().all(|v| v.is_finite() && v.abs() <= 1.0 + 1e-12))
                }
                d => panic!("{d:?}"),
            }
        }
    }

    #[test]
    fn pose_target_twist_follows_algorithm_5() {
        // Home is a 180 degree rotation: the error is still taken exactly.
        let h = std::f64::consts::FRAC_PI_2;
        let here = kinematics::flange_in_base(&[0.0, -h, h, -h, -h, 0.0]);
        let mut target = here;
        target.translation_mm.x += 10.0;
        target.rotation = here.rotation
            * nalgebra::Rotation3::from_axis_angle(&nalgebra::Vector3::z_axis(), 0.1).matrix();
        let src = PoseTarget::new(target);
        let (tw, done) = src.twist_for(&here);
        assert!(!done);
        assert!((tw.linear_mm_s[0] - 20.0).abs() < 1e-9, "{tw:?}");
        // 0.1 rad about the flange z, in base, times the gain 2.
        let w = here.rotation * nalgebra::Vector3::new(0.0, 0.0, 0.2);
        for i in 0..3 {
            assert!((tw.angular_rad_s[i] - w[i]).abs() < 1e-9, "{tw:?}");
        }
        assert!(src.twist_for(&target).1);
    }

    #[test]
    fn acceleration_is_limited() {
        let mut core = ServoCore::new(ServoConfig::default());
        let now = Instant::now();
        let tw = Twist {
            linear_mm_s: [100.0, 0.0, 0.0],
            angular_rad_s: [0.0; 3],
        };
        let Decision::Speed(qd) = core.step(
            now,
            &state(Q),
            now,
            Some(TwistSample {
                twist: tw,
                stamp: now,
            }),
        ) else {
            panic!()
        };
        assert!(qd.iter().all(|v| v.abs() <= 4.0 * 0.002 + 1e-12), "{qd:?}");
    }

    #[test]
    fn stale_input_safety_and_stale_state_stop() {
        let mut core = ServoCore::new(ServoConfig::default());
        let t0 = Instant::now();
        let s = TwistSample {
            twist: Twist::default(),
            stamp: t0,
        };
        assert!(matches!(
            core.step(t0, &state(Q), t0, Some(s)),
            Decision::Speed(_)
        ));
        let late = t0 + Duration::from_millis(250);
        assert!(matches!(
            core.step(late, &state(Q), late, None),
            Decision::Stop(StopReason::Deadman { .. })
        ));
        let mut ps = state(Q);
        ps.safety_mode = SafetyMode::ProtectiveStop;
        assert!(
            matches!(core.step(t0, &ps, t0, Some(s)), Decision::Stop(StopReason::Safety(ref w)) if w.contains("protective stop"))
        );
        assert!(matches!(
            core.step(late, &state(Q), t0, Some(TwistSample { stamp: late, ..s })),
            Decision::Stop(StopReason::StateLost(_))
        ));
    }
}
