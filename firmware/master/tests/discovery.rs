//! Start-up discovery: missing, duplicated, misplaced and incompatible joints.

mod common;

use common::{Inject, LogEntry, Rig};
use navi_master::{JointPresence, Phase};
use navi_protocol::i2c::{opcode, IdentifyReply, JOINT_BASE_ADDR};
use navi_protocol::link::{self, ErrorCode, HostToMaster, MasterToHost, ProbeFault};
use navi_protocol::PROTOCOL_VERSION;

fn booted(rig: &mut Rig) {
    rig.run_for(5_000);
    assert_eq!(rig.master.phase(), Phase::Running);
}

#[test]
fn all_joints_found() {
    let mut rig = Rig::new(6);
    booted(&mut rig);
    let d = rig.master.discovery();
    assert!(d.complete());
    assert_eq!(d.usable_count(), 6);
    for (i, p) in d.configured().iter().enumerate() {
        assert!(matches!(p, JointPresence::Found(id) if usize::from(id.joint_index) == i));
    }
}

#[test]
fn missing_joint_is_reported_and_never_read() {
    let mut rig = Rig::new(6);
    rig.bus.joint(4).dead = true;
    booted(&mut rig);
    let d = *rig.master.discovery();
    assert!(matches!(d.joints[4], JointPresence::Missing { .. }));
    assert_eq!(d.usable_count(), 5);
    assert_eq!(d.first_problem().map(|(j, _)| j), Some(4));
    // The cycle skips it: no read of its address after discovery.
    let reads_before = rig.bus.log.len();
    rig.run_for(10_000);
    let addr = JOINT_BASE_ADDR + 4;
    assert!(!rig.bus.log[reads_before..]
        .iter()
        .any(|e| matches!(e, common::LogEntry::Read { addr: a, .. } | common::LogEntry::Nak { addr: a } if *a == addr)));
    // The handshake reports 5 joints; a move names the missing one.
    let now = rig.now_us();
    let hello = rig.host.hello(&mut rig.master, now);
    rig.run_for(2_000);
    assert!(matches!(
        rig.host.replies_to(hello).as_slice(),
        [MasterToHost::HelloReply { joint_count: 5, .. }]
    ));
    let seq = rig.send(HostToMaster::Move {
        move_id: 1,
        duration_ms: 10,
        targets_counts: heapless::Vec::from_slice(&[0; 6]).expect("fits"),
    });
    rig.run_for(2_000);
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Error {
            reply_to: seq,
            code: ErrorCode::JointMissing,
            joint: Some(4),
            detail: 0
        }]
    );
}

#[test]
fn duplicate_joint_index_names_both_positions() {
    let mut rig = Rig::new(6);
    // The joint at 0x23 was configured with index 1 by mistake.
    rig.bus.joint(3).index = 1;
    booted(&mut rig);
    let d = rig.master.discovery();
    assert_eq!(d.joints[1], JointPresence::Duplicate { index: 1, other: 3 });
    assert_eq!(d.joints[3], JointPresence::Duplicate { index: 1, other: 1 });
    assert!(!d.complete());
    assert_eq!(d.usable_count(), 4);
}

#[test]
fn wrong_index_is_reported() {
    let mut rig = Rig::new(6);
    rig.bus.joint(5).index = 9;
    booted(&mut rig);
    assert_eq!(
        rig.master.discovery().joints[5],
        JointPresence::WrongIndex { reported: 9 }
    );
}

#[test]
fn protocol_version_mismatch_is_reported() {
    let mut rig = Rig::new(6);
    rig.bus.joint(2).protocol_version = PROTOCOL_VERSION + 1;
    booted(&mut rig);
    assert_eq!(
        rig.master.discovery().joints[2],
        JointPresence::VersionMismatch {
            theirs: PROTOCOL_VERSION + 1,
            ours: PROTOCOL_VERSION
        }
    );
    assert!(!rig.master.discovery().joints[2].usable());
}

#[test]
fn get_discovery_reports_every_position_without_bus_traffic() {
    let mut rig = Rig::new(6);
    rig.bus.joint(1).dead = true;
    // Every IDENTIFY attempt at joint 2 comes back with a corrupted PEC.
    let attempts = rig.master.config().retries + 1;
    for _ in 0..attempts {
        rig.bus.inject.push_back(Inject::CorruptReply {
            addr: JOINT_BASE_ADDR + 2,
        });
    }
    rig.bus.joint(3).index = 4; // 3 and 4 both claim index 4
    rig.bus.joint(5).protocol_version = PROTOCOL_VERSION + 1;

    // Refused before the handshake, like every request but Stop/Estop.
    booted(&mut rig);
    let early = rig.send(HostToMaster::GetDiscovery);
    rig.run_for(1_000);
    assert!(matches!(
        rig.host.replies_to(early).as_slice(),
        [MasterToHost::Error {
            code: ErrorCode::NotHandshaken,
            ..
        }]
    ));

    rig.connect();
    let log_from = rig.bus.log.len();
    let seq = rig.send(HostToMaster::GetDiscovery);
    rig.run_for(2_000);
    let found = |i: u8| {
        link::JointPresence::Found(IdentifyReply {
            protocol_version: PROTOCOL_VERSION,
            firmware_version: [0, 1],
            joint_index: i,
            reset_cause: navi_protocol::i2c::ResetCause::PowerOn,
        })
    };
    let expected = MasterToHost::Discovery {
        reply_to: seq,
        joints: heapless::Vec::from_array([
            found(0),
            link::JointPresence::Missing {
                fault: ProbeFault::NoAcknowledge,
            },
            link::JointPresence::Missing {
                fault: ProbeFault::BadReply {
                    frame_error: navi_protocol::FrameError::BadPec {
                        expected: 0,
                        actual: 0,
                    }
                    .code(),
                },
            },
            link::JointPresence::Duplicate { index: 4, other: 4 },
            link::JointPresence::Duplicate { index: 4, other: 3 },
            link::JointPresence::VersionMismatch {
                theirs: PROTOCOL_VERSION + 1,
                ours: PROTOCOL_VERSION,
            },
        ]),
    };
    assert_eq!(rig.host.replies_to(seq), vec![expected.clone()]);
    // Answered from memory: no IDENTIFY after boot.
    assert!(!rig.bus.log[log_from..]
        .iter()
        .any(|e| matches!(e, LogEntry::Write { bytes, .. } if bytes[0] == opcode::IDENTIFY)));
    // It agrees with the master's own view, entry by entry.
    let own: Vec<link::JointPresence> = rig
        .master
        .discovery()
        .configured()
        .iter()
        .map(|p| p.to_link())
        .collect();
    assert!(
        matches!(&expected, MasterToHost::Discovery { joints, .. } if joints.as_slice() == own.as_slice())
    );

    // A retransmission gets the cached answer.
    let now = rig.now_us();
    rig.host
        .send_seq(&mut rig.master, seq, HostToMaster::GetDiscovery, now);
    rig.run_for(1_000);
    assert_eq!(rig.host.replies_to(seq), vec![expected.clone(), expected]);
    assert_eq!(rig.master.stats().cached_replies, 1);
}

#[test]
fn discovery_before_the_first_poll_is_not_probed() {
    let d = navi_master::Discovery::new(2);
    assert_eq!(
        d.configured()
            .iter()
            .map(|p| p.to_link())
            .collect::<Vec<_>>(),
        vec![link::JointPresence::NotProbed; 2]
    );
}
