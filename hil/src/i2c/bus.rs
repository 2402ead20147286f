//! The bus itself: addressing, ACK/NAK, repeated start, stop, wire time, log.

use std::collections::VecDeque;
use std::fmt;

use embedded_hal::i2c::{self, ErrorKind, NoAcknowledgeSource, Operation};

use super::faults::{BusFaults, FaultInjector};
use super::timing::{Segment, TxShape, Um10204Timing, WireTiming};
use super::GENERAL_CALL_ADDR;

/// A bus target driven byte by byte, mirroring an I2C peripheral's target-mode
/// interrupts (and the joint core's handler).
pub trait I2cTarget {
    /// The 7-bit address the target's hardware filter matches now.
    fn address(&self) -> u8;
    /// Whether the peripheral has general-call reception enabled.
    fn accepts_general_call(&self) -> bool {
        true
    }
    /// ADDR event: a (repeated) START addressed this target.
    fn address_matched(&mut self, general_call: bool, read: bool);
    /// A byte was written to the target; return `false` to NAK it.
    fn byte_written(&mut self, byte: u8) -> bool;
    /// The master clocks a byte out of the target.
    fn byte_requested(&mut self) -> u8;
    /// STOP after a transaction that addressed this target (`now_ns`:
    /// emulated time at the STOP condition).
    fn stop(&mut self, now_ns: u64);
    /// How long the target holds SCL low after the last event (clock
    /// stretching), in ns. Queried after every address and data byte.
    fn clock_stretch_ns(&mut self) -> u64 {
        0
    }
}

impl<T: I2cTarget + ?Sized> I2cTarget for Box<T> {
    fn address(&self) -> u8 {
        (**self).address()
    }
    fn accepts_general_call(&self) -> bool {
        (**self).accepts_general_call()
    }
    fn address_matched(&mut self, general_call: bool, read: bool) {
        (**self).address_matched(general_call, read)
    }
    fn byte_written(&mut self, byte: u8) -> bool {
        (**self).byte_written(byte)
    }
    fn byte_requested(&mut self) -> u8 {
        (**self).byte_requested()
    }
    fn stop(&mut self, now_ns: u64) {
        (**self).stop(now_ns)
    }
    fn clock_stretch_ns(&mut self) -> u64 {
        (**self).clock_stretch_ns()
    }
}

/// Why a transaction failed, as the master sees it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum BusError {
    /// Nobody acknowledged the address byte (no such target, silent target,
    /// a read from the general-call address, or an injected NAK).
    AddressNak {
        /// 7-bit address that was sent.
        address: u8,
    },
    /// A written data byte was not acknowledged.
    DataNak {
        /// 7-bit address of the transaction.
        address: u8,
        /// Index of the NAKed byte within the transaction's written bytes.
        byte_index: usize,
    },
}

impl fmt::Display for BusError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::AddressNak { address } => {
                write!(
                    f,
                    "address 0x{address:02x} not acknowledged (no target answered)"
                )
            }
            Self::DataNak {
                address,
                byte_index,
            } => write!(
                f,
                "target 0x{address:02x} NAKed written byte {byte_index} (frame refused)"
            ),
        }
    }
}

impl std::error::Error for BusError {}

impl i2c::Error for BusError {
    fn kind(&self) -> ErrorKind {
        match self {
            Self::AddressNak { .. } => ErrorKind::NoAcknowledge(NoAcknowledgeSource::Address),
            Self::DataNak { .. } => ErrorKind::NoAcknowledge(NoAcknowledgeSource::Data),
        }
    }
}

/// One segment as it went over the wire.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LoggedSegment {
    /// Read (true) or write segment.
    pub read: bool,
    /// Whether the address byte was acknowledged.
    pub address_acked: bool,
    /// Data bytes as on the wire (after injected bit errors); for a write
    /// that was NAKed, up to and including the NAKed byte.
    pub bytes: Vec<u8>,
}

