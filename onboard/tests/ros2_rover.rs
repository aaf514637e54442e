//! The onboard ROS 2 side against the real simulator: `gta-sim serve --vehicle rover` runs as a
//! child process (DDS on 127.0.0.1, a domain private to the test); its camera frames arrive
//! through [`Ros2Camera`] and integrate into a TSDF map whose floor is at z = 0, its odometry
//! fills the pose buffer, and `GoTo`s go through [`Nav2Client`]: a reachable one arrives (the
//! simulator's truth report agrees), one inside a wall fails, a cancel stops the rover, and a
//! Nav2 that is not there is a typed error.

#![allow(
    clippy::unwrap_used,
    clippy::print_stdout,
    reason = "test helpers: a failure there is the test failing; numbers for the log"
)]

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use gta_onboard::config::{Config, Nav2Distro};
use gta_onboard::hal::{Clock, SystemClock};
use gta_onboard::mapping::{IntegratorConfig, TsdfIntegrator};
use gta_onboard::pose::{AngleBuffer, BufferParams, PoseBuffer};
use gta_onboard::ros2::nav2::Nav2Failure;
use gta_onboard::ros2::odom::isometry;
use gta_onboard::ros2::{
    Nav2Client, Nav2Error, Nav2Event, Nav2Outcome, Nav2Params, PoseSource, Ros2Camera, Ros2Pose,
    SimClock, capture, context_from_config, node,
};
use gta_proto::map::{MapParams, VoxelMap};
use gta_proto::ros::msgs::TfMessage;
use gta_proto::ros::node::{reliable_qos, subscription, topics};
use nalgebra::Isometry3;

/// A domain id private to this test process and test, outside the ranges gta-sim's own ROS 2
/// tests use (10..=89, 100..=219, 220..=231) so the two suites can run side by side.
fn domain(test: u16) -> u16 {
    const BASES: [u16; 4] = [2, 6, 90, 94];
    BASES[(std::process::id() % 4) as usize] + test
}

/// The simulator binary: `GTA_SIM` or the workspace's `target/debug/gta-sim` (built by
/// `cargo test --workspace`, or `cargo build -p gta-sim --bin gta-sim`).
fn sim_bin() -> PathBuf {
    if let Some(p) = std::env::var_os("GTA_SIM") {
        return PathBuf::from(p);
    }
    let target = std::env::var_os("CARGO_TARGET_DIR").map_or_else(
        || PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../target"),
        PathBuf::from,
    );
    let bin = target.join("debug/gta-sim");
    assert!(
        bin.is_file(),
        "the rover tests run the real simulator, and {} is missing: build it with \
         `cargo build -p gta-sim --bin gta-sim` (or point GTA_SIM at one)",
        bin.display()
    );
    bin
}

/// The simulator as a command. Its binary finds `MuJoCo` through an `rpath` into the target
/// directory it was built in; `LD_LIBRARY_PATH` also names this target's `mujoco/*/lib`, for a
/// binary built elsewhere.
fn sim() -> Command {
    let bin = sim_bin();
    let mut cmd = Command::new(&bin);
    let mujoco = bin
        .parent()
        .and_then(|d| d.parent())
        .map(|t| t.join("mujoco"));
    let mut dirs: Vec<PathBuf> = mujoco
        .and_then(|m| std::fs::read_dir(m).ok())
        .into_iter()
        .flatten()
        .filter_map(Result::ok)
        .map(|e| e.path().join("lib"))
        .filter(|p| p.is_dir())
        .collect();
    if let Some(old) = std::env::var_os("LD_LIBRARY_PATH") {
        dirs.extend(std::env::split_paths(&old));
    }
    if let Ok(joined) = std::env::join_paths(dirs) {
        cmd.env("LD_LIBRARY_PATH", joined);
    }
    cmd
}

