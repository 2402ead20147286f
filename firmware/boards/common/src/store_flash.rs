//! The configuration store's flash on the STM32F411, shared by both images:
//! a window over the 16 KiB sectors 1-3 (`0x0800_4000..0x0801_0000`,
//! `navi_store::STM32F411_STORE_SECTORS`) that `navi-store` sees as its
//! whole flash (offset 0 = sector 1), and the watchdog stretch a save needs.
//!
//! The window sits in embassy-stm32's bank 1 region 1 (the four 16 KiB
//! sectors, erase size 16 KiB, word size 4), so an erase is one 16 KiB
//! sector: 250 ms typical, 500 ms max, with the CPU stalled (every fetch
//! from flash waits). `memory.x` must keep the image out of sectors 1-3
//! (`_stext = ORIGIN(FLASH) + 0x10000;`), or a save would erase code.
//!
//! An erase cannot be fed through, so every save runs inside
//! [`with_stretched_watchdog`] (IWDG ~8 s, then the previous period). Each
//! image adds its own guard around that: the joint switches its I2C target
//! off (`joint-board/src/store.rs`), the master saves only with every joint
//! locked (its core refuses otherwise).

use embassy_stm32::flash::{Bank1Region1, Blocking, Error as FlashError};
use embassy_stm32::pac;
use embedded_storage::nor_flash::{
    ErrorType, NorFlash, NorFlashError, NorFlashErrorKind, ReadNorFlash,
};
use navi_store::STM32F411_STORE_SECTORS;

/// Start of the window inside bank 1 region 1 (region offset = flash
/// offset: the region starts at `0x0800_0000`).
const WINDOW_START: u32 = STM32F411_STORE_SECTORS.start;
/// Bytes in the window: three 16 KiB sectors.
const WINDOW_LEN: u32 = STM32F411_STORE_SECTORS.end - STM32F411_STORE_SECTORS.start;

/// IWDG prescaler /64, reload 4095: 4095 * 64 / 32 kHz = 8.2 s (5.6 s at
/// the LSI's 47 kHz maximum): longer than a 16 KiB erase (0.5 s max) plus
/// the slot write and the read-back, with a wide margin.
pub const SAVE_IWDG_PR: pac::iwdg::vals::Pr = pac::iwdg::vals::Pr::DIVIDE_BY64;
pub const SAVE_IWDG_RL: u16 = 0x0FFF;

/// The flash error, as `embedded-storage` wants it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, defmt::Format)]
pub struct StoreFlashError(pub FlashError);

impl NorFlashError for StoreFlashError {
    fn kind(&self) -> NorFlashErrorKind {
        match self.0 {
            FlashError::Unaligned => NorFlashErrorKind::NotAligned,
            FlashError::Size => NorFlashErrorKind::OutOfBounds,
            _ => NorFlashErrorKind::Other,
        }
    }
}

/// Sectors 1-3 as a NOR flash starting at offset 0.
pub struct StoreFlash<'d> {
    region: Bank1Region1<'d, Blocking>,
}

impl<'d> StoreFlash<'d> {
    /// Takes bank 1 region 1 (`Flash::new_blocking(p.FLASH)
    /// .into_blocking_regions().bank1_region1`).
    pub fn new(region: Bank1Region1<'d, Blocking>) -> Self {
        Self { region }
    }

    /// Window offset + length -> region offset, if inside the window.
    fn map(offset: u32, len: usize) -> Result<u32, StoreFlashError> {
        let end = u32::try_from(len)
            .ok()
            .and_then(|l| offset.checked_add(l))
            .filter(|&e| e <= WINDOW_LEN);
        match end {
            Some(_) => Ok(WINDOW_START + offset),
            None => Err(StoreFlashError(FlashError::Size)),
        }
    }
}

impl ErrorType for StoreFlash<'_> {
    type Error = StoreFlashError;
}

impl ReadNorFlash for StoreFlash<'_> {
    const READ_SIZE: usize = 1;

    fn read(&mut self, offset: u32, bytes: &mut [u8]) -> Result<(), Self::Error> {
        let at = Self::map(offset, bytes.len())?;
        self.region
            .blocking_read(at, bytes)
            .map_err(StoreFlashError)
    }

    fn capacity(&self) -> usize {
        WINDOW_LEN as usize
    }
}

impl NorFlash for StoreFlash<'_> {
    const WRITE_SIZE: usize = 4;
    const ERASE_SIZE: usize = 16 * 1024;

    fn erase(&mut self, from: u32, to: u32) -> Result<(), Self::Error> {
        if from > to {
            return Err(StoreFlashError(FlashError::Size));
        }
        let at = Self::map(from, (to - from) as usize)?;
        self.region
            .blocking_erase(at, at + (to - from))
            .map_err(StoreFlashError)
    }

    fn write(&mut self, offset: u32, bytes: &[u8]) -> Result<(), Self::Error> {
        let at = Self::map(offset, bytes.len())?;
        self.region
            .blocking_write(at, bytes)
            .map_err(StoreFlashError)
    }
}

/// Waits (bounded) until the IWDG took a new prescaler/reload value.
fn iwdg_wait_updated() {
    // PVU/RVU clear within 5 LSI cycles (~150 us); 100k reads at 96 MHz
    // is far longer. If they never clear, carry on: the old value holds.
    for _ in 0..100_000 {
        let sr = pac::IWDG.sr().read();
        if !sr.pvu() && !sr.rvu() {
            return;
        }
    }
}

/// Sets the IWDG period (prescaler, reload) and feeds it.
fn iwdg_set(pr: pac::iwdg::vals::Pr, rl: u16) {
    iwdg_wait_updated();
    pac::IWDG
        .kr()
        .write(|w| w.set_key(pac::iwdg::vals::Key::ENABLE));
    pac::IWDG.pr().write(|w| w.set_pr(pr));
    pac::IWDG.rlr().write(|w| w.set_rl(rl));
    iwdg_wait_updated();
    pac::IWDG
        .kr()
        .write(|w| w.set_key(pac::iwdg::vals::Key::RESET));
}

/// Runs `save` with the IWDG stretched to ~8 s, then restores the period
/// that was set before (and feeds it).
pub fn with_stretched_watchdog<R>(save: impl FnOnce() -> R) -> R {
    let old_pr = pac::IWDG.pr().read().pr();
    let old_rl = pac::IWDG.rlr().read().rl();
    iwdg_set(SAVE_IWDG_PR, SAVE_IWDG_RL);
    let result = save();
    iwdg_set(old_pr, old_rl);
    result
}
