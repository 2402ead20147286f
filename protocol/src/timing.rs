//! I2C wire-time model: how long a transaction occupies the bus.
//!
//! Model (per transaction, times from UM10204 Table 10 minima):
//! `tHD;STA` (START hold) + 9 clock periods per byte (8 data bits + ACK/NACK;
//! the address byte and the PEC count as bytes) + per repeated START
//! `tSU;STA + tHD;STA` + `tSU;STO` (STOP setup) + `tBUF` (bus free before
//! the next START). Summing transactions therefore gives back-to-back bus
//! time. Not modelled: clock stretching (joints must have the reply ready;
//! see `docs/PROTOCOL.md`), rise/fall times beyond the clock period, and the
//! master's software gaps between transactions.
//!
//! ```
//! use navi_protocol::timing::{BusTiming, Transaction};
//! // A 3-byte general call at 400 kHz: (1 + 3) x 9 bits x 2.5 us + 0.6 + 0.6 + 1.3 us.
//! assert_eq!(BusTiming::FAST.transaction_time_ns(&Transaction::write(3)), 92_500);
//! ```

use core::fmt;

use crate::i2c::{GeneralCall, LatchedReply};

/// Clock periods per byte on the wire: 8 bits plus ACK/NACK.
pub const BITS_PER_BYTE: u64 = 9;

/// Clock rate and START/STOP/bus-free minima of one bus.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct BusTiming {
    clock_hz: u32,
    t_hd_sta_ns: u32,
    t_su_sta_ns: u32,
    t_su_sto_ns: u32,
    t_buf_ns: u32,
}

/// A `BusTiming` that cannot exist.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[non_exhaustive]
pub enum TimingError {
    /// Clock is 0 or faster than Fast-mode Plus allows.
    ClockOutOfRange {
        /// Requested clock.
        clock_hz: u32,
        /// Fastest clock the model covers.
        max_hz: u32,
    },
}

impl fmt::Display for TimingError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::ClockOutOfRange { clock_hz, max_hz } => write!(
                f,
                "I2C clock {clock_hz} Hz out of range: use 1..={max_hz} Hz (Standard, Fast or Fast-mode Plus)"
            ),
        }
    }
}

impl core::error::Error for TimingError {}

impl BusTiming {
    /// Standard mode, 100 kHz.
    pub const STANDARD: Self = Self {
        clock_hz: 100_000,
        t_hd_sta_ns: 4_000,
        t_su_sta_ns: 4_700,
        t_su_sto_ns: 4_000,
        t_buf_ns: 4_700,
    };
    /// Fast mode, 400 kHz (the Navi-Robot bus).
    pub const FAST: Self = Self {
        clock_hz: 400_000,
        t_hd_sta_ns: 600,
        t_su_sta_ns: 600,
        t_su_sto_ns: 600,
        t_buf_ns: 1_300,
    };
    /// Fast-mode Plus, 1 MHz.
    pub const FAST_PLUS: Self = Self {
        clock_hz: 1_000_000,
        t_hd_sta_ns: 260,
        t_su_sta_ns: 260,
        t_su_sto_ns: 260,
        t_buf_ns: 500,
    };
    /// Fastest clock the model covers (Fast-mode Plus).
    pub const MAX_CLOCK_HZ: u32 = 1_000_000;

    /// Timing at `clock_hz` with the minima of the slowest mode that allows
    /// that clock (<= 100 kHz Standard, <= 400 kHz Fast, else Fast-mode Plus).
    pub const fn for_clock_hz(clock_hz: u32) -> Result<Self, TimingError> {
        let base = if clock_hz == 0 || clock_hz > Self::MAX_CLOCK_HZ {
            return Err(TimingError::ClockOutOfRange {
                clock_hz,
                max_hz: Self::MAX_CLOCK_HZ,
            });
        } else if clock_hz <= Self::STANDARD.clock_hz {
            Self::STANDARD
        } else if clock_hz <= Self::FAST.clock_hz {
            Self::FAST
        } else {
            Self::FAST_PLUS
        };
        Ok(Self { clock_hz, ..base })
    }

    /// Timing with measured START/STOP/bus-free times instead of the minima.
    pub const fn with_times_ns(
        self,
        t_hd_sta_ns: u32,
        t_su_sta_ns: u32,
        t_su_sto_ns: u32,
        t_buf_ns: u32,
    ) -> Self {
        Self {
            t_hd_sta_ns,
            t_su_sta_ns,
            t_su_sto_ns,
            t_buf_ns,
            ..self
        }
    }

    /// SCL clock, Hz.
    pub const fn clock_hz(&self) -> u32 {
        self.clock_hz
    }
    /// START hold time tHD;STA, ns.
    pub const fn t_hd_sta_ns(&self) -> u32 {
        self.t_hd_sta_ns
    }
    /// Repeated-START setup time tSU;STA, ns.
    pub const fn t_su_sta_ns(&self) -> u32 {
        self.t_su_sta_ns
    }
    /// STOP setup time tSU;STO, ns.
    pub const fn t_su_sto_ns(&self) -> u32 {
        self.t_su_sto_ns
    }
    /// Bus free time between STOP and START tBUF, ns.
    pub const fn t_buf_ns(&self) -> u32 {
        self.t_buf_ns
    }

    /// Time of `periods` clock periods, ns, rounded up.
    pub const fn clock_periods_ns(&self, periods: u64) -> u64 {
        // clock_hz is never 0 (constructors check), so the division is safe.
        let hz = self.clock_hz as u64;
        periods.saturating_mul(1_000_000_000).div_ceil(hz)
    }

