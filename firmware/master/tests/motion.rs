//! Synchronised motion against the fake bus: one START after every joint
//! accepted, rejections, retries without double motion, a joint that stops
//! answering.

mod common;

use common::{Inject, LogEntry, Rig};
use navi_master::MotionState;
use navi_protocol::i2c::{
    opcode, FaultCode, GeneralCall, JointState, RejectReason, JOINT_BASE_ADDR,
};
use navi_protocol::link::{abort_cause, ErrorCode, HostToMaster, MasterToHost};

fn move_msg(move_id: u8, duration_ms: u16) -> HostToMaster {
    HostToMaster::Move {
        move_id,
        duration_ms,
        targets_counts: heapless::Vec::from_slice(&[100, 200, 300, 400, 500, 600])
            .expect("6 targets"),
    }
}

fn starts(rig: &Rig, move_id: u8) -> usize {
    rig.bus
        .count_general(|g| *g == GeneralCall::Start { move_id })
}

#[test]
fn synchronised_start_prepares_all_then_one_start() {
    let mut rig = Rig::new(6);
    rig.connect();
    let log_start = rig.bus.log.len();
    let seq = rig.send(move_msg(5, 50));
    rig.run_for(100_000);

    // Every PREPARE_MOVE precedes the single START in the bus log.
    let log = &rig.bus.log[log_start..];
    let start_at = log
        .iter()
        .position(|e| *e == LogEntry::General(GeneralCall::Start { move_id: 5 }))
        .expect("START sent");
    let prepares: Vec<usize> = log
        .iter()
        .enumerate()
        .filter(
            |(_, e)| matches!(e, LogEntry::Write { bytes, .. } if bytes[0] == opcode::PREPARE_MOVE),
        )
        .map(|(i, _)| i)
        .collect();
    assert_eq!(prepares.len(), 6);
    assert!(prepares.iter().all(|&i| i < start_at));
    assert_eq!(starts(&rig, 5), 1);

    for j in &rig.bus.joints {
        assert_eq!(j.started, vec![5], "joint {} started once", j.index);
        assert_eq!(j.angle_counts, 100 * (u16::from(j.index) + 1));
    }
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Ack { reply_to: seq }]
    );
    assert!(rig
        .host
        .replies()
        .contains(&MasterToHost::MoveDone { move_id: 5 }));
    assert_eq!(*rig.master.motion_state(), MotionState::Idle);
}

#[test]
fn move_done_only_after_every_joint_finished() {
    let mut rig = Rig::new(6);
    rig.connect();
    rig.send(move_msg(9, 40));
    rig.run_for(20_000);
    // Mid-move: acknowledged, not done.
    assert!(!rig
        .host
        .replies()
        .contains(&MasterToHost::MoveDone { move_id: 9 }));
    assert!(matches!(
        rig.master.motion_state(),
        MotionState::Moving { .. }
    ));
    rig.run_for(40_000);
    assert!(rig
        .host
        .replies()
        .contains(&MasterToHost::MoveDone { move_id: 9 }));
}

#[test]
fn one_rejection_means_no_start_and_host_told_joint_and_reason() {
    let mut rig = Rig::new(6);
    rig.connect();
    rig.bus.joint(3).reject_prepare = Some((RejectReason::Infeasible, 42));
    let seq = rig.send(move_msg(7, 10));
    rig.run_for(50_000);

    assert_eq!(starts(&rig, 7), 0, "no START after a rejection");
    assert!(rig.bus.joints.iter().all(|j| j.started.is_empty()));
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Error {
            reply_to: seq,
            code: ErrorCode::JointRejected(RejectReason::Infeasible),
            joint: Some(3),
            detail: 42,
        }]
    );
    // Joints after the refusing one were never asked.
    assert_eq!(rig.bus.joints[4].prepares_received, 0);
    assert_eq!(*rig.master.motion_state(), MotionState::Idle);
}

