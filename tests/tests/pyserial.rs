//! The emulated master on its pseudo-terminal, driven by Python's pyserial
//! with raw bytes from the golden vectors and its own COBS/CRC/postcard
//! decoding (`tests/python/hello_golden.py`): a client this project did not
//! write. Reported as ignored (with the reason) when the build found no
//! python3 with pyserial (`tests/build.rs`), unless `NAVI_REQUIRE_PYSERIAL=1`
//! (CI), where a missing pyserial fails it.

use std::process::Command;

use navi_hil::arm::{ArmConfig, Clock, EmulatedArm, EMULATOR_BUILD_ID};
use navi_protocol::golden;
use navi_tests::{pyserial_required, python_script, python_with_pyserial};

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

#[test]
#[cfg_attr(
    navi_no_pyserial,
    ignore = "skipped: python3 with pyserial not found at build time (pip install pyserial, then touch tests/build.rs)"
)]
fn pyserial_speaks_golden_bytes_to_the_emulated_master() {
    // Run anyway (`--ignored`, CI, or pyserial removed since the build):
    // never pass without having spoken to the device.
    let python = python_with_pyserial().unwrap_or_else(|why| {
        let ci = if pyserial_required() {
            "NAVI_REQUIRE_PYSERIAL=1 but "
        } else {
            ""
        };
        panic!("{ci}{why}")
    });
    let hello = golden::HOST_TO_MASTER
        .iter()
        .find(|v| v.name == "hello")
        .expect("golden hello");
    let reply = golden::MASTER_TO_HOST
        .iter()
        .find(|v| v.name == "hello_reply")
        .expect("golden hello_reply");
    let mut arm = EmulatedArm::new(ArmConfig {
        seed: 50,
        clock: Clock::RealTime,
        ..ArmConfig::default()
    })
    .expect("arm");
    arm.run_for(std::time::Duration::from_millis(20))
        .expect("discovery");
    let running = arm.spawn().expect("served");
    let out = Command::new(python)
        .arg(python_script("hello_golden.py"))
        .arg(&running.pty.path)
        .arg(hex(hello.bytes))
        .arg(hex(reply.bytes))
        .output()
        .expect("python3 runs");
    let (_arm, result) = running.stop().expect("arm thread");
    result.expect("arm loop");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "script failed: {}\n{stdout}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_str(stdout.trim()).expect("one JSON line");
    let r = &v["hello_reply"];
    assert_eq!(r["reply_to"], 1, "{v}");
    assert_eq!(r["header_version"], 1, "{v}");
    assert_eq!(
        r["protocol_version"],
        navi_protocol::PROTOCOL_VERSION,
        "{v}"
    );
    assert_eq!(r["firmware_build_id"], EMULATOR_BUILD_ID, "{v}");
    assert_eq!(r["joint_count"], 6, "{v}");
    assert_eq!(r["bus_clock_hz"], 400_000, "{v}");
    assert!(v["telemetry"].as_u64().unwrap_or(0) >= 50, "{v}");
    assert_eq!(v["bad_frames"], 0, "{v}");
}
