//! Recovery of a stuck I2C bus, for both ends of the chain.
//!
//! **Master side** ([`recover_lines`]): a target that was mid-byte when the
//! master reset or lost a clock edge keeps driving SDA low and waits for
//! clocks that never come; no START can be sent. The master takes SCL and
//! SDA over as open-drain GPIOs and clocks SCL (at 100 kHz, Standard-mode,
//! which every target accepts) up to 9 times until the target lets SDA go
//! (8 data bits + the ACK slot is the longest a target can still hold it),
//! then sends START + STOP so every target's state machine is back to idle.
//! The board then puts the pins back to their alternate function and
//! pulses the peripheral's SWRST (and restores its timing registers).
//!
//! The START + STOP is done exactly as the STM32F4 errata's workaround for
//! **"I2C analog filter may provide wrong value, locking BUSY flag and
//! preventing master mode entry"** (ES0287, the F411 errata, I2C section;
//! 2.8.7 in the revision this work cites, the number moves between
//! revisions) asks: each line driven low then high with
//! PE=0, every level checked on the input register, then SWRST. That
//! erratum's BUSY lock survives SWRST and even a system reset, because the
//! analog filter's output only updates on a line transition; toggling the
//! lines is what unlocks it. The other BUSY erratum ("Start cannot be
//! generated after a misplaced Stop") is cleared by the SWRST alone, which
//! embassy's `init` already does at boot. A line that does not follow its
//! driven level is a hardware fault (short, missing pull-up): reported.
//!
//! **Target side** ([`TargetStuckWatch`]): the joint's own I2C block can
//! be stuck inside a transaction (the master vanished mid-read while this
//! joint drove a 0 bit, or an event was lost): BUSY stays set, no interrupt
//! comes, and the block may hold SDA or stretch SCL for ever, which blocks
//! the whole chain. The watch, sampled every `poll`, asks for a SWRST of
//! the block when it has been busy (or mid-transaction) with no interrupt
//! for [`TARGET_STUCK_MS`]. A target never drives the lines as GPIOs.

/// Clock pulses at most: 8 data bits and the ACK slot.
pub const MAX_RECOVERY_CLOCKS: u8 = 9;
/// How long a target may stretch SCL during recovery, in half bits: 2 ms
/// at 5 us, the master's transfer timeout.
pub const MAX_STRETCH_HALF_BITS: u16 = 400;
/// A target block busy this long without an interrupt is stuck: a whole
/// transaction takes under 0.3 ms at 400 kHz, the master's clock-stretch
/// timeout is 2 ms, and a joint in a running chain sees the LATCH general
/// call every cycle (1 ms).
pub const TARGET_STUCK_MS: u32 = 20;

/// The two lines as open-drain GPIOs (the master's recovery only).
pub trait BusLines {
    /// Releases SCL (the pull-up takes it high) or pulls it low.
    fn set_scl(&mut self, release: bool);
    /// Releases SDA or pulls it low.
    fn set_sda(&mut self, release: bool);
    /// SCL's level on the input register.
    fn scl_is_high(&mut self) -> bool;
    /// SDA's level on the input register.
    fn sda_is_high(&mut self) -> bool;
    /// Waits half a clock period of the recovery clock (5 us).
    fn wait_half_bit(&mut self);
}

/// A bus line.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Line {
    Scl,
    Sda,
}

/// Why the bus could not be recovered (all are hardware or target faults:
/// the message says what to check).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum RecoveryError {
    /// SCL stayed low after release for the stretch limit: a target
    /// stretching for ever (power-cycle the joints) or SCL shorted to GND.
    SclStuckLow,
    /// SDA still low after 9 clocks: a target not following the clock, or
    /// SDA shorted to GND.
    SdaStuckLow { clocks: u8 },
    /// A line did not reach the level it was driven to: a short or a
    /// missing pull-up on that line.
    LineNotFollowing { line: Line, driven_high: bool },
}

/// Frees the bus: clocks out a target holding SDA, then START + STOP (the
/// errata sequence). Returns the clock pulses it took. Both lines are
/// released on return, whatever the outcome.
pub fn recover_lines(hw: &mut impl BusLines) -> Result<u8, RecoveryError> {
    let result = clock_out_and_stop(hw);
    hw.set_scl(true);
    hw.set_sda(true);
    result
}

