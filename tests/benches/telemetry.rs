//! Telemetry figures of the emulated arm (6 joints, the master's default
//! 1 kHz full-state cycle, 400 kHz bus):
//!
//! - `telemetry/pty_realtime`: full-state samples a serial client receives
//!   over the pty per wall second with the real-time clock (what `navi sim`
//!   serves). Criterion reports it as throughput (elements/s = samples/s).
//! - `telemetry/pty_fast`: the same with the as-fast-as-possible clock, i.e.
//!   how many samples per wall second the pty path can carry at all.
//! - printed before the groups: samples per emulated second and the
//!   sample-to-host latency in emulated time (LATCH instant to the moment
//!   the sample's last byte is handed to the host), in process.
//!
//! The README's figures are the lines starting with `figure`: the master's
//! highest cycle rate (a model figure from `MasterConfig::max_cycle_hz`,
//! then run on the emulated arm at that rate), and the pty's samples per
//! wall second with both clocks (median and range of 5 runs of 2000
//! samples; wall-clock figures of this machine, lower when it is loaded).
//!
//! Run: `cargo bench -p navi-tests --bench telemetry` (figures only:
//! `cargo bench -p navi-tests --bench telemetry -- figures-only`)

use std::io::{Read, Write};
use std::time::{Duration, Instant};

use criterion::{criterion_group, Criterion, Throughput};
use navi_hil::arm::{ArmConfig, Clock, EmulatedArm, RealJoint, RealMaster, RunningArm};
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

fn hello() -> Vec<u8> {
    frame(
        1,
        &HostToMaster::Hello {
            protocol_version: PROTOCOL_VERSION,
            host_build: 0,
        },
    )
}

/// Heartbeat period, well under the master's 200 ms watchdog (which is
/// armed while a brake is not known to be locked, e.g. after power-up).
const HEARTBEAT: Duration = Duration::from_millis(50);

fn arm(clock: Clock) -> EmulatedArm {
    let mut arm = EmulatedArm::new(ArmConfig {
        seed: 60,
        clock,
        ..ArmConfig::default()
    })
    .expect("arm");
    arm.run_for(Duration::from_millis(20)).expect("discovery");
    arm
}

/// In-process: samples per emulated second and latency (emulated).
fn in_process_figures() {
    let mut arm = arm(Clock::AsFastAsPossible);
    arm.host_write(&hello());
    let mut acc = FrameAccumulator::<MAX_LINK_FRAME>::new();
    let mut bytes = Vec::new();
    let mut lat_us = Vec::new();
    let t0 = arm.now_ns();
    let span_ns = 2_000_000_000;
    let mut next_heartbeat = t0;
    let mut seq = 1;
    while arm.now_ns() - t0 < span_ns {
        if arm.now_ns() >= next_heartbeat {
            seq += 1;
            arm.host_write(&frame(seq, &HostToMaster::Heartbeat));
            next_heartbeat += HEARTBEAT.as_nanos() as u64;
        }
        arm.run_for(Duration::from_micros(10)).expect("runs");
        bytes.clear();
        arm.host_read(&mut bytes);
        let now_us = arm.now_ns() / 1000;
        for &b in &bytes {
            if let FeedEvent::Frame(f) = acc.push(b) {
                if let Ok((_, MasterToHost::Telemetry(s))) = decode_frame::<MasterToHost>(f) {
                    lat_us.push(now_us.saturating_sub(s.master_time_us));
                }
            }
        }
    }
    lat_us.sort_unstable();
    let n = lat_us.len().max(1);
    let mean = lat_us.iter().sum::<u64>() as f64 / n as f64;
    let p99 = lat_us.get(n * 99 / 100).copied().unwrap_or(0);
    let max = lat_us.last().copied().unwrap_or(0);
    println!(
        "figure telemetry_in_process: {:.0} samples per emulated second; sample-to-host latency (emulated) mean {mean:.0} us, p99 {p99} us, max {max} us",
        lat_us.len() as f64 / (span_ns as f64 / 1e9),
    );
}

struct Client {
    _running: RunningArm<RealJoint, RealMaster>,
    port: Box<dyn serialport::SerialPort>,
    acc: Box<FrameAccumulator<MAX_LINK_FRAME>>,
    chunk: Vec<u8>,
    seq: u16,
    last_heartbeat: Instant,
}

impl Client {
    fn new(clock: Clock) -> Self {
        let running = arm(clock).spawn().expect("served");
        let mut port = serialport::new(running.pty.path.to_string_lossy(), 921_600)
            .timeout(Duration::from_millis(20))
            .open()
            .expect("pty opens");
        // ESTOP (obeyed without a session) locks every brake, so the idle
        // session that follows needs no heartbeat even when the fast clock
        // runs far ahead of our wall-time heartbeats.
        port.write_all(&frame(1, &HostToMaster::Estop))
            .expect("estop");
        std::thread::sleep(Duration::from_millis(1500));
        port.write_all(&hello()).expect("hello");
        Self {
            _running: running,
            port,
            acc: Box::new(FrameAccumulator::new()),
            chunk: vec![0; 4096],
            seq: 1,
            last_heartbeat: Instant::now(),
        }
    }

