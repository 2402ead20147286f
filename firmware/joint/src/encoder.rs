//! The 16-bit absolute joint encoder: wire format, parity and error flag,
//! counts <-> joint angle, and the implausible-jump check.
//!
//! # Wire format (the assumed SSI/SPI encoder, defined only here)
//! One SPI transfer of [`FRAME_BYTES`] = 3 bytes, MSB first:
//!
//! | bits   | meaning                                                  |
//! |--------|----------------------------------------------------------|
//! | 23..8  | position D15..D0 (raw counts, 0..65535 per revolution)   |
//! | 7      | ERR: 1 = sensor error (magnet out of range, internal fault) |
//! | 6..1   | reserved, ignored                                        |
//! | 0      | PAR: even parity over all 24 bits (total number of ones even) |
//!
//! The master-side bytes clocked out are don't-care (sent as 0x00).

use embedded_hal::spi::SpiDevice;

use crate::config::{Direction, EncoderConfig, COUNTS_PER_REV};

/// Bytes per encoder read.
pub const FRAME_BYTES: usize = 3;
const ERR_BIT: u8 = 0x80;

/// Why a sample is unusable.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum EncoderError {
    /// The SPI transfer failed.
    Bus,
    /// The encoder set its ERR flag.
    SensorError,
    /// Parity over the frame is odd.
    Parity,
    /// Two consecutive samples differ by more than the configured maximum.
    Jump {
        /// Previous raw reading.
        from_raw: u16,
        /// New raw reading.
        to_raw: u16,
    },
}

impl core::fmt::Display for EncoderError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match *self {
            EncoderError::Bus => write!(f, "encoder SPI transfer failed: check wiring"),
            EncoderError::SensorError => write!(f, "encoder reports a sensor error (magnet?)"),
            EncoderError::Parity => write!(f, "encoder frame parity error: check cable/shield"),
            EncoderError::Jump { from_raw, to_raw } => write!(
                f,
                "implausible encoder jump from {from_raw} to {to_raw} counts"
            ),
        }
    }
}

/// Builds the 3-byte frame an encoder sends for `raw` (used by tests and
/// the emulator, so both sides share this one definition).
pub const fn encode_frame(raw: u16, sensor_error: bool) -> [u8; FRAME_BYTES] {
    let hi = (raw >> 8) as u8;
    let lo = raw as u8;
    let mut status = if sensor_error { ERR_BIT } else { 0 };
    let ones = hi.count_ones() + lo.count_ones() + status.count_ones();
    if ones % 2 == 1 {
        status |= 1;
    }
    [hi, lo, status]
}

/// Parses a frame: checks parity, then the ERR flag.
pub const fn decode_frame(frame: [u8; FRAME_BYTES]) -> Result<u16, EncoderError> {
    let ones = frame[0].count_ones() + frame[1].count_ones() + frame[2].count_ones();
    if ones % 2 != 0 {
        return Err(EncoderError::Parity);
    }
    if frame[2] & ERR_BIT != 0 {
        return Err(EncoderError::SensorError);
    }
    Ok(((frame[0] as u16) << 8) | frame[1] as u16)
}

/// Raw reading -> joint angle in counts (signed, +-180 deg).
pub const fn raw_to_joint_counts(raw: u16, cfg: &EncoderConfig) -> i16 {
    let d = raw.wrapping_sub(cfg.zero_offset_counts) as i16;
    match cfg.direction {
        Direction::Normal => d,
        Direction::Inverted => d.wrapping_neg(),
    }
}

/// Joint angle in counts -> raw reading (inverse of [`raw_to_joint_counts`]).
pub const fn joint_counts_to_raw(counts: i16, cfg: &EncoderConfig) -> u16 {
    let d = match cfg.direction {
        Direction::Normal => counts,
        Direction::Inverted => counts.wrapping_neg(),
    };
    (d as u16).wrapping_add(cfg.zero_offset_counts)
}

/// Joint angle counts -> radians.
pub fn counts_to_rad(counts: i16) -> f32 {
    counts as f32 * (core::f32::consts::TAU / COUNTS_PER_REV as f32)
}

/// Radians -> joint angle counts (rounded, saturating at +-180 deg).
pub fn rad_to_counts(rad: f32) -> i16 {
    let c = rad * (COUNTS_PER_REV as f32 / core::f32::consts::TAU);
    // `as` saturates and maps NaN to 0: never panics on bad input.
    if c >= 0.0 {
        (c + 0.5) as i16
    } else {
        (c - 0.5) as i16
    }
}

/// The encoder on its SPI device, with the last good sample for the jump
/// check.
pub struct Encoder<SPI> {
    spi: SPI,
    last_raw: Option<u16>,
}