/// One logged transaction.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LogEntry {
    /// 7-bit address.
    pub address: u8,
    /// Segments in wire order.
    pub segments: Vec<LoggedSegment>,
    /// What the master got back.
    pub outcome: Result<(), BusError>,
    /// Emulated time of START, ns.
    pub start_ns: u64,
    /// Emulated time after STOP and bus-free time, ns.
    pub end_ns: u64,
    /// Part of the duration spent with SCL stretched by targets, ns.
    pub stretch_ns: u64,
    /// Whether the fault injector flipped any bit in this transaction.
    pub corrupted: bool,
}

impl LogEntry {
    /// Bytes of all write segments, concatenated (as on the wire).
    pub fn written(&self) -> Vec<u8> {
        self.segments
            .iter()
            .filter(|s| !s.read)
            .flat_map(|s| s.bytes.iter().copied())
            .collect()
    }

    /// Bytes of all read segments, concatenated (as on the wire).
    pub fn read(&self) -> Vec<u8> {
        self.segments
            .iter()
            .filter(|s| s.read)
            .flat_map(|s| s.bytes.iter().copied())
            .collect()
    }

    /// Duration in ns.
    pub fn duration_ns(&self) -> u64 {
        self.end_ns - self.start_ns
    }
}

/// Running totals over the bus's life (the log itself is bounded).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct BusStats {
    /// Transactions attempted.
    pub transactions: u64,
    /// Transactions that ended in a NAK (address or data).
    pub naks: u64,
    /// NAKs the fault injector caused.
    pub injected_naks: u64,
    /// Bits the fault injector flipped.
    pub injected_bit_flips: u64,
    /// Total wire-busy time, ns.
    pub busy_ns: u64,
}

/// The emulated bus, owning its targets and its clock.
///
/// Time: the bus has its own `now_ns`; each transaction starts at `now_ns`
/// and moves it forward by the wire time (+ clock stretching). Callers move
/// it forward over idle time with [`EmulatedBus::advance_to`].
pub struct EmulatedBus<T> {
    targets: Vec<T>,
    timing: Box<dyn WireTiming + Send>,
    now_ns: u64,
    log: VecDeque<LogEntry>,
    log_capacity: usize,
    faults: FaultInjector,
    stats: BusStats,
    // Scratch reused across transactions (no per-transaction allocation for
    // the matched-target set and the shape).
    matched: Vec<usize>,
    touched: Vec<bool>,
    shape: Vec<Segment>,
}

/// Default number of log entries kept (older ones are dropped first).
pub const DEFAULT_LOG_CAPACITY: usize = 4096;

impl<T: I2cTarget> EmulatedBus<T> {
    /// A fault-free bus at 400 kHz (UM10204 fast mode) with `targets`.
    pub fn new(targets: Vec<T>) -> Self {
        Self::with_timing(targets, Box::new(Um10204Timing::FAST))
    }

    /// A bus with a given wire-time model (e.g. the protocol crate's).
    pub fn with_timing(targets: Vec<T>, timing: Box<dyn WireTiming + Send>) -> Self {
        let n = targets.len();
        Self {
            targets,
            timing,
            now_ns: 0,
            log: VecDeque::new(),
            log_capacity: DEFAULT_LOG_CAPACITY,
            faults: FaultInjector::new(BusFaults::none(), 0),
            stats: BusStats::default(),
            matched: Vec::with_capacity(n),
            touched: vec![false; n],
            shape: Vec::with_capacity(4),
        }
    }

    /// Installs seeded faults (replaces previous ones and their RNG stream).
    pub fn set_faults(&mut self, faults: BusFaults, seed: u64) {
        self.faults = FaultInjector::new(faults, seed);
    }

    /// The installed faults (e.g. to add a silent target mid-run).
    pub fn faults_mut(&mut self) -> &mut BusFaults {
        &mut self.faults.cfg
    }

    /// Keep at most `capacity` log entries (0 disables logging).
    pub fn set_log_capacity(&mut self, capacity: usize) {
        self.log_capacity = capacity;
        while self.log.len() > capacity {
            self.log.pop_front();
        }
    }

    /// Logged transactions, oldest first.
    pub fn log(&self) -> &VecDeque<LogEntry> {
        &self.log
    }

    /// Empties the log (stats are kept).
    pub fn clear_log(&mut self) {
        self.log.clear();
    }