fn clock_out_and_stop(hw: &mut impl BusLines) -> Result<u8, RecoveryError> {
    hw.set_scl(true);
    hw.set_sda(true);
    hw.wait_half_bit();
    wait_scl_high(hw)?;
    let mut clocks = 0;
    while !hw.sda_is_high() {
        if clocks >= MAX_RECOVERY_CLOCKS {
            return Err(RecoveryError::SdaStuckLow { clocks });
        }
        hw.set_scl(false);
        hw.wait_half_bit();
        hw.set_scl(true);
        wait_scl_high(hw)?;
        hw.wait_half_bit();
        clocks += 1;
    }
    // START (SDA falls while SCL is high), SCL low, SCL high, STOP (SDA
    // rises while SCL is high); each level checked (errata workaround).
    drive(hw, Line::Sda, false)?;
    drive(hw, Line::Scl, false)?;
    drive(hw, Line::Scl, true)?;
    drive(hw, Line::Sda, true)?;
    Ok(clocks)
}

fn drive(hw: &mut impl BusLines, line: Line, high: bool) -> Result<(), RecoveryError> {
    match line {
        Line::Scl => hw.set_scl(high),
        Line::Sda => hw.set_sda(high),
    }
    hw.wait_half_bit();
    let seen = match line {
        Line::Scl => hw.scl_is_high(),
        Line::Sda => hw.sda_is_high(),
    };
    if seen == high {
        Ok(())
    } else {
        Err(RecoveryError::LineNotFollowing {
            line,
            driven_high: high,
        })
    }
}

/// Waits, bounded, for a released SCL to rise (a target may stretch it).
fn wait_scl_high(hw: &mut impl BusLines) -> Result<(), RecoveryError> {
    for _ in 0..MAX_STRETCH_HALF_BITS {
        if hw.scl_is_high() {
            return Ok(());
        }
        hw.wait_half_bit();
    }
    if hw.scl_is_high() {
        Ok(())
    } else {
        Err(RecoveryError::SclStuckLow)
    }
}

/// Whether the master should run a recovery after a failed transfer: not
/// for a NAK (a joint absent or busy; the bus itself is fine), but when the
/// bus looks stuck with no transfer of ours running: the block's BUSY flag
/// still set, or either line held low.
pub const fn master_needs_recovery(nak: bool, busy: bool, scl_high: bool, sda_high: bool) -> bool {
    !nak && (busy || !scl_high || !sda_high)
}

/// Detects a joint's own I2C block stuck in a transaction (see the module
/// docs). Sample it from `poll` with the block's BUSY flag, whether the
/// interrupt driver is inside a transaction, and its interrupt count.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TargetStuckWatch {
    limit_ms: u32,
    events: u32,
    since_ms: Option<u32>,
}

impl TargetStuckWatch {
    /// A watch that fires after `limit_ms` (normally [`TARGET_STUCK_MS`]).
    pub const fn new(limit_ms: u32) -> Self {
        TargetStuckWatch {
            limit_ms,
            events: 0,
            since_ms: None,
        }
    }

    /// One sample; `true` = reset the block now (the watch starts over).
    /// `now_ms` may wrap.
    pub fn check(&mut self, now_ms: u32, busy: bool, in_transaction: bool, events: u32) -> bool {
        let engaged = busy || in_transaction;
        if events != self.events || !engaged {
            // Progress, or nothing pending: not stuck.
            self.events = events;
            self.since_ms = engaged.then_some(now_ms);
            return false;
        }
        let since = *self.since_ms.get_or_insert(now_ms);
        if now_ms.wrapping_sub(since) >= self.limit_ms {
            self.since_ms = None;
            true
        } else {
            false
        }
    }
}

#[cfg(test)]
mod tests {
    extern crate std;
    use std::vec::Vec;

    use super::*;

    /// Two open-drain lines with pull-ups and one target that holds SDA low
    /// for `hold_pulses` more SCL pulses; `scl_stuck` / `sda_input_stuck_high`
    /// model a stretching target and a broken input.
    struct Bus {
        scl_released: bool,
        sda_released: bool,
        hold_pulses: u8,
        pulses: u8,
        scl_stuck: bool,
        sda_input_stuck_high: bool,
        /// (SCL, SDA) levels after every change.
        wave: Vec<(bool, bool)>,
    }

    impl Bus {
        fn new(hold_pulses: u8) -> Self {
            Bus {
                scl_released: true,
                sda_released: true,
                hold_pulses,
                pulses: 0,
                scl_stuck: false,
                sda_input_stuck_high: false,
                wave: Vec::new(),
            }
        }
        fn scl(&self) -> bool {
            self.scl_released && !self.scl_stuck
        }
        fn sda(&self) -> bool {
            self.sda_input_stuck_high || (self.sda_released && self.pulses >= self.hold_pulses)
        }
        fn record(&mut self) {
            let now = (self.scl(), self.sda());
            if self.wave.last() != Some(&now) {
                self.wave.push(now);
            }
        }
    }

