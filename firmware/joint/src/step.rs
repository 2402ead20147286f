//! Step output outside the supervisor's lock: the step timer ISR owns the
//! [`StepGen`] and the STEP pin ([`StepIsr`]), the supervisor
//! ([`crate::JointController`]) hands it profiles and start / stop / abort /
//! permission requests through a lock-free single-producer single-consumer
//! [`StepChannel`] and reads the step position, lateness and faults back
//! from atomics. Nothing here takes a lock or masks an interrupt, so on the
//! board the 100 kHz step interrupt can run at a priority above everything
//! that touches the controller (see `firmware/boards/joint-board`).
//!
//! Two ways to wire it, chosen by the type in [`crate::JointHardware::step`]
//! ([`IntoStepPort`]):
//! - a STEP [`OutputPin`]: the controller keeps channel and ISR half in
//!   itself ([`LocalStepper`]) and `JointController::step_tick()` drives
//!   them (host tests, the emulator, single-threaded callers);
//! - [`SharedStep`]: a handle on a `static` [`StepChannel`]; the board's
//!   timer ISR runs a [`StepIsr`] of its own on the same channel.
//!
//! # Time and lateness
//! The ISR half is given the time of each tick (`now`, in any unit that
//! wraps at 2^32: timer counts on the board, microseconds on the host) and
//! keeps the time the tick was due. Lateness is `now - due`. While a
//! profile runs, a tick later than [`StepClock::jitter_limit`] is counted
//! (a STEP edge that moved more than the design's 2 us budget), one later
//! than [`StepClock::fault_limit`] (half a period) aborts the profile at once
//! and raises a [`FaultCode::StepLate`](navi_protocol::i2c::FaultCode) for
//! the supervisor's next poll: a late tick is never silent, and none is
//! ever merged with the next one (Klipper's "timer too close" shutdown
//! rather than drift). Idle ticks are not judged (a flash erase may stall
//! the CPU for seconds while the joint is locked): a late idle tick just
//! re-phases the schedule.
//!
//! # Memory ordering
//! One writer per word: the producer writes `control`, the profile slot and
//! the stop rate; the consumer writes `progress` and the timing counters.
//! The profile slot is a seqlock (odd sequence while written), so a
//! consumer that pre-empts the producer mid-write never starts a torn
//! profile; it retries on its next tick.

use core::sync::atomic::{fence, AtomicU32, Ordering};

use embedded_hal::digital::OutputPin;

use crate::config::STEP_TICK_HZ;
use crate::ramp::{Profile, StepGen, StepOutput};

/// Lateness above which a tick of a running profile counts as late: the
/// 2 us masked-window budget of the board (issue 10).
pub const STEP_JITTER_LIMIT_US: u32 = 2;

/// The supervisor's side of the step output: the same verbs as
/// [`StepGen`], plus permission and the ISR's reports.
pub trait StepPort {
    /// Arms `profile`; it starts on the ISR's next tick.
    fn start(&mut self, profile: &Profile);
    /// Controlled stop (see [`StepGen::stop`]).
    fn stop(&mut self, half_accel: u64);
    /// Stop at once: no further steps.
    fn abort(&mut self);
    /// Whether a profile is armed or running (an armed one the ISR has not
    /// picked up yet counts as running).
    fn is_running(&self) -> bool;
    /// Microsteps emitted by the current profile.
    fn steps_done(&self) -> u32;
    /// Whether the ISR may step at all; `false` aborts a running profile on
    /// the next tick.
    fn set_permitted(&mut self, permitted: bool);
    /// What the ISR reported since the last call (late-tick fault, pin
    /// error).
    fn take_events(&mut self) -> StepEvents;
    /// Lateness statistics from the ISR.
    fn timing(&self) -> StepTiming;
}

/// What goes in [`crate::JointHardware::step`]: a STEP pin (the controller
/// steps it itself, [`LocalStepper`]) or a [`SharedStep`] handle.
pub trait IntoStepPort {
    /// The supervisor's side.
    type Port: StepPort;
    /// Builds it (a pin is driven low first).
    fn into_step_port(self) -> Self::Port;
}

impl<P: OutputPin> IntoStepPort for P {
    type Port = LocalStepper<P>;
    fn into_step_port(self) -> LocalStepper<P> {
        LocalStepper::new(self)
    }
}

/// Reports of the ISR half, taken by the supervisor's poll.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct StepEvents {
    /// A tick of a running profile came later than the fault limit: the
    /// profile was aborted.
    pub late_fault: bool,
    /// Writing the STEP pin failed.
    pub pin_error: bool,
}

