//! Emulated I2C bus: the master core's `embedded_hal::i2c::I2c` on one side,
//! byte-level target event handlers (the joint cores') on the other.
//!
//! Semantics follow embedded-hal 1.0 `I2c::transaction`: consecutive
//! operations of one direction form one segment; a direction change is a
//! repeated START with the address again; the transaction ends with STOP.
//! Several targets may match one address (general call `0x00` reaches every
//! target that accepts it, a duplicated address is two targets): an ACK from
//! any of them is an ACK, and read bytes are the wired-AND of what each drives.

mod bus;
mod faults;
pub mod timing;

pub use bus::{BusError, BusStats, EmulatedBus, I2cTarget, LogEntry, LoggedSegment};
pub use faults::{BusFaults, SilentTarget};
pub use timing::{ProtocolTiming, Segment, TxShape, Um10204Timing, WireTiming};

/// The general-call address (I2C spec; also `navi_protocol::i2c::GENERAL_CALL_ADDR`).
pub const GENERAL_CALL_ADDR: u8 = 0x00;
