//! Shared by the `web_*` tests: a `navi web` process on its own emulated
//! arm (in-process server on a private socket, an OS-chosen port) and a
//! tiny HTTP/1.1 client over a TcpStream (no client crate needed).
#![allow(dead_code)]

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

pub const NAVI: &str = env!("CARGO_BIN_EXE_navi");

/// One emulated arm at a time (each runs in real time against the master's
/// watchdog; two cores).
static ONE_ARM: std::sync::Mutex<()> = std::sync::Mutex::new(());

pub fn one_arm() -> std::sync::MutexGuard<'static, ()> {
    ONE_ARM.lock().unwrap_or_else(|e| e.into_inner())
}

/// A running `navi web`, killed and reaped on drop.
pub struct Web {
    pub child: Child,
    /// `host:port` it listens on.
    pub addr: String,
    /// The full URL it printed (with `?token=` when given).
    pub url: String,
    pub socket: PathBuf,
    _dir: TempDir,
}

impl Drop for Web {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

pub struct TempDir(pub PathBuf);
impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

pub fn temp_dir(tag: &str) -> TempDir {
    let d = std::env::temp_dir().join(format!("navi-web-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    TempDir(d)
}

/// Starts `navi web` with `extra` arguments; waits for its `web URL` line.
pub fn start(tag: &str, extra: &[&str]) -> Web {
    let dir = temp_dir(tag);
    let socket = dir.0.join("navi.sock");
    let mut child = Command::new(NAVI)
        .arg("--server")
        .arg(&socket)
        .args(["web", "--emulated"])
        .args(extra)
        .current_dir(&dir.0)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("navi starts");
    let mut out = BufReader::new(child.stdout.take().unwrap());
    let mut url = String::new();
    for _ in 0..4 {
        let mut line = String::new();
        if out.read_line(&mut line).unwrap_or(0) == 0 {
            break;
        }
        if let Some(u) = line.strip_prefix("web ") {
            url = u.trim().to_string();
            break;
        }
    }
    assert!(url.starts_with("http://"), "navi web printed its URL");
    // Keep reading stdout so the child never blocks on a full pipe.
    std::thread::spawn(move || {
        let mut sink = String::new();
        let _ = out.read_to_string(&mut sink);
    });
    let addr = url
        .trim_start_matches("http://")
        .split('/')
        .next()
        .unwrap()
        .to_string();
    let addr = addr.replace("0.0.0.0", "127.0.0.1");
    Web {
        child,
        addr,
        url,
        socket,
        _dir: dir,
    }
}

/// One HTTP response.
#[derive(Debug)]
pub struct Resp {
    pub status: u16,
    pub head: String,
    pub body: String,
}

impl Resp {
    pub fn json(&self) -> serde_json::Value {
        serde_json::from_str(&self.body).unwrap_or(serde_json::Value::Null)
    }
}

/// Sends one request (`Connection: close`) with `headers` (`Name: value`).
pub fn http(addr: &str, method: &str, path: &str, headers: &[&str], body: &[u8]) -> Resp {
    let mut s = TcpStream::connect(addr).expect("connect to navi web");
    s.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    let mut req = format!("{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n");
    for h in headers {
        req.push_str(h);
        req.push_str("\r\n");
    }
    req.push_str(&format!("Content-Length: {}\r\n\r\n", body.len()));
    s.write_all(req.as_bytes()).unwrap();
    s.write_all(body).unwrap();
    let mut raw = Vec::new();
    let _ = s.read_to_end(&mut raw);
    let text = String::from_utf8_lossy(&raw).to_string();
    let (head, body) = text.split_once("\r\n\r\n").unwrap_or((&text, ""));
    let status = head
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    Resp {
        status,
        head: head.to_string(),
        body: body.to_string(),
    }
}

/// Waits until the view has a status from the arm server.
pub fn wait_status(addr: &str, headers: &[&str]) -> serde_json::Value {
    for _ in 0..200 {
        let r = http(addr, "GET", "/api/status", headers, b"");
        if r.status == 200 {
            return r.json();
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    panic!("navi web never got a status from its arm server");
}

/// Every joint E-stopped and locked (fault Estop, brake locked, not moving).
pub fn all_estopped(status: &serde_json::Value) -> bool {
    let joints = status["joints"].as_array().cloned().unwrap_or_default();
    joints.len() == 6
        && joints
            .iter()
            .all(|j| j["fault"] == "Estop" && j["brake"] == "Locked" && j["mode"] == "faulted")
}
