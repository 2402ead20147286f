//! Why the MCU last came out of reset, from the STM32F4 reset flags in
//! `RCC_CSR` (RM0383 6.3.20), as the protocol's [`ResetCause`].
//!
//! Both images read `RCC_CSR` once at boot, clear the flags (RMVF) so the
//! next boot sees only its own cause, and hand the result to their core
//! (the joint's `JointController::set_reset_cause`, reported in IDENTIFY).
//!
//! Several flags are set at once for one event: a power-on reset also sets
//! BORRSTF and PINRSTF (the internal reset drives NRST low), and every
//! internal reset (watchdog, software, low-power) sets PINRSTF too. So the
//! mapping is a precedence, most specific first:
//!
//! | flags set (bit)                         | cause         |
//! |-----------------------------------------|---------------|
//! | IWDGRSTF (29) or WWDGRSTF (30)          | `Watchdog`    |
//! | LPWRRSTF (31)                           | `LowPower`    |
//! | SFTRSTF (28)                            | `Software`    |
//! | PORRSTF (27)                            | `PowerOn`     |
//! | BORRSTF (25) without PORRSTF            | `BrownOut`    |
//! | PINRSTF (26) only                       | `Pin`         |
//! | none                                    | `NotReported` |
//!
//! Watchdog first: if flags were left uncleared by an older image, a hung
//! firmware is the one the host must hear about. A brown-out reset exists
//! only when the option bytes set a BOR level (README, bring-up); with
//! BOR off the supply monitor is the POR/PDR at about 1.7 V.

use navi_protocol::i2c::ResetCause;

/// `RCC_CSR` bits (RM0383 6.3.20).
pub mod csr {
    /// Remove reset flags (write 1).
    pub const RMVF: u32 = 1 << 24;
    /// Brown-out (also set by a power-on reset).
    pub const BORRSTF: u32 = 1 << 25;
    /// NRST pin (also set by every internal reset).
    pub const PINRSTF: u32 = 1 << 26;
    /// Power-on / power-down.
    pub const PORRSTF: u32 = 1 << 27;
    /// Software (SYSRESETREQ).
    pub const SFTRSTF: u32 = 1 << 28;
    /// Independent watchdog.
    pub const IWDGRSTF: u32 = 1 << 29;
    /// Window watchdog.
    pub const WWDGRSTF: u32 = 1 << 30;
    /// Low-power management (Stop/Standby entry forbidden by option bytes).
    pub const LPWRRSTF: u32 = 1 << 31;
}

/// The reset cause `RCC_CSR` (the whole register) records.
pub const fn from_csr(flags: u32) -> ResetCause {
    const fn set(flags: u32, bit: u32) -> bool {
        flags & bit != 0
    }
    if set(flags, csr::IWDGRSTF) || set(flags, csr::WWDGRSTF) {
        ResetCause::Watchdog
    } else if set(flags, csr::LPWRRSTF) {
        ResetCause::LowPower
    } else if set(flags, csr::SFTRSTF) {
        ResetCause::Software
    } else if set(flags, csr::PORRSTF) {
        ResetCause::PowerOn
    } else if set(flags, csr::BORRSTF) {
        ResetCause::BrownOut
    } else if set(flags, csr::PINRSTF) {
        ResetCause::Pin
    } else {
        ResetCause::NotReported
    }
}

#[cfg(test)]
mod tests {
    use super::csr::*;
    use super::*;

    /// LSION and LSIRDY (bits 0, 1) are set while the IWDG runs: they
    /// must not change the answer.
    const LSI_ON: u32 = 0b11;

    #[test]
    fn power_on_sets_three_flags_and_is_power_on() {
        assert_eq!(from_csr(PORRSTF | BORRSTF | PINRSTF), ResetCause::PowerOn);
        assert_eq!(
            from_csr(PORRSTF | BORRSTF | PINRSTF | LSI_ON),
            ResetCause::PowerOn
        );
    }

    #[test]
    fn internal_resets_win_over_the_pin_flag_they_also_set() {
        assert_eq!(from_csr(IWDGRSTF | PINRSTF), ResetCause::Watchdog);
        assert_eq!(from_csr(WWDGRSTF | PINRSTF), ResetCause::Watchdog);
        assert_eq!(from_csr(SFTRSTF | PINRSTF), ResetCause::Software);
        assert_eq!(from_csr(LPWRRSTF | PINRSTF), ResetCause::LowPower);
    }

    #[test]
    fn brown_out_without_power_on_is_brown_out() {
        assert_eq!(from_csr(BORRSTF | PINRSTF), ResetCause::BrownOut);
    }

    #[test]
    fn pin_alone_is_the_reset_button_or_debugger() {
        assert_eq!(from_csr(PINRSTF | LSI_ON), ResetCause::Pin);
    }

    #[test]
    fn no_flag_is_not_reported() {
        assert_eq!(from_csr(0), ResetCause::NotReported);
        assert_eq!(from_csr(LSI_ON | RMVF), ResetCause::NotReported);
    }

    #[test]
    fn uncleared_flags_report_the_watchdog_first() {
        // An older image left POR and a later watchdog reset both set.
        let all = PORRSTF | BORRSTF | PINRSTF | IWDGRSTF | SFTRSTF;
        assert_eq!(from_csr(all), ResetCause::Watchdog);
    }
}
