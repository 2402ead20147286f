//! Host link: handshake, refusal, NAKs, retransmission cache, garbage.

mod common;

use common::{Host, LogEntry, Rig};
use navi_master::Session;
use navi_protocol::i2c::{opcode, GeneralCall, JointMode};
use navi_protocol::link::{
    abort_cause, ErrorCode, Header, HostToMaster, JointSel, MasterToHost, NakReason,
};
use navi_protocol::PROTOCOL_VERSION;
use proptest::prelude::*;

fn booted() -> Rig {
    let mut rig = Rig::new(6);
    rig.run_for(5_000);
    rig
}

fn motion_on_bus(rig: &Rig) -> bool {
    rig.bus.log.iter().any(|e| match e {
        LogEntry::Write { bytes, .. } => bytes[0] == opcode::PREPARE_MOVE,
        LogEntry::General(GeneralCall::Start { .. }) => true,
        _ => false,
    })
}

#[test]
fn hello_reply_carries_version_build_joints_and_clock() {
    let mut rig = booted();
    let now = rig.now_us();
    let seq = rig.host.hello(&mut rig.master, now);
    rig.run_for(1_000);
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::HelloReply {
            reply_to: seq,
            protocol_version: PROTOCOL_VERSION,
            firmware_build_id: 0xB1D0,
            joint_count: 6,
            bus_clock_hz: 400_000,
        }]
    );
    assert_eq!(rig.master.session(), Session::Connected);
    // Telemetry streams once connected.
    rig.run_for(10_000);
    assert!(rig.host.telemetry_count() >= 9);
}

#[test]
fn commands_before_the_handshake_are_refused() {
    let mut rig = booted();
    let seq = rig.send(HostToMaster::Move {
        move_id: 1,
        duration_ms: 10,
        targets_counts: heapless::Vec::from_slice(&[0; 6]).expect("fits"),
    });
    rig.run_for(5_000);
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Error {
            reply_to: seq,
            code: ErrorCode::NotHandshaken,
            joint: None,
            detail: 0
        }]
    );
    assert!(!motion_on_bus(&rig));
    assert_eq!(
        rig.host.telemetry_count(),
        0,
        "no telemetry before the handshake"
    );
}

#[test]
fn incompatible_hello_is_refused_and_session_stays_closed() {
    let mut rig = booted();
    // Body says v+1.
    let now = rig.now_us();
    let seq = rig.host.send(
        &mut rig.master,
        HostToMaster::Hello {
            protocol_version: PROTOCOL_VERSION + 1,
            host_build: 1,
        },
        now,
    );
    rig.run_for(1_000);
    // Our HelloReply (frozen layout) tells the host our version.
    assert!(matches!(
        rig.host.replies_to(seq).as_slice(),
        [MasterToHost::HelloReply {
            protocol_version: PROTOCOL_VERSION,
            ..
        }]
    ));
    assert_eq!(rig.master.session(), Session::AwaitingHello);
    let hb = rig.send(HostToMaster::Heartbeat);
    rig.run_for(1_000);
    assert!(matches!(
        rig.host.replies_to(hb).as_slice(),
        [MasterToHost::Error {
            code: ErrorCode::NotHandshaken,
            ..
        }]
    ));

    // Header says v+1 (a newer host): same refusal.
    let bytes = Host::frame(
        Header {
            version: PROTOCOL_VERSION + 1,
            seq: 77,
        },
        &HostToMaster::Hello {
            protocol_version: PROTOCOL_VERSION + 1,
            host_build: 1,
        },
    );
    let now = rig.now_us();
    rig.master.on_host_bytes(&bytes, now);
    rig.run_for(1_000);
    assert!(matches!(
        rig.host.replies_to(77).as_slice(),
        [MasterToHost::HelloReply {
            protocol_version: PROTOCOL_VERSION,
            ..
        }]
    ));
    assert_eq!(rig.master.session(), Session::AwaitingHello);

    // A non-Hello frame of another version is NAKed as such.
    let bytes = Host::frame(
        Header {
            version: PROTOCOL_VERSION + 1,
            seq: 78,
        },
        &HostToMaster::Heartbeat,
    );
    let now = rig.now_us();
    rig.master.on_host_bytes(&bytes, now);
    rig.run_for(1_000);
    assert_eq!(
        rig.host.replies_to(78),
        vec![MasterToHost::Nak {
            reply_to: 78,
            reason: NakReason::Version
        }]
    );
}

