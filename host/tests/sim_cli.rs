//! The `navi` binary against `navi sim` (real-time clock, its own process),
//! as a user would run them from a shell: `port <path>` first, then
//! `navi --port P status|move|mode|estop`, and `navi demo`.

use std::io::{BufRead, BufReader};
use std::process::{Child, ChildStdin, Command, Output, Stdio};
use std::time::{Duration, Instant};

const NAVI: &str = env!("CARGO_BIN_EXE_navi");

/// One emulated arm at a time: each runs in real time against the master's
/// 200 ms watchdog, and several on a loaded two-core machine starve each
/// other's emulator threads (an emulator that falls behind reads the host's
/// frames late and trips the watchdog).
static ONE_ARM: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn one_arm() -> std::sync::MutexGuard<'static, ()> {
    ONE_ARM.lock().unwrap_or_else(|e| e.into_inner())
}

/// A running `navi sim`, killed and reaped on drop (also when a test fails).
struct Sim {
    child: Child,
    stdin: Option<ChildStdin>,
    port: String,
}

impl Drop for Sim {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn sim(args: &[&str]) -> Sim {
    sim_with_stderr(args, Stdio::null())
}

fn sim_with_stderr(args: &[&str], stderr: Stdio) -> Sim {
    let mut child = Command::new(NAVI)
        .arg("sim")
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(stderr)
        .spawn()
        .expect("navi sim starts");
    let stdin = child.stdin.take();
    let stdout = child.stdout.take().expect("stdout");
    let mut sim = Sim {
        child,
        stdin,
        port: String::new(),
    };
    let mut line = String::new();
    BufReader::new(stdout)
        .read_line(&mut line)
        .expect("first line");
    sim.port = line
        .strip_prefix("port ")
        .unwrap_or_else(|| panic!("first line is `port <path>`, got {line:?}"))
        .trim()
        .to_string();
    sim
}

fn navi(port: &str, args: &[&str]) -> Output {
    Command::new(NAVI)
        .args(["--port", port])
        .args(args)
        .output()
        .expect("navi runs")
}

fn json(out: &Output) -> serde_json::Value {
    assert!(
        out.status.success(),
        "navi failed: {}\n{}",
        String::from_utf8_lossy(&out.stderr),
        String::from_utf8_lossy(&out.stdout)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    let last = text.lines().last().unwrap_or("");
    serde_json::from_str(last).unwrap_or_else(|e| panic!("{e}: {text}"))
}

fn modes(v: &serde_json::Value) -> Vec<String> {
    v["joints"]
        .as_array()
        .expect("joints")
        .iter()
        .map(|j| j["mode"].as_str().unwrap_or("-").to_string())
        .collect()
}

#[test]
fn status_move_mode_estop_against_navi_sim() {
    let _arm = one_arm();
    let sim = sim(&["--seed", "3"]);
    let status = json(&navi(&sim.port, &["status", "--json"]));
    assert_eq!(status["joint_count"], 6, "{status}");
    let joints = status["joints"].as_array().expect("joints");
    assert_eq!(joints.len(), 6);
    for (i, j) in joints.iter().enumerate() {
        assert_eq!(j["joint"], i + 1);
        assert_eq!(j["answering"], true, "{j}");
        assert_eq!(j["mode"], "locked", "{j}");
        assert_eq!(j["fault"], "None", "{j}");
    }

    let q = [-0.2, 0.1, 0.0, 0.0, 0.0, 0.0];
    let moved = json(&navi(
        &sim.port,
        &[
            "move",
            "--q-rad",
            "-0.2,0.1,0,0,0,0",
            "--time-s",
            "1",
            "--json",
        ],
    ));
    for (j, want) in moved["joints"].as_array().expect("joints").iter().zip(q) {
        let got = j["angle_rad"].as_f64().expect("angle");
        assert!((got - want).abs() < 5e-4, "{j} vs {want}");
        assert_eq!(j["mode"], "locked", "locked after the move: {j}");
    }

    let passive = json(&navi(&sim.port, &["mode", "passive", "--json"]));
    assert!(modes(&passive).iter().all(|m| m == "passive"), "{passive}");
    // The host left the arm passive (brakes released) and went away: the
    // master's watchdog trips; the next session is told.
    std::thread::sleep(Duration::from_millis(500));
    let stopped = json(&navi(&sim.port, &["estop", "--json"]));
    let events = stopped["events"].to_string();
    assert!(events.contains("watchdog tripped"), "{stopped}");
    let out = navi(&sim.port, &["status"]);
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("q6:"), "{text}");
}

#[test]
fn negative_angles_parse_and_bad_input_is_refused_with_a_reason() {
    let _arm = one_arm();
    let sim = sim(&["--seed", "4", "--joints", "3"]);
    let out = navi(&sim.port, &["move", "--q-rad", "-0.1,0.1", "--time-s", "1"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--q-rad has 2 values; give one per joint (3)"),
        "{err}"
    );
    let out = navi(
        &sim.port,
        &["move", "--q-rad", "-0.1,0.1,0", "--time-s", "0"],
    );
    assert!(!out.status.success());
    let out = Command::new(NAVI)
        .args(["sim", "--fault", "gremlins=1"])
        .stdin(Stdio::null())
        .output()
        .expect("runs");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown fault"));
}

#[test]
fn sim_help_documents_every_fault_and_sim_stops_at_end_of_stdin() {
    let _arm = one_arm();
    let help = Command::new(NAVI)
        .args(["sim", "--help"])
        .output()
        .expect("runs");
    let text = String::from_utf8_lossy(&help.stdout);
    for name in [
        "bus-ber",
        "nak-rate",
        "silent-joint",
        "stall-joint",
        "brake-weak",
        "encoder-glitch",
        "link-garbage",
        "link-drop",
        "link-vanish-s",
        "--fast",
        "--seed",
    ] {
        assert!(text.contains(name), "--help lacks {name}:\n{text}");
    }
    let mut sim = sim(&["--fast", "--fault", "bus-ber=1e-4"]);
    drop(sim.stdin.take());
    let t0 = Instant::now();
    loop {
        if let Some(status) = sim.child.try_wait().expect("wait") {
            assert!(status.success(), "{status}");
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(5), "sim still running");
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn a_vanishing_link_fails_the_command_with_a_reason() {
    let _arm = one_arm();
    // The link vanishes 3 s (emulated, real-time clock) after the sim starts:
    // late enough that a loaded machine has connected and made the arm
    // active, early enough to land inside the 8 s hold.
    let mut sim = sim_with_stderr(
        &["--seed", "5", "--fault", "link-vanish-s=3"],
        Stdio::piped(),
    );
    let out = navi(&sim.port, &["mode", "active", "--hold-s", "8"]);
    assert!(
        !out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
    let err = String::from_utf8_lossy(&out.stderr);
    // In order: the handshake, every joint active, then the link error.
    let handshake = err
        .find("navi: handshake: master build")
        .unwrap_or_else(|| panic!("{err}"));
    let active = err
        .find("navi: mode active: every joint there")
        .unwrap_or_else(|| panic!("{err}"));
    let failed = err
        .find("serial link failed")
        .or_else(|| err.find("the master closed the link"))
        .or_else(|| err.find("no reply to"))
        .unwrap_or_else(|| panic!("no link error: {err}"));
    assert!(handshake < active && active < failed, "{err}");
    // With no host frames the master's watchdog stopped the arm: the
    // emulator's final state has every brake locked.
    // (The trip comes 200 ms after the last frame; a brake takes up to
    // about 1 s to lock.)
    std::thread::sleep(Duration::from_millis(2000));
    drop(sim.stdin.take());
    let mut final_state = String::new();
    use std::io::Read;
    sim.child
        .stderr
        .take()
        .expect("stderr")
        .read_to_string(&mut final_state)
        .expect("sim stderr");
    for j in 1..=6 {
        let line = final_state
            .lines()
            .find(|l| l.starts_with(&format!("navi sim: joint {j}:")))
            .unwrap_or_else(|| panic!("no joint {j} line: {final_state}"));
        assert!(line.contains("brake Locked"), "{line}");
    }
}

#[test]
fn demo_runs_end_to_end_on_the_emulator() {
    let _arm = one_arm();
    let out = Command::new(NAVI)
        .args(["demo", "--emulated", "--json"])
        .output()
        .expect("runs");
    let v = json(&out);
    assert_eq!(v["emulated"], true);
    let joints = v["joints"].as_array().expect("joints");
    assert_eq!(joints.len(), 6);
    for j in joints {
        assert!(
            j["error_counts"].as_i64().expect("error").abs() <= 10,
            "{j}"
        );
    }
    assert!(
        v["tool_position_error_mm"].as_f64().expect("fk") < 1.0,
        "{v}"
    );
    let progress = String::from_utf8_lossy(&out.stderr);
    for step in [
        "handshake",
        "active mode",
        "move 1",
        "arrival: q6",
        "tool pose",
        "lock: every joint locked",
    ] {
        assert!(progress.contains(step), "no `{step}` line:\n{progress}");
    }
}

#[test]
fn a_stalled_joint_fails_the_move_naming_the_joint_and_status_shows_it() {
    let _arm = one_arm();
    let sim = sim(&["--seed", "6", "--fault", "stall-joint=2"]);
    let out = navi(
        &sim.port,
        &[
            "move",
            "--q-rad",
            "0.1,0.1,0.1,0.1,0.1,0.1",
            "--time-s",
            "1",
        ],
    );
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("joint 2 faulted: FollowingError"), "{err}");
    let status = json(&navi(&sim.port, &["status", "--json"]));
    let j2 = &status["joints"][1];
    assert_eq!(j2["fault"], "FollowingError", "{status}");
    assert_eq!(j2["mode"], "faulted", "{status}");
    // The failed move ended with ESTOP: every brake locked.
    for j in status["joints"].as_array().expect("joints") {
        assert_eq!(j["brake"], "Locked", "{j}");
    }
}
