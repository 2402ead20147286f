//! The OpenIGTLink wire codec: the 58-byte header (versions 1 and 2), the
//! version-2 extended header and metadata, CRC-64 ECMA-182 over the body and
//! the big-endian bodies of TRANSFORM, POSITION, POINT, STRING, STATUS,
//! IMAGE and the GET_/STT_/STP_/RTS_ queries. Decoding is total: every byte
//! string gives a message or an [`IgtlError`], never a panic, and nothing
//! is allocated beyond [`MAX_BODY_SIZE`].

use core::fmt;
use crc::{Crc, CRC_64_ECMA_182};

/// Size of the OpenIGTLink header, bytes.
pub const HEADER_SIZE: usize = 58;
/// Size of the version-2 extended header this codec writes, bytes.
pub const EXT_HEADER_SIZE: usize = 12;
/// Largest body accepted (16 MiB: a 512x512x16 16-bit CT block fits; a
/// larger declared size is refused before anything is allocated).
pub const MAX_BODY_SIZE: u64 = 16 * 1024 * 1024;
/// Field widths of the header.
pub const TYPE_NAME_LEN: usize = 12;
pub const DEVICE_NAME_LEN: usize = 20;
/// POINT element size and its field widths.
pub const POINT_ELEMENT_SIZE: usize = 136;
/// IMAGE header size (image header version 1).
pub const IMAGE_HEADER_SIZE: usize = 72;
/// STATUS fixed part (code, subcode, error name).
pub const STATUS_FIXED_SIZE: usize = 30;

const CRC64: Crc<u64> = Crc::<u64>::new(&CRC_64_ECMA_182);

/// CRC-64 ECMA-182 of a body, as OpenIGTLink computes it.
pub fn crc64(body: &[u8]) -> u64 {
    CRC64.checksum(body)
}

/// STATUS codes of the OpenIGTLink specification.
pub mod status_code {
    pub const INVALID: u16 = 0;
    pub const OK: u16 = 1;
    pub const UNKNOWN_ERROR: u16 = 2;
    pub const PANIC: u16 = 3;
    pub const NOT_FOUND: u16 = 4;
    pub const ACCESS_DENIED: u16 = 5;
    pub const BUSY: u16 = 6;
    pub const TIME_OUT: u16 = 7;
    pub const OVERFLOW: u16 = 8;
    pub const CHECKSUM_ERROR: u16 = 9;
    pub const CONFIG_ERROR: u16 = 10;
    pub const RESOURCE_ERROR: u16 = 11;
    pub const UNKNOWN_INSTRUCTION: u16 = 12;
    pub const NOT_READY: u16 = 13;
    pub const MANUAL_MODE: u16 = 14;
    pub const DISABLED: u16 = 15;
    pub const NOT_PRESENT: u16 = 16;
    pub const UNKNOWN_VERSION: u16 = 17;
    pub const HARDWARE_FAILURE: u16 = 18;
    pub const SHUTTING_DOWN: u16 = 19;
}

/// Why bytes were refused (decoding) or a message cannot be sent (encoding).
#[derive(Debug, Clone, PartialEq, Eq)]
#[non_exhaustive]
pub enum IgtlError {
    /// Fewer bytes than the structure needs.
    Truncated {
        what: &'static str,
        needed: usize,
        got: usize,
    },
    /// Header version other than 1 or 2.
    BadVersion(u16),
    /// Declared body size above [`MAX_BODY_SIZE`].
    BodyTooLarge { size: u64, max: u64 },
    /// The body's CRC-64 differs from the header's.
    BadCrc { header: u64, computed: u64 },
    /// A message type this codec does not know.
    UnknownType(String),
    /// A name field is not NUL-padded ASCII.
    BadName { field: &'static str },
    /// A body whose size or content does not fit its type.
    Malformed {
        type_name: &'static str,
        reason: String,
    },
    /// Encoding: a text field longer than its wire field.
    TooLong {
        field: &'static str,
        len: usize,
        max: usize,
    },
}

impl fmt::Display for IgtlError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Truncated { what, needed, got } => write!(
                f,
                "truncated {what}: needs {needed} bytes, got {got}; the peer sent an incomplete message"
            ),
            Self::BadVersion(v) => write!(
                f,
                "OpenIGTLink header version {v} is not supported (1 and 2 are); update or configure the peer"
            ),
            Self::BodyTooLarge { size, max } => write!(
                f,
                "declared body of {size} bytes exceeds the {max}-byte bound; send smaller messages (e.g. image slices)"
            ),
            Self::BadCrc { header, computed } => write!(
                f,
                "CRC-64 mismatch (header {header:#018x}, body {computed:#018x}): the message was corrupted"
            ),
            Self::UnknownType(t) => write!(
                f,
                "message type {t:?} is not supported (TRANSFORM, POSITION, POINT, STRING, STATUS, IMAGE, GET_/STT_/STP_/RTS_ are)"
            ),
            Self::BadName { field } => {
                write!(f, "the {field} field is not NUL-padded ASCII")
            }
            Self::Malformed { type_name, reason } => write!(f, "malformed {type_name} body: {reason}"),
            Self::TooLong { field, len, max } => write!(
                f,
                "{field} of {len} bytes does not fit its {max}-byte field; shorten it"
            ),
        }
    }
}