#[test]
fn retransmitted_request_is_answered_from_cache_not_re_executed() {
    let mut rig = Rig::new(6);
    rig.connect();
    let set_mode = |rig: &Rig| {
        rig.bus
            .log
            .iter()
            .filter(|e| matches!(e, LogEntry::Write { bytes, .. } if bytes[0] == opcode::SET_MODE))
            .count()
    };
    let now = rig.now_us();
    let msg = HostToMaster::SetMode {
        joint: JointSel::All,
        mode: JointMode::Active,
    };
    rig.host.send_seq(&mut rig.master, 40, msg.clone(), now);
    rig.run_for(20_000);
    assert_eq!(set_mode(&rig), 6);
    let now = rig.now_us();
    rig.host.send_seq(&mut rig.master, 40, msg, now);
    rig.run_for(5_000);
    assert_eq!(set_mode(&rig), 6, "not executed twice");
    assert_eq!(
        rig.host.replies_to(40),
        vec![
            MasterToHost::Ack { reply_to: 40 },
            MasterToHost::Ack { reply_to: 40 }
        ]
    );
    assert_eq!(rig.master.stats().cached_replies, 1);
}

#[test]
fn status_reports_every_joint() {
    let mut rig = Rig::new(6);
    rig.connect();
    let seq = rig.send(HostToMaster::GetStatus);
    rig.run_for(20_000);
    let replies = rig.host.replies_to(seq);
    let [MasterToHost::Status { joints, .. }] = replies.as_slice() else {
        panic!("expected one Status, got {replies:?}");
    };
    assert_eq!(joints.len(), 6);
    assert!(joints
        .iter()
        .enumerate()
        .all(|(i, r)| usize::from(r.joint) == i && r.status.is_some()));
}

#[test]
fn bad_joint_index_is_refused_before_the_bus() {
    let mut rig = Rig::new(6);
    rig.connect();
    let seq = rig.send(HostToMaster::Identify { joint: 6 });
    rig.run_for(2_000);
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Error {
            reply_to: seq,
            code: ErrorCode::BadJoint,
            joint: Some(6),
            detail: 6
        }]
    );
}

#[test]
fn corrupted_frame_is_naked_and_link_resyncs() {
    let mut rig = Rig::new(6);
    rig.connect();
    let mut bytes = Host::frame(Header::new(90), &HostToMaster::Heartbeat);
    bytes[2] ^= 0x01; // inside the COBS payload: CRC (or COBS) fails
    let now = rig.now_us();
    rig.master.on_host_bytes(&bytes, now);
    rig.run_for(1_000);
    let naks: Vec<_> = rig
        .host
        .replies()
        .into_iter()
        .filter(|m| matches!(m, MasterToHost::Nak { .. }))
        .collect();
    assert_eq!(naks.len(), 1, "{naks:?}");
    assert!(matches!(
        naks[0],
        MasterToHost::Nak {
            reason: NakReason::Crc | NakReason::Framing | NakReason::Decode,
            ..
        }
    ));
    // The next good frame is understood.
    let seq = rig.send(HostToMaster::Heartbeat);
    rig.run_for(1_000);
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Ack { reply_to: seq }]
    );
}

#[test]
fn overlong_frame_is_naked_as_overflow() {
    let mut rig = Rig::new(6);
    rig.connect();
    let now = rig.now_us();
    rig.master.on_host_bytes(&[0x55; 1_000], now);
    rig.master.on_host_bytes(&[0x00], now);
    rig.run_for(1_000);
    assert!(rig.host.replies().contains(&MasterToHost::Nak {
        reply_to: 0,
        reason: NakReason::Overflow
    }));
    let seq = rig.send(HostToMaster::Heartbeat);
    rig.run_for(1_000);
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Ack { reply_to: seq }]
    );
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, .. ProptestConfig::default() })]

    /// Arbitrary bytes on the link (in arbitrary chunks) never cause a move
    /// and never break the link: a good frame after a delimiter is answered.
    #[test]
    fn garbage_never_moves_and_link_recovers(
        chunks in proptest::collection::vec(proptest::collection::vec(any::<u8>(), 0..80), 0..8)
    ) {
        let mut rig = Rig::new(6);
        rig.connect();
        for chunk in &chunks {
            let now = rig.now_us();
            rig.master.on_host_bytes(chunk, now);
            rig.run_for(500);
        }
        prop_assert!(!motion_on_bus(&rig));
        let now = rig.now_us();
        rig.master.on_host_bytes(&[0x00], now);
        // A garbage frame may have been a (CRC-valid) request only with
        // negligible probability; the fresh seq below is never cached.
        let seq = rig.host.send(&mut rig.master, HostToMaster::Heartbeat, now);
        rig.run_for(1_000);
        let ack = MasterToHost::Ack { reply_to: seq };
        prop_assert!(rig.host.replies_to(seq).contains(&ack), "no Ack for seq {}", seq);
    }
}