    /// Running totals.
    pub fn stats(&self) -> BusStats {
        self.stats
    }

    /// Bus clock in Hz.
    pub fn clock_hz(&self) -> u32 {
        self.timing.clock_hz()
    }

    /// Emulated time after the last transaction, ns.
    pub fn now_ns(&self) -> u64 {
        self.now_ns
    }

    /// Idle until `now_ns` (never moves time backwards).
    pub fn advance_to(&mut self, now_ns: u64) {
        self.now_ns = self.now_ns.max(now_ns);
    }

    /// The attached targets.
    pub fn targets(&self) -> &[T] {
        &self.targets
    }

    /// The attached targets, mutably (e.g. to step their physics).
    pub fn targets_mut(&mut self) -> &mut [T] {
        &mut self.targets
    }

    fn collect_matches(&mut self, address: u8, read: bool) {
        self.matched.clear();
        let general_call = address == GENERAL_CALL_ADDR;
        if general_call && read {
            // A general call is write-only; nobody acknowledges a read.
            return;
        }
        for (i, t) in self.targets.iter().enumerate() {
            let hit = if general_call {
                t.accepts_general_call()
            } else {
                t.address() == address
            };
            if hit && !self.faults.cfg.is_silent(t.address(), self.now_ns) {
                self.matched.push(i);
            }
        }
    }

    fn max_stretch(&mut self) -> u64 {
        let mut s = 0;
        for &i in &self.matched {
            if let Some(t) = self.targets.get_mut(i) {
                s = s.max(t.clock_stretch_ns());
            }
        }
        s
    }

    fn wire_byte(&mut self, byte: u8) -> (u8, bool) {
        let wire = self.faults.corrupt(byte);
        let flips = (wire ^ byte).count_ones();
        self.stats.injected_bit_flips += u64::from(flips);
        (wire, flips > 0)
    }

