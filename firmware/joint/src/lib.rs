//! Joint-controller firmware core of the Navi-Robot: the logic every joint
//! MCU runs, `no_std`, heap-free and generic over `embedded-hal` 1.0.
//!
//! One joint has a stepper (STEP/DIR/ENABLE driver) coupled to the shaft by
//! a clutch, a 16-bit absolute encoder on the shaft and a brake holding the
//! shaft to the frame; clutch and brake are identical self-locking drum
//! brakes moved by small DC motors and controlled by their current
//! (`shared/spec/hardware.md`). The layers, bottom up:
//!
//! - [`encoder`]: SPI wire format, parity/status bits, stuck-line check,
//!   counts <-> angle, implausible-jump check scaled to the sample interval;
//! - [`ramp`]: trapezoidal profile planner that arrives exactly at the
//!   requested time (or rejects with the minimum feasible time) and the
//!   integer-only step generator the timer ISR runs;
//! - [`step`]: the lock-free hand-off between the controller and the step
//!   interrupt (which owns the generator and the STEP pin on the board), and
//!   late-tick detection (StepLate);
//! - [`brake`]: the current-threshold state machine of one brake unit
//!   (lock, release, calibrate, faults) and the `HBridge`/`CurrentSense`
//!   traits;
//! - [`i2c`]: the byte-level I2C target (frames of `navi_protocol::i2c`);
//! - [`controller`]: [`JointController`], the supervisor owning all of it:
//!   modes and brake sequencing, moves, following error, wrong direction
//!   and residual correction, hold supervision, watchdog, latched faults
//!   and their safe states, READ_STATUS, counters;
//! - [`config`]: [`JointConfig`], every tunable with its default in one
//!   place (what CONFIGURE edits); [`time`]: [`Ticks`], time passed in.
//!
//! Time is never read from a clock: `poll(now)` and `i2c_stop(now)` get it,
//! `step_tick()` is called at the fixed [`config::STEP_TICK_HZ`] (100 kHz).
//!
//! ```
//! use navi_joint::ramp::{plan, MotionLimits, StepGen, StepOutput};
//! use navi_joint::config::JointConfig;
//!
//! let cfg = JointConfig::DEFAULT;
//! let limits = MotionLimits {
//!     max_speed_usteps_per_s: cfg.max_speed_usteps_per_s(),
//!     max_accel_usteps_per_s2: cfg.max_accel_usteps_per_s2(),
//! };
//! // 1820 counts (10 deg) = 4444 microsteps, in exactly 2 s.
//! let profile = plan(4444, 2000, &limits).unwrap();
//! let mut gen = StepGen::new();
//! gen.start(&profile);
//! let (mut steps, mut last_step_tick) = (0, 0);
//! for tick in 1..=profile.total_ticks + 1 {
//!     if gen.step_tick() == StepOutput::StepHigh {
//!         steps += 1;
//!         last_step_tick = tick;
//!     }
//! }
//! assert_eq!(steps, 4444);
//! assert_eq!(last_step_tick, 200_000); // 2 s at 100 kHz, to the tick
//! ```
//!
//! Features: `defmt` (state transitions logged, `defmt::Format` on the
//! types), `std` (off by default; nothing needs it).
#![cfg_attr(not(test), no_std)]
#![warn(missing_docs)]

mod log;

pub mod brake;
pub mod config;
pub mod controller;
pub mod encoder;
pub mod i2c;
pub mod ramp;
pub mod step;
pub mod time;

pub use config::JointConfig;
pub use controller::{JointController, JointHardware};
pub use ramp::StepOutput;
pub use time::Ticks;