#[test]
fn estop_is_obeyed_even_before_the_handshake() {
    let mut rig = booted();
    let seq = rig.send(HostToMaster::Estop);
    rig.run_for(2_000);
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Ack { reply_to: seq }]
    );
    assert_eq!(rig.bus.count_general(|g| *g == GeneralCall::Estop), 1);
    assert!(rig
        .bus
        .joints
        .iter()
        .all(|j| j.estops == 1 && j.brake_locked));
}

#[test]
fn stop_is_obeyed_even_before_the_handshake() {
    let mut rig = booted();
    let seq = rig.send(HostToMaster::Stop);
    rig.run_for(2_000);
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Ack { reply_to: seq }]
    );
    assert_eq!(rig.bus.count_general(|g| *g == GeneralCall::Stop), 1);
    assert!(rig.bus.joints.iter().all(|j| j.stops == 1));
    assert_eq!(rig.master.session(), Session::AwaitingHello);
}

#[test]
fn stop_with_another_header_version_is_naked_not_obeyed() {
    let mut rig = booted();
    let bytes = Host::frame(
        Header {
            version: PROTOCOL_VERSION + 1,
            seq: 5,
        },
        &HostToMaster::Stop,
    );
    let now = rig.now_us();
    rig.master.on_host_bytes(&bytes, now);
    rig.run_for(2_000);
    assert_eq!(
        rig.host.replies_to(5),
        vec![MasterToHost::Nak {
            reply_to: 5,
            reason: NakReason::Version
        }]
    );
    assert_eq!(rig.bus.count_general(|g| *g == GeneralCall::Stop), 0);
}

fn move_msg(move_id: u8, duration_ms: u16) -> HostToMaster {
    HostToMaster::Move {
        move_id,
        duration_ms,
        targets_counts: heapless::Vec::from_slice(&[100, 200, 300, 400, 500, 600])
            .expect("6 targets"),
    }
}

fn prepares(rig: &Rig) -> u32 {
    rig.bus.joints.iter().map(|j| j.prepares_received).sum()
}

fn starts(rig: &Rig) -> usize {
    rig.bus
        .count_general(|g| matches!(g, GeneralCall::Start { .. }))
}

fn stale(reply_to: u16, last: u16) -> MasterToHost {
    MasterToHost::Error {
        reply_to,
        code: ErrorCode::Stale,
        joint: None,
        detail: i32::from(last),
    }
}

#[test]
fn retransmitted_old_move_after_a_later_request_is_stale_and_moves_nothing() {
    let mut rig = Rig::new(6);
    rig.connect();
    let mv = rig.send(move_msg(5, 10));
    rig.run_for(40_000);
    assert_eq!(
        rig.host.replies_to(mv),
        vec![MasterToHost::Ack { reply_to: mv }]
    );
    assert!(rig
        .host
        .replies()
        .contains(&MasterToHost::MoveDone { move_id: 5 }));
    let (prepared, started) = (prepares(&rig), starts(&rig));
    assert_eq!((prepared, started), (6, 1));
    let hb = rig.send(HostToMaster::Heartbeat);
    rig.run_for(1_000);
    // The host's Move frame turns up again (a late copy), with its old seq.
    let now = rig.now_us();
    rig.host.send_seq(&mut rig.master, mv, move_msg(5, 10), now);
    rig.run_for(40_000);
    assert_eq!(
        rig.host.replies_to(mv),
        vec![MasterToHost::Ack { reply_to: mv }, stale(mv, hb)]
    );
    assert_eq!(
        (prepares(&rig), starts(&rig)),
        (prepared, started),
        "ran again"
    );
    assert_eq!(rig.master.stats().stale_requests, 1);
    // The window did not move: the next request runs normally.
    let hb2 = rig.send(HostToMaster::Heartbeat);
    rig.run_for(1_000);
    assert_eq!(
        rig.host.replies_to(hb2),
        vec![MasterToHost::Ack { reply_to: hb2 }]
    );
}

