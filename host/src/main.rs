//! The `navi` command-line tool; see `navi --help` and the README.

use clap::Parser;

fn main() -> std::process::ExitCode {
    let cli = navi::cli::Cli::parse();
    match navi::cli::run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("navi: {err:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
