//! The OpenIGTLink codec against golden vectors packed by the C++ reference
//! library (Debian libopenigtlink-dev 1.11, tests/igtl/golden.cpp: header
//! version 1) and by pyigtl (tests/python/igtl_golden_v2.py: header version
//! 2 with metadata), plus round-trip and no-panic properties and every
//! refusal of the decoder.

use navi::igtl::codec::{crc64, QueryKind};
use navi::igtl::{
    Content, Header, IgtlError, Image, Message, MetaEntry, PointElement, Position, Status,
    StringMsg, Transform, HEADER_SIZE, MAX_BODY_SIZE,
};
use proptest::prelude::*;

const CPP_V1: &str = include_str!("../../tests/igtl/vectors_cpp_v1.txt");
const PYIGTL_V2: &str = include_str!("../../tests/igtl/vectors_pyigtl_v2.txt");
/// 1700000000 s + 0.5 s as the C++ library rounds it, and as pyigtl does.
const STAMP_CPP: u64 = 0x6553_f100_7fff_ffff;
const STAMP_PY: u64 = 0x6553_f100_8000_0000;

fn hex(s: &str) -> Vec<u8> {
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
        .collect()
}

fn vector(file: &str, name: &str) -> Vec<u8> {
    let line = file
        .lines()
        .find(|l| l.split(' ').next() == Some(name))
        .unwrap_or_else(|| panic!("no vector {name}"));
    hex(line.split(' ').nth(1).unwrap())
}

fn v1(device: &str, content: Content) -> Message {
    Message::v1(device, STAMP_CPP, content)
}

fn cpp_expected() -> Vec<(&'static str, Message)> {
    let name = |s: &str| s.to_string();
    vec![
        (
            "TRANSFORM",
            v1(
                "NeedleToRobot",
                Content::Transform(Transform {
                    matrix: [
                        [0.0, -1.0, 0.0, 10.5],
                        [1.0, 0.0, 0.0, -20.25],
                        [0.0, 0.0, 1.0, 300.125],
                    ],
                }),
            ),
        ),
        (
            "POSITION",
            v1(
                "Tool",
                Content::Position(Position {
                    position: [1.5, -2.0, 3.25],
                    quaternion: [0.0, 0.0, 0.6, 0.8],
                }),
            ),
        ),
        (
            "POINT",
            v1(
                "Plan",
                Content::Point(vec![
                    PointElement {
                        name: name("Entry"),
                        group: name("Fiducial"),
                        rgba: [255, 0, 0, 255],
                        position: [100.0, 20.5, -30.0],
                        radius: 2.5,
                        owner: name("CT"),
                    },
                    PointElement {
                        name: name("Target"),
                        group: name("Fiducial"),
                        rgba: [0, 255, 0, 128],
                        position: [120.0, 25.0, -90.0],
                        radius: 1.0,
                        owner: name("CT"),
                    },
                ]),
            ),
        ),
        (
            "STRING",
            v1(
                "JointAngles",
                Content::String(StringMsg {
                    encoding: 3,
                    bytes: b"q_rad 0.1 -0.2 0.3 0 0.5 -0.6".to_vec(),
                }),
            ),
        ),
        (
            "STATUS",
            v1(
                "Arm",
                Content::Status(Status {
                    code: 15,
                    subcode: -2,
                    error_name: name("EStop"),
                    status: name("arm stopped, brakes locked"),
                }),
            ),
        ),
        (
            "IMAGE",
            v1(
                "CT",
                Content::Image(Image {
                    image_version: 1,
                    components: 1,
                    scalar_type: 3,
                    endian: 1,
                    coordinate: 2,
                    size: [3, 2, 1],
                    matrix: [0.5, 0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 2.0, 1.0, 2.0, 3.0],
                    subvolume_offset: [0, 0, 0],
                    subvolume_size: [3, 2, 1],
                    data: vec![0, 40, 80, 120, 160, 200],
                }),
            ),
        ),
        (
            "GET_TRANS",
            v1(
                "NeedleToRobot",
                Content::Query {
                    kind: QueryKind::Get,
                    data_type: name("TRANS"),
                    body: vec![],
                },
            ),
        ),
        (
            "STT_TDATA",
            v1(
                "Tracker",
                Content::Query {
                    kind: QueryKind::Start,
                    data_type: name("TDATA"),
                    body: {
                        let mut b = vec![0, 0, 0, 50];
                        b.extend_from_slice(b"Robot");
                        b.resize(36, 0);
                        b
                    },
                },
            ),
        ),
        (
            "STP_TDATA",
            v1(
                "Tracker",
                Content::Query {
                    kind: QueryKind::Stop,
                    data_type: name("TDATA"),
                    body: vec![],
                },
            ),
        ),
        (
            "RTS_TDATA",
            v1(
                "Tracker",
                Content::Query {
                    kind: QueryKind::Ready,
                    data_type: name("TDATA"),
                    body: vec![0],
                },
            ),
        ),
    ]
}