    fn run(&mut self, address: u8, operations: &mut [Operation<'_>]) -> Result<(), BusError> {
        let start_ns = self.now_ns;
        self.shape.clear();
        self.touched.iter_mut().for_each(|t| *t = false);
        let mut logged: Vec<LoggedSegment> = Vec::new();
        let mut stretch_ns = 0u64;
        let mut corrupted = false;
        let mut outcome = Ok(());
        let mut written_index = 0usize;

        let mut op_i = 0;
        'segments: while op_i < operations.len() {
            let read = matches!(operations.get(op_i), Some(Operation::Read(_)));
            let seg_end = operations
                .iter()
                .skip(op_i)
                .position(|op| matches!(op, Operation::Read(_)) != read)
                .map_or(operations.len(), |p| op_i + p);

            // Address byte: matched targets ACK it (wired), unless injected NAK.
            self.collect_matches(address, read);
            let (wire_addr, flipped) = self.wire_byte((address << 1) | u8::from(read));
            corrupted |= flipped;
            if flipped {
                // A corrupted address byte selects whoever matches the wire
                // value (usually nobody) in the direction on the wire.
                self.collect_matches(wire_addr >> 1, wire_addr & 1 == 1);
            }
            let mut seg_log = LoggedSegment {
                read,
                address_acked: false,
                bytes: Vec::new(),
            };
            let injected = !self.matched.is_empty() && self.faults.inject_nak();
            if injected {
                self.stats.injected_naks += 1;
            }
            if self.matched.is_empty() || injected || (wire_addr & 1 == 1) != read {
                self.shape.push(Segment {
                    read,
                    data_bytes: 0,
                });
                logged.push(seg_log);
                outcome = Err(BusError::AddressNak { address });
                break 'segments;
            }
            seg_log.address_acked = true;
            let gc_on_wire = wire_addr >> 1 == GENERAL_CALL_ADDR;
            for k in 0..self.matched.len() {
                let i = self.matched[k];
                if let Some(t) = self.targets.get_mut(i) {
                    t.address_matched(gc_on_wire, read);
                }
                if let Some(slot) = self.touched.get_mut(i) {
                    *slot = true;
                }
            }
            stretch_ns += self.max_stretch();

            let mut data_bytes = 0usize;
            for op in operations.iter_mut().take(seg_end).skip(op_i) {
                match op {
                    Operation::Write(bytes) => {
                        for &b in bytes.iter() {
                            let (wire, flipped) = self.wire_byte(b);
                            corrupted |= flipped;
                            let mut ack = false;
                            for k in 0..self.matched.len() {
                                let i = self.matched[k];
                                if let Some(t) = self.targets.get_mut(i) {
                                    ack |= t.byte_written(wire);
                                }
                            }
                            stretch_ns += self.max_stretch();
                            data_bytes += 1;
                            seg_log.bytes.push(wire);
                            let injected = ack && self.faults.inject_nak();
                            if injected {
                                self.stats.injected_naks += 1;
                            }
                            if !ack || injected {
                                outcome = Err(BusError::DataNak {
                                    address,
                                    byte_index: written_index,
                                });
                                self.shape.push(Segment { read, data_bytes });
                                logged.push(seg_log);
                                break 'segments;
                            }
                            written_index += 1;
                        }
                    }
                    Operation::Read(buf) => {
                        for slot in buf.iter_mut() {
                            // Open-drain: each driven 0 wins.
                            let mut v = 0xFFu8;
                            for k in 0..self.matched.len() {
                                let i = self.matched[k];
                                if let Some(t) = self.targets.get_mut(i) {
                                    v &= t.byte_requested();
                                }
                            }
                            stretch_ns += self.max_stretch();
                            let (wire, flipped) = self.wire_byte(v);
                            corrupted |= flipped;
                            *slot = wire;
                            seg_log.bytes.push(wire);
                            data_bytes += 1;
                        }
                    }
                }
            }
            self.shape.push(Segment { read, data_bytes });
            logged.push(seg_log);
            op_i = seg_end;
        }

        let wire_ns = self.timing.transaction_ns(&TxShape {
            segments: &self.shape,
        });
        let end_ns = start_ns + wire_ns + stretch_ns;
        for i in 0..self.targets.len() {
            if self.touched.get(i).copied().unwrap_or(false) {
                if let Some(t) = self.targets.get_mut(i) {
                    t.stop(end_ns);
                }
            }
        }
        self.now_ns = end_ns;
        self.stats.transactions += 1;
        self.stats.busy_ns += end_ns - start_ns;
        if outcome.is_err() {
            self.stats.naks += 1;
        }
        if self.log_capacity > 0 {
            if self.log.len() >= self.log_capacity {
                self.log.pop_front();
            }
            self.log.push_back(LogEntry {
                address,
                segments: logged,
                outcome,
                start_ns,
                end_ns,
                stretch_ns,
                corrupted,
            });
        }
        outcome
    }
}

impl<T: I2cTarget> i2c::ErrorType for EmulatedBus<T> {
    type Error = BusError;
}

