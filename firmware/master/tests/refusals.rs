//! A refused command changes nothing (issue 9 #1, #3, #6): a joint that
//! refuses PREPARE_MOVE or SET_MODE leaves every joint in the mode it had,
//! a SET_MODE re-sent after a lost reply is done (not Busy, not ESTOP), and
//! a move or mode change blocked by a faulted or missing joint is refused
//! at once, naming the joint and its fault. ESTOP stays for real faults
//! (a joint that stops answering in the middle of a mode change).

mod common;

use common::{Inject, LogEntry, Rig};
use navi_master::MotionState;
use navi_protocol::i2c::{
    opcode, FaultCode, GeneralCall, JointMode, JointState, RejectReason, JOINT_BASE_ADDR,
};
use navi_protocol::link::{ErrorCode, HostToMaster, JointSel, MasterToHost};

fn move_msg(move_id: u8, duration_ms: u16) -> HostToMaster {
    HostToMaster::Move {
        move_id,
        duration_ms,
        targets_counts: heapless::Vec::from_slice(&[100, 200, 300, 400, 500, 600])
            .expect("6 targets"),
    }
}

fn set_mode_all(mode: JointMode) -> HostToMaster {
    HostToMaster::SetMode {
        joint: JointSel::All,
        mode,
    }
}

fn estops(rig: &Rig) -> usize {
    rig.bus.count_general(|g| *g == GeneralCall::Estop)
}

fn set_mode_writes(rig: &Rig, from: usize) -> usize {
    rig.bus.log[from..]
        .iter()
        .filter(|e| matches!(e, LogEntry::Write { bytes, .. } if bytes[0] == opcode::SET_MODE))
        .count()
}

/// Every joint takes `mode_transition_ms` to change mode (like a brake
/// moving), as the real joints do.
fn slow_rig(mode_transition_ms: u64, duplicate_same_mode: bool) -> Rig {
    let mut rig = Rig::new(6);
    for j in &mut rig.bus.joints {
        j.mode_transition_ms = mode_transition_ms;
        j.duplicate_same_mode = duplicate_same_mode;
    }
    rig.connect();
    rig
}

fn go_active(rig: &mut Rig) {
    let seq = rig.send(set_mode_all(JointMode::Active));
    rig.run_with_heartbeat(100_000, 20_000);
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Ack { reply_to: seq }]
    );
    assert!(rig.bus.joints.iter().all(|j| j.state == JointState::Active));
}

#[test]
fn set_mode_retried_after_a_lost_reply_and_answered_busy_is_done_not_estop() {
    // Old joint firmware: a repeat during the transition answers Busy.
    let mut rig = slow_rig(40, false);
    rig.bus.inject.push_back(Inject::CorruptReply {
        addr: JOINT_BASE_ADDR + 2,
    });
    let seq = rig.send(set_mode_all(JointMode::Active));
    rig.run_with_heartbeat(100_000, 20_000);
    assert!(rig.bus.inject.is_empty(), "the reply was lost");
    assert_eq!(rig.bus.joints[2].set_modes_received, 2, "SET_MODE re-sent");
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Ack { reply_to: seq }]
    );
    assert_eq!(estops(&rig), 0, "a lost reply is not a fault");
    for j in &rig.bus.joints {
        assert_eq!(j.state, JointState::Active, "joint {}", j.index);
        assert_eq!(j.fault, FaultCode::None);
    }
}

#[test]
fn set_mode_whose_last_byte_was_naked_after_the_joint_took_it_is_done() {
    // `--fault bus-nak`: the PEC byte is NAKed on the wire, the joint has
    // the whole frame and starts the transition (longer than the master's
    // busy wait); the repeat answers Busy (old firmware).
    let mut rig = slow_rig(150, false);
    rig.bus.inject.push_back(Inject::NakAfterWrite {
        addr: JOINT_BASE_ADDR,
    });
    let seq = rig.send(set_mode_all(JointMode::Active));
    rig.run_with_heartbeat(200_000, 20_000);
    assert!(rig.bus.inject.is_empty());
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Ack { reply_to: seq }]
    );
    assert_eq!(estops(&rig), 0);
    assert!(rig.bus.joints.iter().all(|j| j.state == JointState::Active));
}