fn py_expected() -> Vec<(&'static str, Message)> {
    let meta = |k: &str, v: &str| MetaEntry {
        key: k.into(),
        encoding: 3,
        value: v.as_bytes().to_vec(),
    };
    let v2 = |device: &str, metadata: Vec<MetaEntry>, content| Message {
        version: 2,
        device_name: device.into(),
        timestamp: STAMP_PY,
        message_id: 7,
        metadata,
        content,
    };
    vec![
        (
            "TRANSFORM",
            v2(
                "NeedleToRobot",
                vec![meta("Frame", "Robot"), meta("Unit", "mm")],
                Content::Transform(Transform {
                    matrix: [
                        [0.0, -1.0, 0.0, 10.5],
                        [1.0, 0.0, 0.0, -20.25],
                        [0.0, 0.0, 1.0, 300.125],
                    ],
                }),
            ),
        ),
        (
            "STRING",
            v2(
                "Command",
                vec![meta("Plan", "plan-1")],
                Content::String(StringMsg::new("EXECUTE plan-1")),
            ),
        ),
        (
            "STRING_EMPTY_META",
            v2(
                "Text",
                vec![],
                Content::String(StringMsg::new("no metadata")),
            ),
        ),
    ]
}

#[test]
fn golden_vectors_of_the_cpp_reference_library_v1() {
    for (name, expected) in cpp_expected() {
        let bytes = vector(CPP_V1, name);
        assert_eq!(expected.encode().unwrap(), bytes, "encode {name}");
        let (decoded, used) = Message::decode(&bytes).unwrap();
        assert_eq!(used, bytes.len(), "{name}");
        assert_eq!(decoded, expected, "decode {name}");
    }
}

#[test]
fn golden_vectors_of_pyigtl_v2_with_metadata() {
    for (name, expected) in py_expected() {
        let bytes = vector(PYIGTL_V2, name);
        assert_eq!(expected.encode().unwrap(), bytes, "encode {name}");
        let (decoded, used) = Message::decode(&bytes).unwrap();
        assert_eq!(used, bytes.len(), "{name}");
        assert_eq!(decoded, expected, "decode {name}");
    }
}

#[test]
fn crc64_is_ecma_182_as_openigtlink_computes_it() {
    // The C++ library's CRC of the TRANSFORM golden body (header bytes 50..58).
    let bytes = vector(CPP_V1, "TRANSFORM");
    let header_crc = u64::from_be_bytes(bytes[50..58].try_into().unwrap());
    assert_eq!(crc64(&bytes[HEADER_SIZE..]), header_crc);
    assert_eq!(crc64(&[]), 0);
}

#[test]
fn a_wrong_crc_is_refused() {
    let mut bytes = vector(CPP_V1, "STRING");
    let last = bytes.len() - 1;
    bytes[last] ^= 1;
    assert!(matches!(
        Message::decode(&bytes),
        Err(IgtlError::BadCrc { .. })
    ));
}

