//! Ramp planner and step generator.
//!
//! # Planner (runs in `poll`/PREPARE_MOVE context, may divide)
//! A trapezoidal velocity profile over exactly `N = T * STEP_TICK_HZ` ticks:
//! constant acceleration for `n1` ticks, cruise for `N - 2 n1`, constant
//! deceleration for `n1`. Distance `D = a n1 (N - n1)` (ticks as time unit),
//! so for a given `n1` the acceleration follows. Feasible `n1` satisfy both
//! limits:
//! - speed: `D / (N - n1) <= v_max`  ->  `n1 <= N - D / v_max`,
//! - accel: `D / (n1 (N - n1)) <= a_max`  ->  `n1 (N - n1) >= D / a_max`,
//!
//! plus `n1 <= N / 2`. The planner takes `n1 = N / 3` (the classic third
//! accelerate / cruise / decelerate, smooth on the mechanics) clamped into
//! the feasible interval; an empty interval is rejected with the smallest
//! feasible duration (found by bisection over whole milliseconds, the unit
//! PREPARE_MOVE carries).
//!
//! # Step generator (runs in the timer ISR at `STEP_TICK_HZ`, no division)
//! Position `p` and velocity `v` in unsigned fixed point with
//! [`FRAC_BITS`] fraction bits (microsteps, microsteps/tick). Per tick:
//! `p += v + a/2; v += a` with `a` = `+2h`, `0`, `-2h`: this samples the
//! continuous trapezoid exactly at tick boundaries, so after `N` ticks
//! `p = r + 2 h n1 (N - n1)`. The planner rounds `h` down and puts the
//! rounding remainder `r` (< 1 microstep, because `2 n1 (N - n1) < 2^45`) in
//! the initial phase, so `p` lands exactly on `D` at tick `N`: the last STEP
//! edge of every joint falls on tick `N` of its profile, and all joints
//! started by one START arrive together to the tick (10 us), well within
//! one step period. A STEP pulse is emitted whenever `floor(p)` passes the
//! count of steps emitted; the speed limit `v <= 1/2 microstep/tick`
//! guarantees crossings are at least two ticks apart (one tick high, one
//! low).

use crate::config::STEP_TICK_HZ;

// The ISR half's hand-off (`crate::step`) is re-exported beside the
// generator it runs, so `navi_joint::ramp::step` keeps working.
pub use crate::step;

/// Fraction bits of the fixed-point position/velocity.
pub const FRAC_BITS: u32 = 45;
/// Largest move distance the fixed-point format holds (2^18 microsteps,
/// more than one joint revolution at the default 160 000).
pub const MAX_DISTANCE_USTEPS: u32 = 1 << 18;
/// Longest duration PREPARE_MOVE can carry; the format is sized for it
/// (`N^2 / 2 < 2^45` for `N <= 6.5536e6` ticks).
pub const MAX_DURATION_MS: u16 = u16::MAX;

const ONE: u64 = 1 << FRAC_BITS;

/// Why a move cannot be planned.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum PlanError {
    /// Not possible in the requested time within the speed and acceleration
    /// limits; `min_duration_ms` is the shortest duration that is.
    TooFast {
        /// Requested duration.
        duration_ms: u16,
        /// Shortest feasible duration.
        min_duration_ms: u16,
    },
    /// Distance beyond what one move may cover.
    TooFar {
        /// Requested distance.
        distance_usteps: u32,
        /// Limit.
        max_usteps: u32,
    },
    /// Not possible in any duration PREPARE_MOVE can carry.
    Impossible,
}

impl core::fmt::Display for PlanError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match *self {
            PlanError::TooFast {
                duration_ms,
                min_duration_ms,
            } => write!(
                f,
                "move infeasible in {duration_ms} ms within limits; needs at least {min_duration_ms} ms"
            ),
            PlanError::TooFar {
                distance_usteps,
                max_usteps,
            } => write!(
                f,
                "move of {distance_usteps} microsteps exceeds {max_usteps}"
            ),
            PlanError::Impossible => write!(f, "move infeasible in any duration"),
        }
    }
}

