//! `gta-onboard run` driving the simulated rover (software in the loop, real processes and
//! transports on loopback): `gta-sim serve --vehicle rover` (the TurtleBot-4-like base behind
//! an emulated Nav2, `/odom`, `/clock`, the camera on its servo, all over ROS 2 on a private
//! domain, and its control port for the truth) and the `gta-onboard run` binary as child
//! processes, the offboard Link server (TLS, test credentials) in this process.
//!
//! The test, in sequence: Hello and map deltas (the mirror's hash equals the robot's); a `Scan`
//! sweeping the camera servo gives 4 marked keyframes 90° apart with the base where it was; a
//! `GoTo` into a wall the map saw is refused with its reason; Ctrl-C ends the robot cleanly
//! with its recording closed; the simulator saw no collision. The same scenario with a `GoTo`
//! to a point of floor the robot's own validation accepts on the mirror, reached through Nav2
//! per the simulator's truth within 0.3 m, is `rover_goes_to_an_observed_point_through_nav2`.
//! The TurtleBot 4's setup (`hardware/turtlebot4`): the servo on sysfs PWM (`[servo.pwm]`, the
//! simulator playing the PWM channel in a temporary folder and turning its servo to the duty
//! cycle the robot writes) and the pose from `/tf` through the localizer's `map → odom`; the
//! scan also turns the simulator's servo through the 4 angles, and the robot leaves it at 0 on
//! exit: `rover_scans_with_its_servo_on_sysfs_pwm_and_its_pose_from_tf`.
//!
//! DDS domain 228: inside the range gta-sim's own unit tests pick from (220..=231), which run
//! in another test binary (cargo runs test binaries one after another).

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::print_stderr,
    reason = "test code: a failed unwrap is a failed test"
)]

use std::f64::consts::FRAC_PI_2;
use std::io::{BufRead, BufReader, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use gta_offboard::link::Mirror;
use gta_onboard::config::Config;
use gta_proto::wire::{AckReason, ActionStatus, GoTo, Scan, Vec3, downlink};
use gta_tests::link_server::TestServer;
use gta_tests::mirror::{ack_of, position, wait_for};
use gta_tests::workspace::{binary, root};

const ROBOT: &str = "sim-rover";
const DOMAIN: u16 = 228;
const SEED: &str = "3";

/// A child process killed on drop (its log's tail printed when the test fails).
struct Proc {
    name: &'static str,
    child: Child,
    log: PathBuf,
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

    fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        if std::thread::panicking() {
            let text = self.log_text();
            let lines: Vec<&str> = text.lines().collect();
            let tail = lines[lines.len().saturating_sub(80)..].join("\n");
            eprintln!("--- {} log (last lines) ---\n{tail}", self.name);
        }
    }
}

/// The simulator's control port: its truth (`status`).
struct Control {
    writer: TcpStream,
    reader: BufReader<TcpStream>,
}

impl Control {
    fn connect(addr: SocketAddr) -> Self {
        let stream = TcpStream::connect(addr).unwrap();
        stream
            .set_read_timeout(Some(Duration::from_secs(30)))
            .unwrap();
        Self {
            writer: stream.try_clone().unwrap(),
            reader: BufReader::new(stream),
        }
    }

    fn status(&mut self) -> serde_json::Value {
        self.writer.write_all(b"status\n").unwrap();
        let mut line = String::new();
        self.reader.read_line(&mut line).unwrap();
        let v: serde_json::Value = serde_json::from_str(&line).unwrap();
        assert_eq!(v["ok"], true, "{v}");
        v
    }

    /// The true servo angle.
    fn servo_rad(&mut self) -> f64 {
        let v = self.status();
        v["servo_rad"].as_f64().unwrap()
    }