#[test]
fn retries_on_prepare_and_start_never_move_a_joint_twice() {
    let mut rig = Rig::new(6);
    rig.connect();
    // PREPARE to joint 1 NAKed once; joint 2's PREPARE reply corrupted (the
    // joint did prepare, the retry answers Duplicate); START NAKed once
    // (nobody saw it); joint 4 misses the next START (its PEC corrupted).
    rig.bus.inject.push_back(Inject::NakWrite {
        addr: JOINT_BASE_ADDR + 1,
        opcode: opcode::PREPARE_MOVE,
    });
    rig.bus.inject.push_back(Inject::CorruptReply {
        addr: JOINT_BASE_ADDR + 2,
    });
    rig.bus.inject.push_back(Inject::NakGeneral {
        opcode: opcode::START,
    });
    rig.bus.inject.push_back(Inject::MissGeneral {
        addr: JOINT_BASE_ADDR + 4,
        opcode: opcode::START,
    });
    let seq = rig.send(move_msg(11, 30));
    rig.run_for(100_000);

    assert!(rig.bus.inject.is_empty(), "every fault was injected");
    assert_eq!(
        rig.bus.joints[2].prepares_received, 2,
        "joint 2 got the retried PREPARE"
    );
    // START re-sent after joint 4 was found still Prepared.
    assert!(starts(&rig, 11) >= 2);
    for j in &rig.bus.joints {
        assert_eq!(j.started, vec![11], "joint {} moved exactly once", j.index);
    }
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Ack { reply_to: seq }]
    );
    assert!(rig
        .host
        .replies()
        .contains(&MasterToHost::MoveDone { move_id: 11 }));
    assert!(rig.master.stats().bus.failed_attempts >= 3);
}

#[test]
fn retransmitted_move_does_not_move_twice() {
    let mut rig = Rig::new(6);
    rig.connect();
    let now = rig.now_us();
    rig.host
        .send_seq(&mut rig.master, 500, move_msg(12, 20), now);
    rig.run_for(5_000);
    // Host did not see the Ack in time and resends the same seq: during and
    // after the move.
    let now = rig.now_us();
    rig.host
        .send_seq(&mut rig.master, 500, move_msg(12, 20), now);
    rig.run_for(50_000);
    let now = rig.now_us();
    rig.host
        .send_seq(&mut rig.master, 500, move_msg(12, 20), now);
    rig.run_for(5_000);
    for j in &rig.bus.joints {
        assert_eq!(j.started, vec![12]);
    }
    assert_eq!(starts(&rig, 12), 1);
    let acks = rig.host.replies_to(500);
    assert!(acks
        .iter()
        .all(|m| *m == MasterToHost::Ack { reply_to: 500 }));
    assert!(
        acks.len() >= 2,
        "the retransmission was answered from the cache"
    );
}

#[test]
fn joint_that_stops_answering_is_reported_and_others_stopped() {
    let mut rig = Rig::new(6);
    rig.connect();
    rig.send(move_msg(3, 200));
    rig.run_for(20_000);
    assert!(matches!(
        rig.master.motion_state(),
        MotionState::Moving { .. }
    ));
    let stops_before = rig.bus.count_general(|g| *g == GeneralCall::Stop);

    rig.bus.joint(2).dead = true;
    rig.run_for(5_000);

    assert!(rig.master.joint_lost(2));
    let faults: Vec<_> = rig
        .host
        .replies()
        .into_iter()
        .filter(|m| matches!(m, MasterToHost::Fault { joint: 2, code, .. } if *code == FaultCode::JointNotAnswering))
        .collect();
    assert_eq!(faults.len(), 1, "reported once, not every cycle");
    assert!(
        rig.bus.count_general(|g| *g == GeneralCall::Stop) > stops_before,
        "STOP sent"
    );
    for (i, j) in rig.bus.joints.iter().enumerate() {
        if i != 2 {
            assert_eq!(j.state, JointState::Active, "joint {i} stopped");
        }
    }
    assert_eq!(*rig.master.motion_state(), MotionState::Idle);

    // A new move is refused while the joint is lost, naming it.
    let seq = rig.send(move_msg(4, 10));
    rig.run_for(5_000);
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Error {
            reply_to: seq,
            code: ErrorCode::JointMissing,
            joint: Some(2),
            detail: 0
        }]
    );
    assert_eq!(starts(&rig, 4), 0);
}

