//! The `navi` command line: argument types and dispatch, one module per
//! command group so each group's owner edits one file.

use clap::{Parser, Subcommand};
use std::path::PathBuf;

mod bus;

/// Command-line interface of the Navi-Robot host.
#[derive(Debug, Parser)]
#[command(name = "navi", version, about = "Navi-Robot host: drive the arm, plan needle paths, check the bus")]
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
    }
}