/// Lateness statistics (in the ISR's time unit), counted only while a
/// profile runs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct StepTiming {
    /// Ticks later than the jitter limit (saturating).
    pub late_ticks: u32,
    /// Largest lateness seen.
    pub max_lateness: u32,
    /// Ticks later than the fault limit (each aborted its profile).
    pub late_faults: u32,
}

/// The ISR's schedule: the tick period and the two lateness bounds, in the
/// unit of the `now` the ISR is given.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct StepClock {
    /// Tick period.
    pub period: u32,
    /// Lateness above this is counted.
    pub jitter_limit: u32,
    /// Lateness above this aborts the profile and faults.
    pub fault_limit: u32,
}

impl StepClock {
    /// In microseconds (host callers): period 10, jitter limit 2, fault
    /// limit 5.
    pub const MICROSECONDS: StepClock = StepClock::for_time_base(1_000_000);

    /// For a time base counting `units_per_s` (the board: TIM2 at 96 MHz,
    /// period 960 counts). The fault limit is half a period: the STEP pulse
    /// then stays at least half a period wide and no tick is ever merged.
    pub const fn for_time_base(units_per_s: u32) -> Self {
        let period = units_per_s / STEP_TICK_HZ;
        let jitter = (units_per_s as u64 * STEP_JITTER_LIMIT_US as u64 / 1_000_000) as u32;
        StepClock {
            period,
            jitter_limit: jitter,
            fault_limit: period / 2,
        }
    }
}

const MODE_RUN: u32 = 0;
const MODE_STOP: u32 = 1;
const MODE_ABORT: u32 = 2;
const MODE_SHIFT: u32 = 8;
const PERMITTED: u32 = 1 << 10;
/// Generation and mode: what the ISR must have applied.
const REQUEST_MASK: u32 = 0x3FF;
const RUNNING: u32 = 1 << 8;
const STEPS_SHIFT: u32 = 9;
const PROFILE_WORDS: usize = 8;

/// The lock-free hand-off between one producer (the supervisor) and one
/// consumer (the step ISR). `const`-constructible so it can be a `static`.
pub struct StepChannel {
    /// Producer: generation (bits 0-7), mode (8-9), permitted (10).
    control: AtomicU32,
    /// Producer: seqlock sequence of `profile` (odd while written).
    profile_seq: AtomicU32,
    /// Producer: generation, distance, total, accel, half_accel lo/hi,
    /// start_phase lo/hi.
    profile: [AtomicU32; PROFILE_WORDS],
    /// Producer: the stop deceleration (lo, hi), written before MODE_STOP.
    stop_half_accel: [AtomicU32; 2],
    /// Consumer: generation (bits 0-7), running (8), steps done (9-31).
    progress: AtomicU32,
    /// Consumer: [`StepTiming`] fields.
    late_ticks: AtomicU32,
    max_lateness: AtomicU32,
    late_faults: AtomicU32,
    /// Consumer: STEP pin write failures (wrapping count).
    pin_errors: AtomicU32,
}

impl Default for StepChannel {
    fn default() -> Self {
        Self::new()
    }
}

#[allow(clippy::declare_interior_mutable_const)]
const ZERO: AtomicU32 = AtomicU32::new(0);

impl StepChannel {
    /// Idle, stepping not permitted.
    pub const fn new() -> Self {
        StepChannel {
            control: AtomicU32::new(0),
            profile_seq: AtomicU32::new(0),
            profile: [ZERO; PROFILE_WORDS],
            stop_half_accel: [ZERO; 2],
            progress: AtomicU32::new(0),
            late_ticks: AtomicU32::new(0),
            max_lateness: AtomicU32::new(0),
            late_faults: AtomicU32::new(0),
            pin_errors: AtomicU32::new(0),
        }
    }

    fn write_profile(&self, generation: u8, p: &Profile) {
        let words = [
            generation as u32,
            p.distance_usteps,
            p.total_ticks,
            p.accel_ticks,
            p.half_accel as u32,
            (p.half_accel >> 32) as u32,
            p.start_phase as u32,
            (p.start_phase >> 32) as u32,
        ];
        let seq = self.profile_seq.load(Ordering::Relaxed);
        self.profile_seq
            .store(seq.wrapping_add(1), Ordering::Relaxed);
        fence(Ordering::Release);
        for (slot, w) in self.profile.iter().zip(words) {
            slot.store(w, Ordering::Relaxed);
        }
        self.profile_seq
            .store(seq.wrapping_add(2), Ordering::Release);
    }

