//! Joint controller image: one per joint, six on the chain.
//!
//! Wires the STM32F411's peripherals to the `navi-joint` core:
//! - I2C1 as the chain's target at the joint's address (plus general call),
//!   event by event from its interrupts ([`i2c_target`]);
//! - TIM2's update interrupt at the core's step tick rate, raising and
//!   lowering STEP as the step generator says;
//! - `poll(now)` from the thread-mode loop, with the encoder on SPI1, the
//!   clutch and brake H-bridges and their current on ADC1 ([`hw`]);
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

use core::cell::RefCell;

use board_logic::brake_lock::LockParams;
use board_logic::i2c_target::{I2cTarget, TargetEvents};
use critical_section::Mutex;
use defmt::info;
use defmt_rtt as _;
use embassy_executor::Spawner;
use embassy_stm32::adc::{Adc, AdcChannel};
use embassy_stm32::gpio::{Level, Output, Speed};
use embassy_stm32::i2c::{self, Address, I2c, OwnAddresses, SlaveAddrConfig};
use embassy_stm32::interrupt;
use embassy_stm32::interrupt::{InterruptExt, Priority};
use embassy_stm32::pac;
use embassy_stm32::spi::{self, Spi};
use embassy_stm32::time::Hertz;
use embassy_stm32::timer::low_level::{RoundTo, Timer};
use embassy_stm32::wdg::IndependentWatchdog;
use embassy_time::{Delay, Duration, Instant, Ticker};
use embedded_hal_bus::spi::ExclusiveDevice;
use navi_joint::brake::{unit_index, BrakeUnit, PinHBridge};
use navi_joint::config::{JointConfig, STEP_TICK_HZ};
use navi_joint::controller::JointHardware;
use navi_joint::time::Ticks;

use crate::hw::{ActiveLow, Joint};
use crate::i2c_target::PacRegs;

/// How often `poll` runs (the core asks for ~1 ms, at most 10 ms).
const POLL_PERIOD: Duration = Duration::from_millis(1);
/// Independent watchdog: a main loop stuck this long resets the MCU; with
/// the pins back to inputs the PCB's pull resistors keep the stepper driver
/// off and the H-bridges idle, and the brake holds by itself.
const WATCHDOG_TIMEOUT_US: u32 = 100_000;
/// The status LED toggles every this many polls (1 Hz blink: alive).
const HEARTBEAT_POLLS: u32 = 500;
/// The longest `poll` of the last this many polls is logged (debug level):
/// `poll` holds the lock the 10 us step tick needs, so a poll longer than
/// one tick period delays steps (see README, "Not supported").
const POLL_STATS_POLLS: u32 = 1_000;

