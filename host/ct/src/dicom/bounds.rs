//! A length check run on every file and every received data set before
//! dicom-rs parses it: each element's value length must fit in the bytes
//! that follow. dicom-rs 0.10 zero-fills a buffer of the declared length
//! before reading, so one corrupt length (up to 4 GiB) would cost seconds and
//! gigabytes before failing; the mutation fuzz test found this. The walk
//! reads tags and lengths only (no values), descends into undefined-length
//! sequences and items, and gives up (an error) on nesting deeper than
//! [`MAX_DEPTH`].

/// Deepest sequence nesting accepted.
pub const MAX_DEPTH: usize = 32;

const UNDEFINED: u32 = 0xFFFF_FFFF;

/// How a data set is encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    ImplicitLittle,
    ExplicitLittle,
    ExplicitBig,
    /// Deflated: compressed bytes, not walked (dicom-rs inflates them).
    Deflated,
}

impl Encoding {
    /// The encoding of a transfer syntax UID (encapsulated syntaxes are
    /// explicit VR little endian).
    pub fn of_transfer_syntax(uid: &str) -> Self {
        match uid.trim_end_matches(['\0', ' ']) {
            "1.2.840.10008.1.2" => Self::ImplicitLittle,
            "1.2.840.10008.1.2.2" => Self::ExplicitBig,
            "1.2.840.10008.1.2.1.99" => Self::Deflated,
            _ => Self::ExplicitLittle,
        }
    }
}

fn u16_at(b: &[u8], p: usize, big: bool) -> u16 {
    let a = [b[p], b[p + 1]];
    if big {
        u16::from_be_bytes(a)
    } else {
        u16::from_le_bytes(a)
    }
}

fn u32_at(b: &[u8], p: usize, big: bool) -> u32 {
    let a = [b[p], b[p + 1], b[p + 2], b[p + 3]];
    if big {
        u32::from_be_bytes(a)
    } else {
        u32::from_le_bytes(a)
    }
}

/// VRs with a 2-byte reserved field and a 4-byte length in explicit VR.
fn long_vr(vr: &[u8]) -> bool {
    matches!(
        vr,
        b"OB"
            | b"OD"
            | b"OF"
            | b"OL"
            | b"OV"
            | b"OW"
            | b"SQ"
            | b"SV"
            | b"UC"
            | b"UN"
            | b"UR"
            | b"UT"
            | b"UV"
    )
}

/// Every VR of the standard (PS3.5 6.2): anything else in an explicit VR
/// header is corruption, and readers disagree on its length field.
fn known_vr(vr: &[u8]) -> bool {
    matches!(
        vr,
        b"AE"
            | b"AS"
            | b"AT"
            | b"CS"
            | b"DA"
            | b"DS"
            | b"DT"
            | b"FL"
            | b"FD"
            | b"IS"
            | b"LO"
            | b"LT"
            | b"OB"
            | b"OD"
            | b"OF"
            | b"OL"
            | b"OV"
            | b"OW"
            | b"PN"
            | b"SH"
            | b"SL"
            | b"SQ"
            | b"SS"
            | b"ST"
            | b"SV"
            | b"TM"
            | b"UC"
            | b"UI"
            | b"UL"
            | b"UN"
            | b"UR"
            | b"US"
            | b"UT"
            | b"UV"
    )
}

/// Checks a data set (no preamble, no meta group) in `encoding`.
pub fn check_dataset(bytes: &[u8], encoding: Encoding) -> Result<(), String> {
    if encoding == Encoding::Deflated {
        return Ok(());
    }
    walk(bytes, 0, encoding, 0).map(|_| ())
}

/// Checks a Part 10 file: preamble, `DICM`, the meta group (explicit VR
/// little endian), then the data set in the meta group's transfer syntax.
pub fn check_part10(bytes: &[u8]) -> Result<(), String> {
    if bytes.len() < 132 || &bytes[128..132] != b"DICM" {
        return Err("no DICM magic after the 128-byte preamble".into());
    }
    let mut p = 132;
    let mut ts = String::new();
    let mut group_length: Option<(usize, u32)> = None;
    while p + 8 <= bytes.len() && u16_at(bytes, p, false) == 0x0002 {
        let elem = u16_at(bytes, p + 2, false);
        let vr = &bytes[p + 4..p + 6];
        if !known_vr(vr) {
            return Err(format!(
                "meta element (0002,{elem:04X}) at byte {p} has no valid VR"
            ));
        }
        let (len, head) = if long_vr(vr) {
            if p + 12 > bytes.len() {
                return Err(format!("meta element header truncated at byte {p}"));
            }
            (u32_at(bytes, p + 8, false), 12)
        } else {
            (u32::from(u16_at(bytes, p + 6, false)), 8)
        };
        let start = p + head;
        let end = start
            .checked_add(len as usize)
            .filter(|e| *e <= bytes.len() && len != UNDEFINED)
            .ok_or_else(|| {
                format!("meta element (0002,{elem:04X}) claims {len} bytes at byte {p}, beyond the file")
            })?;
        if elem == 0x0010 {
            ts = String::from_utf8_lossy(&bytes[start..end]).into_owned();
        }
        if elem == 0x0000 && end - start == 4 {
            group_length = Some((end, u32_at(bytes, start, false)));
        }
        p = end;
    }
    // Readers trust the group length to find the end of the meta group.
    if let Some((from, len)) = group_length {
        if from + len as usize != p {
            return Err(format!(
                "File Meta Information Group Length says {len} bytes, the group has {}",
                p - from
            ));
        }
    }
    if ts.is_empty() {
        return Err("meta group has no Transfer Syntax UID (0002,0010)".into());
    }
    check_dataset(&bytes[p..], Encoding::of_transfer_syntax(&ts))
        .map_err(|e| format!("{e} (data set starts at byte {p})"))
}

