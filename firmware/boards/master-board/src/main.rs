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
//!   the bus cycle.
#![no_std]
#![no_main]

mod panic;
mod usb_id;

use defmt::{info, warn};
use defmt_rtt as _;
use embassy_executor::Spawner;
use embassy_futures::join::join4;
use embassy_futures::select::{select, Either};
use embassy_futures::yield_now;
use embassy_stm32::i2c::{self, I2c};
use embassy_stm32::time::Hertz;
use embassy_stm32::{bind_interrupts, peripherals, usb};
use embassy_sync::blocking_mutex::raw::CriticalSectionRawMutex;
use embassy_sync::pipe::Pipe;
use embassy_time::{Duration, Instant, Timer};
use embassy_usb::class::cdc_acm::{CdcAcmClass, Receiver, Sender, State};
use embassy_usb::driver::EndpointError;
use embassy_usb::Builder;
use navi_master::{Master, MasterConfig};
use navi_protocol::link::MAX_LINK_FRAME;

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
    let p = embassy_stm32::init(board_common::embassy_config());
    info!(
        "navi master: usb {=u16:#x}:{=u16:#x}, i2c {} Hz",
        usb_id::USB_VID,
        usb_id::USB_PID,
        I2C_BUS_HZ
    );

    let mut i2c_config = i2c::Config::default();
    i2c_config.frequency = Hertz(I2C_BUS_HZ);
    // A joint stretching the clock longer than this is a bus error the core
    // reports; no transfer waits forever.
    i2c_config.timeout = Duration::from_millis(2);
    let i2c = I2c::new_blocking(p.I2C1, p.PB6, p.PB7, i2c_config);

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

    join4(
        usb_dev.run(),
        host_rx(receiver),
        host_tx(sender),
        bridge(i2c),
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
async fn bridge(mut i2c: I2c<'_, embassy_stm32::mode::Blocking, i2c::Master>) -> ! {
    let mut cfg = MasterConfig::default_arm(FIRMWARE_BUILD_ID);
    cfg.bus_hz = I2C_BUS_HZ;
    let mut master = match Master::new(cfg) {
        Ok(m) => m,
        // The configuration is a constant of this image: a build bug.
        Err(e) => defmt::panic!("master config: {}", e),
    };
    let mut rx = [0u8; USB_PACKET_BYTES as usize];
    let mut frame = [0u8; MAX_LINK_FRAME];
    let mut next_us = now_us();
    loop {
        // Sleep until the core's next deadline or until the host sends.
        let wake = select(
            Timer::at(Instant::from_micros(next_us)),
            HOST_RX.read(&mut rx),
        )
        .await;
        let now = now_us();
        if let Either::Second(n) = wake {
            master.on_host_bytes(rx.get(..n).unwrap_or(&[]), now);
        }
        while let Ok(n) = HOST_RX.try_read(&mut rx) {
            master.on_host_bytes(rx.get(..n).unwrap_or(&[]), now);
        }
        next_us = master.poll(&mut i2c, now);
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