#[test]
fn a_body_size_beyond_the_bound_is_refused_before_reading_it() {
    let mut bytes = vector(CPP_V1, "STRING");
    bytes[42..50].copy_from_slice(&(MAX_BODY_SIZE + 1).to_be_bytes());
    assert_eq!(
        Header::decode(&bytes[..HEADER_SIZE]),
        Err(IgtlError::BodyTooLarge {
            size: MAX_BODY_SIZE + 1,
            max: MAX_BODY_SIZE
        })
    );
}

#[test]
fn an_unknown_type_is_refused_with_its_name() {
    let mut m = Message::decode(&vector(CPP_V1, "STRING"))
        .unwrap()
        .0
        .encode()
        .unwrap();
    m[2..14].copy_from_slice(b"NDARRAY\0\0\0\0\0");
    assert_eq!(
        Message::decode(&m).unwrap_err(),
        IgtlError::UnknownType("NDARRAY".into())
    );
}

#[test]
fn every_truncation_is_refused() {
    for (name, _) in cpp_expected() {
        let bytes = vector(CPP_V1, name);
        for n in 0..bytes.len() {
            assert!(Message::decode(&bytes[..n]).is_err(), "{name} cut at {n}");
        }
    }
}

#[test]
fn a_bad_version_and_malformed_bodies_are_refused() {
    let mut bytes = vector(CPP_V1, "TRANSFORM");
    bytes[1] = 3;
    assert_eq!(
        Message::decode(&bytes).unwrap_err(),
        IgtlError::BadVersion(3)
    );
    // A 47-byte TRANSFORM body with a correct CRC.
    let good = vector(CPP_V1, "TRANSFORM");
    let mut short = good[..HEADER_SIZE + 47].to_vec();
    short[42..50].copy_from_slice(&47u64.to_be_bytes());
    let crc = crc64(&short[HEADER_SIZE..]);
    short[50..58].copy_from_slice(&crc.to_be_bytes());
    assert!(matches!(
        Message::decode(&short),
        Err(IgtlError::Malformed { .. })
    ));
}

#[test]
fn encoding_refuses_names_that_do_not_fit() {
    let m = Message::v1(
        "a device name longer than twenty",
        0,
        Content::String(StringMsg::new("x")),
    );
    assert!(matches!(m.encode(), Err(IgtlError::TooLong { .. })));
}

fn name(max: usize) -> impl Strategy<Value = String> {
    proptest::string::string_regex(&format!("[ -~]{{0,{max}}}")).unwrap()
}

fn finite() -> impl Strategy<Value = f32> {
    -1e6f32..1e6f32
}

fn content() -> impl Strategy<Value = Content> {
    prop_oneof![
        proptest::array::uniform12(finite()).prop_map(|v| {
            let mut matrix = [[0f32; 4]; 3];
            for (i, x) in v.iter().enumerate() {
                matrix[i / 4][i % 4] = *x;
            }
            Content::Transform(Transform { matrix })
        }),
        (
            proptest::array::uniform3(finite()),
            proptest::array::uniform4(finite())
        )
            .prop_map(|(position, quaternion)| Content::Position(Position {
                position,
                quaternion
            })),
        proptest::collection::vec(
            (
                name(64),
                name(32),
                any::<[u8; 4]>(),
                proptest::array::uniform3(finite()),
                finite(),
                name(20)
            ),
            0..4
        )
        .prop_map(|v| Content::Point(
            v.into_iter()
                .map(
                    |(name, group, rgba, position, radius, owner)| PointElement {
                        name,
                        group,
                        rgba,
                        position,
                        radius,
                        owner
                    }
                )
                .collect()
        )),
        (any::<u16>(), proptest::collection::vec(any::<u8>(), 0..200))
            .prop_map(|(encoding, bytes)| Content::String(StringMsg { encoding, bytes })),
        (any::<u16>(), any::<i64>(), name(20), name(100)).prop_map(
            |(code, subcode, error_name, status)| {
                Content::Status(Status {
                    code,
                    subcode,
                    error_name,
                    status,
                })
            }
        ),
        (
            1u8..3,
            prop_oneof![Just(3u8), Just(5u8), Just(10u8)],
            1u16..4,
            1u16..4,
            proptest::array::uniform12(finite())
        )
            .prop_flat_map(|(components, scalar_type, a, b, matrix)| {
                let bytes = match scalar_type {
                    3 => 1,
                    5 => 2,
                    _ => 4,
                };
                let n = usize::from(a) * usize::from(b) * usize::from(components) * bytes;
                proptest::collection::vec(any::<u8>(), n).prop_map(move |data| {
                    Content::Image(Image {
                        image_version: 1,
                        components,
                        scalar_type,
                        endian: 1,
                        coordinate: 1,
                        size: [a, b, 1],
                        matrix,
                        subvolume_offset: [0, 0, 0],
                        subvolume_size: [a, b, 1],
                        data,
                    })
                })
            }),
        (
            prop_oneof![
                Just(QueryKind::Get),
                Just(QueryKind::Start),
                Just(QueryKind::Stop),
                Just(QueryKind::Ready)
            ],
            "[A-Z]{1,8}",
            proptest::collection::vec(any::<u8>(), 0..40)
        )
            .prop_map(|(kind, data_type, body)| Content::Query {
                kind,
                data_type,
                body
            }),
    ]
}

