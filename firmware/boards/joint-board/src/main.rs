//! Joint controller image: one per joint, six on the chain.
//!
//! Wires the STM32F411's peripherals to the `navi-joint` core:
//! - I2C1 as the chain's target at the joint's address (plus general call),
//!   event by event from its interrupts ([`i2c_target`]);
//! - TIM2 as a free-running 32-bit counter at the timer clock whose
//!   compare channel 1 fires every step tick (Klipper-style scheduling:
//!   the ISR programs the next due time); the ISR runs the core's
//!   [`StepIsr`] (generator + STEP pin) on its own, outside the core's lock;
//! - `poll(now)` from the thread-mode loop, with the encoder on SPI1, the
//!   clutch and brake H-bridges and their current on ADC1 ([`hw`]);
//!
//! # Locking: why BASEPRI and not one global critical section
//! The core (`JointController`) is used by thread-mode `poll` and by both
//! I2C interrupts, and each of those entries takes long (poll's blocking
//! SPI encoder read, LATCH's SPI read, PREPARE's planning: 15-130 us).
//! Under a PRIMASK critical section that masked the 10 us step tick and
//! merged ticks silently. Now:
//! - the step ISR (TIM2, priority P0, the highest) never touches the core:
//!   it owns the generator and the STEP pin and talks to the core through
//!   the lock-free `navi_joint::ramp::step::StepChannel` (atomics only);
//! - the core is a resource with a ceiling (RTIC's stack resource policy):
//!   [`CoreCell::lock`] raises BASEPRI to the I2C interrupts' priority
//!   (P2), the highest priority of any user, so poll and the I2C handlers
//!   exclude each other while TIM2 (and the time driver, P1) stay live.
//!   The I2C handlers share one priority and so never pre-empt each other.
//!
//! An embassy `InterruptExecutor` at a higher priority would also work, but
//! the step tick is a 10 us periodic ISR with no await points: a plain
//! top-priority handler is cheaper and its worst case is simpler to bound.
//! What still masks TIM2 is outside the core and not measured (no QEMU
//! model of this board): embassy-time's TIM5 interrupt (a short
//! `critical_section`, PRIMASK, twice per 65 ms: `poll` is paced by reading
//! the clock, so no alarm interrupt runs every millisecond) and defmt-rtt
//! while a log line is written (so `DEFMT_LOG` stays at `info`: nothing is
//! logged while moving; at `debug` the core's transition logs would add
//! PRIMASK windows inside poll and the I2C events). A step tick delayed
//! past 5 us by any of these still never goes unseen: the core counts it
//! and faults StepLate.
//! - a panic/HardFault path that turns the stepper off and locks the brake
//!   ([`safe_state`]).
//!
//! The pin map and the address live in [`pins`].
#![no_std]
#![no_main]

mod hw;
mod i2c_target;
mod pins;
mod safe_state;
mod store;

use core::cell::UnsafeCell;

use board_logic::brake_lock::LockParams;
use board_logic::i2c_target::{I2cTarget, TargetEvents};
use defmt::info;
use defmt_rtt as _;
use embassy_executor::Spawner;
use embassy_stm32::adc::{Adc, AdcChannel};
use embassy_stm32::gpio::{Level, Output, Speed};
use embassy_stm32::i2c::{self, Address, I2c, OwnAddresses, SlaveAddrConfig};
use embassy_stm32::interrupt;
use embassy_stm32::interrupt::{InterruptExt, Priority};
use embassy_stm32::pac;
use embassy_stm32::pac::timer::regs::SrGp16;
use embassy_stm32::spi::{self, Spi};
use embassy_stm32::time::Hertz;
use embassy_stm32::timer::low_level::Timer;
use embassy_stm32::wdg::IndependentWatchdog;
use embassy_time::{Delay, Duration, Instant};
use embedded_hal_bus::spi::ExclusiveDevice;
use navi_joint::brake::{unit_index, BrakeUnit, PinHBridge};
use navi_joint::config::JointConfig;
use navi_joint::controller::JointHardware;
use navi_joint::ramp::step::{SharedStep, StepChannel, StepClock, StepIsr};
use navi_joint::time::Ticks;

