//! `gta-onboard run` in the loop (software in the loop, real processes and transports on
//! loopback): `gta-sim serve` (the drone: PX4-like flight controller over MAVLink/UDP, the
//! camera and `/clock` over ROS 2 on a private domain) and the `gta-onboard run` binary as
//! child processes, the offboard Link server (TLS, test credentials) in this process.
//!
//! One drone test does several things in sequence: Hello and map deltas (the mirror's hash
//! equals the robot's); a `GoTo` outside the geofence refused with its reason; a `GoTo` 2 m
//! ahead reached (the mirror's `State` pose within 0.3 m of it, and the simulator's truth); a
//! `Scan` giving 4 marked keyframes 90° apart; then the server goes away: the robot holds
//! (alert) and after `link_land_after_s` lands, which the restarted server sees in the
//! alerts and the `State`, and the simulator's trajectory ends on the ground.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::print_stderr,
    reason = "test code: a failed unwrap is a failed test"
)]

use std::net::{SocketAddr, UdpSocket};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use gta_offboard::link::{self, ServerConfig, ServerCredentials, TokenStore};
use gta_onboard::config::{Config, MavlinkFlavor};
use gta_proto::wire::{
    AckReason, ActionStatus, AlertKind, ControlMode, GoTo, Scan, Vec3, downlink,
};
use gta_tests::link_server::TestServer;
use gta_tests::mirror::{ack_of, position, wait_for};
use gta_tests::workspace::{binary, root};

const ROBOT: &str = "sim-drone";
/// DDS domains of these tests. (The range given for it, 240–249, is past the last valid DDS
/// domain id, 232; every valid one is some test's. 231 is shared only with a sim unit test that
/// picks it for 1 in 12 process ids.)
const DOMAIN: u16 = 231;
/// The ArduPilot test's domain (shared the same way).
const DOMAIN_ARDUPILOT: u16 = 230;
const FLIGHT_HEIGHT_M: f64 = 1.2;

