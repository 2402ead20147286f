//! Chain master image: USB CDC-ACM link to the host, I2C controller to the
//! six joints. The protocol logic lives in `navi-master`; this file only wires
//! the STM32F411's peripherals to it.
//!
//! Three concurrent loops on one executor, joined in `main`:
//! - USB device (enumeration, control requests);
//! - host RX: CDC packets -> `HOST_RX` pipe; host TX: `HOST_TX` pipe -> CDC
//!   packets;
//! - the bridge: drains `HOST_RX` into the core, runs `poll(i2c, now)` at the
//!   core's pace (blocking I2C: a full 6-joint cycle is about 0.8 ms at
//!   400 kHz, short enough for the USB loops to wait), and moves the core's
//!   outgoing frames into `HOST_TX`, whole frames only, dropping frames
//!   (counted) when the host does not read, so a stalled host never stalls
//!   the bus cycle. The bridge also samples the hardware E-stop input
//!   (PB0, normally closed to GND, pull-up: open = pressed) before every
//!   `poll` and feeds the independent watchdog.
//!
//! At boot the reset flags are read and logged (the cause goes to the core
//! once it takes one), and
//! a joint bus left stuck by the previous run is freed before I2C1 is set
//! up ([`bus_recovery`]).
#![no_std]
#![no_main]

mod bus_recovery;
mod panic;
mod pins;
mod usb_id;

use board_common::store_flash::{with_stretched_watchdog, StoreFlash};
use defmt::{info, warn};
use defmt_rtt as _;
use embassy_executor::Spawner;
use embassy_futures::join::join4;
use embassy_futures::select::{select, Either};
use embassy_futures::yield_now;
use embassy_stm32::gpio::{Input, Pull};
use embassy_stm32::i2c::{self, I2c};
use embassy_stm32::time::Hertz;
use embassy_stm32::wdg::IndependentWatchdog;
use embassy_stm32::{bind_interrupts, peripherals, usb};
use embassy_sync::blocking_mutex::raw::CriticalSectionRawMutex;
use embassy_sync::pipe::Pipe;
use embassy_time::{Duration, Instant, Timer};
use embassy_usb::class::cdc_acm::{CdcAcmClass, Receiver, Sender, State};
use embassy_usb::driver::EndpointError;
use embassy_usb::Builder;
use navi_master::{Master, MasterConfig, MasterSaveError};
use navi_protocol::i2c::ResetCause;
use navi_protocol::link::{ConfigSource, MAX_LINK_FRAME};
use navi_store::{CorruptReason, DefaultsReason, LoadOutcome};

use crate::bus_recovery::RecoveringI2c;

/// Joint bus clock. 400 kHz is the thesis' bus; `--features i2c-1mhz` is a
/// bench option outside the F411 datasheet (its I2C block stops at 400 kHz).
#[cfg(not(feature = "i2c-1mhz"))]
const I2C_BUS_HZ: u32 = 400_000;
#[cfg(feature = "i2c-1mhz")]
const I2C_BUS_HZ: u32 = 1_000_000;

/// Full-speed bulk endpoint size.
const USB_PACKET_BYTES: u16 = 64;
/// Host -> master buffer: several link frames.
const HOST_RX_BYTES: usize = 512;
/// Master -> host buffer: a few link frames (the core queues the rest).
const HOST_TX_BYTES: usize = 2 * MAX_LINK_FRAME;

/// Independent watchdog of the master, fed by the bridge loop. The longest
/// stretch without a feed is one blocking `poll` with a dead bus: discovery
/// or a cycle with every transfer timing out (2 ms each, write and read,
/// 1 + 3 attempts, 6 joints: about 100 ms, plus up to 2 ms of recovery per
/// failed attempt: about 150 ms). 500 ms nominal covers that even with the
/// LSI at its fastest (47 kHz instead of 32: 340 ms); at its slowest
/// (17 kHz) a hang resets the master within about 0.95 s. When the master
/// resets, its I2C pins float (the chain's pull-ups keep the bus idle), the
/// joints hear no frame, and each joint's own bus watchdog
/// (`JointConfig::watchdog_ms`, default 500 ms) stops it and locks its
/// brake; after the reboot the master frees the bus (a joint may have been
/// mid-read), rediscovers the joints (all Locked) and the host reconnects.
const WATCHDOG_TIMEOUT_US: u32 = 500_000;
/// The bridge never sleeps longer than this, so the E-stop input is sampled
/// at least this often while the bus is idle. Worst case from the contact
/// opening to the end of the ESTOP general call on the wire: one whole
/// `poll` that has just started (a full-state cycle, 782 us at 400 kHz),
/// then the sample, then the 3-byte general call (93 us): under 1 ms. While
/// the bus is idle it is this period plus the general call. (A `poll` whose
/// transfers time out, 2 ms each, delays the sample accordingly.)
const ESTOP_SAMPLE_US: u64 = 100;

