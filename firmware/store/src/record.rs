//! The record format: one configuration copy in one fixed-size flash slot.
//!
//! | bytes        | field                                                   |
//! |--------------|---------------------------------------------------------|
//! | 0            | record kind ([`Persist::KEY`])                          |
//! | 1..5         | sequence number, u32 little-endian (higher = newer)     |
//! | 5            | payload format version ([`Persist::VERSION`])           |
//! | 6..8         | payload length `n`, u16 little-endian                   |
//! | 8..8+n       | payload ([`Persist::encode`])                           |
//! | 8+n..12+n    | CRC-32/ISO-HDLC of bytes 0..8+n, little-endian          |
//! | 12+n..SLOT   | `0xFF` (never programmed)                               |
//!
//! A slot is a copy only if its CRC matches: a write cut by power loss,
//! a half-erased page or a flipped bit fail the CRC (CRC-32 catches every
//! error burst up to 32 bits and all but 2^-32 of the rest).

use crate::CorruptReason;

/// CRC-32/ISO-HDLC (the zlib/Ethernet CRC).
pub const RECORD_CRC: crc::Crc<u32> = crc::Crc::<u32>::new(&crc::CRC_32_ISO_HDLC);

/// Bytes of one slot: a record never straddles two slots. 128 keeps every
/// slot inside one page for any power-of-two page of 128 bytes or more, and
/// a word multiple for any flash word up to 128 bytes.
pub const SLOT_LEN: usize = 128;

/// Header bytes before the payload: kind, sequence, version, length.
pub const HEADER_LEN: usize = 8;

/// Bytes around the payload: header and CRC.
pub const RECORD_OVERHEAD: usize = HEADER_LEN + 4;

/// Largest payload one record carries.
pub const MAX_PAYLOAD_LEN: usize = SLOT_LEN - RECORD_OVERHEAD;

/// A configuration that can be stored: encodes itself into a small byte
/// payload and rebuilds itself from one on top of the running firmware's
/// defaults.
pub trait Persist: Sized {
    /// Record kind (distinct per type): a flash window holds one kind.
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

/// The checked header of a slot that holds a record.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Header {
    /// Record kind.
    pub key: u8,
    /// Sequence number.
    pub seq: u32,
    /// Payload format version.
    pub version: u8,
    /// Payload length.
    pub len: usize,
}

/// Frames `value` as record number `seq` into `slot` (at least
/// [`SLOT_LEN`] bytes, filled with `0xFF` past the record); returns the
/// record length, or `None` if the payload does not fit.
pub fn encode_record<T: Persist>(value: &T, seq: u32, slot: &mut [u8]) -> Option<usize> {
    let slot = slot.get_mut(..SLOT_LEN)?;
    slot.fill(0xFF);
    let n = value.encode(&mut slot[HEADER_LEN..HEADER_LEN + MAX_PAYLOAD_LEN])?;
    if n > MAX_PAYLOAD_LEN {
        return None;
    }
    slot[0] = T::KEY;
    slot[1..5].copy_from_slice(&seq.to_le_bytes());
    slot[5] = T::VERSION;
    slot[6..8].copy_from_slice(&(n as u16).to_le_bytes());
    let crc = RECORD_CRC.checksum(&slot[..HEADER_LEN + n]);
    slot[HEADER_LEN + n..RECORD_OVERHEAD + n].copy_from_slice(&crc.to_le_bytes());
    Some(n + RECORD_OVERHEAD)
}

/// The header of the record in `slot`, if its CRC matches.
pub fn check_slot(slot: &[u8]) -> Option<Header> {
    let header = slot.get(..HEADER_LEN)?;
    let len = usize::from(u16::from_le_bytes([header[6], header[7]]));
    let body = slot.get(..HEADER_LEN + len)?;
    let crc = slot.get(HEADER_LEN + len..RECORD_OVERHEAD + len)?;
    if RECORD_CRC.checksum(body).to_le_bytes() != crc {
        return None;
    }
    Some(Header {
        key: header[0],
        seq: u32::from_le_bytes([header[1], header[2], header[3], header[4]]),
        version: header[5],
        len,
    })
}

/// Whether `slot` was never programmed.
pub fn is_blank(bytes: &[u8]) -> bool {
    bytes.iter().all(|&b| b == 0xFF)
}

/// The payload of a checked record of kind `T`, or why it is refused.
pub fn payload_of<'s, T: Persist>(slot: &'s [u8], h: &Header) -> Result<&'s [u8], CorruptReason> {
    // The version is checked after the CRC: a version byte that passes the
    // CRC was really written by other firmware, not damaged.
    if h.version != T::VERSION {
        return Err(CorruptReason::Version {
            found: h.version,
            supported: T::VERSION,
        });
    }
    slot.get(HEADER_LEN..HEADER_LEN + h.len)
        .ok_or(CorruptReason::Malformed)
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
        let mut slot = [0u8; SLOT_LEN];
        let n = encode_record(&Two(0xAB, 0xCD), 0x0102_0304, &mut slot).unwrap();
        let head = [0x7F, 4, 3, 2, 1, 3, 2, 0, 0xAB, 0xCD];
        let crc = RECORD_CRC.checksum(&head).to_le_bytes();
        assert_eq!(n, 14);
        assert_eq!(&slot[..10], &head);
        assert_eq!(&slot[10..14], &crc);
        assert!(is_blank(&slot[14..]));
        let h = check_slot(&slot).unwrap();
        assert_eq!(
            h,
            Header {
                key: 0x7F,
                seq: 0x0102_0304,
                version: 3,
                len: 2
            }
        );
        assert_eq!(payload_of::<Two>(&slot, &h), Ok(&[0xAB, 0xCD][..]));
    }

    #[test]
    fn every_single_byte_change_fails_the_crc() {
        let mut slot = [0u8; SLOT_LEN];
        let n = encode_record(&Two(1, 2), 9, &mut slot).unwrap();
        for i in 0..n {
            for flip in [0x01u8, 0x80, 0xFF] {
                let mut bad = slot;
                bad[i] ^= flip;
                assert_eq!(check_slot(&bad), None, "byte {i} ^ {flip:#x}");
            }
        }
        assert_eq!(check_slot(&[0xFF; SLOT_LEN]), None);
        assert_eq!(check_slot(&[0x00; SLOT_LEN]), None);
        assert_eq!(check_slot(&[]), None);
    }

    #[test]
    fn other_version_with_good_crc_is_a_version_error() {
        let mut slot = [0u8; SLOT_LEN];
        encode_record(&Two(1, 2), 1, &mut slot).unwrap();
        let h = Header {
            version: 9,
            ..check_slot(&slot).unwrap()
        };
        assert_eq!(
            payload_of::<Two>(&slot, &h),
            Err(CorruptReason::Version {
                found: 9,
                supported: 3
            })
        );
    }
}
