//! Pseudo-terminal bridge: the master core's USB CDC link on a pty, so any
//! serial client (the `navi` host, pyserial, screen) opens the slave path as
//! it would open the real master's `/dev/ttyACM*`.
//!
//! The bridge keeps only the pty's master side open. Linux then reports a
//! read of the master side as `EIO` while no client has the slave open, which
//! the bridge uses as "USB cable unplugged": bytes for the host are dropped
//! (a CDC device with no host listening), nothing is buffered for a later
//! client. Bytes written just before a client closes may still reach the
//! next client; the link framing (COBS, CRC) resynchronises on them.

use std::collections::VecDeque;
use std::fmt;
use std::os::fd::{AsFd, OwnedFd};
use std::path::{Path, PathBuf};

use nix::errno::Errno;
use nix::fcntl::{fcntl, FcntlArg, OFlag};
use nix::sys::termios::{cfmakeraw, tcgetattr, tcsetattr, SetArg};

use crate::rng::Rng64;

/// The device side of the link: bytes from the host in, bytes to the host out
/// (implemented by the arm over the master core).
pub trait LinkEndpoint {
    /// Bytes the host sent, at emulated time `now_ns`.
    fn on_host_bytes(&mut self, bytes: &[u8], now_ns: u64);
    /// Moves bytes for the host into `out`; returns how many (0 = none now).
    fn poll_host_bytes(&mut self, out: &mut [u8]) -> usize;
}

/// Faults on one direction of the link (rates per byte, in [0, 1]).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct DirectionFaults {
    /// Probability that a random garbage byte is inserted before a byte.
    pub garbage_rate: f64,
    /// Probability that a byte is dropped.
    pub drop_rate: f64,
}

/// Seeded link faults.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LinkFaults {
    /// Host -> device direction.
    pub from_host: DirectionFaults,
    /// Device -> host direction.
    pub to_host: DirectionFaults,
    /// At this emulated time the link disappears: the pty is closed and the
    /// client's next read/write fails (cable pulled, device gone).
    pub disappear_at_ns: Option<u64>,
}

/// Counters of one bridge.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LinkStats {
    /// Bytes received from the host (before faults).
    pub from_host_bytes: u64,
    /// Bytes written to the host (after faults).
    pub to_host_bytes: u64,
    /// Bytes dropped by fault injection (both directions).
    pub injected_drops: u64,
    /// Garbage bytes inserted by fault injection (both directions).
    pub injected_garbage: u64,
    /// Bytes for the host discarded because no client was connected or the
    /// client did not read fast enough.
    pub discarded_to_host: u64,
}

/// What one [`PtyBridge::pump`] saw.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LinkStatus {
    /// A client has the slave open.
    Connected,
    /// No client has the slave open.
    NoClient,
    /// The link was closed (fault or [`PtyBridge::close`]).
    Closed,
}

/// Why the bridge failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum PtyError {
    /// `openpty` failed (no /dev/ptmx? out of ptys?).
    Open(Errno),
    /// Setting raw mode or non-blocking I/O failed.
    Configure(Errno),
    /// Reading or writing the master side failed unexpectedly.
    Io(Errno),
}

impl fmt::Display for PtyError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Open(e) => write!(
                f,
                "cannot open a pseudo-terminal: {e} (is /dev/ptmx available?)"
            ),
            Self::Configure(e) => write!(f, "cannot configure the pseudo-terminal: {e}"),
            Self::Io(e) => write!(f, "pseudo-terminal I/O failed: {e}"),
        }
    }
}

impl std::error::Error for PtyError {}

/// Largest backlog of bytes for the host kept while the client is slow.
const MAX_PENDING_TO_HOST: usize = 64 * 1024;
/// Read/drain chunk size.
const CHUNK: usize = 4096;

/// The pty and its fault injector.
pub struct PtyBridge {
    master: Option<OwnedFd>,
    path: PathBuf,
    faults: LinkFaults,
    rng: Rng64,
    status: LinkStatus,
    pending: VecDeque<u8>,
    stats: LinkStats,
    scratch: Vec<u8>,
}

