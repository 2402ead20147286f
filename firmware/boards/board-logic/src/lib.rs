//! The hardware-free logic of the Navi-Robot board images, kept apart from
//! the embassy/register code so it runs and is tested on the host:
//!
//! - [`i2c_target`]: the STM32F4 I2C (v1) target-mode interrupt driver as a
//!   state machine over a small register trait: it turns status flags into
//!   the joint core's byte-level bus events, in bus order;
//! - [`brake_lock`]: the panic path's "lock the brake by current threshold"
//!   loop over a small hardware trait (drive, wait 1 ms, read current), and
//!   the whole panic-path sequence around it (stepper holds until locked);
//! - [`i2c_recovery`]: freeing a stuck bus (9 clocks, START + STOP as the
//!   F4 BUSY-flag erratum asks) and the target's stuck-block watch;
//! - [`reset_cause`]: `RCC_CSR` reset flags to the protocol's `ResetCause`;
//! - [`estop`]: the master's hardware E-stop contact level to "pressed".
//!
//! The board crates implement the traits with `embassy_stm32::pac` register
//! access; tests implement them with fakes.
//!
//! ```
//! use board_logic::brake_lock::{lock_brake, LockHw, LockOutcome, LockParams};
//!
//! /// A brake whose current passes 800 mA after 120 ms.
//! struct Bench { ms: u16, driving: bool }
//! impl LockHw for Bench {
//!     fn drive_lock(&mut self, on: bool) { self.driving = on; }
//!     fn wait_1ms(&mut self) { self.ms += 1; }
//!     fn current_ma(&mut self) -> Option<u16> { Some(if self.ms >= 120 { 900 } else { 300 }) }
//! }
//! let params = LockParams { threshold_ma: 800, over_current_ma: 2_000, blanking_ms: 30, lock_timeout_ms: 1_500 };
//! let mut bench = Bench { ms: 0, driving: false };
//! assert_eq!(lock_brake(&params, &mut bench), LockOutcome::Locked { after_ms: 120, current_ma: 900 });
//! assert!(!bench.driving); // the motor is off again: the brake is self-locking
//! ```
#![no_std]

pub mod brake_lock;
pub mod estop;
pub mod i2c_recovery;
pub mod i2c_target;
pub mod reset_cause;