impl std::error::Error for IgtlError {}

/// The decoded 58-byte header.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Header {
    pub version: u16,
    pub type_name: String,
    pub device_name: String,
    /// Seconds since 1970 in the upper 32 bits, fraction (2^-32 s) in the lower.
    pub timestamp: u64,
    pub body_size: u64,
    pub crc: u64,
}

impl Header {
    /// Decodes and checks a header: version, names, body-size bound.
    pub fn decode(bytes: &[u8]) -> Result<Self, IgtlError> {
        let mut r = Reader::new(bytes, "header");
        let version = r.u16()?;
        let type_name = r.name(TYPE_NAME_LEN, "type name")?;
        let device_name = r.name(DEVICE_NAME_LEN, "device name")?;
        let timestamp = r.u64()?;
        let body_size = r.u64()?;
        let crc = r.u64()?;
        if version != 1 && version != 2 {
            return Err(IgtlError::BadVersion(version));
        }
        if body_size > MAX_BODY_SIZE {
            return Err(IgtlError::BodyTooLarge {
                size: body_size,
                max: MAX_BODY_SIZE,
            });
        }
        Ok(Self {
            version,
            type_name,
            device_name,
            timestamp,
            body_size,
            crc,
        })
    }

    /// The body size as `usize` (bounded by [`MAX_BODY_SIZE`] at decode).
    pub fn body_len(&self) -> usize {
        usize::try_from(self.body_size.min(MAX_BODY_SIZE)).unwrap_or(0)
    }
}

/// Timestamp (OpenIGTLink 64-bit fixed point) from seconds since 1970.
pub fn timestamp_from_secs(secs: f64) -> u64 {
    if !(secs.is_finite() && secs >= 0.0) {
        return 0;
    }
    let whole = secs.floor().min(f64::from(u32::MAX));
    let frac = ((secs - whole) * 4_294_967_296.0).min(f64::from(u32::MAX));
    ((whole as u64) << 32) | (frac as u64)
}

/// TRANSFORM: a rigid transform, rows of the upper 3x4 of the 4x4 matrix
/// (the wire carries it column by column).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transform {
    pub matrix: [[f32; 4]; 3],
}

/// POSITION (the 28-byte form): position and quaternion (x, y, z, w).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Position {
    pub position: [f32; 3],
    pub quaternion: [f32; 4],
}

/// One POINT element.
#[derive(Debug, Clone, PartialEq)]
pub struct PointElement {
    pub name: String,
    pub group: String,
    pub rgba: [u8; 4],
    pub position: [f32; 3],
    pub radius: f32,
    pub owner: String,
}

/// STRING: MIBenum encoding (3 US-ASCII, 106 UTF-8) and the bytes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StringMsg {
    pub encoding: u16,
    pub bytes: Vec<u8>,
}

impl StringMsg {
    /// A US-ASCII/UTF-8 string message (encoding 3 when ASCII, else 106).
    pub fn new(text: &str) -> Self {
        Self {
            encoding: if text.is_ascii() { 3 } else { 106 },
            bytes: text.as_bytes().to_vec(),
        }
    }
    /// The text, lossily decoded.
    pub fn text(&self) -> String {
        String::from_utf8_lossy(&self.bytes).into_owned()
    }
}

