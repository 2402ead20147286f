//! I2C1 registers behind `board_logic::i2c_target::TargetRegs`: the
//! event/error-interrupt driver itself (and why embassy's transaction-level
//! target API is not used) is in `board_logic::i2c_target`, tested on the
//! host, as is the stuck-block watch (`I2cTarget::check_stuck`) whose
//! reset, [`TargetRegs::reset_block`], is done here.

use board_logic::i2c_target::{Sr1, Sr2, TargetRegs};
use embassy_stm32::pac;

/// SR1 bits 8-12, 14, 15: BERR, ARLO, AF, OVR, PECERR, TIMEOUT, SMBALERT.
const SR1_ERROR_FLAGS: u32 = 0xDF00;
/// CR1 bits kept over a reset: PE, SMBUS, SMBTYPE, ENARP, ENPEC, ENGC,
/// NOSTRETCH, ACK (not START, STOP, POS, PEC, SWRST).
const CR1_CONFIG: u32 = 0x04FB;
/// CR1.ACK (bit 10): only writable once PE is set.
const CR1_ACK: u32 = 1 << 10;
/// CR2 bits kept: FREQ, ITERREN, ITEVTEN (not ITBUFEN, DMAEN, LAST).
const CR2_CONFIG: u32 = 0x033F;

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
    fn bus_busy(&mut self) -> bool {
        self.0.sr2().read().busy()
    }
    // SWRST clears every register, so the configuration embassy wrote
    // (timing, own addresses, general call, ACK) is saved and written back.
    fn reset_block(&mut self) {
        use pac::i2c::regs::{Ccr, Cr1, Cr2, Oar1, Oar2, Trise};
        let r = &self.0;
        let cr1 = r.cr1().read().0 & CR1_CONFIG;
        let cr2 = r.cr2().read().0 & CR2_CONFIG;
        let (ccr, trise, oar1, oar2) = (
            r.ccr().read().0,
            r.trise().read().0,
            r.oar1().read().0,
            r.oar2().read().0,
        );
        r.cr1().modify(|w| w.set_pe(false));
        r.cr1().modify(|w| w.set_swrst(true));
        r.cr1().modify(|w| w.set_swrst(false));
        r.cr2().write_value(Cr2(cr2));
        r.ccr().write_value(Ccr(ccr));
        r.trise().write_value(Trise(trise));
        r.oar1().write_value(Oar1(oar1));
        r.oar2().write_value(Oar2(oar2));
        r.cr1().write_value(Cr1(cr1 & !CR1_ACK));
        r.cr1().write_value(Cr1(cr1));
    }
}
