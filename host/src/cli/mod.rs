//! The `navi` command line: argument types and dispatch, one module per
//! command group so each group's owner edits one file.

use clap::{Parser, Subcommand};
use std::path::PathBuf;

mod arm;
mod bus;
mod kin;
mod sim;

/// Command-line interface of the Navi-Robot host.
#[derive(Debug, Parser)]
#[command(
    name = "navi",
    version,
    about = "Navi-Robot host: drive the arm, plan needle paths, check the bus"
)]
pub struct Cli {
    /// Serial port of the chain master (e.g. /dev/ttyACM0, or the pty printed by `navi sim`).
    #[arg(long, global = true)]
    pub port: Option<PathBuf>,
    /// Print one JSON object on stdout instead of text.
    #[arg(long, global = true)]
    pub json: bool,
    #[command(subcommand)]
    pub command: Command,
}

/// Every `navi` subcommand.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Wire time of one full-state bus cycle (LATCH + read every joint) from the timing model.
    BusBudget(bus::BusBudgetArgs),

    // Arm commands: talk to the chain master on --port (or auto-detected).
    /// Every joint's angle, mode, brake/clutch state and faults.
    Status,
    /// Synchronised move of every joint to --q-rad in --time-s, then lock.
    Move(arm::MoveArgs),
    /// Set every joint's mode (locked, active, passive).
    Mode(arm::ModeArgs),
    /// Emergency stop: every joint stops at once and locks its brake.
    Estop,

    // Emulator (issue 5): the arm without hardware.
    /// Serve the emulated arm on a pseudo-terminal; prints `port <path>` first.
    Sim(sim::SimArgs),
    /// End-to-end job: handshake, active mode, a synchronised move, read-back
    /// with the tool pose, lock (on --port, a detected master, or the emulator).
    Demo(sim::DemoArgs),

    // Kinematics (issue 6): pure computations, no arm needed.
    /// Forward kinematics: tool pose for --q-rad.
    Fk(kin::FkArgs),
    /// Inverse kinematics: every joint solution for a tool pose.
    Ik(kin::IkArgs),
    /// Needle targeting: joint angles and depth for an entry and a target point.
    Target(kin::TargetArgs),
    /// Kinematic calibration: identify the error parameters from measured poses.
    Calibrate(kin::CalibrateArgs),
    /// Generate a synthetic calibration dataset (360-hole board, seeded noise).
    CalibDataset(kin::DatasetArgs),
}

/// Options shared by every command.
#[derive(Debug, Clone)]
pub struct Context {
    pub port: Option<PathBuf>,
    pub json: bool,
}

/// Runs one parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    let ctx = Context {
        port: cli.port,
        json: cli.json,
    };
    match cli.command {
        Command::BusBudget(args) => bus::run(&args, &ctx),
        Command::Status => arm::status(&ctx),
        Command::Move(args) => arm::run_move(&args, &ctx),
        Command::Mode(args) => arm::mode(&args, &ctx),
        Command::Estop => arm::estop(&ctx),
        Command::Sim(args) => sim::run_sim(&args, &ctx),
        Command::Demo(args) => sim::run_demo(&args, &ctx),
        Command::Fk(args) => kin::fk(&args, &ctx),
        Command::Ik(args) => kin::ik(&args, &ctx),
        Command::Target(args) => kin::target(&args, &ctx),
        Command::Calibrate(args) => kin::run_calibrate(&args, &ctx),
        Command::CalibDataset(args) => kin::dataset(&args, &ctx),
    }
}
