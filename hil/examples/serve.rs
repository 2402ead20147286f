//! Serves an emulated arm on a pty until killed (or for `--seconds`): the
//! first line printed is `port <path>`, as `navi sim` will print it.
//!
//! `cargo run -p navi-hil --example serve -- [--joints N] [--seed S]
//!  [--fast] [--seconds T] [--fault SPEC]...` (fault syntax:
//! `navi_hil::arm::FAULT_SPEC_HELP`).

use std::io::Write;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use navi_hil::arm::{ArmConfig, Clock, EmulatedArm};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut config = ArmConfig::default();
    let mut seconds: Option<f64> = None;
    let mut faults = Vec::new();
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut value = |name: &str| args.next().ok_or(format!("{name} needs a value"));
        match a.as_str() {
            "--joints" => config.joints = value("--joints")?.parse()?,
            "--seed" => config.seed = value("--seed")?.parse()?,
            "--fast" => config.clock = Clock::AsFastAsPossible,
            "--seconds" => seconds = Some(value("--seconds")?.parse()?),
            "--fault" => faults.push(value("--fault")?),
            other => return Err(format!("unknown argument {other}").into()),
        }
    }
    for f in &faults {
        config.apply_fault_spec(f)?;
    }
    let mut arm = EmulatedArm::new(config)?;
    let pty = arm.serve_pty()?;
    println!("port {}", pty.path.display());
    std::io::stdout().flush()?;
    match seconds {
        Some(s) => arm.run_for(Duration::from_secs_f64(s))?,
        None => arm.run_until(&AtomicBool::new(false))?,
    }
    Ok(())
}
