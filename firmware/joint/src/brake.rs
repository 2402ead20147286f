//! Clutch and brake: two identical self-locking drum brakes, each moved by a
//! small DC motor through an H-bridge and controlled by its current
//! (hardware.md, thesis 2.5).
//!
//! [`BrakeSm`] is the pure state machine of one unit: it is told the time
//! and the measured current and answers with the H-bridge drive and an
//! event. The controller owns two of them plus the hardware traits below.
//!
//! # When a lock is believed
//! One ADC sample is never enough: a 1 ms spike or a sense amplifier stuck
//! mid-scale would otherwise report `Locked` with the shoes still in the
//! air. A lock is believed only when
//! 1. the reading is at or above `threshold_ma` for
//!    [`LOCK_CONFIRM_SAMPLES`] consecutive polls (a shorter excursion is
//!    ignored and driving continues), and
//! 2. at least `min_travel_ms` have passed since a lock from `Released`
//!    began (from a part-done release: the same fraction of it; from
//!    `Unknown` or `Locked` no minimum, the unit may already be on the
//!    drum). A confirmed threshold before that is a sense fault
//!    ([`BrakeFault::SenseImplausible`]): the shoes cannot be there yet, so
//!    either the sensor lies or the slider jammed; neither is a lock.
//!
//! Independently of the threshold: any reading at or above
//! `over_current_ma` after blanking, or at or above twice it during the
//! inrush blanking (a short), faults at once ([`BrakeFault::OverCurrent`];
//! the board's ADC analog watchdog is the hardware twin). With the bridge
//! off the current must be near zero: [`IDLE_CONFIRM_SAMPLES`] readings
//! above half the lock threshold while coasting are a stuck sense
//! amplifier ([`BrakeFault::SenseStuck`]).

use embedded_hal::digital::OutputPin;

use crate::config::{BrakeConfig, BrakeTimingConfig};
use crate::time::Ticks;

pub use navi_protocol::i2c::BrakeUnit;

/// Index of `unit` into per-unit arrays (config, controller).
pub const fn unit_index(unit: BrakeUnit) -> usize {
    match unit {
        BrakeUnit::Clutch => 0,
        BrakeUnit::Brake => 1,
    }
}

/// H-bridge of one brake motor.
pub trait HBridge {
    /// Pin error.
    type Error;
    /// Drive towards "locked".
    fn forward(&mut self) -> Result<(), Self::Error>;
    /// Drive towards "released".
    fn reverse(&mut self) -> Result<(), Self::Error>;
    /// Motor off (both low side: the self-locking brake keeps its state).
    fn coast(&mut self) -> Result<(), Self::Error>;
}

/// The current-sense ADC (embedded-hal has no ADC trait).
pub trait CurrentSense {
    /// ADC error.
    type Error;
    /// Motor current of `unit` in milliamperes.
    fn read_ma(&mut self, unit: BrakeUnit) -> Result<u16, Self::Error>;
}

/// An H-bridge from two output pins (IN1/IN2 of a DRV8871-class driver).
pub struct PinHBridge<A, B> {
    in1: A,
    in2: B,
}

impl<A: OutputPin, B: OutputPin<Error = A::Error>> PinHBridge<A, B> {
    /// Wraps the pins; call `coast` before use.
    pub fn new(in1: A, in2: B) -> Self {
        PinHBridge { in1, in2 }
    }

    /// Gives the pins back.
    pub fn release(self) -> (A, B) {
        (self.in1, self.in2)
    }
}

impl<A: OutputPin, B: OutputPin<Error = A::Error>> HBridge for PinHBridge<A, B> {
    type Error = A::Error;
    fn forward(&mut self) -> Result<(), Self::Error> {
        // Low side first so both halves are never on together.
        self.in2.set_low()?;
        self.in1.set_high()
    }
    fn reverse(&mut self) -> Result<(), Self::Error> {
        self.in1.set_low()?;
        self.in2.set_high()
    }
    fn coast(&mut self) -> Result<(), Self::Error> {
        self.in1.set_low()?;
        self.in2.set_low()
    }
}

/// What the H-bridge should do.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Drive {
    /// Off.
    Coast,
    /// Towards locked.
    Forward,
    /// Towards released.
    Reverse,
}