type UsbDriver<'d> = usb::Driver<'d, peripherals::USB_OTG_FS>;

static HOST_RX: Pipe<CriticalSectionRawMutex, HOST_RX_BYTES> = Pipe::new();
static HOST_TX: Pipe<CriticalSectionRawMutex, HOST_TX_BYTES> = Pipe::new();

bind_interrupts!(struct Irqs {
    OTG_FS => usb::InterruptHandler<peripherals::USB_OTG_FS>;
});

/// `now` for the core: embassy-time runs at 1 MHz, its ticks are µs.
fn now_us() -> u64 {
    Instant::now().as_micros()
}

/// Reported in the handshake: the crate version as 0x00MMmmpp.
const FIRMWARE_BUILD_ID: u32 = (parse_u8(env!("CARGO_PKG_VERSION_MAJOR")) as u32) << 16
    | (parse_u8(env!("CARGO_PKG_VERSION_MINOR")) as u32) << 8
    | parse_u8(env!("CARGO_PKG_VERSION_PATCH")) as u32;

const fn parse_u8(s: &str) -> u8 {
    let b = s.as_bytes();
    let mut i = 0;
    let mut v: u32 = 0;
    while i < b.len() {
        v = v * 10 + (b[i] - b'0') as u32;
        i += 1;
    }
    if v > 255 {
        255
    } else {
        v as u8
    }
}

#[embassy_executor::main]
async fn main(_spawner: Spawner) {
    // Before anything else: the flags are sticky until cleared.
    let reset_cause = board_logic::reset_cause::from_csr(board_common::take_reset_flags());
    let p = embassy_stm32::init(board_common::embassy_config());
    info!(
        "navi master: usb {=u16:#x}:{=u16:#x}, i2c {} Hz, reset cause {}",
        usb_id::USB_VID,
        usb_id::USB_PID,
        I2C_BUS_HZ,
        reset_cause
    );
    if reset_cause.is_unexpected() {
        warn!(
            "master restarted unexpectedly ({}): active joints stopped on their own bus watchdogs",
            reset_cause
        );
    }

    // A joint that was mid-read when this master reset still holds SDA.
    match bus_recovery::at_boot() {
        Ok(0) => {}
        Ok(clocks) => warn!("i2c: bus freed at boot after {} clocks", clocks),
        Err(e) => warn!("i2c: bus still stuck at boot: {}", e),
    }

    let mut i2c_config = i2c::Config::default();
    i2c_config.frequency = Hertz(I2C_BUS_HZ);
    // A joint stretching the clock longer than this is a bus error the core
    // reports; no transfer waits forever.
    i2c_config.timeout = Duration::from_millis(2);
    let i2c = RecoveringI2c::new(I2c::new_blocking(p.I2C1, p.PB6, p.PB7, i2c_config));
    // Normally closed contact to GND: closed reads low, open (pressed, or
    // a broken wire) reads high through the pull-up.
    let estop = Input::new(p.PB0, Pull::Up);

    // The stored configuration (joint addresses, cycle rate, retries,
    // watchdog, bus clock), or the defaults with the reason; a stored copy
    // that cannot be used is reported to the host after its Hello.
    let mut store_flash = board_common::store_flash::StoreFlash::new(
        embassy_stm32::flash::Flash::new_blocking(p.FLASH)
            .into_blocking_regions()
            .bank1_region1,
    );
    let (cfg, stored) = load_config(&mut store_flash);

    let mut ep_out_buffer = [0u8; 256];
    let mut usb_config = usb::Config::default();
    // Bus-powered board: VBUS sensing is not wired.
    usb_config.vbus_detection = false;
    let driver = usb::Driver::new_fs(
        p.USB_OTG_FS,
        Irqs,
        p.PA12,
        p.PA11,
        &mut ep_out_buffer,
        usb_config,
    );

    let mut config = embassy_usb::Config::new(usb_id::USB_VID, usb_id::USB_PID);
    config.manufacturer = Some(usb_id::USB_MANUFACTURER);
    config.product = Some(usb_id::USB_PRODUCT);
    config.serial_number = Some(usb_id::USB_SERIAL);
    config.max_power = 100;
    config.max_packet_size_0 = 64;

    let mut config_descriptor = [0; 256];
    let mut bos_descriptor = [0; 256];
    let mut control_buf = [0; 64];
    let mut state = State::new();
    let mut builder = Builder::new(
        driver,
        config,
        &mut config_descriptor,
        &mut bos_descriptor,
        &mut [],
        &mut control_buf,
    );
    let class = CdcAcmClass::new(&mut builder, &mut state, USB_PACKET_BYTES);
    let mut usb_dev = builder.build();
    let (sender, receiver) = class.split();

    // Halted by a debugger, the watchdog stops too (DBGMCU freeze).
    embassy_stm32::pac::DBGMCU
        .apb1fzr()
        .modify(|w| w.set_iwdg(true));
    let mut watchdog = IndependentWatchdog::new(p.IWDG, WATCHDOG_TIMEOUT_US);
    watchdog.unleash();

    join4(
        usb_dev.run(),
        host_rx(receiver),
        host_tx(sender),
        bridge(i2c, estop, watchdog, reset_cause, cfg, stored, store_flash),
    )
    .await;
}

