//! RTDE wire format (protocol version 2, big-endian): the packet header
//! (`uint16 size` including the 3-byte header, `uint8 type`), the messages
//! each side sends, and data-package values. Decoding is total: bad bytes
//! give an [`RtdeError`], never a panic; sizes are bounded by
//! [`MAX_PACKET_BYTES`].
//!
//! The same type codes mean different payloads in each direction (the
//! client's `V` carries a protocol version, the controller's `V` an
//! accepted flag), so there is one enum per direction: [`ClientMessage`]
//! (client to controller) and [`ControllerMessage`].

/// Largest packet either side accepts (header included). The biggest real
/// packets, ur-rtde's 58-variable `O` request and its data packages, are
/// about 1.2 kB.
pub const MAX_PACKET_BYTES: usize = 8192;
/// Header: uint16 size + uint8 type.
pub const HEADER_BYTES: usize = 3;
/// The protocol version this crate speaks.
pub const PROTOCOL_VERSION: u16 = 2;

pub const REQUEST_PROTOCOL_VERSION: u8 = b'V';
pub const GET_URCONTROL_VERSION: u8 = b'v';
pub const TEXT_MESSAGE: u8 = b'M';
pub const DATA_PACKAGE: u8 = b'U';
pub const CONTROL_PACKAGE_SETUP_OUTPUTS: u8 = b'O';
pub const CONTROL_PACKAGE_SETUP_INPUTS: u8 = b'I';
pub const CONTROL_PACKAGE_START: u8 = b'S';
pub const CONTROL_PACKAGE_PAUSE: u8 = b'P';

/// Decoding failures. `Copy`, with the numbers a person needs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum RtdeError {
    /// Fewer bytes than the header or the declared size.
    Truncated { have: usize, need: usize },
    /// Declared size below the header size or above [`MAX_PACKET_BYTES`].
    BadSize { size: usize },
    /// A type code this side does not expect.
    UnknownType { code: u8 },
    /// Payload length does not fit the message (`type_code`).
    BadPayload { type_code: u8, len: usize },
    /// A string field is not UTF-8.
    NotUtf8 { type_code: u8 },
    /// A data package does not match its recipe's types.
    RecipeMismatch { expected: usize, got: usize },
    /// A variable type name not in the RTDE guide.
    UnknownVariableType,
}

impl core::fmt::Display for RtdeError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            RtdeError::Truncated { have, need } => {
                write!(f, "RTDE packet truncated: {have} of {need} bytes")
            }
            RtdeError::BadSize { size } => write!(
                f,
                "RTDE packet size {size} outside 3..={MAX_PACKET_BYTES}: the peer is not an RTDE endpoint or the stream is out of step"
            ),
            RtdeError::UnknownType { code } => {
                write!(f, "unknown RTDE packet type 0x{code:02x}")
            }
            RtdeError::BadPayload { type_code, len } => write!(
                f,
                "RTDE packet '{}' with a {len}-byte payload that does not fit it",
                *type_code as char
            ),
            RtdeError::NotUtf8 { type_code } => {
                write!(f, "RTDE packet '{}' has a non-UTF-8 string", *type_code as char)
            }
            RtdeError::RecipeMismatch { expected, got } => write!(
                f,
                "data package of {got} bytes, its recipe needs {expected}: recipe and stream disagree"
            ),
            RtdeError::UnknownVariableType => write!(f, "unknown RTDE variable type"),
        }
    }
}

impl std::error::Error for RtdeError {}

/// RTDE variable types (the RTDE guide's names and sizes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VarType {
    Bool,
    Uint8,
    Uint32,
    Uint64,
    Int32,
    Double,
    Vector3d,
    Vector6d,
    Vector6Int32,
    Vector6Uint32,
}

impl VarType {
    pub const ALL: [VarType; 10] = [
        VarType::Bool,
        VarType::Uint8,
        VarType::Uint32,
        VarType::Uint64,
        VarType::Int32,
        VarType::Double,
        VarType::Vector3d,
        VarType::Vector6d,
        VarType::Vector6Int32,
        VarType::Vector6Uint32,
    ];

