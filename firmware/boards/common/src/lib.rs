//! What both Navi-Robot board images (joint and chain master) share.
//!
//! Both run on an STM32F411CE ("Black Pill" class board: 25 MHz crystal,
//! 512 KiB flash, 128 KiB RAM). This crate holds the one clock tree both use,
//! so the I2C timing of the master and of the joints is derived from the same
//! numbers, and the boot-time read of the reset flags
//! ([`take_reset_flags`], decoded by `board_logic::reset_cause::from_csr`).
//!
//! ```ignore
//! let p = embassy_stm32::init(board_common::embassy_config());
//! ```
#![no_std]

use embassy_stm32::rcc::{
    AHBPrescaler, APBPrescaler, Hse, HseMode, Pll, PllMul, PllPDiv, PllPreDiv, PllQDiv, PllSource,
    Sysclk,
};
use embassy_stm32::time::Hertz;

/// Crystal on the board (Black Pill F411CE: 25 MHz).
pub const HSE_HZ: u32 = 25_000_000;
/// Core clock: 25 MHz / 25 * 384 / 4. 96 MHz (not the 100 MHz maximum) so the
/// PLL's Q output is exactly the 48 MHz USB needs (384 / 8).
pub const SYSCLK_HZ: u32 = 96_000_000;
/// APB1 (I2C, TIM2..5 run at 2x this): limited to 50 MHz on the F411.
pub const APB1_HZ: u32 = SYSCLK_HZ / 2;

/// The embassy-stm32 configuration both images start from.
pub fn embassy_config() -> embassy_stm32::Config {
    let mut config = embassy_stm32::Config::default();
    config.rcc.hse = Some(Hse {
        freq: Hertz(HSE_HZ),
        mode: HseMode::Oscillator,
    });
    config.rcc.pll_src = PllSource::HSE;
    config.rcc.pll = Some(Pll {
        prediv: PllPreDiv::DIV25,
        mul: PllMul::MUL384,
        divp: Some(PllPDiv::DIV4),
        divq: Some(PllQDiv::DIV8),
        divr: None,
    });
    config.rcc.ahb_pre = AHBPrescaler::DIV1;
    config.rcc.apb1_pre = APBPrescaler::DIV2;
    config.rcc.apb2_pre = APBPrescaler::DIV1;
    config.rcc.sys = Sysclk::PLL1_P;
    config
}

/// Reads `RCC_CSR` (the reset flags of the reset that started this boot)
/// and clears the flags (RMVF), so the next boot sees only its own cause.
/// Call it once, first thing in `main`: the flags are sticky until cleared
/// and nothing else in the images touches them.
pub fn take_reset_flags() -> u32 {
    let rcc = embassy_stm32::pac::RCC;
    let flags = rcc.csr().read().0;
    rcc.csr().modify(|w| w.set_rmvf(true));
    flags
}

pub mod store_flash;