/// Why a unit faulted. Latched until [`BrakeSm::clear`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum BrakeFault {
    /// Locking did not reach the threshold within the timeout.
    Timeout {
        /// Highest current seen after blanking.
        peak_ma: u16,
    },
    /// Current above the over-current limit.
    OverCurrent {
        /// The reading.
        ma: u16,
    },
    /// Current stuck at zero while driving: open lead or dead sensor.
    ZeroCurrent,
    /// The ADC failed.
    Sense,
    /// The threshold held before the shoes could have reached the drum
    /// (less than the minimum travel time since a lock from released):
    /// the sense lies (stuck mid-scale) or the slider jammed.
    SenseImplausible {
        /// The reading that confirmed the threshold too early.
        ma: u16,
    },
    /// Current flowing with the bridge off: the sense amplifier is stuck.
    SenseStuck {
        /// The reading.
        ma: u16,
    },
    /// The H-bridge pins failed.
    Drive,
    /// A calibration run saw no clear locking peak.
    Calibration {
        /// Mean running current.
        running_ma: u16,
        /// Peak current.
        peak_ma: u16,
    },
}

impl core::fmt::Display for BrakeFault {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match *self {
            BrakeFault::Timeout { peak_ma } => write!(
                f,
                "lock timeout: threshold never reached (peak {peak_ma} mA); recalibrate or check the mechanism"
            ),
            BrakeFault::OverCurrent { ma } => write!(f, "over-current {ma} mA: jam or short"),
            BrakeFault::ZeroCurrent => write!(f, "current stuck at zero: open motor lead or sense"),
            BrakeFault::Sense => write!(f, "current-sense ADC read failed"),
            BrakeFault::SenseImplausible { ma } => write!(
                f,
                "{ma} mA at the lock threshold before the shoes can reach the drum: check the current sense and the slider for a jam"
            ),
            BrakeFault::SenseStuck { ma } => write!(
                f,
                "{ma} mA with the motor off: current-sense amplifier stuck; check the shunt and amplifier"
            ),
            BrakeFault::Drive => write!(f, "H-bridge pin write failed"),
            BrakeFault::Calibration {
                running_ma,
                peak_ma,
            } => write!(
                f,
                "calibration found no locking peak (running {running_ma} mA, peak {peak_ma} mA)"
            ),
        }
    }
}

/// Calibration: running current is the mean over this window after
/// blanking (the shoes are still free then).
pub const CAL_RUNNING_WINDOW_MS: u64 = 100;
/// Calibration ends when the current has not set a new peak for this long
/// after rising to at least twice the running current (motor stalled on the
/// drum).
pub const CAL_PLATEAU_MS: u64 = 50;
/// Consecutive polls (~1 ms each) at or above the threshold that make a
/// lock (a single spike is not a lock).
pub const LOCK_CONFIRM_SAMPLES: u8 = 3;
/// Consecutive polls with current above half the threshold while the
/// bridge is off that make a stuck-sense fault.
pub const IDLE_CONFIRM_SAMPLES: u8 = 3;
/// `Locking::released_us` of a lock that starts from `Released`.
pub const FULLY_RELEASED: u64 = u64::MAX;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
struct Calibration {
    sum_ma: u32,
    samples: u32,
    peak_at: Ticks,
}

/// State of one unit.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum BrakeState {
    /// After power-up: the self-locking unit kept its state, unknown to us.
    Unknown,
    /// Released (not holding).
    Released,
    /// Locked (holding).
    Locked,
    /// Driving forward until the threshold (or, calibrating, the peak).
    Locking {
        /// Drive start.
        since: Ticks,
        /// How much release lies behind this lock, in microseconds of
        /// reverse drive ([`FULLY_RELEASED`] from `Released`, 0 from
        /// `Unknown`/`Locked`): sets how long before a threshold reading
        /// can mean "on the drum".
        released_us: u64,
        /// Last reading above the zero level (or the end of blanking).
        last_nonzero: Ticks,
        /// Highest reading after blanking.
        peak_ma: u16,
        /// Consecutive readings at or above the threshold.
        above: u8,
        /// Set while CALIBRATE_BRAKE runs.
        cal: Option<CalibrationRun>,
    },
    /// Driving in reverse for the release time.
    Releasing {
        /// Drive start.
        since: Ticks,
        /// Last reading above the zero level (or the end of blanking).
        last_nonzero: Ticks,
    },
    /// Latched fault (motor off).
    Fault(BrakeFault),
}

