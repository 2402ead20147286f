//! Bus budget: the 6-joint full-state cycle fits 0.8 ms at 400 kHz, and how
//! far it is from the wire minimum. The numbers here are the ones in
//! docs/PROTOCOL.md.

use navi_protocol::i2c::{GeneralCall, JointCommand, LatchedReply, StatusReply};
use navi_protocol::timing::{full_state_cycle_ns, wire_min_cycle_ns, BusTiming, Transaction};

#[test]
fn six_joints_at_400khz_fit_the_budget() {
    let cycle = full_state_cycle_ns(6, &BusTiming::FAST);
    let min = wire_min_cycle_ns(6, &BusTiming::FAST);
    assert_eq!(cycle, 782_500);
    assert_eq!(min, 467_500);
    assert!(cycle <= 800_000, "cycle {cycle} ns over the 0.8 ms budget");
    assert!(cycle > min);
    // The thesis system needed 1.6 ms; we need less than half.
    assert!(cycle * 2 < 1_600_000);
}

#[test]
fn six_joints_at_1mhz_and_100khz() {
    assert_eq!(full_state_cycle_ns(6, &BusTiming::FAST_PLUS), 313_140);
    assert_eq!(wire_min_cycle_ns(6, &BusTiming::FAST_PLUS), 187_140);
    assert_eq!(full_state_cycle_ns(6, &BusTiming::STANDARD), 3_148_900);
    assert_eq!(wire_min_cycle_ns(6, &BusTiming::STANDARD), 1_888_900);
}

#[test]
fn hand_computed_cycle_parts() {
    let t = BusTiming::FAST;
    // LATCH: START + (address + opcode + arg + PEC) x 9 bits + STOP + tBUF
    // = 600 + 36 x 2500 + 600 + 1300 ns.
    let latch = t.transaction_time_ns(&Transaction::write(GeneralCall::LEN));
    assert_eq!(latch, 600 + 36 * 2_500 + 600 + 1_300);
    // Latched read: (address + angle 2 + status + PEC) x 9 bits.
    let read = t.transaction_time_ns(&Transaction::read(LatchedReply::LEN));
    assert_eq!(read, 600 + 45 * 2_500 + 600 + 1_300);
    assert_eq!(full_state_cycle_ns(6, &t), latch + 6 * read);
    assert_eq!(full_state_cycle_ns(0, &t), latch);
}

#[test]
fn frames_build_transactions_directly() {
    let t = BusTiming::FAST;
    let cmd = JointCommand::PrepareMove {
        target_counts: 1,
        duration_ms: 2,
        move_id: 3,
    };
    let frame = cmd.encode(0x21);
    // A PREPARE_MOVE write then its 4-byte reply: 8 + 5 bytes of 9 bits.
    let write = t.transaction_time_ns(&Transaction::write(frame.len()));
    let read = t.transaction_time_ns(&Transaction::read(cmd.reply_len()));
    assert_eq!(write, 600 + 8 * 9 * 2_500 + 600 + 1_300);
    assert_eq!(read, 115_000);
    // READ_STATUS as one write_read with a repeated START.
    let status = t.transaction_time_ns(&Transaction::write_read(
        JointCommand::SHORT_LEN,
        StatusReply::LEN,
    ));
    assert_eq!(
        status,
        600 + (1 + 4 + 1 + 11) * 9 * 2_500 + (600 + 600) + 600 + 1_300
    );
}

#[test]
fn more_joints_cost_more_and_extreme_inputs_saturate() {
    let t = BusTiming::FAST;
    for j in 0..u8::MAX {
        assert!(full_state_cycle_ns(j + 1, &t) > full_state_cycle_ns(j, &t));
        assert!(wire_min_cycle_ns(j, &t) < full_state_cycle_ns(j, &t));
    }
    // usize::MAX bytes must not overflow: the bit count saturates, so the
    // result is huge (u64::MAX ns of clock / 400 kHz), not a panic.
    let huge = t.transaction_time_ns(&Transaction::write(usize::MAX));
    assert!(huge >= u64::MAX / 400_000, "{huge}");
}
