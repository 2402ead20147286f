//! A simulated hand on the emulated arm: a person guiding the free joints
//! of a passive arm (brake and clutch released, driver off), the way the
//! touch-probe registration of the thesis (5.2, strategy I) is done.
//!
//! A [`SimHand`] is a handle shared between the arm loop and whoever
//! scripts the hand (the arm server, a test). [`SimHand::guide`] posts a
//! motion (joint targets, a speed, a tremor); the arm loop picks it up at
//! its next pump period and, per joint, installs a scripted hand in the
//! joint's physics ([`crate::physics::HandAction::Angle`]). The physics
//! decides what moves: a joint whose brake or clutch holds against the
//! hand's force stays where it is (the encoder follows the shaft, so it
//! reads what the shaft does), a free joint follows.
//!
//! Hand model (stated, not measured):
//! - the hand's set point moves from where the joint was when the motion
//!   was picked up to the target at `speed_rad_s` (a straight ramp per
//!   joint; the physics caps the shaft at the joint's `hand_speed_rad_s`,
//!   1 rad/s by default);
//! - tremor: `amplitude_rad * sin(2 pi frequency_hz t + phase_j)` added to
//!   the set point of joint j, the phase drawn from the seed of the motion,
//!   so a run is repeatable. Physiological tremor is 8-12 Hz;
//!   [`TREMOR_HZ_DEFAULT`] is 9 Hz;
//! - once the ramp is over and the joint is within the tremor amplitude
//!   (plus [`ARRIVED_TOLERANCE_RAD`]) of its target, the hand holds for
//!   [`HOLD_MS`] and lets go: the joint then stays where the tremor left
//!   it (a passive arm with nobody pushing does not move). That final
//!   offset is the hand's placing error;
//! - a joint that has not moved [`BLOCKED_MIN_TRAVEL_RAD`] after
//!   [`BLOCKED_AFTER_MS`] while it should have, or that is not at its
//!   target [`LATE_MS`] after its ramp ended, is *blocked* (a locked brake
//!   or clutch, a joint in active mode): the hand lets go of it.

use std::f64::consts::TAU;
use std::fmt;
use std::sync::{Arc, Mutex, MutexGuard};

use crate::physics::{HandAction, JointPhysics};
use crate::rng::Rng64;

/// Slowest hand motion accepted, rad/s.
pub const MIN_SPEED_RAD_S: f64 = 1e-3;
/// Fastest hand motion accepted, rad/s (the physics caps the shaft at the
/// joint's own `hand_speed_rad_s` anyway).
pub const MAX_SPEED_RAD_S: f64 = 2.0;
/// Largest tremor amplitude accepted, rad (0.01 rad is 5 mm at 0.5 m: a
/// shaking hand, far beyond a steady one).
pub const MAX_TREMOR_RAD: f64 = 0.01;
/// Default tremor frequency, Hz (physiological tremor is 8-12 Hz).
pub const TREMOR_HZ_DEFAULT: f64 = 9.0;
/// How close (beyond the tremor amplitude) a joint must come to count as
/// arrived, rad.
pub const ARRIVED_TOLERANCE_RAD: f64 = 1e-6;
/// How long the hand holds a joint at its target before letting go, ms.
pub const HOLD_MS: u64 = 50;
/// A joint that should move but has moved less than this ...
pub const BLOCKED_MIN_TRAVEL_RAD: f64 = 1e-4;
/// ... this long after the motion started is blocked, ms.
pub const BLOCKED_AFTER_MS: u64 = 50;
/// A joint still away from its target this long after its ramp ended is
/// blocked, ms.
pub const LATE_MS: u64 = 500;

/// How the hand shakes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tremor {
    /// Peak amplitude per joint, rad (0: a steady hand).
    pub amplitude_rad: f64,
    /// Frequency, Hz.
    pub frequency_hz: f64,
    /// Seed of the per-joint phases.
    pub seed: u64,
}