/// STATUS.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Status {
    /// One of [`status_code`].
    pub code: u16,
    pub subcode: i64,
    pub error_name: String,
    pub status: String,
}

/// IMAGE (image header version 1) with its pixel bytes as sent.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub image_version: u16,
    pub components: u8,
    /// 2 int8, 3 uint8, 4 int16, 5 uint16, 6 int32, 7 uint32, 10 float32, 11 float64.
    pub scalar_type: u8,
    /// 1 big, 2 little endian pixels.
    pub endian: u8,
    /// 1 RAS, 2 LPS.
    pub coordinate: u8,
    pub size: [u16; 3],
    /// Wire order: i axis * spacing (3), j (3), k (3), centre (3).
    pub matrix: [f32; 12],
    pub subvolume_offset: [u16; 3],
    pub subvolume_size: [u16; 3],
    pub data: Vec<u8>,
}

/// The query families.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum QueryKind {
    Get,
    Start,
    Stop,
    Ready,
}

impl QueryKind {
    fn prefix(self) -> &'static str {
        match self {
            Self::Get => "GET_",
            Self::Start => "STT_",
            Self::Stop => "STP_",
            Self::Ready => "RTS_",
        }
    }
}

/// A message body.
#[derive(Debug, Clone, PartialEq)]
pub enum Content {
    Transform(Transform),
    Position(Position),
    Point(Vec<PointElement>),
    String(StringMsg),
    Status(Status),
    Image(Image),
    /// GET_x, STT_x, STP_x, RTS_x: `data_type` is x; the body is kept as is.
    Query {
        kind: QueryKind,
        data_type: String,
        body: Vec<u8>,
    },
}

impl Content {
    /// The OpenIGTLink type name.
    pub fn type_name(&self) -> String {
        match self {
            Self::Transform(_) => "TRANSFORM".into(),
            Self::Position(_) => "POSITION".into(),
            Self::Point(_) => "POINT".into(),
            Self::String(_) => "STRING".into(),
            Self::Status(_) => "STATUS".into(),
            Self::Image(_) => "IMAGE".into(),
            Self::Query {
                kind, data_type, ..
            } => format!("{}{data_type}", kind.prefix()),
        }
    }
}

/// One version-2 metadata entry.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MetaEntry {
    pub key: String,
    /// MIBenum of the value (3 US-ASCII).
    pub encoding: u16,
    pub value: Vec<u8>,
}

/// A whole message.
#[derive(Debug, Clone, PartialEq)]
pub struct Message {
    /// Header version: 1, or 2 with extended header and metadata.
    pub version: u16,
    pub device_name: String,
    pub timestamp: u64,
    /// Version 2 only (0 in version 1).
    pub message_id: u32,
    /// Version 2 only (empty in version 1).
    pub metadata: Vec<MetaEntry>,
    pub content: Content,
}

impl Message {
    /// A version-1 message.
    pub fn v1(device_name: &str, timestamp: u64, content: Content) -> Self {
        Self {
            version: 1,
            device_name: device_name.into(),
            timestamp,
            message_id: 0,
            metadata: Vec::new(),
            content,
        }
    }

