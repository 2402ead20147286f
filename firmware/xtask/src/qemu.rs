//! `cargo xtask qemu-test`: build the on-target test image
//! (`firmware/qemu-test`, thumbv7em-none-eabihf, release) and run it on a
//! Cortex-M4 under `qemu-system-arm -machine mps2-an386` with semihosting,
//! under a timeout.
//!
//! The image prints one line per test, `bench <name> insns <n>` figures
//! (with `-icount shift=0` one instruction is one virtual nanosecond; see
//! the image's crate docs) and ends with `N passed, M failed`. The task
//! echoes everything and fails unless QEMU exits with 0, the summary line
//! is present and M is 0.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

const TARGET: &str = "thumbv7em-none-eabihf";
const IMAGE: &str = "navi-qemu-test";
/// Default limit for one QEMU run (the run takes seconds; a hang must not
/// block CI). Override with `NAVI_QEMU_TIMEOUT_S`.
const DEFAULT_TIMEOUT_S: u64 = 300;

/// The QEMU command line, image path last.
pub fn qemu_args(elf: &Path) -> Vec<String> {
    [
        "-machine",
        "mps2-an386",
        "-cpu",
        "cortex-m4",
        "-nographic",
        "-semihosting-config",
        "enable=on,target=native",
        // One instruction per virtual ns: SysTick then counts instructions.
        "-icount",
        "shift=0",
        "-kernel",
    ]
    .iter()
    .map(|s| s.to_string())
    .chain(std::iter::once(elf.display().to_string()))
    .collect()
}

/// Finds the last `N passed, M failed` line.
pub fn parse_summary(output: &str) -> Option<(u32, u32)> {
    output.lines().rev().find_map(|line| {
        let mut words = line.split_whitespace();
        let passed = words.next()?.trim_end_matches(',').parse().ok()?;
        (words.next()? == "passed,").then_some(())?;
        let failed = words.next()?.parse().ok()?;
        (words.next()? == "failed" && words.next().is_none()).then_some((passed, failed))
    })
}

fn qemu_test_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../qemu-test")
}

fn build(dir: &Path, target_dir: &Path) -> Result<(), String> {
    let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
    // Inside the crate so its .cargo/config.toml (linker script) applies.
    let status = Command::new(cargo)
        .current_dir(dir)
        .args(["build", "--release", "--target", TARGET])
        .arg("--target-dir")
        .arg(target_dir)
        .status()
        .map_err(|e| format!("cannot start cargo to build the QEMU test image: {e}"))?;
    if status.success() {
        Ok(())
    } else {
        Err(format!(
            "building the QEMU test image in {} failed ({status})",
            dir.display()
        ))
    }
}

/// Builds and runs the on-target test; `Err` on any failure.
pub fn qemu_test() -> Result<(), String> {
    let dir = qemu_test_dir();
    let target_dir = match std::env::var_os("CARGO_TARGET_DIR") {
        Some(d) => std::env::current_dir()
            .map_err(|e| format!("cannot read the current directory: {e}"))?
            .join(d),
        None => dir.join("target"),
    };
    build(&dir, &target_dir)?;
    let elf = target_dir.join(TARGET).join("release").join(IMAGE);
    let timeout = Duration::from_secs(
        std::env::var("NAVI_QEMU_TIMEOUT_S")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(DEFAULT_TIMEOUT_S),
    );

    let mut child = Command::new("qemu-system-arm")
        .args(qemu_args(&elf))
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .map_err(|e| {
            format!("cannot start qemu-system-arm ({e}); install it: apt-get install -y qemu-system-arm")
        })?;
    let stdout = child.stdout.take().ok_or("no QEMU stdout pipe")?;
    let (tx, rx) = mpsc::channel();
    let reader = std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            println!("{line}");
            if tx.send(line).is_err() {
                break;
            }
        }
    });

    let start = Instant::now();
    let status = loop {
        match child.try_wait() {
            Ok(Some(status)) => break status,
            Ok(None) if start.elapsed() > timeout => {
                let _ = child.kill();
                let _ = child.wait();
                return Err(format!(
                    "QEMU did not finish within {} s (killed)",
                    timeout.as_secs()
                ));
            }
            Ok(None) => std::thread::sleep(Duration::from_millis(20)),
            Err(e) => return Err(format!("waiting for QEMU failed: {e}")),
        }
    };
    let _ = reader.join();
    let output: Vec<String> = rx.try_iter().collect();
    let output = output.join("\n");

    match (parse_summary(&output), status.success()) {
        (Some((_, 0)), true) => Ok(()),
        (Some((_, failed)), _) => Err(format!("{failed} on-target test(s) failed")),
        (None, _) => Err(format!(
            "QEMU exited ({status}) without a `N passed, M failed` line"
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn summary_line_is_found_and_strict() {
        assert_eq!(
            parse_summary("test a ... ok\n11 passed, 0 failed\n"),
            Some((11, 0))
        );
        assert_eq!(parse_summary("3 passed, 2 failed"), Some((3, 2)));
        assert_eq!(parse_summary("test x ... ok"), None);
        assert_eq!(parse_summary("3 passed, 2 failed extra"), None);
        assert_eq!(
            parse_summary("panic: boom\n0 passed, 1 failed"),
            Some((0, 1))
        );
    }

    #[test]
    fn command_line_has_icount_and_kernel_last() {
        let a = qemu_args(Path::new("/tmp/x.elf"));
        assert!(a.windows(2).any(|w| w[0] == "-icount" && w[1] == "shift=0"));
        assert!(a
            .windows(2)
            .any(|w| w[0] == "-machine" && w[1] == "mps2-an386"));
        assert_eq!(a.last().map(String::as_str), Some("/tmp/x.elf"));
    }
}
