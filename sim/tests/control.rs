//! Pausing, stepping and pacing a running simulator from outside:
//! - `gta-sim serve --control tcp:127.0.0.1:0` (a separate process) answers the line protocol
//!   over real TCP: started paused (`--speed 0`) it stands still, steps exactly, resumes;
//! - the rover placed by `--episode ID` stands at the episode's start, and a blocked `--start`
//!   is refused;
//! - the in-process [`gta_sim::serve::spawn`] with ROS 2 on: `/clock` stops while paused and
//!   moves by exactly the steps asked for.
//!
//! Test-private DDS domains: 226 and 227 (ids stop at 232; the ranges other tests compute end at
//! 219).

#![allow(
    clippy::unwrap_used,
    reason = "test helpers: a failure there is the test failing"
)]

use std::io::{BufRead as _, BufReader};
use std::net::SocketAddr;
use std::process::{Child, ChildStdout, Command, Stdio};
use std::time::{Duration, Instant};

use gta_sim::control::TcpClient;
use gta_sim::ros2::msgs::Clock;
use gta_sim::ros2::node::{self, loopback_context, reliable_qos, topics};
use ros2_client::{NodeName, NodeOptions, Subscription};

/// The wall clock (tests wait on real processes).
#[expect(
    clippy::disallowed_methods,
    reason = "the test waits on a real process in wall time"
)]
fn now() -> Instant {
    Instant::now()
}

/// A `gta-sim serve` child, killed on drop.
struct Sim {
    child: Child,
    stdout: BufReader<ChildStdout>,
}

impl Drop for Sim {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Sim {
    fn start(args: &[&str]) -> Self {
        let mut child = Command::new(env!("CARGO_BIN_EXE_gta-sim"))
            .arg("serve")
            .args(args)
            .args(["--control", "tcp:127.0.0.1:0", "--duration-s", "600"])
            .stdout(Stdio::piped())
            .spawn()
            .expect("starting gta-sim serve");
        let stdout = BufReader::new(child.stdout.take().unwrap());
        Self { child, stdout }
    }

    /// Reads the startup lines until the control port's; returns its address and every line.
    fn control_addr(&mut self) -> (SocketAddr, String) {
        let mut all = String::new();
        loop {
            let mut line = String::new();
            let n = self.stdout.read_line(&mut line).unwrap();
            assert!(n > 0, "gta-sim serve ended before its control port:\n{all}");
            all.push_str(&line);
            if let Some(rest) = line.strip_prefix("control listening tcp:") {
                let addr = rest.split_whitespace().next().unwrap().parse().unwrap();
                return (addr, all);
            }
        }
    }
}

/// One connection speaking the line protocol (gta-sim's client); a failure is the test failing.
struct Control(TcpClient);

impl Control {
    fn connect(addr: SocketAddr) -> Self {
        Self(TcpClient::connect(addr, Duration::from_mins(1)).unwrap())
    }

    fn ask(&mut self, request: &str) -> serde_json::Value {
        self.0.ask(request).unwrap()
    }