    /// Wire time of one transaction, ns, from the START to the end of the
    /// bus-free time after its STOP.
    pub const fn transaction_time_ns(&self, tx: &Transaction) -> u64 {
        let restart_ns = (self.t_su_sta_ns as u64 + self.t_hd_sta_ns as u64)
            .saturating_mul(tx.repeated_starts() as u64);
        (self.t_hd_sta_ns as u64)
            .saturating_add(self.clock_periods_ns(tx.clock_periods()))
            .saturating_add(restart_ns)
            .saturating_add(self.t_su_sto_ns as u64)
            .saturating_add(self.t_buf_ns as u64)
    }
}

/// One I2C transaction from START to STOP. Lengths count every data byte on
/// the wire after the address byte, PEC included.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Transaction {
    /// Address (W) + `len` bytes.
    Write {
        /// Data bytes written.
        len: usize,
    },
    /// Address (R) + `len` bytes.
    Read {
        /// Data bytes read.
        len: usize,
    },
    /// Address (W) + `write_len` bytes, repeated START, address (R) + `read_len` bytes.
    WriteRead {
        /// Data bytes written.
        write_len: usize,
        /// Data bytes read.
        read_len: usize,
    },
}

impl Transaction {
    /// A write of `len` bytes (e.g. `Transaction::write(frame.len())`).
    pub const fn write(len: usize) -> Self {
        Self::Write { len }
    }
    /// A read of `len` bytes.
    pub const fn read(len: usize) -> Self {
        Self::Read { len }
    }
    /// A write of `write_len` bytes then, after a repeated START, a read of `read_len`.
    pub const fn write_read(write_len: usize, read_len: usize) -> Self {
        Self::WriteRead {
            write_len,
            read_len,
        }
    }

    /// Address bytes on the wire (1, or 2 with a repeated START).
    pub const fn address_bytes(&self) -> u64 {
        match self {
            Self::Write { .. } | Self::Read { .. } => 1,
            Self::WriteRead { .. } => 2,
        }
    }

    /// Data bytes on the wire.
    pub const fn data_bytes(&self) -> u64 {
        match *self {
            Self::Write { len } | Self::Read { len } => len as u64,
            Self::WriteRead {
                write_len,
                read_len,
            } => (write_len as u64).saturating_add(read_len as u64),
        }
    }

    /// Repeated STARTs inside the transaction.
    pub const fn repeated_starts(&self) -> u32 {
        match self {
            Self::WriteRead { .. } => 1,
            _ => 0,
        }
    }

    /// SCL clock periods: 9 per address and data byte.
    pub const fn clock_periods(&self) -> u64 {
        self.address_bytes()
            .saturating_add(self.data_bytes())
            .saturating_mul(BITS_PER_BYTE)
    }
}

/// Bus time of one full-state cycle, ns: the LATCH general call plus one
/// plain [`LatchedReply`] read (angle, status, PEC) per joint.
pub const fn full_state_cycle_ns(joints: u8, timing: &BusTiming) -> u64 {
    let latch = timing.transaction_time_ns(&Transaction::write(GeneralCall::LEN));
    let read = timing.transaction_time_ns(&Transaction::read(LatchedReply::LEN));
    latch.saturating_add(read.saturating_mul(joints as u64))
}

/// Lower bound for any protocol that latches and reads every joint's 16-bit
/// angle, ns: the same START/STOP/bus-free overheads, but only address +
/// 1-byte opcode for the latch and address + 2 angle bytes per joint (no
/// argument, status or PEC bytes).
pub const fn wire_min_cycle_ns(joints: u8, timing: &BusTiming) -> u64 {
    let latch = timing.transaction_time_ns(&Transaction::write(1));
    let read = timing.transaction_time_ns(&Transaction::read(2));
    latch.saturating_add(read.saturating_mul(joints as u64))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_computed_fast_mode_read() {
        // Read of 4 bytes: (1 + 4) x 9 = 45 periods x 2500 ns = 112 500 ns,
        // + tHD;STA 600 + tSU;STO 600 + tBUF 1300 = 115 000 ns.
        assert_eq!(
            BusTiming::FAST.transaction_time_ns(&Transaction::read(4)),
            115_000
        );
    }

    #[test]
    fn repeated_start_costs_setup_and_hold() {
        // write_read(1, 2): (2 + 3) x 9 = 45 periods = 45 000 ns at 1 MHz,
        // + 260 (START) + 260 + 260 (repeated START) + 260 (STOP) + 500 (tBUF).
        let t = BusTiming::FAST_PLUS.transaction_time_ns(&Transaction::write_read(1, 2));
        assert_eq!(t, 45_000 + 260 * 4 + 500);
    }

    #[test]
    fn for_clock_picks_mode_minima() {
        assert_eq!(BusTiming::for_clock_hz(400_000), Ok(BusTiming::FAST));
        assert_eq!(BusTiming::for_clock_hz(1_000_000), Ok(BusTiming::FAST_PLUS));
        assert_eq!(BusTiming::for_clock_hz(100_000), Ok(BusTiming::STANDARD));
        assert_eq!(
            BusTiming::for_clock_hz(250_000).map(|t| t.t_buf_ns()),
            Ok(1_300)
        );
        assert!(BusTiming::for_clock_hz(0).is_err());
        assert!(BusTiming::for_clock_hz(3_400_000).is_err());
    }

    #[test]
    fn odd_clock_rounds_up() {
        let t = BusTiming::for_clock_hz(300_000).unwrap_or(BusTiming::FAST);
        // 3 periods at 300 kHz = 10 000 ns exactly; 1 period = 3333.3.. -> 3334.
        assert_eq!(t.clock_periods_ns(3), 10_000);
        assert_eq!(t.clock_periods_ns(1), 3_334);
    }
}
