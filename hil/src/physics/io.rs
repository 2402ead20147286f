//! The firmware-facing side of one emulated joint: output pins, the encoder
//! SPI device and the brake-current sense, all backed by shared atomics the
//! physics reads and writes (atomics rather than `Cell`s so an arm can run on
//! its own thread; relaxed ordering: one writer per signal, no cross-signal
//! ordering is needed).

use std::convert::Infallible;
use std::sync::atomic::{AtomicBool, AtomicI64, AtomicU32, Ordering::Relaxed};
use std::sync::Arc;

use embedded_hal::digital::{ErrorType as PinErrorType, OutputPin, StatefulOutputPin};
use embedded_hal::spi::{ErrorType as SpiErrorType, Operation, SpiDevice};

use crate::rng::Rng64;

/// Index of the clutch unit (brake unit no. 1) in per-unit arrays.
pub const CLUTCH: usize = 0;
/// Index of the brake unit (no. 2) in per-unit arrays.
pub const BRAKE: usize = 1;

/// Stepper-driver input polarities (DRV8825 class: active-low nENABLE).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DriverPolarity {
    /// DIR high moves the motor in the positive direction.
    pub dir_high_positive: bool,
    /// ENABLE pin high enables the driver (false: active-low nENABLE).
    pub enable_active_high: bool,
}

impl Default for DriverPolarity {
    fn default() -> Self {
        Self {
            dir_high_positive: true,
            enable_active_high: false,
        }
    }
}

/// Signals shared between one joint's firmware I/O and its physics.
#[derive(Debug)]
pub struct JointSignals {
    polarity: DriverPolarity,
    step: AtomicBool,
    dir: AtomicBool,
    enable: AtomicBool,
    /// Microsteps the driver has commanded (STEP rising edges while enabled,
    /// signed by DIR): the stepper's electrical position.
    driver_usteps: AtomicI64,
    /// H-bridge inputs [unit][IN1, IN2].
    bridge: [[AtomicBool; 2]; 2],
    /// Motor current per unit, mA (written by the physics).
    current_ma: [AtomicU32; 2],
    /// True encoder reading before noise (written by the physics).
    encoder_raw: AtomicU32,
    /// Encoder ERR flag (fault injection).
    encoder_error: AtomicBool,
    /// Motor wired reversed (fault injection): DIR has the opposite effect.
    dir_reversed: AtomicBool,
}

impl JointSignals {
    /// Fresh signals: pins low, nothing commanded.
    pub fn new(polarity: DriverPolarity) -> Arc<Self> {
        Arc::new(Self {
            polarity,
            step: AtomicBool::new(false),
            dir: AtomicBool::new(false),
            enable: AtomicBool::new(false),
            driver_usteps: AtomicI64::new(0),
            bridge: Default::default(),
            current_ma: Default::default(),
            encoder_raw: AtomicU32::new(0),
            encoder_error: AtomicBool::new(false),
            dir_reversed: AtomicBool::new(false),
        })
    }

    /// Whether the stepper driver is enabled (from the ENABLE pin level).
    pub fn driver_enabled(&self) -> bool {
        self.enable.load(Relaxed) == self.polarity.enable_active_high
    }

    /// Microsteps commanded so far (electrical position).
    pub fn driver_usteps(&self) -> i64 {
        self.driver_usteps.load(Relaxed)
    }

    /// H-bridge inputs (IN1, IN2) of `unit`.
    pub fn bridge(&self, unit: usize) -> (bool, bool) {
        match self.bridge.get(unit) {
            Some([a, b]) => (a.load(Relaxed), b.load(Relaxed)),
            None => (false, false),
        }
    }

    /// Last physics current of `unit` in mA.
    pub fn current_ma(&self, unit: usize) -> u32 {
        self.current_ma.get(unit).map_or(0, |c| c.load(Relaxed))
    }

    pub(crate) fn set_current_ma(&self, unit: usize, ma: u32) {
        if let Some(c) = self.current_ma.get(unit) {
            c.store(ma, Relaxed);
        }
    }

    pub(crate) fn set_encoder(&self, raw: u16, error: bool) {
        self.encoder_raw.store(u32::from(raw), Relaxed);
        self.encoder_error.store(error, Relaxed);
    }