/// Speed and acceleration limits in microstep units.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct MotionLimits {
    /// Speed limit (at most `STEP_TICK_HZ / 2`).
    pub max_speed_usteps_per_s: u32,
    /// Acceleration limit.
    pub max_accel_usteps_per_s2: u32,
}

/// A planned profile: everything the ISR needs, precomputed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Profile {
    /// Distance (magnitude; direction is the caller's).
    pub distance_usteps: u32,
    /// Total ticks `N`.
    pub total_ticks: u32,
    /// Acceleration (= deceleration) ticks `n1`.
    pub accel_ticks: u32,
    /// Half the per-tick velocity increment, fixed point.
    pub half_accel: u64,
    /// Initial fractional position (rounding remainder), fixed point, < 1.
    pub start_phase: u64,
}

impl Profile {
    /// Peak speed in microsteps/s (for checks and reports).
    pub fn peak_speed_usteps_per_s(&self) -> u64 {
        ((2 * self.half_accel as u128 * self.accel_ticks as u128 * STEP_TICK_HZ as u128)
            >> FRAC_BITS) as u64
    }

    /// Acceleration in microsteps/s^2, rounded up.
    pub fn accel_usteps_per_s2(&self) -> u64 {
        let r2 = STEP_TICK_HZ as u128 * STEP_TICK_HZ as u128;
        ((2 * self.half_accel as u128 * r2).div_ceil(ONE as u128)) as u64
    }
}

/// Ticks in `ms` milliseconds.
pub const fn ms_to_ticks(ms: u16) -> u64 {
    ms as u64 * STEP_TICK_HZ as u64 / 1000
}

fn isqrt(x: u64) -> u64 {
    if x < 2 {
        return x;
    }
    // Newton's method from an over-estimate 2^ceil(bits/2): decreases
    // monotonically to floor(sqrt(x)); about 6 iterations for 64 bits.
    let bits = 64 - x.leading_zeros();
    let mut r = 1u64 << bits.div_ceil(2);
    loop {
        let next = (r + x / r) / 2;
        if next >= r {
            return r;
        }
        r = next;
    }
}

/// The feasible accel-tick interval `[lo, hi]` for `d` microsteps in `n`
/// ticks, or `None`.
fn accel_interval(d: u64, n: u64, lim: &MotionLimits) -> Option<(u64, u64)> {
    let r = STEP_TICK_HZ as u64;
    let vmax = lim.max_speed_usteps_per_s.max(1) as u64;
    let amax = lim.max_accel_usteps_per_s2.max(1) as u64;
    // Speed: d * r <= vmax * (n - n1).
    let cruise_min = (d * r).div_ceil(vmax);
    if cruise_min > n {
        return None;
    }
    let hi = (n / 2).min(n - cruise_min);
    // Accel: n1 (n - n1) >= q.
    let q = (d * r * r).div_ceil(amax);
    let disc = (n * n).checked_sub(4 * q)?;
    let mut lo = (n - isqrt(disc)) / 2;
    while lo <= hi && lo * (n - lo) < q {
        lo += 1;
    }
    while lo > 1 && (lo - 1) * (n - lo + 1) >= q {
        lo -= 1;
    }
    let lo = lo.max(1);
    (lo <= hi).then_some((lo, hi))
}

fn feasible(d: u64, ms: u16, lim: &MotionLimits) -> bool {
    d == 0 || accel_interval(d, ms_to_ticks(ms), lim).is_some()
}

