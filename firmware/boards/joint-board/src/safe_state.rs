//! The joint's last resort: on a panic or a HardFault, stop stepping, lock
//! the brake while the stepper still holds, then take the torque off and
//! halt.
//!
//! This path touches registers directly (no driver objects, no locks): the
//! panic may have happened anywhere, including inside the core's critical
//! section or before `main` configured the pins. It follows the core's own
//! fault policy (torque until the brake holds), as
//! `board_logic::brake_lock::safe_stop`, tested on the host:
//! 1. parks STEP low (no more steps) and stops the clutch motor (the clutch
//!    is self-locking: it keeps its state); the stepper driver's enable is
//!    left as it was, so a joint under load keeps its holding torque;
//! 2. drives the brake motor forward until its current passes the lock
//!    threshold (after the inrush blanking time), or over-current, or the
//!    lock timeout, then cuts it: the brake is self-locking, so it stays
//!    locked without power (hardware.md, 2.5-2.7);
//! 3. only then disables the stepper driver (nENABLE high). A driver that
//!    was off is never switched on.
//!
//! Every wait is a bounded busy loop counted in core cycles, so the path
//! ends even when clocks or the ADC are not set up (at the 16 MHz reset clock
//! the waits just last longer). A fault inside this path (second entry)
//! switches everything off at once, stepper included.

use core::sync::atomic::{AtomicBool, AtomicU16, Ordering};

use board_logic::brake_lock::{safe_stop, LockHw, LockParams, SafeStopHw, SafeStopOutcome};
use embassy_stm32::pac;
use embassy_stm32::pac::gpio::vals::Moder;

use crate::pins;

static THRESHOLD_MA: AtomicU16 = AtomicU16::new(0);
static OVER_CURRENT_MA: AtomicU16 = AtomicU16::new(0);
static BLANKING_MS: AtomicU16 = AtomicU16::new(50);
/// Until `set_params` runs: a timeout-only lock attempt (threshold 0).
static LOCK_TIMEOUT_MS: AtomicU16 = AtomicU16::new(500);
/// A fault inside the fault path must not run it again.
static ENTERED: AtomicBool = AtomicBool::new(false);

/// Publishes the brake parameters the panic path uses, copied from the
/// joint's configuration at start-up (and after a brake calibration),
/// because the core itself may be unreachable when the path runs.
pub fn set_params(p: &LockParams) {
    THRESHOLD_MA.store(p.threshold_ma, Ordering::Relaxed);
    OVER_CURRENT_MA.store(p.over_current_ma, Ordering::Relaxed);
    BLANKING_MS.store(p.blanking_ms, Ordering::Relaxed);
    LOCK_TIMEOUT_MS.store(p.lock_timeout_ms, Ordering::Relaxed);
}

fn params() -> LockParams {
    LockParams {
        threshold_ma: THRESHOLD_MA.load(Ordering::Relaxed),
        over_current_ma: OVER_CURRENT_MA.load(Ordering::Relaxed),
        blanking_ms: BLANKING_MS.load(Ordering::Relaxed),
        lock_timeout_ms: LOCK_TIMEOUT_MS.load(Ordering::Relaxed),
    }
}

/// Core cycles per millisecond at the configured clock.
const CYCLES_PER_MS: u32 = board_common::SYSCLK_HZ / 1_000;

/// Brake locked with the stepper holding, then stepper off. `None` if the
/// path had already run (a fault inside the fault path): every output,
/// the stepper included, is forced off again and the lock is not retried.
pub fn enter() -> Option<SafeStopOutcome> {
    pac::RCC.ahb1enr().modify(|w| w.set_gpioben(true));
    let stepper_was_enabled = stepper_enabled_now();
    // Outputs first, before anything that could fault again.
    park_outputs();
    if ENTERED.swap(true, Ordering::AcqRel) {
        set_stepper_enabled(false);
        return None;
    }
    adc_setup();
    Some(safe_stop(&params(), stepper_was_enabled, &mut RawJoint))
}

/// Whether the stepper driver is on: nENABLE is an output driven low. At
/// reset (or before `main` set it up) the pin is an input: off.
fn stepper_enabled_now() -> bool {
    let gpiob = pac::GPIOB;
    gpiob.moder().read().moder(pins::NENABLE_PIN) == Moder::OUTPUT
        && gpiob.odr().read().odr(pins::NENABLE_PIN) == pac::gpio::vals::Odr::LOW
}

