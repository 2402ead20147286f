//! The hardware E-stop input (issue 9, "Master"): a normally-closed
//! contact sampled before every poll, debounced by the core; a press sends
//! ESTOP within 1 ms without the host, and motion stays refused until the
//! button is released and the faults are cleared.

mod common;

use common::Rig;
use navi_master::{ESTOP_DEBOUNCE_SAMPLES, ESTOP_DEBOUNCE_US};
use navi_protocol::i2c::{BrakeAction, BrakeUnit, FaultCode, GeneralCall, JointMode, JointState};
use navi_protocol::link::{abort_cause, ErrorCode, HostToMaster, JointSel, MasterToHost};

fn move_msg(move_id: u8, duration_ms: u16) -> HostToMaster {
    HostToMaster::Move {
        move_id,
        duration_ms,
        targets_counts: heapless::Vec::from_slice(&[100, 200, 300, 400, 500, 600])
            .expect("6 targets"),
    }
}

fn button_refusal(seq: u16) -> MasterToHost {
    MasterToHost::Error {
        reply_to: seq,
        code: ErrorCode::Faulted,
        joint: None,
        detail: i32::from(FaultCode::EstopButton.code()),
    }
}

fn estop_inputs(rig: &Rig) -> Vec<bool> {
    rig.host
        .replies()
        .into_iter()
        .filter_map(|m| match m {
            MasterToHost::EstopInput { pressed, .. } => Some(pressed),
            _ => None,
        })
        .collect()
}

fn active_rig() -> Rig {
    let mut rig = Rig::new(6);
    rig.estop_input = Some(false);
    rig.connect();
    let seq = rig.send(HostToMaster::SetMode {
        joint: JointSel::All,
        mode: JointMode::Active,
    });
    rig.run_with_heartbeat(20_000, 20_000);
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Ack { reply_to: seq }]
    );
    rig
}

#[test]
fn press_during_a_move_sends_estop_within_1_ms_without_the_host() {
    let mut rig = active_rig();
    rig.send(move_msg(5, 500));
    rig.run_with_heartbeat(20_000, 20_000);
    assert!(rig.bus.joints.iter().all(|j| j.state == JointState::Moving));
    assert_eq!(rig.bus.first_estop_ns, None);
    // The contact opens; from now on the host says nothing.
    let pressed_at_us = rig.now_us();
    rig.estop_input = Some(true);
    rig.run_for(5_000);
    let estop_us = rig.bus.first_estop_ns.expect("ESTOP sent") / 1_000;
    assert!(
        estop_us - pressed_at_us <= 1_000,
        "ESTOP {} us after the contact opened",
        estop_us - pressed_at_us
    );
    eprintln!(
        "E-stop input: ESTOP sent {} us after the contact opened",
        estop_us - pressed_at_us
    );
    // The debounce held the level for its samples and time first.
    assert!(estop_us - pressed_at_us >= ESTOP_DEBOUNCE_US);
    for j in &rig.bus.joints {
        assert_eq!(j.state, JointState::Faulted, "joint {}", j.index);
        assert_eq!(j.fault, FaultCode::Estop);
        assert!(j.brake_locked);
    }
    assert_eq!(estop_inputs(&rig), vec![true]);
    assert!(rig.master.estop_pressed());
    assert_eq!(rig.master.stats().estop_presses, 1);
}

#[test]
fn a_press_aborts_a_move_not_yet_acknowledged() {
    let mut rig = active_rig();
    let mv = rig.send(move_msg(6, 500));
    // Pressed in the same poll the move starts being prepared.
    for _ in 0..u32::from(ESTOP_DEBOUNCE_SAMPLES) + 1 {
        let now = rig.now_us() + ESTOP_DEBOUNCE_US;
        rig.bus.advance_to_us(now);
        rig.master.set_estop_input(true, now);
    }
    rig.estop_input = Some(true);
    rig.run_for(3_000);
    assert_eq!(
        rig.host.replies_to(mv),
        vec![MasterToHost::Error {
            reply_to: mv,
            code: ErrorCode::Aborted,
            joint: None,
            detail: abort_cause::ESTOP,
        }]
    );
    assert!(rig.bus.joints.iter().all(|j| j.started.is_empty()));
}