    pub fn name(self) -> &'static str {
        match self {
            VarType::Bool => "BOOL",
            VarType::Uint8 => "UINT8",
            VarType::Uint32 => "UINT32",
            VarType::Uint64 => "UINT64",
            VarType::Int32 => "INT32",
            VarType::Double => "DOUBLE",
            VarType::Vector3d => "VECTOR3D",
            VarType::Vector6d => "VECTOR6D",
            VarType::Vector6Int32 => "VECTOR6INT32",
            VarType::Vector6Uint32 => "VECTOR6UINT32",
        }
    }

    pub fn from_name(s: &str) -> Option<VarType> {
        VarType::ALL.into_iter().find(|t| t.name() == s)
    }

    /// Encoded size in bytes.
    pub fn size(self) -> usize {
        match self {
            VarType::Bool | VarType::Uint8 => 1,
            VarType::Uint32 | VarType::Int32 => 4,
            VarType::Uint64 | VarType::Double => 8,
            VarType::Vector3d => 24,
            VarType::Vector6d => 48,
            VarType::Vector6Int32 | VarType::Vector6Uint32 => 24,
        }
    }
}

/// One data-package value.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Value {
    Bool(bool),
    Uint8(u8),
    Uint32(u32),
    Uint64(u64),
    Int32(i32),
    Double(f64),
    Vector3d([f64; 3]),
    Vector6d([f64; 6]),
    Vector6Int32([i32; 6]),
    Vector6Uint32([u32; 6]),
}

impl Value {
    pub fn var_type(&self) -> VarType {
        match self {
            Value::Bool(_) => VarType::Bool,
            Value::Uint8(_) => VarType::Uint8,
            Value::Uint32(_) => VarType::Uint32,
            Value::Uint64(_) => VarType::Uint64,
            Value::Int32(_) => VarType::Int32,
            Value::Double(_) => VarType::Double,
            Value::Vector3d(_) => VarType::Vector3d,
            Value::Vector6d(_) => VarType::Vector6d,
            Value::Vector6Int32(_) => VarType::Vector6Int32,
            Value::Vector6Uint32(_) => VarType::Vector6Uint32,
        }
    }

    pub fn encode(&self, out: &mut Vec<u8>) {
        match self {
            Value::Bool(b) => out.push(*b as u8),
            Value::Uint8(v) => out.push(*v),
            Value::Uint32(v) => out.extend_from_slice(&v.to_be_bytes()),
            Value::Uint64(v) => out.extend_from_slice(&v.to_be_bytes()),
            Value::Int32(v) => out.extend_from_slice(&v.to_be_bytes()),
            Value::Double(v) => out.extend_from_slice(&v.to_be_bytes()),
            Value::Vector3d(v) => v
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
            Value::Vector6d(v) => v
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
            Value::Vector6Int32(v) => v
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
            Value::Vector6Uint32(v) => v
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
        }
    }

    /// Decodes one value of type `t` from exactly `t.size()` bytes.
    fn decode(t: VarType, b: &[u8]) -> Value {
        let u32_at = |i: usize| u32::from_be_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]);
        let u64_at = |i: usize| {
            let mut a = [0u8; 8];
            a.copy_from_slice(&b[i..i + 8]);
            u64::from_be_bytes(a)
        };
        let f64_at = |i: usize| f64::from_bits(u64_at(i));
        match t {
            VarType::Bool => Value::Bool(b[0] != 0),
            VarType::Uint8 => Value::Uint8(b[0]),
            VarType::Uint32 => Value::Uint32(u32_at(0)),
            VarType::Uint64 => Value::Uint64(u64_at(0)),
            VarType::Int32 => Value::Int32(u32_at(0) as i32),
            VarType::Double => Value::Double(f64_at(0)),
            VarType::Vector3d => Value::Vector3d(core::array::from_fn(|i| f64_at(8 * i))),
            VarType::Vector6d => Value::Vector6d(core::array::from_fn(|i| f64_at(8 * i))),
            VarType::Vector6Int32 => {
                Value::Vector6Int32(core::array::from_fn(|i| u32_at(4 * i) as i32))
            }
            VarType::Vector6Uint32 => Value::Vector6Uint32(core::array::from_fn(|i| u32_at(4 * i))),
        }
    }
}

