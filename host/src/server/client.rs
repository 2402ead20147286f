//! The client end of the server's socket API (what the CLI uses when a
//! `navi serve` runs): one request at a time, events skipped.

use std::io::{BufRead, BufReader, Write};
use std::os::unix::net::UnixStream;
use std::path::Path;
use std::time::Duration;

use navi_protocol::i2c::JointMode;
use serde_json::{json, Value};

use super::API_VERSION;
use crate::arm::{mode_name, ArmError, MoveReport, StatusOut};

/// Longest wait for one reply (a move lasts at most 65.5 s, plus mode
/// changes on both sides).
pub const REPLY_WAIT: Duration = Duration::from_secs(120);

/// A connection to a running server.
pub struct ServerClient {
    reader: BufReader<UnixStream>,
    writer: UnixStream,
    next_id: u64,
    /// The server's hello (port, joint count, notes, incidents, lease).
    pub hello: Value,
}

fn server_err(what: impl std::fmt::Display) -> ArmError {
    ArmError::Server(what.to_string())
}

impl ServerClient {
    /// Connects to the server at `path`, reads its hello and names this
    /// client `name`.
    pub fn connect(path: &Path, name: &str) -> Result<Self, ArmError> {
        let stream = UnixStream::connect(path).map_err(|e| {
            server_err(format!(
                "no navi serve answers on {}: {e}; start one with `navi serve`, or use --port",
                path.display()
            ))
        })?;
        stream
            .set_read_timeout(Some(REPLY_WAIT))
            .map_err(server_err)?;
        let writer = stream.try_clone().map_err(server_err)?;
        let mut c = Self {
            reader: BufReader::new(stream),
            writer,
            next_id: 1,
            hello: Value::Null,
        };
        let hello = c.read_line()?;
        if hello["event"] != "hello" || hello["api"] != API_VERSION {
            return Err(server_err(format!(
                "{} does not speak navi API v{API_VERSION}: {hello}",
                path.display()
            )));
        }
        c.hello = hello;
        c.call(json!({"cmd": "hello", "name": name}))?;
        Ok(c)
    }

    fn read_line(&mut self) -> Result<Value, ArmError> {
        let mut line = String::new();
        match self.reader.read_line(&mut line) {
            Ok(0) => Err(server_err(
                "the server closed the connection (it stopped or lost the arm)",
            )),
            Ok(_) => serde_json::from_str(&line)
                .map_err(|e| server_err(format!("bad line from the server: {e}: {line}"))),
            Err(e) => Err(server_err(format!("reading from the server: {e}"))),
        }
    }

    /// Sends one request (an object with `"cmd"`) and returns its result;
    /// a refusal becomes [`ArmError::Server`] with the server's text.
    pub fn call(&mut self, mut req: Value) -> Result<Value, ArmError> {
        let id = self.next_id;
        self.next_id += 1;
        req["v"] = json!(API_VERSION);
        req["id"] = json!(id);
        let mut line = req.to_string();
        line.push('\n');
        self.writer
            .write_all(line.as_bytes())
            .map_err(|e| server_err(format!("writing to the server: {e}")))?;
        loop {
            let v = self.read_line()?;
            if v["id"] != json!(id) {
                continue; // an event, or a reply to nobody
            }
            if v["ok"] == json!(true) {
                return Ok(v["result"].clone());
            }
            return Err(server_err(
                v["error"]
                    .as_str()
                    .unwrap_or("the server refused")
                    .to_string(),
            ));
        }
    }

    /// The next event line (one without `"id"`: telemetry, move_done,
    /// incident), after a `subscribe`; waits at most [`REPLY_WAIT`].
    pub fn next_event(&mut self) -> Result<Value, ArmError> {
        loop {
            let v = self.read_line()?;
            if v.get("event").is_some() && v.get("id").is_none() {
                return Ok(v);
            }
        }
    }

    /// The arm's state.
    pub fn status(&mut self) -> Result<StatusOut, ArmError> {
        let v = self.call(json!({"cmd": "status"}))?;
        serde_json::from_value(v).map_err(server_err)
    }

    /// A checked move (see [`crate::arm::Arm::execute`]).
    pub fn execute(
        &mut self,
        q_rad: &[f64],
        time_s: Option<f64>,
        then: JointMode,
    ) -> Result<MoveReport, ArmError> {
        // JSON has no NaN or infinity: refuse such numbers here, with the
        // same words as the host check.
        crate::arm::moves::check_finite(q_rad, time_s)?;
        let v = self.call(json!({
            "cmd": "move", "q_rad": q_rad, "time_s": time_s, "then": mode_name(then)
        }))?;
        serde_json::from_value(v).map_err(server_err)
    }

    /// Any request returning a [`StatusOut`].
    pub fn status_call(&mut self, req: Value) -> Result<StatusOut, ArmError> {
        let v = self.call(req)?;
        serde_json::from_value(v).map_err(server_err)
    }
}
