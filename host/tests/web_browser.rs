//! The live view in a real browser: Debian's headless `chromium` driven over
//! the DevTools protocol (CDP, a WebSocket; client: tungstenite). Checks
//! that the page loads with no console errors, the 3D canvas shows the arm
//! (link-coloured pixels, at the emulated arm's angles), the joint panel
//! lists six joints, a move started from the CLI shows within a second,
//! and a mouse click on E-STOP leaves every emulated joint E-stopped and
//! locked (read back from the arm server's own socket, not the page).
//!
//! Without chromium the test prints "skipped: chromium missing" and passes,
//! unless `NAVI_REQUIRE_CHROMIUM=1` (CI) makes that a failure. A screenshot
//! is written to `target/web-screenshots/live-view.png` (or
//! `$NAVI_WEB_SCREENSHOT_DIR`).

mod web_support;
use web_support::*;

use base64::Engine as _;
use serde_json::{json, Value};
use std::io::{BufRead, BufReader, Write};
use std::net::TcpStream;
use std::os::unix::net::UnixStream;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use tungstenite::stream::MaybeTlsStream;
use tungstenite::{Message, WebSocket};

fn find_chromium() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("NAVI_CHROMIUM") {
        return Some(PathBuf::from(p));
    }
    let path = std::env::var_os("PATH")?;
    for dir in std::env::split_paths(&path) {
        for name in ["chromium", "chromium-browser", "google-chrome"] {
            let p = dir.join(name);
            if p.is_file() {
                return Some(p);
            }
        }
    }
    None
}

struct Browser {
    child: Child,
    _profile: TempDir,
}
impl Drop for Browser {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A CDP session on one page: requests with ids, events collected.
struct Cdp {
    ws: WebSocket<MaybeTlsStream<TcpStream>>,
    next_id: u64,
    /// Console errors and uncaught exceptions, as text.
    errors: Vec<String>,
}

impl Cdp {
    fn note(&mut self, v: &Value) {
        match v["method"].as_str() {
            Some("Runtime.exceptionThrown") => self
                .errors
                .push(format!("exception: {}", v["params"]["exceptionDetails"])),
            Some("Runtime.consoleAPICalled") if v["params"]["type"] == "error" => self
                .errors
                .push(format!("console.error: {}", v["params"]["args"])),
            Some("Log.entryAdded") if v["params"]["entry"]["level"] == "error" => self
                .errors
                .push(format!("log: {}", v["params"]["entry"]["text"])),
            _ => {}
        }
    }

    fn call(&mut self, method: &str, params: Value) -> Value {
        let id = self.next_id;
        self.next_id += 1;
        let msg = json!({"id": id, "method": method, "params": params}).to_string();
        self.ws.send(Message::Text(msg.into())).expect("CDP send");
        let t0 = Instant::now();
        loop {
            assert!(
                t0.elapsed() < Duration::from_secs(60),
                "CDP {method} answered"
            );
            let m = match self.ws.read() {
                Ok(m) => m,
                Err(tungstenite::Error::Io(e))
                    if e.kind() == std::io::ErrorKind::WouldBlock
                        || e.kind() == std::io::ErrorKind::TimedOut =>
                {
                    continue
                }
                Err(e) => panic!("CDP read: {e}"),
            };
            let Message::Text(t) = m else { continue };
            let v: Value = serde_json::from_str(t.as_str()).expect("CDP JSON");
            if v["id"] == json!(id) {
                assert!(v["error"].is_null(), "CDP {method}: {}", v["error"]);
                return v["result"].clone();
            }
            self.note(&v);
        }
    }

    /// Evaluates `expr` in the page and returns its JSON value.
    fn eval(&mut self, expr: &str) -> Value {
        let r = self.call(
            "Runtime.evaluate",
            json!({"expression": expr, "returnByValue": true, "awaitPromise": true}),
        );
        assert!(
            r["exceptionDetails"].is_null(),
            "{expr}: {}",
            r["exceptionDetails"]
        );
        r["result"]["value"].clone()
    }