#[test]
fn joint_dead_during_prepare_reports_and_never_starts() {
    let mut rig = Rig::new(6);
    rig.connect();
    rig.bus.joint(5).dead = true;
    let seq = rig.send(move_msg(8, 10));
    rig.run_for(20_000);
    assert_eq!(starts(&rig, 8), 0);
    let replies = rig.host.replies_to(seq);
    assert!(
        matches!(
            replies.as_slice(),
            [MasterToHost::Error {
                code: ErrorCode::BusError,
                joint: Some(5),
                // 1 + DEFAULT_RETRIES attempts, all NAKed.
                detail: 4,
                ..
            }]
        ),
        "{replies:?}"
    );
    assert!(rig.master.joint_lost(5));
}

#[test]
fn move_with_wrong_target_count_is_refused_before_the_bus() {
    let mut rig = Rig::new(6);
    rig.connect();
    let log_len = rig.bus.log.len();
    let seq = rig.send(HostToMaster::Move {
        move_id: 1,
        duration_ms: 10,
        targets_counts: heapless::Vec::from_slice(&[1, 2]).expect("fits"),
    });
    rig.run_for(3_000);
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Error {
            reply_to: seq,
            code: ErrorCode::BadTargetCount,
            joint: None,
            detail: 6
        }]
    );
    let prepares = rig.bus.log[log_len..]
        .iter()
        .filter(|e| matches!(e, LogEntry::Write { bytes, .. } if bytes[0] == opcode::PREPARE_MOVE))
        .count();
    assert_eq!(prepares, 0);
}

#[test]
fn host_stop_aborts_a_move() {
    let mut rig = Rig::new(6);
    rig.connect();
    rig.send(move_msg(20, 500));
    rig.run_for(20_000);
    let seq = rig.send(HostToMaster::Stop);
    rig.run_for(3_000);
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Ack { reply_to: seq }]
    );
    assert!(rig
        .bus
        .joints
        .iter()
        .all(|j| j.stops >= 1 && j.state == JointState::Active));
    assert_eq!(*rig.master.motion_state(), MotionState::Idle);
    assert!(!rig
        .host
        .replies()
        .contains(&MasterToHost::MoveDone { move_id: 20 }));
}

/// Runs the rig in small steps until `pred` holds (bounded).
fn run_until_state(rig: &mut Rig, pred: impl Fn(&MotionState) -> bool) {
    for _ in 0..2_000 {
        if pred(rig.master.motion_state()) {
            return;
        }
        rig.run_for(100);
    }
    panic!("state never reached: {:?}", rig.master.motion_state());
}

#[test]
fn stop_during_prepare_answers_the_move_aborted_and_nothing_starts() {
    let mut rig = Rig::new(6);
    rig.connect();
    let mv = rig.send(move_msg(24, 200));
    // Two joints prepared, four to go: the Move is not acknowledged yet.
    run_until_state(
        &mut rig,
        |s| matches!(s, MotionState::Preparing { next, .. } if *next >= 2),
    );
    let stop = rig.send(HostToMaster::Stop);
    rig.run_for(5_000);
    assert_eq!(
        rig.host.replies_to(mv),
        vec![MasterToHost::Error {
            reply_to: mv,
            code: ErrorCode::Aborted,
            joint: None,
            detail: abort_cause::STOP,
        }]
    );
    assert_eq!(
        rig.host.replies_to(stop),
        vec![MasterToHost::Ack { reply_to: stop }]
    );
    assert_eq!(starts(&rig, 24), 0, "START never sent");
    assert!(rig.bus.joints.iter().all(|j| j.started.is_empty()));
    // The joints that were prepared dropped the move on STOP.
    assert!(rig
        .bus
        .joints
        .iter()
        .all(|j| j.prepared.is_none() && j.state != JointState::Prepared));
    assert_eq!(*rig.master.motion_state(), MotionState::Idle);
    // A new move runs normally afterwards.
    let again = rig.send(move_msg(25, 10));
    rig.run_for(40_000);
    assert_eq!(
        rig.host.replies_to(again),
        vec![MasterToHost::Ack { reply_to: again }]
    );
}

