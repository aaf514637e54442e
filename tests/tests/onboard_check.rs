//! `gta-onboard check`'s device checks as a process, against the simulator over the real
//! transports (ROS 2 camera and odometry or MAVLink on loopback) and the offboard Link server
//! in this process (TLS, test credentials):
//! - the rover: every line ok (camera frames, the pose from `/tf` through `map → odom`, Nav2's
//!   action server, the server session); with a token the server does not know, only the
//!   server line fails, and the exit status is 1;
//! - the drone (PX4): every line ok, the flight controller's mode named; with the simulator
//!   gone, the camera, pose and autopilot lines fail within the wait and name what is missing.
//!
//! DDS domains 226 and 227: inside the range gta-sim's own unit tests pick from (220..=231),
//! which run in another test binary (cargo runs test binaries one after another).

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::print_stderr,
    reason = "test code: a failed unwrap is a failed test"
)]

use std::net::UdpSocket;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

use gta_onboard::config::{Config, RoverPoseSource};
use gta_tests::link_server::TestServer;
use gta_tests::workspace::{binary, root};

/// The simulator, killed on drop (its log's tail printed when the test fails).
struct Sim {
    child: Child,
    log: PathBuf,
}

impl Drop for Sim {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        if std::thread::panicking() {
            let text = std::fs::read_to_string(&self.log).unwrap_or_default();
            let lines: Vec<&str> = text.lines().collect();
            let tail = lines[lines.len().saturating_sub(40)..].join("\n");
            eprintln!("--- gta-sim log (last lines) ---\n{tail}");
        }
    }
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("gta-onboard-check-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn free_udp_port() -> u16 {
    UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn start_sim(dir: &Path, args: &[&str]) -> Sim {
    let log = dir.join("sim.log");
    let child = Command::new(binary("gta-sim", "gta-sim"))
        .arg("serve")
        .args(args)
        .args(["--duration-s", "600"])
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .expect("starting gta-sim serve");
    Sim { child, log }
}

/// `gta-onboard check ARGS --config CONFIG` with the robot token `token`: the exit status and
/// the lines by check name.
fn check(config: &Path, token: &str, args: &[&str]) -> (bool, Vec<(String, bool, String)>) {
    let out = Command::new(binary("gta-onboard", "gta-onboard"))
        .arg("check")
        .args(args)
        .arg("--config")
        .arg(config)
        .env("GTA_ROBOT_TOKEN", token)
        .output()
        .expect("running gta-onboard check");
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    eprintln!("gta-onboard check {args:?}:\n{stdout}");
    let lines = stdout
        .lines()
        .map(|l| {
            let (status, rest) = l.split_at(4);
            // name padded to 14 columns, then the detail
            let rest = rest.trim_start();
            let name_end = ["recording dir"]
                .iter()
                .find(|n| rest.starts_with(**n))
                .map_or_else(|| rest.find(' ').unwrap_or(rest.len()), |n| n.len());
            (
                rest[..name_end].to_owned(),
                status == "ok  ",
                rest[name_end..].trim().to_owned(),
            )
        })
        .collect();
    (out.status.success(), lines)
}

fn line<'a>(lines: &'a [(String, bool, String)], name: &str) -> &'a (String, bool, String) {
    lines
        .iter()
        .find(|l| l.0 == name)
        .unwrap_or_else(|| panic!("no {name:?} line in {lines:?}"))
}

fn write_config(dir: &Path, mut c: Config, s: &TestServer, domain: u16) -> PathBuf {
    c.server.address = s.addr().to_string();
    c.server.fingerprint = Some(s.creds.fingerprint.clone());
    c.ros2.domain_id = Some(domain);
    c.recording.dir = dir.join("recordings");
    let path = dir.join("robot.toml");
    std::fs::write(&path, c.to_toml().unwrap()).unwrap();
    path
}

fn example(name: &str) -> Config {
    let text = std::fs::read_to_string(root().join("onboard/config").join(name)).unwrap();
    Config::from_toml_str(&text).unwrap()
}