    /// Encodes header and body.
    pub fn encode(&self) -> Result<Vec<u8>, IgtlError> {
        if self.version != 1 && self.version != 2 {
            return Err(IgtlError::BadVersion(self.version));
        }
        let mut content = Vec::new();
        encode_content(&self.content, &mut content)?;
        let body = if self.version == 2 {
            let mut meta_header = Vec::new();
            let mut meta_body = Vec::new();
            put_u16(
                &mut meta_header,
                len_u16(self.metadata.len(), "metadata count")?,
            );
            for e in &self.metadata {
                put_u16(&mut meta_header, len_u16(e.key.len(), "metadata key")?);
                put_u16(&mut meta_header, e.encoding);
                put_u32(&mut meta_header, len_u32(e.value.len(), "metadata value")?);
                meta_body.extend_from_slice(e.key.as_bytes());
                meta_body.extend_from_slice(&e.value);
            }
            let mut body = Vec::with_capacity(
                EXT_HEADER_SIZE + content.len() + meta_header.len() + meta_body.len(),
            );
            put_u16(&mut body, EXT_HEADER_SIZE as u16);
            put_u16(&mut body, len_u16(meta_header.len(), "metadata header")?);
            put_u32(&mut body, len_u32(meta_body.len(), "metadata")?);
            put_u32(&mut body, self.message_id);
            body.extend_from_slice(&content);
            body.extend_from_slice(&meta_header);
            body.extend_from_slice(&meta_body);
            body
        } else {
            content
        };
        if body.len() as u64 > MAX_BODY_SIZE {
            return Err(IgtlError::BodyTooLarge {
                size: body.len() as u64,
                max: MAX_BODY_SIZE,
            });
        }
        let mut out = Vec::with_capacity(HEADER_SIZE + body.len());
        put_u16(&mut out, self.version);
        put_name(
            &mut out,
            &self.content.type_name(),
            TYPE_NAME_LEN,
            "type name",
        )?;
        put_name(&mut out, &self.device_name, DEVICE_NAME_LEN, "device name")?;
        put_u64(&mut out, self.timestamp);
        put_u64(&mut out, body.len() as u64);
        put_u64(&mut out, crc64(&body));
        out.extend_from_slice(&body);
        Ok(out)
    }

    /// Decodes one body for its (already decoded) header: CRC, extended
    /// header and metadata (version 2), then the content.
    pub fn decode_body(header: &Header, body: &[u8]) -> Result<Self, IgtlError> {
        if body.len() != header.body_len() {
            return Err(IgtlError::Truncated {
                what: "body",
                needed: header.body_len(),
                got: body.len(),
            });
        }
        let computed = crc64(body);
        if computed != header.crc {
            return Err(IgtlError::BadCrc {
                header: header.crc,
                computed,
            });
        }
        let (content_bytes, message_id, metadata) = if header.version == 2 {
            split_v2(body)?
        } else {
            (body, 0, Vec::new())
        };
        let content = decode_content(&header.type_name, content_bytes)?;
        Ok(Self {
            version: header.version,
            device_name: header.device_name.clone(),
            timestamp: header.timestamp,
            message_id,
            metadata,
            content,
        })
    }

    /// Decodes one whole message at the start of `bytes`; returns it and
    /// the number of bytes it took.
    pub fn decode(bytes: &[u8]) -> Result<(Self, usize), IgtlError> {
        let header = Header::decode(bytes)?;
        let end = HEADER_SIZE + header.body_len();
        let body = bytes.get(HEADER_SIZE..end).ok_or(IgtlError::Truncated {
            what: "body",
            needed: header.body_len(),
            got: bytes.len().saturating_sub(HEADER_SIZE),
        })?;
        Ok((Self::decode_body(&header, body)?, end))
    }
}

type V2Parts<'a> = (&'a [u8], u32, Vec<MetaEntry>);