    fn wait_for(&mut self, what: &str, expr: &str, limit: Duration) -> Value {
        let t0 = Instant::now();
        loop {
            let v = self.eval(expr);
            if v["ok"] == json!(true) {
                return v;
            }
            assert!(t0.elapsed() < limit, "{what} within {limit:?}; last {v}");
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    fn click(&mut self, x: f64, y: f64) {
        for kind in ["mousePressed", "mouseReleased"] {
            self.call(
                "Input.dispatchMouseEvent",
                json!({"type": kind, "x": x, "y": y, "button": "left", "clickCount": 1}),
            );
        }
    }
}

fn launch(chromium: &PathBuf) -> (Browser, String) {
    let profile = temp_dir("chromium-profile");
    let mut child = Command::new(chromium)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--no-first-run",
            "--hide-scrollbars",
            "--window-size=1280,900",
            "--remote-debugging-port=0",
            "--remote-debugging-address=127.0.0.1",
        ])
        .arg(format!("--user-data-dir={}", profile.0.display()))
        .arg("about:blank")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("chromium starts");
    let stderr = child.stderr.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            if let Some(rest) = line.split("DevTools listening on ").nth(1) {
                let _ = tx.send(rest.trim().to_string());
            }
        }
    });
    let browser_ws = rx
        .recv_timeout(Duration::from_secs(60))
        .expect("chromium prints its DevTools address");
    // ws://127.0.0.1:PORT/devtools/browser/ID -> the page target's socket.
    let host = browser_ws
        .trim_start_matches("ws://")
        .split('/')
        .next()
        .unwrap()
        .to_string();
    let mut page_ws = None;
    for _ in 0..100 {
        let list = http(&host, "GET", "/json/list", &[], b"").json();
        page_ws = list.as_array().and_then(|l| {
            l.iter()
                .find(|t| t["type"] == "page")
                .and_then(|t| t["webSocketDebuggerUrl"].as_str().map(String::from))
        });
        if page_ws.is_some() {
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    (
        Browser {
            child,
            _profile: profile,
        },
        page_ws.expect("a page target"),
    )
}

/// The arm server's status, asked on its own socket (not through the page).
fn server_status(socket: &std::path::Path) -> Value {
    let s = UnixStream::connect(socket).expect("arm server socket");
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let mut w = s.try_clone().unwrap();
    writeln!(w, r#"{{"v":1,"id":1,"cmd":"status"}}"#).unwrap();
    for line in BufReader::new(s).lines() {
        let v: Value = serde_json::from_str(&line.unwrap()).unwrap();
        if v["id"] == 1 {
            return v["result"].clone();
        }
    }
    panic!("no status reply");
}

const PAGE_STATE: &str = r#"(() => {
  const v = window.naviView || {};
  const c = document.getElementById('view');
  if (!c) return { ok: false, loading: location.href };
  const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
  let link = 0;
  // Pixels of the links' blue (#2b5d9c) and the four-bar's brown (#8c6d31).
  for (let i = 0; i < d.length; i += 4) {
    const [r, g, b] = [d[i], d[i + 1], d[i + 2]];
    if ((Math.abs(r - 43) < 30 && Math.abs(g - 93) < 30 && Math.abs(b - 156) < 30) ||
        (Math.abs(r - 140) < 30 && Math.abs(g - 109) < 30 && Math.abs(b - 49) < 30)) link++;
  }
  const rows = [...document.querySelectorAll('#joints tbody tr')].map(tr => tr.innerText);
  return { ok: (v.scenes || 0) > 0 && rows.length === 6, scenes: v.scenes, link_pixels: link,
           rows, q_rad: v.scene ? v.scene.q_rad : null };
})()"#;

