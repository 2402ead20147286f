//! Bus transactions with the protocol's frames, PEC checks and bounded
//! retries, generic over `embedded_hal::i2c::I2c`.
//!
//! Retry rule: a failed attempt (NAK, bus error, bad PEC, wrong length,
//! reply to another opcode, a `Rejected { BadFrame }` reply: our write
//! arrived corrupted) is retried from the *write*, never by re-reading:
//! the joint hands out a reply once, and a second read would return the
//! latched sample, whose 4 bytes carry a valid PEC and could pass for a
//! `CommandReply`. Re-writing is safe for moves because PREPARE_MOVE and
//! START are idempotent per move id (a repeat answers `Duplicate` or is
//! ignored), and the motion code treats `Duplicate` as accepted.

use core::fmt;

use embedded_hal::i2c::{ErrorKind, I2c};
use navi_protocol::i2c::{
    CommandReply, CommandResult, FrameError, GeneralCall, JointCommand, JointReply, LatchedReply,
    RejectReason, ReplyKind, GENERAL_CALL_ADDR, MAX_FRAME_LEN,
};

/// What went wrong in one bus attempt.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[non_exhaustive]
pub enum BusFault {
    /// The address or a data byte was not acknowledged (joint absent, busy
    /// or wrong address).
    Nak,
    /// Another I2C error reported by the HAL (arbitration loss, bus error,
    /// overrun, ...).
    Hal(ErrorKind),
    /// The reply failed to decode (bad PEC, length, field value).
    Frame(FrameError),
    /// The joint received our write corrupted (its reply says
    /// `Rejected { BadFrame }`) and did not execute it.
    CorruptedWrite {
        /// The joint's `FrameError::code`.
        frame_error: u8,
    },
    /// The reply answers another command (the joint lost our write).
    WrongReply {
        /// Opcode we wrote.
        expected: u8,
        /// Opcode in the reply.
        got: u8,
    },
}

impl BusFault {
    fn from_hal<E: embedded_hal::i2c::Error>(e: E) -> Self {
        match e.kind() {
            ErrorKind::NoAcknowledge(_) => Self::Nak,
            other => Self::Hal(other),
        }
    }
}

impl fmt::Display for BusFault {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Nak => write!(f, "no acknowledge (joint absent or not answering)"),
            Self::Hal(kind) => write!(f, "I2C error: {kind}"),
            Self::Frame(e) => write!(f, "bad reply: {e}"),
            Self::CorruptedWrite { frame_error } => write!(
                f,
                "the joint received our write corrupted (frame error {frame_error})"
            ),
            Self::WrongReply { expected, got } => write!(
                f,
                "reply answers command {got:#04x}, expected {expected:#04x} (write lost)"
            ),
        }
    }
}

/// Every attempt of one transaction failed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BusFailure {
    /// 7-bit address (0 for a general call).
    pub addr: u8,
    /// Attempts made (1 + retries).
    pub attempts: u8,
    /// The last attempt's fault.
    pub last: BusFault,
}

impl fmt::Display for BusFailure {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "I2C address {:#04x}: {} attempts failed, last: {}",
            self.addr, self.attempts, self.last
        )
    }
}

impl core::error::Error for BusFailure {}

/// Counters for diagnostics (and for tests to assert that retries happened).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct BusStats {
    /// Attempts that failed and were retried or given up.
    pub failed_attempts: u32,
    /// Transactions that failed after every retry.
    pub failures: u32,
}

/// Runs `attempt` up to `1 + retries` times.
fn with_retries<T>(
    addr: u8,
    retries: u8,
    stats: &mut BusStats,
    mut attempt: impl FnMut() -> Result<T, BusFault>,
) -> Result<T, BusFailure> {
    let attempts = retries.saturating_add(1);
    let mut last = BusFault::Nak;
    for _ in 0..attempts {
        match attempt() {
            Ok(v) => return Ok(v),
            Err(e) => {
                stats.failed_attempts = stats.failed_attempts.saturating_add(1);
                last = e;
            }
        }
    }
    stats.failures = stats.failures.saturating_add(1);
    Err(BusFailure {
        addr,
        attempts,
        last,
    })
}

/// Sends a general call. A NAK means no joint acknowledged it.
pub fn general_call<I: I2c>(
    i2c: &mut I,
    call: GeneralCall,
    retries: u8,
    stats: &mut BusStats,
) -> Result<(), BusFailure> {
    let frame = call.encode();
    with_retries(GENERAL_CALL_ADDR, retries, stats, || {
        i2c.write(GENERAL_CALL_ADDR, &frame)
            .map_err(BusFault::from_hal)
    })
}