    /// True encoder reading (no noise) and ERR flag.
    pub fn encoder(&self) -> (u16, bool) {
        (
            self.encoder_raw.load(Relaxed) as u16,
            self.encoder_error.load(Relaxed),
        )
    }

    /// Wires the motor reversed (true) or as the polarity says (false).
    pub(crate) fn set_dir_reversed(&self, reversed: bool) {
        self.dir_reversed.store(reversed, Relaxed);
    }

    fn set_step(&self, high: bool) {
        let was = self.step.swap(high, Relaxed);
        // The driver steps on the rising edge, in the direction DIR shows then.
        if high && !was && self.driver_enabled() {
            let positive = (self.dir.load(Relaxed) == self.polarity.dir_high_positive)
                != self.dir_reversed.load(Relaxed);
            self.driver_usteps
                .fetch_add(if positive { 1 } else { -1 }, Relaxed);
        }
    }
}

/// Which signal an [`EmuPin`] drives.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PinRole {
    /// Stepper driver STEP.
    Step,
    /// Stepper driver DIR.
    Dir,
    /// Stepper driver ENABLE (polarity in [`DriverPolarity`]).
    Enable,
    /// H-bridge input: `unit` (CLUTCH/BRAKE), `leg` 0 = IN1 (forward), 1 = IN2.
    Bridge {
        /// Unit index.
        unit: usize,
        /// 0 = IN1, 1 = IN2.
        leg: usize,
    },
}

/// An emulated GPIO output wired to one joint signal.
#[derive(Debug, Clone)]
pub struct EmuPin {
    signals: Arc<JointSignals>,
    role: PinRole,
}

impl EmuPin {
    /// The pin driving `role` of `signals`.
    pub fn new(signals: Arc<JointSignals>, role: PinRole) -> Self {
        Self { signals, role }
    }

    fn set(&mut self, high: bool) {
        let s = &self.signals;
        match self.role {
            PinRole::Step => s.set_step(high),
            PinRole::Dir => s.dir.store(high, Relaxed),
            PinRole::Enable => s.enable.store(high, Relaxed),
            PinRole::Bridge { unit, leg } => {
                if let Some(p) = s.bridge.get(unit).and_then(|u| u.get(leg)) {
                    p.store(high, Relaxed);
                }
            }
        }
    }

    fn get(&self) -> bool {
        let s = &self.signals;
        match self.role {
            PinRole::Step => s.step.load(Relaxed),
            PinRole::Dir => s.dir.load(Relaxed),
            PinRole::Enable => s.enable.load(Relaxed),
            PinRole::Bridge { unit, leg } => s
                .bridge
                .get(unit)
                .and_then(|u| u.get(leg))
                .is_some_and(|p| p.load(Relaxed)),
        }
    }
}

impl PinErrorType for EmuPin {
    type Error = Infallible;
}

impl OutputPin for EmuPin {
    fn set_low(&mut self) -> Result<(), Infallible> {
        self.set(false);
        Ok(())
    }
    fn set_high(&mut self) -> Result<(), Infallible> {
        self.set(true);
        Ok(())
    }
}

impl StatefulOutputPin for EmuPin {
    fn is_set_high(&mut self) -> Result<bool, Infallible> {
        Ok(self.get())
    }
    fn is_set_low(&mut self) -> Result<bool, Infallible> {
        Ok(!self.get())
    }
}

/// Builds the encoder's wire frame for a raw reading and ERR flag into `out`
/// (the bytes clocked to the MCU, MSB first). Pluggable so the emulator uses
/// the joint firmware's own definition.
pub type EncoderFrameFn = fn(raw: u16, sensor_error: bool, out: &mut [u8]);

/// Default frame, identical to `navi_joint::encoder` (3 bytes: D15..D0, then
/// ERR in bit 7 and even parity over all 24 bits in bit 0).
pub fn default_encoder_frame(raw: u16, sensor_error: bool, out: &mut [u8]) {
    let hi = (raw >> 8) as u8;
    let lo = raw as u8;
    let mut status: u8 = if sensor_error { 0x80 } else { 0 };
    if (hi.count_ones() + lo.count_ones() + status.count_ones()) % 2 == 1 {
        status |= 1;
    }
    for (slot, b) in out.iter_mut().zip([hi, lo, status]) {
        *slot = b;
    }
}

