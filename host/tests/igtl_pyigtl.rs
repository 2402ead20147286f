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

#[test]
fn pyigtl_client_streams_plans_and_survives_garbage() {
    if !pyigtl_available() {
        assert!(
            std::env::var("NAVI_REQUIRE_PYIGTL").as_deref() != Ok("1"),
            "NAVI_REQUIRE_PYIGTL=1 but `{} -c 'import pyigtl, numpy'` fails: pip install pyigtl",
            python()
        );
        println!(
            "skipped: pyigtl missing (pip install pyigtl; NAVI_REQUIRE_PYIGTL=1 makes this fail)"
        );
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
    let script =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/python/igtl_pyigtl_client.py");
    let run = Command::new(python())
        .arg(&script)
        .args(["--port", &port, "--navi", NAVI])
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