    /// The rover's true world position (x, y) and heading.
    fn truth(&mut self) -> [f64; 3] {
        let v = self.status();
        let p = &v["position"];
        [
            p[0].as_f64().unwrap(),
            p[1].as_f64().unwrap(),
            v["yaw_rad"].as_f64().unwrap(),
        ]
    }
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

/// The sim-rover config with this test's domain, server pin and recording folder.
fn robot_config(
    dir: &Path,
    server: SocketAddr,
    fingerprint: &str,
    pwm: Option<&Path>,
) -> (PathBuf, Config) {
    let text = std::fs::read_to_string(root().join("onboard/config/sim-rover.toml")).unwrap();
    let mut c = Config::from_toml_str(&text).unwrap();
    c.servo.pwm = pwm.map(|root| gta_onboard::servo::PwmConfig {
        sysfs_root: root.to_owned(),
        ..gta_onboard::servo::PwmConfig::default()
    });
    if pwm.is_some() {
        // as on the TurtleBot 4 with a map: map -> odom -> base_link from /tf
        c.autopilot.pose_source = gta_onboard::config::RoverPoseSource::Tf;
    }
    c.server.address = server.to_string();
    c.server.fingerprint = Some(fingerprint.to_owned());
    c.ros2.domain_id = Some(DOMAIN);
    // Frames may stall on a loaded machine.
    c.safety.camera_timeout_s = 1.0;
    c.recording.dir = dir.join("recordings");
    let path = dir.join("robot.toml");
    std::fs::write(&path, c.to_toml().unwrap()).unwrap();
    (path, c)
}

/// A point of open floor the map has observed, 1–2 m from `from`, that the robot's own
/// validation accepts on the mirror's map (which equals the robot's); else the refusals.
fn observed_goal(m: &Mirror, config: &Config, from: [f64; 3]) -> Result<[f64; 2], Vec<String>> {
    let params = gta_onboard::validate::Params::from_config(config);
    let fence = config.geofence();
    let mut refusals = Vec::new();
    for r in [1.5, 1.2, 1.8, 1.0, 2.0] {
        for k in 0..24 {
            let a = f64::from(k) * std::f64::consts::TAU / 24.0;
            let target = [from[0] + r * a.cos(), from[1] + r * a.sin(), from[2]];
            match gta_onboard::validate::validate_goto(
                m.map(),
                fence.as_ref(),
                &params,
                from,
                target,
            ) {
                Ok(_) => return Ok([target[0], target[1]]),
                Err(e) => refusals.push(e.to_string()),
            }
        }
    }
    Err(refusals)
}

/// A point just inside a wall the map saw, 0.6–2.5 m from `from` at body height.
fn wall_point(m: &Mirror, from: [f64; 3]) -> Option<[f64; 2]> {
    for k in 0..24 {
        let a = f64::from(k) * std::f64::consts::TAU / 24.0;
        let dir = [a.cos(), a.sin(), 0.0];
        let origin = [from[0], from[1], from[2] + 0.3];
        if let Some(hit) = m.map().ray_cast(origin, dir, 2.5)
            && hit.distance_m > 0.6
            && hit.normal[2].abs() < 0.5
        {
            return Some([hit.point[0] + 0.1 * dir[0], hit.point[1] + 0.1 * dir[1]]);
        }
    }
    None
}

/// One rig at a time: they share the DDS domain (and two rendering simulators starve each
/// other's cameras here).
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[test]
fn rover_maps_scans_with_its_servo_refuses_a_wall_and_stops_on_ctrl_c() {
    scenario(false, false);
}

/// The same with the TurtleBot 4's setup: the servo on sysfs PWM (the simulator's servo follows
/// the duty cycle the robot's driver writes), the pose from `/tf` through `map → odom`.
#[test]
fn rover_scans_with_its_servo_on_sysfs_pwm_and_its_pose_from_tf() {
    scenario(false, true);
}

/// A `GoTo` to floor the map observed 1–2 m away (seen at grazing incidence from the camera's
/// 0.3 m), which the robot validates (unobserved floor within its 0.6 m blind radius counts as
/// free), reached through Nav2.
#[test]
fn rover_goes_to_an_observed_point_through_nav2() {
    scenario(true, false);
}

#[allow(clippy::too_many_lines, reason = "one scenario, step by step")]
fn scenario(go_to: bool, pwm: bool) {
    let _one = ONE_AT_A_TIME
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let sim_bin = binary("gta-sim", "gta-sim");
    let onboard_bin = binary("gta-onboard", "gta-onboard");
    let dir = std::env::temp_dir().join(format!("gta-onboard-run-rover-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();

    let TestServer {
        rt,
        creds,
        token,
        server,
        ..
    } = TestServer::start(ROBOT).unwrap();

    // The simulator: its start pose (the odom frame's origin) and control port from stdout.
    let report = dir.join("sim-report.json");
    let sim_log = dir.join("sim.log");
    let pwm_root = pwm.then(|| dir.join("pwm"));
    let mut child = Command::new(&sim_bin)
        .args([
            "serve",
            "--scene",
            SEED,
            "--vehicle",
            "rover",
            "--ros-domain",
        ])
        .arg(DOMAIN.to_string())
        // 5 Hz, chosen when whole frames stopped arriving at 15 Hz on a loaded machine (which
        // camera-rate-bench no longer shows); kept, as the scan needs no more.
        .args(["--camera", "320x240@5", "--control", "tcp:127.0.0.1:0"])
        .args(["--duration-s", "900", "--report"])
        .arg(&report)
        .args(
            pwm_root
                .iter()
                .flat_map(|d| [std::ffi::OsStr::new("--servo-pwm"), d.as_os_str()]),
        )
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(&sim_log).unwrap())
        .spawn()
        .expect("starting gta-sim serve");
    let stdout = child.stdout.take().unwrap();
    let mut sim = Proc {
        name: "gta-sim",
        child,
        log: sim_log,
    };
    let mut lines = BufReader::new(stdout).lines();
    let (mut start, mut control) = (None, None);
    for line in lines.by_ref() {
        let line = line.unwrap();
        if let Some(rest) = line.strip_prefix("start pose world ") {
            let w: Vec<&str> = rest.split_whitespace().collect();
            start = Some([w[1], w[3], w[7]].map(|v| v.parse::<f64>().unwrap()));
        }
        if let Some(rest) = line.strip_prefix("control listening tcp:") {
            control = Some(rest.split_whitespace().next().unwrap().parse().unwrap());
        }
        if start.is_some() && control.is_some() {
            break;
        }
    }
    std::thread::spawn(move || for _ in lines {});
    let start: [f64; 3] = start.expect("gta-sim serve printed no start pose");
    let mut control = Control::connect(control.expect("gta-sim serve printed no control port"));
    let to_world = |p: [f64; 2]| {
        let (s, c) = start[2].sin_cos();
        [
            start[0] + c * p[0] - s * p[1],
            start[1] + s * p[0] + c * p[1],
        ]
    };

    let (config_path, config) =
        robot_config(&dir, server.addr, &creds.fingerprint, pwm_root.as_deref());
    let robot_log = dir.join("robot.log");
    let mut robot = Proc {
        name: "gta-onboard run",
        child: Command::new(&onboard_bin)
            .args(["run", "--sim-time", "--config"])
            .arg(&config_path)
            .env("GTA_ROBOT_TOKEN", &token)
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&robot_log).unwrap())
            .spawn()
            .expect("starting gta-onboard run"),
        log: robot_log,
    };