impl PtyBridge {
    /// Opens a pty pair, puts it in raw mode, keeps the master side
    /// (non-blocking) and closes our handle on the slave side.
    pub fn open() -> Result<Self, PtyError> {
        let pair = nix::pty::openpty(None, None).map_err(PtyError::Open)?;
        let path = nix::unistd::ttyname(pair.slave.as_fd()).map_err(PtyError::Open)?;
        // The line discipline lives on the slave side: make it byte-transparent
        // (no echo, no CR/LF mapping, no signals) before any client opens it.
        let mut t = tcgetattr(pair.slave.as_fd()).map_err(PtyError::Configure)?;
        cfmakeraw(&mut t);
        tcsetattr(pair.slave.as_fd(), SetArg::TCSANOW, &t).map_err(PtyError::Configure)?;
        let flags = fcntl(pair.master.as_fd(), FcntlArg::F_GETFL).map_err(PtyError::Configure)?;
        let flags = OFlag::from_bits_truncate(flags) | OFlag::O_NONBLOCK;
        fcntl(pair.master.as_fd(), FcntlArg::F_SETFL(flags)).map_err(PtyError::Configure)?;
        drop(pair.slave);
        Ok(Self {
            master: Some(pair.master),
            path,
            faults: LinkFaults::default(),
            rng: Rng64::new(0),
            status: LinkStatus::NoClient,
            pending: VecDeque::new(),
            stats: LinkStats::default(),
            scratch: vec![0; CHUNK],
        })
    }

    /// Installs seeded link faults.
    pub fn set_faults(&mut self, faults: LinkFaults, seed: u64) {
        self.faults = faults;
        self.rng = Rng64::new(seed);
    }

    /// The slave path clients open (e.g. `/dev/pts/3`).
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Counters.
    pub fn stats(&self) -> LinkStats {
        self.stats
    }

    /// Status seen by the last pump.
    pub fn status(&self) -> LinkStatus {
        self.status
    }

    /// The link disappears: closes the pty (clients get EIO / hang-up).
    pub fn close(&mut self) {
        self.master = None;
        self.pending.clear();
        self.status = LinkStatus::Closed;
    }

    /// Applies one direction's faults to `bytes`, appending to `out`.
    fn apply_faults(
        rng: &mut Rng64,
        f: DirectionFaults,
        stats: &mut LinkStats,
        bytes: &[u8],
        out: &mut Vec<u8>,
    ) {
        for &b in bytes {
            if rng.chance(f.garbage_rate) {
                out.push(rng.next_u64() as u8);
                stats.injected_garbage += 1;
            }
            if rng.chance(f.drop_rate) {
                stats.injected_drops += 1;
                continue;
            }
            out.push(b);
        }
    }