    /// The profile slot, or `None` while (or if, since) the producer writes it.
    fn read_profile(&self) -> Option<(u8, Profile)> {
        let seq = self.profile_seq.load(Ordering::Acquire);
        if seq & 1 != 0 {
            return None;
        }
        let mut w = [0u32; PROFILE_WORDS];
        for (v, slot) in w.iter_mut().zip(&self.profile) {
            *v = slot.load(Ordering::Relaxed);
        }
        fence(Ordering::Acquire);
        if self.profile_seq.load(Ordering::Relaxed) != seq {
            return None;
        }
        let profile = Profile {
            distance_usteps: w[1],
            total_ticks: w[2],
            accel_ticks: w[3],
            half_accel: w[4] as u64 | (w[5] as u64) << 32,
            start_phase: w[6] as u64 | (w[7] as u64) << 32,
        };
        Some((w[0] as u8, profile))
    }

    fn timing(&self) -> StepTiming {
        StepTiming {
            late_ticks: self.late_ticks.load(Ordering::Relaxed),
            max_lateness: self.max_lateness.load(Ordering::Relaxed),
            late_faults: self.late_faults.load(Ordering::Relaxed),
        }
    }
}

/// The producer's bookkeeping (one per channel).
#[derive(Clone, Copy, Debug, Default)]
struct Producer {
    generation: u8,
    mode: u32,
    permitted: bool,
    seen_late_faults: u32,
    seen_pin_errors: u32,
}

impl Producer {
    fn publish(&self, ch: &StepChannel) {
        let permitted = if self.permitted { PERMITTED } else { 0 };
        ch.control.store(
            self.generation as u32 | self.mode << MODE_SHIFT | permitted,
            Ordering::Release,
        );
    }

    fn start(&mut self, ch: &StepChannel, p: &Profile) {
        self.generation = self.generation.wrapping_add(1);
        ch.write_profile(self.generation, p);
        self.mode = MODE_RUN;
        self.publish(ch);
    }

    fn stop(&mut self, ch: &StepChannel, half_accel: u64) {
        if self.mode == MODE_RUN {
            ch.stop_half_accel[0].store(half_accel as u32, Ordering::Relaxed);
            ch.stop_half_accel[1].store((half_accel >> 32) as u32, Ordering::Relaxed);
            self.mode = MODE_STOP;
            self.publish(ch);
        }
    }

    fn abort(&mut self, ch: &StepChannel) {
        if self.mode != MODE_ABORT {
            self.mode = MODE_ABORT;
            self.publish(ch);
        }
    }

    fn set_permitted(&mut self, ch: &StepChannel, permitted: bool) {
        if self.permitted != permitted {
            self.permitted = permitted;
            self.publish(ch);
        }
    }

    /// `(running, steps)` of the latest generation; one not picked up yet
    /// is running with no steps.
    fn progress(&self, ch: &StepChannel) -> (bool, u32) {
        let p = ch.progress.load(Ordering::Acquire);
        if p as u8 != self.generation {
            return (true, 0);
        }
        (p & RUNNING != 0, p >> STEPS_SHIFT)
    }

    fn take_events(&mut self, ch: &StepChannel) -> StepEvents {
        let faults = ch.late_faults.load(Ordering::Acquire);
        let pins = ch.pin_errors.load(Ordering::Acquire);
        let ev = StepEvents {
            late_fault: faults != self.seen_late_faults,
            pin_error: pins != self.seen_pin_errors,
        };
        self.seen_late_faults = faults;
        self.seen_pin_errors = pins;
        ev
    }
}

/// The ISR half: owns the generator and the STEP pin, runs one tick per
/// call. Never blocks, never masks interrupts; the rare paths (a new
/// request, a late tick) are out of line.
pub struct StepIsr<P> {
    pin: P,
    gen: StepGen,
    clock: StepClock,
    /// When the next tick is due.
    due: u32,
    /// Generation and mode applied (`control & REQUEST_MASK`).
    applied: u32,
    generation: u8,
    mode: u32,
    pin_high: bool,
    timing: StepTiming,
    pin_errors: u32,
}

impl<P: OutputPin> StepIsr<P> {
    /// Takes the STEP pin (driven low) with its schedule; the first tick is
    /// due at `first_due`.
    pub fn new(mut pin: P, clock: StepClock, first_due: u32) -> Self {
        let pin_errors = pin.set_low().is_err() as u32;
        StepIsr {
            pin,
            gen: StepGen::new(),
            clock,
            due: first_due,
            applied: 0,
            generation: 0,
            mode: MODE_RUN,
            pin_high: false,
            timing: StepTiming::default(),
            pin_errors,
        }
    }

    /// When the next tick is due: the board programs its compare register
    /// with it. At least half a period after the `now` of the last tick.
    pub fn next_due(&self) -> u32 {
        self.due
    }

    /// The schedule.
    pub fn clock(&self) -> StepClock {
        self.clock
    }