#[test]
fn set_mode_retried_after_a_lost_reply_and_answered_duplicate_is_done() {
    // Fixed joint firmware: the mode already under way answers Duplicate.
    let mut rig = slow_rig(40, true);
    rig.bus.inject.push_back(Inject::CorruptReply {
        addr: JOINT_BASE_ADDR + 4,
    });
    let seq = rig.send(set_mode_all(JointMode::Passive));
    rig.run_with_heartbeat(100_000, 20_000);
    assert_eq!(rig.bus.joints[4].set_modes_received, 2);
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Ack { reply_to: seq }]
    );
    assert_eq!(estops(&rig), 0);
    assert!(rig
        .bus
        .joints
        .iter()
        .all(|j| j.state == JointState::Passive));
}

#[test]
fn a_set_mode_write_that_arrives_corrupted_is_re_sent_not_taken_for_a_refusal() {
    let mut rig = Rig::new(6);
    rig.connect();
    rig.bus.inject.push_back(Inject::CorruptWrite {
        addr: JOINT_BASE_ADDR + 3,
    });
    let seq = rig.send(set_mode_all(JointMode::Active));
    rig.run_with_heartbeat(20_000, 20_000);
    assert!(rig.bus.inject.is_empty());
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Ack { reply_to: seq }]
    );
    assert_eq!(estops(&rig), 0);
    assert!(rig.bus.joints.iter().all(|j| j.state == JointState::Active));
    assert_eq!(rig.master.stats().bus.failed_attempts, 1);
}

#[test]
fn lost_replies_never_stop_the_arm() {
    // Issue 9 #3 asks for 1 %; 5 % makes the test hit many repeats.
    for duplicate_same_mode in [false, true] {
        let mut rig = slow_rig(20, duplicate_same_mode);
        rig.bus.reply_loss_per_mille = 50;
        for round in 0..20 {
            let mode = if round % 2 == 0 {
                JointMode::Active
            } else {
                JointMode::Locked
            };
            let seq = rig.send(set_mode_all(mode));
            rig.run_with_heartbeat(60_000, 20_000);
            assert_eq!(
                rig.host.replies_to(seq),
                vec![MasterToHost::Ack { reply_to: seq }],
                "round {round} ({mode:?}), duplicate_same_mode {duplicate_same_mode}"
            );
        }
        assert!(rig.bus.replies_lost >= 3, "{} lost", rig.bus.replies_lost);
        assert_eq!(estops(&rig), 0);
        assert!(rig
            .bus
            .joints
            .iter()
            .all(|j| j.state == JointState::Locked && j.fault == FaultCode::None));
    }
}

#[test]
fn rejected_prepare_leaves_every_joint_in_the_mode_it_had() {
    for (reason, detail) in [
        (RejectReason::Infeasible, 108),
        (RejectReason::OutsideLimits, 1),
        (RejectReason::BadValue, 3),
    ] {
        let mut rig = Rig::new(6);
        rig.connect();
        go_active(&mut rig);
        rig.bus.joint(3).reject_prepare = Some((reason, detail));
        let seq = rig.send(move_msg(7, 300));
        rig.run_with_heartbeat(50_000, 20_000);
        assert_eq!(
            rig.host.replies_to(seq),
            vec![MasterToHost::Error {
                reply_to: seq,
                code: ErrorCode::JointRejected(reason),
                joint: Some(3),
                detail: i32::from(detail),
            }]
        );
        assert_eq!(estops(&rig), 0, "{reason:?}: no ESTOP");
        assert_eq!(
            rig.bus
                .count_general(|g| *g == GeneralCall::Start { move_id: 7 }),
            0
        );
        for j in &rig.bus.joints {
            // Joints 0..2 had accepted: they dropped the prepared move.
            assert_eq!(j.state, JointState::Active, "{reason:?}: joint {}", j.index);
            assert!(j.prepared.is_none(), "{reason:?}: joint {}", j.index);
            assert_eq!(j.fault, FaultCode::None);
            assert!(j.started.is_empty());
        }
        assert_eq!(*rig.master.motion_state(), MotionState::Idle);
        // Nothing latched: the next move runs.
        rig.bus.joint(3).reject_prepare = None;
        let again = rig.send(move_msg(8, 10));
        rig.run_with_heartbeat(50_000, 20_000);
        assert_eq!(
            rig.host.replies_to(again),
            vec![MasterToHost::Ack { reply_to: again }]
        );
    }
}