/// Encoder read-out faults and noise.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EncoderNoise {
    /// Uniform noise amplitude in counts (reading = true +- this).
    pub noise_counts: i64,
    /// Probability per read of a glitch: a random raw value with valid parity.
    pub glitch_rate: f64,
}

impl Default for EncoderNoise {
    fn default() -> Self {
        Self {
            noise_counts: 1,
            glitch_rate: 0.0,
        }
    }
}

/// The 16-bit absolute encoder as an emulated `SpiDevice`: every transaction
/// (one chip-select assertion) samples the shaft and clocks out one frame.
#[derive(Debug, Clone)]
pub struct EmuEncoder {
    signals: Arc<JointSignals>,
    frame_fn: EncoderFrameFn,
    noise: EncoderNoise,
    rng: Rng64,
    /// Frames sent so far.
    pub reads: u64,
    /// Glitches injected so far.
    pub glitches: u64,
}

/// Longest encoder frame supported.
const MAX_ENCODER_FRAME: usize = 8;

impl EmuEncoder {
    /// An encoder on `signals` with `noise`, its noise stream from `seed`.
    pub fn new(
        signals: Arc<JointSignals>,
        frame_fn: EncoderFrameFn,
        noise: EncoderNoise,
        seed: u64,
    ) -> Self {
        Self {
            signals,
            frame_fn,
            noise,
            rng: Rng64::new(seed),
            reads: 0,
            glitches: 0,
        }
    }

    /// Changes noise/glitch settings mid-run.
    pub fn set_noise(&mut self, noise: EncoderNoise) {
        self.noise = noise;
    }

    fn sample_frame(&mut self) -> [u8; MAX_ENCODER_FRAME] {
        let (raw, err) = self.signals.encoder();
        let value = if self.rng.chance(self.noise.glitch_rate) {
            self.glitches += 1;
            self.rng.next_u64() as u16
        } else {
            let n = self.noise.noise_counts;
            let d = if n > 0 { self.rng.range_i64(-n, n) } else { 0 };
            (i64::from(raw) + d).rem_euclid(65_536) as u16
        };
        let mut frame = [0u8; MAX_ENCODER_FRAME];
        (self.frame_fn)(value, err, &mut frame);
        self.reads += 1;
        frame
    }
}

impl SpiErrorType for EmuEncoder {
    type Error = Infallible;
}

impl SpiDevice for EmuEncoder {
    fn transaction(&mut self, operations: &mut [Operation<'_, u8>]) -> Result<(), Infallible> {
        let frame = self.sample_frame();
        let mut pos = 0usize;
        let mut next = || {
            let b = frame.get(pos).copied().unwrap_or(0);
            pos += 1;
            b
        };
        for op in operations.iter_mut() {
            match op {
                Operation::Read(buf) => buf.iter_mut().for_each(|b| *b = next()),
                Operation::Transfer(read, write) => {
                    // Full duplex: one frame byte per clocked byte.
                    let n = read.len().max(write.len());
                    for i in 0..n {
                        let b = next();
                        if let Some(r) = read.get_mut(i) {
                            *r = b;
                        }
                    }
                }
                Operation::TransferInPlace(buf) => buf.iter_mut().for_each(|b| *b = next()),
                Operation::Write(w) => {
                    for _ in 0..w.len() {
                        next();
                    }
                }
                Operation::DelayNs(_) => {}
            }
        }
        Ok(())
    }
}

/// The per-unit motor current as an ADC would read it (mA). The joint
/// firmware's own `CurrentSense` trait is implemented on this by the arm.
#[derive(Debug, Clone)]
pub struct EmuCurrentSense {
    signals: Arc<JointSignals>,
    /// Fault: the sense amplifier reads 0 mA for every unit.
    pub stuck_at_zero: bool,
}

impl EmuCurrentSense {
    /// The current sense of `signals`.
    pub fn new(signals: Arc<JointSignals>) -> Self {
        Self {
            signals,
            stuck_at_zero: false,
        }
    }