    /// One tick at `now`: judges its lateness, applies the supervisor's
    /// latest request, steps and publishes the progress.
    #[inline]
    pub fn tick(&mut self, ch: &StepChannel, now: u32) -> StepOutput {
        let late = now.wrapping_sub(self.due);
        // Early (a caller's clock behind the schedule) counts as on time.
        let late = if late > i32::MAX as u32 { 0 } else { late };
        if late > self.clock.fault_limit {
            // Re-phase: never schedule the next tick in the past.
            self.due = now;
        }
        self.due = self.due.wrapping_add(self.clock.period);
        let control = ch.control.load(Ordering::Acquire);
        if control & REQUEST_MASK != self.applied {
            self.apply(ch, control);
        }
        if control & PERMITTED == 0 {
            self.gen.abort();
        }
        if late > self.clock.jitter_limit && self.gen.is_running() {
            self.late(ch, late);
        }
        let out = self.gen.step_tick();
        let r = match out {
            StepOutput::StepHigh => {
                self.pin_high = true;
                self.pin.set_high()
            }
            StepOutput::StepLow | StepOutput::Done => {
                self.pin_high = false;
                self.pin.set_low()
            }
            StepOutput::Idle | StepOutput::Hold => Ok(()),
        };
        if r.is_err() {
            self.pin_error(ch);
        }
        let running = if self.gen.is_running() { RUNNING } else { 0 };
        ch.progress.store(
            self.generation as u32 | running | self.gen.steps_done() << STEPS_SHIFT,
            Ordering::Release,
        );
        out
    }

    #[inline(never)]
    #[cold]
    fn apply(&mut self, ch: &StepChannel, control: u32) {
        let generation = control as u8;
        let mode = (control >> MODE_SHIFT) & 3;
        if generation != self.generation {
            let Some((slot_generation, profile)) = ch.read_profile() else {
                // Being written: next tick.
                return;
            };
            if slot_generation != generation {
                return;
            }
            if self.pin_high {
                // A profile replaced mid-pulse: end the pulse so the new
                // one's first step is an edge.
                self.pin_high = false;
                if self.pin.set_low().is_err() {
                    self.pin_error(ch);
                }
            }
            self.gen.start(&profile);
            self.generation = generation;
            self.mode = MODE_RUN;
        }
        match mode {
            MODE_STOP if self.mode == MODE_RUN => {
                let lo = ch.stop_half_accel[0].load(Ordering::Relaxed) as u64;
                let hi = ch.stop_half_accel[1].load(Ordering::Relaxed) as u64;
                self.gen.stop(lo | hi << 32);
            }
            MODE_ABORT => self.gen.abort(),
            _ => {}
        }
        self.mode = mode;
        self.applied = control & REQUEST_MASK;
    }

    #[inline(never)]
    #[cold]
    fn late(&mut self, ch: &StepChannel, late: u32) {
        let t = &mut self.timing;
        t.late_ticks = t.late_ticks.saturating_add(1);
        t.max_lateness = t.max_lateness.max(late);
        ch.late_ticks.store(t.late_ticks, Ordering::Relaxed);
        ch.max_lateness.store(t.max_lateness, Ordering::Relaxed);
        if late > self.clock.fault_limit {
            // No step after a tick we cannot place: stop here, the
            // supervisor latches StepLate and locks the brake.
            self.gen.abort();
            t.late_faults = t.late_faults.wrapping_add(1);
            ch.late_faults.store(t.late_faults, Ordering::Release);
        }
    }

    #[inline(never)]
    #[cold]
    fn pin_error(&mut self, ch: &StepChannel) {
        self.pin_errors = self.pin_errors.wrapping_add(1);
        ch.pin_errors.store(self.pin_errors, Ordering::Release);
    }
}

/// Channel and ISR half in one, for single-threaded callers: each
/// [`LocalStepper::tick`] is one on-time tick (time in microseconds).
pub struct LocalStepper<P> {
    channel: StepChannel,
    producer: Producer,
    isr: StepIsr<P>,
}

impl<P: OutputPin> LocalStepper<P> {
    /// Takes the STEP pin (driven low).
    pub fn new(pin: P) -> Self {
        let channel = StepChannel::new();
        let isr = StepIsr::new(pin, StepClock::MICROSECONDS, 0);
        // A failed initial pin write is reported at the first poll.
        channel.pin_errors.store(isr.pin_errors, Ordering::Relaxed);
        LocalStepper {
            channel,
            producer: Producer::default(),
            isr,
        }
    }

    /// One tick, on time.
    pub fn tick(&mut self) -> StepOutput {
        let now = self.isr.next_due();
        self.isr.tick(&self.channel, now)
    }

    /// One tick at `now_us` (microseconds; due every 10 us from 0): for
    /// tests of late ticks.
    pub fn tick_at(&mut self, now_us: u32) -> StepOutput {
        self.isr.tick(&self.channel, now_us)
    }
}