use crate::hw::{ActiveLow, Joint, Pin};
use crate::i2c_target::PacRegs;

/// How often `poll` runs (the core asks for ~1 ms, at most 10 ms).
const POLL_PERIOD: Duration = Duration::from_millis(1);
/// Independent watchdog: a main loop stuck this long resets the MCU; with
/// the pins back to inputs the PCB's pull resistors keep the stepper driver
/// off and the H-bridges idle, and the brake holds by itself.
const WATCHDOG_TIMEOUT_US: u32 = 100_000;
/// The status LED toggles every this many polls (1 Hz blink: alive).
const HEARTBEAT_POLLS: u32 = 500;
/// The longest `poll` and the step ISR's lateness over this many polls
/// are logged (debug level).
const POLL_STATS_POLLS: u32 = 1_000;

/// Priority of the step tick: above everything (P0).
const STEP_PRIORITY: Priority = Priority::P0;
/// embassy-time's TIM5 interrupt: below the step tick.
const TIME_DRIVER_PRIORITY: Priority = Priority::P1;
/// Both I2C1 interrupts; also the ceiling of the core's lock.
const BUS_PRIORITY: Priority = Priority::P2;

/// A resource shared by thread mode and the I2C interrupts, locked by
/// raising BASEPRI to their ceiling ([`BUS_PRIORITY`]): no PRIMASK, so the
/// step tick is never masked by it.
struct CoreCell<T>(UnsafeCell<Option<T>>);

// SAFETY: every access goes through `lock` (BASEPRI at the ceiling of all
// users, so no user pre-empts another) or `init` (before any user's
// interrupt is enabled); single core.
unsafe impl<T: Send> Sync for CoreCell<T> {}

impl<T> CoreCell<T> {
    const fn new() -> Self {
        CoreCell(UnsafeCell::new(None))
    }

    /// Fills the cell; only from `main` before the users' interrupts are
    /// enabled.
    fn init(&self, value: T) {
        self.lock(|slot| *slot = Some(value));
    }

    /// Runs `f` with the resource; not re-entrant (never lock inside `f`).
    fn lock<R>(&self, f: impl FnOnce(&mut Option<T>) -> R) -> R {
        let old = cortex_m::register::basepri::read();
        // Raises only: an I2C handler (already at the ceiling) keeps it.
        cortex_m::register::basepri_max::write(u8::from(BUS_PRIORITY));
        // SAFETY: at the ceiling no other user of the cell can run.
        let r = f(unsafe { &mut *self.0.get() });
        // SAFETY: restores the level this context had on entry.
        unsafe { cortex_m::register::basepri::write(old) };
        r
    }
}

/// Everything the core's users share.
struct Core {
    joint: Joint,
    /// The I2C1 target driver (only the I2C interrupts use it).
    target: I2cTarget<PacRegs>,
}

static CORE: CoreCell<Core> = CoreCell::new();

/// The hand-off between the core (producer) and the step ISR (consumer).
static STEP_CHANNEL: StepChannel = StepChannel::new();

/// The step ISR's own state: filled by `main` before TIM2's interrupt is
/// enabled, then touched by that handler only.
struct IsrOwned<T>(UnsafeCell<Option<T>>);

// SAFETY: see the type's doc: one writer before the interrupt exists, one
// user (the TIM2 handler, which does not pre-empt itself) after.
unsafe impl<T: Send> Sync for IsrOwned<T> {}

static STEP_ISR: IsrOwned<StepIsr<Pin>> = IsrOwned(UnsafeCell::new(None));

/// `now` for the core: embassy-time runs at 1 MHz (tick-hz-1_000_000), so
/// its ticks are the core's microseconds.
fn now() -> Ticks {
    Ticks::from_us(Instant::now().as_micros())
}

/// The panic path's copy of the brake parameters (see `safe_state`).
fn lock_params(config: &JointConfig) -> LockParams {
    let brake = config.brakes[unit_index(BrakeUnit::Brake)];
    LockParams {
        threshold_ma: brake.threshold_ma,
        over_current_ma: brake.over_current_ma,
        blanking_ms: config.brake_timing.blanking_ms,
        lock_timeout_ms: config.brake_timing.lock_timeout_ms,
    }
}

