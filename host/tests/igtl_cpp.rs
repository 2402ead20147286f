//! The C++ reference library (Debian libopenigtlink-dev 1.11) as a client
//! of `navi igtl serve --emulated`: tests/igtl/cpp_client.cpp, compiled here
//! with g++. Outside CI a missing g++ or library skips with
//! `skipped: libopenigtlink-dev missing`; NAVI_REQUIRE_LIBOPENIGTLINK=1
//! makes it fail instead.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};

use navi::kinematics::{JointVector, NaviModel};

const NAVI: &str = env!("CARGO_BIN_EXE_navi");
const INCLUDE: &str = "/usr/include/openigtlink";

fn numbers(line: &str, prefix: &str) -> Vec<f64> {
    line.strip_prefix(prefix)
        .unwrap_or_else(|| panic!("{line:?} does not start with {prefix:?}"))
        .split_whitespace()
        .map(|v| v.parse().unwrap())
        .collect()
}

#[test]
fn cpp_reference_client_receives_the_stream_and_gets_a_plan() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/igtl/cpp_client.cpp");
    let exe = std::env::temp_dir().join(format!("navi-igtl-cpp-client-{}", std::process::id()));
    let built = Path::new(INCLUDE).join("igtlClientSocket.h").exists()
        && Command::new("g++")
            .arg(format!("-I{INCLUDE}"))
            .arg(&src)
            .args(["-lOpenIGTLink", "-o"])
            .arg(&exe)
            .status()
            .is_ok_and(|s| s.success());
    if !built {
        assert!(
            std::env::var("NAVI_REQUIRE_LIBOPENIGTLINK").as_deref() != Ok("1"),
            "NAVI_REQUIRE_LIBOPENIGTLINK=1 but tests/igtl/cpp_client.cpp does not build: apt-get install g++ libopenigtlink-dev"
        );
        println!("skipped: libopenigtlink-dev missing (apt-get install g++ libopenigtlink-dev)");
        return;
    }
    let mut bridge = Command::new(NAVI)
        .args(["igtl", "serve", "--emulated", "--listen", "127.0.0.1:0"])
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
    let run = Command::new(&exe).arg(&port).output().expect("client runs");
    let alive = bridge.try_wait().unwrap().is_none();
    let _ = bridge.kill();
    let _ = bridge.wait();
    let _ = std::fs::remove_file(&exe);
    let stdout = String::from_utf8_lossy(&run.stdout).into_owned();
    println!("{stdout}");
    assert!(run.status.success(), "C++ client failed:\n{stdout}");
    assert!(stdout.contains(" passed, 0 failed"), "{stdout}");
    assert!(alive, "navi igtl serve died during the C++ client run");
    // The pair the C++ library decoded matches FK at its angles.
    let q = numbers(
        stdout.lines().find(|l| l.starts_with("ANGLES ")).unwrap(),
        "ANGLES q_rad",
    );
    let m = numbers(
        stdout.lines().find(|l| l.starts_with("MATRIX ")).unwrap(),
        "MATRIX",
    );
    assert_eq!((q.len(), m.len()), (6, 12));
    let pose = NaviModel::nominal()
        .tool_in_base(&JointVector(q.try_into().unwrap()))
        .unwrap();
    for r in 0..3 {
        for c in 0..3 {
            assert!(
                (m[r * 4 + c] - pose.rotation[(r, c)]).abs() < 1e-6,
                "R{r}{c}"
            );
        }
        assert!((m[r * 4 + 3] - pose.translation_mm[r]).abs() < 1e-3, "t{r}");
    }
}

/// The C++ library as a tracker server (tests/igtl/cpp_tracker_server.cpp)
/// for `navi igtl track`: its TRANSFORMs and (sec, frac) timestamps come out
/// exactly in the CSV, the corrupted one is refused, the close ends the command.
#[test]
fn cpp_reference_tracker_server_feeds_navi_igtl_track() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/igtl/cpp_tracker_server.cpp");
    let exe = std::env::temp_dir().join(format!("navi-igtl-cpp-tracker-{}", std::process::id()));
    let built = Path::new(INCLUDE).join("igtlServerSocket.h").exists()
        && Command::new("g++")
            .arg(format!("-I{INCLUDE}"))
            .arg(&src)
            .args(["-lOpenIGTLink", "-o"])
            .arg(&exe)
            .status()
            .is_ok_and(|s| s.success());
    if !built {
        assert!(
            std::env::var("NAVI_REQUIRE_LIBOPENIGTLINK").as_deref() != Ok("1"),
            "NAVI_REQUIRE_LIBOPENIGTLINK=1 but tests/igtl/cpp_tracker_server.cpp does not build: apt-get install g++ libopenigtlink-dev"
        );
        println!("skipped: libopenigtlink-dev missing (apt-get install g++ libopenigtlink-dev)");
        return;
    }
    let mut server = Command::new(&exe)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut out = BufReader::new(server.stdout.take().unwrap());
    let mut line = String::new();
    out.read_line(&mut line).unwrap();
    let port = line
        .strip_prefix("port ")
        .unwrap_or_else(|| panic!("{line:?}"))
        .trim()
        .to_string();
    let track = Command::new(NAVI)
        .args(["igtl", "track", "--connect", &format!("127.0.0.1:{port}")])
        .output()
        .unwrap();
    let _ = server.kill();
    let _ = server.wait();
    let _ = std::fs::remove_file(&exe);
    let err = String::from_utf8_lossy(&track.stderr);
    let csv = String::from_utf8_lossy(&track.stdout);
    println!("{csv}{err}");
    assert!(
        !track.status.success(),
        "the server closing ends the command"
    );
    assert!(
        err.contains("samples=3 invalid=0 bad_input=1 ignored=0"),
        "{err}"
    );
    assert!(err.contains("CRC-64 mismatch"), "{err}");
    // Exact: time stamps and translations; the quaternion to the last ulp.
    let rows: Vec<Vec<&str>> = csv.lines().map(|l| l.split(',').collect()).collect();
    assert_eq!(
        rows[0].join(","),
        navi_register::tracker::TRACKER_CSV_HEADER
    );
    let expect = [
        [
            "2000.25",
            "MarkerToTracker",
            "12.5",
            "-30.25",
            "1500.125",
            "1",
        ],
        ["2000.5", "PatientToTracker", "-100", "0.5", "2000", "1"],
        ["2001", "PatientToTracker", "-100", "0.5", "2000", "1"],
    ];
    assert_eq!(rows.len(), 4, "{csv}");
    let h = std::f64::consts::FRAC_1_SQRT_2;
    let quats = [[h, 0.0, 0.0, h], [1.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]];
    for ((row, e), q) in rows[1..].iter().zip(expect).zip(quats) {
        assert_eq!([row[0], row[1], row[6], row[7], row[8], row[9]], e, "{csv}");
        for (k, qk) in q.iter().enumerate() {
            let v: f64 = row[2 + k].parse().unwrap();
            assert!((v - qk).abs() < 1e-15, "{csv}");
        }
    }
}
