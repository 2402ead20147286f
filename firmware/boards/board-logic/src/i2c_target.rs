//! The STM32F4 I2C (v1) block as the chain's target, event by event, feeding
//! the joint core's byte-level target state machine.
//!
//! embassy-stm32 0.6 does support target mode with general call on this
//! block (`I2c::into_slave_multimaster` + `SlaveAddrConfig`), but as whole
//! transactions (`listen`, then `respond_to_write`/`respond_to_read` with
//! DMA buffers): the reply must be known before the master clocks it and
//! every byte is ACKed. The core works the other way round, one call per bus
//! event with a per-byte ACK decision. So the joint image lets embassy set
//! the peripheral up (clocks, pins, timing, own address, general call, ACK)
//! and then drives the event and error interrupts itself through
//! [`TargetRegs`] (RM0383 18.3.3), calling [`TargetEvents`] in bus order:
//!
//! | bus event                        | register evidence          | core call         |
//! |----------------------------------|----------------------------|-------------------|
//! | own address or general call      | SR1.ADDR, SR2.GENCALL/TRA  | `address_matched` |
//! | byte from the master             | SR1.RXNE                   | `byte_written`    |
//! | master wants a byte              | SR1.TXE (while addressed)  | `byte_requested`  |
//! | stop after a write               | SR1.STOPF                  | `stop`            |
//! | master NAKs the last read byte   | SR1.AF (error interrupt)   | `stop`            |
//! | bus error (misplaced start/stop) | SR1.BERR (error interrupt) | `stop`            |
//!
//! Details that matter on the wire:
//! - clock stretching stays on (NOSTRETCH=0): interrupt latency slows the bus
//!   instead of corrupting it;
//! - a byte still in DR is delivered before a repeated start that is
//!   already pending (RXNE and ADDR can be set together), so the core sees
//!   the write frame complete before the new address;
//! - `byte_written` returning `false` clears CR1.ACK: the byte that caused it
//!   was already ACKed by the hardware (RXNE rises after the ACK bit), so the
//!   NAK applies to the bytes that follow, until the next address match;
//! - the F4 asks for one byte past the end of a read (TXE rises once more
//!   before the master's NAK), so `byte_requested` runs once past the reply;
//!   that byte is never clocked out;
//! - buffer interrupts (RXNE/TXE) are enabled only while addressed, so a
//!   TXE left set after the master's NAK cannot storm;
//! - every transaction gets exactly one `stop`, however it ended (stop
//!   condition, final NAK, bus error, or both a NAK and a stop).

use crate::i2c_recovery::{TargetStuckWatch, TARGET_STUCK_MS};

/// The SR1 flags the driver looks at, from one register read.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Sr1 {
    pub addr: bool,
    pub rxne: bool,
    pub txe: bool,
    pub stopf: bool,
    pub af: bool,
    pub berr: bool,
    pub ovr: bool,
    /// ARLO, TIMEOUT or PECERR: controller-mode / SMBus flags a target
    /// never needs; cleared when seen.
    pub other_error: bool,
}

/// The SR2 flags of an address match.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Sr2 {
    /// Matched the general call address (0).
    pub gencall: bool,
    /// Transmitter: the master reads from us.
    pub tra: bool,
}

/// Register access to one I2C v1 block (implemented with
/// `embassy_stm32::pac` on the board, with a fake in tests).
pub trait TargetRegs {
    /// Reads SR1.
    fn sr1(&mut self) -> Sr1;
    /// Reads SR2 (after an SR1 read this clears ADDR).
    fn sr2(&mut self) -> Sr2;
    /// Reads the received byte (clears RXNE).
    fn read_dr(&mut self) -> u8;
    /// Writes the byte to send (clears TXE).
    fn write_dr(&mut self, byte: u8);
    /// CR1.ACK; a CR1 write after an SR1 read also clears STOPF.
    fn set_ack(&mut self, ack: bool);
    /// CR2.ITBUFEN (RXNE/TXE interrupts).
    fn set_buffer_interrupts(&mut self, on: bool);
    /// Clears SR1's AF flag (write 0).
    fn clear_af(&mut self);
    /// Clears SR1's BERR flag.
    fn clear_berr(&mut self);
    /// Clears SR1's OVR flag.
    fn clear_ovr(&mut self);
    /// Clears ARLO, TIMEOUT and PECERR.
    fn clear_other_errors(&mut self);
    /// SR2.BUSY: a transaction is on the bus as this block sees it.
    fn bus_busy(&mut self) -> bool;
    /// Resets a stuck block (CR1.SWRST) and configures it again as it was
    /// (timing, own address, general call, ACK, event/error interrupts),
    /// buffer interrupts off.
    fn reset_block(&mut self);
}