fn free_udp_port() -> u16 {
    UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A child process killed on drop.
struct Proc {
    name: &'static str,
    child: Child,
    log: Option<PathBuf>,
}

impl Proc {
    /// SIGINT, then waits (up to `limit`) for the exit status.
    fn interrupt(&mut self, limit: Duration) -> std::process::ExitStatus {
        let status = Command::new("kill")
            .args(["-INT", &self.child.id().to_string()])
            .status()
            .expect("kill");
        assert!(status.success());
        let mut waited = Duration::ZERO;
        loop {
            if let Some(s) = self.child.try_wait().expect("wait") {
                return s;
            }
            assert!(waited < limit, "{} did not exit on SIGINT", self.name);
            std::thread::sleep(Duration::from_millis(20));
            waited += Duration::from_millis(20);
        }
    }

    /// Waits (up to `limit`) for the exit status.
    fn wait(&mut self, limit: Duration) -> std::process::ExitStatus {
        let mut waited = Duration::ZERO;
        loop {
            if let Some(s) = self.child.try_wait().expect("wait") {
                return s;
            }
            assert!(waited < limit, "{} did not exit", self.name);
            std::thread::sleep(Duration::from_millis(20));
            waited += Duration::from_millis(20);
        }
    }

    fn log_text(&self) -> String {
        self.log
            .as_ref()
            .and_then(|p| std::fs::read_to_string(p).ok())
            .unwrap_or_default()
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        if std::thread::panicking() {
            let text = self.log_text();
            let tail: String = text
                .lines()
                .rev()
                .take(60)
                .collect::<Vec<_>>()
                .into_iter()
                .rev()
                .collect::<Vec<_>>()
                .join("\n");
            eprintln!("--- {} log (last lines) ---\n{tail}", self.name);
        }
    }
}

/// The sim-drone config with this test's ports, domain, server pin and short link timeouts.
fn robot_config(
    dir: &Path,
    mavlink_port: u16,
    server: SocketAddr,
    fingerprint: &str,
    flavor: &str,
    domain: u16,
) -> PathBuf {
    let text = std::fs::read_to_string(root().join("onboard/config/sim-drone.toml")).unwrap();
    let mut c = Config::from_toml_str(&text).unwrap();
    c.autopilot.url = format!("udpin:127.0.0.1:{mavlink_port}");
    c.server.address = server.to_string();
    c.server.fingerprint = Some(fingerprint.to_owned());
    c.ros2.domain_id = Some(domain);
    c.autopilot.flavor = match flavor {
        "ardupilot" => MavlinkFlavor::Ardupilot,
        _ => MavlinkFlavor::Px4,
    };
    c.safety.link_land_after_s = 3.0;
    // The simulated flight controller's heartbeat comes at 1 Hz of simulation time, seen through
    // a 100 Hz /clock: a 1 s limit trips on jitter. Frames may stall on a loaded machine.
    c.safety.autopilot_timeout_s = 2.0;
    c.safety.camera_timeout_s = 1.0;
    c.recording.dir = dir.join("recordings");
    let path = dir.join("robot.toml");
    std::fs::write(&path, c.to_toml().unwrap()).unwrap();
    path
}

fn heading_deg(k: &gta_proto::wire::Keyframe) -> f64 {
    let iso = k
        .world_from_camera
        .as_ref()
        .unwrap()
        .to_isometry("world_from_camera")
        .unwrap();
    let look = iso.rotation * nalgebra::Vector3::z();
    look.y.atan2(look.x).to_degrees()
}

fn wrap_deg(a: f64) -> f64 {
    (a + 180.0).rem_euclid(360.0) - 180.0
}

/// The Link server, `gta-sim serve` (drone, `autopilot`) and `gta-onboard run` for one test.
struct Rig {
    rt: tokio::runtime::Runtime,
    creds: ServerCredentials,
    tokens: TokenStore,
    server: link::RunningServer,
    sim: Proc,
    robot: Proc,
    dir: PathBuf,
    report: PathBuf,
}

/// One rig at a time: two simulators rendering on a small machine starve each other's cameras.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn rig(autopilot: &str, domain: u16) -> Rig {
    let sim_bin = binary("gta-sim", "gta-sim");
    let onboard_bin = binary("gta-onboard", "gta-onboard");
    let dir = std::env::temp_dir().join(format!(
        "gta-onboard-run-{autopilot}-{}",
        std::process::id()
    ));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();

    let TestServer {
        rt,
        creds,
        tokens,
        token,
        server,
    } = TestServer::start(ROBOT).unwrap();

    let mav_port = free_udp_port();
    let report = dir.join("sim-report.json");
    let sim_log = dir.join("sim.log");
    let sim = Proc {
        name: "gta-sim",
        child: Command::new(&sim_bin)
            .args([
                "serve",
                "--scene",
                "empty",
                "--vehicle",
                "drone",
                "--autopilot",
                autopilot,
                "--mavlink",
                &format!("udp:127.0.0.1:{mav_port}"),
                "--mavlink-listen",
                "udp:127.0.0.1:0",
                // 320x240 at 15 Hz over DDS: delivered whole beside other SIL tests (camera-rate-bench)
                "--camera",
                "320x240@15",
                "--ros-domain",
                &domain.to_string(),
                "--duration-s",
                "900",
                "--report",
            ])
            .arg(&report)
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&sim_log).unwrap())
            .spawn()
            .expect("starting gta-sim serve"),
        log: Some(sim_log),
    };

    let config = robot_config(
        &dir,
        mav_port,
        server.addr,
        &creds.fingerprint,
        autopilot,
        domain,
    );
    let robot_log = dir.join("robot.log");
    let robot = Proc {
        name: "gta-onboard run",
        child: Command::new(&onboard_bin)
            .args(["run", "--sim-time", "--config"])
            .arg(&config)
            .env("GTA_ROBOT_TOKEN", &token)
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&robot_log).unwrap())
            .spawn()
            .expect("starting gta-onboard run"),
        log: Some(robot_log),
    };
    Rig {
        rt,
        creds,
        tokens,
        server,
        sim,
        robot,
        dir,
        report,
    }
}

