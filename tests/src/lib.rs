//! Cross-crate test helpers for the Navi-Robot: the real host client
//! ([`navi::link::ArmClient`]) on the emulated arm with the real firmware
//! cores ([`navi_hil::arm::EmulatedArm`]), in one process and in emulated
//! time, so the scenario tests in `tests/tests/` are deterministic.
//!
//! [`EmuLink`] is a [`Transport`] whose clock is the arm's emulated clock:
//! `recv(timeout)` runs the arm (as fast as the CPU allows) until bytes for
//! the host arrive or `timeout` of *emulated* time has passed. Every timeout
//! and heartbeat period of the client therefore holds in the arm's time,
//! whatever the machine's load. On the way it records a per-joint
//! [`JointTrace`] (state transitions, last microstep) for timing assertions,
//! and it can inject seeded link faults (garbage, drops) and pull the cable.
//!
//! ```
//! use navi_tests::{connect, fast_config, EmuLink};
//! let link = EmuLink::new(fast_config(6, 1)).expect("arm");
//! let mut arm = connect(link).expect("handshake");
//! assert_eq!(arm.info().joint_count, 6);
//! assert_eq!(arm.status().expect("status").len(), 6);
//! ```

use std::collections::VecDeque;
use std::io;
use std::path::PathBuf;
use std::process::Child;
use std::time::Duration;

use navi::link::{ArmClient, ClientError, ClientOptions, Transport};
use navi_hil::arm::{ArmConfig, ArmError, Clock, EmulatedArm};
use navi_hil::pty::LinkFaults;
use navi_hil::rng::Rng64;
use navi_protocol::i2c::JointState;

/// Per-joint record of what the firmware core did, sampled every chunk.
#[derive(Debug, Clone, Default)]
pub struct JointTrace {
    /// (emulated ns, new state) at each observed state change.
    pub transitions: Vec<(u64, JointState)>,
    /// Driver microsteps at the last sample.
    pub driver_usteps: i64,
    /// Emulated time of the last sample in which the driver stepped.
    pub last_step_ns: Option<u64>,
    /// Emulated time of the first sample in which the driver stepped.
    pub first_step_ns: Option<u64>,
}

impl JointTrace {
    /// How many times the joint entered `state`.
    pub fn entered(&self, state: JointState) -> usize {
        self.transitions.iter().filter(|(_, s)| *s == state).count()
    }

    /// The latest observed state.
    pub fn state(&self) -> Option<JointState> {
        self.transitions.last().map(|(_, s)| *s)
    }
}

/// Link counters of an [`EmuLink`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct EmuLinkStats {
    /// Host bytes handed to the master (after faults).
    pub to_master_bytes: u64,
    /// Master bytes handed to the host (after faults).
    pub to_host_bytes: u64,
    /// Bytes dropped by injection (both directions).
    pub dropped: u64,
    /// Garbage bytes inserted (both directions).
    pub garbage: u64,
}

/// In-process link to an emulated arm; see the crate docs.
pub struct EmuLink {
    /// The arm (inspect joints, physics, bus log; add faults mid-run).
    pub arm: EmulatedArm,
    /// Link faults applied by this transport (the pty's are not in the path).
    pub faults: LinkFaults,
    /// Emulated time the arm runs per step of `recv` (trace resolution).
    pub chunk: Duration,
    rng: Rng64,
    rx: VecDeque<u8>,
    scratch: Vec<u8>,
    unplugged: bool,
    traces: Vec<JointTrace>,
    stats: EmuLinkStats,
}

impl EmuLink {
    /// Builds the arm from `config` (forced to the as-fast-as-possible clock)
    /// and runs it through discovery.
    pub fn new(config: ArmConfig) -> Result<Self, ArmError> {
        let faults = config.faults.link;
        let seed = config.seed;
        let mut arm = EmulatedArm::new(ArmConfig {
            clock: Clock::AsFastAsPossible,
            ..config
        })?;
        arm.run_for(Duration::from_millis(20))?;
        let n = arm.joint_count();
        let mut link = Self {
            arm,
            faults,
            chunk: Duration::from_micros(250),
            rng: Rng64::new(seed ^ 0x4C49_4E4B),
            rx: VecDeque::new(),
            scratch: Vec::new(),
            unplugged: false,
            traces: vec![JointTrace::default(); n],
            stats: EmuLinkStats::default(),
        };
        link.observe();
        Ok(link)
    }

    /// Per-joint traces so far.
    pub fn traces(&self) -> &[JointTrace] {
        &self.traces
    }

    /// Forgets the traces (e.g. before the move under test).
    pub fn clear_traces(&mut self) {
        for t in &mut self.traces {
            let keep = t.transitions.last().copied();
            *t = JointTrace {
                transitions: keep.into_iter().collect(),
                driver_usteps: t.driver_usteps,
                ..JointTrace::default()
            };
        }
    }

    /// Link counters.
    pub fn stats(&self) -> EmuLinkStats {
        self.stats
    }

    /// Pulls (true) or reconnects (false) the cable: while pulled, sends fail
    /// with `BrokenPipe`, the master's output is lost, nothing is received.
    pub fn set_unplugged(&mut self, unplugged: bool) {
        self.unplugged = unplugged;
    }