impl<T: I2cTarget> i2c::I2c for EmulatedBus<T> {
    fn transaction(
        &mut self,
        address: u8,
        operations: &mut [Operation<'_>],
    ) -> Result<(), Self::Error> {
        self.run(address, operations)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::i2c::SilentTarget;
    use embedded_hal::i2c::{Error as _, I2c};

    /// Records every event; answers reads from `reply`, NAKs bytes equal to `nak_byte`.
    #[derive(Default)]
    struct Probe {
        addr: u8,
        events: Vec<String>,
        reply: Vec<u8>,
        read_pos: usize,
        nak_byte: Option<u8>,
        stretch_ns: u64,
    }

    impl Probe {
        fn at(addr: u8) -> Self {
            Self {
                addr,
                ..Self::default()
            }
        }
    }

    impl I2cTarget for Probe {
        fn address(&self) -> u8 {
            self.addr
        }
        fn address_matched(&mut self, general_call: bool, read: bool) {
            self.read_pos = 0;
            self.events.push(format!("addr gc={general_call} r={read}"));
        }
        fn byte_written(&mut self, byte: u8) -> bool {
            self.events.push(format!("w {byte:02x}"));
            self.nak_byte != Some(byte)
        }
        fn byte_requested(&mut self) -> u8 {
            let b = self.reply.get(self.read_pos).copied().unwrap_or(0xFF);
            self.read_pos += 1;
            self.events.push(format!("r {b:02x}"));
            b
        }
        fn stop(&mut self, now_ns: u64) {
            self.events.push(format!("stop {now_ns}"));
        }
        fn clock_stretch_ns(&mut self) -> u64 {
            self.stretch_ns
        }
    }

    fn write_ns(n: u64) -> u64 {
        600 + (1 + n) * 9 * 2500 + 600 + 1300
    }

    #[test]
    fn write_reaches_only_the_addressed_target_and_advances_time() {
        let mut bus = EmulatedBus::new(vec![Probe::at(0x20), Probe::at(0x21)]);
        bus.write(0x21, &[1, 2, 3, 4]).unwrap();
        assert!(bus.targets()[0].events.is_empty());
        let end = write_ns(4);
        assert_eq!(
            bus.targets()[1].events,
            vec![
                "addr gc=false r=false",
                "w 01",
                "w 02",
                "w 03",
                "w 04",
                &format!("stop {end}")
            ]
        );
        assert_eq!(bus.now_ns(), end);
        let e = &bus.log()[0];
        assert_eq!(e.address, 0x21);
        assert_eq!(e.written(), vec![1, 2, 3, 4]);
        assert_eq!((e.start_ns, e.end_ns, e.outcome), (0, end, Ok(())));
    }

    #[test]
    fn general_call_reaches_every_target_but_cannot_be_read() {
        let mut bus = EmulatedBus::new(vec![Probe::at(0x20), Probe::at(0x21)]);
        bus.write(GENERAL_CALL_ADDR, &[0x10, 0x05]).unwrap();
        for t in bus.targets() {
            assert_eq!(t.events[0], "addr gc=true r=false");
            assert_eq!(t.events[2], "w 05");
        }
        let mut buf = [0u8; 2];
        let err = bus.read(GENERAL_CALL_ADDR, &mut buf).unwrap_err();
        assert_eq!(err, BusError::AddressNak { address: 0 });
    }

    #[test]
    fn missing_address_naks_and_costs_one_address_byte() {
        let mut bus = EmulatedBus::new(vec![Probe::at(0x20)]);
        let err = bus.write(0x33, &[1, 2]).unwrap_err();
        assert_eq!(
            err.kind(),
            ErrorKind::NoAcknowledge(NoAcknowledgeSource::Address)
        );
        assert_eq!(bus.now_ns(), write_ns(0));
        assert!(bus.targets()[0].events.is_empty());
        assert_eq!(bus.stats().naks, 1);
    }

    #[test]
    fn target_nak_stops_the_write_and_the_target_sees_stop() {
        let mut p = Probe::at(0x20);
        p.nak_byte = Some(0xEE);
        let mut bus = EmulatedBus::new(vec![p]);
        let err = bus.write(0x20, &[1, 0xEE, 3]).unwrap_err();
        assert_eq!(
            err,
            BusError::DataNak {
                address: 0x20,
                byte_index: 1
            }
        );
        let ev = &bus.targets()[0].events;
        assert_eq!(ev.len(), 4, "{ev:?}"); // addr, w 01, w ee, stop: byte 3 never sent
        assert!(ev[3].starts_with("stop"));
        assert_eq!(bus.now_ns(), write_ns(2));
    }

    #[test]
    fn write_read_uses_a_repeated_start_and_reads_reply() {
        let mut p = Probe::at(0x20);
        p.reply = vec![0xAB, 0xCD, 0xEF];
        let mut bus = EmulatedBus::new(vec![p]);
        let mut buf = [0u8; 3];
        bus.write_read(0x20, &[0x42], &mut buf).unwrap();
        assert_eq!(buf, [0xAB, 0xCD, 0xEF]);
        let ev = &bus.targets()[0].events;
        assert_eq!(
            &ev[..3],
            &["addr gc=false r=false", "w 42", "addr gc=false r=true"]
        );
        assert_eq!(ev.iter().filter(|e| e.starts_with("stop")).count(), 1);
        // START + 2 bytes, Sr + 4 bytes, STOP + tBUF.
        let expect = 600 + 2 * 9 * 2500 + 600 + 600 + 4 * 9 * 2500 + 600 + 1300;
        assert_eq!(bus.now_ns(), expect);
        assert_eq!(bus.log()[0].read(), vec![0xAB, 0xCD, 0xEF]);
    }

    #[test]
    fn consecutive_writes_are_one_segment() {
        let mut bus = EmulatedBus::new(vec![Probe::at(0x20)]);
        bus.transaction(0x20, &mut [Operation::Write(&[1]), Operation::Write(&[2])])
            .unwrap();
        let ev = &bus.targets()[0].events;
        assert_eq!(ev.iter().filter(|e| e.starts_with("addr")).count(), 1);
        assert_eq!(bus.log()[0].segments.len(), 1);
    }

    #[test]
    fn duplicate_address_reads_wired_and() {
        let mut a = Probe::at(0x20);
        a.reply = vec![0b1100];
        let mut b = Probe::at(0x20);
        b.reply = vec![0b1010];
        let mut bus = EmulatedBus::new(vec![a, b]);
        let mut buf = [0u8; 1];
        bus.read(0x20, &mut buf).unwrap();
        assert_eq!(buf[0], 0b1000);
    }

    #[test]
    fn clock_stretching_is_added_and_logged() {
        let mut p = Probe::at(0x20);
        p.stretch_ns = 1000;
        let mut bus = EmulatedBus::new(vec![p]);
        bus.write(0x20, &[1, 2]).unwrap();
        // Address + 2 bytes, each stretched 1 us.
        assert_eq!(bus.log()[0].stretch_ns, 3000);
        assert_eq!(bus.now_ns(), write_ns(2) + 3000);
    }

    #[test]
    fn idle_time_moves_forward_only() {
        let mut bus = EmulatedBus::new(vec![Probe::at(0x20)]);
        bus.advance_to(10_000);
        bus.advance_to(5_000);
        assert_eq!(bus.now_ns(), 10_000);
        bus.write(0x20, &[1]).unwrap();
        assert_eq!(bus.log()[0].start_ns, 10_000);
    }

    #[test]
    fn silent_target_stops_answering_from_its_time() {
        let mut bus = EmulatedBus::new(vec![Probe::at(0x20), Probe::at(0x21)]);
        bus.set_faults(
            BusFaults {
                silent: vec![SilentTarget {
                    address: 0x21,
                    from_ns: 100_000,
                }],
                ..BusFaults::none()
            },
            1,
        );
        bus.write(0x21, &[1]).unwrap();
        bus.advance_to(100_000);
        assert!(bus.write(0x21, &[1]).is_err());
        bus.write(GENERAL_CALL_ADDR, &[0x10]).unwrap();
        // The silent one saw only the first write, not the general call.
        assert_eq!(bus.targets()[1].events.len(), 3);
        assert_eq!(bus.targets()[0].events.len(), 3);
    }

    #[test]
    fn injected_naks_and_bit_errors_follow_the_rate_and_seed() {
        let run = |seed| {
            let mut bus = EmulatedBus::new(vec![Probe::at(0x20)]);
            bus.set_faults(
                BusFaults {
                    bit_error_rate: 0.01,
                    nak_rate: 0.05,
                    ..BusFaults::none()
                },
                seed,
            );
            bus.set_log_capacity(0);
            let mut errs = 0;
            for _ in 0..2000 {
                if bus.write(0x20, &[0x55, 0xAA, 0x0F, 0xF0]).is_err() {
                    errs += 1;
                }
            }
            (errs, bus.stats())
        };
        let (errs, stats) = run(9);
        assert_eq!(run(9), (errs, stats), "same seed, same faults");
        // 5 acked bytes at 5 % NAK each plus address-bit flips: roughly 25 %.
        assert!((300..800).contains(&errs), "errors {errs}");
        // 2000 tx * ~5 bytes * 8 bits * 1 %: roughly 800 flips (fewer, NAKs cut short).
        assert!((300..1000).contains(&stats.injected_bit_flips), "{stats:?}");
        assert!(stats.injected_naks > 0);
    }

    #[test]
    fn bit_error_reaches_target_as_flipped_byte() {
        let mut bus = EmulatedBus::new(vec![Probe::at(0x20)]);
        bus.set_faults(
            BusFaults {
                bit_error_rate: 0.2,
                ..BusFaults::none()
            },
            4,
        );
        let mut saw_corrupt = false;
        for _ in 0..50 {
            if let Ok(()) = bus.write(0x20, &[0x00]) {
                let e = bus.log().back().unwrap().clone();
                if e.corrupted && e.written() != vec![0x00] {
                    saw_corrupt = true;
                    let last = bus.targets()[0]
                        .events
                        .iter()
                        .rev()
                        .find(|x| x.starts_with("w "))
                        .unwrap()
                        .clone();
                    assert_eq!(last, format!("w {:02x}", e.written()[0]));
                }
            }
        }
        assert!(saw_corrupt);
    }
}

#[cfg(test)]
mod props {
    use super::*;
    use crate::i2c::SilentTarget;
    use embedded_hal::i2c::I2c;
    use proptest::prelude::*;

    /// ACKs every byte except 0xEE; answers reads with a counter.
    struct Echo {
        addr: u8,
        n: u8,
    }

    impl I2cTarget for Echo {
        fn address(&self) -> u8 {
            self.addr
        }
        fn address_matched(&mut self, _: bool, _: bool) {}
        fn byte_written(&mut self, b: u8) -> bool {
            b != 0xEE
        }
        fn byte_requested(&mut self) -> u8 {
            self.n = self.n.wrapping_add(1);
            self.n
        }
        fn stop(&mut self, _: u64) {}
    }

    #[derive(Debug, Clone)]
    enum Op {
        W(Vec<u8>),
        R(usize),
    }

    fn op() -> impl Strategy<Value = Op> {
        prop_oneof![
            proptest::collection::vec(any::<u8>(), 0..6).prop_map(Op::W),
            (0usize..6).prop_map(Op::R),
        ]
    }

    proptest! {
        #[test]
        fn any_transaction_is_timed_by_its_logged_shape(
            txs in proptest::collection::vec((0u8..0x30, proptest::collection::vec(op(), 0..4)), 1..20),
            bit_error_rate in 0.0f64..0.05,
            nak_rate in 0.0f64..0.2,
            seed in any::<u64>(),
        ) {
            let mut bus = EmulatedBus::new(vec![Echo { addr: 0x20, n: 0 }, Echo { addr: 0x21, n: 0 }]);
            bus.set_faults(BusFaults {
                bit_error_rate,
                nak_rate,
                silent: vec![SilentTarget { address: 0x21, from_ns: 300_000 }],
            }, seed);
            let mut last_end = 0;
            for (addr, ops) in txs {
                let mut bufs: Vec<Vec<u8>> = ops.iter().map(|o| match o {
                    Op::W(v) => v.clone(),
                    Op::R(n) => vec![0; *n],
                }).collect();
                let mut operations: Vec<Operation<'_>> = ops.iter().zip(bufs.iter_mut()).map(|(o, b)| match o {
                    Op::W(_) => Operation::Write(b.as_slice()),
                    Op::R(_) => Operation::Read(b.as_mut_slice()),
                }).collect();
                let before = bus.log().len();
                let r = bus.transaction(addr, &mut operations);
                if operations.is_empty() {
                    prop_assert!(r.is_ok());
                    continue;
                }
                prop_assert_eq!(bus.log().len(), before + 1);
                let e = bus.log().back().unwrap();
                prop_assert_eq!(e.outcome, r);
                prop_assert!(e.start_ns >= last_end);
                let shape: Vec<Segment> = e.segments.iter().map(|s| Segment {
                    read: s.read,
                    data_bytes: s.bytes.len(),
                }).collect();
                let wire = Um10204Timing::FAST.transaction_ns(&TxShape { segments: &shape });
                prop_assert_eq!(e.end_ns - e.start_ns, wire + e.stretch_ns);
                last_end = e.end_ns;
            }
        }
    }
}