fn split_v2(body: &[u8]) -> Result<V2Parts<'_>, IgtlError> {
    let mut r = Reader::new(body, "extended header");
    let ext_size = usize::from(r.u16()?);
    let meta_header_size = usize::from(r.u16()?);
    let meta_size = r.u32()? as usize;
    let message_id = r.u32()?;
    if ext_size < EXT_HEADER_SIZE {
        return Err(IgtlError::Malformed {
            type_name: "extended header",
            reason: format!("size {ext_size} below {EXT_HEADER_SIZE}"),
        });
    }
    let meta_total = meta_header_size
        .checked_add(meta_size)
        .filter(|t| ext_size.checked_add(*t).is_some_and(|n| n <= body.len()))
        .ok_or_else(|| IgtlError::Malformed {
            type_name: "extended header",
            reason: format!(
                "extended header {ext_size} + metadata {meta_header_size} + {meta_size} bytes exceed the {}-byte body",
                body.len()
            ),
        })?;
    let content = &body[ext_size..body.len() - meta_total];
    let meta = &body[body.len() - meta_total..];
    let mut metadata = Vec::new();
    if meta_header_size > 0 {
        let mut h = Reader::new(&meta[..meta_header_size], "metadata header");
        let count = usize::from(h.u16()?);
        if meta_header_size != 2 + 8 * count {
            return Err(IgtlError::Malformed {
                type_name: "metadata",
                reason: format!(
                    "{count} entries need a {}-byte header, not {meta_header_size}",
                    2 + 8 * count
                ),
            });
        }
        let mut v = Reader::new(&meta[meta_header_size..], "metadata");
        for _ in 0..count {
            let key_size = usize::from(h.u16()?);
            let encoding = h.u16()?;
            let value_size = h.u32()? as usize;
            let key = v.take(key_size)?;
            let value = v.take(value_size)?.to_vec();
            let key = std::str::from_utf8(key)
                .map_err(|_| IgtlError::BadName {
                    field: "metadata key",
                })?
                .to_string();
            metadata.push(MetaEntry {
                key,
                encoding,
                value,
            });
        }
        if v.remaining() != 0 {
            return Err(IgtlError::Malformed {
                type_name: "metadata",
                reason: format!("{} bytes left over after the entries", v.remaining()),
            });
        }
    } else if meta_size != 0 {
        return Err(IgtlError::Malformed {
            type_name: "metadata",
            reason: "metadata without a metadata header".into(),
        });
    }
    Ok((content, message_id, metadata))
}

fn malformed(type_name: &'static str, reason: impl Into<String>) -> IgtlError {
    IgtlError::Malformed {
        type_name,
        reason: reason.into(),
    }
}

fn scalar_bytes(scalar_type: u8) -> Option<usize> {
    match scalar_type {
        2 | 3 => Some(1),
        4 | 5 => Some(2),
        6 | 7 | 10 => Some(4),
        11 => Some(8),
        _ => None,
    }
}

fn image_data_len(im: &Image) -> Result<usize, IgtlError> {
    let bytes = scalar_bytes(im.scalar_type)
        .ok_or_else(|| malformed("IMAGE", format!("unknown scalar type {}", im.scalar_type)))?;
    let [a, b, c] = im.subvolume_size.map(usize::from);
    Ok(a * b * c * usize::from(im.components) * bytes)
}