#[test]
fn check_passes_on_the_simulated_rover_and_fails_only_the_server_with_an_unknown_token() {
    const DOMAIN: u16 = 226;
    let dir = scratch("rover");
    let s = TestServer::start("sim-rover").unwrap();
    let _sim = start_sim(
        &dir,
        &[
            "--scene",
            "3",
            "--vehicle",
            "rover",
            "--ros-domain",
            &DOMAIN.to_string(),
            "--camera",
            "320x240@5",
        ],
    );
    let mut c = example("sim-rover.toml");
    c.autopilot.pose_source = RoverPoseSource::Tf;
    let config = write_config(&dir, c, &s, DOMAIN);

    let (ok, lines) = check(&config, &s.token, &["--sim-time", "--wait-s", "20"]);
    let names: Vec<&str> = lines.iter().map(|l| l.0.as_str()).collect();
    assert_eq!(
        names,
        [
            "config",
            "recording dir",
            "clock",
            "camera",
            "pose",
            "autopilot",
            "server"
        ]
    );
    assert!(ok && lines.iter().all(|l| l.1), "{lines:?}");
    assert!(
        line(&lines, "camera").2.starts_with("320x240 on /camera/"),
        "{lines:?}"
    );
    assert!(
        line(&lines, "pose")
            .2
            .contains("in map on /tf (map → odom → base_link)")
    );
    assert!(
        line(&lines, "autopilot")
            .2
            .contains("action server is discovered")
    );
    assert!(line(&lines, "server").2.contains("session accepted"));

    let (ok, lines) = check(&config, "not-a-token", &["--sim-time", "--wait-s", "20"]);
    assert!(!ok);
    let failed: Vec<&str> = lines
        .iter()
        .filter(|l| !l.1)
        .map(|l| l.0.as_str())
        .collect();
    assert_eq!(failed, ["server"], "{lines:?}");
    assert!(line(&lines, "server").2.contains("refused"), "{lines:?}");
    s.shutdown().unwrap();
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn check_passes_on_the_simulated_px4_drone_and_names_what_is_missing_without_it() {
    const DOMAIN: u16 = 227;
    let dir = scratch("drone");
    let s = TestServer::start("sim-drone").unwrap();
    let mav_port = free_udp_port();
    let sim = start_sim(
        &dir,
        &[
            "--scene",
            "empty",
            "--vehicle",
            "drone",
            "--autopilot",
            "px4",
            "--mavlink",
            &format!("udp:127.0.0.1:{mav_port}"),
            "--mavlink-listen",
            "udp:127.0.0.1:0",
            "--camera",
            "160x120@15",
            "--ros-domain",
            &DOMAIN.to_string(),
        ],
    );
    let mut c = example("sim-drone.toml");
    c.autopilot.url = format!("udpin:127.0.0.1:{mav_port}");
    let config = write_config(&dir, c, &s, DOMAIN);

    let (ok, lines) = check(&config, &s.token, &["--sim-time", "--wait-s", "20"]);
    assert!(ok && lines.iter().all(|l| l.1), "{lines:?}");
    assert!(line(&lines, "camera").2.starts_with("160x120"), "{lines:?}");
    assert!(
        line(&lines, "pose").2.starts_with("local position ("),
        "{lines:?}"
    );
    let autopilot = &line(&lines, "autopilot").2;
    assert!(
        autopilot.starts_with("PX4 on udpin:127.0.0.1:"),
        "{autopilot}"
    );
    assert!(autopilot.contains("standby"), "{autopilot}");
    assert!(autopilot.contains("disarmed"), "{autopilot}");

    // The simulator gone: what is missing is named, within the wait.
    drop(sim);
    let (ok, lines) = check(&config, &s.token, &["--wait-s", "1"]);
    assert!(!ok);
    let failed: Vec<&str> = lines
        .iter()
        .filter(|l| !l.1)
        .map(|l| l.0.as_str())
        .collect();
    assert_eq!(failed, ["camera", "pose", "autopilot"], "{lines:?}");
    assert!(
        line(&lines, "camera").2.contains("no frame on /camera/"),
        "{lines:?}"
    );
    assert!(
        line(&lines, "autopilot").2.contains("no HEARTBEAT"),
        "{lines:?}"
    );
    assert!(
        line(&lines, "server").1,
        "the server is still up: {lines:?}"
    );
    s.shutdown().unwrap();
    let _ = std::fs::remove_dir_all(&dir);
}