    rt.block_on(async {
        let hub = &server.hub;
        // Hello, then the map: deltas until the mirror equals the robot.
        let here = wait_for(
            hub,
            ROBOT,
            "the robot's state",
            Duration::from_mins(2),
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
        eprintln!("rover at {here:?} (odom), map in sync");

        // The 4-view scan by the servo: 4 marked keyframes 90° apart.
        hub.send(ROBOT, downlink::Body::Scan(Scan { command_id: 1 }))
            .unwrap();
        let a = wait_for(hub, ROBOT, "the Scan's ack", Duration::from_secs(10), |m| {
            ack_of(m, 1)
        })
        .await;
        assert!(a.accepted, "{a:?}");
        let mut servo_seen = Vec::new();
        let views = wait_for(hub, ROBOT, "the scan done", Duration::from_mins(3), |m| {
            if pwm {
                servo_seen.push(control.servo_rad());
            }
            let st = m.state()?;
            let done =
                st.action_command_id == Some(1) && st.action_status() == ActionStatus::Succeeded;
            let views: Vec<_> = m
                .keyframes()
                .filter(|k| k.keyframe.scan_angle_index.is_some())
                .map(|k| k.keyframe.clone())
                .collect();
            (done && views.len() >= 4).then_some(views)
        })
        .await;
        assert_eq!(views.len(), 4, "each scan view once");
        for (i, k) in views.iter().enumerate() {
            assert_eq!(k.scan_angle_index, Some(i as u32));
        }
        let h0 = heading_deg(&views[0]);
        for (i, k) in views.iter().enumerate() {
            let rel = wrap_deg(heading_deg(k) - h0 - 90.0 * i as f64);
            assert!(rel.abs() < 8.0, "view {i} at {rel:.1}° from its angle");
        }
        if pwm {
            // The simulator's own servo went through the 4 angles (π is past its 3.1 rad stop).
            for want in [0.0, FRAC_PI_2, 3.1, -FRAC_PI_2] {
                assert!(
                    servo_seen.iter().any(|a| (a - want).abs() < 0.05),
                    "the simulator's servo never at {want:.2} rad: {servo_seen:.2?}"
                );
            }
        }
        // The base stayed where it was.
        let truth = control.truth();
        assert!(
            (truth[0] - start[0]).hypot(truth[1] - start[1]) < 0.1,
            "{truth:?} vs {start:?}"
        );

        if go_to {
            // A point of observed open floor: accepted and reached through Nav2.
            let mut refusals_shown = false;
            let (here, goal) = wait_for(
                hub,
                ROBOT,
                "an observed goal",
                Duration::from_secs(30),
                |m| {
                    if !m.hash_matches() {
                        return None;
                    }
                    let here = position(m)?;
                    match observed_goal(m, &config, here) {
                        Ok(g) => Some((here, g)),
                        Err(refusals) => {
                            if !refusals_shown {
                                refusals_shown = true;
                                eprintln!("no observed goal yet from {here:?}: {refusals:?}");
                                for x in [0.8, 1.2, 1.5, 2.0] {
                                    let col: Vec<String> = (-8..=10)
                                        .map(|k| {
                                            let z = f64::from(k) * 0.05;
                                            m.map().sdf_at([here[0] + x, here[1], z]).map_or_else(
                                                || format!("{z:.2}:-"),
                                                |d| format!("{z:.2}:{d:.2}"),
                                            )
                                        })
                                        .collect();
                                    eprintln!("column {x} m ahead: {}", col.join(" "));
                                }
                            }
                            None
                        }
                    }
                },
            )
            .await;
            eprintln!("going from {here:?} to {goal:?} (odom)");
            hub.send(
                ROBOT,
                downlink::Body::GoTo(GoTo {
                    command_id: 2,
                    target_m: Some(Vec3 {
                        x: goal[0],
                        y: goal[1],
                        z: here[2],
                    }),
                    yaw_rad: None,
                    speed_mps: 0.0,
                }),
            )
            .unwrap();
            let a = wait_for(hub, ROBOT, "the GoTo's ack", Duration::from_secs(10), |m| {
                ack_of(m, 2)
            })
            .await;
            assert!(a.accepted, "{a:?}");
            let status = wait_for(hub, ROBOT, "the GoTo's end", Duration::from_mins(3), |m| {
                let st = m.state()?;
                (st.action_command_id == Some(2)
                    && !matches!(
                        st.action_status(),
                        ActionStatus::Running | ActionStatus::Held | ActionStatus::None
                    ))
                .then(|| st.action_status())
            })
            .await;
            assert_eq!(status, ActionStatus::Succeeded);
            let truth = control.truth();
            let want = to_world(goal);
            let off = (truth[0] - want[0]).hypot(truth[1] - want[1]);
            eprintln!("arrived at {truth:?} (world), {off:.3} m from the goal");
            assert!(off < 0.3, "the simulator has it {off:.3} m from the goal");
        }
        // Into a wall the map saw: refused, with the reason.
        let (here, wall) = wait_for(hub, ROBOT, "a wall in view", Duration::from_secs(30), |m| {
            let here = position(m)?;
            wall_point(m, here).map(|w| (here, w))
        })
        .await;
        hub.send(
            ROBOT,
            downlink::Body::GoTo(GoTo {
                command_id: 3,
                target_m: Some(Vec3 {
                    x: wall[0],
                    y: wall[1],
                    z: here[2],
                }),
                yaw_rad: None,
                speed_mps: 0.0,
            }),
        )
        .unwrap();
        let a = wait_for(
            hub,
            ROBOT,
            "the wall GoTo's ack",
            Duration::from_secs(10),
            |m| ack_of(m, 3),
        )
        .await;
        eprintln!("wall at {wall:?}: {a:?}");
        assert!(!a.accepted, "{a:?}");
        // Within d_max and the fence: refused for what is there (no floor, no clearance).
        assert_eq!(a.reason(), AckReason::Unsafe, "{a:?}");
        assert!(!a.reason_text.is_empty(), "{a:?}");
    });

    // Ctrl-C: a clean exit, the recording closed.
    let status = robot.interrupt(Duration::from_mins(1));
    assert!(status.success(), "gta-onboard run exited with {status}");
    let log = robot.log_text();
    assert!(log.contains("stopping"), "{log}");
    assert!(log.contains("recording finished"), "{log}");
    rt.block_on(server.shutdown()).unwrap();
    if let Some(root) = &pwm_root {
        assert!(
            log.contains("rover pose arriving from /tf (map → odom → base_link)"),
            "{log}"
        );
        // Left looking ahead: the pulse for 0 rad, 1.5 ms.
        let duty = std::fs::read_to_string(root.join("pwmchip0/pwm0/duty_cycle")).unwrap();
        assert_eq!(duty.trim(), "1500000");
    }
    let status = sim.interrupt(Duration::from_secs(30));
    assert!(status.success(), "gta-sim exited with {status}");
    let text = std::fs::read_to_string(&report).unwrap();
    let report: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(report["collisions"].as_f64(), Some(0.0), "{text}");
    let _ = std::fs::remove_dir_all(&dir);
}