/// STEP low, both H-bridges idle; nENABLE untouched.
fn park_outputs() {
    let gpiob = pac::GPIOB;
    // Levels before modes, so each pin turns into an output already at its
    // safe level.
    gpiob.bsrr().write(|w| {
        w.set_br(pins::STEP_PIN, true);
        w.set_br(pins::CLUTCH_LOCK_PIN, true);
        w.set_br(pins::CLUTCH_RELEASE_PIN, true);
        w.set_br(pins::BRAKE_LOCK_PIN, true);
        w.set_br(pins::BRAKE_RELEASE_PIN, true);
    });
    gpiob.moder().modify(|w| {
        for pin in [
            pins::STEP_PIN,
            pins::CLUTCH_LOCK_PIN,
            pins::CLUTCH_RELEASE_PIN,
            pins::BRAKE_LOCK_PIN,
            pins::BRAKE_RELEASE_PIN,
        ] {
            w.set_moder(pin, Moder::OUTPUT);
        }
    });
}

/// nENABLE low (driver on) or high (off), as an output.
fn set_stepper_enabled(on: bool) {
    let gpiob = pac::GPIOB;
    gpiob.bsrr().write(|w| {
        if on {
            w.set_br(pins::NENABLE_PIN, true);
        } else {
            w.set_bs(pins::NENABLE_PIN, true);
        }
    });
    gpiob
        .moder()
        .modify(|w| w.set_moder(pins::NENABLE_PIN, Moder::OUTPUT));
}

/// Reloads the independent watchdog (a no-op if it was never started).
/// The panic path keeps it fed: the lock attempt takes up to the lock
/// timeout, longer than the watchdog, and a reset would leave the latched
/// panic for a fresh start in Idle; halting is the contract.
fn pet_watchdog() {
    pac::IWDG
        .kr()
        .write(|w| w.set_key(pac::iwdg::vals::Key::RESET));
}

/// The stepper enable, the brake H-bridge and its current channel by raw
/// register access.
struct RawJoint;

impl SafeStopHw for RawJoint {
    fn park_outputs(&mut self) {
        park_outputs();
    }
    fn stepper_enable(&mut self, on: bool) {
        set_stepper_enabled(on);
    }
}

impl LockHw for RawJoint {
    fn drive_lock(&mut self, on: bool) {
        // The release side stays low (set by park_outputs).
        pac::GPIOB.bsrr().write(|w| {
            if on {
                w.set_bs(pins::BRAKE_LOCK_PIN, true);
            } else {
                w.set_br(pins::BRAKE_LOCK_PIN, true);
            }
        });
    }
    fn wait_1ms(&mut self) {
        pet_watchdog();
        cortex_m::asm::delay(CYCLES_PER_MS);
    }
    fn current_ma(&mut self) -> Option<u16> {
        adc_read(pins::BRAKE_CURRENT_ADC_CHANNEL).map(pins::adc_counts_to_ma)
    }
}

/// Upper bound of busy-wait iterations for one conversion (a 56-cycle
/// sample + 12-bit conversion takes well under 100 core cycles).
const ADC_MAX_POLLS: u32 = 10_000;

fn adc_setup() {
    pac::RCC.ahb1enr().modify(|w| w.set_gpioaen(true));
    pac::RCC.apb2enr().modify(|w| w.set_adc1en(true));
    pac::GPIOA
        .moder()
        .modify(|w| w.set_moder(usize::from(pins::BRAKE_CURRENT_ADC_CHANNEL), Moder::ANALOG));
    let adc = pac::ADC1;
    if !adc.cr2().read().adon() {
        adc.cr2().modify(|w| w.set_adon(true));
        // t_STAB is 3 us at most.
        cortex_m::asm::delay(CYCLES_PER_MS / 100);
    }
}

fn adc_read(channel: u8) -> Option<u16> {
    let adc = pac::ADC1;
    adc.smpr2()
        .modify(|w| w.set_smp(usize::from(channel), pac::adc::vals::SampleTime::CYCLES56));
    adc.sqr1().modify(|w| w.set_l(0));
    adc.sqr3().modify(|w| w.set_sq(0, channel));
    adc.sr().modify(|w| w.set_eoc(false));
    adc.cr2().modify(|w| w.set_swstart(true));
    for _ in 0..ADC_MAX_POLLS {
        if adc.sr().read().eoc() {
            return Some(adc.dr().read().data());
        }
    }
    None
}

#[panic_handler]
fn panic(info: &core::panic::PanicInfo) -> ! {
    cortex_m::interrupt::disable();
    let outcome = enter();
    defmt::error!("panic: {}", defmt::Display2Format(info));
    defmt::error!(
        "safe state: brake lock with the stepper holding, then off: {}",
        outcome
    );
    // Let a debugger see it (probe-rs stops on the HardFault and prints a
    // backtrace); without one, the HardFault handler below halts.
    cortex_m::asm::udf()
}

#[cortex_m_rt::exception]
unsafe fn HardFault(_frame: &cortex_m_rt::ExceptionFrame) -> ! {
    let _ = enter();
    // Halt, outputs safe, watchdog fed (see pet_watchdog).
    loop {
        pet_watchdog();
        cortex_m::asm::delay(CYCLES_PER_MS);
    }
}