    /// Reads until `n` telemetry samples arrived.
    fn samples(&mut self, n: u64) -> u64 {
        let mut got = 0;
        while got < n {
            if self.last_heartbeat.elapsed() >= HEARTBEAT {
                self.seq = self.seq.wrapping_add(1);
                let hb = frame(self.seq, &HostToMaster::Heartbeat);
                self.port.write_all(&hb).expect("heartbeat");
                self.last_heartbeat = Instant::now();
            }
            let k = match self.port.read(&mut self.chunk) {
                Ok(k) => k,
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => 0,
                Err(e) => panic!("pty read: {e}"),
            };
            for &b in &self.chunk[..k] {
                if let FeedEvent::Frame(f) = self.acc.push(b) {
                    if let Ok((_, MasterToHost::Telemetry(_))) = decode_frame::<MasterToHost>(f) {
                        got += 1;
                    }
                }
            }
        }
        got
    }
}

/// The master's highest cycle rate: the model's figure, then the emulated
/// master configured to it for 2 s of emulated time with a host.
fn cycle_rate_figure() {
    use navi_hil::arm::{LinkHost, EMULATOR_BUILD_ID};
    use navi_master::config::MasterConfig;
    let cfg = MasterConfig::default_arm(EMULATOR_BUILD_ID);
    let max_hz = cfg.max_cycle_hz();
    println!(
        "figure master_max_cycle_rate: {max_hz} Hz for 6 joints at 400 kHz (model figure: MasterConfig::max_cycle_hz, one full-state cycle plus one command slot)"
    );
    for cycle_hz in [cfg.cycle_hz, max_hz] {
        let mut cfg = cfg.clone();
        cfg.cycle_hz = cycle_hz;
        let mut arm = EmulatedArm::with_master_config(
            ArmConfig {
                seed: 61,
                clock: Clock::AsFastAsPossible,
                ..ArmConfig::default()
            },
            cfg,
        )
        .expect("the model's maximum is accepted");
        let mut host = LinkHost::new();
        host.handshake(&mut arm).expect("runs").expect("HelloReply");
        host.run_ms(&mut arm, 200).expect("runs");
        let before = *arm.master().master.stats();
        let samples = host.telemetry;
        let span_ms = 2000;
        host.run_ms(&mut arm, span_ms).expect("runs");
        let after = *arm.master().master.stats();
        let per_s = |n: u64| n as f64 * 1000.0 / span_ms as f64;
        println!(
            "figure master_cycle_rate_emulated_{cycle_hz}_hz: {:.0} cycles and {:.0} samples per emulated second, {} missed, {} of {} late (LATCH up to {} us after its slot; 6 joints, 400 kHz, heartbeats every 50 ms)",
            per_s(u64::from(after.cycles - before.cycles)),
            per_s(host.telemetry - samples),
            after.missed_cycles - before.missed_cycles,
            after.late_cycles - before.late_cycles,
            after.cycles - before.cycles,
            after.max_latch_delay_us,
        );
    }
}

/// The machine the wall-clock figures were taken on.
fn print_machine() {
    let cpus = std::thread::available_parallelism().map_or(0, |n| n.get());
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    let load = load
        .split_whitespace()
        .take(3)
        .collect::<Vec<_>>()
        .join(" ");
    println!("machine: {cpus} CPUs, load average {load} (wall-clock figures read lower on a loaded machine)");
}

/// Samples per wall second over the pty: median and range of 5 runs.
fn pty_figure(name: &str, clock: Clock, what: &str) {
    const N: u64 = 2000;
    let mut client = Client::new(clock);
    client.samples(200);
    let mut rates: Vec<f64> = (0..5)
        .map(|_| {
            let t0 = Instant::now();
            client.samples(N);
            N as f64 / t0.elapsed().as_secs_f64()
        })
        .collect();
    rates.sort_by(f64::total_cmp);
    println!(
        "figure {name}: {:.0} samples/s wall (median of 5 runs of {N} samples, range {:.0}-{:.0}; {what})",
        rates[2], rates[0], rates[4]
    );
}

fn pty(c: &mut Criterion) {
    let mut g = c.benchmark_group("telemetry");
    g.sample_size(10)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(3));
    const N: u64 = 200;
    g.throughput(Throughput::Elements(N));
    let mut rt = Client::new(Clock::RealTime);
    g.bench_function("pty_realtime", |b| b.iter(|| rt.samples(N)));
    drop(rt);
    let mut fast = Client::new(Clock::AsFastAsPossible);
    g.bench_function("pty_fast", |b| b.iter(|| fast.samples(N)));
    g.finish();
}

criterion_group!(benches, pty);

fn main() {
    print_machine();
    in_process_figures();
    cycle_rate_figure();
    pty_figure(
        "telemetry_pty_realtime",
        Clock::RealTime,
        "what `navi sim` serves: the 1 kHz cycle",
    );
    pty_figure(
        "telemetry_pty_fast",
        Clock::AsFastAsPossible,
        "`navi sim --fast`: what the pty path carries at all",
    );
    print_machine();
    if std::env::args().any(|a| a == "figures-only") {
        return;
    }
    benches();
    Criterion::default().configure_from_args().final_summary();
}
