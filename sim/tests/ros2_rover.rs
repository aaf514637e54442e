//! The rover behind its emulated Nav2, driven by a ROS 2 client in this process over real DDS
//! (ros2-client/RustDDS, loopback only, a test-private domain): `gta-sim serve --vehicle rover`
//! runs as a separate process; a goal is reached (checked against the simulator's truth report),
//! a goal can be cancelled, and a goal inside a wall aborts with Nav2's `GOAL_OCCUPIED`.

#![allow(
    clippy::unwrap_used,
    reason = "test helpers: a failure there is the test failing"
)]

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use gta_sim::control::TcpClient;
use gta_sim::ros2::msgs::{
    Header, NavResult, NavigateToPoseFeedback, NavigateToPoseGoal, NavigateToPoseResultHumble,
    NavigateToPoseResultJazzy, Odometry, Point, Pose, PoseStamped, Quaternion,
};
use gta_sim::ros2::node::{self, loopback_context, reliable_qos, ros_name, topics};
use gta_sim::ros2::server::odom_from_world;
use gta_sim::truth::{NavGrid, Vehicle};
use gta_sim::vehicle::rover::start_on_ground;
use gta_sim::world::generate_house;
use ros2_client::action::{ActionClient, ActionClientQosPolicies, GoalId, GoalStatusEnum};
use ros2_client::qos::Durability;
use ros2_client::{Node, NodeName, NodeOptions, ServiceMapping, Subscription};

const SEED: u64 = 3;

/// A domain id private to this test process and test (parallel tests and runs don't share).
fn domain(test: u16) -> u16 {
    100 + (std::process::id() % 30) as u16 * 4 + test
}

struct Sim {
    child: Child,
    start: [f64; 3],
    report: std::path::PathBuf,
    /// The control port, when started with `--control`.
    control: Option<String>,
}

impl Sim {
    fn start(domain: u16, tag: &str) -> Self {
        Self::start_with(domain, tag, &[])
    }