/// Shortest whole-millisecond duration for `distance_usteps`, if any.
pub fn min_duration_ms(distance_usteps: u32, lim: &MotionLimits) -> Option<u16> {
    let d = distance_usteps as u64;
    if !feasible(d, MAX_DURATION_MS, lim) {
        return None;
    }
    let (mut lo, mut hi) = (0u16, MAX_DURATION_MS);
    // Invariant: hi feasible, lo infeasible (or 0 with d > 0).
    if d == 0 {
        return Some(0);
    }
    while hi - lo > 1 {
        let mid = lo + (hi - lo) / 2;
        if feasible(d, mid, lim) {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    Some(hi)
}

/// Plans `distance_usteps` in exactly `duration_ms`.
pub fn plan(
    distance_usteps: u32,
    duration_ms: u16,
    lim: &MotionLimits,
) -> Result<Profile, PlanError> {
    if distance_usteps > MAX_DISTANCE_USTEPS {
        return Err(PlanError::TooFar {
            distance_usteps,
            max_usteps: MAX_DISTANCE_USTEPS,
        });
    }
    let d = distance_usteps as u64;
    let n = ms_to_ticks(duration_ms);
    if d == 0 {
        return Ok(Profile {
            distance_usteps,
            total_ticks: n as u32,
            accel_ticks: 0,
            half_accel: 0,
            start_phase: 0,
        });
    }
    let Some((lo, hi)) = accel_interval(d, n, lim) else {
        return Err(match min_duration_ms(distance_usteps, lim) {
            Some(min_duration_ms) => PlanError::TooFast {
                duration_ms,
                min_duration_ms,
            },
            None => PlanError::Impossible,
        });
    };
    let n1 = (n / 3).clamp(lo, hi);
    let denom = 2 * n1 * (n - n1); // < 2^45 by MAX_DURATION_MS
    let target = d << FRAC_BITS;
    let half_accel = target / denom;
    let start_phase = target - half_accel * denom;
    Ok(Profile {
        distance_usteps,
        total_ticks: n as u32,
        accel_ticks: n1 as u32,
        half_accel,
        start_phase,
    })
}

/// Plans the fastest move for `distance_usteps` (residual corrections).
pub fn plan_fastest(distance_usteps: u32, lim: &MotionLimits) -> Result<Profile, PlanError> {
    let ms = min_duration_ms(distance_usteps, lim).ok_or(PlanError::Impossible)?;
    plan(distance_usteps, ms, lim)
}

/// Half velocity increment per tick for a controlled stop at `a_max`.
pub fn stop_half_accel(lim: &MotionLimits) -> u64 {
    let r2 = STEP_TICK_HZ as u128 * STEP_TICK_HZ as u128;
    (((lim.max_accel_usteps_per_s2 as u128) << FRAC_BITS) / (2 * r2)).max(1) as u64
}

/// What the ISR does with the STEP pin this tick.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum StepOutput {
    /// No profile running; STEP stays low.
    Idle,
    /// Profile running, no pin change.
    Hold,
    /// Raise STEP: one microstep in the current DIR.
    StepHigh,
    /// Lower STEP (end of the one-tick pulse).
    StepLow,
    /// The profile finished this tick (STEP low). Reported exactly once.
    Done,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
enum Phase {
    Idle,
    Accel,
    Cruise,
    Decel,
    Stopping,
    /// Motion over; waiting for the last pulse to end.
    Ending,
}

/// The ISR half: runs a [`Profile`] one tick at a time.
#[derive(Clone, Copy, Debug)]
pub struct StepGen {
    phase: Phase,
    tick: u32,
    total_ticks: u32,
    decel_from: u32,
    accel_ticks: u32,
    half_accel: u64,
    stop_half_accel: u64,
    v: u64,
    p: u64,
    max_steps: u32,
    steps_done: u32,
    step_high: bool,
}

impl Default for StepGen {
    fn default() -> Self {
        Self::new()
    }
}

impl StepGen {
    /// An idle generator.
    pub const fn new() -> Self {
        StepGen {
            phase: Phase::Idle,
            tick: 0,
            total_ticks: 0,
            decel_from: 0,
            accel_ticks: 0,
            half_accel: 0,
            stop_half_accel: 0,
            v: 0,
            p: 0,
            max_steps: 0,
            steps_done: 0,
            step_high: false,
        }
    }

    /// Arms `profile`; the first tick is the next `step_tick` call.
    pub fn start(&mut self, profile: &Profile) {
        let n = profile.total_ticks;
        let n1 = profile.accel_ticks;
        *self = StepGen {
            phase: if n == 0 {
                Phase::Ending
            } else if n1 == 0 {
                Phase::Cruise
            } else {
                Phase::Accel
            },
            tick: 0,
            total_ticks: n,
            decel_from: n.saturating_sub(n1),
            accel_ticks: n1,
            half_accel: profile.half_accel,
            stop_half_accel: profile.half_accel,
            v: 0,
            p: profile.start_phase,
            max_steps: profile.distance_usteps,
            steps_done: 0,
            step_high: false,
        };
    }

    /// Controlled stop: decelerate at `half_accel` (from [`stop_half_accel`])
    /// or the profile's own deceleration, whichever is stronger.
    pub fn stop(&mut self, half_accel: u64) {
        if matches!(self.phase, Phase::Accel | Phase::Cruise | Phase::Decel) {
            self.stop_half_accel = self.half_accel.max(half_accel).max(1);
            self.phase = Phase::Stopping;
        }
    }

    /// Stop at once: no further steps (ESTOP, faults).
    pub fn abort(&mut self) {
        if self.phase != Phase::Idle {
            self.phase = Phase::Ending;
            self.max_steps = self.steps_done;
        }
    }

    /// True while a profile (or its last pulse) is running.
    pub fn is_running(&self) -> bool {
        self.phase != Phase::Idle
    }

    /// Microsteps emitted since `start` (magnitude).
    pub fn steps_done(&self) -> u32 {
        self.steps_done
    }

    /// Ticks elapsed since `start`.
    pub fn ticks_elapsed(&self) -> u32 {
        self.tick
    }

    /// One timer tick. Additions, compares and shifts only.
    #[inline]
    pub fn step_tick(&mut self) -> StepOutput {
        match self.phase {
            Phase::Idle => return StepOutput::Idle,
            Phase::Accel => {
                self.tick += 1;
                self.p += self.v + self.half_accel;
                self.v += 2 * self.half_accel;
                if self.tick >= self.accel_ticks {
                    self.phase = if self.tick >= self.decel_from {
                        Phase::Decel
                    } else {
                        Phase::Cruise
                    };
                }
            }
            Phase::Cruise => {
                self.tick += 1;
                self.p += self.v;
                if self.tick >= self.decel_from {
                    self.phase = if self.accel_ticks == 0 {
                        Phase::Ending
                    } else {
                        Phase::Decel
                    };
                }
            }
            Phase::Decel => {
                self.tick += 1;
                // v >= 2h until the last decel tick, by construction.
                self.p += self.v.saturating_sub(self.half_accel);
                self.v = self.v.saturating_sub(2 * self.half_accel);
                if self.tick >= self.total_ticks {
                    self.phase = Phase::Ending;
                }
            }
            Phase::Stopping => {
                self.tick += 1;
                let hs = self.stop_half_accel;
                if self.v > 2 * hs {
                    self.p += self.v - hs;
                    self.v -= 2 * hs;
                } else {
                    self.p += self.v >> 1;
                    self.v = 0;
                    self.phase = Phase::Ending;
                }
            }
            Phase::Ending => {}
        }
        let due = ((self.p >> FRAC_BITS) as u32).min(self.max_steps);
        if self.step_high {
            self.step_high = false;
            if self.phase == Phase::Ending && self.steps_done >= due {
                self.phase = Phase::Idle;
                return StepOutput::Done;
            }
            return StepOutput::StepLow;
        }
        if self.steps_done < due {
            self.steps_done += 1;
            self.step_high = true;
            return StepOutput::StepHigh;
        }
        if self.phase == Phase::Ending {
            self.phase = Phase::Idle;
            return StepOutput::Done;
        }
        StepOutput::Hold
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::JointConfig;
    use proptest::prelude::*;

    fn limits() -> MotionLimits {
        let c = JointConfig::DEFAULT;
        MotionLimits {
            max_speed_usteps_per_s: c.max_speed_usteps_per_s(),
            max_accel_usteps_per_s2: c.max_accel_usteps_per_s2(),
        }
    }

    /// Runs a profile to completion; returns (tick of each StepHigh, tick of Done).
    fn run(p: &Profile) -> (Vec<u32>, u32) {
        let mut g = StepGen::new();
        g.start(p);
        let mut steps = Vec::new();
        let mut last_high = None;
        for t in 1..=(p.total_ticks + 3) {
            match g.step_tick() {
                StepOutput::StepHigh => {
                    if let Some(h) = last_high {
                        assert!(t - h >= 2, "steps {h} and {t} too close");
                    }
                    last_high = Some(t);
                    steps.push(t);
                }
                StepOutput::Done => return (steps, t),
                StepOutput::Idle => panic!("idle before done"),
                _ => {}
            }
        }
        panic!("profile never finished");
    }

    #[test]
    fn arrives_exactly_at_t_to_the_step() {
        let lim = limits();
        // 10 deg = 1820 counts = 4444 usteps in 2 s.
        let p = plan(4444, 2000, &lim).unwrap();
        assert_eq!(p.total_ticks, 200_000);
        let (steps, done) = run(&p);
        assert_eq!(steps.len(), 4444);
        assert_eq!(*steps.last().unwrap(), 200_000, "last edge on tick N");
        assert_eq!(done, 200_001, "pulse ends one tick later");
    }

    #[test]
    fn zero_distance_takes_t_and_no_steps() {
        let p = plan(0, 10, &limits()).unwrap();
        let (steps, done) = run(&p);
        assert!(steps.is_empty());
        assert_eq!(done, 1000);
    }

    #[test]
    fn infeasible_reports_min_time_and_min_is_feasible() {
        let lim = limits();
        // 13333 usteps/s max: 20000 usteps need > 1.5 s.
        match plan(20_000, 1000, &lim) {
            Err(PlanError::TooFast {
                duration_ms: 1000,
                min_duration_ms,
            }) => {
                assert!(plan(20_000, min_duration_ms, &lim).is_ok());
                assert!(plan(20_000, min_duration_ms - 1, &lim).is_err());
                // Continuous bound: d/v + v/a.
                let v = lim.max_speed_usteps_per_s as f64;
                let a = lim.max_accel_usteps_per_s2 as f64;
                let t = 20_000.0 / v + v / a;
                assert!((min_duration_ms as f64 - t * 1000.0).abs() < 5.0);
            }
            other => panic!("expected TooFast, got {other:?}"),
        }
        assert_eq!(
            plan(MAX_DISTANCE_USTEPS + 1, 60_000, &lim),
            Err(PlanError::TooFar {
                distance_usteps: MAX_DISTANCE_USTEPS + 1,
                max_usteps: MAX_DISTANCE_USTEPS
            })
        );
        assert!(matches!(plan(1, 0, &lim), Err(PlanError::TooFast { .. })));
    }

    #[test]
    fn controlled_stop_decelerates_and_ends() {
        let lim = limits();
        let p = plan(8000, 2000, &lim).unwrap();
        let mut g = StepGen::new();
        g.start(&p);
        for _ in 0..100_000 {
            g.step_tick();
        }
        let at_stop = g.steps_done();
        g.stop(stop_half_accel(&lim));
        let mut n = 0;
        while g.step_tick() != StepOutput::Done {
            n += 1;
            assert!(n < 200_000);
        }
        let v = p.peak_speed_usteps_per_s() as f64;
        let a = lim.max_accel_usteps_per_s2 as f64;
        let braking = (g.steps_done() - at_stop) as f64;
        assert!(braking <= v * v / (2.0 * a) + 2.0, "braked {braking}");
        assert!(g.steps_done() < 8000);
        g.abort();
        assert_eq!(g.step_tick(), StepOutput::Idle);
    }

    #[test]
    fn abort_stops_stepping_at_once() {
        let p = plan(4000, 1000, &limits()).unwrap();
        let mut g = StepGen::new();
        g.start(&p);
        for _ in 0..50_000 {
            g.step_tick();
        }
        let s = g.steps_done();
        g.abort();
        let mut outs = Vec::new();
        for _ in 0..10 {
            outs.push(g.step_tick());
        }
        assert_eq!(g.steps_done(), s);
        assert!(!outs.contains(&StepOutput::StepHigh));
        assert!(outs.contains(&StepOutput::Done));
    }

    /// Runs a profile to completion without recording every step (long
    /// profiles have millions of ticks): (steps, tick of the last
    /// StepHigh, tick of Done, smallest gap between two StepHigh).
    fn run_lean(p: &Profile) -> (u32, u32, u32, u32) {
        let mut g = StepGen::new();
        g.start(p);
        let (mut steps, mut last_high, mut min_gap) = (0u32, 0u32, u32::MAX);
        for t in 1..=(p.total_ticks + 3) {
            match g.step_tick() {
                StepOutput::StepHigh => {
                    if steps > 0 {
                        min_gap = min_gap.min(t - last_high);
                    }
                    steps += 1;
                    last_high = t;
                }
                StepOutput::Done => return (steps, last_high, t, min_gap),
                StepOutput::Idle => return (steps, last_high, 0, min_gap),
                _ => {}
            }
        }
        (steps, last_high, 0, min_gap)
    }

    /// Distances over the whole range (a full revolution and beyond is
    /// 2^18 microsteps, the fixed-point format's limit) with the top of
    /// it drawn often: that is where products of distance and duration
    /// overflow first.
    fn distance() -> impl Strategy<Value = u32> {
        prop_oneof![
            0u32..=MAX_DISTANCE_USTEPS,
            (MAX_DISTANCE_USTEPS - 4096)..=MAX_DISTANCE_USTEPS,
            0u32..64,
        ]
    }

    /// Durations up to the wire's 65 535 ms, the long end drawn often.
    fn duration() -> impl Strategy<Value = u16> {
        prop_oneof![1u16..=u16::MAX, 60_000u16..=u16::MAX, 1u16..50]
    }

    /// The planner's promises for `(d, ms)`; the profile is run tick by
    /// tick when `simulate` (long profiles cost millions of ticks, so the
    /// wide property runs the short ones and the corner property below
    /// the long ones).
    fn check_plan(d: u32, ms: u16, simulate: bool) -> Result<(), TestCaseError> {
        let lim = limits();
        match plan(d, ms, &lim) {
            Ok(p) => {
                prop_assert!(p.peak_speed_usteps_per_s() <= lim.max_speed_usteps_per_s as u64);
                prop_assert!(p.accel_usteps_per_s2() <= lim.max_accel_usteps_per_s2 as u64 + 1);
                prop_assert!(p.start_phase < ONE);
                prop_assert!(2 * p.accel_ticks <= p.total_ticks);
                prop_assert_eq!(p.total_ticks as u64, ms_to_ticks(ms));
                prop_assert_eq!(p.distance_usteps, d);
                if simulate {
                    let (steps, last_high, done, min_gap) = run_lean(&p);
                    prop_assert_eq!(steps, d);
                    if d > 0 {
                        prop_assert_eq!(last_high, p.total_ticks);
                    }
                    prop_assert!(min_gap >= 2, "steps {} ticks apart", min_gap);
                    prop_assert!(done > 0 && done <= p.total_ticks + 2);
                }
            }
            Err(PlanError::TooFast {
                min_duration_ms, ..
            }) => {
                prop_assert!(min_duration_ms > ms);
                prop_assert!(plan(d, min_duration_ms, &lim).is_ok());
            }
            Err(e) => prop_assert!(false, "unexpected {e:?}"),
        }
        Ok(())
    }

    /// Profiles up to this many ticks (3 s) are simulated in the wide
    /// property.
    const SIMULATE_TICKS: u64 = 300_000;

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(512))]
        /// The whole input range: every case checks the plan, the short
        /// ones also run it.
        #[test]
        fn profiles_respect_limits_and_arrive(d in distance(), ms in duration()) {
            check_plan(d, ms, ms_to_ticks(ms) <= SIMULATE_TICKS)?;
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]
        /// The overflow-sensitive corner, run tick by tick: near-full-range
        /// distances over long durations (every feasible full-range move
        /// takes at least ~20 s).
        #[test]
        fn long_full_range_profiles_arrive_to_the_tick(
            d in (MAX_DISTANCE_USTEPS - 4096)..=MAX_DISTANCE_USTEPS,
            ms in 20_000u16..=u16::MAX,
        ) {
            check_plan(d, ms, true)?;
        }
    }

    #[test]
    fn the_longest_farthest_move_arrives_to_the_tick() {
        check_plan(MAX_DISTANCE_USTEPS, u16::MAX, true).unwrap();
        check_plan(MAX_DISTANCE_USTEPS, 1, true).unwrap();
        check_plan(1, u16::MAX, true).unwrap();
    }
}