fn run_json(args: &[&str]) -> serde_json::Value {
    let out = sim().args(args).output().unwrap();
    assert!(
        out.status.success(),
        "gta-sim {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// Habitat (y up) to world (z up): `(x, −z)`.
fn world_xy(h: &serde_json::Value) -> [f64; 2] {
    [h[0].as_f64().unwrap(), -h[2].as_f64().unwrap()]
}

/// Goals for a rover that starts at `start` (world x, y, heading): a point of the scene's
/// first episode's reference path (on the rover's navigable grid by construction) 1.5 m or more
/// away, and a point inside the first room's wall.
struct Plan {
    start: [f64; 3],
    reachable: [f64; 2],
    wall: [f64; 2],
}

fn plan(start: [f64; 3]) -> Plan {
    let eps = run_json(&[
        "episodes",
        "--seed",
        "3",
        "--count",
        "1",
        "--vehicle",
        "rover",
    ]);
    let ep = &eps["episodes"][0];
    let reachable = ep["reference_path"]
        .as_array()
        .unwrap()
        .iter()
        .map(world_xy)
        .filter(|p| (p[0] - start[0]).hypot(p[1] - start[1]) >= 1.5)
        .min_by(|a, b| {
            let da = (a[0] - start[0]).hypot(a[1] - start[1]);
            let db = (b[0] - start[0]).hypot(b[1] - start[1]);
            da.total_cmp(&db)
        })
        .expect("a reference path point 1.5 m away");
    let json = std::env::temp_dir().join(format!("gta-onboard-scene-{}.json", std::process::id()));
    let out = sim()
        .args(["scene", "--seed", "3", "--out", "/dev/null", "--json"])
        .arg(&json)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let scene: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let _ = std::fs::remove_file(&json);
    let min = &scene["scene"]["rooms"][0]["rect"]["min"];
    let wall = [min[0].as_f64().unwrap(), min[1].as_f64().unwrap() + 0.3];
    Plan {
        start,
        reachable,
        wall,
    }
}

/// Odom coordinates of a world point (odom is the rover's start pose).
fn odom(plan: &Plan, world: [f64; 2]) -> [f64; 2] {
    let [x, y, yaw] = plan.start;
    let (dx, dy) = (world[0] - x, world[1] - y);
    let (s, c) = yaw.sin_cos();
    [c * dx + s * dy, -s * dx + c * dy]
}

struct Sim {
    child: Child,
    report: PathBuf,
    /// World x, y and heading of the rover's start (the odom origin).
    start: [f64; 3],
}

impl Sim {
    fn start(domain: u16, tag: &str, extra: &[&str]) -> Self {
        let report = std::env::temp_dir().join(format!(
            "gta-onboard-ros2-{}-{tag}.json",
            std::process::id()
        ));
        let mut child = sim()
            .args([
                "serve",
                "--scene",
                "3",
                "--vehicle",
                "rover",
                "--ros-domain",
            ])
            .arg(domain.to_string())
            .args(["--duration-s", "400", "--report"])
            .arg(&report)
            .args(extra)
            .stdout(Stdio::piped())
            .spawn()
            .expect("starting gta-sim serve");
        let stdout = child.stdout.take().unwrap();
        let mut lines = BufReader::new(stdout).lines();
        // "start pose world x X y Y z Z yaw YAW rad ..."
        let start = lines
            .by_ref()
            .map_while(Result::ok)
            .find_map(|l| {
                let rest = l.strip_prefix("start pose world ")?.to_owned();
                let w: Vec<&str> = rest.split_whitespace().collect();
                Some([w[1], w[3], w[7]].map(|v| v.parse::<f64>().unwrap()))
            })
            .expect("gta-sim serve printed no start pose");
        std::thread::spawn(move || for _ in lines {});
        Self {
            child,
            report,
            start,
        }
    }

    /// Stops the simulator with Ctrl-C and reads its truth report.
    fn stop(mut self) -> serde_json::Value {
        let pid = self.child.id().to_string();
        let _ = Command::new("kill").args(["-INT", &pid]).status();
        let status = self.child.wait().unwrap();
        assert!(status.success(), "gta-sim serve exited with {status}");
        let text = std::fs::read_to_string(&self.report).expect("no report");
        let _ = std::fs::remove_file(&self.report);
        serde_json::from_str(&text).unwrap()
    }
}

impl Drop for Sim {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

#[allow(clippy::disallowed_methods, reason = "a test's wall-clock timeout")]
fn deadline(s: f64) -> Instant {
    Instant::now() + Duration::from_secs_f64(s)
}

#[allow(clippy::disallowed_methods, reason = "a test's wall-clock timeout")]
fn before(t: Instant) -> bool {
    Instant::now() < t
}

#[test]
fn ros2_camera_frames_integrate_into_a_tsdf_map_with_the_floor_at_z0_and_odometry_arrives() {
    let d = domain(0);
    let sim = Sim::start(d, "camera", &["--camera", "320x240@10", "--speed", "1"]);
    // The shipped rover configuration, on the test's domain.
    let config = rover_config(d);
    let ctx = context_from_config(&config.ros2).unwrap();
    let mut n = node(&ctx, "gta_onboard_test_camera").unwrap();
    let mut clock = SimClock::new(&mut n).unwrap();
    let camera = Ros2Camera::from_config(&mut n, &config.camera).unwrap();
    // Capture on its own thread, arrival times on the simulation clock.
    let (frames, capture) = capture::spawn(
        move || camera,
        Arc::new(clock.clock()),
        4,
        Duration::from_millis(2),
    )
    .unwrap();
    let mut pose = Ros2Pose::new(
        &mut n,
        &PoseSource::Odometry(config.autopilot.odom_topic.clone()),
        Some(""),
    )
    .unwrap();
    // The same pose from /tf.
    let mut tf_pose = Ros2Pose::new(
        &mut n,
        &PoseSource::Tf {
            parent: "odom".into(),
            via: None,
            child: "base_link".into(),
        },
        None,
    )
    .unwrap();
    let mut tf_poses = PoseBuffer::poses(BufferParams::default());
    let mut angles = AngleBuffer::servo_angles(BufferParams::default());
    let tf = subscription::<TfMessage>(
        &mut n,
        topics::TF,
        ("tf2_msgs", "TFMessage"),
        &reliable_qos(100),
    )
    .unwrap();
    let mut poses = PoseBuffer::poses(BufferParams::default());
    let mut body_from_camera: Option<Isometry3<f64>> = None;
    let mut map = VoxelMap::new(MapParams::new(0.05, 0.15).unwrap());
    let mut tsdf = TsdfIntegrator::new(IntegratorConfig::default()).unwrap();
    let mut integrated = 0;
    let mut intrinsics = None;
    let mut waiting = Vec::new();
    let end = deadline(60.0);
    while integrated < 8 && before(end) {
        clock.poll();
        pose.poll(&mut poses, Some(&mut angles));
        tf_pose.poll(&mut tf_poses, None);
        while let Ok(Some((m, _))) = tf.take() {
            for t in m.transforms {
                if t.child_frame_id == "camera_color_optical_frame" {
                    let p = t.transform.translation;
                    body_from_camera = isometry([p.x, p.y, p.z], &t.transform.rotation);
                }
            }
        }
        while let Some(f) = frames.try_recv() {
            intrinsics = Some(f.intrinsics);
            waiting.push(f);
        }
        // Integrate each frame once the pose buffer reaches its stamp.
        let Some(bc) = body_from_camera else {
            std::thread::sleep(Duration::from_millis(5));
            continue;
        };
        waiting.retain(|f| match poses.at(f.stamp) {
            Ok(wb) => {
                assert_eq!(f.frame_id, "camera_color_optical_frame");
                tsdf.integrate(&mut map, &f.depth_frame(wb * bc)).unwrap();
                integrated += 1;
                false
            }
            Err(_) => poses.latest().is_none_or(|l| l.stamp.ns < f.stamp.ns),
        });
        std::thread::sleep(Duration::from_millis(5));
    }
    let stats = frames.stats();
    assert!(capture.stop(), "the capture thread ended cleanly");
    println!("capture {stats:?}, poses {:?}", pose.stats());
    assert!(
        integrated >= 8,
        "only {integrated} frames integrated; {stats:?}"
    );
    assert!(clock.received(), "no /clock");
    assert!(pose.stats().poses >= 10, "{:?}", pose.stats());
    // The servo's joint state: the camera looks ahead (angle 0) at the start.
    assert!(pose.stats().angles >= 5, "{:?}", pose.stats());
    assert!(angles.latest().unwrap().value.abs() < 0.01);
    // /tf's odom -> base_link agrees with /odom.
    assert!(tf_pose.stats().poses >= 10, "{:?}", tf_pose.stats());
    let (a, b) = (poses.latest().unwrap(), tf_poses.latest().unwrap());
    let at_b = poses.at(b.stamp).unwrap_or(a.value);
    assert!(
        (at_b.translation.vector - b.value.translation.vector).norm() < 0.01,
        "{at_b:?} vs {b:?}"
    );
    assert_eq!(stats.bad_image + stats.bad_info, 0, "{stats:?}");
    let intr = intrinsics.unwrap();
    assert_eq!((intr.width, intr.height), (320, 240));
    assert!(map.block_count() > 0);
    // The floor: in front of the rover, the signed distance changes sign near z = 0.
    let wb = poses.latest().unwrap().value;
    let mut crossings = 0;
    for ahead in [1.0, 1.3, 1.6] {
        let p = wb * nalgebra::Point3::new(ahead, 0.0, 0.0);
        let mut last: Option<(f64, f32)> = None;
        let mut z = -0.3;
        while z <= 0.3 {
            if let Some(s) = map.sdf_at([p.x, p.y, z]) {
                if let Some((z0, s0)) = last
                    && s0 < 0.0
                    && s >= 0.0
                {
                    let zc = f64::midpoint(z0, z);
                    assert!(
                        zc.abs() < 0.08,
                        "floor surface at z = {zc} at {ahead} m ahead"
                    );
                    crossings += 1;
                }
                last = Some((z, s));
            }
            z += 0.02;
        }
    }
    assert!(crossings >= 2, "the floor was not found ahead of the rover");
    drop(sim);
}

/// `onboard/config/sim-rover.toml` on domain `d`.
fn rover_config(d: u16) -> Config {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("config/sim-rover.toml");
    let mut config = Config::load(&path).unwrap();
    config.ros2.domain_id = Some(d);
    assert!(config.ros2.loopback_only, "tests keep DDS on 127.0.0.1");
    config
}

/// The Nav2 client and odometry of the rover configuration (`distro` switched).
fn nav2(
    d: u16,
    distro: Nav2Distro,
    params: Nav2Params,
) -> (ros2_client::Node, Nav2Client, Ros2Pose) {
    let mut config = rover_config(d);
    config.autopilot.distro = distro;
    let ctx = context_from_config(&config.ros2).unwrap();
    let mut n = node(&ctx, "gta_onboard_test_nav2").unwrap();
    let client = Nav2Client::from_config(&mut n, &config.autopilot, params).unwrap();
    let pose = Ros2Pose::new(
        &mut n,
        &PoseSource::Odometry(config.autopilot.odom_topic.clone()),
        None,
    )
    .unwrap();
    (n, client, pose)
}

/// Waits for odometry (the participants have discovered each other).
fn wait_for_odom(pose: &mut Ros2Pose, poses: &mut PoseBuffer) {
    let end = deadline(20.0);
    while before(end) {
        if pose.poll(poses, None).is_some() {
            std::thread::sleep(Duration::from_millis(300));
            return;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    panic!("no /odom from the simulator");
}

/// Polls until the goal ends; returns its outcome and the feedback seen.
fn until_done(
    client: &mut Nav2Client,
    pose: &mut Ros2Pose,
    poses: &mut PoseBuffer,
    timeout_s: f64,
    mut on_feedback: impl FnMut(&mut Nav2Client, &gta_onboard::ros2::nav2::Nav2Feedback),
) -> (Nav2Outcome, usize) {
    let clock = SystemClock::new();
    let end = deadline(timeout_s);
    let mut feedback = 0;
    while before(end) {
        pose.poll(poses, None);
        for e in client.poll(clock.now()).unwrap() {
            match e {
                Nav2Event::Feedback(f) => {
                    feedback += 1;
                    on_feedback(client, &f);
                }
                Nav2Event::Done(o) => return (o, feedback),
                Nav2Event::Accepted => {}
            }
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    panic!("the goal did not end in {timeout_s} s");
}

#[test]
fn ros2_nav2_goto_arrives_and_a_goal_inside_a_wall_fails() {
    let d = domain(1);
    let sim = Sim::start(d, "goto", &["--camera", "off", "--speed", "4"]);
    let plan = plan(sim.start);
    let (_n, mut client, mut pose) = nav2(d, Nav2Distro::Jazzy, Nav2Params::default());
    let mut poses = PoseBuffer::poses(BufferParams::default());
    wait_for_odom(&mut pose, &mut poses);
    let clock = SystemClock::new();
    // Inside a wall: Nav2 aborts with GOAL_OCCUPIED.
    let wall = odom(&plan, plan.wall);
    client
        .send_goal(wall[0], wall[1], 0.0, clock.now())
        .unwrap();
    let (o, _) = until_done(&mut client, &mut pose, &mut poses, 15.0, |_, _| {});
    let Nav2Outcome::Failed {
        failure,
        error_code,
        ref reason,
    } = o
    else {
        panic!("a goal in a wall was reached: {o:?}")
    };
    assert_eq!(failure, Nav2Failure::Aborted, "{o:?}");
    assert_eq!(error_code, 206, "{o:?}");
    assert!(reason.contains("occupied"), "{o:?}");
    assert_eq!(o.ack_reason(), gta_proto::wire::AckReason::Unreachable);
    // A reachable goal.
    let goal = odom(&plan, plan.reachable);
    client
        .send_goal(goal[0], goal[1], 0.5, clock.now())
        .unwrap();
    let (o, feedback) = until_done(&mut client, &mut pose, &mut poses, 60.0, |_, _| {});
    assert_eq!(o, Nav2Outcome::Reached);
    assert!(
        client.last_heard().is_some(),
        "Nav2 answered, so it was heard"
    );
    assert!(feedback > 0, "no feedback");
    assert!(!client.is_active());
    std::thread::sleep(Duration::from_millis(300));
    pose.poll(&mut poses, None);
    let at = poses.latest().unwrap().value.translation.vector;
    assert!(
        (at.x - goal[0]).hypot(at.y - goal[1]) < 0.2,
        "odometry {at:?} vs goal {goal:?}"
    );
    let report = sim.stop();
    let goals = report["goals"].as_array().unwrap();
    let statuses: Vec<&str> = goals
        .iter()
        .map(|g| g["status"].as_str().unwrap())
        .collect();
    assert_eq!(statuses, ["aborted", "succeeded"]);
    let truth = &goals[1]["position_world"];
    let (x, y) = (truth[0].as_f64().unwrap(), truth[1].as_f64().unwrap());
    assert!(
        (x - plan.reachable[0]).hypot(y - plan.reachable[1]) < 0.2,
        "truth ({x}, {y}) vs goal {:?}",
        plan.reachable
    );
}

#[test]
fn ros2_nav2_cancel_stops_the_rover_in_the_humble_layout() {
    let d = domain(2);
    let sim = Sim::start(
        d,
        "cancel",
        &["--camera", "off", "--speed", "4", "--ros-distro", "humble"],
    );
    let plan = plan(sim.start);
    let (_n, mut client, mut pose) = nav2(d, Nav2Distro::Humble, Nav2Params::default());
    let mut poses = PoseBuffer::poses(BufferParams::default());
    wait_for_odom(&mut pose, &mut poses);
    let clock = SystemClock::new();
    let goal = odom(&plan, plan.reachable);
    client
        .send_goal(goal[0], goal[1], 0.0, clock.now())
        .unwrap();
    let mut cancelled = false;
    let (o, _) = until_done(&mut client, &mut pose, &mut poses, 30.0, |c, f| {
        if !cancelled && f.navigation_time_s > 1.0 {
            assert!(c.cancel().unwrap());
            cancelled = true;
        }
    });
    assert!(cancelled);
    assert!(
        matches!(
            o,
            Nav2Outcome::Failed {
                failure: Nav2Failure::Canceled,
                ..
            }
        ),
        "{o:?}"
    );
    // Stopped: the odometry twist falls to zero.
    std::thread::sleep(Duration::from_millis(500));
    let odom = pose.poll(&mut poses, None).unwrap();
    assert!(odom.twist.twist.linear.x.abs() < 0.02, "{odom:?}");
    let report = sim.stop();
    assert_eq!(report["goals"][0]["status"], "canceled");
}

#[test]
fn ros2_nav2_that_is_not_there_is_a_typed_error() {
    let d = domain(3);
    let params = Nav2Params {
        answer_timeout: Duration::from_millis(300),
        tries: 2,
        ..Nav2Params::default()
    };
    let (_n, mut client, _pose) = nav2(d, Nav2Distro::Jazzy, params);
    let clock = SystemClock::new();
    client.send_goal(1.0, 0.0, 0.0, clock.now()).unwrap();
    let end = deadline(10.0);
    let err = loop {
        assert!(before(end), "no error from a silent Nav2");
        match client.poll(clock.now()) {
            Ok(events) => assert!(events.is_empty(), "{events:?}"),
            Err(e) => break e,
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    assert!(matches!(err, Nav2Error::NoServer { tries: 2, .. }), "{err}");
    assert_eq!(client.last_heard(), None);
    assert!(!client.is_active());
}