/// CDC OUT packets into `HOST_RX`.
async fn host_rx<'d>(mut rx: Receiver<'d, UsbDriver<'d>>) -> ! {
    let mut buf = [0u8; USB_PACKET_BYTES as usize];
    loop {
        rx.wait_connection().await;
        info!("host connected");
        loop {
            match rx.read_packet(&mut buf).await {
                Ok(n) => HOST_RX.write_all(buf.get(..n).unwrap_or(&[])).await,
                Err(EndpointError::Disabled) => break,
                Err(EndpointError::BufferOverflow) => warn!("usb: oversized packet dropped"),
            }
        }
        info!("host disconnected");
    }
}

/// `HOST_TX` into CDC IN packets.
async fn host_tx<'d>(mut tx: Sender<'d, UsbDriver<'d>>) -> ! {
    let mut buf = [0u8; USB_PACKET_BYTES as usize];
    loop {
        tx.wait_connection().await;
        // Drop what a previous session left (a frame cut by a disconnect).
        HOST_TX.clear();
        loop {
            let n = HOST_TX.read(&mut buf).await;
            if tx.write_packet(buf.get(..n).unwrap_or(&[])).await.is_err() {
                break;
            }
            // A full packet with nothing behind it: end the transfer with a
            // zero-length packet, or the host's read (larger than one
            // packet) waits for more and the frame's tail sits unread.
            if n == usize::from(USB_PACKET_BYTES)
                && HOST_TX.is_empty()
                && tx.write_packet(&[]).await.is_err()
            {
                break;
            }
        }
    }
}

