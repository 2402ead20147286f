//! Synchronised motion: PREPARE_MOVE to every joint, check every answer,
//! one START general call, READ_STATUS to confirm every joint started
//! (re-sending START, which joints that already started ignore, if one
//! missed it), then wait for every joint's latched `moving` bit to drop.
//!
//! One state enum, one transition function ([`Motion::on_event`]), the
//! only writer of the state. The bus work is asked for as [`Step`]s and the
//! master feeds their outcomes back as events.

use navi_protocol::i2c::{
    CommandResult, FaultCode, GeneralCall, JointCommand, JointReply, JointState, RejectReason,
};
use navi_protocol::link::{ArmSample, ErrorCode};
use navi_protocol::MAX_JOINTS;

use crate::bus::BusFailure;

/// Master-side fault: a joint stopped answering on the bus (kept as an
/// alias of the protocol's name for existing users).
pub const FAULT_NOT_ANSWERING: FaultCode = FaultCode::JointNotAnswering;
/// Master-side fault: a move outlasted [`MovePlan::timeout_us`].
pub const FAULT_MOVE_TIMEOUT: FaultCode = FaultCode::MoveTimeout;
/// Master-side fault: a joint never left `Prepared` after every START retry.
pub const FAULT_START_LOST: FaultCode = FaultCode::StartLost;

/// One unit of bus work between two cycles.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Step {
    /// Write `cmd` to joint `joint` and read its reply.
    Command {
        /// Joint index.
        joint: u8,
        /// Command.
        cmd: JointCommand,
    },
    /// One general call.
    General(GeneralCall),
}

/// Outcome of a [`Step`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StepOutcome {
    /// Reply of a command step.
    Command(Result<JointReply, BusFailure>),
    /// Result of a general-call step.
    General(Result<(), BusFailure>),
}

/// A move as the host asked for it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MovePlan {
    /// `seq` of the host's `Move` (its reply goes there).
    pub seq: u16,
    /// Move id.
    pub move_id: u8,
    /// Shared duration, ms.
    pub duration_ms: u16,
    /// Target per joint, counts.
    pub targets_counts: [u16; MAX_JOINTS],
    /// Joints in the move (all configured joints).
    pub joint_count: u8,
}

impl MovePlan {
    /// Longest the master waits for the joints to finish once every joint
    /// started, us: twice the duration (a joint may stretch a ramp it could
    /// not fit) plus 1 s of settling. After it the master sends STOP and
    /// reports [`FaultCode::MoveTimeout`] for the first joint still moving.
    pub const fn timeout_us(&self) -> u64 {
        self.duration_ms as u64 * 2_000 + 1_000_000
    }
}

/// Motion states.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MotionState {
    /// No move.
    Idle,
    /// PREPARE_MOVE to joint `next` is due.
    Preparing {
        /// The move.
        plan: MovePlan,
        /// Next joint to prepare.
        next: u8,
    },
    /// Every joint accepted; the START general call is due.
    Starting {
        /// The move.
        plan: MovePlan,
        /// STARTs sent so far.
        starts: u8,
    },
    /// START sent; confirming every joint started: from the `moving` bit
    /// of the first sample latched after START, then READ_STATUS of each
    /// joint that sample did not confirm (a short move may already be over).
    Verifying {
        /// The move.
        plan: MovePlan,
        /// STARTs sent so far.
        starts: u8,
        /// A sample latched after the last START was seen.
        sampled: bool,
        /// Joints known to have started (bit per joint).
        confirmed: u8,
        /// Joints before this one are checked.
        next: u8,
        /// First joint found still `Prepared` (missed the START).
        missed: Option<u8>,
    },
    /// Every joint started; waiting for their `moving` bits to clear.
    Moving {
        /// The move.
        plan: MovePlan,
        /// Give up (STOP, fault) at this master time, us.
        deadline_us: u64,
    },
}