/// Opaque calibration accumulator.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct CalibrationRun(Calibration);

/// What a poll of one unit produced.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum BrakeEvent {
    /// Reached the locked state.
    Locked,
    /// Reached the released state.
    Released,
    /// Calibration done (unit locked); the controller stores the threshold.
    Calibrated {
        /// New threshold.
        threshold_ma: u16,
        /// Peak of the locking run.
        peak_ma: u16,
        /// Mean running current.
        running_ma: u16,
    },
    /// Entered a fault.
    Fault(BrakeFault),
}

/// What to ask a unit for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum BrakeCommand {
    /// Lock by current threshold.
    Lock,
    /// Release by timed reverse drive.
    Release,
    /// Locking run that records the peak and derives the threshold.
    Calibrate,
}

/// Refusal of a command.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum BrakeBusy {
    /// The unit has a latched fault.
    Faulted(BrakeFault),
}

/// One unit's state machine.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct BrakeSm {
    state: BrakeState,
    /// Consecutive idle (bridge off) readings above the idle limit.
    idle_high: u8,
}

impl Default for BrakeSm {
    fn default() -> Self {
        Self::new()
    }
}

impl BrakeSm {
    /// State `Unknown`.
    pub const fn new() -> Self {
        BrakeSm {
            state: BrakeState::Unknown,
            idle_high: 0,
        }
    }

    /// Current state.
    pub fn state(&self) -> BrakeState {
        self.state
    }

    /// Locked and not moving.
    pub fn is_locked(&self) -> bool {
        self.state == BrakeState::Locked
    }

    /// Released and not moving.
    pub fn is_released(&self) -> bool {
        self.state == BrakeState::Released
    }

    /// Motor running (locking or releasing).
    pub fn is_busy(&self) -> bool {
        matches!(
            self.state,
            BrakeState::Locking { .. } | BrakeState::Releasing { .. }
        )
    }

    /// The only writer of `state`.
    fn set_state(&mut self, next: BrakeState) {
        crate::log::trace_transition("brake", &self.state, &next);
        self.idle_high = 0;
        self.state = next;
    }

    /// Starts a command at `now`. Repeating the command that is already in
    /// effect or under way is a no-op.
    pub fn command(&mut self, cmd: BrakeCommand, now: Ticks) -> Result<(), BrakeBusy> {
        match (self.state, cmd) {
            // Latched: only `clear` leaves a fault.
            (BrakeState::Fault(f), _) => return Err(BrakeBusy::Faulted(f)),
            // Already there or on the way.
            (BrakeState::Locked, BrakeCommand::Lock)
            | (BrakeState::Locking { cal: None, .. }, BrakeCommand::Lock)
            | (BrakeState::Locking { cal: Some(_), .. }, BrakeCommand::Calibrate)
            | (BrakeState::Released, BrakeCommand::Release)
            | (BrakeState::Releasing { .. }, BrakeCommand::Release) => {}
            // Start locking from anywhere else (also mid-release: the
            // threshold logic is independent of the start position).
            (_, BrakeCommand::Lock) | (_, BrakeCommand::Calibrate) => {
                let cal = (cmd == BrakeCommand::Calibrate).then_some(CalibrationRun(Calibration {
                    sum_ma: 0,
                    samples: 0,
                    peak_at: now,
                }));
                let released_us = match self.state {
                    // Known released: the full travel lies ahead.
                    BrakeState::Released => FULLY_RELEASED,
                    // Part of a release done: at most that part back.
                    BrakeState::Releasing { since, .. } => now.us_since(since),
                    // May already be on the drum.
                    _ => 0,
                };
                self.set_state(BrakeState::Locking {
                    since: now,
                    released_us,
                    last_nonzero: now,
                    peak_ma: 0,
                    above: 0,
                    cal,
                });
            }
            // Start releasing from anywhere else.
            (_, BrakeCommand::Release) => self.set_state(BrakeState::Releasing {
                since: now,
                last_nonzero: now,
            }),
        }
        Ok(())
    }

