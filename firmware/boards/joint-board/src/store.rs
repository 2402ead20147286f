//! The joint's guard around a configuration save: the flash window and the
//! watchdog stretch are `board_common::store_flash`'s; this file adds what
//! only a joint needs.
//!
//! [`save_guarded`] is the only way the image writes the store: inside the
//! stretched watchdog (an erase cannot be fed through) it switches the I2C
//! target off (a stalled target that matched its address would hold SCL low
//! and block the whole chain), saves, then restores it. The core accepts
//! SAVE_CONFIG only with the joint Locked and the stepper off, so nothing
//! moves while the CPU stalls.

use board_common::store_flash::{with_stretched_watchdog, StoreFlash, StoreFlashError};
use embassy_stm32::pac;
use navi_joint::JointConfig;
use navi_store::{SaveOutcome, StoreError};

/// Waits (bounded, ~2 ms) for a moment with no I2C traffic, so the target
/// is switched off between two frames rather than inside one.
fn wait_bus_idle() {
    for _ in 0..50_000 {
        if !pac::I2C1.sr2().read().busy() {
            return;
        }
    }
}

/// Saves `cfg` with the watchdog stretched and the I2C target off the bus,
/// then restores the watchdog period that was set before and the target.
/// Call from the thread-mode loop after `take_save_request()`, outside the
/// joint's critical section.
///
/// The target is switched off (PE = 0: pins released, nothing matched),
/// not merely NACKing: with the CPU stalled, a matched address (ADDR set)
/// could stretch SCL until the erase ends and block the whole chain. The
/// master sees this joint absent (address NAK) for up to ~0.6 s.
pub fn save_guarded(
    flash: &mut StoreFlash<'_>,
    cfg: &JointConfig,
) -> Result<SaveOutcome, StoreError<StoreFlashError>> {
    with_stretched_watchdog(|| {
        let cr1 = pac::I2C1.cr1().read();
        wait_bus_idle();
        pac::I2C1.cr1().modify(|w| w.set_pe(false));
        let result = navi_store::save_joint(flash, cfg);
        // PE = 0 cleared ACK; own address, general call and clock set-up are
        // kept. Re-enable with the bits as they were.
        pac::I2C1.cr1().modify(|w| w.set_pe(true));
        // ACK can be set only once PE = 1: a second write.
        pac::I2C1.cr1().modify(|w| {
            w.set_ack(cr1.ack());
            w.set_engc(cr1.engc());
            w.set_nostretch(cr1.nostretch());
        });
        result
    })
}
