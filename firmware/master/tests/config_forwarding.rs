//! `ReadConfig` and `SaveConfig` are forwarded to the joints
//! (READ_CONFIG -> `Config`, SAVE_CONFIG -> `Ack` or an `Error` naming the
//! joint and its refusal), and a joint stalled by its flash write is not
//! taken for a lost one.

mod common;

use common::{LogEntry, Rig};
use navi_protocol::i2c::{opcode, ConfigItem, FaultCode, JointMode, JointState, RejectReason};
use navi_protocol::link::{ErrorCode, HostToMaster, JointSel, MasterToHost};

#[test]
fn read_config_answers_the_joints_running_value() {
    let mut rig = Rig::new(6);
    rig.connect();
    rig.bus
        .joint(3)
        .configs
        .insert(ConfigItem::HoldToleranceCounts.code(), 45);
    let seq = rig.send(HostToMaster::ReadConfig {
        joint: 3,
        item: ConfigItem::HoldToleranceCounts,
    });
    rig.run_for(5_000);
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Config {
            reply_to: seq,
            joint: 3,
            item: ConfigItem::HoldToleranceCounts,
            value: 45,
        }]
    );
    // Exactly one READ_CONFIG went to joint 3, nothing to the others.
    let reads: Vec<u8> = rig
        .bus
        .log
        .iter()
        .filter_map(|e| match e {
            LogEntry::Write { addr, bytes } if bytes[0] == opcode::READ_CONFIG => Some(*addr),
            _ => None,
        })
        .collect();
    assert_eq!(reads, vec![navi_protocol::i2c::JOINT_BASE_ADDR + 3]);
}

#[test]
fn read_config_of_a_bad_or_missing_joint_is_refused_before_the_bus() {
    let mut rig = Rig::new(6);
    rig.bus.joint(1).dead = true;
    rig.connect();
    let bad = rig.send(HostToMaster::ReadConfig {
        joint: 6,
        item: ConfigItem::MinCounts,
    });
    let missing = rig.send(HostToMaster::ReadConfig {
        joint: 1,
        item: ConfigItem::MinCounts,
    });
    rig.run_for(3_000);
    assert_eq!(
        rig.host.replies_to(bad),
        vec![MasterToHost::Error {
            reply_to: bad,
            code: ErrorCode::BadJoint,
            joint: Some(6),
            detail: 6,
        }]
    );
    assert_eq!(
        rig.host.replies_to(missing),
        vec![MasterToHost::Error {
            reply_to: missing,
            code: ErrorCode::JointMissing,
            joint: Some(1),
            detail: 0,
        }]
    );
}

#[test]
fn save_config_goes_to_every_joint_and_is_acknowledged() {
    let mut rig = Rig::new(6);
    rig.connect();
    let seq = rig.send(HostToMaster::SaveConfig {
        joint: JointSel::All,
    });
    rig.run_for(10_000);
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Ack { reply_to: seq }]
    );
    assert!(rig.bus.joints.iter().all(|j| j.saves_received == 1));
}

#[test]
fn save_config_refused_by_an_active_joint_names_it_and_its_reason() {
    let mut rig = Rig::new(6);
    rig.connect();
    let one = rig.send(HostToMaster::SetMode {
        joint: JointSel::One(2),
        mode: JointMode::Active,
    });
    rig.run_for(3_000);
    assert_eq!(
        rig.host.replies_to(one),
        vec![MasterToHost::Ack { reply_to: one }]
    );
    let seq = rig.send(HostToMaster::SaveConfig {
        joint: JointSel::All,
    });
    rig.run_for(10_000);
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Error {
            reply_to: seq,
            code: ErrorCode::JointRejected(RejectReason::WrongMode),
            joint: Some(2),
            detail: i32::from(JointState::Active.code()),
        }]
    );
    // Nothing else happened: no ESTOP, joint 2 still active.
    assert_eq!(
        rig.bus
            .count_general(|g| *g == navi_protocol::i2c::GeneralCall::Estop),
        0
    );
    assert_eq!(rig.bus.joints[2].state, JointState::Active);
}

#[test]
fn a_joint_silent_while_writing_its_flash_is_not_lost() {
    let mut rig = Rig::new(6);
    rig.connect();
    let seq = rig.send(HostToMaster::SaveConfig {
        joint: JointSel::One(4),
    });
    rig.run_for(3_000);
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Ack { reply_to: seq }]
    );
    // The flash erase stalls the joint for 1.5 s.
    rig.bus.joint(4).dead = true;
    rig.run_with_heartbeat(1_500_000, 50_000);
    rig.bus.joint(4).dead = false;
    rig.run_with_heartbeat(10_000, 50_000);
    assert!(!rig.master.joint_lost(4));
    assert!(!rig.host.replies().iter().any(|m| matches!(
        m,
        MasterToHost::Fault {
            code: FaultCode::JointNotAnswering,
            ..
        }
    )));
    // Past the stall allowance a silent joint is lost as usual.
    rig.run_with_heartbeat(navi_master::SAVE_STALL_US - 1_500_000, 50_000);
    rig.bus.joint(4).dead = true;
    rig.run_with_heartbeat(10_000, 50_000);
    assert!(rig.master.joint_lost(4));
}