    /// Leaves a fault (CLEAR_FAULT); the state is unknown afterwards.
    pub fn clear(&mut self) {
        if let BrakeState::Fault(_) = self.state {
            self.set_state(BrakeState::Unknown);
        }
    }

    /// Forces a fault from outside (pin or ADC error seen by the caller).
    pub fn fail(&mut self, fault: BrakeFault) {
        self.set_state(BrakeState::Fault(fault));
    }

    /// The drive the current state wants.
    pub fn drive(&self) -> Drive {
        match self.state {
            BrakeState::Locking { .. } => Drive::Forward,
            BrakeState::Releasing { .. } => Drive::Reverse,
            _ => Drive::Coast,
        }
    }

    /// Whether the next poll needs a current reading: always but when
    /// faulted (an idle unit's reading proves the sense is not stuck).
    pub fn wants_current(&self) -> bool {
        !matches!(self.state, BrakeState::Fault(_))
    }

    /// Advances with the reading taken at `now` (`None` if the state does not
    /// need one). Returns the event, if any; read [`Self::drive`] after.
    pub fn poll(
        &mut self,
        now: Ticks,
        current_ma: Option<u16>,
        unit: &BrakeConfig,
        timing: &BrakeTimingConfig,
    ) -> Option<BrakeEvent> {
        let blank_us = timing.blanking_ms as u64 * 1000;
        match self.state {
            BrakeState::Locking {
                since,
                released_us,
                last_nonzero,
                peak_ma: old_peak,
                above: old_above,
                cal,
            } => {
                let elapsed = now.us_since(since);
                let CoilReading { ma, last_nonzero } =
                    match sense_coil(now, since, last_nonzero, current_ma, unit, timing) {
                        Ok(Some(r)) => r,
                        // Inrush: ignore the reading entirely.
                        Ok(None) => return None,
                        Err(f) => return self.fault(f),
                    };
                let peak_ma = old_peak.max(ma);
                let above = if ma >= unit.threshold_ma {
                    old_above.saturating_add(1)
                } else {
                    0
                };
                match cal {
                    None => {
                        if above >= LOCK_CONFIRM_SAMPLES {
                            if elapsed < min_travel_us(released_us, timing) {
                                return self.fault(BrakeFault::SenseImplausible { ma });
                            }
                            self.set_state(BrakeState::Locked);
                            return Some(BrakeEvent::Locked);
                        }
                    }
                    Some(CalibrationRun(mut c)) => {
                        let in_window = elapsed < blank_us + CAL_RUNNING_WINDOW_MS * 1000;
                        if in_window {
                            c.sum_ma += ma as u32;
                            c.samples += 1;
                        }
                        if ma > old_peak {
                            c.peak_at = now;
                        }
                        let running_ma = c.sum_ma.checked_div(c.samples).unwrap_or(0) as u16;
                        let stalled = !in_window
                            && c.samples > 0
                            && peak_ma as u32 >= 2 * running_ma as u32
                            && now.us_since(c.peak_at) >= CAL_PLATEAU_MS * 1000;
                        if stalled {
                            // Three quarters of the way from running to peak:
                            // safely below the peak, well above running.
                            let threshold_ma = running_ma + (peak_ma - running_ma) / 4 * 3;
                            self.set_state(BrakeState::Locked);
                            return Some(BrakeEvent::Calibrated {
                                threshold_ma,
                                peak_ma,
                                running_ma,
                            });
                        }
                        if elapsed >= timing.lock_timeout_ms as u64 * 1000 {
                            return self.fault(BrakeFault::Calibration {
                                running_ma,
                                peak_ma,
                            });
                        }
                        self.state = BrakeState::Locking {
                            since,
                            released_us,
                            last_nonzero,
                            peak_ma,
                            above,
                            cal: Some(CalibrationRun(c)),
                        };
                        return None;
                    }
                }
                if elapsed >= timing.lock_timeout_ms as u64 * 1000 {
                    return self.fault(BrakeFault::Timeout { peak_ma });
                }
                // Same state, updated bookkeeping (not a transition).
                self.state = BrakeState::Locking {
                    since,
                    released_us,
                    last_nonzero,
                    peak_ma,
                    above,
                    cal,
                };
                None
            }
            BrakeState::Releasing {
                since,
                last_nonzero,
            } => {
                let elapsed = now.us_since(since);
                if elapsed >= timing.release_ms as u64 * 1000 {
                    self.set_state(BrakeState::Released);
                    return Some(BrakeEvent::Released);
                }
                let CoilReading { last_nonzero, .. } =
                    match sense_coil(now, since, last_nonzero, current_ma, unit, timing) {
                        Ok(Some(r)) => r,
                        // Inrush: ignore the reading entirely.
                        Ok(None) => return None,
                        Err(f) => return self.fault(f),
                    };
                self.state = BrakeState::Releasing {
                    since,
                    last_nonzero,
                };
                None
            }
            // Bridge off: the current must be near zero, or the sense
            // is stuck (and a later lock could not be believed).
            BrakeState::Unknown | BrakeState::Released | BrakeState::Locked => {
                let Some(ma) = current_ma else {
                    // No reading while idle: the next drive checks the ADC.
                    self.idle_high = 0;
                    return None;
                };
                if ma > unit.threshold_ma / 2 {
                    self.idle_high = self.idle_high.saturating_add(1);
                    if self.idle_high >= IDLE_CONFIRM_SAMPLES {
                        return self.fault(BrakeFault::SenseStuck { ma });
                    }
                } else {
                    self.idle_high = 0;
                }
                None
            }
            // Latched.
            BrakeState::Fault(_) => None,
        }
    }