/// Inputs of the transition function.
#[derive(Clone, Copy, Debug)]
pub enum MotionEvent<'a> {
    /// The host asked for a move (the master checked it is Idle).
    Begin(MovePlan),
    /// The step this machine asked for finished.
    Step(StepOutcome),
    /// A full-state cycle finished.
    Sample(&'a ArmSample),
    /// Stop everything (host STOP/ESTOP, watchdog, a lost joint elsewhere);
    /// a pending `Move` is answered `Error { code, joint, detail }`.
    Abort {
        /// Error code for the pending request.
        code: ErrorCode,
        /// Joint concerned.
        joint: Option<u8>,
        /// Detail number.
        detail: i32,
    },
}

/// What the master must do after a transition.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct MotionOutput {
    /// Reply `Ack` to this request seq.
    pub ack: Option<u16>,
    /// Reply `Error { code, joint, detail }` to this request seq.
    pub error: Option<(u16, ErrorCode, Option<u8>, i32)>,
    /// Tell the host every joint finished this move.
    pub done: Option<u8>,
    /// Report this joint fault to the host.
    pub fault: Option<(u8, FaultCode)>,
    /// This joint stopped answering (mark it lost).
    pub lost: Option<u8>,
    /// Send the STOP general call now.
    pub stop: bool,
}

/// The motion state machine.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Motion {
    state: MotionState,
    retries: u8,
}

impl Motion {
    /// Idle machine; `retries` bounds START re-sends.
    pub const fn new(retries: u8) -> Self {
        Self {
            state: MotionState::Idle,
            retries,
        }
    }

    /// Current state.
    pub const fn state(&self) -> &MotionState {
        &self.state
    }

    /// Whether a move is being prepared, started or executed.
    pub const fn busy(&self) -> bool {
        !matches!(self.state, MotionState::Idle)
    }

    /// `seq` of a `Move` request not answered yet.
    pub fn pending_seq(&self) -> Option<u16> {
        match self.state {
            MotionState::Preparing { plan, .. }
            | MotionState::Starting { plan, .. }
            | MotionState::Verifying { plan, .. } => Some(plan.seq),
            MotionState::Idle | MotionState::Moving { .. } => None,
        }
    }

    /// The bus step this machine needs next, if any.
    pub fn next_step(&self) -> Option<Step> {
        match self.state {
            MotionState::Preparing { plan, next } => {
                let target = plan.targets_counts.get(usize::from(next)).copied()?;
                Some(Step::Command {
                    joint: next,
                    cmd: JointCommand::PrepareMove {
                        target_counts: target,
                        duration_ms: plan.duration_ms,
                        move_id: plan.move_id,
                    },
                })
            }
            MotionState::Starting { plan, .. } => Some(Step::General(GeneralCall::Start {
                move_id: plan.move_id,
            })),
            MotionState::Verifying {
                plan,
                sampled: true,
                confirmed,
                next,
                ..
            } => unconfirmed_from(plan.joint_count, confirmed, next).map(|joint| Step::Command {
                joint,
                cmd: JointCommand::ReadStatus,
            }),
            MotionState::Verifying { .. } => None,
            MotionState::Idle | MotionState::Moving { .. } => None,
        }
    }

    fn set_state(&mut self, next: MotionState) {
        #[cfg(feature = "defmt")]
        defmt::debug!(
            "motion {} => {}",
            state_name(&self.state),
            state_name(&next)
        );
        self.state = next;
    }