#[test]
fn estop_right_after_a_move_answers_it_aborted_by_estop() {
    let mut rig = Rig::new(6);
    rig.connect();
    // Both requests arrive before the master touches the bus again.
    let mv = rig.send(move_msg(26, 200));
    let estop = rig.send(HostToMaster::Estop);
    rig.run_for(5_000);
    assert_eq!(
        rig.host.replies_to(mv),
        vec![MasterToHost::Error {
            reply_to: mv,
            code: ErrorCode::Aborted,
            joint: None,
            detail: abort_cause::ESTOP,
        }]
    );
    assert_eq!(
        rig.host.replies_to(estop),
        vec![MasterToHost::Ack { reply_to: estop }]
    );
    assert!(rig.bus.joints.iter().all(|j| j.prepares_received == 0));
    assert_eq!(rig.bus.count_general(|g| *g == GeneralCall::Estop), 1);
}

#[test]
fn stop_after_the_ack_does_not_answer_the_move_again() {
    let mut rig = Rig::new(6);
    rig.connect();
    let mv = rig.send(move_msg(27, 500));
    run_until_state(&mut rig, |s| matches!(s, MotionState::Moving { .. }));
    rig.send(HostToMaster::Stop);
    rig.run_for(5_000);
    assert_eq!(
        rig.host.replies_to(mv),
        vec![MasterToHost::Ack { reply_to: mv }],
        "one answer per request"
    );
}

#[test]
fn move_outlasting_twice_its_duration_plus_1_s_is_stopped_and_reported() {
    let mut rig = Rig::new(6);
    rig.connect();
    let duration_ms = 100u16;
    let sent_at = rig.now_us();
    let mv = rig.send(move_msg(28, duration_ms));
    run_until_state(&mut rig, |s| matches!(s, MotionState::Moving { .. }));
    let acked_at = rig.now_us();
    assert_eq!(
        rig.host.replies_to(mv),
        vec![MasterToHost::Ack { reply_to: mv }]
    );
    // Joint 2 never finishes (stalled, still reports moving); the others do.
    rig.bus.joint(2).moving_until_ns = None;
    let timeout_us = u64::from(duration_ms) * 2_000 + 1_000_000;
    let stops_before = rig.bus.count_general(|g| *g == GeneralCall::Stop);
    let timed_out = |rig: &Rig| {
        rig.host
            .replies()
            .into_iter()
            .filter_map(|m| match m {
                MasterToHost::Fault {
                    joint,
                    code: FaultCode::MoveTimeout,
                    master_time_us,
                } => Some((joint, master_time_us)),
                _ => None,
            })
            .collect::<Vec<_>>()
    };

    // Just before the deadline: still waiting, nothing stopped.
    rig.run_with_heartbeat(sent_at + timeout_us - 10_000 - rig.now_us(), 50_000);
    assert!(timed_out(&rig).is_empty(), "not before the deadline");
    assert!(matches!(
        rig.master.motion_state(),
        MotionState::Moving { .. }
    ));
    assert_eq!(
        rig.bus.count_general(|g| *g == GeneralCall::Stop),
        stops_before
    );

    // Past it: STOP, one MoveTimeout fault for the stalled joint, no MoveDone.
    rig.run_with_heartbeat(acked_at + timeout_us + 10_000 - rig.now_us(), 50_000);
    let faults = timed_out(&rig);
    assert_eq!(faults.len(), 1, "{faults:?}");
    let (joint, at_us) = faults[0];
    assert_eq!(joint, 2);
    assert!(
        at_us >= sent_at + timeout_us && at_us <= acked_at + timeout_us + 2_000,
        "fault at {at_us} us, move sent at {sent_at}, acked by {acked_at}"
    );
    assert_eq!(
        rig.bus.count_general(|g| *g == GeneralCall::Stop),
        stops_before + 1
    );
    assert_eq!(rig.bus.joints[2].state, JointState::Active, "stopped");
    assert_eq!(*rig.master.motion_state(), MotionState::Idle);
    assert!(!rig
        .host
        .replies()
        .contains(&MasterToHost::MoveDone { move_id: 28 }));
    // The wire carries the named code (0x81).
    assert_eq!(FaultCode::MoveTimeout.code(), 0x81);
    assert_eq!(
        navi_master::motion::FAULT_MOVE_TIMEOUT,
        FaultCode::MoveTimeout
    );
}

