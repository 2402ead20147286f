//! RTDE client: protocol-2 negotiation, the controller version, the state
//! recipe [`super::STATE_RECIPE`] at the controller's rate (500 Hz for major
//! version > 3, else 125 Hz), start, and the data packages as
//! [`RobotState`]s. Every read is bounded by a timeout.

use super::codec::{self, ClientMessage, ControllerMessage, Value, VarType};
use super::{RobotMode, RobotState, RuntimeState, SafetyMode, STATE_RECIPE};
use std::io::{self, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::{Duration, Instant};

/// Client failures, each with what to do.
#[derive(Debug)]
#[non_exhaustive]
pub enum ClientError {
    Io {
        what: &'static str,
        err: io::Error,
    },
    Protocol(codec::RtdeError),
    /// The controller refused a step (`what`).
    Refused {
        what: &'static str,
    },
    /// Variables the controller does not know.
    NotFound {
        names: Vec<String>,
    },
    /// A variable with another type than the RTDE guide's.
    WrongType {
        name: String,
        got: String,
    },
    /// Nothing arrived within the timeout.
    Timeout {
        waited: Duration,
    },
    /// The controller closed the connection.
    Closed,
    /// A reply of the wrong kind.
    Unexpected {
        wanted: &'static str,
    },
}

impl core::fmt::Display for ClientError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            ClientError::Io { what, err } => write!(
                f,
                "RTDE {what}: {err} (is the controller reachable on TCP 30004?)"
            ),
            ClientError::Protocol(e) => write!(f, "{e}"),
            ClientError::Refused { what } => write!(f, "the controller refused {what}"),
            ClientError::NotFound { names } => write!(
                f,
                "the controller does not know the variables {names:?}: check its software version"
            ),
            ClientError::WrongType { name, got } => {
                write!(f, "variable {name} has type {got}, not the RTDE guide's")
            }
            ClientError::Timeout { waited } => write!(
                f,
                "no RTDE data within {} ms: the controller stalled or the link is down",
                waited.as_millis()
            ),
            ClientError::Closed => write!(f, "the controller closed the RTDE connection"),
            ClientError::Unexpected { wanted } => {
                write!(f, "unexpected RTDE reply, wanted {wanted}")
            }
        }
    }
}

impl std::error::Error for ClientError {}

impl From<codec::RtdeError> for ClientError {
    fn from(e: codec::RtdeError) -> Self {
        ClientError::Protocol(e)
    }
}

/// A connected, started RTDE session.
pub struct RtdeClient {
    stream: TcpStream,
    buf: Vec<u8>,
    types: Vec<VarType>,
    recipe_id: u8,
    version: [u32; 4],
    frequency_hz: f64,
    /// Text messages the controller sent (`M`), oldest first.
    pub messages: Vec<String>,
}

const STATE_TYPES: [VarType; 7] = [
    VarType::Double,
    VarType::Vector6d,
    VarType::Vector6d,
    VarType::Vector6d,
    VarType::Int32,
    VarType::Int32,
    VarType::Uint32,
];

impl RtdeClient {
    /// Connects and negotiates; every step bounded by `timeout`.
    pub fn connect(addr: SocketAddr, timeout: Duration) -> Result<Self, ClientError> {
        let stream = TcpStream::connect_timeout(&addr, timeout).map_err(|err| ClientError::Io {
            what: "connect",
            err,
        })?;
        let _ = stream.set_nodelay(true);
        let mut c = RtdeClient {
            stream,
            buf: Vec::new(),
            types: Vec::new(),
            recipe_id: 0,
            version: [0; 4],
            frequency_hz: 0.0,
            messages: Vec::new(),
        };
        c.send(&ClientMessage::RequestProtocolVersion(
            codec::PROTOCOL_VERSION,
        ))?;
        match c.reply(timeout)? {
            ControllerMessage::ProtocolVersionAccepted(true) => {}
            ControllerMessage::ProtocolVersionAccepted(false) => {
                return Err(ClientError::Refused {
                    what: "RTDE protocol version 2",
                })
            }
            _ => return Err(ClientError::Unexpected { wanted: "V" }),
        }
        c.send(&ClientMessage::GetUrcontrolVersion)?;
        c.version = match c.reply(timeout)? {
            ControllerMessage::UrcontrolVersion(v) => v,
            _ => return Err(ClientError::Unexpected { wanted: "v" }),
        };
        c.frequency_hz = if c.version[0] > 3 { 500.0 } else { 125.0 };
        c.send(&ClientMessage::SetupOutputs {
            frequency_hz: c.frequency_hz,
            names: STATE_RECIPE.join(","),
        })?;
        let (id, types) = match c.reply(timeout)? {
            ControllerMessage::OutputSetup { recipe_id, types } => (recipe_id, types),
            _ => return Err(ClientError::Unexpected { wanted: "O" }),
        };
        let types: Vec<&str> = types.split(',').collect();
        let missing: Vec<String> = STATE_RECIPE
            .iter()
            .zip(types.iter().chain(std::iter::repeat(&"NOT_FOUND")))
            .filter(|(_, t)| **t == "NOT_FOUND")
            .map(|(n, _)| n.to_string())
            .collect();
        if !missing.is_empty() || id == 0 {
            return Err(ClientError::NotFound { names: missing });
        }
        for ((name, got), want) in STATE_RECIPE.iter().zip(&types).zip(STATE_TYPES) {
            if *got != want.name() {
                return Err(ClientError::WrongType {
                    name: name.to_string(),
                    got: got.to_string(),
                });
            }
        }
        c.types = STATE_TYPES.to_vec();
        c.recipe_id = id;
        c.send(&ClientMessage::Start)?;
        match c.reply(timeout)? {
            ControllerMessage::Started(true) => Ok(c),
            ControllerMessage::Started(false) => Err(ClientError::Refused { what: "start" }),
            _ => Err(ClientError::Unexpected { wanted: "S" }),
        }
    }