    /// The transition function: the only writer of the state.
    pub fn on_event(&mut self, event: MotionEvent<'_>, now_us: u64) -> MotionOutput {
        let mut out = MotionOutput::default();
        let next = match (self.state, event) {
            // A new move starts with joint 0 (the master checked we are Idle).
            (MotionState::Idle, MotionEvent::Begin(plan)) => {
                if plan.joint_count == 0 {
                    out.ack = Some(plan.seq);
                    out.done = Some(plan.move_id);
                    MotionState::Idle
                } else {
                    MotionState::Preparing { plan, next: 0 }
                }
            }
            // PREPARE_MOVE answered: Accepted or Duplicate (a retry after a
            // lost reply) both mean "prepared"; go on or start.
            (MotionState::Preparing { plan, next }, MotionEvent::Step(StepOutcome::Command(r))) => {
                match r {
                    Ok(JointReply::Command(reply)) => match reply.result {
                        CommandResult::Accepted | CommandResult::Duplicate => {
                            if next + 1 >= plan.joint_count {
                                MotionState::Starting { plan, starts: 0 }
                            } else {
                                MotionState::Preparing {
                                    plan,
                                    next: next + 1,
                                }
                            }
                        }
                        // A refusal changes nothing: START is never sent,
                        // and the joints that already accepted drop their
                        // prepared move on STOP (Prepared -> Active, no
                        // fault latched, nothing moves; no ESTOP). The host
                        // learns which joint and why.
                        CommandResult::Rejected { reason, detail } => {
                            out.error = Some((
                                plan.seq,
                                ErrorCode::JointRejected(reason),
                                Some(next),
                                i32::from(detail),
                            ));
                            out.stop = next > 0;
                            MotionState::Idle
                        }
                    },
                    Ok(_) => {
                        out.error = Some((plan.seq, ErrorCode::BusError, Some(next), 0));
                        out.stop = next > 0;
                        MotionState::Idle
                    }
                    Err(f) => {
                        lost(&mut out, plan.seq, next, f);
                        MotionState::Idle
                    }
                }
            }
            // START sent (or failed after retries: no joint acknowledged it,
            // which the status check below also catches).
            (
                MotionState::Starting { plan, starts },
                MotionEvent::Step(StepOutcome::General(r)),
            ) => match r {
                Ok(()) => MotionState::Verifying {
                    plan,
                    starts: starts.saturating_add(1),
                    sampled: false,
                    confirmed: 0,
                    next: 0,
                    missed: None,
                },
                Err(f) => {
                    out.error = Some((plan.seq, ErrorCode::BusError, None, i32::from(f.attempts)));
                    out.stop = true;
                    MotionState::Idle
                }
            },
            // The first sample after START confirms every joint whose
            // `moving` bit is set.
            (
                MotionState::Verifying {
                    plan,
                    starts,
                    sampled: false,
                    confirmed,
                    next,
                    missed,
                },
                MotionEvent::Sample(sample),
            ) => {
                let mut confirmed = confirmed;
                for (j, st) in sample
                    .status
                    .iter()
                    .enumerate()
                    .take(usize::from(plan.joint_count))
                {
                    if st.moving() {
                        confirmed |= 1 << j;
                    }
                }
                self.verify_next(plan, starts, confirmed, next, missed, &mut out, now_us)
            }
            // READ_STATUS of an unconfirmed joint.
            (
                MotionState::Verifying {
                    plan,
                    starts,
                    sampled: true,
                    confirmed,
                    next,
                    missed,
                },
                MotionEvent::Step(StepOutcome::Command(r)),
            ) => {
                let Some(joint) = unconfirmed_from(plan.joint_count, confirmed, next) else {
                    self.set_state(self.state);
                    return out;
                };
                let status = match r {
                    Ok(JointReply::Status(s)) => s,
                    Ok(_) => {
                        out.error = Some((plan.seq, ErrorCode::BusError, Some(joint), 0));
                        out.stop = true;
                        self.set_state(MotionState::Idle);
                        return out;
                    }
                    Err(f) => {
                        lost(&mut out, plan.seq, joint, f);
                        self.set_state(MotionState::Idle);
                        return out;
                    }
                };
                let ours = status.move_id == plan.move_id;
                let mut confirmed = confirmed;
                let missed = match status.state {
                    // Still waiting for START: it missed the general call
                    // (e.g. a corrupted PEC at that joint only).
                    JointState::Prepared if ours => missed.or(Some(joint)),
                    JointState::Faulted => {
                        out.error = Some((
                            plan.seq,
                            ErrorCode::Faulted,
                            Some(joint),
                            i32::from(status.fault.code()),
                        ));
                        out.fault = Some((joint, status.fault));
                        out.stop = true;
                        self.set_state(MotionState::Idle);
                        return out;
                    }
                    // Moving, Stopping, or already done with our move.
                    _ if ours => {
                        confirmed |= 1 << joint;
                        missed
                    }
                    // The joint holds another move: it lost ours somehow.
                    _ => {
                        out.error = Some((
                            plan.seq,
                            ErrorCode::JointRejected(RejectReason::NotPrepared),
                            Some(joint),
                            i32::from(status.move_id),
                        ));
                        out.stop = true;
                        self.set_state(MotionState::Idle);
                        return out;
                    }
                };
                self.verify_next(plan, starts, confirmed, joint + 1, missed, &mut out, now_us)
            }
            // Samples while moving: done when no joint of the move is moving;
            // a latched fault or an expired deadline stops the arm.
            (MotionState::Moving { plan, deadline_us }, MotionEvent::Sample(sample)) => {
                let n = usize::from(plan.joint_count).min(MAX_JOINTS);
                let statuses = sample.status.get(..n).unwrap_or(&[]);
                if statuses.iter().any(|s| s.fault()) {
                    // The master probes the joint for its fault code itself.
                    out.stop = true;
                    MotionState::Idle
                } else if statuses.iter().all(|s| !s.moving()) {
                    out.done = Some(plan.move_id);
                    MotionState::Idle
                } else if now_us >= deadline_us {
                    let j = statuses.iter().position(|s| s.moving()).unwrap_or(0) as u8;
                    out.fault = Some((j, FaultCode::MoveTimeout));
                    out.stop = true;
                    MotionState::Idle
                } else {
                    self.state
                }
            }
            // Abort: answer a pending Move request, stop the joints.
            (MotionState::Idle, MotionEvent::Abort { .. }) => MotionState::Idle,
            (
                state,
                MotionEvent::Abort {
                    code,
                    joint,
                    detail,
                },
            ) => {
                if let Some(seq) = self.pending_seq() {
                    out.error = Some((seq, code, joint, detail));
                }
                out.stop = !matches!(state, MotionState::Preparing { .. });
                MotionState::Idle
            }
            // Samples in other states, and events that do not belong to the
            // current state (a stale step outcome): ignore.
            (state, _) => state,
        };
        self.set_state(next);
        out
    }
}

