//! The record format: what one configuration looks like in flash, inside
//! one `sequential-storage` map item (whose own header CRC and data CRC
//! sit around it).
//!
//! | bytes        | field                                             |
//! |--------------|---------------------------------------------------|
//! | 0            | payload format version ([`Persist::VERSION`])      |
//! | 1..3         | payload length `n`, u16 little-endian             |
//! | 3..3+n       | payload ([`Persist::encode`])                     |
//! | 3+n..7+n     | CRC-32/ISO-HDLC of bytes 0..3+n, little-endian    |
//!
//! The map key is [`Persist::KEY`] (one byte per record kind), so one store
//! could hold several kinds; each MCU stores exactly one.

use crate::CorruptReason;

/// CRC-32/ISO-HDLC (the zlib/Ethernet CRC): any single-byte change is
/// caught, and it is independent of `sequential-storage`'s internal CRC so
/// the record checks itself whatever the layer below does.
pub const RECORD_CRC: crc::Crc<u32> = crc::Crc::<u32>::new(&crc::CRC_32_ISO_HDLC);

/// Bytes around the payload: version (1), length (2), CRC (4).
pub const RECORD_OVERHEAD: usize = 7;

/// Largest record (overhead included) any [`Persist`] type may produce; the
/// store's buffers are sized from it.
pub const MAX_RECORD_LEN: usize = 120;

/// Largest payload: [`MAX_RECORD_LEN`] minus the overhead.
pub const MAX_PAYLOAD_LEN: usize = MAX_RECORD_LEN - RECORD_OVERHEAD;

/// A configuration that can be stored: encodes itself into a small byte
/// payload and rebuilds itself from one on top of the running firmware's
/// defaults.
pub trait Persist: Sized {
    /// Map key of this record kind (distinct per type).
    const KEY: u8;
    /// Payload format version; a record with another version is refused
    /// ([`CorruptReason::Version`]) and the device boots with defaults.
    const VERSION: u8;

    /// Checks the configuration before it is saved (a copy that would be
    /// refused at load is never written).
    fn validate(&self) -> Result<(), CorruptReason>;

    /// Writes the payload into `out` and returns its length, or `None` if
    /// `out` is too small (`out` is [`MAX_PAYLOAD_LEN`] bytes).
    fn encode(&self, out: &mut [u8]) -> Option<usize>;

    /// Rebuilds a configuration from `payload` on top of `defaults`
    /// (fields the payload does not carry keep their default). Total: any
    /// bytes give a value or a reason, never a panic.
    fn decode(defaults: &Self, payload: &[u8]) -> Result<Self, CorruptReason>;
}

/// Frames `value` into `out` (at least [`MAX_RECORD_LEN`] bytes); returns
/// the record length, or `None` if the payload does not fit.
pub fn encode_record<T: Persist>(value: &T, out: &mut [u8]) -> Option<usize> {
    let out = out.get_mut(..MAX_RECORD_LEN)?;
    let n = value.encode(&mut out[3..3 + MAX_PAYLOAD_LEN])?;
    if n > MAX_PAYLOAD_LEN {
        return None;
    }
    out[0] = T::VERSION;
    out[1..3].copy_from_slice(&(n as u16).to_le_bytes());
    let crc = RECORD_CRC.checksum(&out[..3 + n]);
    out[3 + n..7 + n].copy_from_slice(&crc.to_le_bytes());
    Some(n + RECORD_OVERHEAD)
}

/// Checks a record's framing and CRC and returns its payload.
pub fn open_record<T: Persist>(record: &[u8]) -> Result<&[u8], CorruptReason> {
    let len = record.len();
    if len < RECORD_OVERHEAD {
        return Err(CorruptReason::Length { len });
    }
    let n = u16::from_le_bytes([record[1], record[2]]) as usize;
    if n + RECORD_OVERHEAD != len {
        return Err(CorruptReason::Length { len });
    }
    let stored = u32::from_le_bytes([record[3 + n], record[4 + n], record[5 + n], record[6 + n]]);
    let computed = RECORD_CRC.checksum(&record[..3 + n]);
    if stored != computed {
        return Err(CorruptReason::Crc { stored, computed });
    }
    // Version after the CRC: a wrong version byte that passes the CRC was
    // really written by other firmware, not damaged.
    if record[0] != T::VERSION {
        return Err(CorruptReason::Version {
            found: record[0],
            supported: T::VERSION,
        });
    }
    Ok(&record[3..3 + n])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, PartialEq)]
    struct Two(u8, u8);
    impl Persist for Two {
        const KEY: u8 = 0x7F;
        const VERSION: u8 = 3;
        fn validate(&self) -> Result<(), CorruptReason> {
            Ok(())
        }
        fn encode(&self, out: &mut [u8]) -> Option<usize> {
            out.get_mut(..2)?.copy_from_slice(&[self.0, self.1]);
            Some(2)
        }
        fn decode(_: &Self, p: &[u8]) -> Result<Self, CorruptReason> {
            match p {
                [a, b] => Ok(Two(*a, *b)),
                _ => Err(CorruptReason::Malformed),
            }
        }
    }

    #[test]
    fn record_layout_golden() {
        let mut buf = [0u8; MAX_RECORD_LEN];
        let n = encode_record(&Two(0xAB, 0xCD), &mut buf).unwrap();
        let crc = RECORD_CRC.checksum(&[3, 2, 0, 0xAB, 0xCD]).to_le_bytes();
        assert_eq!(
            &buf[..n],
            &[3, 2, 0, 0xAB, 0xCD, crc[0], crc[1], crc[2], crc[3]]
        );
        assert_eq!(open_record::<Two>(&buf[..n]), Ok(&[0xAB, 0xCD][..]));
    }

    #[test]
    fn every_single_byte_change_is_refused() {
        let mut buf = [0u8; MAX_RECORD_LEN];
        let n = encode_record(&Two(1, 2), &mut buf).unwrap();
        for i in 0..n {
            for flip in [0x01u8, 0x80, 0xFF] {
                let mut bad = buf;
                bad[i] ^= flip;
                assert!(
                    open_record::<Two>(&bad[..n]).is_err(),
                    "byte {i} ^ {flip:#x}"
                );
            }
        }
        assert_eq!(
            open_record::<Two>(&buf[..n - 1]),
            Err(CorruptReason::Length { len: n - 1 })
        );
        assert_eq!(
            open_record::<Two>(&[]),
            Err(CorruptReason::Length { len: 0 })
        );
    }

    #[test]
    fn other_version_with_good_crc_is_a_version_error() {
        let mut rec = [9u8, 0, 0, 0, 0, 0, 0];
        let crc = RECORD_CRC.checksum(&rec[..3]).to_le_bytes();
        rec[3..].copy_from_slice(&crc);
        assert_eq!(
            open_record::<Two>(&rec),
            Err(CorruptReason::Version {
                found: 9,
                supported: 3
            })
        );
    }
}