    fn fault(&mut self, f: BrakeFault) -> Option<BrakeEvent> {
        self.idle_high = 0;
        self.set_state(BrakeState::Fault(f));
        Some(BrakeEvent::Fault(f))
    }
}

/// The least drive time before a lock that started with `released_us` of
/// release behind it can have reached the drum.
fn min_travel_us(released_us: u64, timing: &BrakeTimingConfig) -> u64 {
    let travel_us = timing.min_travel_ms as u64 * 1000;
    if released_us == FULLY_RELEASED {
        return travel_us;
    }
    let release_us = (timing.release_ms as u64 * 1000).max(1);
    travel_us * released_us.min(release_us) / release_us
}

/// One current reading of a driven unit, past its inrush blanking.
struct CoilReading {
    ma: u16,
    /// Last time the current was above zero (for the zero-current fault).
    last_nonzero: Ticks,
}

/// The current checks both driven states (locking, releasing) share:
/// `Ok(None)` during inrush blanking after `since`; then a missing reading,
/// an over-current or a current at zero for too long is a fault.
fn sense_coil(
    now: Ticks,
    since: Ticks,
    last_nonzero: Ticks,
    current_ma: Option<u16>,
    unit: &BrakeConfig,
    timing: &BrakeTimingConfig,
) -> Result<Option<CoilReading>, BrakeFault> {
    let blank_us = timing.blanking_ms as u64 * 1000;
    if now.us_since(since) < blank_us {
        // Inrush may exceed the over-current limit, a short exceeds it by
        // far: twice the limit faults even now.
        return match current_ma {
            Some(ma) if ma as u32 >= 2 * unit.over_current_ma as u32 => {
                Err(BrakeFault::OverCurrent { ma })
            }
            _ => Ok(None),
        };
    }
    let ma = current_ma.ok_or(BrakeFault::Sense)?;
    if ma >= unit.over_current_ma {
        return Err(BrakeFault::OverCurrent { ma });
    }
    let last_nonzero = if ma > timing.zero_current_ma {
        now
    } else {
        last_nonzero.max(since.plus_us(blank_us))
    };
    if now.us_since(last_nonzero) >= timing.zero_current_ms as u64 * 1000 {
        return Err(BrakeFault::ZeroCurrent);
    }
    Ok(Some(CoilReading { ma, last_nonzero }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::JointConfig;

    const CFG: JointConfig = JointConfig::DEFAULT;

    /// Runs `sm` at 1 ms polls with `current(t_ms)` until an event or `max_ms`.
    fn run(
        sm: &mut BrakeSm,
        start_ms: u64,
        max_ms: u64,
        current: impl Fn(u64) -> Option<u16>,
    ) -> Option<(u64, BrakeEvent)> {
        for t in start_ms..=start_ms + max_ms {
            let r = sm.wants_current().then(|| current(t - start_ms)).flatten();
            if let Some(e) = sm.poll(Ticks::from_ms(t), r, &CFG.brakes[0], &CFG.brake_timing) {
                return Some((t - start_ms, e));
            }
        }
        None
    }

    /// Fig. 21 shape: inrush spike, running current, sharp rise at contact.
    fn locking_curve(t_ms: u64) -> Option<u16> {
        Some(match t_ms {
            0..=10 => 2000, // inrush beyond over-current: must be blanked
            11..=299 => 150,
            300..=399 => 150 + ((t_ms - 300) * 9) as u16, // up to ~1040
            _ => 1050,
        })
    }

    #[test]
    fn lock_stops_on_threshold_after_blanking() {
        let mut sm = BrakeSm::new();
        sm.command(BrakeCommand::Lock, Ticks::ZERO).unwrap();
        assert_eq!(sm.drive(), Drive::Forward);
        let (t, e) = run(&mut sm, 0, 2000, locking_curve).unwrap();
        assert_eq!(e, BrakeEvent::Locked);
        // 150 + 9 (t-300) >= 600 from t = 350, confirmed on the third
        // consecutive sample.
        assert_eq!(t, 350 + u64::from(LOCK_CONFIRM_SAMPLES) - 1);
        assert_eq!(sm.drive(), Drive::Coast);
        assert!(sm.is_locked());
    }

    #[test]
    fn lock_faults_on_timeout_over_current_and_zero() {
        let mut sm = BrakeSm::new();
        sm.command(BrakeCommand::Lock, Ticks::ZERO).unwrap();
        let (t, e) = run(&mut sm, 0, 3000, |_| Some(150)).unwrap();
        assert_eq!(
            (t, e),
            (
                1500,
                BrakeEvent::Fault(BrakeFault::Timeout { peak_ma: 150 })
            )
        );
        assert_eq!(sm.drive(), Drive::Coast);
        // Latched: commands refused until clear.
        assert!(sm
            .command(BrakeCommand::Release, Ticks::from_ms(3000))
            .is_err());
        sm.clear();
        assert_eq!(sm.state(), BrakeState::Unknown);

        sm.command(BrakeCommand::Lock, Ticks::from_ms(4000))
            .unwrap();
        let (t, e) = run(&mut sm, 4000, 3000, |t| {
            Some(if t < 100 { 200 } else { 1600 })
        })
        .unwrap();
        assert_eq!(
            (t, e),
            (100, BrakeEvent::Fault(BrakeFault::OverCurrent { ma: 1600 }))
        );

        sm.clear();
        sm.command(BrakeCommand::Lock, Ticks::from_ms(8000))
            .unwrap();
        let (t, e) = run(&mut sm, 8000, 3000, |_| Some(0)).unwrap();
        // Blanking 30 ms + 100 ms of zero.
        assert_eq!((t, e), (130, BrakeEvent::Fault(BrakeFault::ZeroCurrent)));

        sm.clear();
        sm.command(BrakeCommand::Lock, Ticks::from_ms(9000))
            .unwrap();
        let (_, e) = run(&mut sm, 9000, 3000, |_| None).unwrap();
        assert_eq!(e, BrakeEvent::Fault(BrakeFault::Sense));
    }

    /// A unit fully released at `t = 1000` ms.
    fn released_sm() -> BrakeSm {
        let mut sm = BrakeSm::new();
        sm.command(BrakeCommand::Release, Ticks::ZERO).unwrap();
        let (t, e) = run(&mut sm, 0, 3000, |t| Some(if t < 1000 { 120 } else { 0 })).unwrap();
        assert_eq!((t, e), (1000, BrakeEvent::Released));
        sm
    }

    /// Issue 10 #1: 200 ms of travel from released, one 1 ms 700 mA spike
    /// 60 ms in: not a lock; the real contact is.
    #[test]
    fn a_one_ms_spike_during_travel_is_not_a_lock() {
        let mut sm = released_sm();
        sm.command(BrakeCommand::Lock, Ticks::from_ms(1000))
            .unwrap();
        let (t, e) = run(&mut sm, 1000, 2000, |t| {
            Some(match t {
                0..=10 => 1000,
                60 => 700,
                11..=199 => 150,
                _ => 1000,
            })
        })
        .unwrap();
        assert_eq!(e, BrakeEvent::Locked);
        assert_eq!(t, 200 + u64::from(LOCK_CONFIRM_SAMPLES) - 1);
        // A longer excursion over the threshold before the shoes can be
        // there (under min_travel_ms from released) is a sense fault.
        let mut sm = released_sm();
        sm.command(BrakeCommand::Lock, Ticks::from_ms(1000))
            .unwrap();
        let (t, e) = run(&mut sm, 1000, 2000, |t| {
            Some(if (60..70).contains(&t) { 700 } else { 150 })
        })
        .unwrap();
        assert_eq!(
            (t, e),
            (
                62,
                BrakeEvent::Fault(BrakeFault::SenseImplausible { ma: 700 })
            )
        );
        assert_eq!(sm.drive(), Drive::Coast);
    }

    /// Issue 10 #1: a sense amplifier stuck mid-scale is detected, whether
    /// above the threshold (too early to be a lock; current with the bridge
    /// off) or below it (current with the bridge off).
    #[test]
    fn a_sense_amplifier_stuck_mid_scale_is_detected() {
        let stuck = |_| Some(800);
        // From released: the threshold "holds" right after blanking.
        let mut sm = released_sm();
        sm.command(BrakeCommand::Lock, Ticks::from_ms(1000))
            .unwrap();
        let (t, e) = run(&mut sm, 1000, 2000, stuck).unwrap();
        assert_eq!(
            (t, e),
            (
                32,
                BrakeEvent::Fault(BrakeFault::SenseImplausible { ma: 800 })
            )
        );
        // From unknown (power-up: may already be locked) it looks locked,
        // but the current does not drop once the bridge is off.
        let mut sm = BrakeSm::new();
        sm.command(BrakeCommand::Lock, Ticks::ZERO).unwrap();
        assert_eq!(run(&mut sm, 0, 100, stuck), Some((32, BrakeEvent::Locked)));
        let (t, e) = run(&mut sm, 33, 100, stuck).unwrap();
        assert_eq!(
            (t, e),
            (
                u64::from(IDLE_CONFIRM_SAMPLES) - 1,
                BrakeEvent::Fault(BrakeFault::SenseStuck { ma: 800 })
            )
        );
        // Stuck below the threshold: seen while idle.
        let mut sm = released_sm();
        let (_, e) = run(&mut sm, 1001, 100, |_| Some(400)).unwrap();
        assert_eq!(e, BrakeEvent::Fault(BrakeFault::SenseStuck { ma: 400 }));
        // Noise while idle is fine.
        let mut sm = released_sm();
        assert_eq!(run(&mut sm, 1001, 100, |t| Some((t % 20) as u16)), None);
    }

    /// A lock that interrupts a release half way needs half the minimum
    /// travel; one from unknown none (it may already be on the drum).
    #[test]
    fn the_minimum_travel_follows_how_much_release_lies_behind() {
        let at_threshold = |t: u64| Some(if t < 45 { 150 } else { 800 });
        let half = u64::from(CFG.brake_timing.min_travel_ms) / 2;
        for (confirm_at, locked) in [(half - 1, false), (half, true)] {
            let mut sm = BrakeSm::new();
            sm.command(BrakeCommand::Release, Ticks::ZERO).unwrap();
            let release_ms = u64::from(CFG.brake_timing.release_ms);
            assert_eq!(run(&mut sm, 0, release_ms / 2 - 1, |_| Some(120)), None);
            sm.command(BrakeCommand::Lock, Ticks::from_ms(release_ms / 2))
                .unwrap();
            let first = confirm_at + 1 - u64::from(LOCK_CONFIRM_SAMPLES);
            let (t, e) = run(&mut sm, release_ms / 2, 500, |t| {
                Some(if t < first { 150 } else { 800 })
            })
            .unwrap();
            assert_eq!(t, confirm_at);
            assert_eq!(e == BrakeEvent::Locked, locked, "{e:?} at {t}");
        }
        let mut sm = BrakeSm::new();
        sm.command(BrakeCommand::Lock, Ticks::ZERO).unwrap();
        assert_eq!(
            run(&mut sm, 0, 500, at_threshold),
            Some((47, BrakeEvent::Locked))
        );
    }

    #[test]
    fn over_current_is_independent_of_the_threshold() {
        // A short during the inrush blanking: twice the limit faults.
        let mut sm = BrakeSm::new();
        sm.command(BrakeCommand::Lock, Ticks::ZERO).unwrap();
        let (t, e) = run(&mut sm, 0, 100, |t| Some(if t < 5 { 1000 } else { 3000 })).unwrap();
        assert_eq!(
            (t, e),
            (5, BrakeEvent::Fault(BrakeFault::OverCurrent { ma: 3000 }))
        );
        // While releasing (no threshold involved at all).
        let mut sm = BrakeSm::new();
        sm.command(BrakeCommand::Release, Ticks::ZERO).unwrap();
        let (t, e) = run(&mut sm, 0, 2000, |t| Some(if t < 400 { 150 } else { 1500 })).unwrap();
        assert_eq!(
            (t, e),
            (400, BrakeEvent::Fault(BrakeFault::OverCurrent { ma: 1500 }))
        );
        // An over-current sample in the middle of confirming a lock.
        let mut sm = BrakeSm::new();
        sm.command(BrakeCommand::Lock, Ticks::ZERO).unwrap();
        let (t, e) = run(&mut sm, 0, 100, |t| Some(if t == 31 { 1600 } else { 700 })).unwrap();
        assert_eq!(
            (t, e),
            (31, BrakeEvent::Fault(BrakeFault::OverCurrent { ma: 1600 }))
        );
    }

    #[test]
    fn release_runs_for_release_time() {
        let mut sm = BrakeSm::new();
        sm.command(BrakeCommand::Release, Ticks::ZERO).unwrap();
        assert_eq!(sm.drive(), Drive::Reverse);
        let (t, e) = run(&mut sm, 0, 3000, |_| Some(120)).unwrap();
        assert_eq!((t, e), (1000, BrakeEvent::Released));
        assert_eq!(sm.drive(), Drive::Coast);
        // Repeating is a no-op; an open lead during release faults.
        sm.command(BrakeCommand::Release, Ticks::from_ms(2000))
            .unwrap();
        assert!(sm.is_released());
        sm.command(BrakeCommand::Lock, Ticks::from_ms(2000))
            .unwrap();
        sm.command(BrakeCommand::Release, Ticks::from_ms(2001))
            .unwrap();
        let (_, e) = run(&mut sm, 2001, 3000, |_| Some(0)).unwrap();
        assert_eq!(e, BrakeEvent::Fault(BrakeFault::ZeroCurrent));
    }

    #[test]
    fn calibration_derives_threshold_between_running_and_peak() {
        let mut sm = BrakeSm::new();
        sm.command(BrakeCommand::Calibrate, Ticks::ZERO).unwrap();
        let (_, e) = run(&mut sm, 0, 3000, locking_curve).unwrap();
        match e {
            BrakeEvent::Calibrated {
                threshold_ma,
                peak_ma,
                running_ma,
            } => {
                assert_eq!(running_ma, 150);
                assert_eq!(peak_ma, 1050);
                assert!(threshold_ma > running_ma && threshold_ma < peak_ma);
                assert_eq!(threshold_ma, 150 + 225 * 3);
            }
            other => panic!("expected Calibrated, got {other:?}"),
        }
        assert!(sm.is_locked());
        // Flat current: no peak -> fault.
        let mut sm = BrakeSm::new();
        sm.command(BrakeCommand::Calibrate, Ticks::ZERO).unwrap();
        let (_, e) = run(&mut sm, 0, 3000, |_| Some(150)).unwrap();
        assert_eq!(
            e,
            BrakeEvent::Fault(BrakeFault::Calibration {
                running_ma: 150,
                peak_ma: 150
            })
        );
    }

    #[test]
    fn pin_hbridge_never_drives_both_sides() {
        use embedded_hal_mock::eh1::digital::{Mock, State, Transaction as T};
        let mut a = Mock::new(&[T::set(State::High), T::set(State::Low), T::set(State::Low)]);
        let mut b = Mock::new(&[T::set(State::Low), T::set(State::High), T::set(State::Low)]);
        {
            let mut h = PinHBridge::new(a.clone(), b.clone());
            h.forward().unwrap();
            h.reverse().unwrap();
            h.coast().unwrap();
        }
        a.done();
        b.done();
    }
}