/// Plain read of the latched sample (no write phase).
pub fn read_latched<I: I2c>(
    i2c: &mut I,
    addr: u8,
    retries: u8,
    stats: &mut BusStats,
) -> Result<LatchedReply, BusFailure> {
    // A re-read is fine here: with no write since the last read, every read
    // returns the same latched sample.
    with_retries(addr, retries, stats, || {
        let mut buf = [0u8; LatchedReply::LEN];
        i2c.read(addr, &mut buf).map_err(BusFault::from_hal)?;
        LatchedReply::decode(addr, &buf).map_err(BusFault::Frame)
    })
}

/// A command that got a valid reply, and how.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Delivered {
    /// The joint's reply.
    pub reply: JointReply,
    /// Attempts made (1 = the first write was answered).
    pub attempts: u8,
    /// An earlier attempt may have reached the joint: its write failed
    /// after the address was acknowledged (a data byte NAKed, a bus error),
    /// or it was acknowledged and its reply was lost (bad PEC, NAK on the
    /// read). The joint may have executed the command already, so the reply
    /// to the repeat may say `Duplicate`, or `Busy` for a mode change the
    /// joint is now making. Not set after an address NAK or a reply to
    /// another opcode (the joint never saw the write).
    pub repeated: bool,
}

/// Writes `cmd` to the joint at `addr` and reads its reply.
pub fn command<I: I2c>(
    i2c: &mut I,
    addr: u8,
    cmd: JointCommand,
    retries: u8,
    stats: &mut BusStats,
) -> Result<JointReply, BusFailure> {
    command_delivered(i2c, addr, cmd, retries, stats).map(|d| d.reply)
}

/// [`command`], also saying how many attempts it took and whether the
/// joint may have seen the command before the attempt that was answered.
pub fn command_delivered<I: I2c>(
    i2c: &mut I,
    addr: u8,
    cmd: JointCommand,
    retries: u8,
    stats: &mut BusStats,
) -> Result<Delivered, BusFailure> {
    let frame = cmd.encode(addr);
    let kind = cmd.reply_kind();
    let len = cmd.reply_len().min(MAX_FRAME_LEN);
    let mut attempts = 0u8;
    let mut repeated = false;
    let reply = with_retries(addr, retries, stats, || {
        attempts = attempts.saturating_add(1);
        // A write acknowledged by an earlier attempt counts from the next
        // attempt on; this attempt's own write is not a repeat of itself.
        let seen_before = repeated;
        if let Err(e) = i2c.write(addr, &frame) {
            // Only a NAK of the address byte proves the joint saw nothing:
            // a NAK of a data byte (the PEC, say) or a bus error may come
            // after the joint received the whole frame, and it may act on
            // it.
            let kind = embedded_hal::i2c::Error::kind(&e);
            repeated = seen_before
                || !matches!(
                    kind,
                    ErrorKind::NoAcknowledge(embedded_hal::i2c::NoAcknowledgeSource::Address)
                );
            return Err(BusFault::from_hal(e));
        }
        // From here on a failure leaves a joint that received the command.
        repeated = true;
        let mut buf = [0u8; MAX_FRAME_LEN];
        let reply = buf.get_mut(..len).ok_or(BusFault::Nak)?;
        i2c.read(addr, reply).map_err(BusFault::from_hal)?;
        let decoded = JointReply::decode(kind, addr, reply).map_err(BusFault::Frame)?;
        if let (ReplyKind::Command, JointReply::Command(CommandReply { opcode, .. })) =
            (kind, decoded)
        {
            if opcode != cmd.opcode() {
                // The joint answered an older command: it never saw ours.
                repeated = seen_before;
                return Err(BusFault::WrongReply {
                    expected: cmd.opcode(),
                    got: opcode,
                });
            }
        }
        if let JointReply::Command(CommandReply {
            result:
                CommandResult::Rejected {
                    reason: RejectReason::BadFrame,
                    detail,
                },
            ..
        }) = decoded
        {
            // Our write arrived corrupted and was not executed: a bus
            // error to retry, not a refusal of the command.
            repeated = seen_before;
            return Err(BusFault::CorruptedWrite {
                frame_error: detail,
            });
        }
        repeated = seen_before;
        Ok(decoded)
    })?;
    Ok(Delivered {
        reply,
        attempts,
        repeated,
    })
}