    impl BusLines for Bus {
        fn set_scl(&mut self, release: bool) {
            let was_high = self.scl();
            self.scl_released = release;
            if !was_high && self.scl() {
                self.pulses = self.pulses.saturating_add(1);
            }
            self.record();
        }
        fn set_sda(&mut self, release: bool) {
            self.sda_released = release;
            self.record();
        }
        fn scl_is_high(&mut self) -> bool {
            self.scl()
        }
        fn sda_is_high(&mut self) -> bool {
            self.sda()
        }
        fn wait_half_bit(&mut self) {}
    }

    /// SDA changes while SCL is high: (falling = START, rising = STOP).
    fn conditions(wave: &[(bool, bool)]) -> Vec<&'static str> {
        wave.windows(2)
            .filter_map(|w| match (w[0], w[1]) {
                ((true, true), (true, false)) => Some("start"),
                ((true, false), (true, true)) => Some("stop"),
                _ => None,
            })
            .collect()
    }

    #[test]
    fn target_holding_sda_is_clocked_out_then_start_stop() {
        let mut bus = Bus::new(5);
        assert_eq!(recover_lines(&mut bus), Ok(5));
        // Five recovery pulses plus the one of the START/STOP sequence.
        assert_eq!(bus.pulses, 6);
        assert_eq!(conditions(&bus.wave), ["start", "stop"]);
        assert_eq!(bus.wave.last(), Some(&(true, true)));
    }

    #[test]
    fn idle_bus_gets_only_the_start_stop_toggle() {
        let mut bus = Bus::new(0);
        assert_eq!(recover_lines(&mut bus), Ok(0));
        assert_eq!(bus.pulses, 1);
        assert_eq!(conditions(&bus.wave), ["start", "stop"]);
    }

    #[test]
    fn nine_clocks_at_most_then_sda_stuck_is_reported() {
        let mut bus = Bus::new(9);
        assert_eq!(recover_lines(&mut bus), Ok(9));
        let mut bus = Bus::new(10);
        assert_eq!(
            recover_lines(&mut bus),
            Err(RecoveryError::SdaStuckLow { clocks: 9 })
        );
        assert_eq!(bus.pulses, 9);
        // No START or STOP while a target still holds SDA; lines released.
        assert!(conditions(&bus.wave).is_empty());
        assert!(bus.scl_released && bus.sda_released);
    }

    #[test]
    fn scl_held_low_is_reported_without_clocking() {
        let mut bus = Bus::new(3);
        bus.scl_stuck = true;
        assert_eq!(recover_lines(&mut bus), Err(RecoveryError::SclStuckLow));
        assert_eq!(bus.pulses, 0);
        assert!(bus.scl_released && bus.sda_released);
    }

    #[test]
    fn a_line_that_does_not_follow_is_a_hardware_fault() {
        let mut bus = Bus::new(0);
        bus.sda_input_stuck_high = true;
        assert_eq!(
            recover_lines(&mut bus),
            Err(RecoveryError::LineNotFollowing {
                line: Line::Sda,
                driven_high: false
            })
        );
        assert!(bus.scl_released && bus.sda_released);
    }

    #[test]
    fn target_watch_fires_only_when_busy_without_progress() {
        let mut w = TargetStuckWatch::new(TARGET_STUCK_MS);
        // Running chain: busy at some samples, but an event every cycle.
        for ms in 0..100u32 {
            assert!(!w.check(ms, ms.is_multiple_of(2), false, ms));
        }
        // Idle bus, no events: never stuck.
        for ms in 100..200u32 {
            assert!(!w.check(ms, false, false, 99));
        }
        // Stuck mid-transaction: busy, no interrupt from 200 ms on.
        let mut fired_at = None;
        for ms in 200..260u32 {
            if w.check(ms, true, true, 99) {
                fired_at.get_or_insert(ms);
            }
        }
        assert_eq!(fired_at, Some(200 + TARGET_STUCK_MS));
    }

    #[test]
    fn target_watch_handles_clock_wrap() {
        let mut w = TargetStuckWatch::new(TARGET_STUCK_MS);
        let start = u32::MAX - 5;
        assert!(!w.check(start, true, false, 0));
        assert!(!w.check(start.wrapping_add(TARGET_STUCK_MS - 1), true, false, 0));
        assert!(w.check(start.wrapping_add(TARGET_STUCK_MS), true, false, 0));
    }

    #[test]
    fn master_recovers_only_a_stuck_bus_and_never_after_a_nak() {
        // A NAK: the joint is absent; the bus is fine even if a line reads
        // low at that instant.
        assert!(!master_needs_recovery(true, true, true, false));
        // A timeout with the bus idle and both lines high: nothing to free.
        assert!(!master_needs_recovery(false, false, true, true));
        // BUSY stuck (the analog-filter erratum), SDA held, SCL held.
        assert!(master_needs_recovery(false, true, true, true));
        assert!(master_needs_recovery(false, false, true, false));
        assert!(master_needs_recovery(false, false, false, true));
    }
}