    fn ok(&mut self, request: &str) -> serde_json::Value {
        self.0.ok(request).unwrap()
    }
}

fn ns(v: &serde_json::Value) -> i64 {
    v["sim_time_ns"].as_i64().unwrap()
}

#[test]
fn the_control_port_pauses_steps_and_resumes_a_separate_simulator() {
    let mut sim = Sim::start(&[
        "--scene",
        "empty",
        "--vehicle",
        "drone",
        "--mavlink-listen",
        "udp:127.0.0.1:0",
        "--mavlink",
        "udp:127.0.0.1:9",
        "--speed",
        "0",
    ]);
    let (addr, _) = sim.control_addr();
    let mut c = Control::connect(addr);
    // Started paused: time stays at zero over half a second of wall time.
    let s0 = c.ok("status");
    assert_eq!(s0["paused"], true, "{s0}");
    std::thread::sleep(Duration::from_millis(500));
    let s1 = c.ok("status");
    assert_eq!(ns(&s1), ns(&s0));
    assert_eq!(s1["position"], s0["position"]);
    // Exactly 500 steps of 2 ms.
    let s2 = c.ok("step 500");
    assert_eq!(ns(&s2), ns(&s1) + 500 * 2_000_000);
    assert_eq!(s2["steps"], s1["steps"].as_u64().unwrap() + 500);
    assert_eq!(s2["paused"], true);
    let s3 = c.ok(r#"{"cmd":"step","n":250}"#);
    assert_eq!(ns(&s3), ns(&s2) + 250 * 2_000_000);
    // Running refuses step; bad requests are answered, not fatal.
    assert_eq!(c.ok("set_speed 4")["speed"], 4.0);
    assert_eq!(ns(&c.ok("status")), ns(&s3), "set_speed does not resume");
    assert_eq!(c.ok("resume")["paused"], false);
    let refused = c.ask("step 1");
    assert_eq!(refused["ok"], false);
    assert!(
        refused["error"].as_str().unwrap().contains("pause"),
        "{refused}"
    );
    assert_eq!(c.ask("fly")["ok"], false);
    std::thread::sleep(Duration::from_millis(400));
    // At 4× real time, 0.4 s of wall time is well over 0.5 s of simulation time.
    let s4 = c.ok("pause");
    assert!(ns(&s4) > ns(&s3) + 500_000_000, "{s3} → {s4}");
    assert_eq!(c.ok("set_speed inf")["speed"], "inf");
    // A second client sees the same simulator.
    let mut other = Control::connect(addr);
    assert_eq!(ns(&other.ok("status")), ns(&s4));
}

#[test]
fn the_rover_starts_where_its_episode_starts_and_a_blocked_start_is_refused() {
    let episode = gta_sim::episode::benchmark::episode(1302).unwrap();
    let (start, yaw) = episode.start_world();
    let mut sim = Sim::start(&[
        "--episode",
        "1302",
        "--vehicle",
        "rover",
        "--ros-domain",
        "226",
        "--camera",
        "off",
        "--speed",
        "0",
    ]);
    let (addr, printed) = sim.control_addr();
    assert!(printed.contains(&episode.scene_id), "{printed}");
    let mut c = Control::connect(addr);
    let s = c.ok("step 50");
    let p = &s["position"];
    let (x, y) = (p[0].as_f64().unwrap(), p[1].as_f64().unwrap());
    assert!(
        (x - start[0]).abs() < 0.02 && (y - start[1]).abs() < 0.02,
        "{s} vs {start:?}"
    );
    let dyaw = (s["yaw_rad"].as_f64().unwrap() - yaw).rem_euclid(std::f64::consts::TAU);
    assert!(
        dyaw.min(std::f64::consts::TAU - dyaw) < 0.02,
        "{s} vs {yaw}"
    );
    drop(sim);

    // Far outside the house: refused with the reason, before any DDS traffic.
    let out = Command::new(env!("CARGO_BIN_EXE_gta-sim"))
        .args(["serve", "--scene", "13", "--vehicle", "rover"])
        .args([
            "--start",
            "-500,-500,0",
            "--ros-domain",
            "226",
            "--camera",
            "off",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("not navigable"), "{err}");
}

#[test]
fn a_spawned_simulator_with_ros_holds_its_clock_while_paused() {
    use gta_sim::serve::{RosConfig, SceneSpec, ServeConfig, spawn};
    use gta_sim::vehicle::fc::Autopilot;

    let domain = 227;
    let mut config = ServeConfig::new(SceneSpec::Empty, Autopilot::Px4);
    config.pacing = gta_sim::clock::Pacing::RealTime { speed: 2.0 };
    config.ros = Some(RosConfig {
        domain,
        camera: None,
    });
    config.control = Some("127.0.0.1:0".parse().unwrap());
    let running = spawn(config).unwrap();
    let ctx = loopback_context(domain).unwrap();
    let mut n = ctx
        .new_node(
            NodeName::new("/", "gta_test_control").unwrap(),
            NodeOptions::new().enable_rosout(false),
        )
        .unwrap();
    let clock: Subscription<Clock> = node::subscription(
        &mut n,
        topics::CLOCK,
        ("rosgraph_msgs", "Clock"),
        &reliable_qos(1000),
    )
    .unwrap();
    let take = |into: &mut Vec<i64>| {
        while let Ok(Some((m, _))) = clock.take() {
            into.push(m.clock.to_ns());
        }
    };
    let mut seen = Vec::new();
    let t0 = now();
    while seen.len() < 20 && t0.elapsed() < Duration::from_secs(30) {
        take(&mut seen);
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(seen.len() >= 20, "{} /clock messages", seen.len());
    let frozen = running.pause().unwrap();
    // What was published before the pause arrives; after it nothing newer does.
    std::thread::sleep(Duration::from_millis(500));
    seen.clear();
    take(&mut seen);
    seen.clear();
    std::thread::sleep(Duration::from_millis(500));
    take(&mut seen);
    // Only the frozen time, republished so that followers know the simulator is alive.
    assert!(
        !seen.is_empty() && seen.iter().all(|&t| t == frozen.sim_time_ns),
        "/clock moved (or fell silent) while paused: {seen:?} (frozen at {})",
        frozen.sim_time_ns
    );
    seen.clear();
    assert_eq!(running.status().unwrap().sim_time_ns, frozen.sim_time_ns);
    // 100 steps (0.2 s): /clock's 100 Hz ticks over exactly that span.
    let stepped = running.step(100).unwrap();
    assert_eq!(stepped.sim_time_ns, frozen.sim_time_ns + 200_000_000);
    let first_tick = (frozen.sim_time_ns / 10_000_000 + 1) * 10_000_000;
    let last_tick = stepped.sim_time_ns / 10_000_000 * 10_000_000;
    let t1 = now();
    while !seen.contains(&last_tick) && t1.elapsed() < Duration::from_secs(10) {
        take(&mut seen);
        std::thread::sleep(Duration::from_millis(5));
    }
    // the 100 Hz ticks of the stepped span (the keepalives repeat the paused times)
    seen.retain(|&t| t > frozen.sim_time_ns && t % 10_000_000 == 0);
    seen.dedup();
    assert_eq!(seen.first(), Some(&first_tick), "{frozen:?}");
    assert_eq!(seen.last(), Some(&last_tick), "{stepped:?}");
    assert_eq!(seen.len(), 20, "{seen:?}");
    // The TCP port of the same simulator agrees.
    let mut c = Control::connect(running.control_addr.unwrap());
    assert_eq!(ns(&c.ok("status")), stepped.sim_time_ns);
    drop(c);
    let report = running.stop().unwrap();
    assert_eq!(report.steps, stepped.steps);
}
