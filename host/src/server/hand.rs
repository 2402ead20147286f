//! The `hand` request: on an emulated arm, a simulated hand
//! ([`navi_hil::arm::SimHand`]) guides the free joints as a person guides a
//! passive arm (the touch-probe registration). A real arm refuses it: a
//! person moves that one. Checked before anything moves (a refusal changes
//! nothing): targets inside the arm configuration's limits, and every
//! joint the hand must move in passive mode.

use std::sync::mpsc::Sender;
use std::time::{Duration, Instant};

use navi_hil::arm::{HandMotion, HandState, JointHandOutcome, SimHand, Tremor};
use serde_json::{json, Value};

use super::{err_line, ok_line};
use crate::arm::StatusOut;
use crate::arm_config::{ArmConfig, RAD_PER_COUNT};

/// Hand speed when the request gives none, rad/s (a person guiding the
/// arm calmly: 0.3 rad/s is about 150 mm/s at the tool).
pub const DEFAULT_HAND_SPEED_RAD_S: f64 = 0.3;
/// A joint whose target is within this many counts of its angle needs no
/// hand (it may stay locked).
const STILL_COUNTS: f64 = 2.0;
/// How often the waiting thread looks at the hand.
const POLL: Duration = Duration::from_millis(10);
/// Slack on top of the slowest joint's ramp before the reply gives up.
const WAIT_SLACK: Duration = Duration::from_secs(3);

/// The hand plus the limits it is checked against.
pub(super) struct HandGate {
    hand: SimHand,
    lower_rad: Vec<f64>,
    upper_rad: Vec<f64>,
}

impl HandGate {
    pub(super) fn new(hand: SimHand, config: &ArmConfig) -> Self {
        let (lo, hi) = config.limits_rad();
        Self {
            hand,
            lower_rad: lo.to_vec(),
            upper_rad: hi.to_vec(),
        }
    }
}

/// The request's fields.
pub(super) struct HandRequest {
    pub q_rad: Vec<f64>,
    pub speed_rad_s: Option<f64>,
    pub tremor_rad: Option<f64>,
    pub tremor_hz: Option<f64>,
    pub seed: Option<u64>,
}

fn outcome_name(o: JointHandOutcome) -> &'static str {
    match o {
        JointHandOutcome::Idle => "idle",
        JointHandOutcome::Pending => "pending",
        JointHandOutcome::Moving => "moving",
        JointHandOutcome::Arrived => "arrived",
        JointHandOutcome::Blocked => "blocked",
    }
}

fn state_json(motion_id: u64, st: &HandState) -> Value {
    json!({
        "motion_id": motion_id,
        "joints": st.joints.iter().enumerate().map(|(i, j)| json!({
            "joint": i + 1,
            "target_rad": j.target_rad,
            "shaft_rad": j.angle_rad,
            "outcome": outcome_name(j.outcome),
        })).collect::<Vec<_>>(),
    })
}

/// Checks the request against the limits and the arm's state; the motion
/// to post, or the refusal in words.
fn check(gate: &HandGate, status: &StatusOut, req: &HandRequest) -> Result<HandMotion, String> {
    let joints = gate.hand.joint_count();
    if req.q_rad.len() != joints {
        return Err(format!(
            "q_rad has {} values; the arm has {joints} joints",
            req.q_rad.len()
        ));
    }
    let mut targets = Vec::with_capacity(joints);
    for (i, &q) in req.q_rad.iter().enumerate() {
        let n = i + 1;
        let (lo, hi) = (gate.lower_rad[i], gate.upper_rad[i]);
        if !(q.is_finite() && q >= lo && q <= hi) {
            return Err(format!(
                "q{n} = {q} rad is outside its limits [{lo:.4}, {hi:.4}] rad (arm configuration)"
            ));
        }
        let view = status.joints.iter().find(|j| usize::from(j.joint) == n);
        let Some(angle) = view.and_then(|v| v.angle_rad) else {
            return Err(format!("joint {n} reports no angle; run navi status"));
        };
        if ((q - angle) / RAD_PER_COUNT).abs() <= STILL_COUNTS {
            // Already there: the hand leaves this joint alone.
            targets.push(None);
            continue;
        }
        let mode = view.and_then(|v| v.mode.as_deref()).unwrap_or("unknown");
        if mode != "passive" {
            return Err(format!(
                "joint {n} is {mode}: its brake or clutch holds it and a hand cannot move it; run navi mode passive first"
            ));
        }
        targets.push(Some(q));
    }
    Ok(HandMotion {
        targets_rad: targets,
        speed_rad_s: req.speed_rad_s.unwrap_or(DEFAULT_HAND_SPEED_RAD_S),
        tremor: Tremor {
            amplitude_rad: req.tremor_rad.unwrap_or(0.0),
            frequency_hz: req
                .tremor_hz
                .unwrap_or(navi_hil::arm::hand::TREMOR_HZ_DEFAULT),
            seed: req.seed.unwrap_or(0),
        },
    })
}