impl<P: OutputPin> StepPort for LocalStepper<P> {
    fn start(&mut self, profile: &Profile) {
        self.producer.start(&self.channel, profile)
    }
    fn stop(&mut self, half_accel: u64) {
        self.producer.stop(&self.channel, half_accel)
    }
    fn abort(&mut self) {
        self.producer.abort(&self.channel)
    }
    fn is_running(&self) -> bool {
        self.producer.progress(&self.channel).0
    }
    fn steps_done(&self) -> u32 {
        self.producer.progress(&self.channel).1
    }
    fn set_permitted(&mut self, permitted: bool) {
        self.producer.set_permitted(&self.channel, permitted)
    }
    fn take_events(&mut self) -> StepEvents {
        self.producer.take_events(&self.channel)
    }
    fn timing(&self) -> StepTiming {
        self.channel.timing()
    }
}

/// The supervisor's handle on a `static` [`StepChannel`] whose ISR half
/// runs elsewhere (the board's step timer interrupt). Exactly one
/// `SharedStep` per channel (one producer): [`SharedStep::new`] is for the
/// board's `main`, called once.
pub struct SharedStep {
    channel: &'static StepChannel,
    producer: Producer,
}

impl SharedStep {
    /// The producer end of `channel`. Call once per channel.
    pub fn new(channel: &'static StepChannel) -> Self {
        SharedStep {
            channel,
            producer: Producer::default(),
        }
    }
}

impl IntoStepPort for SharedStep {
    type Port = SharedStep;
    fn into_step_port(self) -> SharedStep {
        self
    }
}