fn decode_content(type_name: &str, b: &[u8]) -> Result<Content, IgtlError> {
    let mut r = Reader::new(b, "body");
    let content = match type_name {
        "TRANSFORM" => {
            if b.len() != 48 {
                return Err(malformed("TRANSFORM", format!("{} bytes, not 48", b.len())));
            }
            let mut matrix = [[0f32; 4]; 3];
            for col in 0..4 {
                for row in matrix.iter_mut() {
                    row[col] = r.f32()?;
                }
            }
            Content::Transform(Transform { matrix })
        }
        "POSITION" => {
            if b.len() != 28 {
                return Err(malformed(
                    "POSITION",
                    format!(
                        "{} bytes; only the 28-byte form (position + quaternion) is accepted",
                        b.len()
                    ),
                ));
            }
            let position = [r.f32()?, r.f32()?, r.f32()?];
            let quaternion = [r.f32()?, r.f32()?, r.f32()?, r.f32()?];
            Content::Position(Position {
                position,
                quaternion,
            })
        }
        "POINT" => {
            if !b.len().is_multiple_of(POINT_ELEMENT_SIZE) {
                return Err(malformed(
                    "POINT",
                    format!(
                        "{} bytes is not a multiple of {POINT_ELEMENT_SIZE}",
                        b.len()
                    ),
                ));
            }
            let mut points = Vec::with_capacity(b.len() / POINT_ELEMENT_SIZE);
            while r.remaining() > 0 {
                points.push(PointElement {
                    name: r.name(64, "point name")?,
                    group: r.name(32, "point group")?,
                    rgba: [r.u8()?, r.u8()?, r.u8()?, r.u8()?],
                    position: [r.f32()?, r.f32()?, r.f32()?],
                    radius: r.f32()?,
                    owner: r.name(20, "point owner")?,
                });
            }
            Content::Point(points)
        }
        "STRING" => {
            let encoding = r.u16()?;
            let len = usize::from(r.u16()?);
            let bytes = r.take(len)?.to_vec();
            if r.remaining() != 0 {
                return Err(malformed(
                    "STRING",
                    format!("{} bytes after the string", r.remaining()),
                ));
            }
            Content::String(StringMsg { encoding, bytes })
        }
        "STATUS" => {
            let code = r.u16()?;
            let subcode = r.u64()? as i64;
            let error_name = r.name(20, "status error name")?;
            let rest = r.take(r.remaining())?;
            let text = rest.split(|c| *c == 0).next().unwrap_or(&[]);
            let status = String::from_utf8_lossy(text).into_owned();
            Content::Status(Status {
                code,
                subcode,
                error_name,
                status,
            })
        }
        "IMAGE" => {
            let image_version = r.u16()?;
            let components = r.u8()?;
            let scalar_type = r.u8()?;
            let endian = r.u8()?;
            let coordinate = r.u8()?;
            let size = [r.u16()?, r.u16()?, r.u16()?];
            let mut matrix = [0f32; 12];
            for m in matrix.iter_mut() {
                *m = r.f32()?;
            }
            let subvolume_offset = [r.u16()?, r.u16()?, r.u16()?];
            let subvolume_size = [r.u16()?, r.u16()?, r.u16()?];
            let mut im = Image {
                image_version,
                components,
                scalar_type,
                endian,
                coordinate,
                size,
                matrix,
                subvolume_offset,
                subvolume_size,
                data: Vec::new(),
            };
            let need = image_data_len(&im)?;
            if r.remaining() != need {
                return Err(malformed(
                    "IMAGE",
                    format!("{} pixel bytes, the sub-volume needs {need}", r.remaining()),
                ));
            }
            im.data = r.take(need)?.to_vec();
            Content::Image(im)
        }
        t => {
            let kind = match t.get(..4) {
                Some("GET_") => QueryKind::Get,
                Some("STT_") => QueryKind::Start,
                Some("STP_") => QueryKind::Stop,
                Some("RTS_") => QueryKind::Ready,
                _ => return Err(IgtlError::UnknownType(t.into())),
            };
            if t.len() == 4 {
                return Err(IgtlError::UnknownType(t.into()));
            }
            Content::Query {
                kind,
                data_type: t[4..].into(),
                body: r.take(r.remaining())?.to_vec(),
            }
        }
    };
    if r.remaining() != 0 {
        return Err(IgtlError::Malformed {
            type_name: "body",
            reason: format!("{} bytes left over", r.remaining()),
        });
    }
    Ok(content)
}

fn encode_content(c: &Content, out: &mut Vec<u8>) -> Result<(), IgtlError> {
    match c {
        Content::Transform(t) => {
            for col in 0..4 {
                for row in &t.matrix {
                    put_f32(out, row[col]);
                }
            }
        }
        Content::Position(p) => {
            for v in p.position.iter().chain(p.quaternion.iter()) {
                put_f32(out, *v);
            }
        }
        Content::Point(points) => {
            for p in points {
                put_name(out, &p.name, 64, "point name")?;
                put_name(out, &p.group, 32, "point group")?;
                out.extend_from_slice(&p.rgba);
                for v in p.position {
                    put_f32(out, v);
                }
                put_f32(out, p.radius);
                put_name(out, &p.owner, 20, "point owner")?;
            }
        }
        Content::String(s) => {
            put_u16(out, s.encoding);
            put_u16(out, len_u16(s.bytes.len(), "string")?);
            out.extend_from_slice(&s.bytes);
        }
        Content::Status(s) => {
            put_u16(out, s.code);
            put_u64(out, s.subcode as u64);
            put_name(out, &s.error_name, 20, "status error name")?;
            if s.status.as_bytes().contains(&0) {
                return Err(IgtlError::BadName {
                    field: "status text",
                });
            }
            out.extend_from_slice(s.status.as_bytes());
            out.push(0);
        }
        Content::Image(im) => {
            let need = image_data_len(im)?;
            if im.data.len() != need {
                return Err(malformed(
                    "IMAGE",
                    format!("{} pixel bytes, the sub-volume needs {need}", im.data.len()),
                ));
            }
            put_u16(out, im.image_version);
            out.extend_from_slice(&[im.components, im.scalar_type, im.endian, im.coordinate]);
            for v in im.size {
                put_u16(out, v);
            }
            for v in im.matrix {
                put_f32(out, v);
            }
            for v in im.subvolume_offset.iter().chain(im.subvolume_size.iter()) {
                put_u16(out, *v);
            }
            out.extend_from_slice(&im.data);
        }
        Content::Query { body, .. } => out.extend_from_slice(body),
    }
    Ok(())
}