#[embassy_executor::main]
async fn main(_spawner: Spawner) {
    // Read (and clear) the reset flags before anything else can reset.
    let reset_cause = board_logic::reset_cause::from_csr(board_common::take_reset_flags());
    let p = embassy_stm32::init(board_common::embassy_config());
    // The stored configuration (address, zero offset, limits, thresholds),
    // or the defaults for this joint index; a stored copy that cannot be
    // used latches ConfigInvalid below.
    let mut store_flash = board_common::store_flash::StoreFlash::new(
        embassy_stm32::flash::Flash::new_blocking(p.FLASH)
            .into_blocking_regions()
            .bank1_region1,
    );
    let (config, stored) = match navi_store::load_joint(&mut store_flash, pins::JOINT_INDEX) {
        Ok(loaded) => loaded,
        Err(e) => {
            defmt::warn!("config store unreadable: {}", e);
            (
                JointConfig::for_joint(pins::JOINT_INDEX),
                navi_store::LoadOutcome::Defaults(navi_store::DefaultsReason::Corrupt {
                    reason: navi_store::CorruptReason::NoValidCopy,
                }),
            )
        }
    };
    info!("config: {}", stored);
    info!(
        "navi joint {}: i2c address {=u8:#x}, reset cause {}",
        pins::JOINT_INDEX,
        config.i2c_address,
        defmt::Debug2Format(&reset_cause)
    );
    safe_state::set_params(&lock_params(&config));

    // Outputs come up at their safe levels: driver off, motors idle.
    let enable = ActiveLow(Output::new(p.PB14, Level::High, Speed::Low));
    let step = Output::new(p.PB12, Level::Low, Speed::VeryHigh);
    let dir = Output::new(p.PB13, Level::Low, Speed::High);
    let clutch = PinHBridge::new(
        Output::new(p.PB4, Level::Low, Speed::Low),
        Output::new(p.PB5, Level::Low, Speed::Low),
    );
    let brake = PinHBridge::new(
        Output::new(p.PB8, Level::Low, Speed::Low),
        Output::new(p.PB9, Level::Low, Speed::Low),
    );

    let mut spi_config = spi::Config::default();
    spi_config.frequency = Hertz(pins::ENCODER_SPI_HZ);
    spi_config.mode = spi::MODE_1;
    let spi = Spi::new_blocking(p.SPI1, p.PA5, p.PA7, p.PA6, spi_config);
    let cs = Output::new(p.PA4, Level::High, Speed::High);
    // Infallible: embassy's GPIO cannot fail.
    let Ok(encoder) = ExclusiveDevice::new(spi, cs, Delay);

    let current =
        hw::AdcCurrentSense::new(Adc::new(p.ADC1), p.PA1.degrade_adc(), p.PA2.degrade_adc());

    // Step timer: TIM2 counts freely at its clock (96 MHz: APB1 x 2);
    // compare channel 1 is re-armed by the ISR one period ahead.
    let step_timer = Timer::new(p.TIM2);
    let step_clock = StepClock::for_time_base(step_timer.get_clock_frequency().0);
    let tim = pac::TIM2;
    tim.psc().write_value(0);
    tim.arr().write_value(u32::MAX);
    tim.egr().write(|w| w.set_ug(true));
    tim.sr().write_value(SrGp16(0));
    let first_due = tim.cnt().read().wrapping_add(step_clock.period);
    tim.ccr(0).write_value(first_due);
    tim.dier().modify(|w| w.set_ccie(0, true));
    // SAFETY: TIM2's interrupt is not enabled yet; nothing else uses it.
    unsafe { *STEP_ISR.0.get() = Some(StepIsr::new(step, step_clock, first_due)) };

    let mut joint = Joint::new(
        config,
        JointHardware {
            encoder,
            step: SharedStep::new(&STEP_CHANNEL),
            dir,
            enable,
            clutch,
            brake,
            current,
        },
        now(),
    );
    joint.set_reset_cause(reset_cause);
    if stored.is_fault() {
        joint.report_config_invalid(now());
    }
    let address = joint.i2c_address();

    // I2C1 target: embassy configures clocks, pins, timing, own address and
    // general call; board_logic::i2c_target then runs it event by event.
    let i2c_target = I2c::new_blocking(p.I2C1, p.PB6, p.PB7, i2c::Config::default())
        .into_slave_multimaster(SlaveAddrConfig {
            addr: OwnAddresses::OA1(Address::SevenBit(address)),
            general_call: true,
        });
    CORE.init(Core {
        joint,
        target: I2cTarget::new(PacRegs::new(pac::I2C1)),
    });

    // Priorities: the step tick above everything (its timing is the
    // motion's timing), then the time driver, then the bus; poll() runs in
    // thread mode below all.
    interrupt::TIM2.set_priority(STEP_PRIORITY);
    interrupt::TIM5.set_priority(TIME_DRIVER_PRIORITY);
    interrupt::I2C1_EV.set_priority(BUS_PRIORITY);
    interrupt::I2C1_ER.set_priority(BUS_PRIORITY);
    // SAFETY: the handlers below only touch CORE (through its lock),
    // STEP_ISR and STEP_CHANNEL, all filled above.
    unsafe {
        interrupt::I2C1_EV.enable();
        interrupt::I2C1_ER.enable();
        interrupt::TIM2.enable();
    }
    tim.cr1().modify(|w| w.set_cen(true));

    // Halted by a debugger, the watchdog stops too (DBGMCU freeze).
    // TIM2 too, so a halt does not leave its compare behind the counter.
    pac::DBGMCU.apb1fzr().modify(|w| {
        w.set_iwdg(true);
        w.set_tim2(true);
    });
    let mut watchdog = IndependentWatchdog::new(p.IWDG, WATCHDOG_TIMEOUT_US);
    watchdog.unleash();

    let mut led = Output::new(p.PC13, Level::High, Speed::Low);
    let mut polls: u32 = 0;
    let mut max_poll_cycles: u32 = 0;
    // SAFETY: only the cycle counter is touched; nothing else owns DCB/DWT.
    let mut core_peripherals = unsafe { cortex_m::Peripherals::steal() };
    core_peripherals.DCB.enable_trace();
    core_peripherals.DWT.enable_cycle_counter();
    let mut next_poll = Instant::now();
    loop {
        let now = now();
        let started = cortex_m::peripheral::DWT::cycle_count();
        let params = CORE.lock(|core| {
            core.as_mut().map(|core| {
                core.joint.poll(now);
                let save = core.joint.take_save_request().then(|| *core.joint.config());
                (
                    lock_params(core.joint.config()),
                    core.joint.step_timing(),
                    save,
                )
            })
        });
        let poll_cycles = cortex_m::peripheral::DWT::cycle_count().wrapping_sub(started);
        max_poll_cycles = max_poll_cycles.max(poll_cycles);
        // A brake calibration changes the threshold the panic path uses.
        let mut step_timing = None;
        if let Some((params, timing, save)) = params {
            safe_state::set_params(&params);
            step_timing = Some(timing);
            // SAVE_CONFIG (accepted only while locked, stepper off): write
            // outside the core's lock, watchdog stretched, target off the
            // bus for the erase (store::save_guarded).
            if let Some(cfg) = save {
                match store::save_guarded(&mut store_flash, &cfg) {
                    Ok(outcome) => info!("config saved: {}", outcome),
                    Err(e) => defmt::warn!("config save failed: {}", e),
                }
            }
        }
        let now_ms = (Instant::now().as_micros() / 1_000) as u32;
        with_bus(|target, events| {
            if target.check_stuck(now_ms, events) {
                defmt::warn!(
                    "i2c: target block stuck, reset ({=u32} so far)",
                    target.errors().stuck_resets
                );
            }
        });
        watchdog.pet();
        polls = polls.wrapping_add(1);
        if polls.is_multiple_of(HEARTBEAT_POLLS) {
            led.toggle();
        }
        if polls.is_multiple_of(POLL_STATS_POLLS) {
            defmt::debug!(
                "longest poll: {=u32} cycles ({=u32} us)",
                max_poll_cycles,
                max_poll_cycles / (board_common::SYSCLK_HZ / 1_000_000)
            );
            if let Some(t) = step_timing {
                defmt::debug!(
                    "step ticks: {=u32} late, {=u32} faults, worst {=u32} timer counts late",
                    t.late_ticks,
                    t.late_faults,
                    t.max_lateness
                );
            }
            max_poll_cycles = 0;
        }
        // Wait by reading the clock, not with an embassy-time alarm
        // (Ticker): the time driver's alarm interrupt walks the timer
        // queue inside a PRIMASK critical section, a window that would
        // mask the step tick every millisecond. Without alarms its
        // interrupt only runs twice per 65 ms counter period (short).
        // Thread mode has nothing else to do; the interrupts pre-empt it.
        next_poll += POLL_PERIOD;
        let now = Instant::now();
        if next_poll < now {
            // Overran (a long flash erase): no burst of catch-up polls.
            next_poll = now;
        }
        while Instant::now() < next_poll {
            core::hint::spin_loop();
        }
        // The peripherals' owners live as long as the program.
        let _ = (&i2c_target, &step_timer);
    }
}

