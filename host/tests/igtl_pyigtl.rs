//! pyigtl (PyPI) as a client of `navi igtl serve --emulated`: the peer is
//! tests/python/igtl_pyigtl_client.py. Outside CI a missing pyigtl skips
//! with `skipped: pyigtl missing`; with NAVI_REQUIRE_PYIGTL=1 it fails.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};

const NAVI: &str = env!("CARGO_BIN_EXE_navi");

fn python() -> String {
    std::env::var("NAVI_PYTHON").unwrap_or_else(|_| "python3".into())
}

fn pyigtl_available() -> bool {
    Command::new(python())
        .args(["-c", "import pyigtl, numpy"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

fn skip_without_pyigtl() -> bool {
    if pyigtl_available() {
        return false;
    }
    assert!(
        std::env::var("NAVI_REQUIRE_PYIGTL").as_deref() != Ok("1"),
        "NAVI_REQUIRE_PYIGTL=1 but `{} -c 'import pyigtl, numpy'` fails: pip install pyigtl",
        python()
    );
    println!("skipped: pyigtl missing (pip install pyigtl; NAVI_REQUIRE_PYIGTL=1 makes this fail)");
    true
}

/// Runs tests/python/igtl_pyigtl_client.py against `navi igtl serve
/// --emulated` (with `bridge_args`), the script with `script_args`.
fn run_client(bridge_args: &[&str], script_args: &[&str]) {
    let mut bridge = Command::new(NAVI)
        .args(["igtl", "serve", "--emulated", "--listen", "127.0.0.1:0"])
        .args(bridge_args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("navi starts");
    let mut out = BufReader::new(bridge.stdout.take().unwrap());
    let mut line = String::new();
    let port = loop {
        line.clear();
        assert!(
            out.read_line(&mut line).unwrap() > 0,
            "navi igtl serve exited before `listen`"
        );
        if let Some(a) = line.strip_prefix("listen ") {
            break a.trim().rsplit(':').next().unwrap().to_string();
        }
    };
    let script =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/python/igtl_pyigtl_client.py");
    let run = Command::new(python())
        .arg(&script)
        .args(["--port", &port, "--navi", NAVI])
        .args(script_args)
        .output()
        .expect("python runs");
    let alive = bridge.try_wait().unwrap().is_none();
    let _ = bridge.kill();
    let _ = bridge.wait();
    let stdout = String::from_utf8_lossy(&run.stdout);
    println!("{stdout}");
    assert!(
        run.status.success(),
        "pyigtl peer failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(stdout.contains(" passed, 0 failed"), "{stdout}");
    assert!(alive, "navi igtl serve died during the pyigtl run");
}

#[test]
fn pyigtl_client_streams_plans_and_survives_garbage() {
    if skip_without_pyigtl() {
        return;
    }
    run_client(&[], &[]);
}

/// With `--registration`: pyigtl checks NeedleToImage against `navi fk`, the
/// registration and LPS->RAS computed in numpy, and plans from RAS points.
#[test]
fn pyigtl_client_sees_needle_to_image_and_plans_from_ras_points() {
    if skip_without_pyigtl() {
        return;
    }
    let dir = std::env::temp_dir().join(format!("navi-igtl-pyreg-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let reg = dir.join("reg.json");
    // A rotation about z by 0.5 rad and x by 0.25 rad, and a translation.
    let (cz, sz) = (0.5f64.cos(), 0.5f64.sin());
    let (cx, sx) = (0.25f64.cos(), 0.25f64.sin());
    let rows = serde_json::json!([
        [cz, -sz * cx, sz * sx, 1650.0],
        [sz, cz * cx, -cz * sx, -25.0],
        [0.0, sx, cx, 80.0],
        [0.0, 0.0, 0.0, 1.0]
    ]);
    std::fs::write(
        &reg,
        serde_json::json!({"fixed_from_moving": rows}).to_string(),
    )
    .unwrap();
    let reg_s = reg.to_str().unwrap();
    run_client(&["--registration", reg_s], &["--registration", reg_s]);
    let _ = std::fs::remove_dir_all(&dir);
}

/// pyigtl's OpenIGTLinkServer as the tracker (tests/python/igtl_tracker_server.py)
/// and `navi igtl track --out`: the known transforms come out in
/// navi-register's CSV, which navi-register's `CsvTracker` reads back; the
/// bad ones are refused and counted; the server closing ends the command
/// cleanly (exit 1, the CSV complete).
#[test]
fn pyigtl_tracker_server_feeds_navi_igtl_track() {
    use navi_register::tracker::{CsvTracker, TrackerSource, TRACKER_CSV_HEADER};
    if skip_without_pyigtl() {
        return;
    }
    let script =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/python/igtl_tracker_server.py");
    let mut server = Command::new(python())
        .arg(&script)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("python runs");
    let mut out = BufReader::new(server.stdout.take().unwrap());
    let mut line = String::new();
    out.read_line(&mut line).unwrap();
    let port = line
        .strip_prefix("port ")
        .unwrap_or_else(|| panic!("the tracker server said {line:?}"))
        .trim()
        .to_string();
    let csv = std::env::temp_dir().join(format!("navi-igtl-track-{}.csv", std::process::id()));
    let track = Command::new(NAVI)
        .args([
            "igtl",
            "track",
            "--connect",
            &format!("127.0.0.1:{port}"),
            "--names",
            "MarkerToTracker,PatientToTracker",
            "--out",
        ])
        .arg(&csv)
        .output()
        .unwrap();
    let _ = server.kill();
    let _ = server.wait();
    let err = String::from_utf8_lossy(&track.stderr);
    println!("{err}");
    // The server went away: a clean stop with an error exit, not a reconnect.
    assert!(!track.status.success(), "{err}");
    assert!(err.contains("tracker disconnected"), "{err}");
    assert!(
        err.contains("samples=4 invalid=1 bad_input=2 ignored=2"),
        "{err}"
    );
    assert!(err.contains("not a rotation"), "{err}");
    assert!(err.contains("before the last sample"), "{err}");
    let text = std::fs::read_to_string(&csv).unwrap();
    let _ = std::fs::remove_file(&csv);
    assert!(
        text.starts_with(&format!("{TRACKER_CSV_HEADER}\n")),
        "{text}"
    );
    let mut rec = CsvTracker::parse(&text).expect("navi-register reads the recording");
    let mut got = Vec::new();
    while let Some(s) = rec.next_sample().unwrap() {
        got.push(s);
    }
    let names: Vec<_> = got.iter().map(|s| (s.name.as_str(), s.valid)).collect();
    assert_eq!(
        names,
        [
            ("MarkerToTracker", true),
            ("PatientToTracker", true),
            ("MarkerToTracker", false),
            ("PatientToTracker", true)
        ],
        "{text}"
    );
    // pyigtl's fraction conversion is the C++ library's (not exact to the ns).
    for (s, t) in got.iter().zip([1000.25, 1000.25, 1000.5, 1000.75]) {
        assert!((s.timestamp_s - t).abs() < 1e-6, "{text}");
    }
    let a = got[0].tool_in_tracker.to_homogeneous();
    let expect_a = nalgebra::Matrix4::new(
        0.0, -1.0, 0.0, 12.5, 1.0, 0.0, 0.0, -30.25, 0.0, 0.0, 1.0, 1500.125, 0.0, 0.0, 0.0, 1.0,
    );
    assert!((a - expect_a).abs().max() < 1e-12, "{a}");
    // The translations are exact through f32, the CSV and back.
    assert_eq!(
        got[1].tool_in_tracker.translation.vector,
        nalgebra::Vector3::new(-100.0, 0.5, 2000.0)
    );
    let c = got[3].tool_in_tracker.to_homogeneous();
    let expect_c = nalgebra::Matrix4::new(
        0.6, 0.0, 0.8, 1.0, 0.0, 1.0, 0.0, 2.0, -0.8, 0.0, 0.6, 3.0, 0.0, 0.0, 0.0, 1.0,
    );
    assert!((c - expect_c).abs().max() < 1e-7, "{c}");
}
