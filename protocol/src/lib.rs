//! Wire formats of the Navi-Robot: the contract between the host, the chain
//! master and the six joint controllers.
//!
//! Three layers, one module each, all `no_std` without heap:
//! - [`i2c`]: master <-> joint frames on the 400 kHz I2C bus (general calls
//!   LATCH/START/STOP/ESTOP, per-joint commands, fixed-length replies), each
//!   protected by an SMBus PEC ([`pec`]);
//! - [`link`]: host <-> master messages on USB CDC-ACM: postcard inside COBS
//!   frames with a CRC-32, a versioned header, request/reply correlation;
//! - [`timing`]: the I2C wire-time model used by the emulator and by
//!   `navi bus-budget`.
//!
//! Every decoder is total: arbitrary bytes give an error, never a panic.
//! `docs/PROTOCOL.md` holds the byte tables; [`golden`] (feature `golden`)
//! holds the vectors every crate checks against.
//!
//! ```
//! use navi_protocol::i2c::{JointCommand, LatchedReply, LatchedStatus};
//! use navi_protocol::link::{decode_frame, encode_frame, Header, HostToMaster, MAX_LINK_FRAME};
//! use navi_protocol::timing::{full_state_cycle_ns, BusTiming};
//!
//! // Master -> joint 0x21: prepare a move to 30000 counts in 1.5 s.
//! let cmd = JointCommand::PrepareMove { target_counts: 30_000, duration_ms: 1_500, move_id: 7 };
//! let frame = cmd.encode(0x21);
//! assert_eq!(JointCommand::decode(0x21, &frame), Ok(cmd));
//! assert_eq!(cmd.reply_len(), 4); // the joint answers with a CommandReply
//!
//! // Joint -> master: the latched sample of LATCH #5.
//! let reply = LatchedReply { angle_counts: 1234, status: LatchedStatus::new(5).with_encoder_ok(true) };
//! let bytes = reply.encode(0x21);
//! assert_eq!(LatchedReply::decode(0x21, &bytes), Ok(reply));
//!
//! // Host -> master over USB.
//! let mut out = [0u8; MAX_LINK_FRAME];
//! let header = Header::new(42);
//! let n = encode_frame(&header, &HostToMaster::Heartbeat, &mut out).unwrap();
//! assert_eq!(out[n - 1], 0x00); // frames end with the COBS delimiter
//! let (h, msg): (Header, HostToMaster) = decode_frame(&mut out[..n - 1]).unwrap();
//! assert_eq!((h, msg), (header, HostToMaster::Heartbeat));
//!
//! // The 6-joint full-state cycle at 400 kHz fits the 0.8 ms budget.
//! assert!(full_state_cycle_ns(6, &BusTiming::FAST) <= 800_000);
//! ```
//!
//! Features: `std` (off by default; the error types implement
//! `core::error::Error` in every build, so it only exists for dependants that
//! want to name it), `defmt` (derives `defmt::Format` on the I2C types and the
//! errors), `golden` (exports the [`golden`] vectors for other crates' tests).
#![no_std]
#![forbid(unsafe_code)]
#![warn(missing_docs)]

#[cfg(feature = "std")]
extern crate std;

/// Protocol version carried by every link header and by the I2C IDENTIFY
/// reply. Bump it on any incompatible change of either layer.
pub const PROTOCOL_VERSION: u8 = 1;
/// Joints in one arm (and the capacity of every per-joint array).
pub const MAX_JOINTS: usize = 6;
/// Counts per revolution of the 16-bit absolute joint encoder.
pub const ENCODER_COUNTS_PER_REV: u32 = 65_536;

/// Defines a closed code enum: explicit `u8` wire codes, `TryFrom<u8>`
/// (unknown code -> `FrameError::BadValue`), serde as that same `u8`.
macro_rules! code_enum {
    (
        $(#[$meta:meta])*
        pub enum $name:ident ($field:literal) {
            $( $(#[$vmeta:meta])* $variant:ident = $code:literal ),+ $(,)?
        }
    ) => {
        $(#[$meta])*
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
        #[serde(into = "u8", try_from = "u8")]
        #[cfg_attr(feature = "defmt", derive(defmt::Format))]
        pub enum $name {
            $( $(#[$vmeta])* $variant ),+
        }

        impl $name {
            /// Every value, in code order (for exhaustive tests and tables).
            pub const ALL: &'static [Self] = &[$(Self::$variant),+];

            /// The wire code.
            pub const fn code(self) -> u8 {
                match self {
                    $(Self::$variant => $code),+
                }
            }

            /// Decodes a wire code; `None` for a code this version does not define.
            pub const fn from_code(code: u8) -> ::core::option::Option<Self> {
                match code {
                    $($code => ::core::option::Option::Some(Self::$variant),)+
                    _ => ::core::option::Option::None,
                }
            }
        }

        impl From<$name> for u8 {
            fn from(value: $name) -> u8 {
                value.code()
            }
        }

        impl TryFrom<u8> for $name {
            type Error = $crate::i2c::FrameError;
            fn try_from(value: u8) -> Result<Self, Self::Error> {
                Self::from_code(value).ok_or($crate::i2c::FrameError::BadValue { field: $field, value })
            }
        }
    };
}

/// Defines an open code enum: like `code_enum!` plus an `Unknown(u8)` case so
/// a code added by a newer peer still decodes (`From<u8>` is total).
macro_rules! open_code_enum {
    (
        $(#[$meta:meta])*
        pub enum $name:ident {
            $( $(#[$vmeta:meta])* $variant:ident = $code:literal ),+ $(,)?
        }
    ) => {
        $(#[$meta])*
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
        #[serde(into = "u8", from = "u8")]
        #[cfg_attr(feature = "defmt", derive(defmt::Format))]
        #[non_exhaustive]
        pub enum $name {
            $( $(#[$vmeta])* $variant, )+
            /// A code this protocol version does not define (sent by a newer
            /// peer). Always build it through `from_code`, which never yields
            /// `Unknown` for a defined code.
            Unknown(u8),
        }

        impl $name {
            /// Every defined value, in code order.
            pub const KNOWN: &'static [Self] = &[$(Self::$variant),+];

            /// The wire code.
            pub const fn code(self) -> u8 {
                match self {
                    $(Self::$variant => $code,)+
                    Self::Unknown(code) => code,
                }
            }

            /// Decodes a wire code (total: undefined codes give `Unknown`).
            pub const fn from_code(code: u8) -> Self {
                match code {
                    $($code => Self::$variant,)+
                    other => Self::Unknown(other),
                }
            }

            /// Whether this is a code the current protocol version defines.
            pub const fn is_known(self) -> bool {
                !matches!(self, Self::Unknown(_))
            }
        }

        impl From<$name> for u8 {
            fn from(value: $name) -> u8 {
                value.code()
            }
        }

        impl From<u8> for $name {
            fn from(value: u8) -> Self {
                Self::from_code(value)
            }
        }
    };
}

pub mod i2c;
pub mod limits;
pub mod link;
pub mod pec;
pub mod timing;
pub mod usb;

mod cobs;

#[cfg(any(test, feature = "golden"))]
pub mod golden;

pub use i2c::FrameError;
pub use link::LinkError;
