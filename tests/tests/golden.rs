//! The protocol crate's golden vectors fed to the real firmware cores: the
//! joint core's I2C target handler (byte by byte, as the peripheral's
//! events deliver them) and the master core's USB link decoder. The same
//! bytes the protocol crate checks against its own encoder.

use std::time::Duration;

use navi_hil::arm::{EmulatedArm, RealJoint};
use navi_hil::i2c::I2cTarget;
use navi_joint::controller::Counters;
use navi_protocol::golden;
use navi_protocol::i2c::{
    CommandResult, FrameError, JointReply, JointState, LatchedReply, RejectReason,
};
use navi_protocol::link::{
    decode_frame, FeedEvent, FrameAccumulator, LinkError, MasterToHost, NakReason, MAX_LINK_FRAME,
};
use navi_tests::fast_config;

/// A fresh 6-joint arm after discovery (the master then stays off the bus
/// while the test drives a joint directly: the arm is not stepped).
fn arm() -> EmulatedArm {
    let mut arm = EmulatedArm::new(fast_config(6, 40)).expect("arm");
    arm.run_for(Duration::from_millis(20)).expect("runs");
    arm
}

fn joint(arm: &mut EmulatedArm, addr: u8) -> &mut RealJoint {
    let i = usize::from(addr - navi_protocol::i2c::JOINT_BASE_ADDR);
    &mut arm
        .joint_mut(i)
        .expect("joint at the vector's address")
        .core
}

/// One write transaction, as the bus delivers it.
fn write(j: &mut RealJoint, general_call: bool, bytes: &[u8], now_ns: u64) {
    j.address_matched(general_call, false);
    for &b in bytes {
        assert!(j.byte_written(b), "byte NAKed");
    }
    j.stop(now_ns);
}

/// One read transaction of `len` bytes.
fn read(j: &mut RealJoint, len: usize, now_ns: u64) -> Vec<u8> {
    j.address_matched(false, true);
    let out = (0..len).map(|_| j.byte_requested()).collect();
    j.stop(now_ns);
    out
}

fn frame_counters(c: Counters) -> u32 {
    u32::from(c.bad_pec)
        + u32::from(c.bad_length)
        + u32::from(c.unknown_command)
        + u32::from(c.bad_value)
}

const REPLY_LEN: [(navi_protocol::i2c::ReplyKind, usize); 5] = [
    (navi_protocol::i2c::ReplyKind::Latched, LatchedReply::LEN),
    (
        navi_protocol::i2c::ReplyKind::Status,
        navi_protocol::i2c::StatusReply::LEN,
    ),
    (
        navi_protocol::i2c::ReplyKind::Identify,
        navi_protocol::i2c::IdentifyReply::LEN,
    ),
    (
        navi_protocol::i2c::ReplyKind::Command,
        navi_protocol::i2c::CommandReply::LEN,
    ),
    (
        navi_protocol::i2c::ReplyKind::Config,
        navi_protocol::i2c::ConfigReply::LEN,
    ),
];

#[test]
fn every_golden_joint_command_is_accepted_as_a_frame_and_answered() {
    for v in golden::JOINT_COMMANDS {
        let mut arm = arm();
        let now = arm.now_ns();
        let j = joint(&mut arm, v.addr);
        let before = j.0.counters();
        write(j, false, v.bytes, now);
        let after = j.0.counters();
        assert_eq!(
            frame_counters(after),
            frame_counters(before),
            "{}: the joint refused the frame itself: {after:?}",
            v.name
        );
        let kind = v.value.reply_kind();
        let len = REPLY_LEN
            .iter()
            .find(|(k, _)| *k == kind)
            .map(|(_, n)| *n)
            .expect("known kind");
        let reply = read(j, len, now + 1_000_000);
        let decoded = JointReply::decode(kind, v.addr, &reply)
            .unwrap_or_else(|e| panic!("{}: reply {reply:02x?} does not decode: {e}", v.name));
        if let JointReply::Command(c) = decoded {
            assert!(
                !matches!(
                    c.result,
                    CommandResult::Rejected {
                        reason: RejectReason::BadFrame,
                        ..
                    }
                ),
                "{}: {c:?}",
                v.name
            );
        }
    }
}

