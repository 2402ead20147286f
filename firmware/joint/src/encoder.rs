//! The 16-bit absolute joint encoder: wire format, parity and status bits,
//! stuck-line detection, counts <-> joint angle, and the implausible-jump
//! check.
//!
//! # Wire format (the assumed SSI/SPI encoder, defined only here)
//! One SPI transfer of [`FRAME_BYTES`] = 3 bytes, MSB first:
//!
//! | bits   | meaning                                                  |
//! |--------|----------------------------------------------------------|
//! | 23..8  | position D15..D0 (raw counts, 0..65535 per revolution)   |
//! | 7      | ERR: 1 = sensor error (magnet out of range, internal fault) |
//! | 6      | RDY: 1 = sensor ready (start-up done); 0 = not a usable frame |
//! | 5..1   | reserved, ignored                                        |
//! | 0      | PAR: even parity over all 24 bits (total number of ones even) |
//!
//! The master-side bytes clocked out are don't-care (sent as 0x00). RDY is
//! always 1 in a good frame, so a dead MISO line, held low (all zeros) or
//! floating high (all ones), can never decode as an angle: both are
//! [`EncoderError::Stuck`].
//!
//! # Trusting a sample
//! A sample must differ from the previous good one by no more than the
//! shaft can turn in the time between them ([`jump_limit_counts`]: twice
//! [`MAX_SHAFT_SPEED_COUNTS_PER_S`] or the configured speed limit if
//! higher, plus [`JUMP_NOISE_COUNTS`]; at most `max_jump_counts`). Without a
//! reference (boot, after CLEAR_FAULT) [`ACQUIRE_SAMPLES`] consecutive
//! mutually consistent samples are needed before one is trusted, so a bad
//! sample never becomes the reference.

use embedded_hal::spi::SpiDevice;

use crate::config::{Direction, EncoderConfig, COUNTS_PER_REV};
use crate::time::Ticks;

/// Bytes per encoder read.
pub const FRAME_BYTES: usize = 3;
const ERR_BIT: u8 = 0x80;
const RDY_BIT: u8 = 0x40;
/// Fastest the shaft can turn for the jump check: 1 rev/s, above the
/// stepper's speed limit and above a hand guiding a passive joint.
pub const MAX_SHAFT_SPEED_COUNTS_PER_S: u32 = COUNTS_PER_REV;
/// Sensor noise plus quantisation allowed on top of the speed bound.
pub const JUMP_NOISE_COUNTS: u32 = 8;
/// Consistent samples needed to (re)establish the jump reference.
pub const ACQUIRE_SAMPLES: u8 = 3;

/// Why a sample is unusable.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum EncoderError {
    /// The SPI transfer failed.
    Bus,
    /// The encoder set its ERR flag, or cleared RDY.
    SensorError,
    /// All-zero or all-one frame: the data line is stuck (dead MISO,
    /// unpowered encoder, broken cable).
    Stuck,
    /// No reference yet: this sample is consistent with the previous ones
    /// but fewer than [`ACQUIRE_SAMPLES`] have been seen (not a fault).
    Acquiring,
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
            EncoderError::Stuck => write!(
                f,
                "encoder data line stuck (all-zero or all-one frame): check power, cable and MISO"
            ),
            EncoderError::Acquiring => write!(f, "encoder reference being acquired"),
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
    let mut status = if sensor_error {
        ERR_BIT | RDY_BIT
    } else {
        RDY_BIT
    };
    let ones = hi.count_ones() + lo.count_ones() + status.count_ones();
    if ones % 2 == 1 {
        status |= 1;
    }
    [hi, lo, status]
}