#[test]
fn move_aborted_by_stop_keeps_its_error_cached_and_never_runs_on_retransmission() {
    let mut rig = Rig::new(6);
    rig.connect();
    // Both arrive before the master touches the bus: nothing is prepared.
    let mv = rig.send(move_msg(7, 200));
    let stop = rig.send(HostToMaster::Stop);
    rig.run_for(5_000);
    let aborted = MasterToHost::Error {
        reply_to: mv,
        code: ErrorCode::Aborted,
        joint: None,
        detail: abort_cause::STOP,
    };
    assert_eq!(rig.host.replies_to(mv), vec![aborted.clone()]);
    assert_eq!(
        rig.host.replies_to(stop),
        vec![MasterToHost::Ack { reply_to: stop }]
    );
    // The host missed the Error and retransmits the Move: the Stop's Ack
    // did not evict the Move's reply, so it gets the Error again.
    let now = rig.now_us();
    rig.host
        .send_seq(&mut rig.master, mv, move_msg(7, 200), now);
    rig.run_for(40_000);
    assert_eq!(rig.host.replies_to(mv), vec![aborted.clone(), aborted]);
    assert_eq!(rig.master.stats().cached_replies, 1);
    // After a later request the same copy is stale.
    let hb = rig.send(HostToMaster::Heartbeat);
    rig.run_for(1_000);
    let now = rig.now_us();
    rig.host
        .send_seq(&mut rig.master, mv, move_msg(7, 200), now);
    rig.run_for(40_000);
    assert_eq!(rig.host.replies_to(mv).last(), Some(&stale(mv, hb)));
    assert_eq!(prepares(&rig), 0, "no PREPARE_MOVE ever");
    assert_eq!(starts(&rig), 0, "no START ever");
    assert!(!motion_on_bus(&rig));
}

#[test]
fn hello_resets_the_window_for_a_new_host_process() {
    let mut rig = Rig::new(6);
    rig.connect();
    let now = rig.now_us();
    rig.host
        .send_seq(&mut rig.master, 500, HostToMaster::Heartbeat, now);
    rig.run_for(1_000);
    // A second host process starts at seq 1 again: refused without Hello...
    let now = rig.now_us();
    rig.host
        .send_seq(&mut rig.master, 2, HostToMaster::Heartbeat, now);
    rig.run_for(1_000);
    assert_eq!(rig.host.replies_to(2), vec![stale(2, 500)]);
    // ...accepted after its Hello (seq 1), even though 1 < 500.
    rig.host.seq = 0;
    let now = rig.now_us();
    let hello = rig.host.hello(&mut rig.master, now);
    assert_eq!(hello, 1);
    let hb = rig.send(HostToMaster::Heartbeat);
    rig.run_for(1_000);
    // Both sessions' Hellos had seq 1.
    assert!(matches!(
        rig.host.replies_to(hello).as_slice(),
        [
            MasterToHost::HelloReply { .. },
            MasterToHost::HelloReply { .. }
        ]
    ));
    assert_eq!(
        rig.host.replies_to(hb),
        vec![stale(2, 500), MasterToHost::Ack { reply_to: hb }]
    );
}

#[test]
fn window_follows_the_host_across_the_wrap_that_skips_zero() {
    let mut rig = Rig::new(6);
    rig.connect();
    let identifies = |rig: &Rig| {
        rig.bus
            .log
            .iter()
            .filter(|e| matches!(e, LogEntry::Write { bytes, .. } if bytes[0] == opcode::IDENTIFY))
            .count()
    };
    let before = identifies(&rig);
    // Half-space jumps are new (1 -> 0x7FFF -> 0xFFFE), then the wrap.
    for seq in [0x7FFF, 0xFFFE, 0xFFFF, 1, 2] {
        let now = rig.now_us();
        rig.host.send_seq(
            &mut rig.master,
            seq,
            HostToMaster::Identify { joint: 0 },
            now,
        );
        rig.run_for(2_000);
        // (Seq 1 was also the Hello's: look at the newest reply.)
        assert!(
            matches!(
                rig.host.replies_to(seq).last(),
                Some(MasterToHost::Identity { .. })
            ),
            "seq {seq}: {:?}",
            rig.host.replies_to(seq)
        );
    }
    assert_eq!(identifies(&rig) - before, 5);
    // 0xFFFF is behind 2 now.
    let now = rig.now_us();
    rig.host.send_seq(
        &mut rig.master,
        0xFFFF,
        HostToMaster::Identify { joint: 0 },
        now,
    );
    rig.run_for(2_000);
    assert_eq!(rig.host.replies_to(0xFFFF).last(), Some(&stale(0xFFFF, 2)));
    assert_eq!(identifies(&rig) - before, 5);
}