fn len_u16(n: usize, field: &'static str) -> Result<u16, IgtlError> {
    u16::try_from(n).map_err(|_| IgtlError::TooLong {
        field,
        len: n,
        max: usize::from(u16::MAX),
    })
}
fn len_u32(n: usize, field: &'static str) -> Result<u32, IgtlError> {
    u32::try_from(n).map_err(|_| IgtlError::TooLong {
        field,
        len: n,
        max: u32::MAX as usize,
    })
}
fn put_u16(out: &mut Vec<u8>, v: u16) {
    out.extend_from_slice(&v.to_be_bytes());
}
fn put_u32(out: &mut Vec<u8>, v: u32) {
    out.extend_from_slice(&v.to_be_bytes());
}
fn put_u64(out: &mut Vec<u8>, v: u64) {
    out.extend_from_slice(&v.to_be_bytes());
}
fn put_f32(out: &mut Vec<u8>, v: f32) {
    out.extend_from_slice(&v.to_bits().to_be_bytes());
}
fn put_name(
    out: &mut Vec<u8>,
    s: &str,
    width: usize,
    field: &'static str,
) -> Result<(), IgtlError> {
    if !s.is_ascii() || s.as_bytes().contains(&0) {
        return Err(IgtlError::BadName { field });
    }
    if s.len() > width {
        return Err(IgtlError::TooLong {
            field,
            len: s.len(),
            max: width,
        });
    }
    out.extend_from_slice(s.as_bytes());
    out.resize(out.len() + width - s.len(), 0);
    Ok(())
}

/// A bounds-checked big-endian reader: every read is a `Result`.
struct Reader<'a> {
    b: &'a [u8],
    pos: usize,
    what: &'static str,
}

impl<'a> Reader<'a> {
    fn new(b: &'a [u8], what: &'static str) -> Self {
        Self { b, pos: 0, what }
    }
    fn remaining(&self) -> usize {
        self.b.len() - self.pos
    }
    fn take(&mut self, n: usize) -> Result<&'a [u8], IgtlError> {
        let end = self.pos.checked_add(n).filter(|e| *e <= self.b.len());
        match end {
            Some(end) => {
                let s = &self.b[self.pos..end];
                self.pos = end;
                Ok(s)
            }
            None => Err(IgtlError::Truncated {
                what: self.what,
                needed: self.pos.saturating_add(n),
                got: self.b.len(),
            }),
        }
    }
    fn array<const N: usize>(&mut self) -> Result<[u8; N], IgtlError> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N)?);
        Ok(a)
    }
    fn u8(&mut self) -> Result<u8, IgtlError> {
        Ok(self.array::<1>()?[0])
    }
    fn u16(&mut self) -> Result<u16, IgtlError> {
        Ok(u16::from_be_bytes(self.array()?))
    }
    fn u32(&mut self) -> Result<u32, IgtlError> {
        Ok(u32::from_be_bytes(self.array()?))
    }
    fn u64(&mut self) -> Result<u64, IgtlError> {
        Ok(u64::from_be_bytes(self.array()?))
    }
    fn f32(&mut self) -> Result<f32, IgtlError> {
        Ok(f32::from_bits(self.u32()?))
    }
    /// A NUL-terminated ASCII field of `width` bytes (no NUL when full).
    fn name(&mut self, width: usize, field: &'static str) -> Result<String, IgtlError> {
        let raw = self.take(width)?;
        let end = raw.iter().position(|c| *c == 0).unwrap_or(width);
        let (text, pad) = raw.split_at(end);
        // Bytes after the first NUL are ignored (senders pad with NUL; a
        // peer that leaves garbage there still means the same name).
        let _ = pad;
        if !text.is_ascii() {
            return Err(IgtlError::BadName { field });
        }
        Ok(text.iter().map(|c| char::from(*c)).collect())
    }
}