/// The core's side of the target: one call per bus event.
pub trait TargetEvents {
    /// Own address (or the general call) matched; `read` = the master reads.
    fn address_matched(&mut self, general_call: bool, read: bool);
    /// A byte written by the master; `false` = NAK what follows.
    fn byte_written(&mut self, byte: u8) -> bool;
    /// The next byte to send to the master.
    fn byte_requested(&mut self) -> u8;
    /// The transaction ended (stop, the master's final NAK, or a bus error).
    fn stop(&mut self);
}

/// Where the target is within a bus transaction.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum TargetState {
    /// Not addressed.
    Idle,
    /// Addressed for a write (by address or by general call).
    Receiving { general_call: bool },
    /// Addressed for a read.
    Transmitting,
}

/// Bus-level error counts (for logs; the core counts bad frames itself).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct TargetErrors {
    pub bus_errors: u32,
    pub overruns: u32,
    /// Bytes received while not addressed for a write (dropped).
    pub stray_bytes: u32,
    /// Resets of a block found stuck ([`I2cTarget::check_stuck`]).
    pub stuck_resets: u32,
}

/// The interrupt driver: call [`I2cTarget::on_event`] from the event
/// interrupt and [`I2cTarget::on_error`] from the error interrupt.
pub struct I2cTarget<R> {
    regs: R,
    state: TargetState,
    errors: TargetErrors,
    /// Interrupts handled (wraps): progress for the stuck watch.
    interrupts: u32,
    stuck_watch: TargetStuckWatch,
}

impl<R: TargetRegs> I2cTarget<R> {
    /// Takes over a block already configured as a target (own address,
    /// general call, ACK on, event and error interrupts enabled). Buffer
    /// interrupts stay off until the first address match.
    pub fn new(mut regs: R) -> Self {
        regs.set_buffer_interrupts(false);
        I2cTarget {
            regs,
            state: TargetState::Idle,
            errors: TargetErrors::default(),
            interrupts: 0,
            stuck_watch: TargetStuckWatch::new(TARGET_STUCK_MS),
        }
    }

    /// Call from `poll` (about every 1 ms): when the block has been busy or
    /// inside a transaction with no interrupt for
    /// [`crate::i2c_recovery::TARGET_STUCK_MS`], it is reset (SWRST and
    /// reconfigured) and a transaction in progress gets its `stop`, so the
    /// core drops the partial frame. Returns whether it reset the block.
    pub fn check_stuck(&mut self, now_ms: u32, core: &mut impl TargetEvents) -> bool {
        let busy = self.regs.bus_busy();
        let in_transaction = self.state != TargetState::Idle;
        if !self
            .stuck_watch
            .check(now_ms, busy, in_transaction, self.interrupts)
        {
            return false;
        }
        self.errors.stuck_resets = self.errors.stuck_resets.wrapping_add(1);
        self.regs.reset_block();
        if self.state != TargetState::Idle {
            core.stop();
            self.set_state(TargetState::Idle);
        }
        true
    }

    pub fn state(&self) -> TargetState {
        self.state
    }

    pub fn errors(&self) -> TargetErrors {
        self.errors
    }

    /// The registers (tests inspect their fake).
    pub fn regs(&self) -> &R {
        &self.regs
    }