    /// Moves bytes both ways once (never blocks): host bytes to `endpoint`,
    /// `endpoint`'s bytes to the host. `now_ns` is emulated time.
    pub fn pump<E: LinkEndpoint + ?Sized>(
        &mut self,
        endpoint: &mut E,
        now_ns: u64,
    ) -> Result<LinkStatus, PtyError> {
        if self
            .faults
            .disappear_at_ns
            .is_some_and(|t| now_ns >= t && self.master.is_some())
        {
            self.close();
        }
        let Some(master) = self.master.as_ref() else {
            // Keep draining the endpoint so its queue does not grow.
            let mut buf = [0u8; 256];
            while endpoint.poll_host_bytes(&mut buf) > 0 {}
            return Ok(LinkStatus::Closed);
        };

        // Host -> device.
        let mut filtered = Vec::new();
        let mut status = LinkStatus::Connected;
        loop {
            match nix::unistd::read(master.as_fd(), &mut self.scratch) {
                Ok(0) => break,
                Ok(n) => {
                    let got = self.scratch.get(..n).unwrap_or(&[]);
                    self.stats.from_host_bytes += n as u64;
                    filtered.clear();
                    Self::apply_faults(
                        &mut self.rng,
                        self.faults.from_host,
                        &mut self.stats,
                        got,
                        &mut filtered,
                    );
                    endpoint.on_host_bytes(&filtered, now_ns);
                }
                Err(Errno::EAGAIN) => break,
                Err(Errno::EINTR) => continue,
                // No client has the slave open.
                Err(Errno::EIO) => {
                    status = LinkStatus::NoClient;
                    break;
                }
                Err(e) => return Err(PtyError::Io(e)),
            }
        }

        // Device -> host.
        let mut raw = [0u8; 512];
        loop {
            let n = endpoint.poll_host_bytes(&mut raw);
            if n == 0 {
                break;
            }
            let mut out = Vec::with_capacity(n);
            Self::apply_faults(
                &mut self.rng,
                self.faults.to_host,
                &mut self.stats,
                raw.get(..n).unwrap_or(&[]),
                &mut out,
            );
            if status == LinkStatus::NoClient {
                self.stats.discarded_to_host += out.len() as u64;
            } else {
                self.pending.extend(out);
            }
        }
        if status == LinkStatus::NoClient {
            self.stats.discarded_to_host += self.pending.len() as u64;
            self.pending.clear();
        }
        while !self.pending.is_empty() {
            let (a, _) = self.pending.as_slices();
            match nix::unistd::write(master.as_fd(), a) {
                Ok(n) => {
                    self.stats.to_host_bytes += n as u64;
                    self.pending.drain(..n.min(self.pending.len()));
                }
                Err(Errno::EAGAIN) => break,
                Err(Errno::EINTR) => continue,
                Err(Errno::EIO) => {
                    status = LinkStatus::NoClient;
                    break;
                }
                Err(e) => return Err(PtyError::Io(e)),
            }
        }
        if self.pending.len() > MAX_PENDING_TO_HOST {
            // A host that does not read loses the oldest bytes.
            let excess = self.pending.len() - MAX_PENDING_TO_HOST;
            self.pending.drain(..excess);
            self.stats.discarded_to_host += excess as u64;
        }
        self.status = status;
        Ok(status)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::{Read, Write};
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::{Arc, Mutex};
    use std::time::{Duration, Instant};

    /// Echoes every byte back with 1 added; records what it received.
    #[derive(Default)]
    struct Echo {
        queue: VecDeque<u8>,
        received: Arc<Mutex<Vec<u8>>>,
    }

    impl LinkEndpoint for Echo {
        fn on_host_bytes(&mut self, bytes: &[u8], _now_ns: u64) {
            self.received.lock().unwrap().extend_from_slice(bytes);
            self.queue.extend(bytes.iter().map(|b| b.wrapping_add(1)));
        }
        fn poll_host_bytes(&mut self, out: &mut [u8]) -> usize {
            let n = out.len().min(self.queue.len());
            for (slot, b) in out.iter_mut().zip(self.queue.drain(..n)) {
                *slot = b;
            }
            n
        }
    }

    struct Running {
        stop: Arc<AtomicBool>,
        thread: Option<std::thread::JoinHandle<LinkStats>>,
    }

    impl Running {
        fn finish(mut self) -> LinkStats {
            self.stop.store(true, Ordering::Relaxed);
            self.thread.take().unwrap().join().unwrap()
        }
    }

    /// Pumps `bridge` with an [`Echo`] on a thread; emulated time = wall time.
    fn spawn(mut bridge: PtyBridge, echo: Echo) -> Running {
        let stop = Arc::new(AtomicBool::new(false));
        let s = stop.clone();
        let thread = std::thread::spawn(move || {
            let mut echo = echo;
            let t0 = Instant::now();
            while !s.load(Ordering::Relaxed) {
                let now = t0.elapsed().as_nanos() as u64;
                bridge.pump(&mut echo, now).unwrap();
                std::thread::sleep(Duration::from_micros(200));
            }
            bridge.stats()
        });
        Running {
            stop,
            thread: Some(thread),
        }
    }

    fn open_client(path: &Path) -> Box<dyn serialport::SerialPort> {
        serialport::new(path.to_string_lossy(), 115_200)
            .timeout(Duration::from_millis(2000))
            .open()
            .expect("open pty slave with serialport")
    }

    fn read_n(port: &mut dyn serialport::SerialPort, n: usize) -> Vec<u8> {
        let mut got = vec![0u8; n];
        port.read_exact(&mut got).expect("read echo");
        got
    }

    #[test]
    fn serialport_client_round_trips_every_byte_value() {
        let bridge = PtyBridge::open().unwrap();
        let path = bridge.path().to_path_buf();
        assert!(path.exists());
        let run = spawn(bridge, Echo::default());
        let mut port = open_client(&path);
        // All 256 values, twice: raw mode must pass 0x00, 0x03 (^C), 0x0A,
        // 0x0D, 0x11/0x13 (XON/XOFF) and 0x7F untouched.
        let sent: Vec<u8> = (0..=255u8).chain(0..=255u8).collect();
        port.write_all(&sent).unwrap();
        let got = read_n(port.as_mut(), sent.len());
        let expect: Vec<u8> = sent.iter().map(|b| b.wrapping_add(1)).collect();
        assert_eq!(got, expect);
        drop(port);
        let stats = run.finish();
        assert_eq!(stats.from_host_bytes, 512);
        assert_eq!(stats.to_host_bytes, 512);
    }

    #[test]
    fn bytes_without_a_client_are_discarded_not_delivered_later() {
        let mut bridge = PtyBridge::open().unwrap();
        let mut echo = Echo::default();
        echo.queue.extend([1, 2, 3]);
        assert_eq!(bridge.pump(&mut echo, 0).unwrap(), LinkStatus::NoClient);
        assert_eq!(bridge.stats().discarded_to_host, 3);
        let path = bridge.path().to_path_buf();
        let run = spawn(bridge, echo);
        let mut port = open_client(&path);
        port.write_all(&[10]).unwrap();
        assert_eq!(read_n(port.as_mut(), 1), vec![11], "no stale 1,2,3 first");
        drop(port);
        run.finish();
    }

    #[test]
    fn dropped_and_garbage_bytes_follow_the_seeded_rates() {
        let run_faults = |seed| {
            let mut stats = LinkStats::default();
            let mut rng = Rng64::new(seed);
            let mut out = Vec::new();
            let f = DirectionFaults {
                garbage_rate: 0.05,
                drop_rate: 0.1,
            };
            PtyBridge::apply_faults(&mut rng, f, &mut stats, &[0xAA; 10_000], &mut out);
            (out, stats)
        };
        let (out, stats) = run_faults(3);
        assert_eq!(run_faults(3).0, out, "seeded");
        assert!((800..1200).contains(&stats.injected_drops), "{stats:?}");
        assert!((400..600).contains(&stats.injected_garbage), "{stats:?}");
        assert_eq!(
            out.len() as u64,
            10_000 - stats.injected_drops + stats.injected_garbage
        );
    }

    #[test]
    fn faults_apply_on_the_wire_from_host() {
        let mut bridge = PtyBridge::open().unwrap();
        bridge.set_faults(
            LinkFaults {
                from_host: DirectionFaults {
                    garbage_rate: 0.0,
                    drop_rate: 1.0,
                },
                ..LinkFaults::default()
            },
            1,
        );
        let echo = Echo::default();
        let received = echo.received.clone();
        let path = bridge.path().to_path_buf();
        let run = spawn(bridge, echo);
        let mut port = open_client(&path);
        port.write_all(&[1, 2, 3, 4]).unwrap();
        port.flush().unwrap();
        std::thread::sleep(Duration::from_millis(50));
        let stats = run.finish();
        assert_eq!(stats.from_host_bytes, 4);
        assert_eq!(stats.injected_drops, 4);
        assert!(received.lock().unwrap().is_empty());
    }

    #[test]
    fn link_that_disappears_fails_the_client() {
        let mut bridge = PtyBridge::open().unwrap();
        bridge.set_faults(
            LinkFaults {
                disappear_at_ns: Some(300_000_000),
                ..LinkFaults::default()
            },
            1,
        );
        let path = bridge.path().to_path_buf();
        let run = spawn(bridge, Echo::default());
        let mut port = open_client(&path);
        port.write_all(&[5]).unwrap();
        assert_eq!(read_n(port.as_mut(), 1), vec![6]);
        std::thread::sleep(Duration::from_millis(400));
        // After the close, reads fail (EIO) or hit end of file, never hang.
        let mut buf = [0u8; 1];
        let r = port.read(&mut buf);
        assert!(matches!(r, Err(_) | Ok(0)), "{r:?}");
        drop(port);
        run.finish();
        // Not checked: that `path` is gone. The kernel reuses /dev/pts
        // numbers at once, and the tests beside this one open ptys in
        // parallel, so the name may already be another test's terminal.
    }
}