impl Motion {
    /// After a verification event: check the next unconfirmed joint, or
    /// decide (all started: Ack and Moving; one missed START: re-send it,
    /// at most `retries` times; then give up and stop).
    #[allow(clippy::too_many_arguments)]
    fn verify_next(
        &self,
        plan: MovePlan,
        starts: u8,
        confirmed: u8,
        next: u8,
        missed: Option<u8>,
        out: &mut MotionOutput,
        now_us: u64,
    ) -> MotionState {
        if unconfirmed_from(plan.joint_count, confirmed, next).is_some() {
            return MotionState::Verifying {
                plan,
                starts,
                sampled: true,
                confirmed,
                next,
                missed,
            };
        }
        match missed {
            None => {
                out.ack = Some(plan.seq);
                MotionState::Moving {
                    plan,
                    deadline_us: now_us.saturating_add(plan.timeout_us()),
                }
            }
            // Re-send START: joints that started ignore it.
            Some(_) if starts <= self.retries => MotionState::Starting { plan, starts },
            Some(joint) => {
                out.error = Some((
                    plan.seq,
                    ErrorCode::BusError,
                    Some(joint),
                    i32::from(starts),
                ));
                out.fault = Some((joint, FaultCode::StartLost));
                out.stop = true;
                MotionState::Idle
            }
        }
    }
}

/// First joint at or after `from` not in `confirmed`.
fn unconfirmed_from(count: u8, confirmed: u8, from: u8) -> Option<u8> {
    (from..count.min(MAX_JOINTS as u8)).find(|j| confirmed & (1 << j) == 0)
}

/// A joint failed every retry during a move.
fn lost(out: &mut MotionOutput, seq: u16, joint: u8, f: BusFailure) {
    out.error = Some((seq, ErrorCode::BusError, Some(joint), i32::from(f.attempts)));
    out.lost = Some(joint);
    out.stop = true;
}

#[cfg(feature = "defmt")]
fn state_name(s: &MotionState) -> &'static str {
    match s {
        MotionState::Idle => "Idle",
        MotionState::Preparing { .. } => "Preparing",
        MotionState::Starting { .. } => "Starting",
        MotionState::Verifying { .. } => "Verifying",
        MotionState::Moving { .. } => "Moving",
    }
}
