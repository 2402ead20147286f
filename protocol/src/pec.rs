//! SMBus packet error code (PEC): CRC-8, polynomial 0x07, init 0, no reflection.
//!
//! The STM32 I2C driver does not expose hardware PEC, so both ends compute it
//! in software with the `crc` crate's catalogue entry (`CRC_8_SMBUS`).
//!
//! Coverage (one rule for the whole bus, see `docs/PROTOCOL.md`):
//! - a write frame's PEC covers `[addr << 1 | 0, command, payload..]`;
//!   general calls use the address byte `0x00`;
//! - a reply's PEC covers `[addr << 1 | 1, data..]` only. The preceding write
//!   phase (if any) is *not* included, so a plain read with no write phase
//!   (the latched-sample read of the full-state cycle) is checkable too.

use crc::{Crc, CRC_8_SMBUS};

const SMBUS: Crc<u8> = Crc::<u8>::new(&CRC_8_SMBUS);

/// CRC-8/SMBus of `bytes` (poly 0x07, init 0).
pub fn pec(bytes: &[u8]) -> u8 {
    SMBUS.checksum(bytes)
}

/// PEC over an address byte (already shifted, with its R/W bit) followed by
/// the frame bytes, without building a joined buffer.
pub fn frame_pec(addr_byte: u8, bytes: &[u8]) -> u8 {
    let mut digest = SMBUS.digest();
    digest.update(&[addr_byte]);
    digest.update(bytes);
    digest.finalize()
}

/// The address byte of a write to the 7-bit address `addr` (R/W = 0).
pub const fn write_addr_byte(addr: u8) -> u8 {
    (addr & 0x7F) << 1
}

/// The address byte of a read from the 7-bit address `addr` (R/W = 1).
pub const fn read_addr_byte(addr: u8) -> u8 {
    ((addr & 0x7F) << 1) | 1
}

/// PEC of a write frame (command + payload) sent to `addr`.
pub fn write_pec(addr: u8, bytes: &[u8]) -> u8 {
    frame_pec(write_addr_byte(addr), bytes)
}

/// PEC of a reply (data bytes) read from `addr`.
pub fn read_pec(addr: u8, bytes: &[u8]) -> u8 {
    frame_pec(read_addr_byte(addr), bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn catalogue_check_value() {
        // The CRC catalogue's check value for CRC-8/SMBUS.
        assert_eq!(pec(b"123456789"), 0xF4);
    }

    #[test]
    fn hand_computed_single_byte() {
        // With init 0 and poly 0x07, CRC of one byte 0x01 is the polynomial itself.
        assert_eq!(pec(&[0x01]), 0x07);
        assert_eq!(pec(&[0x00]), 0x00);
    }

    #[test]
    fn frame_pec_equals_pec_of_joined_bytes() {
        assert_eq!(frame_pec(0x42, &[1, 2, 3]), pec(&[0x42, 1, 2, 3]));
        assert_eq!(write_pec(0x21, &[9]), pec(&[0x42, 9]));
        assert_eq!(read_pec(0x21, &[9]), pec(&[0x43, 9]));
    }

    #[test]
    fn address_byte_helpers() {
        assert_eq!(write_addr_byte(0x20), 0x40);
        assert_eq!(read_addr_byte(0x20), 0x41);
        // An out-of-range address is masked to 7 bits, never shifted out.
        assert_eq!(write_addr_byte(0xA0), 0x40);
    }
}
