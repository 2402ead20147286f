//! Consistent overhead byte stuffing (COBS), just what the link needs:
//! encode into a slice, decode in place. No 0x00 appears in the output of
//! `encode`, so 0x00 delimits frames.

/// Worst-case encoded length of `len` bytes (one code byte per started
/// block of 254 data bytes, and at least one).
pub(crate) const fn max_encoded_len(len: usize) -> usize {
    len + len / 254 + 1
}

/// Encodes `data` into `out`; returns the encoded length, or `None` if `out`
/// is too small.
pub(crate) fn encode(data: &[u8], out: &mut [u8]) -> Option<usize> {
    let mut code_at = 0usize; // where the current block's code byte goes
    let mut w = 1usize; // next write position
    let mut code = 1u8; // block length + 1
                        // Reserve the first code byte.
    if out.is_empty() {
        return None;
    }
    for &byte in data {
        if byte == 0 {
            *out.get_mut(code_at)? = code;
            code_at = w;
            w += 1;
            code = 1;
            if code_at >= out.len() {
                return None;
            }
        } else {
            *out.get_mut(w)? = byte;
            w += 1;
            code += 1;
            if code == 0xFF {
                // Full 254-byte block: close it without an implied zero.
                *out.get_mut(code_at)? = code;
                code_at = w;
                w += 1;
                code = 1;
                if code_at >= out.len() {
                    return None;
                }
            }
        }
    }
    *out.get_mut(code_at)? = code;
    Some(w)
}

/// Decodes `buf` in place; returns the decoded length, or `None` if `buf`
/// is not valid COBS (a 0x00 inside, or a block running past the end).
pub(crate) fn decode_in_place(buf: &mut [u8]) -> Option<usize> {
    let len = buf.len();
    let mut r = 0usize;
    let mut w = 0usize;
    while r < len {
        let code = *buf.get(r)? as usize;
        if code == 0 {
            return None;
        }
        let start = r + 1;
        let end = r + code;
        if end > len {
            return None;
        }
        if buf.get(start..end)?.contains(&0) {
            return None;
        }
        // w <= r always (each block shrinks by its code byte), so the
        // copy moves data towards the front.
        buf.copy_within(start..end, w);
        w += end - start;
        r = end;
        if code != 0xFF && r < len {
            *buf.get_mut(w)? = 0;
            w += 1;
        }
    }
    Some(w)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn round_trip(data: &[u8]) {
        let mut out = [0xAAu8; 700];
        let n = encode(data, &mut out).expect("buffer large enough");
        assert!(n <= max_encoded_len(data.len()));
        assert!(
            !out[..n].contains(&0),
            "encoded contains 0: {:?}",
            &out[..n]
        );
        let m = decode_in_place(&mut out[..n]).expect("valid cobs");
        assert_eq!(&out[..m], data);
    }

    #[test]
    fn wikipedia_examples() {
        let mut out = [0u8; 16];
        assert_eq!(encode(&[0x00], &mut out), Some(2));
        assert_eq!(&out[..2], &[0x01, 0x01]);
        assert_eq!(encode(&[0x11, 0x22, 0x00, 0x33], &mut out), Some(5));
        assert_eq!(&out[..5], &[0x03, 0x11, 0x22, 0x02, 0x33]);
        assert_eq!(encode(&[], &mut out), Some(1));
        assert_eq!(&out[..1], &[0x01]);
    }

    #[test]
    fn round_trips_including_long_blocks() {
        round_trip(&[]);
        round_trip(&[0, 0, 0]);
        round_trip(&[1, 2, 3, 0]);
        let long: [u8; 600] = core::array::from_fn(|i| (i % 255) as u8 + 1);
        round_trip(&long[..253]);
        round_trip(&long[..254]);
        round_trip(&long[..255]);
        round_trip(&long);
        let mut mixed = long;
        mixed[300] = 0;
        round_trip(&mixed);
    }

    #[test]
    fn rejects_bad_input() {
        assert_eq!(decode_in_place(&mut [0x05, 1, 2]), None);
        assert_eq!(decode_in_place(&mut [0x02, 0x00]), None);
        assert_eq!(decode_in_place(&mut [0x00]), None);
    }

    #[test]
    fn too_small_output_is_refused() {
        let mut out = [0u8; 3];
        assert_eq!(encode(&[1, 2, 3], &mut out), None);
        assert_eq!(encode(&[1, 2], &mut out), Some(3));
    }
}
