//! Byte-level I2C target state machine, fed by the peripheral's events.
//!
//! It only collects bytes and hands out reply bytes; the controller parses
//! complete frames (`navi_protocol::i2c`) and decides. Policy, as
//! `docs/PROTOCOL.md` asks for:
//! - every byte up to [`MAX_FRAME_LEN`] is ACKed, whatever it is: the PEC
//!   comes last, so neither the command nor the length can be judged before
//!   the STOP. Bytes beyond [`MAX_FRAME_LEN`] are NAKed and the frame is
//!   dropped as too long;
//! - a frame with a bad PEC, a wrong length or an unknown command is
//!   ignored (never acted on) and counted; an addressed one also sets a
//!   `Rejected { BadFrame }` reply so the master learns why on its next
//!   read;
//! - a repeated START ends the write frame exactly like a STOP;
//! - an empty write (address then STOP: bus scan, SMBus quick command) is
//!   ignored and not counted.

use navi_protocol::i2c::{Frame, MAX_FRAME_LEN};

/// A complete write frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct WriteFrame {
    /// Received on the general-call address.
    pub general_call: bool,
    buf: [u8; MAX_FRAME_LEN],
    len: u8,
    /// More than [`MAX_FRAME_LEN`] bytes were sent (the excess was NAKed).
    pub overflowed: bool,
}

impl WriteFrame {
    /// The received bytes (PEC last).
    pub fn bytes(&self) -> &[u8] {
        self.buf.get(..self.len as usize).unwrap_or(&[])
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
enum Phase {
    /// Bus free (or addressed to someone else).
    Idle,
    /// Receiving a write frame.
    Writing,
    /// Sending a reply.
    Reading,
}

/// The byte collector.
#[derive(Clone, Debug)]
pub struct I2cTarget {
    phase: Phase,
    rx: WriteFrame,
    tx: Frame,
    tx_pos: usize,
}

impl Default for I2cTarget {
    fn default() -> Self {
        Self::new()
    }
}

impl I2cTarget {
    /// Idle.
    pub const fn new() -> Self {
        I2cTarget {
            phase: Phase::Idle,
            rx: WriteFrame {
                general_call: false,
                buf: [0; MAX_FRAME_LEN],
                len: 0,
                overflowed: false,
            },
            tx: Frame::new(),
            tx_pos: 0,
        }
    }

    fn set_phase(&mut self, next: Phase) {
        if self.phase != next {
            crate::log::trace_transition("i2c", &self.phase, &next);
        }
        self.phase = next;
    }

    /// Ends a write phase (STOP or repeated START): the frame, if any bytes
    /// came.
    fn finish_write(&mut self) -> Option<WriteFrame> {
        let was_writing = self.phase == Phase::Writing;
        self.set_phase(Phase::Idle);
        (was_writing && (self.rx.len > 0 || self.rx.overflowed)).then_some(self.rx)
    }

    /// Address match. Returns the write frame a repeated START just ended.
    pub fn address_matched(&mut self, general_call: bool, read: bool) -> Option<WriteFrame> {
        let ended = self.finish_write();
        if read {
            self.tx.clear();
            self.tx_pos = 0;
            self.set_phase(Phase::Reading);
        } else {
            self.rx.general_call = general_call;
            self.rx.len = 0;
            self.rx.overflowed = false;
            self.set_phase(Phase::Writing);
        }
        ended
    }

    /// Loads the reply a read will clock out (call right after
    /// `address_matched(.., read = true)`).
    pub fn load_reply(&mut self, reply: Frame) {
        self.tx = reply;
        self.tx_pos = 0;
    }

    /// A byte arrived; `false` = NAK it.
    pub fn byte_written(&mut self, byte: u8) -> bool {
        if self.phase != Phase::Writing {
            return false;
        }
        let len = self.rx.len as usize;
        match self.rx.buf.get_mut(len) {
            Some(slot) => {
                *slot = byte;
                self.rx.len += 1;
                true
            }
            None => {
                self.rx.overflowed = true;
                false
            }
        }
    }

    /// The master clocks a byte out; past the reply it reads 0xFF (idle
    /// bus), which fails the master's PEC check.
    pub fn byte_requested(&mut self) -> u8 {
        if self.phase != Phase::Reading {
            return 0xFF;
        }
        let b = self.tx.get(self.tx_pos).copied().unwrap_or(0xFF);
        self.tx_pos = self.tx_pos.saturating_add(1);
        b
    }

    /// STOP. Returns the finished write frame, if any, and whether a read
    /// phase ended.
    pub fn stop(&mut self) -> (Option<WriteFrame>, bool) {
        let was_reading = self.phase == Phase::Reading;
        let frame = self.finish_write();
        self.set_phase(Phase::Idle);
        (frame, was_reading)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn collects_frame_naks_overflow_and_handles_restart() {
        let mut t = I2cTarget::new();
        assert_eq!(t.address_matched(false, false), None);
        for b in [1, 2, 3] {
            assert!(t.byte_written(b));
        }
        // Repeated start ends the write.
        let f = t.address_matched(false, true).unwrap();
        assert_eq!(f.bytes(), &[1, 2, 3]);
        assert!(!f.general_call);
        let mut reply = Frame::new();
        reply.extend_from_slice(&[9, 8]).unwrap();
        t.load_reply(reply);
        assert_eq!(t.byte_requested(), 9);
        assert_eq!(t.byte_requested(), 8);
        assert_eq!(t.byte_requested(), 0xFF);
        assert_eq!(t.stop(), (None, true));

        t.address_matched(true, false);
        for i in 0..MAX_FRAME_LEN {
            assert!(t.byte_written(i as u8));
        }
        assert!(!t.byte_written(0), "byte past the buffer is NAKed");
        let (f, read) = t.stop();
        let f = f.unwrap();
        assert!(f.overflowed && f.general_call && !read);
        assert_eq!(f.bytes().len(), MAX_FRAME_LEN);

        // Empty write: nothing.
        t.address_matched(false, false);
        assert_eq!(t.stop(), (None, false));
        // Bytes outside a write phase are NAKed.
        assert!(!t.byte_written(1));
    }
}