mod property {
    use super::*;
    use proptest::prelude::*;

    fn injection() -> impl Strategy<Value = Inject> {
        let addr = (0u8..6).prop_map(|j| JOINT_BASE_ADDR + j);
        prop_oneof![
            addr.clone().prop_map(|addr| Inject::NakWrite {
                addr,
                opcode: opcode::PREPARE_MOVE
            }),
            addr.clone().prop_map(|addr| Inject::CorruptReply { addr }),
            addr.clone().prop_map(|addr| Inject::CorruptSample { addr }),
            addr.prop_map(|addr| Inject::MissGeneral {
                addr,
                opcode: opcode::START
            }),
            Just(Inject::NakGeneral {
                opcode: opcode::START
            }),
        ]
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 64, .. ProptestConfig::default() })]

        /// Whatever bus faults hit a move, no joint ever starts it twice;
        /// an `Ack` means every joint started it exactly once, an `Error`
        /// means no joint is left moving.
        #[test]
        fn bus_faults_never_cause_double_motion(faults in proptest::collection::vec(injection(), 0..10)) {
            let mut rig = Rig::new(6);
            rig.connect();
            rig.bus.inject.extend(faults.iter().copied());
            let seq = rig.send(move_msg(33, 20));
            rig.run_with_heartbeat(200_000, 50_000);
            for j in &rig.bus.joints {
                prop_assert!(j.started.len() <= 1, "joint {} started {:?}", j.index, j.started);
            }
            let replies = rig.host.replies_to(seq);
            prop_assert_eq!(replies.len(), 1, "one reply: {:?}", replies);
            match &replies[0] {
                MasterToHost::Ack { .. } => {
                    prop_assert!(rig.bus.joints.iter().all(|j| j.started == vec![33]));
                }
                MasterToHost::Error { .. } => {
                    prop_assert!(rig.bus.joints.iter().all(|j| j.state != JointState::Moving));
                }
                other => prop_assert!(false, "unexpected reply {:?}", other),
            }
        }
    }
}

#[test]
fn joint_fault_mid_move_stops_the_arm_and_reports_its_code() {
    let mut rig = Rig::new(6);
    rig.connect();
    rig.send(move_msg(21, 300));
    rig.run_for(20_000);
    assert!(matches!(
        rig.master.motion_state(),
        MotionState::Moving { .. }
    ));
    {
        let j = rig.bus.joint(1);
        j.state = JointState::Faulted;
        j.fault = navi_protocol::i2c::FaultCode::FollowingError;
        j.moving_until_ns = None;
    }
    rig.run_for(5_000);
    assert!(rig.host.replies().iter().any(|m| matches!(
        m,
        MasterToHost::Fault {
            joint: 1,
            code: navi_protocol::i2c::FaultCode::FollowingError,
            ..
        }
    )));
    assert!(rig
        .bus
        .joints
        .iter()
        .enumerate()
        .all(|(i, j)| i == 1 || j.state == JointState::Active));
    assert_eq!(*rig.master.motion_state(), MotionState::Idle);
    // Moves are refused until the fault is cleared.
    let seq = rig.send(move_msg(22, 10));
    rig.run_for(3_000);
    assert!(matches!(
        rig.host.replies_to(seq).as_slice(),
        [MasterToHost::Error {
            code: ErrorCode::Faulted,
            joint: Some(1),
            ..
        }]
    ));
    let clear = rig.send(HostToMaster::ClearFault {
        joint: navi_protocol::link::JointSel::One(1),
    });
    rig.run_for(5_000);
    assert_eq!(
        rig.host.replies_to(clear),
        vec![MasterToHost::Ack { reply_to: clear }]
    );
    let seq = rig.send(move_msg(23, 10));
    rig.run_for(40_000);
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Ack { reply_to: seq }]
    );
}