impl Tremor {
    /// A steady hand.
    pub const NONE: Self = Self {
        amplitude_rad: 0.0,
        frequency_hz: TREMOR_HZ_DEFAULT,
        seed: 0,
    };
}

impl Default for Tremor {
    fn default() -> Self {
        Self::NONE
    }
}

/// One hand motion: per joint a target angle (None: the hand leaves that
/// joint alone).
#[derive(Debug, Clone, PartialEq)]
pub struct HandMotion {
    /// Target per joint, rad (index = joint, 0-based).
    pub targets_rad: Vec<Option<f64>>,
    /// Speed of the hand's set point, rad/s.
    pub speed_rad_s: f64,
    /// Tremor.
    pub tremor: Tremor,
}

/// Why a hand motion was refused (nothing changed).
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub enum HandError {
    /// More or fewer targets than the arm has joints.
    JointCount {
        /// Targets given.
        given: usize,
        /// Joints of the arm.
        joints: usize,
    },
    /// A target is not a finite number.
    NonFinite {
        /// Joint, 1-based.
        joint: usize,
    },
    /// Speed outside [`MIN_SPEED_RAD_S`]..=[`MAX_SPEED_RAD_S`].
    Speed {
        /// Given, rad/s.
        speed_rad_s: f64,
    },
    /// Tremor amplitude outside 0..=[`MAX_TREMOR_RAD`], or a frequency
    /// that is not positive and finite.
    Tremor {
        /// Given amplitude, rad.
        amplitude_rad: f64,
        /// Given frequency, Hz.
        frequency_hz: f64,
    },
}

impl fmt::Display for HandError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::JointCount { given, joints } => write!(
                f,
                "{given} hand targets for an arm of {joints} joints: give one per joint"
            ),
            Self::NonFinite { joint } => {
                write!(f, "hand target of joint {joint} is not a finite number")
            }
            Self::Speed { speed_rad_s } => write!(
                f,
                "hand speed {speed_rad_s} rad/s is outside {MIN_SPEED_RAD_S}..={MAX_SPEED_RAD_S} rad/s"
            ),
            Self::Tremor {
                amplitude_rad,
                frequency_hz,
            } => write!(
                f,
                "tremor {amplitude_rad} rad at {frequency_hz} Hz: the amplitude must be in 0..={MAX_TREMOR_RAD} rad and the frequency positive"
            ),
        }
    }
}

impl std::error::Error for HandError {}

/// Where one joint's hand motion stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JointHandOutcome {
    /// The hand is not on this joint (never was, or left it alone).
    Idle,
    /// Posted, not yet picked up by the arm loop.
    Pending,
    /// The hand is moving the joint.
    Moving,
    /// The joint reached its target; the hand let go.
    Arrived,
    /// The joint did not follow (brake or clutch holding); the hand let go.
    Blocked,
}

/// One joint as the hand sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointHandState {
    /// Target of the last motion, rad (None: left alone).
    pub target_rad: Option<f64>,
    /// True shaft angle at the last pump, rad.
    pub angle_rad: f64,
    /// Outcome.
    pub outcome: JointHandOutcome,
}

/// The hand's state.
#[derive(Debug, Clone, PartialEq)]
pub struct HandState {
    /// Number of the last motion posted (0: none yet).
    pub motion_id: u64,
    /// Emulated time of the last pump, ns.
    pub now_ns: u64,
    /// Per joint.
    pub joints: Vec<JointHandState>,
}

impl HandState {
    /// Whether every joint's motion is over (arrived, blocked or idle).
    pub fn done(&self) -> bool {
        self.joints.iter().all(|j| {
            !matches!(
                j.outcome,
                JointHandOutcome::Pending | JointHandOutcome::Moving
            )
        })
    }

    /// Joints (1-based) that did not follow.
    pub fn blocked(&self) -> Vec<usize> {
        self.joints
            .iter()
            .enumerate()
            .filter(|(_, j)| j.outcome == JointHandOutcome::Blocked)
            .map(|(i, _)| i + 1)
            .collect()
    }
}

