//! Telemetry figures of the emulated arm (6 joints, default 1 kHz cycle):
//! 1. in-process, as fast as possible: full-state samples per emulated
//!    second and the sample-to-host latency in emulated time (from the
//!    sample's master timestamp to the moment its bytes leave the master's
//!    USB queue);
//! 2. over the pty in real time, read by a `serialport` client: samples
//!    received per wall second.
//!
//! Run: `cargo run -p navi-hil --example telemetry --release`

use std::io::{Read, Write};
use std::time::{Duration, Instant};

use navi_hil::arm::{ArmConfig, Clock, EmulatedArm};
use navi_protocol::link::{
    decode_frame, encode_frame, FeedEvent, FrameAccumulator, Header, HostToMaster, MasterToHost,
    MAX_LINK_FRAME,
};
use navi_protocol::PROTOCOL_VERSION;

fn frame(seq: u16, msg: &HostToMaster) -> Vec<u8> {
    let mut buf = [0u8; MAX_LINK_FRAME];
    let n = encode_frame(&Header::new(seq), msg, &mut buf).expect("encodes");
    buf[..n].to_vec()
}

fn hello() -> HostToMaster {
    HostToMaster::Hello {
        protocol_version: PROTOCOL_VERSION,
        host_build: 0,
    }
}

fn in_process() -> Result<(), Box<dyn std::error::Error>> {
    let mut arm = EmulatedArm::new(ArmConfig {
        clock: Clock::AsFastAsPossible,
        ..ArmConfig::default()
    })?;
    arm.run_for(Duration::from_millis(20))?;
    arm.host_write(&frame(1, &hello()));
    let mut acc = FrameAccumulator::<MAX_LINK_FRAME>::new();
    let (mut samples, mut lat_sum_us, mut lat_max_us) = (0u64, 0u64, 0u64);
    let t_start = arm.now_ns();
    let emulated = Duration::from_secs(2);
    let wall = Instant::now();
    let mut bytes = Vec::new();
    let mut seq = 1;
    while arm.now_ns() - t_start < emulated.as_nanos() as u64 {
        if (arm.now_ns() / 1_000_000) % 50 == 0 && arm.now_ns() % 1_000_000 < 10_000 {
            seq += 1;
            arm.host_write(&frame(seq, &HostToMaster::Heartbeat));
        }
        arm.run_for(Duration::from_micros(10))?;
        bytes.clear();
        arm.host_read(&mut bytes);
        let now_us = arm.now_ns() / 1000;
        for &b in &bytes {
            if let FeedEvent::Frame(f) = acc.push(b) {
                if let Ok((_, MasterToHost::Telemetry(s))) = decode_frame::<MasterToHost>(f) {
                    samples += 1;
                    let lat = now_us.saturating_sub(s.master_time_us);
                    lat_sum_us += lat;
                    lat_max_us = lat_max_us.max(lat);
                }
            }
        }
    }
    let wall_s = wall.elapsed().as_secs_f64();
    println!(
        "in-process: {:.0} samples per emulated second, latency mean {:.0} us max {} us (emulated), {:.1}x real time",
        samples as f64 / emulated.as_secs_f64(),
        lat_sum_us as f64 / samples.max(1) as f64,
        lat_max_us,
        emulated.as_secs_f64() / wall_s
    );
    Ok(())
}

fn over_pty() -> Result<(), Box<dyn std::error::Error>> {
    let running = EmulatedArm::new(ArmConfig::default())?.spawn()?;
    println!("port {}", running.pty.path.display());
    let mut port = serialport::new(running.pty.path.to_string_lossy(), 115_200)
        .timeout(Duration::from_millis(20))
        .open()?;
    std::thread::sleep(Duration::from_millis(50));
    port.write_all(&frame(1, &hello()))?;
    let mut acc = FrameAccumulator::<MAX_LINK_FRAME>::new();
    let mut samples = 0u64;
    let mut chunk = [0u8; 4096];
    let t0 = Instant::now();
    let mut last_hb = Instant::now();
    let mut seq = 1;
    let window = Duration::from_secs(3);
    while t0.elapsed() < window {
        if last_hb.elapsed() > Duration::from_millis(50) {
            seq += 1;
            port.write_all(&frame(seq, &HostToMaster::Heartbeat))?;
            last_hb = Instant::now();
        }
        let n = match port.read(&mut chunk) {
            Ok(n) => n,
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => 0,
            Err(e) => return Err(e.into()),
        };
        for &b in &chunk[..n] {
            if let FeedEvent::Frame(f) = acc.push(b) {
                if let Ok((_, MasterToHost::Telemetry(_))) = decode_frame::<MasterToHost>(f) {
                    samples += 1;
                }
            }
        }
    }
    println!(
        "over the pty (real time): {:.0} samples per wall second",
        samples as f64 / window.as_secs_f64()
    );
    drop(port);
    if let Some((arm, r)) = running.stop() {
        r?;
        if let Some(p) = arm.pty() {
            println!("link stats: {:?}", p.stats());
        }
    }
    Ok(())
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    in_process()?;
    over_pty()
}