#[test]
fn stop_is_obeyed_whatever_its_seq_and_leaves_the_window_alone() {
    let mut rig = Rig::new(6);
    rig.connect();
    let now = rig.now_us();
    rig.host
        .send_seq(&mut rig.master, 500, HostToMaster::Heartbeat, now);
    rig.run_for(1_000);
    // An emergency tool with its own numbering: an old seq, still obeyed.
    let now = rig.now_us();
    rig.host
        .send_seq(&mut rig.master, 3, HostToMaster::Stop, now);
    rig.run_for(2_000);
    assert_eq!(rig.bus.count_general(|g| *g == GeneralCall::Stop), 1);
    assert_eq!(
        rig.host.replies_to(3),
        vec![MasterToHost::Ack { reply_to: 3 }]
    );
    // Repeated: obeyed again (stopping twice is harmless), not from cache.
    let now = rig.now_us();
    rig.host
        .send_seq(&mut rig.master, 3, HostToMaster::Stop, now);
    rig.run_for(2_000);
    assert_eq!(rig.bus.count_general(|g| *g == GeneralCall::Stop), 2);
    // A seq far ahead does not make the session's next request stale.
    let now = rig.now_us();
    rig.host
        .send_seq(&mut rig.master, 20_000, HostToMaster::Estop, now);
    rig.run_for(2_000);
    assert_eq!(rig.bus.count_general(|g| *g == GeneralCall::Estop), 1);
    let now = rig.now_us();
    rig.host
        .send_seq(&mut rig.master, 501, HostToMaster::Heartbeat, now);
    rig.run_for(1_000);
    assert_eq!(
        rig.host.replies_to(501),
        vec![MasterToHost::Ack { reply_to: 501 }]
    );
    // The window is still the session's: 500 is a repeat, 4 is stale.
    let now = rig.now_us();
    rig.host
        .send_seq(&mut rig.master, 4, HostToMaster::Heartbeat, now);
    rig.run_for(1_000);
    assert_eq!(rig.host.replies_to(4), vec![stale(4, 501)]);
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 32, .. ProptestConfig::default() })]

    /// Whatever order seqs arrive in (retransmissions, late copies, jumps),
    /// a request is executed exactly when its seq is new against the last
    /// executed one, and every arrival gets exactly one answer.
    #[test]
    fn a_request_runs_only_when_its_seq_is_new(
        start in any::<u16>(),
        steps in proptest::collection::vec(prop_oneof![
            3 => 1u16..4,          // the next request(s)
            2 => Just(0u16),        // retransmission
            2 => 0xFFF0u16..=0xFFFF, // a late copy of a recent one
            1 => any::<u16>(),      // anything
        ], 1..12)
    ) {
        use navi_protocol::link::{seq_age, SeqAge};
        let mut rig = Rig::new(6);
        rig.connect();
        let hello = rig.host.seq;
        let identifies = |rig: &Rig| {
            rig.bus
                .log
                .iter()
                .filter(|e| matches!(e, LogEntry::Write { bytes, .. } if bytes[0] == opcode::IDENTIFY))
                .count()
        };
        let base = identifies(&rig);
        let mut last = hello;
        let mut seq = start;
        let mut expected_runs = 0;
        for step in steps {
            seq = seq.wrapping_add(step);
            let before = rig.host.replies_to(seq).len();
            let now = rig.now_us();
            rig.host.send_seq(&mut rig.master, seq, HostToMaster::Identify { joint: 0 }, now);
            rig.run_for(2_000);
            let replies = rig.host.replies_to(seq);
            prop_assert_eq!(replies.len(), before + 1, "seq {}: {:?}", seq, replies);
            let got = replies.last().cloned();
            match seq_age(last, seq) {
                SeqAge::New => {
                    expected_runs += 1;
                    last = seq;
                    prop_assert!(matches!(got, Some(MasterToHost::Identity { .. })), "{:?}", got);
                }
                // The Hello's seq repeated: its cached HelloReply.
                SeqAge::Repeat if seq == hello => {
                    prop_assert!(matches!(got, Some(MasterToHost::HelloReply { .. })), "{:?}", got);
                }
                SeqAge::Repeat => {
                    prop_assert!(matches!(got, Some(MasterToHost::Identity { .. })), "{:?}", got);
                }
                SeqAge::Stale => prop_assert_eq!(got, Some(stale(seq, last))),
            }
            prop_assert_eq!(identifies(&rig) - base, expected_runs);
        }
    }
}
