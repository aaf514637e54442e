//! `gta-onboard`: the companion-computer runtime of gta.
//!
//! ```text
//! gta-onboard check --config onboard/config/sim-drone.toml [--offline] [--sim-time] [--wait-s 5]
//! gta-onboard replay recordings/gta-sim-drone-20260101T120000.000Z.mcap [--rate 1]
//! gta-onboard run --config onboard/config/sim-drone.toml [--sim-time]
//! ```
//!
//! `run` runs the robot (capture, mapping, control, safety, uplink) until Ctrl-C; a flying
//! drone lands first. It exits with status 1 and a message when a part cannot start or the
//! flight controller is lost.
//!
//! `check` runs the preflight checks and prints one line per check; it exits with status 1 if
//! any fails. First the ones that need no hardware (config valid, recording directory writable
//! with enough free space, system clock set), then, unless `--offline`, the device checks:
//! camera frames arriving, pose valid and fresh, the flight controller or Nav2 reachable (and
//! the flight controller's mode), the servo's PWM channel writable, a session with the server
//! accepted. Nothing moves. The systemd units run `check --offline` before `run` (the camera
//! and the server need not be up yet for the robot to start).
//!
//! `replay` re-runs mapping from a recording's frames and camera poses, with the config stored
//! in it, prints the map's content hash and whether it equals the one recorded at the end (and
//! the periodic checkpoints at their map versions); it exits with status 1 on a mismatch, or
//! when nothing could be checked.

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
        /// Only the checks that need no hardware (config, recording directory, clock).
        #[arg(long)]
        offline: bool,
        /// The camera's and the pose's stamps are the simulator's `/clock` (as `run --sim-time`).
        #[arg(long, conflicts_with = "offline")]
        sim_time: bool,
        /// The longest each device check waits, seconds.
        #[arg(long, default_value_t = 5.0, conflicts_with = "offline")]
        wait_s: f64,
    },
    /// Re-run mapping from a recording; exit status 1 if the map hash differs from the
    /// recorded one.
    Replay {
        /// The MCAP recording.
        recording: PathBuf,
        /// Pace the frames at this multiple of the recorded rate (default: as fast as possible).
        #[arg(long)]
        rate: Option<f64>,
        /// Mapping threads (default: as the recorded config says).
        #[arg(long)]
        threads: Option<usize>,
    },
    /// Run the robot until Ctrl-C (a flying drone lands first).
    Run {
        /// The robot's TOML config.
        #[arg(long)]
        config: PathBuf,
        /// Follow the simulator's `/clock` (ROS's `use_sim_time`) instead of the system clock.
        #[arg(long)]
        sim_time: bool,
        /// With --sim-time: step the simulator in lockstep through its control port
        /// (`gta-sim serve --control ADDR --speed 0`) instead of following its /clock, so the
        /// same episode runs the same however loaded the machine is (simulated drone only).
        #[arg(long, value_name = "127.0.0.1:PORT", requires = "sim_time")]
        lockstep: Option<std::net::SocketAddr>,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match cli.command {
        Command::Replay {
            recording,
            rate,
            threads,
        } => replay(&recording, rate, threads),
        Command::Run {
            config,
            sim_time,
            lockstep,
        } => run(&config, sim_time, lockstep),
        Command::Check {
            config,
            offline,
            sim_time,
            wait_s,
        } => {
            let Ok(wait) = std::time::Duration::try_from_secs_f64(wait_s) else {
                eprintln!("--wait-s must be a non-negative number of seconds, not {wait_s}");
                return ExitCode::FAILURE;
            };
            let devices = gta_onboard::runtime::check::CheckOptions { sim_time, wait };
            let checks =
                preflight::run(&config, &SystemClock::new(), (!offline).then_some(&devices));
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

fn run(path: &std::path::Path, sim_time: bool, lockstep: Option<std::net::SocketAddr>) -> ExitCode {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};

    use gta_onboard::runtime::{self, Recorder, RunOptions};

    let config = match gta_onboard::config::Config::load(path) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("gta-onboard run: {e}");
            return ExitCode::FAILURE;
        }
    };
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    if let Err(e) = ctrlc::set_handler(move || flag.store(true, Ordering::SeqCst)) {
        eprintln!("gta-onboard run: cannot handle Ctrl-C: {e}");
        return ExitCode::FAILURE;
    }
    let options = RunOptions {
        sim_time,
        lockstep,
        stop,
        recorder: Recorder::default(),
        record: true,
    };
    match runtime::run(&config, &options) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("gta-onboard run: {e}");
            ExitCode::FAILURE
        }
    }
}

fn replay(path: &std::path::Path, rate: Option<f64>, threads: Option<usize>) -> ExitCode {
    use gta_onboard::record::replay::{self, ReplayOptions};
    let options = ReplayOptions { rate, threads };
    let report = match replay::replay(path, &options, &SystemClock::new()) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("gta-onboard replay: {e}");
            return ExitCode::FAILURE;
        }
    };
    println!("robot: {}", report.robot_id);
    println!(
        "frames: {} read, {} integrated, {} refused by the integrator, {} poses without a frame",
        report.frames, report.integrated, report.refused, report.unmatched
    );
    println!(
        "time: {:.3} s, integration {:.3} s",
        report.elapsed.as_secs_f64(),
        report.integrate_time.as_secs_f64()
    );
    println!(
        "map: version {}, content hash {}",
        report.map_version, report.content_hash
    );
    println!(
        "checkpoints: {} equal, {} different{}, {} at a version the replay did not reach",
        report.checkpoints_equal,
        report.checkpoints_different,
        report
            .first_difference
            .map(|v| format!(" (first at map version {v})"))
            .unwrap_or_default(),
        report.checkpoints_skipped
    );
    let dropped = report
        .recorded
        .as_ref()
        .and_then(|m| m.get("dropped_integrated"))
        .map_or("?", String::as_str);
    match (report.recorded_hash(), report.matches()) {
        (Some(h), Some(true)) => println!("recorded hash {h}: equal"),
        (Some(h), _) => println!(
            "recorded hash {h}: DIFFERENT (integrated frames the recorder dropped: {dropped})"
        ),
        (None, _) => println!("recorded hash: none (the recording was not finished)"),
    }
    if report.ok() {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    }
}