#[test]
fn live_view_in_headless_chromium() {
    let Some(chromium) = find_chromium() else {
        if std::env::var("NAVI_REQUIRE_CHROMIUM").as_deref() == Ok("1") {
            panic!("chromium missing but NAVI_REQUIRE_CHROMIUM=1: apt-get install chromium");
        }
        // Straight to stderr: the test harness hides println! of a passing test.
        let _ = writeln!(
            std::io::stderr(),
            "skipped: chromium missing (apt-get install chromium)"
        );
        return;
    };
    let _arm = one_arm();
    let web = start("browser", &["--listen", "127.0.0.1:0"]);
    let (_browser, page_ws) = launch(&chromium);
    let (ws, _) = tungstenite::connect(page_ws.as_str()).expect("CDP connects");
    if let MaybeTlsStream::Plain(s) = ws.get_ref() {
        s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    }
    let mut cdp = Cdp {
        ws,
        next_id: 1,
        errors: Vec::new(),
    };
    for m in ["Runtime.enable", "Log.enable", "Page.enable"] {
        cdp.call(m, json!({}));
    }
    cdp.call(
        "Emulation.setDeviceMetricsOverride",
        json!({"width": 1280, "height": 1000, "deviceScaleFactor": 1, "mobile": false}),
    );
    cdp.call("Page.navigate", json!({"url": web.url}));

    // Loaded: six joints in the panel, the arm drawn.
    let st = cdp.wait_for(
        "page shows the arm and six joints",
        PAGE_STATE,
        Duration::from_secs(20),
    );
    let rows: Vec<String> = serde_json::from_value(st["rows"].clone()).unwrap();
    for (i, r) in rows.iter().enumerate() {
        assert!(
            r.starts_with(&format!("q{}", i + 1)) && r.contains("locked"),
            "{r}"
        );
    }
    assert!(
        st["link_pixels"].as_u64().unwrap() > 500,
        "the arm's links are drawn: {st}"
    );

    // A move from the CLI shows in the view within a second of its end.
    let target = [0.3, -0.5, 0.9, 0.4, 0.6, 0.2];
    let q = target.map(|v| v.to_string()).join(",");
    let out = Command::new(NAVI)
        .arg("--server")
        .arg(&web.socket)
        .args(["move", "--q-rad", &q])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let check = format!(
        "(() => {{ const t = {target:?}; const q = (window.naviView.scene || {{}}).q_rad || [];
           return {{ ok: q.length === 6 && q.every((v, i) => Math.abs(v - t[i]) < 0.002), q }}; }})()"
    );
    let t0 = Instant::now();
    cdp.wait_for(
        "the view follows the CLI move",
        &check,
        Duration::from_secs(1),
    );
    let lag = t0.elapsed();
    let moved = cdp.eval(PAGE_STATE);
    assert!(moved["link_pixels"].as_u64().unwrap() > 500);

    // Screenshot for people (and the docs).
    let shot = cdp.call("Page.captureScreenshot", json!({"format": "png"}));
    let png = base64::engine::general_purpose::STANDARD
        .decode(shot["data"].as_str().unwrap())
        .unwrap();
    assert!(png.starts_with(b"\x89PNG"));
    let dir = std::env::var_os("NAVI_WEB_SCREENSHOT_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../target/web-screenshots")
        });
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("live-view.png"), &png).unwrap();

    // A real mouse click on E-STOP, in the middle of a slow move that
    // another client (the CLI) is running.
    let rect = cdp.eval(
        "(() => { const r = document.getElementById('estop').getBoundingClientRect(); return {x: r.x + r.width / 2, y: r.y + r.height / 2}; })()",
    );
    let before = server_status(&web.socket);
    assert!(!all_estopped(&before));
    let mut slow_move = Command::new(NAVI)
        .arg("--server")
        .arg(&web.socket)
        .args(["move", "--q-rad", "0,0,0,0,0,0", "--time-s", "6"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let t_move = Instant::now();
    cdp.wait_for(
        "the view shows the arm moving",
        &format!(
            "(() => {{ const t = {target:?}; const q = (window.naviView.scene || {{}}).q_rad || [];
               return {{ ok: q.length === 6 && Math.abs(q[2] - t[2]) > 0.01, q }}; }})()"
        ),
        Duration::from_secs(5),
    );
    assert!(
        t_move.elapsed() < Duration::from_secs(5),
        "clicked mid-move"
    );
    let t_click = Instant::now();
    cdp.click(rect["x"].as_f64().unwrap(), rect["y"].as_f64().unwrap());
    let mut status = before;
    while !all_estopped(&status) {
        assert!(
            t_click.elapsed() < Duration::from_secs(5),
            "every joint E-stopped and locked after the click: {status}"
        );
        std::thread::sleep(Duration::from_millis(50));
        status = server_status(&web.socket);
    }
    let estop_ms = t_click.elapsed().as_millis();
    let move_status = slow_move.wait().unwrap();
    assert!(
        !move_status.success(),
        "the E-stopped move reports a failure"
    );
    // Stopped where it was: between the start and the move's target.
    let q3 = status["joints"][2]["angle_rad"].as_f64().unwrap();
    assert!(
        q3 > 0.01 && q3 < target[2] - 0.01,
        "q3 stopped mid-move at {q3}"
    );
    cdp.wait_for(
        "the panel shows the E-stop",
        "(() => { const rows = [...document.querySelectorAll('#joints tbody tr')].map(tr => tr.innerText);
           return { ok: rows.length === 6 && rows.every(r => r.includes('E-stopped')), rows }; })()",
        Duration::from_secs(3),
    );
    let shot = cdp.call("Page.captureScreenshot", json!({"format": "png"}));
    let png = base64::engine::general_purpose::STANDARD
        .decode(shot["data"].as_str().unwrap())
        .unwrap();
    std::fs::write(dir.join("live-view-estopped.png"), &png).unwrap();

    // Collect late events, then: no console errors at all.
    cdp.eval("1");
    assert!(cdp.errors.is_empty(), "console errors: {:#?}", cdp.errors);
    println!(
        "browser: view followed the CLI move {} ms after it ended; E-stop click to every joint locked {estop_ms} ms",
        lag.as_millis()
    );
}