/// The core, shared by the step tick, the I2C interrupts and `poll`. One
/// critical-section mutex serialises them, as the core asks.
static JOINT: Mutex<RefCell<Option<Joint>>> = Mutex::new(RefCell::new(None));
/// The I2C1 target driver (only the I2C interrupts use it).
static TARGET: Mutex<RefCell<Option<I2cTarget<PacRegs>>>> = Mutex::new(RefCell::new(None));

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
    let p = embassy_stm32::init(board_common::embassy_config());
    let config = JointConfig::for_joint(pins::JOINT_INDEX);
    info!(
        "navi joint {}: i2c address {=u8:#x}",
        pins::JOINT_INDEX,
        config.i2c_address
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

    let joint = Joint::new(
        config,
        JointHardware {
            encoder,
            step,
            dir,
            enable,
            clutch,
            brake,
            current,
        },
        now(),
    );
    let address = joint.i2c_address();
    critical_section::with(|cs| JOINT.borrow_ref_mut(cs).replace(joint));

    // I2C1 target: embassy configures clocks, pins, timing, own address and
    // general call; board_logic::i2c_target then runs it event by event.
    let i2c_target = I2c::new_blocking(p.I2C1, p.PB6, p.PB7, i2c::Config::default())
        .into_slave_multimaster(SlaveAddrConfig {
            addr: OwnAddresses::OA1(Address::SevenBit(address)),
            general_call: true,
        });
    critical_section::with(|cs| {
        TARGET
            .borrow_ref_mut(cs)
            .replace(I2cTarget::new(PacRegs::new(pac::I2C1)))
    });

    // Step tick: TIM2's update interrupt at the core's fixed rate.
    let step_timer = Timer::new(p.TIM2);
    step_timer.set_frequency(Hertz(STEP_TICK_HZ), RoundTo::Faster);
    step_timer.enable_update_interrupt(true);

    // Priorities: the step tick pre-empts the bus (its timing is the
    // motion's timing); poll() runs in thread mode below both.
    interrupt::TIM2.set_priority(Priority::P1);
    interrupt::I2C1_EV.set_priority(Priority::P2);
    interrupt::I2C1_ER.set_priority(Priority::P2);
    // SAFETY: the handlers below only touch state behind the mutexes,
    // which are filled above.
    unsafe {
        interrupt::I2C1_EV.enable();
        interrupt::I2C1_ER.enable();
        interrupt::TIM2.enable();
    }
    step_timer.start();

    // Halted by a debugger, the watchdog stops too (DBGMCU freeze).
    pac::DBGMCU.apb1fzr().modify(|w| w.set_iwdg(true));
    let mut watchdog = IndependentWatchdog::new(p.IWDG, WATCHDOG_TIMEOUT_US);
    watchdog.unleash();

    let mut led = Output::new(p.PC13, Level::High, Speed::Low);
    let mut polls: u32 = 0;
    let mut max_poll_cycles: u32 = 0;
    // SAFETY: only the cycle counter is touched; nothing else owns DCB/DWT.
    let mut core_peripherals = unsafe { cortex_m::Peripherals::steal() };
    core_peripherals.DCB.enable_trace();
    core_peripherals.DWT.enable_cycle_counter();
    let mut ticker = Ticker::every(POLL_PERIOD);
    loop {
        let now = now();
        let started = cortex_m::peripheral::DWT::cycle_count();
        let params = critical_section::with(|cs| {
            JOINT.borrow_ref_mut(cs).as_mut().map(|joint| {
                joint.poll(now);
                lock_params(joint.config())
            })
        });
        let poll_cycles = cortex_m::peripheral::DWT::cycle_count().wrapping_sub(started);
        max_poll_cycles = max_poll_cycles.max(poll_cycles);
        // A brake calibration changes the threshold the panic path uses.
        if let Some(params) = params {
            safe_state::set_params(&params);
        }
        watchdog.pet();
        polls = polls.wrapping_add(1);
        if polls % HEARTBEAT_POLLS == 0 {
            led.toggle();
        }
        if polls % POLL_STATS_POLLS == 0 {
            defmt::debug!(
                "longest poll: {=u32} cycles ({=u32} us)",
                max_poll_cycles,
                max_poll_cycles / (board_common::SYSCLK_HZ / 1_000_000)
            );
            max_poll_cycles = 0;
        }
        ticker.next().await;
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
    critical_section::with(|cs| {
        let mut target = TARGET.borrow_ref_mut(cs);
        let mut joint = JOINT.borrow_ref_mut(cs);
        if let (Some(target), Some(joint)) = (target.as_mut(), joint.as_mut()) {
            f(target, &mut BusEvents { joint, now });
            let address = joint.i2c_address();
            let oar1 = pac::I2C1.oar1();
            if oar1.read().add() != u16::from(address) << 1 {
                oar1.modify(|w| w.set_add(u16::from(address) << 1));
            }
        }
    });
}

#[interrupt]
fn TIM2() {
    pac::TIM2.sr().write(|w| w.set_uif(false));
    critical_section::with(|cs| {
        if let Some(joint) = JOINT.borrow_ref_mut(cs).as_mut() {
            joint.step_tick();
        }
    });
}

#[interrupt]
fn I2C1_EV() {
    with_bus(|target, events| target.on_event(events));
}

#[interrupt]
fn I2C1_ER() {
    with_bus(|target, events| target.on_error(events));
}