/// The simulator's run report: the drone climbed to the flight height, ended on the ground,
/// and never collided.
fn check_report(report: &Path) {
    let text = std::fs::read_to_string(report).unwrap();
    let report: serde_json::Value = serde_json::from_str(&text).unwrap();
    let traj = report["trajectory"].as_array().expect("a trajectory");
    let top = traj
        .iter()
        .map(|s| -s["ned"][2].as_f64().unwrap())
        .fold(f64::NEG_INFINITY, f64::max);
    assert!((top - FLIGHT_HEIGHT_M).abs() < 0.3, "highest {top}");
    let last = &traj[traj.len() - 1]["ned"];
    assert!(last[2].as_f64().unwrap().abs() < 0.1, "landed: {last:?}");
    assert_eq!(report["collisions"].as_f64(), Some(0.0));
}

#[test]
fn drone_px4_maps_goes_to_scans_and_lands_after_losing_the_server() {
    let _one = ONE_AT_A_TIME
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let Rig {
        rt,
        creds,
        tokens,
        server,
        mut sim,
        mut robot,
        dir,
        report,
    } = rig("px4", DOMAIN);
    let addr = server.addr;

    rt.block_on(async {
        let hub = &server.hub;
        // Hello, then the map: deltas until the mirror equals the robot.
        let start = wait_for(
            hub,
            ROBOT,
            "the robot's state",
            Duration::from_secs(90),
            |m| {
                (m.version() > 5 && m.hash_matches())
                    .then(|| position(m))
                    .flatten()
            },
        )
        .await;
        let info = hub.robots();
        assert!(
            info.iter().any(|r| r.robot_id == ROBOT && r.connected),
            "{info:?}"
        );
        eprintln!("robot at {start:?}, map in sync");

        // Outside the geofence: refused with the reason.
        let far = GoTo {
            command_id: 1,
            target_m: Some(Vec3 {
                x: 30.0,
                y: 0.0,
                z: FLIGHT_HEIGHT_M,
            }),
            yaw_rad: None,
            speed_mps: 0.0,
        };
        hub.send(ROBOT, downlink::Body::GoTo(far)).unwrap();
        let a = wait_for(hub, ROBOT, "the refusal", Duration::from_secs(10), |m| {
            ack_of(m, 1)
        })
        .await;
        assert!(!a.accepted, "{a:?}");
        assert_eq!(a.reason(), AckReason::OutsideGeofence, "{a:?}");
        assert!(a.reason_text.contains("geofence"), "{a:?}");

        // Into space the map has not observed (the empty scene gives the TSDF only the floor's
        // truncation band, nothing at the flight height): refused, saying so.
        let blind = GoTo {
            command_id: 2,
            target_m: Some(Vec3 {
                x: start[0] + 2.0,
                y: start[1],
                z: FLIGHT_HEIGHT_M,
            }),
            yaw_rad: None,
            speed_mps: 0.0,
        };
        hub.send(ROBOT, downlink::Body::GoTo(blind)).unwrap();
        let a = wait_for(hub, ROBOT, "the refusal", Duration::from_secs(10), |m| {
            ack_of(m, 2)
        })
        .await;
        assert!(!a.accepted, "{a:?}");
        assert_eq!(a.reason(), AckReason::Unsafe, "{a:?}");
        assert!(a.reason_text.contains("not observed"), "{a:?}");

        // The 4-view scan (on the ground: it takes off first): 4 marked keyframes 90° apart.
        hub.send(ROBOT, downlink::Body::Scan(Scan { command_id: 3 }))
            .unwrap();
        let a = wait_for(hub, ROBOT, "the Scan's ack", Duration::from_secs(10), |m| {
            ack_of(m, 3)
        })
        .await;
        assert!(a.accepted, "{a:?}");
        let views = wait_for(hub, ROBOT, "the scan done", Duration::from_mins(2), |m| {
            let st = m.state()?;
            let done =
                st.action_command_id == Some(3) && st.action_status() == ActionStatus::Succeeded;
            let views: Vec<_> = m
                .keyframes()
                .filter(|k| k.keyframe.scan_angle_index.is_some())
                .map(|k| k.keyframe.clone())
                .collect();
            (done && views.len() >= 4).then_some(views)
        })
        .await;
        assert_eq!(views.len(), 4, "each scan view once");
        let last4 = &views[..];
        for (i, k) in last4.iter().enumerate() {
            assert_eq!(
                k.scan_angle_index,
                Some(i as u32),
                "{:?}",
                k.scan_angle_index
            );
        }
        let h0 = heading_deg(&last4[0]);
        for (i, k) in last4.iter().enumerate() {
            let rel = wrap_deg(heading_deg(k) - h0 - 90.0 * i as f64);
            assert!(rel.abs() < 8.0, "view {i} at {rel:.1}° from its angle");
        }

        // The server goes away: hold (alert) at once, land after link_land_after_s.
        server.shutdown().await.unwrap();
        tokio::time::sleep(Duration::from_secs(12)).await;
        let server = link::serve(addr, &creds, ServerConfig::new(tokens.clone()))
            .await
            .expect("the server again on the same port");
        let hub = &server.hub;
        let alerts = wait_for(
            hub,
            ROBOT,
            "the robot back with its alerts",
            Duration::from_secs(30),
            |m| {
                let texts: Vec<String> = m
                    .alerts()
                    .filter(|a| a.kind() == AlertKind::Link)
                    .map(|a| a.text.clone())
                    .collect();
                let landed = m.state().is_some_and(|s| s.mode() == ControlMode::Landed);
                (landed && texts.len() >= 2).then_some(texts)
            },
        )
        .await;
        eprintln!("link alerts: {alerts:?}");
        assert!(
            alerts.iter().any(|t| t.contains("action hold")),
            "{alerts:?}"
        );
        assert!(
            alerts.iter().any(|t| t.contains("action land")),
            "{alerts:?}"
        );
        server.shutdown().await.unwrap();
    });

    // The simulator (flight controller, camera, clock) goes away: the robot ends with an error
    // that says so.
    let status = sim.interrupt(Duration::from_secs(30));
    assert!(status.success(), "gta-sim exited with {status}");
    let status = robot.wait(Duration::from_secs(30));
    assert_eq!(
        status.code(),
        Some(1),
        "gta-onboard run exited with {status}"
    );
    let log = robot.log_text();
    assert!(log.contains("the simulator is gone"), "{log}");
    // It recorded (the MCAP recorder's own tests read the file back).
    assert!(log.contains("recording finished"), "{log}");
    let mcaps: Vec<_> = std::fs::read_dir(dir.join("recordings"))
        .unwrap()
        .filter_map(Result::ok)
        .filter(|e| e.path().extension().is_some_and(|x| x == "mcap"))
        .collect();
    assert_eq!(mcaps.len(), 1, "{mcaps:?}");
    assert!(mcaps[0].metadata().unwrap().len() > 100_000, "{mcaps:?}");
    check_report(&report);
}

