//! `navi web` HTTP/WebSocket API without a browser: pages served from the
//! binary, the Origin and token checks (403 with a reason, nothing moves),
//! bad bodies (400), and the E-stop request locking every emulated joint.

mod web_support;
use web_support::*;

use std::time::{Duration, Instant};
use tungstenite::client::IntoClientRequest;

/// Opens the view's WebSocket at `path` with `origin` (None: no header).
fn ws_connect(
    addr: &str,
    path: &str,
    origin: Option<&str>,
) -> Result<tungstenite::WebSocket<tungstenite::stream::MaybeTlsStream<std::net::TcpStream>>, u16> {
    let mut req = format!("ws://{addr}{path}").into_client_request().unwrap();
    if let Some(o) = origin {
        req.headers_mut().insert("Origin", o.parse().unwrap());
    }
    match tungstenite::connect(req) {
        Ok((ws, _)) => {
            // Bounded reads: a silent socket fails the test, never hangs it.
            if let tungstenite::stream::MaybeTlsStream::Plain(s) = ws.get_ref() {
                s.set_read_timeout(Some(Duration::from_secs(1))).unwrap();
            }
            Ok(ws)
        }
        Err(tungstenite::Error::Http(r)) => Err(r.status().as_u16()),
        Err(e) => panic!("ws connect: {e}"),
    }
}

/// Reads WebSocket messages until `want` has seen one of each type it needs.
fn ws_messages(
    ws: &mut tungstenite::WebSocket<tungstenite::stream::MaybeTlsStream<std::net::TcpStream>>,
    types: &[&str],
) -> Vec<serde_json::Value> {
    let t0 = Instant::now();
    let mut got: Vec<serde_json::Value> = Vec::new();
    while !types.iter().all(|t| got.iter().any(|m| m["type"] == *t)) {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "got {types:?}: {got:?}"
        );
        if let Ok(tungstenite::Message::Text(t)) = ws.read() {
            got.push(serde_json::from_str(t.as_str()).unwrap());
        }
    }
    got
}