/// Decodes a data package's values against its recipe's types.
pub fn decode_values(types: &[VarType], payload: &[u8]) -> Result<Vec<Value>, RtdeError> {
    let expected: usize = types.iter().map(|t| t.size()).sum();
    if payload.len() != expected {
        return Err(RtdeError::RecipeMismatch {
            expected,
            got: payload.len(),
        });
    }
    let mut at = 0;
    Ok(types
        .iter()
        .map(|t| {
            let v = Value::decode(*t, &payload[at..at + t.size()]);
            at += t.size();
            v
        })
        .collect())
}

/// Client to controller.
#[derive(Debug, Clone, PartialEq)]
pub enum ClientMessage {
    /// `V`: uint16 protocol version.
    RequestProtocolVersion(u16),
    /// `v`: empty.
    GetUrcontrolVersion,
    /// `O`: float64 frequency (Hz), comma-separated names (ur-rtde adds a
    /// trailing comma; an empty name is ignored).
    SetupOutputs { frequency_hz: f64, names: String },
    /// `I`: comma-separated names.
    SetupInputs { names: String },
    /// `S`.
    Start,
    /// `P`.
    Pause,
    /// `U`: input recipe id + values.
    Data { recipe_id: u8, payload: Vec<u8> },
    /// `M` (v2): message, source, warning level.
    Text {
        message: String,
        source: String,
        level: u8,
    },
}

/// Controller to client.
#[derive(Debug, Clone, PartialEq)]
pub enum ControllerMessage {
    /// `V`: uint8 accepted.
    ProtocolVersionAccepted(bool),
    /// `v`: major, minor, bugfix, build.
    UrcontrolVersion([u32; 4]),
    /// `O`: recipe id + comma-separated types (`NOT_FOUND` for unknown names).
    OutputSetup { recipe_id: u8, types: String },
    /// `I`: recipe id + types (`NOT_FOUND`, `IN_USE`); id 0 means refused.
    InputSetup { recipe_id: u8, types: String },
    /// `S`: uint8 accepted.
    Started(bool),
    /// `P`: uint8 accepted.
    Paused(bool),
    /// `U`: output recipe id + values.
    Data { recipe_id: u8, payload: Vec<u8> },
    /// `M` (v2).
    Text {
        message: String,
        source: String,
        level: u8,
    },
}

/// One packet split off a buffer: type code, payload, bytes consumed.
pub type SplitPacket<'a> = Option<(u8, &'a [u8], usize)>;

/// Splits one packet off the front of `buf`: `Ok(None)` when more bytes are
/// needed, else the type code, the payload and the bytes consumed.
pub fn split_packet(buf: &[u8]) -> Result<SplitPacket<'_>, RtdeError> {
    if buf.len() < 2 {
        return Ok(None);
    }
    let size = u16::from_be_bytes([buf[0], buf[1]]) as usize;
    if !(HEADER_BYTES..=MAX_PACKET_BYTES).contains(&size) {
        return Err(RtdeError::BadSize { size });
    }
    if buf.len() < size {
        return Ok(None);
    }
    Ok(Some((buf[2], &buf[HEADER_BYTES..size], size)))
}

fn frame(code: u8, payload: &[u8]) -> Vec<u8> {
    // Senders here never build more than MAX_PACKET_BYTES; clamp defensively
    // (a truncated string is better than a wrapped size field).
    let payload = &payload[..payload.len().min(MAX_PACKET_BYTES - HEADER_BYTES)];
    let size = (payload.len() + HEADER_BYTES) as u16;
    let mut out = Vec::with_capacity(size as usize);
    out.extend_from_slice(&size.to_be_bytes());
    out.push(code);
    out.extend_from_slice(payload);
    out
}

fn text_payload(message: &str, source: &str, level: u8) -> Vec<u8> {
    let m = &message.as_bytes()[..message.len().min(255)];
    let s = &source.as_bytes()[..source.len().min(255)];
    let mut p = vec![m.len() as u8];
    p.extend_from_slice(m);
    p.push(s.len() as u8);
    p.extend_from_slice(s);
    p.push(level);
    p
}