#[test]
fn negative_joint_vectors_are_refused_and_never_acted_on() {
    use golden::I2cDecoder;
    let mut checked = 0;
    for v in golden::I2C_NEGATIVE {
        let general_call = match v.decoder {
            I2cDecoder::GeneralCall => true,
            I2cDecoder::JointCommand => false,
            // Replies: not something a joint receives.
            _ => continue,
        };
        let addr = if general_call { golden::JOINT1 } else { v.addr };
        if !general_call
            && !(navi_protocol::i2c::JOINT_BASE_ADDR..navi_protocol::i2c::JOINT_BASE_ADDR + 6)
                .contains(&addr)
        {
            continue;
        }
        let mut arm = arm();
        let now = arm.now_ns();
        let j = joint(&mut arm, addr);
        let before = j.0.counters();
        let state = j.0.joint_state();
        j.address_matched(general_call, false);
        for &b in v.bytes {
            // Past the longest frame the joint NAKs: the rest is not sent.
            if !j.byte_written(b) {
                break;
            }
        }
        j.stop(now);
        let after = j.0.counters();
        let counted = frame_counters(after) > frame_counters(before);
        // An empty write is a bus scan: ignored, not counted.
        if v.error != FrameError::Empty {
            assert!(counted, "{}: not counted {after:?}", v.name);
        }
        assert_eq!(j.0.joint_state(), state, "{}: acted on", v.name);
        checked += 1;
        if !general_call && v.error != FrameError::Empty {
            let reply = read(j, navi_protocol::i2c::CommandReply::LEN, now + 1_000_000);
            let c = navi_protocol::i2c::CommandReply::decode(addr, &reply)
                .unwrap_or_else(|e| panic!("{}: {e}", v.name));
            assert!(
                matches!(
                    c.result,
                    CommandResult::Rejected {
                        reason: RejectReason::BadFrame,
                        ..
                    }
                ),
                "{}: {c:?}",
                v.name
            );
        }
    }
    assert!(
        checked >= 10,
        "only {checked} negative vectors reached a joint"
    );
}

#[test]
fn golden_latch_is_answered_with_its_sample_sequence() {
    let v = golden::GENERAL_CALLS
        .iter()
        .find(|v| v.name == "latch")
        .expect("latch vector");
    let navi_protocol::i2c::GeneralCall::Latch { sample_seq } = v.value else {
        panic!("latch vector is a LATCH");
    };
    let mut arm = arm();
    let now = arm.now_ns();
    let j = joint(&mut arm, golden::JOINT1);
    write(j, true, v.bytes, now);
    let reply = read(j, LatchedReply::LEN, now + 100_000);
    let latched = LatchedReply::decode(golden::JOINT1, &reply).expect("latched reply");
    assert!(latched.status.matches_seq(sample_seq), "{latched:?}");
    // A LATCH changes nothing: at t = 0 the power-up lock cycle still runs.
    assert_eq!(j.0.joint_state(), JointState::Transition);
}

/// Runs the master until it answered, collecting every frame it sent.
fn master_replies(arm: &mut EmulatedArm, bytes: &[u8]) -> Vec<MasterToHost> {
    arm.host_write(bytes);
    arm.run_for(Duration::from_millis(30)).expect("runs");
    let mut out = Vec::new();
    arm.host_read(&mut out);
    let mut acc = FrameAccumulator::<MAX_LINK_FRAME>::new();
    let mut msgs = Vec::new();
    for b in out {
        if let FeedEvent::Frame(f) = acc.push(b) {
            let (_, m) = decode_frame::<MasterToHost>(f).expect("the master's frames decode");
            msgs.push(m);
        }
    }
    msgs
}

#[test]
fn the_master_decodes_every_golden_host_frame() {
    let mut arm = arm();
    for v in golden::HOST_TO_MASTER {
        let replies = master_replies(&mut arm, v.bytes);
        let reply = replies
            .iter()
            .find(|m| m.reply_to() == Some(v.header.seq))
            .unwrap_or_else(|| {
                panic!(
                    "{}: no reply naming seq {}: {replies:?}",
                    v.name, v.header.seq
                )
            });
        assert!(
            !matches!(reply, MasterToHost::Nak { .. }),
            "{}: {reply:?}",
            v.name
        );
        if v.name == "hello" {
            assert!(
                matches!(
                    reply,
                    MasterToHost::HelloReply {
                        protocol_version: 1,
                        joint_count: 6,
                        ..
                    }
                ),
                "{reply:?}"
            );
        }
    }
}

#[test]
fn the_master_naks_every_golden_negative_frame_with_its_reason() {
    for v in golden::LINK_NEGATIVE {
        let mut arm = arm();
        let replies = master_replies(&mut arm, v.bytes);
        let want = match v.error {
            LinkError::Crc { .. } => Some(NakReason::Crc),
            LinkError::Cobs => Some(NakReason::Framing),
            LinkError::IncompatibleVersion { .. } => Some(NakReason::Version),
            LinkError::Decode => Some(NakReason::Decode),
            _ => None,
        };
        let naks: Vec<_> = replies
            .iter()
            .filter_map(|m| match m {
                MasterToHost::Nak { reason, .. } => Some(*reason),
                _ => None,
            })
            .collect();
        match want {
            Some(reason) => assert_eq!(naks, vec![reason], "{}: {replies:?}", v.name),
            None => assert!(naks.len() <= 1, "{}: {replies:?}", v.name),
        }
        // Nothing but the NAK: a damaged frame never causes an action.
        assert!(
            replies
                .iter()
                .all(|m| matches!(m, MasterToHost::Nak { .. })),
            "{}: {replies:?}",
            v.name
        );
    }
}