    /// `[major, minor, bugfix, build]`.
    pub fn controller_version(&self) -> [u32; 4] {
        self.version
    }

    pub fn frequency_hz(&self) -> f64 {
        self.frequency_hz
    }

    fn send(&mut self, m: &ClientMessage) -> Result<(), ClientError> {
        self.stream
            .write_all(&m.encode())
            .map_err(|err| ClientError::Io { what: "send", err })
    }

    /// Next message other than `M` (those are kept in `messages`).
    fn reply(&mut self, timeout: Duration) -> Result<ControllerMessage, ClientError> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some((code, payload, used)) = codec::split_packet(&self.buf)? {
                let m = ControllerMessage::decode(code, payload);
                self.buf.drain(..used);
                match m? {
                    ControllerMessage::Text { message, .. } => self.messages.push(message),
                    other => return Ok(other),
                }
                continue;
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(ClientError::Timeout { waited: timeout });
            }
            let _ = self.stream.set_read_timeout(Some(left));
            let mut chunk = [0u8; 4096];
            match self.stream.read(&mut chunk) {
                Ok(0) => return Err(ClientError::Closed),
                Ok(n) => self.buf.extend_from_slice(&chunk[..n]),
                Err(e)
                    if matches!(
                        e.kind(),
                        io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut
                    ) =>
                {
                    return Err(ClientError::Timeout { waited: timeout })
                }
                Err(err) => {
                    return Err(ClientError::Io {
                        what: "receive",
                        err,
                    })
                }
            }
        }
    }

    /// The next state data package within `timeout`.
    pub fn recv_state(&mut self, timeout: Duration) -> Result<RobotState, ClientError> {
        loop {
            match self.reply(timeout)? {
                ControllerMessage::Data { recipe_id, payload } if recipe_id == self.recipe_id => {
                    return decode_state(&self.types, &payload);
                }
                ControllerMessage::Data { .. } => continue,
                _ => return Err(ClientError::Unexpected { wanted: "U" }),
            }
        }
    }

    /// The newest state: waits for one package, then drains what is queued.
    pub fn latest_state(&mut self, timeout: Duration) -> Result<RobotState, ClientError> {
        let mut s = self.recv_state(timeout)?;
        let _ = self.stream.set_nonblocking(true);
        let mut chunk = [0u8; 16384];
        while let Ok(n) = self.stream.read(&mut chunk) {
            if n == 0 {
                break;
            }
            self.buf.extend_from_slice(&chunk[..n]);
        }
        let _ = self.stream.set_nonblocking(false);
        while let Some((code, _, _)) = codec::split_packet(&self.buf)? {
            if code != codec::DATA_PACKAGE {
                break;
            }
            s = self.recv_state(timeout)?;
        }
        Ok(s)
    }

    /// Pauses the data stream.
    pub fn pause(&mut self, timeout: Duration) -> Result<(), ClientError> {
        self.send(&ClientMessage::Pause)?;
        loop {
            match self.reply(timeout)? {
                ControllerMessage::Paused(true) => return Ok(()),
                ControllerMessage::Paused(false) => {
                    return Err(ClientError::Refused { what: "pause" })
                }
                ControllerMessage::Data { .. } => continue,
                _ => return Err(ClientError::Unexpected { wanted: "P" }),
            }
        }
    }
}

fn decode_state(types: &[VarType], payload: &[u8]) -> Result<RobotState, ClientError> {
    let v = codec::decode_values(types, payload)?;
    match v[..] {
        [Value::Double(t), Value::Vector6d(q), Value::Vector6d(qd), Value::Vector6d(pose), Value::Int32(rm), Value::Int32(sm), Value::Uint32(rs)] => {
            Ok(RobotState {
                timestamp_s: t,
                actual_q_rad: q,
                actual_qd_rad_s: qd,
                actual_tcp_pose: pose,
                robot_mode: RobotMode::from_raw(rm),
                safety_mode: SafetyMode::from_raw(sm),
                runtime_state: RuntimeState::from_raw(rs),
            })
        }
        _ => Err(ClientError::Unexpected {
            wanted: "state recipe values",
        }),
    }
}