#[test]
fn lost_joint_is_cleared_by_clear_fault_once_it_answers_again() {
    let mut rig = Rig::new(6);
    rig.connect();
    rig.bus.joint(0).dead = true;
    rig.run_for(3_000);
    assert!(rig.master.joint_lost(0));
    let clear = rig.send(HostToMaster::ClearFault {
        joint: navi_protocol::link::JointSel::One(0),
    });
    rig.run_for(3_000);
    assert!(matches!(
        rig.host.replies_to(clear).as_slice(),
        [MasterToHost::Error {
            code: ErrorCode::BusError,
            joint: Some(0),
            ..
        }]
    ));
    assert!(rig.master.joint_lost(0), "still lost while dead");
    rig.bus.joint(0).dead = false;
    let clear = rig.send(HostToMaster::ClearFault {
        joint: navi_protocol::link::JointSel::One(0),
    });
    rig.run_for(3_000);
    assert_eq!(
        rig.host.replies_to(clear),
        vec![MasterToHost::Ack { reply_to: clear }]
    );
    assert!(!rig.master.joint_lost(0));
}

#[test]
fn set_mode_all_with_a_lost_joint_stops_and_estops_the_whole_arm() {
    use navi_protocol::i2c::JointMode;
    use navi_protocol::link::JointSel;
    let mut rig = Rig::new(6);
    rig.connect();
    rig.bus.joint(3).dead = true;
    let seq = rig.send(HostToMaster::SetMode {
        joint: JointSel::All,
        mode: JointMode::Active,
    });
    rig.run_for(20_000);
    // Joints 0..2 took ACTIVE before joint 3 failed to answer ...
    for i in 0..3 {
        assert_eq!(rig.bus.joints[i].prepares_received, 0);
        assert!(rig.bus.joints[i].stops >= 1, "joint {i} got STOP");
    }
    // ... so the whole arm is stopped and ESTOPed (brakes locked), ...
    let calls = rig.bus.general_calls();
    let stop_at = calls.iter().position(|g| *g == GeneralCall::Stop);
    let estop_at = calls.iter().position(|g| *g == GeneralCall::Estop);
    assert!(
        matches!((stop_at, estop_at), (Some(s), Some(e)) if s < e),
        "STOP then ESTOP: {calls:?}"
    );
    for (i, j) in rig.bus.joints.iter().enumerate() {
        if i != 3 {
            assert_eq!(j.estops, 1, "joint {i} ESTOPed");
            assert!(j.brake_locked, "joint {i} brake locked");
            assert_ne!(j.state, JointState::Active, "joint {i} not left active");
        }
    }
    // ... and the host is told which joint and why.
    let replies = rig.host.replies_to(seq);
    assert!(
        matches!(
            replies.as_slice(),
            [MasterToHost::Error {
                code: ErrorCode::BusError | ErrorCode::JointMissing,
                joint: Some(3),
                ..
            }]
        ),
        "{replies:?}"
    );
}

#[test]
fn set_mode_for_one_lost_joint_does_not_estop_the_arm() {
    use navi_protocol::i2c::JointMode;
    use navi_protocol::link::JointSel;
    let mut rig = Rig::new(6);
    rig.connect();
    rig.bus.joint(3).dead = true;
    let seq = rig.send(HostToMaster::SetMode {
        joint: JointSel::One(3),
        mode: JointMode::Locked,
    });
    rig.run_for(20_000);
    assert!(matches!(
        rig.host.replies_to(seq).as_slice(),
        [MasterToHost::Error { joint: Some(3), .. }]
    ));
    assert_eq!(rig.bus.count_general(|g| *g == GeneralCall::Estop), 0);
}