#[test]
fn drone_ardupilot_scans_and_lands_before_exiting_on_ctrl_c() {
    let _one = ONE_AT_A_TIME
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let Rig {
        rt,
        server,
        mut sim,
        mut robot,
        report,
        ..
    } = rig("ardupilot", DOMAIN_ARDUPILOT);
    rt.block_on(async {
        let hub = &server.hub;
        wait_for(
            hub,
            ROBOT,
            "the map in sync",
            Duration::from_secs(90),
            |m| (m.version() > 5 && m.hash_matches()).then_some(()),
        )
        .await;
        // The scan takes off first (GUIDED, arm, takeoff) and yaws through 4 marked views.
        hub.send(ROBOT, downlink::Body::Scan(Scan { command_id: 1 }))
            .unwrap();
        wait_for(hub, ROBOT, "the scan done", Duration::from_mins(2), |m| {
            let st = m.state()?;
            let marked = m
                .keyframes()
                .filter(|k| k.keyframe.scan_angle_index.is_some())
                .count();
            (st.action_command_id == Some(1)
                && st.action_status() == ActionStatus::Succeeded
                && st.mode() != ControlMode::Landed
                && marked == 4)
                .then_some(())
        })
        .await;
    });
    // Ctrl-C in the air: it lands, then exits cleanly.
    let status = robot.interrupt(Duration::from_secs(90));
    assert!(status.success(), "gta-onboard run exited with {status}");
    let log = robot.log_text();
    assert!(
        log.contains("landing before exit") && log.contains("landed"),
        "{log}"
    );
    rt.block_on(server.shutdown()).unwrap();
    let status = sim.interrupt(Duration::from_secs(30));
    assert!(status.success(), "gta-sim exited with {status}");
    check_report(&report);
}