#[test]
fn a_glitch_shorter_than_the_debounce_is_ignored() {
    let mut rig = active_rig();
    // Two samples open (one short of the count, 400 us apart: less than
    // ESTOP_HOLD_US), then closed again.
    for _ in 1..ESTOP_DEBOUNCE_SAMPLES {
        let now = rig.now_us() + 400;
        rig.bus.advance_to_us(now);
        rig.master.set_estop_input(true, now);
    }
    rig.run_with_heartbeat(10_000, 5_000);
    // Many fast samples open, but for less than the debounce time.
    for k in 0..10 {
        let now = rig.now_us() + 10 * k;
        rig.master.set_estop_input(true, now);
    }
    rig.run_with_heartbeat(10_000, 5_000);
    assert_eq!(rig.bus.first_estop_ns, None);
    assert!(estop_inputs(&rig).is_empty());
    assert!(rig.bus.joints.iter().all(|j| j.state == JointState::Active));
}

#[test]
fn while_pressed_motion_and_freeing_requests_are_refused_locking_is_not() {
    let mut rig = active_rig();
    rig.estop_input = Some(true);
    rig.run_with_heartbeat(5_000, 5_000);
    let log = rig.bus.log.len();
    let refused = [
        move_msg(7, 100),
        HostToMaster::SetMode {
            joint: JointSel::All,
            mode: JointMode::Active,
        },
        HostToMaster::SetMode {
            joint: JointSel::One(1),
            mode: JointMode::Passive,
        },
        HostToMaster::SetBrake {
            joint: 2,
            unit: BrakeUnit::Brake,
            action: BrakeAction::Release,
        },
        HostToMaster::CalibrateBrake {
            joint: 2,
            unit: BrakeUnit::Clutch,
        },
        HostToMaster::ClearFault {
            joint: JointSel::All,
        },
    ];
    for msg in refused {
        let seq = rig.send(msg.clone());
        rig.run_for(2_000);
        assert_eq!(
            rig.host.replies_to(seq),
            vec![button_refusal(seq)],
            "{msg:?}"
        );
    }
    // None of them reached a joint (the master's own READ_STATUS probes of
    // the joints' Estop faults do).
    assert!(!rig.bus.log[log..].iter().any(|e| matches!(
        e,
        common::LogEntry::Write { bytes, .. } if bytes[0] != navi_protocol::i2c::opcode::READ_STATUS
    )));
    // Locking and reading still work.
    let lock = rig.send(HostToMaster::SetBrake {
        joint: 2,
        unit: BrakeUnit::Brake,
        action: BrakeAction::Lock,
    });
    let status = rig.send(HostToMaster::GetStatus);
    rig.run_with_heartbeat(20_000, 5_000);
    assert_eq!(
        rig.host.replies_to(lock),
        vec![MasterToHost::Ack { reply_to: lock }]
    );
    let replies = rig.host.replies_to(status);
    assert!(
        matches!(replies.as_slice(), [MasterToHost::Status { .. }]),
        "{replies:?} {:?}",
        rig.master.stats()
    );
}