    /// The only writer of `state`.
    fn set_state(&mut self, to: TargetState) {
        if self.state != to {
            #[cfg(feature = "defmt")]
            defmt::trace!("i2c target: {} => {}", self.state, to);
            self.state = to;
        }
    }

    /// The event interrupt: address match, data, stop.
    pub fn on_event(&mut self, core: &mut impl TargetEvents) {
        self.interrupts = self.interrupts.wrapping_add(1);
        let sr1 = self.regs.sr1();
        // A byte of the current write goes before a repeated start that may
        // already be pending (ADDR set together with RXNE).
        if sr1.rxne {
            let byte = self.regs.read_dr();
            match self.state {
                // Written to us (or to everyone): the core decides.
                TargetState::Receiving { .. } => {
                    if !core.byte_written(byte) {
                        self.regs.set_ack(false);
                    }
                }
                // Not addressed for a write: dropped, counted.
                TargetState::Idle | TargetState::Transmitting => {
                    self.errors.stray_bytes = self.errors.stray_bytes.wrapping_add(1);
                }
            }
        }
        if sr1.addr {
            // ADDR clears by reading SR1 then SR2; DR may have been read in
            // between, so read SR1 again first.
            let _ = self.regs.sr1();
            let sr2 = self.regs.sr2();
            // A new transaction re-arms ACK (a NAK lasts one frame).
            self.regs.set_ack(true);
            self.regs.set_buffer_interrupts(true);
            core.address_matched(sr2.gencall, sr2.tra);
            self.set_state(if sr2.tra {
                TargetState::Transmitting
            } else {
                TargetState::Receiving {
                    general_call: sr2.gencall,
                }
            });
        }
        // Read again: clearing ADDR of a read raises TXE.
        let sr1 = self.regs.sr1();
        if sr1.txe && self.state == TargetState::Transmitting {
            let byte = core.byte_requested();
            self.regs.write_dr(byte);
        }
        if sr1.stopf {
            // STOPF clears by the SR1 read above then a CR1 write.
            self.end_transaction(core);
        }
    }

    /// The error interrupt: the master's final NAK of a read, bus errors,
    /// overruns.
    pub fn on_error(&mut self, core: &mut impl TargetEvents) {
        self.interrupts = self.interrupts.wrapping_add(1);
        let sr1 = self.regs.sr1();
        if sr1.af {
            // The normal end of a read: the master NAKs its last byte.
            self.regs.clear_af();
            self.end_transaction(core);
        }
        if sr1.berr {
            self.errors.bus_errors = self.errors.bus_errors.wrapping_add(1);
            self.regs.clear_berr();
            // A partial frame: the core drops it at the stop (length/PEC).
            self.end_transaction(core);
        }
        if sr1.ovr {
            // Cannot happen with clock stretching on; counted if it does.
            self.errors.overruns = self.errors.overruns.wrapping_add(1);
            self.regs.clear_ovr();
        }
        if sr1.other_error {
            self.regs.clear_other_errors();
        }
    }

    fn end_transaction(&mut self, core: &mut impl TargetEvents) {
        self.regs.set_buffer_interrupts(false);
        // Also the CR1 write that clears STOPF.
        self.regs.set_ack(true);
        if self.state != TargetState::Idle {
            core.stop();
            self.set_state(TargetState::Idle);
        }
    }
}

#[cfg(test)]
mod tests {
    extern crate std;
    use std::vec::Vec;

    use super::*;

    /// An I2C v1 block as the driver sees it: flags the test (playing the
    /// master) sets, cleared the way the hardware clears them.
    #[derive(Default)]
    struct FakeRegs {
        sr1: Sr1,
        sr2: Sr2,
        /// SR1 was read since ADDR was set (so an SR2 read clears ADDR).
        sr1_read: bool,
        rx_byte: u8,
        /// Bytes the driver put in DR, in order.
        tx: Vec<u8>,
        ack: bool,
        buffer_interrupts: bool,
        busy: bool,
        resets: u32,
    }

