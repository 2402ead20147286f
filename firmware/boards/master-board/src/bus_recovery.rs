//! Recovery of a stuck joint bus on the master's I2C1 (SCL PB6, SDA PB7),
//! with the line sequence from `board_logic::i2c_recovery` (tested on the
//! host): up to 9 SCL clocks until a target lets SDA go, START + STOP as
//! the F4 analog-filter/BUSY erratum asks, then the peripheral's SWRST.
//!
//! - At boot, before embassy configures I2C1 ([`at_boot`]): a joint that was
//!   mid-read when the master reset (the IWDG, a panic, the reset button)
//!   still drives SDA low and would block every START.
//! - At run time ([`RecoveringI2c`]): after a transfer fails with anything
//!   but a NAK, if the bus looks stuck (BUSY set with no transfer of ours,
//!   or a line low while idle), the lines are recovered and the peripheral
//!   reset and reconfigured, so the core's next retry can succeed.

use board_logic::i2c_recovery::{master_needs_recovery, recover_lines, BusLines, RecoveryError};
use embassy_stm32::i2c::{self, I2c};
use embassy_stm32::mode::Blocking;
use embassy_stm32::pac;
use embassy_stm32::pac::gpio::vals::{Moder, Ot};
use embedded_hal::i2c::{ErrorKind, ErrorType, Operation};

use crate::pins::{SCL_PIN, SDA_PIN};

/// Half a 100 kHz clock period in core cycles.
const HALF_BIT_CYCLES: u32 = board_common::SYSCLK_HZ / 200_000;

/// PB6/PB7 as open-drain GPIOs (the bus pull-ups make "released" high).
struct RawLines;

impl RawLines {
    /// Takes the pins over as open-drain outputs, both released.
    fn take() -> Self {
        let gpiob = pac::GPIOB;
        pac::RCC.ahb1enr().modify(|w| w.set_gpioben(true));
        gpiob.bsrr().write(|w| {
            w.set_bs(SCL_PIN, true);
            w.set_bs(SDA_PIN, true);
        });
        gpiob.otyper().modify(|w| {
            w.set_ot(SCL_PIN, Ot::OPEN_DRAIN);
            w.set_ot(SDA_PIN, Ot::OPEN_DRAIN);
        });
        set_mode(Moder::OUTPUT);
        RawLines
    }
}

fn set_mode(mode: Moder) {
    pac::GPIOB.moder().modify(|w| {
        w.set_moder(SCL_PIN, mode);
        w.set_moder(SDA_PIN, mode);
    });
}

fn level(pin: usize) -> bool {
    pac::GPIOB.idr().read().idr(pin) == pac::gpio::vals::Idr::HIGH
}

impl BusLines for RawLines {
    fn set_scl(&mut self, release: bool) {
        pac::GPIOB.bsrr().write(|w| {
            if release {
                w.set_bs(SCL_PIN, true);
            } else {
                w.set_br(SCL_PIN, true);
            }
        });
    }
    fn set_sda(&mut self, release: bool) {
        pac::GPIOB.bsrr().write(|w| {
            if release {
                w.set_bs(SDA_PIN, true);
            } else {
                w.set_br(SDA_PIN, true);
            }
        });
    }
    fn scl_is_high(&mut self) -> bool {
        level(SCL_PIN)
    }
    fn sda_is_high(&mut self) -> bool {
        level(SDA_PIN)
    }
    fn wait_half_bit(&mut self) {
        cortex_m::asm::delay(HALF_BIT_CYCLES);
    }
}

/// Frees the bus before I2C1 is configured; the pins are left as inputs
/// for embassy to take. Returns the recovery clocks it took.
pub fn at_boot() -> Result<u8, RecoveryError> {
    let mut lines = RawLines::take();
    let result = recover_lines(&mut lines);
    set_mode(Moder::INPUT);
    result
}

/// The embassy blocking I2C controller with bus recovery after failures.
pub struct RecoveringI2c<'d> {
    i2c: I2c<'d, Blocking, i2c::Master>,
    /// Recoveries run (for logs).
    pub recoveries: u32,
}

impl<'d> RecoveringI2c<'d> {
    pub fn new(i2c: I2c<'d, Blocking, i2c::Master>) -> Self {
        RecoveringI2c { i2c, recoveries: 0 }
    }

    /// After a failed transfer: recover if the bus is stuck.
    fn after_error(&mut self, e: &i2c::Error) {
        let nak = matches!(
            embedded_hal::i2c::Error::kind(e),
            ErrorKind::NoAcknowledge(_)
        );
        let regs = pac::I2C1;
        let busy = regs.sr2().read().busy();
        if !master_needs_recovery(nak, busy, level(SCL_PIN), level(SDA_PIN)) {
            return;
        }
        self.recoveries = self.recoveries.wrapping_add(1);
        let result = recover_and_reset(regs);
        defmt::warn!("i2c: bus stuck after {}, recovered: {}", e, result);
    }
}

/// Lines recovered as GPIOs, then SWRST with the timing registers written
/// back (SWRST clears them all; embassy has no re-init for a live driver).
fn recover_and_reset(regs: pac::i2c::I2c) -> Result<u8, RecoveryError> {
    use pac::i2c::regs::{Ccr, Cr2, Trise};
    // FREQ only: no interrupts, no DMA (blocking driver).
    let cr2 = regs.cr2().read().0 & 0x3F;
    let (ccr, trise) = (regs.ccr().read().0, regs.trise().read().0);
    regs.cr1().modify(|w| w.set_pe(false));
    let mut lines = RawLines::take();
    let result = recover_lines(&mut lines);
    set_mode(Moder::ALTERNATE);
    regs.cr1().modify(|w| w.set_swrst(true));
    regs.cr1().modify(|w| w.set_swrst(false));
    regs.cr2().write_value(Cr2(cr2));
    regs.ccr().write_value(Ccr(ccr));
    regs.trise().write_value(Trise(trise));
    regs.cr1().modify(|w| w.set_pe(true));
    result
}

impl ErrorType for RecoveringI2c<'_> {
    type Error = i2c::Error;
}

impl embedded_hal::i2c::I2c for RecoveringI2c<'_> {
    fn read(&mut self, address: u8, read: &mut [u8]) -> Result<(), Self::Error> {
        let r = self.i2c.blocking_read(address, read);
        if let Err(e) = &r {
            self.after_error(e);
        }
        r
    }
    fn write(&mut self, address: u8, write: &[u8]) -> Result<(), Self::Error> {
        let r = self.i2c.blocking_write(address, write);
        if let Err(e) = &r {
            self.after_error(e);
        }
        r
    }
    fn write_read(
        &mut self,
        address: u8,
        write: &[u8],
        read: &mut [u8],
    ) -> Result<(), Self::Error> {
        let r = self.i2c.blocking_write_read(address, write, read);
        if let Err(e) = &r {
            self.after_error(e);
        }
        r
    }
    fn transaction(
        &mut self,
        address: u8,
        operations: &mut [Operation<'_>],
    ) -> Result<(), Self::Error> {
        let r = embedded_hal::i2c::I2c::transaction(&mut self.i2c, address, operations);
        if let Err(e) = &r {
            self.after_error(e);
        }
        r
    }
}