    fn start_with(domain: u16, tag: &str, extra: &[&str]) -> Self {
        let report =
            std::env::temp_dir().join(format!("gta-ros2-rover-{}-{tag}.json", std::process::id()));
        let mut child = Command::new(env!("CARGO_BIN_EXE_gta-sim"))
            .args([
                "serve",
                "--scene",
                &SEED.to_string(),
                "--vehicle",
                "rover",
                "--ros-domain",
                &domain.to_string(),
                "--camera",
                "off",
                "--duration-s",
                "400",
                "--report",
            ])
            .arg(&report)
            .args(if extra.contains(&"--speed") {
                &[][..]
            } else {
                &["--speed", "4"][..]
            })
            .args(extra)
            .stdout(Stdio::piped())
            .spawn()
            .expect("starting gta-sim serve");
        let stdout = child.stdout.take().unwrap();
        let wants_control = extra.contains(&"--control");
        let mut start = None;
        let mut control = None;
        for line in BufReader::new(stdout).lines() {
            let line = line.unwrap();
            if let Some(rest) = line.strip_prefix("start pose world ") {
                let w: Vec<&str> = rest.split_whitespace().collect();
                start = Some([w[1], w[3], w[5]].map(|v| v.parse::<f64>().unwrap()));
            }
            if let Some(rest) = line.strip_prefix("control listening tcp:") {
                control = rest.split_whitespace().next().map(str::to_owned);
            }
            if start.is_some() && (control.is_some() || !wants_control) {
                break;
            }
        }
        Self {
            child,
            start: start.expect("gta-sim serve printed no start pose"),
            report,
            control,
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
    }
}

type Client<R> = ActionClient<NavigateToPoseGoal, R, NavigateToPoseFeedback>;

struct Ros<R: NavResult = NavigateToPoseResultJazzy> {
    _node: Node,
    client: Client<R>,
    odom: Subscription<Odometry>,
}

fn client(domain: u16) -> Ros {
    client_for(domain)
}

fn client_for<R: NavResult>(domain: u16) -> Ros<R> {
    let ctx = loopback_context(domain).unwrap();
    let mut node = ctx
        .new_node(
            NodeName::new("/", "gta_test_client").unwrap(),
            NodeOptions::new().enable_rosout(false),
        )
        .unwrap();
    let q = reliable_qos(10);
    let qos = ActionClientQosPolicies {
        goal_service: q.clone(),
        result_service: q.clone(),
        cancel_service: q.clone(),
        feedback_subscription: q.clone(),
        status_subscription: reliable_qos(1).durability(Durability::TransientLocal),
    };
    let client = node
        .create_action_client(
            ServiceMapping::Enhanced,
            &ros_name(topics::NAVIGATE_TO_POSE).unwrap(),
            &node::navigate_to_pose_type(),
            qos,
        )
        .unwrap();
    let odom = node::subscription(&mut node, topics::ODOM, ("nav_msgs", "Odometry"), &q).unwrap();
    Ros {
        _node: node,
        client,
        odom,
    }
}

fn poll<T>(what: &str, timeout_s: f64, mut f: impl FnMut() -> Option<T>) -> T {
    #[allow(clippy::disallowed_methods, reason = "a test's wall-clock timeout")]
    let t0 = Instant::now();
    loop {
        if let Some(v) = f() {
            return v;
        }
        assert!(
            t0.elapsed().as_secs_f64() < timeout_s,
            "timed out after {timeout_s} s waiting for {what}"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

impl<R: NavResult> Ros<R> {
    /// Waits for `/odom` (the participants have discovered each other), then a little for the
    /// action's endpoints to match.
    fn wait_for_sim(&self) -> Odometry {
        let odom = poll("/odom", 20.0, || self.latest_odom());
        std::thread::sleep(Duration::from_millis(500));
        odom
    }

    fn latest_odom(&self) -> Option<Odometry> {
        let mut last = None;
        while let Ok(Some((m, _))) = self.odom.take() {
            last = Some(m);
        }
        last
    }

    /// Sends a goal in `map` and waits until it is accepted (resending once if the first
    /// request was lost before the endpoints matched).
    fn send(&self, xy: [f64; 2], yaw: f64) -> GoalId {
        let goal = NavigateToPoseGoal {
            pose: PoseStamped {
                header: Header::new(0, "map"),
                pose: Pose {
                    position: Point {
                        x: xy[0],
                        y: xy[1],
                        z: 0.0,
                    },
                    orientation: Quaternion::from_yaw(yaw),
                },
            },
            behavior_tree: String::new(),
        };
        for _ in 0..3 {
            let (req, id) = self.client.send_goal(goal.clone()).unwrap();
            #[allow(clippy::disallowed_methods, reason = "a test's wall-clock timeout")]
            let t0 = Instant::now();
            while t0.elapsed() < Duration::from_secs(3) {
                if let Ok(Some(r)) = self.client.receive_goal_response(req) {
                    assert!(r.accepted);
                    return id;
                }
                std::thread::sleep(Duration::from_millis(5));
            }
        }
        panic!("the goal was never answered");
    }

    fn result(&self, id: GoalId, timeout_s: f64) -> (GoalStatusEnum, R) {
        let req = self.client.request_result(id).unwrap();
        poll("the result", timeout_s, || {
            self.client.receive_result(req).ok().flatten()
        })
    }
}

/// The start (world), and a reachable goal (world) 3–7 m away by the geodesic.
fn start_and_goal(start: [f64; 3]) -> ([f64; 2], f64) {
    let scene = generate_house(SEED);
    let grid = NavGrid::new(&scene, Vehicle::Rover);
    let field = grid.distance_field([start[0], start[1]]).unwrap();
    scene
        .rooms
        .iter()
        .filter_map(|r| field.reachable_point_in(&r.interior))
        .filter_map(|p| field.distance_from(p).map(|d| (p, d)))
        .find(|(_, d)| (3.0..7.0).contains(d))
        .expect("no room 3-7 m away")
}

#[test]
fn ros2_navigate_to_pose_reaches_the_goal_in_the_simulators_truth() {
    let d = domain(0);
    let sim = Sim::start(d, "arrive");
    let ros = client(d);
    let odom = ros.wait_for_sim();
    assert_eq!(odom.header.frame_id, "odom");
    assert_eq!(odom.child_frame_id, "base_link");
    assert!(odom.pose.pose.position.x.abs() < 0.01, "{odom:?}");
    let (goal_world, geodesic) = start_and_goal(sim.start);
    let start = start_on_ground(sim.start[0], sim.start[1], 0.0, 0.0);
    let goal = odom_from_world(&start, goal_world);
    let id = ros.send(goal, 0.5);
    let mut feedback = None;
    let (status, result) = {
        let req = ros.client.request_result(id).unwrap();
        poll("the result", 50.0, || {
            if let Ok(Some(f)) = ros.client.receive_feedback(id) {
                feedback.get_or_insert(f);
            }
            ros.client.receive_result(req).ok().flatten()
        })
    };
    assert_eq!(status, GoalStatusEnum::Succeeded, "{result:?}");
    assert_eq!(result.error_code, 0);
    let f = feedback.expect("no feedback");
    assert!(f.distance_remaining > 0.0 && f64::from(f.distance_remaining) < geodesic + 0.5);
    assert_eq!(f.current_pose.header.frame_id, "map");
    // /odom agrees with the goal.
    std::thread::sleep(Duration::from_millis(200));
    let odom = ros.latest_odom().unwrap();
    let p = odom.pose.pose.position;
    assert!(
        (p.x - goal[0]).hypot(p.y - goal[1]) < 0.2,
        "{p:?} vs {goal:?}"
    );
    assert!((odom.pose.pose.orientation.yaw().unwrap() - 0.5).abs() < 0.2);
    // The simulator's truth.
    let report = sim.stop();
    // (A goal resent because its first request was slow to match preempts that one: the last
    // goal is the one that counts.)
    let goals = report["goals"].as_array().unwrap();
    let last = goals.last().unwrap();
    assert_eq!(last["status"], "succeeded", "{goals:?}");
    let at = &last["position_world"];
    let (x, y) = (at[0].as_f64().unwrap(), at[1].as_f64().unwrap());
    assert!(
        (x - goal_world[0]).hypot(y - goal_world[1]) < 0.2,
        "truth ({x}, {y}) vs goal {goal_world:?}"
    );
    assert_eq!(report["collisions"], 0);
}

#[test]
fn ros2_navigate_to_pose_cancel_stops_and_a_goal_in_a_wall_aborts() {
    let d = domain(1);
    let sim = Sim::start(d, "cancel");
    let ros = client(d);
    ros.wait_for_sim();
    let start = start_on_ground(sim.start[0], sim.start[1], 0.0, 0.0);
    // A goal inside the wall of the first room: Nav2's GOAL_OCCUPIED.
    let scene = generate_house(SEED);
    let r = scene.rooms[0].rect;
    let wall = odom_from_world(&start, [r.min[0], r.min[1] + 0.3]);
    let id = ros.send(wall, 0.0);
    let (status, result) = ros.result(id, 10.0);
    assert_eq!(status, GoalStatusEnum::Aborted);
    assert_eq!(result.error_code, 206, "{result:?}");
    assert!(result.error_msg.contains("occupied"), "{result:?}");
    // A far goal, cancelled once the rover moves.
    let (goal_world, _) = start_and_goal(sim.start);
    let id = ros.send(odom_from_world(&start, goal_world), 0.0);
    poll("feedback", 20.0, || {
        ros.client
            .receive_feedback(id)
            .ok()
            .flatten()
            .filter(|f| f.navigation_time.to_s() > 1.0)
    });
    let cancel = ros.client.cancel_goal(id).unwrap();
    let response = poll("the cancel response", 10.0, || {
        ros.client.receive_cancel_response(cancel).ok().flatten()
    });
    assert_eq!(response.goals_canceling.len(), 1, "{response:?}");
    let (status, _) = ros.result(id, 10.0);
    assert_eq!(status, GoalStatusEnum::Canceled);
    // Stopped: the odometry twist falls to zero.
    std::thread::sleep(Duration::from_millis(500));
    let odom = ros.latest_odom().unwrap();
    assert!(odom.twist.twist.linear.x.abs() < 0.02, "{odom:?}");
    let report = sim.stop();
    let goals = report["goals"].as_array().unwrap();
    let statuses: Vec<&str> = goals
        .iter()
        .map(|g| g["status"].as_str().unwrap())
        .collect();
    assert_eq!(statuses.last(), Some(&"canceled"), "{statuses:?}");
    assert!(goals.iter().any(|g| g["error_code"] == 206), "{goals:?}");
}

#[test]
fn ros2_humble_layout_is_selectable_and_a_humble_client_reads_its_result() {
    let d = domain(2);
    let sim = Sim::start_with(d, "humble", &["--ros-distro", "humble"]);
    let ros: Ros<NavigateToPoseResultHumble> = client_for(d);
    ros.wait_for_sim();
    let start = start_on_ground(sim.start[0], sim.start[1], 0.0, 0.0);
    let scene = generate_house(SEED);
    let r = scene.rooms[0].rect;
    let id = ros.send(odom_from_world(&start, [r.min[0], r.min[1] + 0.3]), 0.0);
    let (status, result) = ros.result(id, 10.0);
    assert_eq!(status, GoalStatusEnum::Aborted);
    assert_eq!(result, NavigateToPoseResultHumble::default());
    let (goal_world, _) = start_and_goal(sim.start);
    let id = ros.send(odom_from_world(&start, goal_world), 0.0);
    let (status, _) = ros.result(id, 50.0);
    assert_eq!(status, GoalStatusEnum::Succeeded);
    let report = sim.stop();
    let goals = report["goals"].as_array().unwrap();
    assert_eq!(goals.last().unwrap()["status"], "succeeded", "{goals:?}");
}

/// Lockstep with a rover (`lockstep N SEQ REQUESTS`): the paused simulator takes in the robot's
/// ROS 2 requests before it steps, handles them at the first step, and names what it sent: the
/// odometry's stamp and, for the goal, its feedback and its result.
#[test]
fn ros2_a_rover_in_lockstep_takes_the_requests_in_before_it_steps_and_names_what_it_sent() {
    let d = domain(3);
    let sim = Sim::start_with(
        d,
        "lockstep",
        &["--speed", "0", "--control", "tcp:127.0.0.1:0"],
    );
    let addr = sim.control.as_deref().unwrap().parse().unwrap();
    let mut control = TcpClient::connect(addr, Duration::from_secs(30)).unwrap();
    let mut ask = |line: &str| control.ok(line).unwrap();
    let ros = client(d);
    // Paused, it publishes nothing: step until the odometry arrives (the participants have
    // matched), then let the action's endpoints match too.
    let first = ask("lockstep 25 -");
    assert_eq!(first["lockstep"]["messages_received"], 0, "{first}");
    assert_eq!(first["lockstep"]["last_odom_ns"], 40_000_000, "{first}");
    poll("/odom", 20.0, || {
        ask("lockstep 25 -");
        ros.latest_odom()
    });
    std::thread::sleep(Duration::from_millis(500));

    let (goal_world, _) = start_and_goal(sim.start);
    let start = start_on_ground(sim.start[0], sim.start[1], 0.0, 0.0);
    let goal = odom_from_world(&start, goal_world);
    let (req, id) = ros
        .client
        .send_goal(NavigateToPoseGoal {
            pose: PoseStamped {
                header: Header::new(0, "map"),
                pose: Pose {
                    position: Point {
                        x: goal[0],
                        y: goal[1],
                        z: 0.0,
                    },
                    orientation: Quaternion::from_yaw(0.0),
                },
            },
            behavior_tree: String::new(),
        })
        .unwrap();
    // One request sent: the tick waits until it is in, and the steps answer it.
    let t = ask("lockstep 13 - 1");
    assert_eq!(t["lockstep"]["messages_received"], 1, "{t}");
    let answer = poll("the goal's answer", 5.0, || {
        ros.client.receive_goal_response(req).ok().flatten()
    });
    assert!(answer.accepted);
    let result_req = ros.client.request_result(id).unwrap();
    let key = id.uuid.as_u64_pair().0;
    let mut feedback_seen = false;
    let mut ended = None;
    for _ in 0..4000 {
        let t = ask("lockstep 13 - 2");
        assert_eq!(t["lockstep"]["messages_received"], 2, "{t}");
        assert!(
            t["lockstep"]["last_odom_ns"].as_i64().unwrap()
                > t["sim_time_ns"].as_i64().unwrap() - 20_000_001,
            "the odometry of the last 20 ms: {t}"
        );
        let nav = &t["lockstep"]["nav"];
        if nav.is_object() {
            assert_eq!(nav["goal"].as_u64(), Some(key), "{t}");
            feedback_seen |= nav["feedback_ns"].is_i64();
            if nav["result"] == true {
                ended = Some(t);
                break;
            }
        }
    }
    let ended = ended.expect("the goal never ended");
    assert!(
        feedback_seen,
        "no feedback named before the result: {ended}"
    );
    let (status, _) = poll("the result", 5.0, || {
        ros.client.receive_result(result_req).ok().flatten()
    });
    assert_eq!(status, GoalStatusEnum::Succeeded);
    let report = sim.stop();
    assert_eq!(report["goals"].as_array().unwrap().len(), 1, "{report}");
}