    impl TargetRegs for FakeRegs {
        fn sr1(&mut self) -> Sr1 {
            self.sr1_read = true;
            self.sr1
        }
        fn sr2(&mut self) -> Sr2 {
            if self.sr1_read && self.sr1.addr {
                self.sr1.addr = false;
                // A transmitter's DR is empty once ADDR is cleared.
                self.sr1.txe = self.sr2.tra;
            }
            self.sr2
        }
        fn read_dr(&mut self) -> u8 {
            self.sr1.rxne = false;
            self.rx_byte
        }
        fn write_dr(&mut self, byte: u8) {
            self.sr1.txe = false;
            self.tx.push(byte);
        }
        fn set_ack(&mut self, ack: bool) {
            self.ack = ack;
            if self.sr1_read {
                self.sr1.stopf = false;
            }
        }
        fn set_buffer_interrupts(&mut self, on: bool) {
            self.buffer_interrupts = on;
        }
        fn clear_af(&mut self) {
            self.sr1.af = false;
        }
        fn clear_berr(&mut self) {
            self.sr1.berr = false;
        }
        fn clear_ovr(&mut self) {
            self.sr1.ovr = false;
        }
        fn clear_other_errors(&mut self) {
            self.sr1.other_error = false;
        }
        fn bus_busy(&mut self) -> bool {
            self.busy
        }
        fn reset_block(&mut self) {
            self.resets += 1;
            self.busy = false;
            self.sr1 = Sr1::default();
            self.ack = true;
            self.buffer_interrupts = false;
        }
    }

    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    enum Ev {
        Addr { general_call: bool, read: bool },
        Written(u8),
        Requested,
        Stop,
    }

    /// Records the events; NAKs from the `nak_from`-th written byte on;
    /// answers reads with 0xA0, 0xA1, ...
    #[derive(Default)]
    struct FakeCore {
        events: Vec<Ev>,
        written: usize,
        nak_from: Option<usize>,
        next_reply: u8,
    }

    impl TargetEvents for FakeCore {
        fn address_matched(&mut self, general_call: bool, read: bool) {
            self.events.push(Ev::Addr { general_call, read });
            self.next_reply = 0xA0;
        }
        fn byte_written(&mut self, byte: u8) -> bool {
            self.events.push(Ev::Written(byte));
            self.written += 1;
            self.nak_from.is_none_or(|n| self.written < n)
        }
        fn byte_requested(&mut self) -> u8 {
            self.events.push(Ev::Requested);
            let b = self.next_reply;
            self.next_reply = self.next_reply.wrapping_add(1);
            b
        }
        fn stop(&mut self) {
            self.events.push(Ev::Stop);
        }
    }

    fn target() -> I2cTarget<FakeRegs> {
        I2cTarget::new(FakeRegs {
            ack: true,
            buffer_interrupts: true,
            ..FakeRegs::default()
        })
    }

    /// The master addresses us; the event interrupt runs.
    fn address(t: &mut I2cTarget<FakeRegs>, core: &mut FakeCore, general_call: bool, read: bool) {
        t.regs.sr1.addr = true;
        t.regs.sr1_read = false;
        t.regs.sr2 = Sr2 {
            gencall: general_call,
            tra: read,
        };
        t.on_event(core);
    }

    fn write_byte(t: &mut I2cTarget<FakeRegs>, core: &mut FakeCore, byte: u8) {
        t.regs.rx_byte = byte;
        t.regs.sr1.rxne = true;
        t.on_event(core);
    }

    fn stop(t: &mut I2cTarget<FakeRegs>, core: &mut FakeCore) {
        t.regs.sr1.stopf = true;
        t.regs.sr1_read = false;
        t.on_event(core);
    }

    /// The master clocked out DR and wants the next byte.
    fn read_byte(t: &mut I2cTarget<FakeRegs>, core: &mut FakeCore) {
        t.regs.sr1.txe = true;
        t.on_event(core);
    }

    fn master_nak(t: &mut I2cTarget<FakeRegs>, core: &mut FakeCore) {
        t.regs.sr1.af = true;
        t.regs.sr1.txe = false;
        t.on_error(core);
    }

