//! The primary/secondary interface's message packets (TCP 30002), the part
//! this crate needs: the controller sends `int32 length` (header included),
//! `uint8 type`; robot messages (type 20) carry `uint64 timestamp, int8
//! source, uint8 robot message type`, then a body. The emulator sends a
//! version message (3) on connect and a runtime-exception message (10:
//! `int32 line, int32 column, text`) for every refused program, the way the
//! controller reports `syntax_error_on_line` and
//! `compile_error_name_not_found`. A real controller also streams robot
//! state packages (type 16) at 10 Hz: the client skips them by length.
//!
//! [`ScriptClient`] sends URScript and collects those messages.

use crate::urscript::Command;
use std::io::{self, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::sync::mpsc::{self, Receiver};
use std::time::Duration;

/// The URScript port (primary interface; 30002 on a real controller).
pub const SCRIPT_PORT: u16 = 30002;
/// Largest primary packet accepted (a real robot state package is ~1.2 kB).
pub const MAX_PRIMARY_BYTES: usize = 65536;
pub const MESSAGE_TYPE_ROBOT_STATE: u8 = 16;
pub const MESSAGE_TYPE_ROBOT_MESSAGE: u8 = 20;
pub const ROBOT_MESSAGE_TEXT: u8 = 0;
pub const ROBOT_MESSAGE_VERSION: u8 = 3;
pub const ROBOT_MESSAGE_RUNTIME_EXCEPTION: u8 = 10;
/// Source byte the emulator puts in its messages (the controller's own code is
/// not documented here; clients should not depend on it).
pub const EMULATOR_SOURCE: i8 = -2;

/// A decoded robot message.
#[derive(Debug, Clone, PartialEq)]
pub enum PrimaryMessage {
    Version {
        project: String,
        major: u8,
        minor: u8,
        bugfix: i32,
        build: i32,
    },
    /// A refused or failed program (`syntax_error_on_line:...` etc.).
    RuntimeException {
        line: i32,
        column: i32,
        text: String,
    },
    Text(String),
}

fn robot_message(timestamp_us: u64, kind: u8, body: &[u8]) -> Vec<u8> {
    let len = 4 + 1 + 8 + 1 + 1 + body.len();
    let mut out = Vec::with_capacity(len);
    out.extend_from_slice(&(len as i32).to_be_bytes());
    out.push(MESSAGE_TYPE_ROBOT_MESSAGE);
    out.extend_from_slice(&timestamp_us.to_be_bytes());
    out.push(EMULATOR_SOURCE as u8);
    out.push(kind);
    out.extend_from_slice(body);
    out
}

impl PrimaryMessage {
    pub fn encode(&self, timestamp_us: u64) -> Vec<u8> {
        match self {
            PrimaryMessage::Version {
                project,
                major,
                minor,
                bugfix,
                build,
            } => {
                let p = &project.as_bytes()[..project.len().min(127)];
                let mut b = vec![p.len() as u8];
                b.extend_from_slice(p);
                b.push(*major);
                b.push(*minor);
                b.extend_from_slice(&bugfix.to_be_bytes());
                b.extend_from_slice(&build.to_be_bytes());
                b.extend_from_slice(b"emulated");
                robot_message(timestamp_us, ROBOT_MESSAGE_VERSION, &b)
            }
            PrimaryMessage::RuntimeException { line, column, text } => {
                let mut b = line.to_be_bytes().to_vec();
                b.extend_from_slice(&column.to_be_bytes());
                b.extend_from_slice(&text.as_bytes()[..text.len().min(4096)]);
                robot_message(timestamp_us, ROBOT_MESSAGE_RUNTIME_EXCEPTION, &b)
            }
            PrimaryMessage::Text(t) => robot_message(
                timestamp_us,
                ROBOT_MESSAGE_TEXT,
                &t.as_bytes()[..t.len().min(4096)],
            ),
        }
    }

    /// Decodes one packet (type byte onwards). `Ok(None)`: a packet this
    /// crate skips (robot state, other robot messages).
    pub fn decode(packet_type: u8, body: &[u8]) -> Result<Option<PrimaryMessage>, PrimaryError> {
        if packet_type != MESSAGE_TYPE_ROBOT_MESSAGE {
            return Ok(None);
        }
        let bad = PrimaryError::BadMessage { len: body.len() };
        if body.len() < 10 {
            return Err(bad);
        }
        let kind = body[9];
        let b = &body[10..];
        let i32_at = |i: usize| -> Result<i32, PrimaryError> {
            b.get(i..i + 4)
                .map(|s| i32::from_be_bytes([s[0], s[1], s[2], s[3]]))
                .ok_or(bad)
        };
        let text = |s: &[u8]| String::from_utf8_lossy(s).into_owned();
        Ok(Some(match kind {
            ROBOT_MESSAGE_VERSION => {
                let n = *b.first().ok_or(bad)? as usize;
                let project = text(b.get(1..1 + n).ok_or(bad)?);
                let major = *b.get(1 + n).ok_or(bad)?;
                let minor = *b.get(2 + n).ok_or(bad)?;
                PrimaryMessage::Version {
                    project,
                    major,
                    minor,
                    bugfix: i32_at(3 + n)?,
                    build: i32_at(7 + n)?,
                }
            }
            ROBOT_MESSAGE_RUNTIME_EXCEPTION => PrimaryMessage::RuntimeException {
                line: i32_at(0)?,
                column: i32_at(4)?,
                text: text(b.get(8..).ok_or(bad)?),
            },
            ROBOT_MESSAGE_TEXT => PrimaryMessage::Text(text(b)),
            _ => return Ok(None),
        }))
    }
}

/// Primary-interface framing errors.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum PrimaryError {
    /// Declared length outside 5..=MAX_PRIMARY_BYTES.
    BadLength { len: i64 },
    /// A robot message too short for its fields.
    BadMessage { len: usize },
}