    /// Runs the arm for `duration` of emulated time, tracing, with nobody
    /// reading the link (bytes for the host queue up in this transport).
    pub fn run_for(&mut self, duration: Duration) -> Result<(), ArmError> {
        let end = self.arm.now_ns() + duration.as_nanos() as u64;
        while self.arm.now_ns() < end {
            let step = self.chunk.as_nanos() as u64;
            let left = end - self.arm.now_ns();
            self.arm.run_for(Duration::from_nanos(step.min(left)))?;
            self.observe();
            self.collect();
        }
        Ok(())
    }

    fn observe(&mut self) {
        let now = self.arm.now_ns();
        for (i, trace) in self.traces.iter_mut().enumerate() {
            let Some(node) = self.arm.joint(i) else {
                continue;
            };
            let state = node.core.0.joint_state();
            if trace.state() != Some(state) {
                trace.transitions.push((now, state));
            }
            let usteps = node.physics.snapshot().driver_usteps;
            if usteps != trace.driver_usteps {
                trace.last_step_ns = Some(now);
                trace.first_step_ns.get_or_insert(now);
                trace.driver_usteps = usteps;
            }
        }
    }

    /// Moves what the master sent into the receive queue, through the faults.
    fn collect(&mut self) {
        self.scratch.clear();
        self.arm.host_read(&mut self.scratch);
        if self.unplugged {
            return;
        }
        let f = self.faults.to_host;
        for &b in &self.scratch {
            if f.garbage_rate > 0.0 && self.rng.chance(f.garbage_rate) {
                self.rx.push_back(self.rng.next_u64() as u8);
                self.stats.garbage += 1;
            }
            if f.drop_rate > 0.0 && self.rng.chance(f.drop_rate) {
                self.stats.dropped += 1;
                continue;
            }
            self.rx.push_back(b);
            self.stats.to_host_bytes += 1;
        }
    }
}

impl Transport for EmuLink {
    fn send(&mut self, bytes: &[u8]) -> io::Result<()> {
        if self.unplugged {
            return Err(io::Error::new(io::ErrorKind::BrokenPipe, "cable pulled"));
        }
        let f = self.faults.from_host;
        let mut out = Vec::with_capacity(bytes.len() + 4);
        for &b in bytes {
            if f.garbage_rate > 0.0 && self.rng.chance(f.garbage_rate) {
                out.push(self.rng.next_u64() as u8);
                self.stats.garbage += 1;
            }
            if f.drop_rate > 0.0 && self.rng.chance(f.drop_rate) {
                self.stats.dropped += 1;
                continue;
            }
            out.push(b);
        }
        self.stats.to_master_bytes += out.len() as u64;
        self.arm.host_write(&out);
        Ok(())
    }

    fn recv(&mut self, buf: &mut [u8], timeout: Duration) -> io::Result<usize> {
        let end = self.arm.now_ns() + timeout.as_nanos() as u64;
        loop {
            if !self.rx.is_empty() {
                let n = buf.len().min(self.rx.len());
                for (slot, b) in buf.iter_mut().zip(self.rx.drain(..n)) {
                    *slot = b;
                }
                return Ok(n);
            }
            let now = self.arm.now_ns();
            if now >= end {
                return Ok(0);
            }
            let step = (self.chunk.as_nanos() as u64).min(end - now);
            self.arm
                .run_for(Duration::from_nanos(step))
                .map_err(|e| io::Error::other(e.to_string()))?;
            self.observe();
            self.collect();
        }
    }

    fn now(&self) -> Duration {
        Duration::from_nanos(self.arm.now_ns())
    }
}

/// An arm config for tests: `joints` joints, `seed`, as fast as possible.
pub fn fast_config(joints: usize, seed: u64) -> ArmConfig {
    ArmConfig {
        joints,
        seed,
        clock: Clock::AsFastAsPossible,
        ..ArmConfig::default()
    }
}

/// Handshakes with the default client options (in emulated time), except
/// telemetry at the master's full rate (every bus cycle): the scenarios
/// check the 1 kHz stream, where a plain CLI session asks for 100 Hz.
pub fn connect(link: EmuLink) -> Result<ArmClient<EmuLink>, ClientError> {
    ArmClient::connect(
        link,
        ClientOptions {
            telemetry_hz: None,
            ..ClientOptions::default()
        },
    )
}

/// Joint angle, rad -> signed encoder counts (the wire's i16).
pub fn counts_of(rad: f64) -> i32 {
    i32::from(navi::link::rad_to_counts(rad) as i16)
}

/// A child process killed (and reaped) when dropped, so a failing test
/// never leaves a `navi sim` behind.
pub struct ChildGuard(pub Child);

impl Drop for ChildGuard {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Whether `python3` with `pyserial` is available: `Ok(python)` to run,
/// `Err(why)` to skip. With `NAVI_REQUIRE_PYSERIAL=1` (CI) a missing
/// pyserial is a failure, not a skip: the caller panics on `Err`.
pub fn python_with_pyserial() -> Result<PathBuf, String> {
    let python = PathBuf::from("python3");
    let ok = std::process::Command::new(&python)
        .args(["-c", "import serial"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    if ok {
        Ok(python)
    } else {
        Err("python3 with pyserial not found (pip install pyserial)".into())
    }
}

/// `NAVI_REQUIRE_PYSERIAL=1`: the pyserial test must run.
pub fn pyserial_required() -> bool {
    std::env::var("NAVI_REQUIRE_PYSERIAL").is_ok_and(|v| v == "1")
}

/// `tests/python/NAME`.
pub fn python_script(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("python")
        .join(name)
}