    #[test]
    fn write_transaction_reaches_the_core_in_order() {
        let (mut t, mut core) = (target(), FakeCore::default());
        assert!(
            !t.regs().buffer_interrupts,
            "buffer interrupts wait for an address match"
        );
        address(&mut t, &mut core, false, false);
        assert!(t.regs().buffer_interrupts);
        assert_eq!(
            t.state(),
            TargetState::Receiving {
                general_call: false
            }
        );
        for b in [0x10, 0x20, 0x30] {
            write_byte(&mut t, &mut core, b);
        }
        stop(&mut t, &mut core);
        assert_eq!(
            core.events,
            [
                Ev::Addr {
                    general_call: false,
                    read: false
                },
                Ev::Written(0x10),
                Ev::Written(0x20),
                Ev::Written(0x30),
                Ev::Stop
            ]
        );
        assert_eq!(t.state(), TargetState::Idle);
        assert!(!t.regs().sr1.stopf, "STOPF cleared");
        assert!(!t.regs().buffer_interrupts);
        assert!(t.regs().ack);
    }

    #[test]
    fn general_call_is_reported_as_such() {
        let (mut t, mut core) = (target(), FakeCore::default());
        address(&mut t, &mut core, true, false);
        assert_eq!(t.state(), TargetState::Receiving { general_call: true });
        write_byte(&mut t, &mut core, 0x01);
        stop(&mut t, &mut core);
        assert_eq!(
            core.events,
            [
                Ev::Addr {
                    general_call: true,
                    read: false
                },
                Ev::Written(0x01),
                Ev::Stop
            ]
        );
    }

    #[test]
    fn read_transaction_sends_the_core_bytes_and_ends_on_the_final_nak() {
        let (mut t, mut core) = (target(), FakeCore::default());
        // Clearing ADDR raises TXE: the first byte is loaded in the same ISR.
        address(&mut t, &mut core, false, true);
        assert_eq!(t.regs().tx, [0xA0]);
        read_byte(&mut t, &mut core);
        read_byte(&mut t, &mut core);
        // The F4's extra TXE before the master's NAK: one byte past a
        // 3-byte reply is requested (and never clocked out).
        read_byte(&mut t, &mut core);
        master_nak(&mut t, &mut core);
        assert_eq!(t.regs().tx, [0xA0, 0xA1, 0xA2, 0xA3]);
        assert_eq!(
            core.events,
            [
                Ev::Addr {
                    general_call: false,
                    read: true
                },
                Ev::Requested,
                Ev::Requested,
                Ev::Requested,
                Ev::Requested,
                Ev::Stop
            ]
        );
        assert_eq!(t.state(), TargetState::Idle);
        assert!(!t.regs().sr1.af, "AF cleared");
        assert!(!t.regs().buffer_interrupts, "no TXE storm after the NAK");
        // A TXE left set after the end is not answered.
        t.regs.sr1.txe = true;
        t.on_event(&mut core);
        assert_eq!(t.regs().tx.len(), 4);
    }

    #[test]
    fn pending_byte_goes_before_a_repeated_start() {
        let (mut t, mut core) = (target(), FakeCore::default());
        address(&mut t, &mut core, false, false);
        write_byte(&mut t, &mut core, 0x42);
        // Last byte still in DR when the repeated start's address matches:
        // both flags in one interrupt.
        t.regs.rx_byte = 0x43;
        t.regs.sr1.rxne = true;
        t.regs.sr1.addr = true;
        t.regs.sr1_read = false;
        t.regs.sr2 = Sr2 {
            gencall: false,
            tra: true,
        };
        t.on_event(&mut core);
        master_nak(&mut t, &mut core);
        assert_eq!(
            core.events,
            [
                Ev::Addr {
                    general_call: false,
                    read: false
                },
                Ev::Written(0x42),
                Ev::Written(0x43),
                Ev::Addr {
                    general_call: false,
                    read: true
                },
                Ev::Requested,
                Ev::Stop
            ]
        );
    }