fn message() -> impl Strategy<Value = Message> {
    (
        1u16..=2,
        name(20),
        any::<u64>(),
        any::<u32>(),
        proptest::collection::vec(
            (
                "[a-zA-Z]{1,10}",
                any::<u16>(),
                proptest::collection::vec(any::<u8>(), 0..20),
            ),
            0..3,
        ),
        content(),
    )
        .prop_map(
            |(version, device_name, timestamp, id, meta, content)| Message {
                version,
                device_name,
                timestamp,
                message_id: if version == 2 { id } else { 0 },
                metadata: if version == 2 {
                    meta.into_iter()
                        .map(|(key, encoding, value)| MetaEntry {
                            key,
                            encoding,
                            value,
                        })
                        .collect()
                } else {
                    Vec::new()
                },
                content,
            },
        )
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]

    #[test]
    fn every_message_round_trips(m in message()) {
        let bytes = m.encode().unwrap();
        let (back, used) = Message::decode(&bytes).unwrap();
        prop_assert_eq!(used, bytes.len());
        prop_assert_eq!(back, m);
    }

    #[test]
    fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
        let _ = Message::decode(&bytes);
    }

    #[test]
    fn arbitrary_bodies_behind_a_valid_header_never_panic(
        version in 1u16..=2,
        ty in prop_oneof![Just("TRANSFORM"), Just("POSITION"), Just("POINT"), Just("STRING"),
                          Just("STATUS"), Just("IMAGE"), Just("GET_X"), Just("FOO")],
        body in proptest::collection::vec(any::<u8>(), 0..400),
    ) {
        // A correct CRC so the body parsers themselves are exercised.
        let mut bytes = Vec::new();
        bytes.extend_from_slice(&version.to_be_bytes());
        let mut t = ty.as_bytes().to_vec();
        t.resize(12, 0);
        bytes.extend_from_slice(&t);
        bytes.extend_from_slice(&[0u8; 20]);
        bytes.extend_from_slice(&0u64.to_be_bytes());
        bytes.extend_from_slice(&(body.len() as u64).to_be_bytes());
        bytes.extend_from_slice(&crc64(&body).to_be_bytes());
        bytes.extend_from_slice(&body);
        let _ = Message::decode(&bytes);
    }

    #[test]
    fn one_flipped_bit_is_refused(m in message(), bit in any::<prop::sample::Index>()) {
        let mut bytes = m.encode().unwrap();
        // Flip a bit of the body: the CRC catches it.
        let body_bits = (bytes.len() - HEADER_SIZE) * 8;
        prop_assume!(body_bits > 0);
        let b = HEADER_SIZE * 8 + bit.index(body_bits);
        bytes[b / 8] ^= 1 << (b % 8);
        let is_bad_crc = matches!(Message::decode(&bytes), Err(IgtlError::BadCrc { .. }));
        prop_assert!(is_bad_crc);
    }
}