    /// Current of `unit` (CLUTCH or BRAKE) in mA, saturating at u16::MAX.
    pub fn read_unit_ma(&mut self, unit: usize) -> u16 {
        if self.stuck_at_zero {
            return 0;
        }
        self.signals.current_ma(unit).min(u32::from(u16::MAX)) as u16
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn signals() -> Arc<JointSignals> {
        JointSignals::new(DriverPolarity::default())
    }

    #[test]
    fn step_counts_rising_edges_only_when_enabled_and_follows_dir() {
        let s = signals();
        let mut step = EmuPin::new(s.clone(), PinRole::Step);
        let mut dir = EmuPin::new(s.clone(), PinRole::Dir);
        let mut en = EmuPin::new(s.clone(), PinRole::Enable);
        en.set_high().unwrap(); // nENABLE high = disabled
        step.set_high().unwrap();
        step.set_low().unwrap();
        assert_eq!(s.driver_usteps(), 0);
        en.set_low().unwrap();
        dir.set_high().unwrap();
        for _ in 0..3 {
            step.set_high().unwrap();
            step.set_high().unwrap(); // no second edge
            step.set_low().unwrap();
        }
        assert_eq!(s.driver_usteps(), 3);
        dir.set_low().unwrap();
        step.set_high().unwrap();
        assert_eq!(s.driver_usteps(), 2);
        assert!(step.is_set_high().unwrap());
    }

    #[test]
    fn bridge_pins_land_in_their_unit() {
        let s = signals();
        let mut a = EmuPin::new(
            s.clone(),
            PinRole::Bridge {
                unit: BRAKE,
                leg: 1,
            },
        );
        a.set_high().unwrap();
        assert_eq!(s.bridge(BRAKE), (false, true));
        assert_eq!(s.bridge(CLUTCH), (false, false));
        // An out-of-range unit is ignored, never a panic.
        let mut bad = EmuPin::new(s.clone(), PinRole::Bridge { unit: 7, leg: 0 });
        bad.set_high().unwrap();
        assert!(!bad.is_set_high().unwrap());
    }

    #[test]
    fn encoder_frame_matches_format_and_noise_is_bounded() {
        let s = signals();
        s.set_encoder(1000, false);
        let mut enc = EmuEncoder::new(
            s.clone(),
            default_encoder_frame,
            EncoderNoise {
                noise_counts: 2,
                glitch_rate: 0.0,
            },
            5,
        );
        let mut seen = std::collections::BTreeSet::new();
        for _ in 0..200 {
            let mut buf = [0u8; 3];
            enc.transfer_in_place(&mut buf).unwrap();
            let ones: u32 = buf.iter().map(|b| b.count_ones()).sum();
            assert_eq!(ones % 2, 0, "even parity");
            assert_eq!(buf[2] & 0x80, 0);
            let v = u16::from_be_bytes([buf[0], buf[1]]);
            assert!((998..=1002).contains(&v), "{v}");
            seen.insert(v);
        }
        assert_eq!(seen.len(), 5, "all noise values occur");
        s.set_encoder(0, true);
        let mut buf = [0u8; 3];
        enc.read(&mut buf).unwrap();
        assert_ne!(buf[2] & 0x80, 0, "ERR flag on the wire");
    }

    #[test]
    fn encoder_glitches_at_rate() {
        let s = signals();
        s.set_encoder(30_000, false);
        let mut enc = EmuEncoder::new(
            s,
            default_encoder_frame,
            EncoderNoise {
                noise_counts: 0,
                glitch_rate: 0.1,
            },
            11,
        );
        let mut off = 0;
        for _ in 0..1000 {
            let mut buf = [0u8; 3];
            enc.transfer_in_place(&mut buf).unwrap();
            if u16::from_be_bytes([buf[0], buf[1]]) != 30_000 {
                off += 1;
            }
        }
        assert!((60..140).contains(&off), "{off}");
        assert_eq!(enc.glitches, off);
    }

    #[test]
    fn current_sense_reads_physics_and_can_stick_at_zero() {
        let s = signals();
        s.set_current_ma(CLUTCH, 640);
        let mut cs = EmuCurrentSense::new(s);
        assert_eq!(cs.read_unit_ma(CLUTCH), 640);
        assert_eq!(cs.read_unit_ma(BRAKE), 0);
        cs.stuck_at_zero = true;
        assert_eq!(cs.read_unit_ma(CLUTCH), 0);
    }
}