#[test]
fn pages_origin_checks_and_estop_on_the_emulated_arm() {
    let _arm = one_arm();
    let web = start("api", &["--listen", "127.0.0.1:0"]);
    let a = web.addr.as_str();
    let origin = format!("Origin: http://{a}");

    // The page and its assets come from the binary.
    let page = http(a, "GET", "/", &[], b"");
    assert_eq!(page.status, 200);
    assert!(page.body.contains("E-STOP") && page.body.contains("app.js"));
    let js = http(a, "GET", "/app.js", &[], b"");
    assert!(js.status == 200 && js.head.contains("javascript"));
    assert!(
        !js.body.contains("http://") || !js.body.contains("cdn"),
        "no CDN"
    );

    let before = wait_status(a, &[]);
    assert_eq!(before["joints"].as_array().unwrap().len(), 6);
    assert!(!all_estopped(&before));

    // Refusals: no Origin, a foreign Origin, a rebinding Host; all 403 with
    // a reason, and the arm is not E-stopped by any of them.
    let r = http(a, "POST", "/api/estop", &[], b"{}");
    assert_eq!(r.status, 403, "{r:?}");
    assert!(r.json()["error"].as_str().unwrap().contains("Origin"));
    let r = http(
        a,
        "POST",
        "/api/estop",
        &["Origin: http://evil.example"],
        b"{}",
    );
    assert_eq!(r.status, 403);
    assert_eq!(r.json()["kind"], "forbidden");
    let mut s = std::net::TcpStream::connect(a).unwrap();
    use std::io::{Read, Write};
    write!(
        s,
        "POST /api/estop HTTP/1.1\r\nHost: evil.example\r\nOrigin: http://evil.example\r\nConnection: close\r\nContent-Length: 0\r\n\r\n"
    )
    .unwrap();
    let mut raw = String::new();
    let _ = s.read_to_string(&mut raw);
    assert!(raw.starts_with("HTTP/1.1 403"), "{raw}");
    // A WebSocket from another site is refused too (browsers do not apply
    // CORS to WebSockets).
    let r = http(
        a,
        "GET",
        "/ws",
        &[
            "Origin: http://evil.example",
            "Upgrade: websocket",
            "Connection: Upgrade",
            "Sec-WebSocket-Version: 13",
            "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==",
        ],
        b"",
    );
    assert_eq!(r.status, 403);

    // The WebSocket of the page: hello, status, and telemetry with the arm
    // drawn at the telemetry's angles.
    let mut ws = ws_connect(a, "/ws", Some(&format!("http://{a}"))).expect("ws opens");
    let msgs = ws_messages(&mut ws, &["hello", "status", "telemetry"]);
    let hello = msgs.iter().find(|m| m["type"] == "hello").unwrap();
    assert_eq!(hello["server"]["emulated"], true);
    let tel = msgs.iter().find(|m| m["type"] == "telemetry").unwrap();
    let angles = tel["angles_rad"].as_array().unwrap();
    assert_eq!(angles.len(), 6);
    assert_eq!(tel["scene"]["q_rad"].as_array().unwrap(), angles);
    let names: Vec<&str> = tel["scene"]["points"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["name"].as_str().unwrap())
        .collect();
    for n in ["base", "O1", "A", "B", "J2", "J6", "tool", "needle"] {
        assert!(names.contains(&n), "{n} in {names:?}");
    }
    drop(ws);
    assert_eq!(
        ws_connect(a, "/ws", Some("http://evil.example")).err(),
        Some(403)
    );

    // Bad requests: 400 with a reason, never a motion.
    for (path, body) in [
        ("/api/mode", &br#"{"mode":"fast"}"#[..]),
        ("/api/mode", b"{not json"),
        ("/api/clear_fault", br#"{"joint":9}"#),
        ("/api/move", br#"{"q_rad":[1,1,1,1,1,1]}"#),
        ("/api/estop", b"\xff\xfe\x00"),
    ] {
        let r = http(a, "POST", path, &[&origin], body);
        assert_eq!(r.status, 400, "{path} {body:?}: {r:?}");
        assert!(!r.json()["error"].as_str().unwrap().is_empty());
    }
    let big = vec![b' '; 100_000];
    let r = http(a, "POST", "/api/estop", &[&origin], &big);
    assert_eq!(r.status, 413, "an oversized body is refused");
    std::thread::sleep(std::time::Duration::from_millis(600));
    let after_refusals = wait_status(a, &[]);
    assert!(
        !all_estopped(&after_refusals),
        "a refused request changed nothing"
    );
    assert!(after_refusals["events"].as_array().unwrap().is_empty());

    // The page's E-stop: every joint E-stopped and locked.
    let r = http(
        a,
        "POST",
        "/api/estop",
        &[&origin, "Content-Type: application/json"],
        b"{}",
    );
    assert_eq!(r.status, 200, "{r:?}");
    assert_eq!(r.json()["ok"], true);
    assert!(all_estopped(&r.json()["result"]), "{}", r.body);
    // Mode and clear-fault go through as well (the lease is given back).
    let r = http(
        a,
        "POST",
        "/api/clear_fault",
        &[&origin],
        br#"{"joint":null}"#,
    );
    assert_eq!(r.status, 200, "{r:?}");
    let r = http(a, "POST", "/api/mode", &[&origin], br#"{"mode":"locked"}"#);
    assert_eq!(r.status, 200, "{r:?}");
}

#[test]
fn beyond_loopback_needs_a_token_and_every_request_checks_it() {
    // Refused at start, before any arm is touched.
    let out = std::process::Command::new(NAVI)
        .args([
            "--server",
            "/nonexistent/navi.sock",
            "web",
            "--listen",
            "0.0.0.0:0",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--token"), "{err}");

    let _arm = one_arm();
    let token = "0123456789abcdef0123";
    let web = start("token", &["--listen", "0.0.0.0:0", "--token", token]);
    assert!(web.url.ends_with(&format!("?token={token}")), "{}", web.url);
    let a = web.addr.as_str();
    let origin = format!("Origin: http://{a}");
    let good = format!("X-Navi-Token: {token}");
    let r = http(a, "GET", "/api/status", &[], b"");
    assert_eq!(r.status, 403);
    assert!(r.json()["error"].as_str().unwrap().contains("token"));
    let r = http(a, "POST", "/api/estop", &[&origin], b"{}");
    assert_eq!(r.status, 403);
    let r = http(
        a,
        "POST",
        "/api/estop",
        &[&origin, "X-Navi-Token: 0123456789abcdef0124"],
        b"{}",
    );
    assert_eq!(r.status, 403);
    assert!(r.json()["error"].as_str().unwrap().contains("wrong token"));
    let st = wait_status(a, &[&good]);
    assert!(!all_estopped(&st), "refused requests changed nothing");
    // The token in the query (as the page's WebSocket sends it) works too.
    let r = http(a, "GET", &format!("/api/status?token={token}"), &[], b"");
    assert_eq!(r.status, 200);
    // The WebSocket needs the token too (in its query).
    assert_eq!(
        ws_connect(a, "/ws", Some(&format!("http://{a}"))).err(),
        Some(403)
    );
    let mut ws = ws_connect(
        a,
        &format!("/ws?token={token}"),
        Some(&format!("http://{a}")),
    )
    .expect("ws with the token opens");
    let msgs = ws_messages(&mut ws, &["hello", "telemetry"]);
    let hello = msgs.iter().find(|m| m["type"] == "hello").unwrap();
    assert_eq!(hello["token_required"], true);
    let r = http(a, "POST", "/api/estop", &[&origin, &good], b"{}");
    assert_eq!(r.status, 200, "{r:?}");
    assert!(all_estopped(&r.json()["result"]));
}

/// A plan posted in the robot frame: token and Origin rules on every
/// step, execute only hands out a confirmation, the confirm must name the
/// same plan, and only then the emulated arm moves (read back from the
/// arm server).
#[test]
fn plan_execute_needs_the_token_and_a_confirm_naming_the_plan() {
    use navi::kinematics::{JointVector, NaviModel};
    let _arm = one_arm();
    const TOKEN: &str = "0123456789abcdef-plan";
    let web = start("plan", &["--listen", "0.0.0.0:0", "--token", TOKEN]);
    let a = web.addr.as_str();
    let origin = format!("Origin: http://{a}");
    let tok = format!("X-Navi-Token: {TOKEN}");
    let ok_headers = [
        origin.as_str(),
        tok.as_str(),
        "Content-Type: application/json",
    ];
    wait_status(a, &[&tok]);

    let q_plan = [0.1, 0.2, -0.3, 0.2, 0.4, 0.1];
    let tool = NaviModel::nominal()
        .tool_in_base(&JointVector(q_plan))
        .unwrap();
    let e = tool.translation_mm;
    let t = e + tool.rotation.column(0).into_owned() * 40.0;
    let body =
        serde_json::json!({"entry_rcs_mm": [e.x, e.y, e.z], "target_rcs_mm": [t.x, t.y, t.z]})
            .to_string();

    // No token: refused; no Origin: refused.
    let r = http(a, "POST", "/api/plan", &[origin.as_str()], body.as_bytes());
    assert_eq!(r.status, 403, "{}", r.body);
    let r = http(a, "POST", "/api/plan", &[tok.as_str()], body.as_bytes());
    assert_eq!(r.status, 403, "{}", r.body);
    // Bad points: 400.
    let r = http(
        a,
        "POST",
        "/api/plan",
        &ok_headers,
        br#"{"entry_rcs_mm": [1, 2]}"#,
    );
    assert_eq!(r.status, 400, "{}", r.body);
    let r = http(a, "POST", "/api/plan", &ok_headers, body.as_bytes());
    assert_eq!(r.status, 200, "{}", r.body);
    let plan = r.json()["plan"].clone();
    let id = plan["id"].as_u64().unwrap();
    assert!((plan["depth_mm"].as_f64().unwrap() - 40.0).abs() < 1e-6);
    // It is the current plan for every page.
    let r = http(a, "GET", "/api/plan", &[&tok], b"");
    assert_eq!(r.json()["plan"]["id"], id);
    // No CT loaded: the CT endpoints say how to load one.
    let r = http(a, "GET", "/api/ct", &[&tok], b"");
    assert_eq!(r.json()["loaded"], false);
    assert!(r.body.contains("--phantom"), "{}", r.body);
    let r = http(
        a,
        "POST",
        "/api/ct/plan",
        &ok_headers,
        br#"{"entry_ijk": [1, 1, 1], "target_ijk": [2, 2, 2]}"#,
    );
    assert_eq!(r.status, 404, "{}", r.body);

    let step = |name: &str, headers: &[&str], id: u64| {
        http(
            a,
            "POST",
            &format!("/api/plan/{name}"),
            headers,
            format!("{{\"plan_id\": {id}}}").as_bytes(),
        )
    };
    let q_now = || -> Vec<f64> {
        let st = wait_status(a, &[&tok]);
        (0..6)
            .map(|j| st["joints"][j]["angle_rad"].as_f64().unwrap())
            .collect()
    };
    let home = q_now();
    // Confirm before execute, execute without the token: refused.
    assert_eq!(step("confirm", &ok_headers, id).status, 409);
    assert_eq!(step("execute", &[origin.as_str()], id).status, 403);
    // Execute: a ticket, nothing moves.
    let r = step("execute", &ok_headers, id);
    assert_eq!(r.status, 202, "{}", r.body);
    assert_eq!(r.json()["confirm_required"], true);
    std::thread::sleep(Duration::from_millis(500));
    for (x, y) in q_now().iter().zip(&home) {
        assert!((x - y).abs() < 1e-3, "nothing moved before the confirm");
    }
    // A confirm naming another plan is refused and uses the ticket up.
    let r = step("confirm", &ok_headers, id + 1);
    assert_eq!(r.status, 409, "{}", r.body);
    assert_eq!(step("confirm", &ok_headers, id).status, 409);
    // Execute, confirm without the token (refused, ticket kept), confirm.
    assert_eq!(step("execute", &ok_headers, id).status, 202);
    assert_eq!(step("confirm", &[origin.as_str()], id).status, 403);
    let r = step("confirm", &ok_headers, id);
    assert_eq!(r.status, 200, "{}", r.body);
    assert!(
        r.json()["entry_error_mm"].as_f64().unwrap() < 1.0,
        "{}",
        r.body
    );
    let want: Vec<f64> = serde_json::from_value(plan["q_rad"].clone()).unwrap();
    let t0 = Instant::now();
    loop {
        let q = q_now();
        if q.iter().zip(&want).all(|(x, y)| (x - y).abs() < 0.01) {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "arm at the plan: {q:?} vs {want:?}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}