/// One joint's running motion (arm-loop side).
#[derive(Debug, Clone, Copy)]
struct Guide {
    start_rad: f64,
    target_rad: f64,
    speed_rad_s: f64,
    amplitude_rad: f64,
    frequency_hz: f64,
    phase_rad: f64,
    started_ns: u64,
    /// When the joint was first seen within tolerance after the ramp.
    arrived_ns: Option<u64>,
}

impl Guide {
    fn ramp_end_ns(&self) -> u64 {
        let s = (self.target_rad - self.start_rad).abs() / self.speed_rad_s;
        self.started_ns + (s * 1e9) as u64
    }

    /// The hand's set point at `now_ns`.
    fn set_point(&self, now_ns: u64) -> f64 {
        let t = now_ns.saturating_sub(self.started_ns) as f64 * 1e-9;
        let d = self.target_rad - self.start_rad;
        let ramp = self.start_rad + d.clamp(-self.speed_rad_s * t, self.speed_rad_s * t);
        ramp + self.amplitude_rad * (TAU * self.frequency_hz * t + self.phase_rad).sin()
    }
}

#[derive(Debug)]
struct Board {
    motion_id: u64,
    /// Posted, not yet picked up.
    pending: Option<HandMotion>,
    /// Per joint: the running motion.
    guides: Vec<Option<Guide>>,
    state: HandState,
}

/// Handle to the simulated hand of one emulated arm (cheap to clone; every
/// clone is the same hand).
#[derive(Debug, Clone)]
pub struct SimHand {
    board: Arc<Mutex<Board>>,
}

impl SimHand {
    pub(crate) fn new(joints: usize) -> Self {
        Self {
            board: Arc::new(Mutex::new(Board {
                motion_id: 0,
                pending: None,
                guides: vec![None; joints],
                state: HandState {
                    motion_id: 0,
                    now_ns: 0,
                    joints: vec![
                        JointHandState {
                            target_rad: None,
                            angle_rad: 0.0,
                            outcome: JointHandOutcome::Idle,
                        };
                        joints
                    ],
                },
            })),
        }
    }

    fn lock(&self) -> MutexGuard<'_, Board> {
        // A poisoned lock only means a scripting thread panicked; the board
        // is plain data and still consistent.
        self.board.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Number of joints the hand can reach.
    pub fn joint_count(&self) -> usize {
        self.lock().guides.len()
    }

    /// Posts a motion (replacing one still running); returns its number.
    /// Checked first: a refused motion changes nothing.
    pub fn guide(&self, motion: HandMotion) -> Result<u64, HandError> {
        let mut b = self.lock();
        let joints = b.guides.len();
        if motion.targets_rad.len() != joints {
            return Err(HandError::JointCount {
                given: motion.targets_rad.len(),
                joints,
            });
        }
        if let Some(j) = motion
            .targets_rad
            .iter()
            .position(|t| t.is_some_and(|v| !v.is_finite()))
        {
            return Err(HandError::NonFinite { joint: j + 1 });
        }
        let s = motion.speed_rad_s;
        if !(s.is_finite() && (MIN_SPEED_RAD_S..=MAX_SPEED_RAD_S).contains(&s)) {
            return Err(HandError::Speed { speed_rad_s: s });
        }
        let t = motion.tremor;
        if !(t.amplitude_rad.is_finite()
            && (0.0..=MAX_TREMOR_RAD).contains(&t.amplitude_rad)
            && t.frequency_hz.is_finite()
            && t.frequency_hz > 0.0)
        {
            return Err(HandError::Tremor {
                amplitude_rad: t.amplitude_rad,
                frequency_hz: t.frequency_hz,
            });
        }
        b.motion_id += 1;
        let id = b.motion_id;
        b.state.motion_id = id;
        for (st, target) in b.state.joints.iter_mut().zip(&motion.targets_rad) {
            st.target_rad = *target;
            st.outcome = if target.is_some() {
                JointHandOutcome::Pending
            } else {
                JointHandOutcome::Idle
            };
        }
        b.pending = Some(motion);
        Ok(id)
    }

