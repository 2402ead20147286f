//! Host-in-the-loop emulator of the Navi-Robot: the real joint and master
//! firmware cores, compiled for the host, on emulated hardware, with the
//! master's USB link served on a pseudo-terminal so any serial client talks
//! to it as to the real arm.
//!
//! Layers, bottom up (each usable alone, each with its own tests):
//! - [`i2c`]: an emulated I2C bus implementing `embedded_hal::i2c::I2c` for
//!   the master core and driving targets byte by byte through
//!   [`i2c::I2cTarget`] (address match incl. general call, ACK/NAK, repeated
//!   START, STOP, clock stretching), advancing emulated time by a wire-time
//!   model (the protocol crate's, via [`i2c::ProtocolTiming`]), with a
//!   transaction log and seeded faults (bit errors, NAKs, silent targets).
//! - [`physics`]: one joint's deterministic physics at a fixed step: stepper
//!   driver + reducer, load torque and missed steps, clutch and brake units
//!   with their DC motors (Fig. 21 current shape), a scripted hand, the
//!   16-bit encoder; firmware-facing emulated pins, encoder `SpiDevice` and
//!   current sense.
//! - [`pty`]: the pseudo-terminal bridge with link faults (garbage, drops,
//!   disappearance).
//! - [`arm`]: the loop tying N joints, the master and the pty together, in
//!   real time or as fast as possible; [`arm::EmulatedArm`] uses the real
//!   cores (feature `cores`, default).
//!
//! Determinism: everything random comes from [`rng::Rng64`] streams forked
//! from the one seed in [`arm::ArmConfig`]; time is emulated nanoseconds and
//! advances only by fixed steps and bus wire time, so a run with the same
//! seed and the same host bytes at the same emulated times is identical.
//!
//! # Example
//! ```
//! # #[cfg(feature = "cores")] {
//! use navi_hil::arm::{ArmConfig, Clock, EmulatedArm};
//! use std::time::Duration;
//!
//! let mut arm = EmulatedArm::new(ArmConfig {
//!     joints: 6,
//!     seed: 1,
//!     clock: Clock::AsFastAsPossible,
//!     ..ArmConfig::default()
//! })
//! .expect("valid arm");
//! arm.run_for(Duration::from_millis(20)).expect("runs");
//! // The master discovered its joints and runs full-state cycles: a LATCH
//! // general call, then one read per joint.
//! let latches = arm.bus().log().iter().filter(|t| t.address == 0x00).count();
//! assert!(latches > 10);
//! // Serving it for a serial client: `let pty = arm.serve_pty()?;` then
//! // open `pty.path`, and keep calling `arm.run_for(..)` (or `arm.spawn()`).
//! # }
//! ```
//!
//! Not modelled: electrical bus effects beyond bit errors (arbitration,
//! glitches shorter than a bit), joint inertia and dynamics (the joint is
//! kinematic: it follows the rotor or the hand), gravity moving a free joint
//! (a free joint without a hand stays put: a person is holding the arm),
//! USB enumeration and CDC line settings (the pty is byte-transparent).

pub mod arm;
pub mod i2c;
pub mod physics;
pub mod pty;
pub mod rng;