/// Answers one `hand` request on `tx` (from a thread of its own once the
/// motion is posted: the reply comes when the hand has let go).
pub(super) fn handle(
    gate: Option<&HandGate>,
    status: &StatusOut,
    req: HandRequest,
    id: Value,
    tx: Sender<String>,
) {
    let Some(gate) = gate else {
        let _ = tx.send(err_line(
            &id,
            "refused",
            "`hand` moves the joints of an emulated arm as a person would; this server drives a real arm: guide it by hand (navi mode passive)",
        ));
        return;
    };
    let motion = match check(gate, status, &req) {
        Ok(m) => m,
        Err(e) => {
            let _ = tx.send(err_line(&id, "refused", &e));
            return;
        }
    };
    // The slowest joint's ramp at the requested speed, or the physics' own
    // cap (1 rad/s by default, whichever is slower: take 0.1 rad/s as the floor).
    let travel = motion
        .targets_rad
        .iter()
        .enumerate()
        .filter_map(|(i, t)| {
            let angle = status
                .joints
                .iter()
                .find(|j| usize::from(j.joint) == i + 1)?
                .angle_rad?;
            Some((t.as_ref()? - angle).abs())
        })
        .fold(0.0, f64::max);
    let speed = motion.speed_rad_s.clamp(0.1, 1.0);
    let deadline = Duration::from_secs_f64(travel / speed) + WAIT_SLACK;
    let motion_id = match gate.hand.guide(motion) {
        Ok(n) => n,
        Err(e) => {
            let _ = tx.send(err_line(&id, "bad_request", &e.to_string()));
            return;
        }
    };
    let hand = gate.hand.clone();
    let spawned = std::thread::Builder::new()
        .name("navi-serve-hand".into())
        .spawn(move || {
            let t0 = Instant::now();
            let st = loop {
                let st = hand.state();
                if st.motion_id != motion_id {
                    let _ = tx.send(err_line(
                        &id,
                        "refused",
                        "another hand motion replaced this one",
                    ));
                    return;
                }
                if st.done() {
                    break st;
                }
                if t0.elapsed() > deadline {
                    hand.let_go();
                    let _ = tx.send(err_line(
                        &id,
                        "refused",
                        &format!(
                            "the hand did not arrive within {:.1} s; it let go where the joints were (run navi status)",
                            deadline.as_secs_f64()
                        ),
                    ));
                    return;
                }
                std::thread::sleep(POLL);
            };
            let blocked = st.blocked();
            if blocked.is_empty() {
                let _ = tx.send(ok_line(&id, state_json(motion_id, &st)));
            } else {
                let _ = tx.send(err_line(
                    &id,
                    "refused",
                    &format!(
                        "joint(s) {blocked:?} did not follow the hand (brake or clutch holding) and stayed where they were; run navi mode passive"
                    ),
                ));
            }
        });
    if spawned.is_err() {
        gate.hand.let_go();
    }
}