impl<SPI: SpiDevice> Encoder<SPI> {
    /// Wraps the SPI device (mode and clock are the board's business).
    pub fn new(spi: SPI) -> Self {
        Encoder {
            spi,
            last_raw: None,
        }
    }

    /// Reads one frame and checks it, without the jump check.
    pub fn read_raw(&mut self) -> Result<u16, EncoderError> {
        let mut buf = [0u8; FRAME_BYTES];
        self.spi
            .transfer_in_place(&mut buf)
            .map_err(|_| EncoderError::Bus)?;
        decode_frame(buf)
    }

    /// Reads, checks, and compares with the previous good sample; returns
    /// the joint angle in counts. A rejected sample does not replace the
    /// reference, so one glitch cannot hide the next.
    pub fn sample(&mut self, cfg: &EncoderConfig) -> Result<i16, EncoderError> {
        let raw = self.read_raw()?;
        if let Some(prev) = self.last_raw {
            let jump = (raw.wrapping_sub(prev) as i16).unsigned_abs();
            if jump > cfg.max_jump_counts {
                return Err(EncoderError::Jump {
                    from_raw: prev,
                    to_raw: raw,
                });
            }
        }
        self.last_raw = Some(raw);
        Ok(raw_to_joint_counts(raw, cfg))
    }

    /// The last raw reading that passed every check (the jump reference).
    pub fn last_raw(&self) -> Option<u16> {
        self.last_raw
    }

    /// Forgets the jump reference (after CLEAR_FAULT: the next sample is
    /// trusted as a new start).
    pub fn reset_reference(&mut self) {
        self.last_raw = None;
    }

    /// Gives the SPI device back.
    pub fn release(self) -> SPI {
        self.spi
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::JointConfig;
    use embedded_hal_mock::eh1::spi::{Mock as SpiMock, Transaction};

    fn read_tx(frame: [u8; 3]) -> [Transaction<u8>; 3] {
        [
            Transaction::transaction_start(),
            Transaction::transfer_in_place(vec![0, 0, 0], frame.to_vec()),
            Transaction::transaction_end(),
        ]
    }

    #[test]
    fn frame_round_trip_and_parity() {
        for raw in [0u16, 1, 0x8000, 0xFFFF, 12345] {
            let f = encode_frame(raw, false);
            assert_eq!(decode_frame(f), Ok(raw));
            // Every single-bit flip is caught (parity or ERR).
            for bit in 0..24 {
                let mut g = f;
                g[bit / 8] ^= 1 << (bit % 8);
                assert!(decode_frame(g).is_err(), "flip {bit} of {raw} accepted");
            }
        }
        assert_eq!(
            decode_frame(encode_frame(7, true)),
            Err(EncoderError::SensorError)
        );
    }

    #[test]
    fn counts_conversion_with_offset_and_direction() {
        let mut cfg = JointConfig::DEFAULT.encoder;
        cfg.zero_offset_counts = 60_000;
        assert_eq!(raw_to_joint_counts(60_000, &cfg), 0);
        assert_eq!(raw_to_joint_counts(60_100, &cfg), 100);
        assert_eq!(raw_to_joint_counts(100, &cfg), 5636); // wraps through 0
        cfg.direction = Direction::Inverted;
        assert_eq!(raw_to_joint_counts(60_100, &cfg), -100);
        for c in [-32768i16, -1, 0, 1, 32767] {
            assert_eq!(raw_to_joint_counts(joint_counts_to_raw(c, &cfg), &cfg), c);
        }
        assert_eq!(rad_to_counts(counts_to_rad(1234)), 1234);
        assert_eq!(rad_to_counts(core::f32::consts::FRAC_PI_2), 16384);
        assert_eq!(rad_to_counts(f32::NAN), 0);
    }

    #[test]
    fn sample_rejects_jump_parity_and_sensor_error() {
        let cfg = JointConfig::DEFAULT.encoder;
        let mut bad_parity = encode_frame(10, false);
        bad_parity[2] ^= 1;
        let mut tx = Vec::new();
        tx.extend(read_tx(encode_frame(100, false)));
        tx.extend(read_tx(encode_frame(100 + 2001, false)));
        tx.extend(read_tx(bad_parity));
        tx.extend(read_tx(encode_frame(150, true)));
        tx.extend(read_tx(encode_frame(65_500, false))); // -136 from 100: fine
        let mut enc = Encoder::new(SpiMock::new(&tx));
        assert_eq!(enc.sample(&cfg), Ok(100));
        assert_eq!(
            enc.sample(&cfg),
            Err(EncoderError::Jump {
                from_raw: 100,
                to_raw: 2101
            })
        );
        assert_eq!(enc.sample(&cfg), Err(EncoderError::Parity));
        assert_eq!(enc.sample(&cfg), Err(EncoderError::SensorError));
        assert_eq!(enc.sample(&cfg), Ok(-36));
        enc.release().done();
    }
}
