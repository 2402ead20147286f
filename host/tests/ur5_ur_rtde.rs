//! ur-rtde (PyPI `ur_rtde` 1.6.5, `import rtde_receive`) against
//! `navi ur5 sim`: the peer is host/ur5/tests/python/ur_rtde_receive.py.
//! ur-rtde's RTDE port is fixed at 30004, so the emulator must bind
//! 127.0.0.1:30004: only this test does, and it skips with a reason when
//! the port is taken or ur_rtde is missing, unless NAVI_REQUIRE_UR_RTDE=1
//! (then it fails).

use std::io::{BufRead, BufReader};
use std::net::TcpListener;
use std::path::Path;
use std::process::{Command, Stdio};

const NAVI: &str = env!("CARGO_BIN_EXE_navi");

fn python() -> String {
    std::env::var("NAVI_PYTHON").unwrap_or_else(|_| "python3".into())
}

fn skip(reason: &str) {
    assert!(
        std::env::var("NAVI_REQUIRE_UR_RTDE").as_deref() != Ok("1"),
        "NAVI_REQUIRE_UR_RTDE=1 but {reason}"
    );
    println!("skipped: {reason} (NAVI_REQUIRE_UR_RTDE=1 makes this fail)");
}

#[test]
fn ur_rtde_receive_interface_reads_the_commanded_motion() {
    let ok = Command::new(python())
        .args(["-c", "import rtde_receive"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        return skip("ur_rtde missing: python3 -m pip install ur_rtde==1.6.5");
    }
    match TcpListener::bind("127.0.0.1:30004") {
        Ok(l) => drop(l),
        Err(e) => {
            return skip(&format!(
                "127.0.0.1:30004 is taken ({e}): a controller or emulator runs"
            ))
        }
    }
    let mut sim = Command::new(NAVI)
        .args([
            "ur5",
            "sim",
            "--listen",
            "127.0.0.1",
            "--rtde-port",
            "30004",
            "--script-port",
            "0",
        ])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("navi starts");
    let mut out = BufReader::new(sim.stdout.take().unwrap());
    let mut script_port = None;
    let mut line = String::new();
    while script_port.is_none() {
        line.clear();
        assert!(
            out.read_line(&mut line).unwrap() > 0,
            "navi ur5 sim exited before listening"
        );
        if let Some(a) = line.strip_prefix("script ") {
            script_port = Some(a.trim().rsplit(':').next().unwrap().to_string());
        }
    }
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("ur5/tests/python/ur_rtde_receive.py");
    let run = Command::new(python())
        .arg(&script)
        .args(["--script-port", script_port.as_deref().unwrap()])
        .output()
        .expect("python runs");
    let alive = sim.try_wait().unwrap().is_none();
    let _ = sim.kill();
    let _ = sim.wait();
    let stdout = String::from_utf8_lossy(&run.stdout);
    println!("{stdout}");
    assert!(
        run.status.success(),
        "ur-rtde peer failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(stdout.contains(" passed, 0 failed"), "{stdout}");
    assert!(alive, "navi ur5 sim died during the ur-rtde run");
}
