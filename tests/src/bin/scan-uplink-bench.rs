//! Uplink bytes per second during a real 4-view scan (printed, never asserted): `gta-sim serve`
//! (the rover, its camera at 640×480 and 15 Hz, real time) and `gta-onboard run --sim-time`
//! (5 cm voxels, `onboard/config/sim-rover.toml`) as processes, the Link server (TLS) in this
//! process with its uplink budget. After the robot's map is in sync it is sent a `Scan`; the
//! server's count of received bytes is sampled every 100 ms until the scan ends and the mirror's
//! hash equals the robot's again (the flush).
//!
//! `cargo run --release -p gta-tests --bin scan-uplink-bench -- [BUDGET_BYTES_PER_S] [SEED]`
//! (defaults: 250000 = 2 Mbit/s, house 3). Builds the release binaries it runs first.
#![allow(
    clippy::print_stdout,
    clippy::print_stderr,
    clippy::disallowed_methods,
    reason = "a bench binary prints its numbers and measures wall time"
)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context as _, bail};
use gta_offboard::link::{self, Hub};
use gta_onboard::config::Config;
use gta_proto::wire::{ActionStatus, Scan, downlink};
use gta_tests::link_server::TestServer;
use gta_tests::workspace::{build_release, release_path, root};

const ROBOT: &str = "sim-rover";
const DOMAIN: u16 = 62;

/// A child process killed on drop.
struct Proc(Child);

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = Command::new("kill")
            .args(["-INT", &self.0.id().to_string()])
            .status();
        std::thread::sleep(Duration::from_millis(500));
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn bytes(hub: &Hub) -> u64 {
    hub.robots()
        .iter()
        .find(|r| r.robot_id == ROBOT)
        .map_or(0, |r| r.uplink_bytes)
}

/// Waits (up to `limit`) until `f` holds on the robot's mirror.
fn wait(
    hub: &Hub,
    what: &str,
    limit: Duration,
    mut f: impl FnMut(&link::Mirror) -> bool,
) -> anyhow::Result<()> {
    let start = Instant::now();
    while start.elapsed() < limit {
        if hub.with_mirror(ROBOT, &mut f) == Some(true) {
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    bail!("{what}: not within {} s", limit.as_secs())
}

fn robot_config(
    dir: &Path,
    server: std::net::SocketAddr,
    fingerprint: &str,
) -> anyhow::Result<PathBuf> {
    let text = std::fs::read_to_string(root().join("onboard/config/sim-rover.toml"))?;
    let mut c = Config::from_toml_str(&text)?;
    c.server.address = server.to_string();
    c.server.fingerprint = Some(fingerprint.to_owned());
    c.ros2.domain_id = Some(DOMAIN);
    c.recording.dir = dir.join("recordings");
    let path = dir.join("robot.toml");
    std::fs::write(&path, c.to_toml()?)?;
    Ok(path)
}

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let budget: u64 = args
        .next()
        .map_or(Ok(250_000), |a| a.parse())
        .context("BUDGET_BYTES_PER_S")?;
    let seed = args.next().unwrap_or_else(|| "3".to_owned());
    build_release(&["gta-sim", "gta-onboard"]);
    let dir = std::env::temp_dir().join(format!("gta-scan-uplink-bench-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir)?;

    let TestServer {
        rt,
        creds,
        token,
        server,
        ..
    } = TestServer::start_with(ROBOT, |c| c.uplink_budget_bytes_per_s = budget)?;
    let hub = server.hub.clone();

    let mut sim = Command::new(release_path("gta-sim"))
        .args([
            "serve",
            "--scene",
            &seed,
            "--vehicle",
            "rover",
            "--ros-domain",
        ])
        .arg(DOMAIN.to_string())
        .args(["--camera", "640x480@15", "--duration-s", "900"])
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(dir.join("sim.log"))?)
        .spawn()
        .context("starting gta-sim serve")?;
    let stdout = sim.stdout.take().context("sim stdout")?;
    let _sim = Proc(sim);
    let mut lines = BufReader::new(stdout).lines();
    for line in lines.by_ref() {
        if line?.starts_with("start pose world ") {
            break;
        }
    }
    std::thread::spawn(move || for _ in lines {});
    let config = robot_config(&dir, server.addr, &creds.fingerprint)?;
    let _robot = Proc(
        Command::new(release_path("gta-onboard"))
            .args(["run", "--sim-time", "--config"])
            .arg(&config)
            .env("GTA_ROBOT_TOKEN", &token)
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(dir.join("robot.log"))?)
            .spawn()
            .context("starting gta-onboard run")?,
    );

    wait(&hub, "the map in sync", Duration::from_mins(2), |m| {
        m.version() > 5 && m.hash_matches()
    })?;
    // Let the first view's map settle: the scan's bytes are what the scan adds.
    std::thread::sleep(Duration::from_secs(2));
    wait(
        &hub,
        "the map in sync again",
        Duration::from_secs(30),
        link::Mirror::hash_matches,
    )?;
    let (b0, t0) = (bytes(&hub), Instant::now());
    let v0 = hub.with_mirror(ROBOT, link::Mirror::version).unwrap_or(0);
    hub.send(ROBOT, downlink::Body::Scan(Scan { command_id: 1 }))?;
    let mut samples = vec![(0.0, b0)];
    let mut scan_done = None;
    let mut flushed = None;
    while t0.elapsed() < Duration::from_mins(3) {
        std::thread::sleep(Duration::from_millis(100));
        let t = t0.elapsed().as_secs_f64();
        samples.push((t, bytes(&hub)));
        let (done, in_sync) = hub
            .with_mirror(ROBOT, |m| {
                let done = m.state().is_some_and(|s| {
                    s.action_command_id == Some(1) && s.action_status() == ActionStatus::Succeeded
                });
                (done, m.hash_matches())
            })
            .unwrap_or((false, false));
        if done && scan_done.is_none() {
            scan_done = Some(t);
        }
        if scan_done.is_some() && in_sync {
            flushed = Some(t);
            break;
        }
    }
    let (Some(scan_s), Some(flush_s)) = (scan_done, flushed) else {
        bail!(
            "the scan did not end, or the mirror did not catch up, within 180 s (see {})",
            dir.display()
        );
    };
    let (views, v1) = hub
        .with_mirror(ROBOT, |m| {
            (
                m.keyframes()
                    .filter(|k| k.keyframe.scan_angle_index.is_some())
                    .count(),
                m.version(),
            )
        })
        .unwrap_or((0, 0));
    let total = samples.last().map_or(0, |s| s.1) - b0;
    // the largest 1 s window
    let mut peak = 0u64;
    for (i, &(t, b)) in samples.iter().enumerate() {
        if let Some(&(_, later)) = samples[i..].iter().take_while(|s| s.0 <= t + 1.0).last() {
            peak = peak.max(later - b);
        }
    }
    #[allow(clippy::cast_precision_loss)]
    let (mean_bps, peak_bps) = (total as f64 * 8.0 / flush_s, peak as f64 * 8.0);
    println!(
        "4-view scan (rover, house {seed}, 640x480@15, 5 cm voxels, budget {budget} B/s = {:.2} Mbit/s): scan {scan_s:.1} s, in sync {flush_s:.1} s after the command, {views} scan keyframes, map v{v0} -> v{v1}",
        budget as f64 * 8.0 / 1e6
    );
    println!(
        "uplink bytes from the command to the flush: {total} B, mean {:.3} Mbit/s, peak 1 s window {:.3} Mbit/s; mirror hash equal after the flush",
        mean_bps / 1e6,
        peak_bps / 1e6
    );
    rt.block_on(server.shutdown())?;
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}