/// Walks elements from `p` to the end of `b` or to a delimiter; returns
/// the position after it.
fn walk(b: &[u8], mut p: usize, enc: Encoding, depth: usize) -> Result<usize, String> {
    if depth > MAX_DEPTH {
        return Err(format!("sequences nested deeper than {MAX_DEPTH}"));
    }
    let big = enc == Encoding::ExplicitBig;
    loop {
        if p == b.len() {
            return Ok(p);
        }
        if p + 8 > b.len() {
            return Err(format!("element header truncated at byte {p}"));
        }
        let group = u16_at(b, p, big);
        let elem = u16_at(b, p + 2, big);
        if group == 0xFFFE {
            let len = u32_at(b, p + 4, big);
            p += 8;
            match elem {
                0xE000 if len == UNDEFINED => p = walk(b, p, enc, depth + 1)?,
                0xE000 => {
                    p = p
                        .checked_add(len as usize)
                        .filter(|e| *e <= b.len())
                        .ok_or_else(|| format!("item claims {len} bytes, beyond the data"))?;
                }
                0xE00D | 0xE0DD => return Ok(p),
                other => return Err(format!("unknown delimiter (FFFE,{other:04X}) at byte {p}")),
            }
            continue;
        }
        let (len, head, inner) = match enc {
            Encoding::ImplicitLittle => (u32_at(b, p + 4, big), 8, enc),
            _ => {
                let vr = [b[p + 4], b[p + 5]];
                if long_vr(&vr) {
                    if p + 12 > b.len() {
                        return Err(format!("element header truncated at byte {p}"));
                    }
                    // An undefined-length UN holds implicit VR little endian.
                    let inner = if &vr == b"UN" {
                        Encoding::ImplicitLittle
                    } else {
                        enc
                    };
                    (u32_at(b, p + 8, big), 12, inner)
                } else if known_vr(&vr) {
                    (u32::from(u16_at(b, p + 6, big)), 8, enc)
                } else {
                    return Err(format!(
                        "element ({group:04X},{elem:04X}) at byte {p} has no valid VR"
                    ));
                }
            }
        };
        p += head;
        if len == UNDEFINED {
            p = walk(b, p, inner, depth + 1)?;
        } else {
            p = p
                .checked_add(len as usize)
                .filter(|e| *e <= b.len())
                .ok_or_else(|| {
                    format!(
                        "element ({group:04X},{elem:04X}) claims {len} bytes, only {} left",
                        b.len().saturating_sub(p)
                    )
                })?;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lengths_beyond_the_data_are_refused() {
        // (0010,0010) PN, 4 bytes "AB^C", explicit little endian.
        let ok = [0x10, 0, 0x10, 0, b'P', b'N', 4, 0, b'A', b'B', b'^', b'C'];
        check_dataset(&ok, Encoding::ExplicitLittle).unwrap();
        let mut long = ok;
        long[6] = 40;
        assert!(check_dataset(&long, Encoding::ExplicitLittle).is_err());
        // (7FE0,0010) OW claiming 4 GiB - 2 in 4 bytes.
        let huge = [
            0xE0, 0x7F, 0x10, 0, b'O', b'W', 0, 0, 0xFE, 0xFF, 0xFF, 0xFF, 1, 2, 3, 4,
        ];
        let e = check_dataset(&huge, Encoding::ExplicitLittle).unwrap_err();
        assert!(e.contains("(7FE0,0010)"), "{e}");
        // Undefined-length sequence with one empty item and delimiters.
        let sq = [
            0x08, 0, 0x15, 0x11, b'S', b'Q', 0, 0, 0xFF, 0xFF, 0xFF, 0xFF, // SQ
            0xFE, 0xFF, 0, 0xE0, 0, 0, 0, 0, // item, length 0
            0xFE, 0xFF, 0xDD, 0xE0, 0, 0, 0, 0, // sequence delimiter
        ];
        check_dataset(&sq, Encoding::ExplicitLittle).unwrap();
        assert!(check_dataset(&sq[..sq.len() - 3], Encoding::ExplicitLittle).is_err());
    }
}