fn parse_text(code: u8, p: &[u8]) -> Result<(String, String, u8), RtdeError> {
    let bad = RtdeError::BadPayload {
        type_code: code,
        len: p.len(),
    };
    let ml = *p.first().ok_or(bad)? as usize;
    let m = p.get(1..1 + ml).ok_or(bad)?;
    let sl = *p.get(1 + ml).ok_or(bad)? as usize;
    let s = p.get(2 + ml..2 + ml + sl).ok_or(bad)?;
    let level = *p.get(2 + ml + sl).ok_or(bad)?;
    if p.len() != 3 + ml + sl {
        return Err(bad);
    }
    let utf = |b: &[u8]| {
        String::from_utf8(b.to_vec()).map_err(|_| RtdeError::NotUtf8 { type_code: code })
    };
    Ok((utf(m)?, utf(s)?, level))
}

fn utf8(code: u8, b: &[u8]) -> Result<String, RtdeError> {
    String::from_utf8(b.to_vec()).map_err(|_| RtdeError::NotUtf8 { type_code: code })
}

fn flag(code: u8, p: &[u8]) -> Result<bool, RtdeError> {
    match p {
        [b] => Ok(*b != 0),
        _ => Err(RtdeError::BadPayload {
            type_code: code,
            len: p.len(),
        }),
    }
}

fn empty(code: u8, p: &[u8]) -> Result<(), RtdeError> {
    if p.is_empty() {
        Ok(())
    } else {
        Err(RtdeError::BadPayload {
            type_code: code,
            len: p.len(),
        })
    }
}

impl ClientMessage {
    pub fn encode(&self) -> Vec<u8> {
        match self {
            ClientMessage::RequestProtocolVersion(v) => {
                frame(REQUEST_PROTOCOL_VERSION, &v.to_be_bytes())
            }
            ClientMessage::GetUrcontrolVersion => frame(GET_URCONTROL_VERSION, &[]),
            ClientMessage::SetupOutputs {
                frequency_hz,
                names,
            } => {
                let mut p = frequency_hz.to_be_bytes().to_vec();
                p.extend_from_slice(names.as_bytes());
                frame(CONTROL_PACKAGE_SETUP_OUTPUTS, &p)
            }
            ClientMessage::SetupInputs { names } => {
                frame(CONTROL_PACKAGE_SETUP_INPUTS, names.as_bytes())
            }
            ClientMessage::Start => frame(CONTROL_PACKAGE_START, &[]),
            ClientMessage::Pause => frame(CONTROL_PACKAGE_PAUSE, &[]),
            ClientMessage::Data { recipe_id, payload } => {
                let mut p = vec![*recipe_id];
                p.extend_from_slice(payload);
                frame(DATA_PACKAGE, &p)
            }
            ClientMessage::Text {
                message,
                source,
                level,
            } => frame(TEXT_MESSAGE, &text_payload(message, source, *level)),
        }
    }

    /// Decodes one packet's type and payload (from [`split_packet`]).
    pub fn decode(code: u8, p: &[u8]) -> Result<Self, RtdeError> {
        let bad = RtdeError::BadPayload {
            type_code: code,
            len: p.len(),
        };
        Ok(match code {
            REQUEST_PROTOCOL_VERSION => match p {
                [a, b] => ClientMessage::RequestProtocolVersion(u16::from_be_bytes([*a, *b])),
                _ => return Err(bad),
            },
            GET_URCONTROL_VERSION => {
                empty(code, p)?;
                ClientMessage::GetUrcontrolVersion
            }
            CONTROL_PACKAGE_SETUP_OUTPUTS => {
                if p.len() < 8 {
                    return Err(bad);
                }
                let mut f = [0u8; 8];
                f.copy_from_slice(&p[..8]);
                ClientMessage::SetupOutputs {
                    frequency_hz: f64::from_be_bytes(f),
                    names: utf8(code, &p[8..])?,
                }
            }
            CONTROL_PACKAGE_SETUP_INPUTS => ClientMessage::SetupInputs {
                names: utf8(code, p)?,
            },
            CONTROL_PACKAGE_START => {
                empty(code, p)?;
                ClientMessage::Start
            }
            CONTROL_PACKAGE_PAUSE => {
                empty(code, p)?;
                ClientMessage::Pause
            }
            DATA_PACKAGE => {
                let (&id, rest) = p.split_first().ok_or(bad)?;
                ClientMessage::Data {
                    recipe_id: id,
                    payload: rest.to_vec(),
                }
            }
            TEXT_MESSAGE => {
                let (message, source, level) = parse_text(code, p)?;
                ClientMessage::Text {
                    message,
                    source,
                    level,
                }
            }
            other => return Err(RtdeError::UnknownType { code: other }),
        })
    }
}