/// Latches `fault` in joint `j` and lets the master see it (fault bit in
/// the next sample, then its READ_STATUS probe).
fn fault_joint(rig: &mut Rig, j: usize, fault: FaultCode) {
    {
        let joint = rig.bus.joint(j);
        joint.state = JointState::Faulted;
        joint.fault = fault;
        joint.brake_locked = true;
        joint.clutch_locked = false;
    }
    rig.run_with_heartbeat(10_000, 20_000);
    assert!(rig.host.replies().iter().any(|m| matches!(
        m,
        MasterToHost::Fault { joint, code, .. } if usize::from(*joint) == j && *code == fault
    )));
}

#[test]
fn set_mode_active_with_a_faulted_joint_is_refused_before_the_bus() {
    let mut rig = Rig::new(6);
    rig.connect();
    fault_joint(&mut rig, 2, FaultCode::FollowingError);
    let log = rig.bus.log.len();
    let seq = rig.send(set_mode_all(JointMode::Active));
    rig.run_for(5_000);
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Error {
            reply_to: seq,
            code: ErrorCode::Faulted,
            joint: Some(2),
            detail: i32::from(FaultCode::FollowingError.code()),
        }]
    );
    assert_eq!(set_mode_writes(&rig, log), 0, "nothing sent");
    assert_eq!(estops(&rig), 0);
    for (i, j) in rig.bus.joints.iter().enumerate() {
        if i != 2 {
            assert_eq!(j.state, JointState::Locked, "joint {i} unchanged");
        }
    }
}

#[test]
fn set_mode_locked_locks_every_other_joint_when_one_is_faulted() {
    let mut rig = Rig::new(6);
    rig.connect();
    go_active(&mut rig);
    fault_joint(&mut rig, 2, FaultCode::HoldError);
    let seq = rig.send(set_mode_all(JointMode::Locked));
    rig.run_with_heartbeat(20_000, 20_000);
    // A faulted joint holds its brake: locking the arm succeeded.
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Ack { reply_to: seq }]
    );
    assert_eq!(estops(&rig), 0);
    for (i, j) in rig.bus.joints.iter().enumerate() {
        assert!(j.brake_locked, "joint {i}");
        if i != 2 {
            assert_eq!(j.state, JointState::Locked, "joint {i}");
            assert_eq!(j.fault, FaultCode::None, "joint {i}");
        }
    }
}

#[test]
fn set_mode_all_waits_for_a_joint_finishing_an_earlier_transition() {
    let mut rig = slow_rig(30, false);
    // Joint 3 is still going passive when the arm is asked to go active.
    let one = rig.send(HostToMaster::SetMode {
        joint: JointSel::One(3),
        mode: JointMode::Passive,
    });
    rig.run_for(2_000);
    assert_eq!(
        rig.host.replies_to(one),
        vec![MasterToHost::Ack { reply_to: one }]
    );
    assert_eq!(rig.bus.joints[3].state, JointState::Transition);
    let seq = rig.send(set_mode_all(JointMode::Active));
    rig.run_with_heartbeat(100_000, 20_000);
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Ack { reply_to: seq }]
    );
    assert_eq!(estops(&rig), 0);
    assert!(rig.bus.joints[3].set_modes_received >= 3, "tried again");
    assert!(rig.bus.joints.iter().all(|j| j.state == JointState::Active));
}