/// The core between the host pipes and the bus.
async fn bridge(
    mut i2c: RecoveringI2c<'_>,
    estop: Input<'_>,
    mut watchdog: IndependentWatchdog<'_, peripherals::IWDG>,
    reset_cause: ResetCause,
    cfg: MasterConfig,
    stored: LoadOutcome,
    mut store_flash: StoreFlash<'_>,
) -> ! {
    let mut master = match Master::new(cfg) {
        Ok(m) => m,
        // load_config validated it (a stored copy that fails validation
        // gives the defaults): only a build bug gets here.
        Err(e) => defmt::panic!("master config: {}", e),
    };
    master.set_config_source(config_source(stored));
    master_reset_cause(&mut master, reset_cause);
    let mut rx = [0u8; USB_PACKET_BYTES as usize];
    let mut frame = [0u8; MAX_LINK_FRAME];
    let mut next_us = now_us();
    let mut estop_was_pressed = false;
    let mut recoveries_logged = 0;
    loop {
        watchdog.pet();
        // Sleep until the core's next deadline or until the host sends,
        // but never longer than the E-stop sampling period.
        let wake_us = next_us.min(now_us().saturating_add(ESTOP_SAMPLE_US));
        let wake = select(
            Timer::at(Instant::from_micros(wake_us)),
            HOST_RX.read(&mut rx),
        )
        .await;
        let now = now_us();
        let pressed = board_logic::estop::pressed_from_level(estop.is_high());
        if pressed != estop_was_pressed {
            warn!(
                "e-stop input: {}",
                if pressed {
                    "pressed (open)"
                } else {
                    "released (closed)"
                }
            );
            estop_was_pressed = pressed;
        }
        // The raw level, every sample: the core debounces it, sends ESTOP
        // on a press without the host, reports EstopInput and refuses
        // motion while it stays pressed.
        master.set_estop_input(pressed, now);
        if let Either::Second(n) = wake {
            master.on_host_bytes(rx.get(..n).unwrap_or(&[]), now);
        }
        while let Ok(n) = HOST_RX.try_read(&mut rx) {
            master.on_host_bytes(rx.get(..n).unwrap_or(&[]), now);
        }
        next_us = master.poll(&mut i2c, now);
        // A SaveMasterConfig the core accepted (every joint locked, nothing
        // moving): the erase stalls the CPU for up to 0.5 s, so the
        // watchdog is stretched for it; the joints sit locked meanwhile.
        if let Some(cfg) = master.take_master_save() {
            let result =
                with_stretched_watchdog(|| navi_store::save_master(&mut store_flash, &cfg));
            if result.is_err() {
                warn!("master config save failed");
            }
            let result = result.map(|_| ()).map_err(|e| match e {
                navi_store::StoreError::Flash(_) => MasterSaveError::Flash,
                navi_store::StoreError::Refused(_) => MasterSaveError::Refused,
                _ => MasterSaveError::Other,
            });
            master.master_save_done(result, now_us());
            next_us = now_us();
        }
        if i2c.recoveries != recoveries_logged {
            recoveries_logged = i2c.recoveries;
            warn!("i2c: {} bus recoveries so far", recoveries_logged);
        }
        // Whole frames only, and only while they fit: what does not fit
        // stays in the core's bounded queues (its drop policy applies), so a
        // host that stops reading never stalls the bus cycle.
        while HOST_TX.free_capacity() >= MAX_LINK_FRAME {
            let Some(n) = master.poll_tx(&mut frame) else {
                break;
            };
            let _ = HOST_TX.try_write(frame.get(..n).unwrap_or(&[]));
        }
        // The USB loops share this task: let them run even when the core
        // wants to be called again at once.
        yield_now().await;
    }
}

/// This image's defaults: six joints, 1 kHz, the build's bus clock.
fn default_config() -> MasterConfig {
    let mut cfg = MasterConfig::default_arm(FIRMWARE_BUILD_ID);
    cfg.bus_hz = I2C_BUS_HZ;
    cfg
}

/// What the core tells the host about where its configuration came from.
fn config_source(stored: LoadOutcome) -> ConfigSource {
    match stored {
        LoadOutcome::Loaded => ConfigSource::Stored,
        LoadOutcome::Defaults(DefaultsReason::NoRecord) => ConfigSource::DefaultsBlank,
        LoadOutcome::Defaults(DefaultsReason::Corrupt { .. }) => ConfigSource::DefaultsCorrupt,
    }
}

/// The stored configuration, or the defaults and why.
fn load_config(flash: &mut StoreFlash<'_>) -> (MasterConfig, LoadOutcome) {
    match navi_store::load_master(flash, default_config()) {
        Ok(loaded) => loaded,
        Err(e) => {
            let _ = e;
            warn!("config store unreadable");
            (
                default_config(),
                LoadOutcome::Defaults(DefaultsReason::Corrupt {
                    reason: CorruptReason::NoValidCopy,
                }),
            )
        }
    }
}

/// The master's own reset cause to its core, which reports it to the first
/// host after the Hello (`MasterToHost::MasterReset`).
fn master_reset_cause(master: &mut Master, cause: ResetCause) {
    master.set_reset_cause(cause);
}
