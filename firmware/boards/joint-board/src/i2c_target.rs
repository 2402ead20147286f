//! I2C1 registers behind `board_logic::i2c_target::TargetRegs`: the
//! event/error-interrupt driver itself (and why embassy's transaction-level
//! target API is not used) is in `board_logic::i2c_target`, tested on the
//! host.

use board_logic::i2c_target::{Sr1, Sr2, TargetRegs};
use embassy_stm32::pac;

/// SR1 bits 8-12, 14, 15: BERR, ARLO, AF, OVR, PECERR, TIMEOUT, SMBALERT.
const SR1_ERROR_FLAGS: u32 = 0xDF00;

/// One I2C v1 block's registers.
pub struct PacRegs(pub pac::i2c::I2c);

impl PacRegs {
    /// Enables the event and error interrupts of a block embassy has
    /// configured as a target (the NVIC lines are enabled by `main`).
    pub fn new(regs: pac::i2c::I2c) -> Self {
        regs.cr2().modify(|w| {
            w.set_itevten(true);
            w.set_iterren(true);
        });
        PacRegs(regs)
    }
}

impl TargetRegs for PacRegs {
    fn sr1(&mut self) -> Sr1 {
        let r = self.0.sr1().read();
        Sr1 {
            addr: r.addr(),
            rxne: r.rxne(),
            txe: r.txe(),
            stopf: r.stopf(),
            af: r.af(),
            berr: r.berr(),
            ovr: r.ovr(),
            other_error: r.arlo() || r.timeout() || r.pecerr(),
        }
    }
    fn sr2(&mut self) -> Sr2 {
        let r = self.0.sr2().read();
        Sr2 {
            gencall: r.gencall(),
            tra: r.tra(),
        }
    }
    fn read_dr(&mut self) -> u8 {
        self.0.dr().read().dr()
    }
    fn write_dr(&mut self, byte: u8) {
        self.0.dr().write(|w| w.set_dr(byte));
    }
    fn set_ack(&mut self, ack: bool) {
        self.0.cr1().modify(|w| w.set_ack(ack));
    }
    fn set_buffer_interrupts(&mut self, on: bool) {
        self.0.cr2().modify(|w| w.set_itbufen(on));
    }
    // SR1's error flags are rc_w0: write 0 to the one to clear and 1 to
    // the other error flags (a read-modify-write could clear a flag raised
    // between the read and the write); reserved bits stay 0.
    fn clear_af(&mut self) {
        self.0.sr1().write(|w| {
            w.0 = SR1_ERROR_FLAGS;
            w.set_af(false);
        });
    }
    fn clear_berr(&mut self) {
        self.0.sr1().write(|w| {
            w.0 = SR1_ERROR_FLAGS;
            w.set_berr(false);
        });
    }
    fn clear_ovr(&mut self) {
        self.0.sr1().write(|w| {
            w.0 = SR1_ERROR_FLAGS;
            w.set_ovr(false);
        });
    }
    fn clear_other_errors(&mut self) {
        self.0.sr1().write(|w| {
            w.0 = SR1_ERROR_FLAGS;
            w.set_arlo(false);
            w.set_timeout(false);
            w.set_pecerr(false);
        });
    }
}