    #[test]
    fn core_nak_clears_ack_until_the_next_address_match() {
        let (mut t, mut core) = (
            target(),
            FakeCore {
                nak_from: Some(2),
                ..FakeCore::default()
            },
        );
        address(&mut t, &mut core, false, false);
        write_byte(&mut t, &mut core, 1);
        assert!(t.regs().ack);
        write_byte(&mut t, &mut core, 2);
        assert!(!t.regs().ack, "bytes after a refused one are NAKed");
        stop(&mut t, &mut core);
        core.nak_from = None;
        address(&mut t, &mut core, false, false);
        assert!(t.regs().ack, "a new transaction is ACKed again");
    }

    #[test]
    fn nak_and_stop_together_end_the_transaction_once() {
        let (mut t, mut core) = (target(), FakeCore::default());
        address(&mut t, &mut core, false, true);
        master_nak(&mut t, &mut core);
        stop(&mut t, &mut core);
        let stops = core.events.iter().filter(|e| **e == Ev::Stop).count();
        assert_eq!(stops, 1);
    }

    #[test]
    fn bus_error_ends_a_partial_write_and_is_counted() {
        let (mut t, mut core) = (target(), FakeCore::default());
        address(&mut t, &mut core, false, false);
        write_byte(&mut t, &mut core, 0x55);
        t.regs.sr1.berr = true;
        t.on_error(&mut core);
        assert_eq!(core.events.last(), Some(&Ev::Stop));
        assert_eq!(t.errors().bus_errors, 1);
        assert!(!t.regs().sr1.berr);
        assert_eq!(t.state(), TargetState::Idle);
        // A bus error while idle is counted but ends nothing.
        t.regs.sr1.berr = true;
        t.on_error(&mut core);
        assert_eq!(t.errors().bus_errors, 2);
        assert_eq!(core.events.iter().filter(|e| **e == Ev::Stop).count(), 1);
    }

    #[test]
    fn stray_bytes_and_overruns_are_counted_not_delivered() {
        let (mut t, mut core) = (target(), FakeCore::default());
        write_byte(&mut t, &mut core, 0x99);
        assert!(core.events.is_empty());
        assert_eq!(t.errors().stray_bytes, 1);
        t.regs.sr1.ovr = true;
        t.regs.sr1.other_error = true;
        t.on_error(&mut core);
        assert_eq!(t.errors().overruns, 1);
        assert!(!t.regs().sr1.ovr && !t.regs().sr1.other_error);
        assert!(core.events.is_empty());
    }

    #[test]
    fn block_stuck_mid_read_is_reset_and_the_core_gets_its_stop() {
        let (mut t, mut core) = (target(), FakeCore::default());
        address(&mut t, &mut core, false, true);
        // The master vanished mid-read: BUSY stays set, no interrupt comes.
        t.regs.busy = true;
        let mut reset_at = None;
        for ms in 0..40u32 {
            if t.check_stuck(ms, &mut core) {
                reset_at.get_or_insert(ms);
            }
        }
        assert_eq!(reset_at, Some(TARGET_STUCK_MS));
        assert_eq!(t.regs().resets, 1);
        assert_eq!(t.errors().stuck_resets, 1);
        assert_eq!(t.state(), TargetState::Idle);
        assert_eq!(core.events.last(), Some(&Ev::Stop));
        assert_eq!(core.events.iter().filter(|e| **e == Ev::Stop).count(), 1);
    }

    #[test]
    fn a_busy_bus_with_progress_is_never_reset() {
        let (mut t, mut core) = (target(), FakeCore::default());
        for ms in 0..200u32 {
            // Every cycle: the LATCH general call (an interrupt for us)
            // while the bus is busy with the other joints.
            t.regs.busy = true;
            if ms.is_multiple_of(2) {
                address(&mut t, &mut core, true, false);
                stop(&mut t, &mut core);
            }
            assert!(!t.check_stuck(ms, &mut core));
        }
        assert_eq!(t.regs().resets, 0);
    }
}