#[test]
fn a_joint_that_misses_start_on_every_retry_is_reported_start_lost_and_stopped() {
    let mut rig = Rig::new(6);
    rig.connect();
    let retries = rig.master.config().retries;
    // Joint 4 misses the first START and every re-send.
    for _ in 0..=retries {
        rig.bus.inject.push_back(Inject::MissGeneral {
            addr: JOINT_BASE_ADDR + 4,
            opcode: opcode::START,
        });
    }
    let stops_before = rig.bus.count_general(|g| *g == GeneralCall::Stop);
    let seq = rig.send(move_msg(40, 300));
    rig.run_with_heartbeat(50_000, 20_000);
    assert!(rig.bus.inject.is_empty(), "every START was missed");
    assert_eq!(starts(&rig, 40), usize::from(retries) + 1);
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Error {
            reply_to: seq,
            code: ErrorCode::BusError,
            joint: Some(4),
            detail: i32::from(retries) + 1,
        }]
    );
    assert!(rig.host.replies().iter().any(|m| matches!(
        m,
        MasterToHost::Fault {
            joint: 4,
            code: FaultCode::StartLost,
            ..
        }
    )));
    assert_eq!(
        rig.bus.count_general(|g| *g == GeneralCall::Stop),
        stops_before + 1,
        "one STOP for the joints that did start"
    );
    assert!(rig.bus.joints[4].started.is_empty());
    for j in &rig.bus.joints {
        assert_ne!(j.state, JointState::Moving, "joint {} stopped", j.index);
        assert!(j.started.len() <= 1);
    }
    assert_eq!(*rig.master.motion_state(), MotionState::Idle);
    assert!(!rig
        .host
        .replies()
        .contains(&MasterToHost::MoveDone { move_id: 40 }));
}

#[test]
fn a_reply_to_another_opcode_is_retried_from_the_write() {
    let mut rig = Rig::new(6);
    rig.connect();
    rig.bus.inject.push_back(Inject::WrongOpcode {
        addr: JOINT_BASE_ADDR + 1,
    });
    let failed = rig.master.stats().bus.failed_attempts;
    let seq = rig.send(move_msg(41, 20));
    rig.run_with_heartbeat(60_000, 20_000);
    assert!(rig.bus.inject.is_empty());
    assert_eq!(rig.master.stats().bus.failed_attempts, failed + 1);
    // The joint saw PREPARE_MOVE twice (the retry answered Duplicate).
    assert_eq!(rig.bus.joints[1].prepares_received, 2);
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Ack { reply_to: seq }]
    );
    for j in &rig.bus.joints {
        assert_eq!(j.started, vec![41], "joint {}", j.index);
    }
}

#[test]
fn wrong_reply_on_every_attempt_fails_with_the_attempt_count_and_both_opcodes() {
    use navi_master::bus::{self, BusFailure, BusFault, BusStats};
    use navi_protocol::i2c::{JointCommand, JointMode};
    let mut fake = common::FakeBus::new(2);
    let addr = JOINT_BASE_ADDR + 1;
    for _ in 0..4 {
        fake.inject.push_back(Inject::WrongOpcode { addr });
    }
    let mut stats = BusStats::default();
    let cmd = JointCommand::SetMode {
        mode: JointMode::Locked,
    };
    let r = bus::command(&mut fake, addr, cmd, 3, &mut stats);
    assert_eq!(
        r,
        Err(BusFailure {
            addr,
            attempts: 4,
            last: BusFault::WrongReply {
                expected: opcode::SET_MODE,
                got: opcode::SET_MODE ^ 0x07,
            },
        })
    );
    assert_eq!(stats.failed_attempts, 4);
    assert_eq!(stats.failures, 1);
    // One wrong reply, then the right one: answered, after 2 attempts.
    fake.inject.push_back(Inject::WrongOpcode { addr });
    let d = bus::command_delivered(&mut fake, addr, cmd, 3, &mut stats).expect("answered");
    assert_eq!(d.attempts, 2);
    // A reply to another command means the joint never saw the write.
    assert!(!d.repeated);
    // A lost reply (bad PEC) means it did: the repeat is flagged.
    fake.inject.push_back(Inject::CorruptReply { addr });
    let d = bus::command_delivered(&mut fake, addr, cmd, 3, &mut stats).expect("answered");
    assert_eq!((d.attempts, d.repeated), (2, true));
}