impl ControllerMessage {
    pub fn encode(&self) -> Vec<u8> {
        match self {
            ControllerMessage::ProtocolVersionAccepted(a) => {
                frame(REQUEST_PROTOCOL_VERSION, &[*a as u8])
            }
            ControllerMessage::UrcontrolVersion(v) => {
                let mut p = Vec::with_capacity(16);
                v.iter().for_each(|x| p.extend_from_slice(&x.to_be_bytes()));
                frame(GET_URCONTROL_VERSION, &p)
            }
            ControllerMessage::OutputSetup { recipe_id, types } => {
                let mut p = vec![*recipe_id];
                p.extend_from_slice(types.as_bytes());
                frame(CONTROL_PACKAGE_SETUP_OUTPUTS, &p)
            }
            ControllerMessage::InputSetup { recipe_id, types } => {
                let mut p = vec![*recipe_id];
                p.extend_from_slice(types.as_bytes());
                frame(CONTROL_PACKAGE_SETUP_INPUTS, &p)
            }
            ControllerMessage::Started(a) => frame(CONTROL_PACKAGE_START, &[*a as u8]),
            ControllerMessage::Paused(a) => frame(CONTROL_PACKAGE_PAUSE, &[*a as u8]),
            ControllerMessage::Data { recipe_id, payload } => {
                let mut p = vec![*recipe_id];
                p.extend_from_slice(payload);
                frame(DATA_PACKAGE, &p)
            }
            ControllerMessage::Text {
                message,
                source,
                level,
            } => frame(TEXT_MESSAGE, &text_payload(message, source, *level)),
        }
    }