/// One interrupt's view of the core for the target driver: the bus events
/// with the time the interrupt was entered.
struct BusEvents<'a> {
    joint: &'a mut Joint,
    now: Ticks,
}

impl TargetEvents for BusEvents<'_> {
    fn address_matched(&mut self, general_call: bool, read: bool) {
        self.joint.i2c_address_matched(general_call, read);
    }
    fn byte_written(&mut self, byte: u8) -> bool {
        self.joint.i2c_byte_written(byte)
    }
    fn byte_requested(&mut self) -> u8 {
        self.joint.i2c_byte_requested()
    }
    fn stop(&mut self) {
        self.joint.i2c_stop(self.now);
    }
}

/// Runs one I2C interrupt's work, then applies an address change the core
/// made (CONFIGURE of the address takes effect after the reply was read).
fn with_bus(f: impl FnOnce(&mut I2cTarget<PacRegs>, &mut BusEvents<'_>)) {
    let now = now();
    CORE.lock(|core| {
        if let Some(Core { joint, target }) = core.as_mut() {
            f(target, &mut BusEvents { joint, now });
            let address = joint.i2c_address();
            let oar1 = pac::I2C1.oar1();
            if oar1.read().add() != u16::from(address) << 1 {
                oar1.modify(|w| w.set_add(u16::from(address) << 1));
            }
        }
    });
}

/// The step tick: no lock, no critical section. Judges the tick's
/// lateness against the compare time it was due at, steps, and re-arms the
/// compare one period after that due time (or after now, re-phased, if it
/// was late).
#[interrupt]
fn TIM2() {
    let tim = pac::TIM2;
    // SR flags are rc_w0: write 0 to CC1IF only.
    let mut clear = SrGp16(!0);
    clear.set_ccif(0, false);
    tim.sr().write_value(clear);
    let now = tim.cnt().read();
    // SAFETY: after main filled it, only this handler touches STEP_ISR.
    let Some(isr) = (unsafe { &mut *STEP_ISR.0.get() }).as_mut() else {
        return;
    };
    isr.tick(&STEP_CHANNEL, now);
    let next = isr.next_due();
    tim.ccr(0).write_value(next);
    // The next due time is at least half a period after `now`, so this
    // only trips under a debugger halt; a compare in the past would not
    // fire for 44 s: take the next tick one period from now (it then
    // comes late and the core re-phases, or faults if moving).
    let after = tim.cnt().read();
    if (after.wrapping_sub(next) as i32) >= 0 {
        tim.ccr(0)
            .write_value(after.wrapping_add(isr.clock().period));
    }
}

#[interrupt]
fn I2C1_EV() {
    with_bus(|target, events| target.on_event(events));
}

#[interrupt]
fn I2C1_ER() {
    with_bus(|target, events| target.on_error(events));
}