impl core::fmt::Display for PrimaryError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            PrimaryError::BadLength { len } => write!(
                f,
                "primary packet length {len} outside 5..={MAX_PRIMARY_BYTES}: not a UR primary interface?"
            ),
            PrimaryError::BadMessage { len } => {
                write!(f, "robot message of {len} bytes is too short for its fields")
            }
        }
    }
}

impl std::error::Error for PrimaryError {}

/// Splits one primary packet off `buf`: `(type, body after the type byte, used)`.
/// One packet split off a buffer: type, body, bytes consumed.
pub type SplitPacket<'a> = Option<(u8, &'a [u8], usize)>;

pub fn split_primary(buf: &[u8]) -> Result<SplitPacket<'_>, PrimaryError> {
    if buf.len() < 4 {
        return Ok(None);
    }
    let len = i32::from_be_bytes([buf[0], buf[1], buf[2], buf[3]]) as i64;
    if !(5..=MAX_PRIMARY_BYTES as i64).contains(&len) {
        return Err(PrimaryError::BadLength { len });
    }
    let len = len as usize;
    if buf.len() < len {
        return Ok(None);
    }
    Ok(Some((buf[4], &buf[5..len], len)))
}

/// URScript text for a program: one line for one command, else a
/// `def navi_program(): ... end` block (a new program replaces the running one).
pub fn program_text(commands: &[Command]) -> String {
    if let [one] = commands {
        return format!("{}\n", one.to_urscript());
    }
    let mut s = String::from("def navi_program():\n");
    for c in commands {
        s.push_str("  ");
        s.push_str(&c.to_urscript());
        s.push('\n');
    }
    s.push_str("end\n");
    s
}

/// Sends URScript to the primary port; a reader thread collects the
/// controller's messages (errors of refused programs).
pub struct ScriptClient {
    stream: TcpStream,
    messages: Receiver<Result<PrimaryMessage, String>>,
}

impl ScriptClient {
    pub fn connect(addr: SocketAddr, timeout: Duration) -> io::Result<Self> {
        let stream = TcpStream::connect_timeout(&addr, timeout)?;
        stream.set_nodelay(true)?;
        stream.set_write_timeout(Some(Duration::from_secs(2)))?;
        let mut reader = stream.try_clone()?;
        let (tx, rx) = mpsc::channel();
        std::thread::Builder::new()
            .name("ur5-primary-reader".into())
            .spawn(move || {
                let mut buf = Vec::new();
                let mut chunk = [0u8; 4096];
                loop {
                    match reader.read(&mut chunk) {
                        Ok(0) | Err(_) => {
                            let _ = tx.send(Err("primary interface connection closed".into()));
                            return;
                        }
                        Ok(n) => buf.extend_from_slice(&chunk[..n]),
                    }
                    loop {
                        match split_primary(&buf) {
                            Ok(Some((t, body, used))) => {
                                match PrimaryMessage::decode(t, body) {
                                    Ok(Some(m)) => {
                                        if tx.send(Ok(m)).is_err() {
                                            return;
                                        }
                                    }
                                    Ok(None) => {}
                                    Err(e) => {
                                        let _ = tx.send(Err(e.to_string()));
                                    }
                                }
                                buf.drain(..used);
                            }
                            Ok(None) => break,
                            Err(e) => {
                                let _ = tx.send(Err(e.to_string()));
                                return;
                            }
                        }
                    }
                }
            })?;
        Ok(ScriptClient {
            stream,
            messages: rx,
        })
    }

    /// Sends one program (see [`program_text`]).
    pub fn send(&mut self, commands: &[Command]) -> io::Result<()> {
        self.send_raw(&program_text(commands))
    }

    /// Sends text as is (a line or a `def` block, newline-terminated).
    pub fn send_raw(&mut self, text: &str) -> io::Result<()> {
        self.stream.write_all(text.as_bytes())
    }

    /// Messages received so far (`Err`: the connection broke or sent garbage).
    pub fn poll_messages(&self) -> Vec<Result<PrimaryMessage, String>> {
        self.messages.try_iter().collect()
    }

    /// The next message within `timeout`.
    pub fn wait_message(&self, timeout: Duration) -> Option<Result<PrimaryMessage, String>> {
        self.messages.recv_timeout(timeout).ok()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_round_trip() {
        for m in [
            PrimaryMessage::Version {
                project: "URControl".into(),
                major: 5,
                minor: 11,
                bugfix: 1,
                build: 7,
            },
            PrimaryMessage::RuntimeException {
                line: 3,
                column: 1,
                text: "syntax_error_on_line:3:x:".into(),
            },
            PrimaryMessage::Text("hello".into()),
        ] {
            let b = m.encode(42);
            let (t, body, used) = split_primary(&b).unwrap().unwrap();
            assert_eq!(used, b.len());
            assert_eq!(PrimaryMessage::decode(t, body).unwrap(), Some(m));
        }
        assert!(split_primary(&[0, 0, 0, 1, 0]).is_err());
        assert!(split_primary(&[0xff, 0, 0, 1, 0]).is_err());
        assert_eq!(PrimaryMessage::decode(16, &[1, 2, 3]).unwrap(), None);
    }

    proptest::proptest! {
        #[test]
        fn random_bytes_never_panic(bytes in proptest::collection::vec(proptest::num::u8::ANY, 0..64)) {
            let mut buf = &bytes[..];
            while let Ok(Some((t, body, used))) = split_primary(buf) {
                let _ = PrimaryMessage::decode(t, body);
                buf = &buf[used..];
            }
            let _ = PrimaryMessage::decode(20, &bytes);
        }
    }
}