#[test]
fn set_mode_all_with_a_joint_already_lost_is_refused_and_changes_nothing() {
    let mut rig = Rig::new(6);
    rig.connect();
    rig.bus.joint(3).dead = true;
    rig.run_for(3_000);
    assert!(rig.master.joint_lost(3));
    let log = rig.bus.log.len();
    let seq = rig.send(set_mode_all(JointMode::Active));
    rig.run_for(10_000);
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Error {
            reply_to: seq,
            code: ErrorCode::JointMissing,
            joint: Some(3),
            detail: 0,
        }]
    );
    assert_eq!(set_mode_writes(&rig, log), 0);
    assert_eq!(estops(&rig), 0);
    assert!(rig.bus.joints.iter().all(|j| j.state == JointState::Locked));
}

#[test]
fn set_mode_during_a_move_is_refused_busy_and_changes_nothing() {
    let mut rig = Rig::new(6);
    rig.connect();
    go_active(&mut rig);
    rig.send(move_msg(30, 300));
    rig.run_with_heartbeat(20_000, 20_000);
    assert!(matches!(
        rig.master.motion_state(),
        MotionState::Moving { .. }
    ));
    let log = rig.bus.log.len();
    let seq = rig.send(set_mode_all(JointMode::Passive));
    rig.run_for(3_000);
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Error {
            reply_to: seq,
            code: ErrorCode::Busy,
            joint: None,
            detail: 0,
        }]
    );
    assert_eq!(set_mode_writes(&rig, log), 0);
    assert!(rig.bus.joints.iter().all(|j| j.state == JointState::Moving));
}

#[test]
fn move_blocked_by_a_faulted_joint_is_refused_at_once_naming_it_and_its_fault() {
    let mut rig = Rig::new(6);
    rig.connect();
    go_active(&mut rig);
    fault_joint(&mut rig, 4, FaultCode::HoldError);
    let log = rig.bus.log.len();
    let sent_at = rig.now_us();
    let seq = rig.send(move_msg(9, 100));
    rig.run_for(2_000);
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Error {
            reply_to: seq,
            code: ErrorCode::Faulted,
            joint: Some(4),
            detail: i32::from(FaultCode::HoldError.code()),
        }],
        "answered within 2 ms of {sent_at} us"
    );
    let prepares = rig.bus.log[log..]
        .iter()
        .filter(|e| matches!(e, LogEntry::Write { bytes, .. } if bytes[0] == opcode::PREPARE_MOVE))
        .count();
    assert_eq!(prepares, 0);
}

#[test]
fn a_joint_missing_at_boot_is_named_by_discovery_and_by_a_move() {
    // `--fault silent=2@0`: joint 2 never answers, from power-up on.
    let mut rig = Rig::new(6);
    rig.bus.joint(2).dead = true;
    rig.connect();
    let hello = rig
        .host
        .replies()
        .into_iter()
        .find_map(|m| match m {
            MasterToHost::HelloReply { joint_count, .. } => Some(joint_count),
            _ => None,
        })
        .expect("HelloReply");
    // HelloReply counts the joints the master drives, not the positions.
    assert_eq!(hello, 5);
    let d = rig.send(HostToMaster::GetDiscovery);
    rig.run_for(1_000);
    let joints = match rig.host.replies_to(d).as_slice() {
        [MasterToHost::Discovery { joints, .. }] => joints.clone(),
        other => panic!("{other:?}"),
    };
    assert_eq!(joints.len(), 6, "one entry per configured position");
    assert!(matches!(
        joints[2],
        navi_protocol::link::JointPresence::Missing {
            fault: navi_protocol::link::ProbeFault::NoAcknowledge
        }
    ));
    // A move takes one target per configured position and names the joint.
    let seq = rig.send(move_msg(3, 100));
    rig.run_for(1_000);
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Error {
            reply_to: seq,
            code: ErrorCode::JointMissing,
            joint: Some(2),
            detail: 0,
        }]
    );
    // Going active is refused the same way, before anything changes.
    let seq = rig.send(set_mode_all(JointMode::Active));
    rig.run_for(5_000);
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Error {
            reply_to: seq,
            code: ErrorCode::JointMissing,
            joint: Some(2),
            detail: 0,
        }]
    );
    assert_eq!(estops(&rig), 0);
    assert!(rig.bus.joints.iter().all(|j| j.state == JointState::Locked));
}