#[test]
fn release_reports_and_the_arm_needs_clear_fault_before_it_moves_again() {
    let mut rig = active_rig();
    rig.estop_input = Some(true);
    rig.run_with_heartbeat(5_000, 5_000);
    rig.estop_input = Some(false);
    rig.run_with_heartbeat(5_000, 5_000);
    assert_eq!(estop_inputs(&rig), vec![true, false]);
    assert!(!rig.master.estop_pressed());
    // The joints latched Estop: a move names the first one and the fault.
    let mv = rig.send(move_msg(8, 10));
    rig.run_for(2_000);
    assert_eq!(
        rig.host.replies_to(mv),
        vec![MasterToHost::Error {
            reply_to: mv,
            code: ErrorCode::Faulted,
            joint: Some(0),
            detail: i32::from(FaultCode::Estop.code()),
        }]
    );
    let clear = rig.send(HostToMaster::ClearFault {
        joint: JointSel::All,
    });
    rig.run_with_heartbeat(10_000, 5_000);
    assert_eq!(
        rig.host.replies_to(clear),
        vec![MasterToHost::Ack { reply_to: clear }]
    );
    let active = rig.send(HostToMaster::SetMode {
        joint: JointSel::All,
        mode: JointMode::Active,
    });
    rig.run_with_heartbeat(10_000, 5_000);
    assert_eq!(
        rig.host.replies_to(active),
        vec![MasterToHost::Ack { reply_to: active }]
    );
    let mv = rig.send(move_msg(9, 10));
    rig.run_with_heartbeat(40_000, 5_000);
    assert_eq!(
        rig.host.replies_to(mv),
        vec![MasterToHost::Ack { reply_to: mv }]
    );
    assert!(rig
        .host
        .replies()
        .contains(&MasterToHost::MoveDone { move_id: 9 }));
}

#[test]
fn a_joint_that_missed_the_estop_gets_it_again_while_pressed() {
    let mut rig = active_rig();
    rig.bus.inject.push_back(common::Inject::MissGeneral {
        addr: navi_protocol::i2c::JOINT_BASE_ADDR + 4,
        opcode: navi_protocol::i2c::opcode::ESTOP,
    });
    rig.estop_input = Some(true);
    rig.run_with_heartbeat(10_000, 5_000);
    assert!(rig.bus.inject.is_empty(), "joint 4 missed the first ESTOP");
    assert_eq!(rig.bus.joints[4].fault, FaultCode::Estop);
    assert!(rig.bus.count_general(|g| *g == GeneralCall::Estop) >= 2);
}

#[test]
fn a_press_without_a_host_is_obeyed_and_reported_after_hello() {
    let mut rig = Rig::new(6);
    rig.estop_input = Some(false);
    rig.run_for(5_000);
    // A broken wire (the normally-closed loop opens) reads as pressed.
    rig.estop_input = Some(true);
    rig.run_for(5_000);
    assert!(rig.bus.first_estop_ns.is_some());
    assert!(rig
        .bus
        .joints
        .iter()
        .all(|j| j.fault == FaultCode::Estop && j.brake_locked));
    assert!(estop_inputs(&rig).is_empty(), "nobody listening yet");
    let before = rig.host.rx.len();
    let now = rig.now_us();
    rig.host.hello(&mut rig.master, now);
    rig.run_for(2_000);
    let after: Vec<_> = rig.host.rx[before..]
        .iter()
        .filter(|m| !matches!(m, MasterToHost::Telemetry(_)))
        .cloned()
        .collect();
    assert!(
        matches!(after.first(), Some(MasterToHost::HelloReply { .. })),
        "{after:?}"
    );
    assert!(
        after
            .iter()
            .any(|m| matches!(m, MasterToHost::EstopInput { pressed: true, .. })),
        "{after:?}"
    );
}

#[test]
fn a_press_seen_once_is_believed_after_1_ms_even_if_sampling_stops() {
    let mut rig = active_rig();
    // One open sample, then the caller stops sampling: the press must not
    // stay undecided (and hold up the bus) forever.
    rig.estop_input = None;
    let now = rig.now_us();
    rig.master.set_estop_input(true, now);
    rig.run_with_heartbeat(5_000, 5_000);
    let estop_us = rig.bus.first_estop_ns.expect("ESTOP sent") / 1_000;
    assert!(estop_us - now <= navi_master::ESTOP_HOLD_US + 200);
    assert!(rig.master.estop_pressed());
    // The bus works on: cycles continue.
    let cycles = rig.master.stats().cycles;
    rig.run_with_heartbeat(5_000, 5_000);
    assert!(rig.master.stats().cycles >= cycles + 4);
}