    pub fn decode(code: u8, p: &[u8]) -> Result<Self, RtdeError> {
        let bad = RtdeError::BadPayload {
            type_code: code,
            len: p.len(),
        };
        Ok(match code {
            REQUEST_PROTOCOL_VERSION => ControllerMessage::ProtocolVersionAccepted(flag(code, p)?),
            GET_URCONTROL_VERSION => {
                if p.len() != 16 {
                    return Err(bad);
                }
                ControllerMessage::UrcontrolVersion(core::array::from_fn(|i| {
                    u32::from_be_bytes([p[4 * i], p[4 * i + 1], p[4 * i + 2], p[4 * i + 3]])
                }))
            }
            CONTROL_PACKAGE_SETUP_OUTPUTS => {
                let (&id, rest) = p.split_first().ok_or(bad)?;
                ControllerMessage::OutputSetup {
                    recipe_id: id,
                    types: utf8(code, rest)?,
                }
            }
            CONTROL_PACKAGE_SETUP_INPUTS => {
                let (&id, rest) = p.split_first().ok_or(bad)?;
                ControllerMessage::InputSetup {
                    recipe_id: id,
                    types: utf8(code, rest)?,
                }
            }
            CONTROL_PACKAGE_START => ControllerMessage::Started(flag(code, p)?),
            CONTROL_PACKAGE_PAUSE => ControllerMessage::Paused(flag(code, p)?),
            DATA_PACKAGE => {
                let (&id, rest) = p.split_first().ok_or(bad)?;
                ControllerMessage::Data {
                    recipe_id: id,
                    payload: rest.to_vec(),
                }
            }
            TEXT_MESSAGE => {
                let (message, source, level) = parse_text(code, p)?;
                ControllerMessage::Text {
                    message,
                    source,
                    level,
                }
            }
            other => return Err(RtdeError::UnknownType { code: other }),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn golden_vectors() {
        // V with protocol 2: size 5, 'V', 0x0002.
        let v = ClientMessage::RequestProtocolVersion(2);
        assert_eq!(v.encode(), [0, 5, b'V', 0, 2]);
        assert_eq!(
            split_packet(&v.encode()).unwrap(),
            Some((b'V', &[0u8, 2][..], 5))
        );
        assert_eq!(ClientMessage::decode(b'V', &[0, 2]).unwrap(), v);
        let ver = ControllerMessage::UrcontrolVersion([5, 11, 1, 108318]);
        let bytes = ver.encode();
        assert_eq!(&bytes[..3], &[0, 19, b'v']);
        assert_eq!(&bytes[3..7], &[0, 0, 0, 5]);
        assert_eq!(ControllerMessage::decode(b'v', &bytes[3..]).unwrap(), ver);
        let o = ClientMessage::SetupOutputs {
            frequency_hz: 500.0,
            names: "actual_q,".into(),
        };
        let b = o.encode();
        assert_eq!(&b[3..11], &500.0f64.to_be_bytes());
        assert_eq!(ClientMessage::decode(b'O', &b[3..]).unwrap(), o);
        let m = ControllerMessage::Text {
            message: "hi".into(),
            source: "sim".into(),
            level: 1,
        };
        let b = m.encode();
        assert_eq!(b, [0, 11, b'M', 2, b'h', b'i', 3, b's', b'i', b'm', 1]);
        assert_eq!(ControllerMessage::decode(b'M', &b[3..]).unwrap(), m);
    }

    #[test]
    fn negative_vectors() {
        assert_eq!(
            split_packet(&[0, 2, b'V']),
            Err(RtdeError::BadSize { size: 2 })
        );
        assert_eq!(
            split_packet(&[0xff, 0xff, b'V']),
            Err(RtdeError::BadSize { size: 65535 })
        );
        assert_eq!(split_packet(&[0, 5, b'V', 0]), Ok(None));
        assert!(ClientMessage::decode(b'V', &[2]).is_err());
        assert!(ClientMessage::decode(b'S', &[0]).is_err());
        assert!(ClientMessage::decode(b'x', &[]).is_err());
        assert!(ControllerMessage::decode(b'v', &[0; 15]).is_err());
        assert!(ControllerMessage::decode(b'M', &[5, b'a']).is_err());
        assert!(ClientMessage::decode(b'I', &[0xff, 0xfe]).is_err());
        assert_eq!(
            decode_values(&[VarType::Double], &[0; 7]),
            Err(RtdeError::RecipeMismatch {
                expected: 8,
                got: 7
            })
        );
    }

    #[test]
    fn values_round_trip() {
        let vals = [
            Value::Bool(true),
            Value::Uint8(7),
            Value::Uint32(0xdead_beef),
            Value::Uint64(u64::MAX - 3),
            Value::Int32(-5),
            Value::Double(-1.25),
            Value::Vector3d([1.0, 2.0, 3.0]),
            Value::Vector6d([1.0, -2.0, 3.0, 4.5, 5.0, 6.0]),
            Value::Vector6Int32([-1, 2, -3, 4, -5, 6]),
            Value::Vector6Uint32([1, 2, 3, 4, 5, 6]),
        ];
        let mut bytes = Vec::new();
        vals.iter().for_each(|v| v.encode(&mut bytes));
        let types: Vec<VarType> = vals.iter().map(|v| v.var_type()).collect();
        assert_eq!(bytes.len(), types.iter().map(|t| t.size()).sum::<usize>());
        assert_eq!(decode_values(&types, &bytes).unwrap(), vals);
        for t in VarType::ALL {
            assert_eq!(VarType::from_name(t.name()), Some(t));
        }
    }

    proptest::proptest! {
        #[test]
        fn random_bytes_never_panic(bytes in proptest::collection::vec(proptest::num::u8::ANY, 0..64)) {
            let mut buf = &bytes[..];
            while let Ok(Some((code, payload, used))) = split_packet(buf) {
                let _ = ClientMessage::decode(code, payload);
                let _ = ControllerMessage::decode(code, payload);
                buf = &buf[used..];
            }
            for code in [b'V', b'v', b'O', b'I', b'S', b'P', b'U', b'M'] {
                let _ = ClientMessage::decode(code, &bytes);
                let _ = ControllerMessage::decode(code, &bytes);
            }
            let _ = decode_values(&VarType::ALL, &bytes);
        }

        #[test]
        fn text_round_trips(m in "[ -~]{0,40}", s in "[a-z]{0,10}", level in 0u8..4) {
            let msg = ControllerMessage::Text { message: m, source: s, level };
            let b = msg.encode();
            let (code, p, used) = split_packet(&b).unwrap().unwrap();
            proptest::prop_assert_eq!(used, b.len());
            proptest::prop_assert_eq!(ControllerMessage::decode(code, p).unwrap(), msg);
        }
    }
}