    /// Lets go of every joint at the next pump (the joints stay where they are).
    pub fn let_go(&self) {
        let mut b = self.lock();
        b.pending = Some(HandMotion {
            targets_rad: vec![None; b.guides.len()],
            speed_rad_s: 1.0,
            tremor: Tremor::NONE,
        });
        for st in &mut b.state.joints {
            st.outcome = JointHandOutcome::Idle;
        }
    }

    /// The hand's state as of the last pump.
    pub fn state(&self) -> HandState {
        self.lock().state.clone()
    }

    /// Arm-loop side: picks up a posted motion, advances the running ones,
    /// lets go of joints that arrived or are blocked. Called by the arm loop
    /// every pump period with every joint's physics.
    pub(crate) fn pump<'a>(
        &self,
        now_ns: u64,
        physics: impl Iterator<Item = &'a mut JointPhysics>,
    ) {
        let mut b = self.lock();
        let b = &mut *b;
        let pending = b.pending.take();
        b.state.now_ns = now_ns;
        for (i, phys) in physics.enumerate() {
            let (Some(guide), Some(st)) = (b.guides.get_mut(i), b.state.joints.get_mut(i)) else {
                continue;
            };
            let angle = phys.angle_rad();
            st.angle_rad = angle;
            if let Some(m) = &pending {
                *guide = m.targets_rad.get(i).copied().flatten().map(|target_rad| {
                    let phase_rad = TAU
                        * (Rng64::new(m.tremor.seed).fork(i as u64).next_u64() as f64
                            / u64::MAX as f64);
                    Guide {
                        start_rad: angle,
                        target_rad,
                        speed_rad_s: m.speed_rad_s,
                        amplitude_rad: m.tremor.amplitude_rad,
                        frequency_hz: m.tremor.frequency_hz,
                        phase_rad,
                        started_ns: now_ns,
                        arrived_ns: None,
                    }
                });
                match guide {
                    Some(g) => {
                        let g = *g;
                        phys.set_hand(Some(Box::new(move |t| {
                            Some(HandAction::Angle(g.set_point(t)))
                        })));
                        st.outcome = JointHandOutcome::Moving;
                    }
                    None => {
                        phys.set_hand(None);
                        if st.outcome != JointHandOutcome::Idle {
                            st.outcome = JointHandOutcome::Idle;
                        }
                    }
                }
                continue;
            }
            let Some(g) = guide.as_mut() else {
                continue;
            };
            let tolerance = g.amplitude_rad + ARRIVED_TOLERANCE_RAD;
            let ramp_over = now_ns >= g.ramp_end_ns();
            let at_target = (angle - g.target_rad).abs() <= tolerance;
            let should_move = (g.target_rad - g.start_rad).abs() > tolerance;
            let elapsed_ns = now_ns.saturating_sub(g.started_ns);
            let stuck = should_move
                && elapsed_ns >= BLOCKED_AFTER_MS * 1_000_000
                && (angle - g.start_rad).abs() < BLOCKED_MIN_TRAVEL_RAD;
            let late = ramp_over && !at_target && now_ns >= g.ramp_end_ns() + LATE_MS * 1_000_000;
            if stuck || late {
                phys.set_hand(None);
                *guide = None;
                st.outcome = JointHandOutcome::Blocked;
                continue;
            }
            if ramp_over && at_target {
                let since = *g.arrived_ns.get_or_insert(now_ns);
                if now_ns >= since + HOLD_MS * 1_000_000 {
                    phys.set_hand(None);
                    *guide = None;
                    st.outcome = JointHandOutcome::Arrived;
                }
            }
        }
    }
}
