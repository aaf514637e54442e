//! `gta-onboard`: the companion-computer runtime of gta.
//!
//! ```text
//! gta-onboard check --config onboard/config/sim-drone.toml
//! ```
//!
//! `check` runs the preflight checks that need no hardware (config valid, recording directory
//! writable with enough free space, system clock set) and prints one line per check; it exits
//! with status 1 if any fails.

// A command-line tool: its report is its stdout.
#![allow(clippy::print_stdout)]

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use gta_onboard::hal::SystemClock;
use gta_onboard::preflight;

#[derive(Debug, Parser)]
#[command(
    name = "gta-onboard",
    version,
    about = "The companion-computer runtime of gta"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Preflight checks; one line per check, exit status 1 if any fails.
    Check {
        /// The robot's TOML config.
        #[arg(long)]
        config: PathBuf,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match cli.command {
        Command::Check { config } => {
            let checks = preflight::run(&config, &SystemClock::new());
            for c in &checks {
                println!("{c}");
            }
            if checks.iter().all(|c| c.ok) {
                ExitCode::SUCCESS
            } else {
                ExitCode::FAILURE
            }
        }
    }
}