/// Parses a frame: a stuck line, then parity, then the ERR and RDY flags.
pub const fn decode_frame(frame: [u8; FRAME_BYTES]) -> Result<u16, EncoderError> {
    let all_zero = frame[0] == 0 && frame[1] == 0 && frame[2] == 0;
    let all_one = frame[0] == 0xFF && frame[1] == 0xFF && frame[2] == 0xFF;
    if all_zero || all_one {
        return Err(EncoderError::Stuck);
    }
    let ones = frame[0].count_ones() + frame[1].count_ones() + frame[2].count_ones();
    if !ones.is_multiple_of(2) {
        return Err(EncoderError::Parity);
    }
    if frame[2] & ERR_BIT != 0 || frame[2] & RDY_BIT == 0 {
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

/// Largest plausible change over `elapsed_us` between two samples: twice
/// the distance at the faster of [`MAX_SHAFT_SPEED_COUNTS_PER_S`] and
/// `speed_counts_per_s`, plus [`JUMP_NOISE_COUNTS`], capped at
/// `cfg.max_jump_counts` (one 1 ms poll at the defaults: 139 counts).
pub fn jump_limit_counts(cfg: &EncoderConfig, speed_counts_per_s: u32, elapsed_us: u64) -> u16 {
    let speed = speed_counts_per_s.max(MAX_SHAFT_SPEED_COUNTS_PER_S) as u64;
    let travel = (2 * speed).saturating_mul(elapsed_us).div_ceil(1_000_000);
    let limit = travel.saturating_add(JUMP_NOISE_COUNTS as u64);
    limit.min(cfg.max_jump_counts as u64) as u16
}

/// The encoder on its SPI device, with the last good sample for the jump
/// check.
pub struct Encoder<SPI> {
    spi: SPI,
    /// Last trusted sample and when it was taken.
    last: Option<(u16, Ticks)>,
    /// Reference being acquired: last consistent sample, when, how many.
    candidate: Option<(u16, Ticks, u8)>,
}

impl<SPI: SpiDevice> Encoder<SPI> {
    /// Wraps the SPI device (mode and clock are the board's business).
    pub fn new(spi: SPI) -> Self {
        Encoder {
            spi,
            last: None,
            candidate: None,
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

    /// Reads at `now`, checks, and compares with the previous good sample
    /// (limit: [`jump_limit_counts`] for the time since it and
    /// `speed_counts_per_s`, the configured speed limit); returns the joint
    /// angle in counts. A rejected sample does not replace the reference,
    /// so one glitch cannot hide the next. Without a reference, returns
    /// [`EncoderError::Acquiring`] until [`ACQUIRE_SAMPLES`] consistent
    /// samples have come (an inconsistent one is a `Jump` and restarts).
    pub fn sample(
        &mut self,
        cfg: &EncoderConfig,
        now: Ticks,
        speed_counts_per_s: u32,
    ) -> Result<i16, EncoderError> {
        let raw = match self.read_raw() {
            Ok(raw) => raw,
            Err(e) => {
                // A reference is built from consecutive good samples only.
                self.candidate = None;
                return Err(e);
            }
        };
        let plausible = |prev: u16, at: Ticks| {
            let jump = (raw.wrapping_sub(prev) as i16).unsigned_abs();
            let limit = jump_limit_counts(cfg, speed_counts_per_s, now.us_since(at));
            if jump > limit {
                Err(EncoderError::Jump {
                    from_raw: prev,
                    to_raw: raw,
                })
            } else {
                Ok(())
            }
        };
        match (self.last, self.candidate) {
            (Some((prev, at)), _) => plausible(prev, at)?,
            (None, Some((prev, at, n))) => {
                if let Err(e) = plausible(prev, at) {
                    self.candidate = Some((raw, now, 1));
                    return Err(e);
                }
                if n + 1 < ACQUIRE_SAMPLES {
                    self.candidate = Some((raw, now, n + 1));
                    return Err(EncoderError::Acquiring);
                }
                self.candidate = None;
            }
            (None, None) => {
                if ACQUIRE_SAMPLES > 1 {
                    self.candidate = Some((raw, now, 1));
                    return Err(EncoderError::Acquiring);
                }
            }
        }
        self.last = Some((raw, now));
        Ok(raw_to_joint_counts(raw, cfg))
    }

    /// The last raw reading that passed every check (the jump reference).
    pub fn last_raw(&self) -> Option<u16> {
        self.last.map(|(raw, _)| raw)
    }

    /// Forgets the jump reference (after CLEAR_FAULT: the shaft may have
    /// moved since). A new one is acquired from [`ACQUIRE_SAMPLES`]
    /// consistent good samples, never from one sample.
    pub fn reset_reference(&mut self) {
        self.last = None;
        self.candidate = None;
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

    fn ms(t: u64) -> Ticks {
        Ticks::from_ms(t)
    }

    /// The default speed limit (30 deg/s); the shaft bound (1 rev/s) wins.
    const SPEED: u32 = navi_protocol::limits::DEFAULT_MAX_SPEED_COUNTS_PER_S as u32;

    #[test]
    fn sample_rejects_jump_parity_and_sensor_error() {
        let cfg = JointConfig::DEFAULT.encoder;
        let mut bad_parity = encode_frame(10, false);
        bad_parity[2] ^= 1;
        let mut tx = Vec::new();
        for _ in 0..3 {
            tx.extend(read_tx(encode_frame(100, false)));
        }
        tx.extend(read_tx(encode_frame(100 + 200, false)));
        tx.extend(read_tx(bad_parity));
        tx.extend(read_tx(encode_frame(150, true)));
        tx.extend(read_tx(encode_frame(65_500, false))); // -136 from 100 in 4 ms: fine
        let mut enc = Encoder::new(SpiMock::new(&tx));
        assert_eq!(enc.sample(&cfg, ms(0), SPEED), Err(EncoderError::Acquiring));
        assert_eq!(enc.sample(&cfg, ms(1), SPEED), Err(EncoderError::Acquiring));
        assert_eq!(enc.sample(&cfg, ms(2), SPEED), Ok(100));
        // 200 counts in 1 ms = 3 rev/s: beyond any real motion.
        assert_eq!(
            enc.sample(&cfg, ms(3), SPEED),
            Err(EncoderError::Jump {
                from_raw: 100,
                to_raw: 300
            })
        );
        assert_eq!(enc.sample(&cfg, ms(4), SPEED), Err(EncoderError::Parity));
        assert_eq!(
            enc.sample(&cfg, ms(5), SPEED),
            Err(EncoderError::SensorError)
        );
        assert_eq!(enc.sample(&cfg, ms(6), SPEED), Ok(-36));
        enc.release().done();
    }

    #[test]
    fn stuck_lines_and_a_cleared_ready_bit_never_decode_as_an_angle() {
        assert_eq!(decode_frame([0, 0, 0]), Err(EncoderError::Stuck));
        assert_eq!(decode_frame([0xFF; 3]), Err(EncoderError::Stuck));
        // Angle 0 is still a valid frame (RDY set).
        assert_eq!(decode_frame(encode_frame(0, false)), Ok(0));
        assert_eq!(decode_frame(encode_frame(0xFFFF, false)), Ok(0xFFFF));
        // RDY cleared (parity kept even): not usable.
        let mut f = encode_frame(1234, false);
        f[2] ^= RDY_BIT | 1;
        assert_eq!(decode_frame(f), Err(EncoderError::SensorError));
    }

    #[test]
    fn the_jump_limit_follows_the_time_between_samples() {
        let cfg = JointConfig::DEFAULT.encoder;
        // 1 ms at 1 rev/s, doubled, plus noise: 132 + 8.
        assert_eq!(jump_limit_counts(&cfg, SPEED, 1000), 140);
        assert_eq!(jump_limit_counts(&cfg, SPEED, 2000), 271);
        // A configured speed above the shaft bound raises it.
        assert_eq!(jump_limit_counts(&cfg, 2 * COUNTS_PER_REV, 1000), 271);
        // Long gaps: the configured ceiling.
        assert_eq!(jump_limit_counts(&cfg, SPEED, 1_000_000), 2000);
        assert_eq!(jump_limit_counts(&cfg, SPEED, 0), 8);
    }

    #[test]
    fn a_new_reference_needs_consistent_samples_and_a_bad_one_never_becomes_it() {
        let cfg = JointConfig::DEFAULT.encoder;
        let mut tx = Vec::new();
        tx.extend(read_tx(encode_frame(100, false)));
        tx.extend(read_tx(encode_frame(100, false)));
        tx.extend(read_tx(encode_frame(100, false)));
        // After the reset: a dead line, one wild sample, then the truth.
        tx.extend(read_tx([0, 0, 0]));
        tx.extend(read_tx(encode_frame(5000, false)));
        for _ in 0..3 {
            tx.extend(read_tx(encode_frame(120, false)));
        }
        let mut enc = Encoder::new(SpiMock::new(&tx));
        for t in 0..2 {
            assert_eq!(enc.sample(&cfg, ms(t), SPEED), Err(EncoderError::Acquiring));
        }
        assert_eq!(enc.sample(&cfg, ms(2), SPEED), Ok(100));
        enc.reset_reference();
        assert_eq!(enc.last_raw(), None);
        assert_eq!(enc.sample(&cfg, ms(10), SPEED), Err(EncoderError::Stuck));
        assert_eq!(
            enc.sample(&cfg, ms(11), SPEED),
            Err(EncoderError::Acquiring)
        );
        assert_eq!(
            enc.sample(&cfg, ms(12), SPEED),
            Err(EncoderError::Jump {
                from_raw: 5000,
                to_raw: 120
            })
        );
        assert_eq!(
            enc.sample(&cfg, ms(13), SPEED),
            Err(EncoderError::Acquiring)
        );
        assert_eq!(enc.sample(&cfg, ms(14), SPEED), Ok(120));
        assert_eq!(enc.last_raw(), Some(120));
        enc.release().done();
    }
}