impl StepPort for SharedStep {
    fn start(&mut self, profile: &Profile) {
        self.producer.start(self.channel, profile)
    }
    fn stop(&mut self, half_accel: u64) {
        self.producer.stop(self.channel, half_accel)
    }
    fn abort(&mut self) {
        self.producer.abort(self.channel)
    }
    fn is_running(&self) -> bool {
        self.producer.progress(self.channel).0
    }
    fn steps_done(&self) -> u32 {
        self.producer.progress(self.channel).1
    }
    fn set_permitted(&mut self, permitted: bool) {
        self.producer.set_permitted(self.channel, permitted)
    }
    fn take_events(&mut self) -> StepEvents {
        self.producer.take_events(self.channel)
    }
    fn timing(&self) -> StepTiming {
        self.channel.timing()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::JointConfig;
    use crate::ramp::{plan, MotionLimits};
    use core::convert::Infallible;
    use std::cell::RefCell;
    use std::rc::Rc;

    /// A STEP pin that counts rising edges.
    #[derive(Clone, Default)]
    struct EdgePin(Rc<RefCell<(bool, u32)>>);
    impl embedded_hal::digital::ErrorType for EdgePin {
        type Error = Infallible;
    }
    impl OutputPin for EdgePin {
        fn set_low(&mut self) -> Result<(), Infallible> {
            self.0.borrow_mut().0 = false;
            Ok(())
        }
        fn set_high(&mut self) -> Result<(), Infallible> {
            let mut s = self.0.borrow_mut();
            if !s.0 {
                s.1 += 1;
            }
            s.0 = true;
            Ok(())
        }
    }

    fn profile(d: u32, ms: u16) -> Profile {
        let c = JointConfig::DEFAULT;
        let lim = MotionLimits {
            max_speed_usteps_per_s: c.max_speed_usteps_per_s(),
            max_accel_usteps_per_s2: c.max_accel_usteps_per_s2(),
        };
        plan(d, ms, &lim).unwrap()
    }

    fn started(d: u32, ms: u16) -> (LocalStepper<EdgePin>, EdgePin) {
        let pin = EdgePin::default();
        let mut s = LocalStepper::new(pin.clone());
        s.set_permitted(true);
        s.start(&profile(d, ms));
        (s, pin)
    }

    #[test]
    fn microsecond_clock_bounds() {
        let c = StepClock::MICROSECONDS;
        assert_eq!((c.period, c.jitter_limit, c.fault_limit), (10, 2, 5));
        let b = StepClock::for_time_base(96_000_000);
        assert_eq!((b.period, b.jitter_limit, b.fault_limit), (960, 192, 480));
    }

    #[test]
    fn handoff_runs_the_profile_exactly_like_the_generator() {
        let p = profile(4444, 2000);
        let (mut s, pin) = started(4444, 2000);
        assert!(s.is_running(), "armed counts as running before the ISR");
        assert_eq!(s.steps_done(), 0);
        let mut g = StepGen::new();
        g.start(&p);
        for _ in 0..=p.total_ticks + 1 {
            assert_eq!(s.tick(), g.step_tick());
        }
        assert!(!s.is_running());
        assert_eq!(s.steps_done(), 4444);
        assert_eq!(pin.0.borrow().1, 4444);
        assert_eq!(s.timing(), StepTiming::default());
        assert_eq!(s.take_events(), StepEvents::default());
    }

    #[test]
    fn jitter_within_the_bound_neither_faults_nor_loses_steps() {
        let p = profile(4000, 1000);
        let (mut s, pin) = started(4000, 1000);
        // Every tick 0..5 us late (the fault bound is 5 us), in a pattern.
        for k in 0..=p.total_ticks + 1 {
            let jitter = [0, 1, 2, 3, 5, 4, 0][k as usize % 7];
            s.tick_at(k * 10 + jitter);
        }
        assert_eq!(s.steps_done(), 4000, "no step lost");
        assert_eq!(pin.0.borrow().1, 4000);
        assert!(!s.is_running());
        assert_eq!(s.take_events(), StepEvents::default(), "no fault");
        let t = s.timing();
        assert_eq!(t.late_faults, 0);
        assert_eq!(t.max_lateness, 5);
        assert!(t.late_ticks > 0, "3-5 us late ticks are counted");
    }

    #[test]
    fn a_tick_later_than_the_bound_aborts_and_reports() {
        let (mut s, pin) = started(4000, 1000);
        for k in 0..50_000 {
            s.tick_at(k * 10);
        }
        let before = s.steps_done();
        assert!(before > 0);
        // 6 us late: past the 5 us bound.
        s.tick_at(50_000 * 10 + 6);
        let events = s.take_events();
        assert!(events.late_fault, "late tick not reported");
        assert_eq!(s.take_events(), StepEvents::default(), "reported once");
        for k in 50_001..50_100 {
            s.tick_at(k * 10 + 6);
        }
        assert!(!s.is_running(), "profile aborted");
        assert_eq!(s.steps_done(), before, "no step after the late tick");
        assert_eq!(pin.0.borrow().1, before);
        let t = s.timing();
        assert_eq!((t.late_faults, t.max_lateness), (1, 6));
    }

    #[test]
    fn a_merged_tick_faults() {
        // A whole period lost (the old board's global lock).
        let (mut s, _) = started(4000, 1000);
        for k in 0..1000 {
            s.tick_at(k * 10);
        }
        s.tick_at(1001 * 10);
        assert!(s.take_events().late_fault);
    }

    #[test]
    fn late_ticks_while_idle_only_rephase() {
        let pin = EdgePin::default();
        let mut s = LocalStepper::new(pin);
        s.set_permitted(true);
        // A 2 s stall (a flash erase while locked), then on time again.
        s.tick_at(0);
        s.tick_at(2_000_000);
        assert_eq!(s.take_events(), StepEvents::default());
        s.start(&profile(100, 200));
        for k in 1..=20_002 {
            s.tick_at(2_000_000 + k * 10);
        }
        assert_eq!(s.steps_done(), 100);
        assert_eq!(s.take_events(), StepEvents::default());
        assert_eq!(s.timing(), StepTiming::default());
    }

    #[test]
    fn stop_abort_and_permission_reach_the_isr() {
        let (mut s, _) = started(8000, 2000);
        for _ in 0..100_000 {
            s.tick();
        }
        let at = s.steps_done();
        s.stop(1);
        s.tick();
        s.tick();
        assert!(s.is_running(), "decelerating");
        s.abort();
        s.tick();
        s.tick();
        assert!(!s.is_running());
        let after_abort = s.steps_done();
        assert!(after_abort >= at && after_abort < at + 3);
        // Permission withdrawn: a new profile never steps.
        s.set_permitted(false);
        s.start(&profile(100, 200));
        for _ in 0..20_000 {
            s.tick();
        }
        assert_eq!(s.steps_done(), 0);
        assert!(!s.is_running());
    }

    #[test]
    fn a_torn_profile_is_never_started() {
        let ch = StepChannel::new();
        let mut prod = Producer::default();
        prod.set_permitted(&ch, true);
        prod.start(&ch, &profile(100, 200));
        // The producer is "pre-empted" mid-write: sequence odd.
        let seq = ch.profile_seq.load(Ordering::Relaxed);
        ch.profile_seq.store(seq + 1, Ordering::Relaxed);
        let mut isr = StepIsr::new(EdgePin::default(), StepClock::MICROSECONDS, 0);
        isr.tick(&ch, 0);
        assert!(prod.progress(&ch).0, "still armed");
        assert!(!isr.gen.is_running(), "not started from a torn slot");
        ch.profile_seq.store(seq + 2, Ordering::Relaxed);
        isr.tick(&ch, 10);
        assert!(isr.gen.is_running(), "started once consistent");
    }

    // ---- through the controller -----------------------------------------

    mod controller {
        use super::*;
        use crate::brake::{BrakeState, BrakeUnit, CurrentSense, HBridge};
        use crate::controller::{JointController, JointHardware, State};
        use crate::encoder::{encode_frame, joint_counts_to_raw};
        use crate::time::Ticks;
        use embedded_hal::spi::{ErrorType as SpiErrorType, Operation, SpiDevice};
        use navi_protocol::i2c::{FaultCode, GeneralCall, JointCommand, JointMode, JointState};

        /// [steps (+-), dir high, enabled, unit travel ms, unit drive, unit drive ms]
        #[derive(Default)]
        struct Plant {
            usteps: i64,
            dir_high: bool,
            step_high: bool,
            enabled: bool,
            travel_ms: [u32; 2],
            drive: [i8; 2],
            drive_ms: [u32; 2],
        }
        type P = Rc<RefCell<Plant>>;
        const TRAVEL_MS: u32 = 200;
        const CFG: JointConfig = JointConfig::DEFAULT;

        struct Spi(P);
        impl SpiErrorType for Spi {
            type Error = Infallible;
        }
        impl SpiDevice for Spi {
            fn transaction(&mut self, ops: &mut [Operation<'_, u8>]) -> Result<(), Infallible> {
                let counts = CFG.motor.usteps_to_counts(self.0.borrow().usteps) as i16;
                let frame = encode_frame(joint_counts_to_raw(counts, &CFG.encoder), false);
                for op in ops {
                    if let Operation::TransferInPlace(buf) = op {
                        buf.iter_mut().zip(frame).for_each(|(b, f)| *b = f);
                    }
                }
                Ok(())
            }
        }
        struct Pin(P, u8);
        impl embedded_hal::digital::ErrorType for Pin {
            type Error = Infallible;
        }
        impl OutputPin for Pin {
            fn set_low(&mut self) -> Result<(), Infallible> {
                let mut p = self.0.borrow_mut();
                match self.1 {
                    0 => p.step_high = false,
                    1 => p.dir_high = false,
                    _ => p.enabled = false,
                }
                Ok(())
            }
            fn set_high(&mut self) -> Result<(), Infallible> {
                let mut p = self.0.borrow_mut();
                match self.1 {
                    0 => {
                        if !p.step_high {
                            p.usteps += if p.dir_high { 1 } else { -1 };
                        }
                        p.step_high = true;
                    }
                    1 => p.dir_high = true,
                    _ => p.enabled = true,
                }
                Ok(())
            }
        }
        struct Bridge(P, usize);
        impl Bridge {
            fn set(&mut self, d: i8) -> Result<(), Infallible> {
                let mut p = self.0.borrow_mut();
                if p.drive[self.1] != d {
                    p.drive[self.1] = d;
                    p.drive_ms[self.1] = 0;
                }
                Ok(())
            }
        }
        impl HBridge for Bridge {
            type Error = Infallible;
            fn forward(&mut self) -> Result<(), Infallible> {
                self.set(1)
            }
            fn reverse(&mut self) -> Result<(), Infallible> {
                self.set(-1)
            }
            fn coast(&mut self) -> Result<(), Infallible> {
                self.set(0)
            }
        }
        struct Adc(P);
        impl CurrentSense for Adc {
            type Error = Infallible;
            fn read_ma(&mut self, unit: BrakeUnit) -> Result<u16, Infallible> {
                let i = unit as usize;
                let p = self.0.borrow();
                Ok(match p.drive[i] {
                    0 => 0,
                    _ if p.drive_ms[i] < 10 => 2000,
                    1 if p.travel_ms[i] >= TRAVEL_MS => 1000,
                    _ => 150,
                })
            }
        }

        struct Rig {
            plant: P,
            ctrl: JointController<Spi, Pin, Pin, Pin, Bridge, Adc>,
            now_ms: u64,
            /// Step tick number (10 us each).
            tick: u32,
            /// Lateness of the next tick, us.
            late_us: u32,
        }

        impl Rig {
            fn new() -> Self {
                let plant = P::default();
                let hw = JointHardware {
                    encoder: Spi(plant.clone()),
                    step: Pin(plant.clone(), 0),
                    dir: Pin(plant.clone(), 1),
                    enable: Pin(plant.clone(), 2),
                    clutch: Bridge(plant.clone(), 0),
                    brake: Bridge(plant.clone(), 1),
                    current: Adc(plant.clone()),
                };
                let ctrl = JointController::new(CFG, hw, Ticks::ZERO);
                Rig {
                    plant,
                    ctrl,
                    now_ms: 0,
                    tick: 0,
                    late_us: 0,
                }
            }
            fn ms(&mut self) {
                for _ in 0..100 {
                    let now = self.tick * 10 + core::mem::take(&mut self.late_us);
                    self.ctrl.step_tick_at(now);
                    self.tick += 1;
                }
                {
                    let mut p = self.plant.borrow_mut();
                    for i in 0..2 {
                        match p.drive[i] {
                            1 => p.travel_ms[i] = (p.travel_ms[i] + 1).min(TRAVEL_MS),
                            -1 => p.travel_ms[i] = p.travel_ms[i].saturating_sub(1),
                            _ => {}
                        }
                        if p.drive[i] != 0 {
                            p.drive_ms[i] += 1;
                        }
                    }
                }
                self.now_ms += 1;
                let now = Ticks::from_ms(self.now_ms);
                if self.now_ms.is_multiple_of(50) {
                    self.command(JointCommand::ReadStatus); // watchdog
                }
                self.ctrl.poll(now);
            }
            fn write(&mut self, gc: bool, bytes: &[u8]) {
                self.ctrl.i2c_address_matched(gc, false);
                for b in bytes {
                    self.ctrl.i2c_byte_written(*b);
                }
                self.ctrl.i2c_stop(Ticks::from_ms(self.now_ms));
            }
            fn command(&mut self, cmd: JointCommand) {
                let addr = self.ctrl.i2c_address();
                self.write(false, &cmd.encode(addr));
                self.ctrl.i2c_address_matched(false, true);
                for _ in 0..cmd.reply_len() {
                    self.ctrl.i2c_byte_requested();
                }
                self.ctrl.i2c_stop(Ticks::from_ms(self.now_ms));
            }
            fn run_until(&mut self, max_ms: u32, f: impl Fn(&Self) -> bool) -> bool {
                for _ in 0..max_ms {
                    if f(self) {
                        return true;
                    }
                    self.ms();
                }
                false
            }
            /// Active, then a 10 deg move in 2 s started; returns after `ms_in`.
            fn moving(ms_in: u32) -> Self {
                let mut r = Rig::new();
                r.ms();
                r.command(JointCommand::SetMode {
                    mode: JointMode::Active,
                });
                assert!(r.run_until(3000, |r| r.ctrl.joint_state() == JointState::Active));
                r.command(JointCommand::PrepareMove {
                    target_counts: 1820,
                    duration_ms: 2000,
                    move_id: 1,
                });
                r.write(true, &GeneralCall::Start { move_id: 1 }.encode());
                for _ in 0..ms_in {
                    r.ms();
                }
                assert_eq!(r.ctrl.joint_state(), JointState::Moving);
                r
            }
        }

        #[test]
        fn a_late_step_tick_faults_step_late_and_locks_the_brake() {
            let mut r = Rig::moving(500);
            let steps = r.plant.borrow().usteps;
            r.late_us = 6; // past the 5 us bound
            r.ms();
            assert!(matches!(
                r.ctrl.state(),
                State::Faulted {
                    code: FaultCode::StepLate,
                    ..
                }
            ));
            assert_eq!(r.ctrl.fault(), FaultCode::StepLate);
            assert!(!r.ctrl.motion_permitted());
            let at_fault = r.plant.borrow().usteps;
            assert!(at_fault - steps < 10, "stopped at the late tick");
            assert!(r.run_until(1000, |r| r.ctrl.brake_state(BrakeUnit::Brake)
                == BrakeState::Locked));
            for _ in 0..100 {
                r.ms();
            }
            assert_eq!(r.plant.borrow().usteps, at_fault, "no step after");
            assert!(
                !r.plant.borrow().enabled,
                "stepper off once the brake holds"
            );
            assert_eq!(r.ctrl.step_timing().late_faults, 1);
        }

        /// A whole move with every tick late by `pattern_us` in turn.
        fn jittered_move(pattern_us: [u32; 5]) -> Rig {
            let mut r = Rig::moving(10);
            for k in 0..2100 {
                r.late_us = pattern_us[k % 5];
                r.ms();
            }
            r
        }

        #[test]
        fn step_jitter_within_the_bound_does_not_fault() {
            let on_time = jittered_move([0; 5]);
            let r = jittered_move([0, 2, 5, 3, 1]);
            assert_eq!(
                r.ctrl.joint_state(),
                JointState::Active,
                "move ended normally"
            );
            assert_eq!(r.ctrl.fault(), FaultCode::None);
            assert_eq!(
                r.ctrl.status().step_position,
                on_time.ctrl.status().step_position,
                "no step lost"
            );
            assert_eq!(r.plant.borrow().usteps, on_time.plant.borrow().usteps);
            let t = r.ctrl.step_timing();
            assert_eq!((t.late_faults, t.max_lateness), (0, 5));
            assert_eq!(on_time.ctrl.step_timing(), StepTiming::default());
        }
    }
}
