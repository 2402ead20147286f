//! Finds out, once per build, whether `python3` with `pyserial` is there,
//! so `tests/tests/pyserial.rs` is reported as *ignored* (with the reason)
//! rather than passing without having run. libtest has no run-time skip;
//! a cfg set here becomes `#[cfg_attr(navi_no_pyserial, ignore = ...)]`.
//! With `NAVI_REQUIRE_PYSERIAL=1` (CI) the test is never ignored: a missing
//! pyserial then fails it. Re-run after installing pyserial: `touch
//! tests/build.rs` (or change `NAVI_REQUIRE_PYSERIAL`).

use std::process::Command;

fn main() {
    println!("cargo::rustc-check-cfg=cfg(navi_no_pyserial)");
    println!("cargo::rerun-if-env-changed=NAVI_REQUIRE_PYSERIAL");
    println!("cargo::rerun-if-changed=build.rs");
    let required = std::env::var("NAVI_REQUIRE_PYSERIAL").is_ok_and(|v| v == "1");
    let found = Command::new("python3")
        .args(["-c", "import serial"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    if !found && !required {
        println!("cargo::rustc-cfg=navi_no_pyserial");
    }
}
