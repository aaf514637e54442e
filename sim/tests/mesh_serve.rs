//! Mesh scenes served and used for episodes like procedural houses (issue 3), on a tiny OBJ
//! written here: one 6 m × 4 m room (a floor, four walls, each a separate box) with a 0.6 m box
//! on the floor at x 4.3–4.9, y 1.7–2.3.
//! - `gta-sim serve --scene room.obj --vehicle drone` (a separate process): over the control
//!   port and MAVLink the drone takes off and hovers at the height asked for, in the room;
//! - the rover in the mesh's MJCF drives forward as commanded, stops at the box (physics), and
//!   `serve --vehicle rover` refuses a start inside the box (the truth);
//! - `gta-sim episodes --mesh room.obj`: geodesic references that score SR 1 with `gta-sim
//!   metrics`, instructions from the sidecar's objects, and `serve --episode ID --episodes FILE`
//!   starts the drone at the episode's start, the OBJ found beside the episode file;
//! - a malformed OBJ fails `serve` and `episodes` with its file and line.
//!
//! Test-private DDS domain: 228.

#![allow(
    clippy::unwrap_used,
    reason = "test helpers: a failure there is the test failing"
)]

use std::fmt::Write as _;
use std::io::{BufRead as _, BufReader};
use std::net::{SocketAddr, UdpSocket};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdout, Command, Stdio};
use std::time::Duration;

use gta_sim::control::TcpClient;
use gta_sim::mavlink_fc;
use mavlink::dialects::common::{COMMAND_LONG_DATA, MavCmd, MavMessage, MavResult};

/// An axis-aligned box as OBJ text: 8 vertices after `base` earlier ones, 6 outward faces.
fn obj_box(out: &mut String, name: &str, lo: [f64; 3], hi: [f64; 3], base: usize) -> usize {
    let _ = writeln!(out, "o {name}");
    for k in 0..8 {
        let x = if k & 1 == 0 { lo[0] } else { hi[0] };
        let y = if k & 2 == 0 { lo[1] } else { hi[1] };
        let z = if k & 4 == 0 { lo[2] } else { hi[2] };
        let _ = writeln!(out, "v {x} {y} {z}");
    }
    // Counter-clockwise seen from outside.
    for f in [
        [0, 2, 3, 1],
        [4, 5, 7, 6],
        [0, 1, 5, 4],
        [2, 6, 7, 3],
        [0, 4, 6, 2],
        [1, 3, 7, 5],
    ] {
        let idx: Vec<String> = f.iter().map(|i| (base + i + 1).to_string()).collect();
        let _ = writeln!(out, "f {}", idx.join(" "));
    }
    base + 8
}

/// The room, Z up: floor 6 × 4 m, walls 0.1 m thick and 2.5 m tall, a 0.6 m box.
fn room_obj() -> String {
    let mut s = String::from("# a room with a box\n");
    let mut n = 0;
    n = obj_box(&mut s, "floor", [0.0, 0.0, -0.05], [6.0, 4.0, 0.0], n);
    n = obj_box(&mut s, "south", [0.0, 0.0, 0.0], [6.0, 0.1, 2.5], n);
    n = obj_box(&mut s, "north", [0.0, 3.9, 0.0], [6.0, 4.0, 2.5], n);
    n = obj_box(&mut s, "west", [0.0, 0.1, 0.0], [0.1, 3.9, 2.5], n);
    n = obj_box(&mut s, "east", [5.9, 0.1, 0.0], [6.0, 3.9, 2.5], n);
    obj_box(&mut s, "box", [4.3, 1.7, 0.0], [4.9, 2.3, 0.6], n);
    s
}

/// A fresh folder for one test, removed when dropped.
struct Folder(PathBuf);

impl std::ops::Deref for Folder {
    type Target = Path;

    fn deref(&self) -> &Path {
        &self.0
    }
}

impl Drop for Folder {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn folder(name: &str) -> Folder {
    let dir = std::env::temp_dir().join(format!("gta-mesh-serve-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    Folder(dir)
}

/// The room written to `dir/room.obj`, with a sidecar naming the box when `annotated`.
fn write_room(dir: &Path, annotated: bool) -> PathBuf {
    let obj = dir.join("room.obj");
    std::fs::write(&obj, room_obj()).unwrap();
    if annotated {
        std::fs::write(
            dir.join("room.gta.json"),
            r#"{"objects": [{"label": "box", "colour": "grey", "position": [4.6, 2.0, 0.3]}]}"#,
        )
        .unwrap();
    }
    obj
}

fn gta_sim() -> Command {
    Command::new(env!("CARGO_BIN_EXE_gta-sim"))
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
        let mut child = gta_sim()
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

/// The address after `prefix` in the startup lines (`mavlink listening udp:`).
fn addr_after(printed: &str, prefix: &str) -> SocketAddr {
    let at = printed.find(prefix).unwrap_or_else(|| panic!("{printed}")) + prefix.len();
    printed[at..]
        .split_whitespace()
        .next()
        .unwrap()
        .parse()
        .unwrap()
}

/// The world start pose printed by serve: `start pose world x X y Y z Z yaw W`.
fn printed_start(printed: &str) -> [f64; 4] {
    let at = printed.find("start pose world x ").unwrap();
    let words: Vec<&str> = printed[at..].split_whitespace().collect();
    [
        words[4].parse().unwrap(),
        words[6].parse().unwrap(),
        words[8].parse().unwrap(),
        words[10].parse().unwrap(),
    ]
}

/// One connection speaking the control line protocol.
/// The control port (gta-sim's client); a failure is the test failing.
struct Control(TcpClient);

impl Control {
    fn connect(addr: SocketAddr) -> Self {
        Self(TcpClient::connect(addr, Duration::from_mins(1)).unwrap())
    }

    fn ok(&mut self, request: &str) -> serde_json::Value {
        self.0.ok(request).unwrap()
    }
}

fn position(status: &serde_json::Value) -> [f64; 3] {
    let p = &status["position"];
    [0, 1, 2].map(|i| p[i].as_f64().unwrap())
}

/// Sends a command to the paused FC (it answers while paused), stepping 0.1 s between tries,
/// until it is accepted.
fn command_until_accepted(
    socket: &UdpSocket,
    fc: SocketAddr,
    control: &mut Control,
    command: MavCmd,
    param7: f32,
) {
    let msg = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param1: 1.0,
        param7,
        command,
        target_system: 1,
        target_component: 1,
        ..COMMAND_LONG_DATA::DEFAULT
    });
    let header = mavlink::MavHeader {
        system_id: 255,
        component_id: 190,
        sequence: 0,
    };
    let mut buf = [0u8; 4096];
    for _ in 0..50 {
        socket
            .send_to(&mavlink_fc::encode(header, &msg), fc)
            .unwrap();
        let mut result = None;
        while result.is_none() {
            let Ok((n, _)) = socket.recv_from(&mut buf) else {
                break;
            };
            for (_, m) in mavlink_fc::decode_all(&buf[..n]) {
                if let MavMessage::COMMAND_ACK(a) = m
                    && a.command == command
                {
                    result = Some(a.result);
                }
            }
        }
        if result == Some(MavResult::MAV_RESULT_ACCEPTED) {
            return;
        }
        control.ok("step 50");
    }
    panic!("{command:?} never accepted");
}

#[test]
fn the_drone_takes_off_and_hovers_in_a_served_mesh_scene() {
    let dir = folder("drone");
    let obj = write_room(&dir, false);
    let mut sim = Sim::start(&[
        "--scene",
        obj.to_str().unwrap(),
        "--vehicle",
        "drone",
        "--start",
        "2,2,0",
        "--mavlink-listen",
        "udp:127.0.0.1:0",
        "--mavlink",
        "udp:127.0.0.1:9",
        "--speed",
        "0",
    ]);
    let (addr, printed) = sim.control_addr();
    assert!(printed.contains(obj.to_str().unwrap()), "{printed}");
    let fc = addr_after(&printed, "mavlink listening udp:");
    let mut c = Control::connect(addr);
    // On the mesh floor, where --start put it.
    let s0 = c.ok("step 300");
    let p0 = position(&s0);
    println!("standing: {s0}");
    assert!(
        (p0[0] - 2.0).abs() < 0.01 && (p0[1] - 2.0).abs() < 0.01,
        "{s0}"
    );
    assert!(p0[2] > 0.0 && p0[2] < 0.3, "not on the floor: {s0}");
    let socket = UdpSocket::bind("127.0.0.1:0").unwrap();
    socket
        .set_read_timeout(Some(Duration::from_millis(200)))
        .unwrap();
    command_until_accepted(
        &socket,
        fc,
        &mut c,
        MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        0.0,
    );
    command_until_accepted(&socket, fc, &mut c, MavCmd::MAV_CMD_NAV_TAKEOFF, 1.5);
    // 4 s up, then 2 s of hover: at 1.5 m over the start, still there.
    c.ok("step 2000");
    let climbed = position(&c.ok("step 1000"));
    let hover = position(&c.ok("step 500"));
    println!("climbed to {climbed:?}, hovering at {hover:?}");
    for p in [climbed, hover] {
        assert!((p[2] - p0[2] - 1.5).abs() < 0.15, "{p:?} from {p0:?}");
        assert!((p[0] - 2.0).hypot(p[1] - 2.0) < 0.2, "drifted: {p:?}");
    }
}

#[test]
fn the_rover_drives_in_a_mesh_scene_and_is_stopped_by_its_box() {
    use gta_sim::serve::SceneSpec;
    use gta_sim::truth::Vehicle;
    use gta_sim::vehicle::rover::{RoverSim, Twist, start_on_ground};

    let dir = folder("rover");
    let obj = write_room(&dir, false);
    let world = SceneSpec::Mesh(obj.clone()).world(Vehicle::Rover).unwrap();
    let grid = world.grid.as_ref().unwrap();
    // The truth: the box and its inflation are blocked, the floor before it is not.
    assert!(!grid.is_navigable([4.6, 2.0]) && !grid.is_navigable([4.15, 2.0]));
    assert!(grid.is_navigable([3.9, 2.0]) && grid.is_navigable([1.0, 2.0]));
    assert!(grid.is_navigable(world.start), "{:?}", world.start);
    // Facing +x from x 1: 0.3 m/s towards the box, whose west face is at x 4.3.
    let mut sim = RoverSim::from_mjcf(&world.mjcf, start_on_ground(1.0, 2.0, 0.0, 0.0)).unwrap();
    sim.command(Twist {
        linear_mps: 0.3,
        angular_radps: 0.0,
    });
    for _ in 0..2500 {
        sim.step();
    }
    let after_5s = sim.state().position;
    println!("after 5 s: {after_5s:?}");
    assert!(after_5s.x > 2.0 && after_5s.x < 3.0, "{after_5s:?}");
    assert!((after_5s.y - 2.0).abs() < 0.05, "{after_5s:?}");
    for _ in 0..10_000 {
        sim.step();
    }
    let end = sim.state().position;
    println!("after 25 s: {end:?}, {} collisions", sim.collisions());
    assert!(end.x < 4.3 - 0.1 && end.x > 3.8, "through the box? {end:?}");
    assert!(sim.collisions() > 0);

    // Served: a start inside the box is refused by the truth, before any DDS traffic.
    let out = gta_sim()
        .args([
            "serve",
            "--scene",
            obj.to_str().unwrap(),
            "--vehicle",
            "rover",
        ])
        .args([
            "--start",
            "4.6,2,0",
            "--ros-domain",
            "228",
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
fn the_rover_is_served_in_a_mesh_scene_over_the_control_port() {
    let dir = folder("rover-serve");
    let obj = write_room(&dir, false);
    let mut sim = Sim::start(&[
        "--scene",
        obj.to_str().unwrap(),
        "--vehicle",
        "rover",
        "--start",
        "1.5,1,1.5",
        "--ros-domain",
        "228",
        "--camera",
        "off",
        "--speed",
        "0",
    ]);
    let (addr, printed) = sim.control_addr();
    assert!(printed.contains("vehicle rover"), "{printed}");
    let mut c = Control::connect(addr);
    let s = c.ok("step 300");
    let p = position(&s);
    assert!(
        (p[0] - 1.5).abs() < 0.02 && (p[1] - 1.0).abs() < 0.02,
        "{s}"
    );
    assert!(p[2].abs() < 0.2, "{s}");
    assert!((s["yaw_rad"].as_f64().unwrap() - 1.5).abs() < 0.02, "{s}");
}

/// `gta-sim metrics` (the drone's grid) of each episode's reference path, stopped at its end.
fn score_references(episodes: &Path, dir: &Path) -> serde_json::Value {
    let file: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(episodes).unwrap()).unwrap();
    let mut trajectories = serde_json::Map::new();
    for e in file["episodes"].as_array().unwrap() {
        // In the episode's (Habitat) coordinates, as the file has them.
        let positions = e["reference_path"].clone();
        trajectories.insert(
            e["episode_id"].to_string(),
            serde_json::json!({"positions": positions, "stop_called": true}),
        );
    }
    let traj = dir.join("trajectories.json");
    std::fs::write(&traj, serde_json::Value::Object(trajectories).to_string()).unwrap();
    let out = gta_sim()
        .args(["metrics", "--episodes", episodes.to_str().unwrap()])
        .args([
            "--trajectories",
            traj.to_str().unwrap(),
            "--vehicle",
            "drone",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn mesh_episodes_have_geodesic_references_that_score_and_serve() {
    let dir = folder("episodes");
    let obj = write_room(&dir, true);
    let episodes = dir.join("eps.json");
    let gt = dir.join("eps_gt.json");
    let out = gta_sim()
        .args(["episodes", "--mesh", obj.to_str().unwrap(), "--count", "4"])
        .args(["--vehicle", "drone", "--out", episodes.to_str().unwrap()])
        .args(["--gt", gt.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = std::fs::read_to_string(&episodes).unwrap();
    let file: gta_sim::episode::EpisodeFile = serde_json::from_str(&text).unwrap();
    assert_eq!(file.episodes.len(), 4, "{text}");
    let specs = gta_sim::episode::generate::from_file(&file).unwrap();
    for e in &specs {
        // Written beside the OBJ: the scene is named relative to the episode file.
        assert_eq!(e.scene_id, "room.obj");
        let d = e.geodesic_distance_m.unwrap();
        assert!(d >= 3.0, "{e:?}");
        assert!(e.reference_path.iter().all(|p| (p[2] - 1.3).abs() < 1e-9));
        let length: f64 = e
            .reference_path
            .windows(2)
            .map(|w| (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]))
            .sum();
        assert!((length - d).abs() < 0.05, "{length} vs {d}");
        let gta = e.gta.as_ref().unwrap();
        assert_eq!(gta.vehicle, gta_sim::truth::Vehicle::Drone);
        if gta.goal_label.is_some() {
            assert!(e.instruction.contains("grey box"), "{}", e.instruction);
        }
    }
    assert!(
        specs.iter().any(|e| e.instruction.contains("grey box")),
        "no object goal: {text}"
    );
    // Same scene, same seed: same file.
    let again = dir.join("again.json");
    let out = gta_sim()
        .args(["episodes", "--mesh", obj.to_str().unwrap(), "--count", "4"])
        .args(["--vehicle", "drone", "--out", again.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(out.status.success());
    assert_eq!(std::fs::read_to_string(&again).unwrap(), text);

    // Following the reference to its end and stopping succeeds, geodesically on the mesh
    // (found beside the episode file, whatever the working directory).
    let report = score_references(&episodes, &dir);
    println!("{report}");
    for e in report["episodes"].as_array().unwrap() {
        let m = e;
        assert_eq!(m["success"], 1.0, "{e}");
        assert!(m["distance_to_goal"].as_f64().unwrap() < 0.1, "{e}");
        assert!((m["spl"].as_f64().unwrap() - 1.0).abs() < 0.02, "{e}");
    }

    // Served at an episode's start.
    let first = &specs[0];
    let mut sim = Sim::start(&[
        "--episode",
        &first.episode_id.to_string(),
        "--episodes",
        episodes.to_str().unwrap(),
        // The episode's scene spelt another way is accepted.
        "--scene",
        dir.join(".").join("room.obj").to_str().unwrap(),
        "--vehicle",
        "drone",
        "--mavlink-listen",
        "udp:127.0.0.1:0",
        "--mavlink",
        "udp:127.0.0.1:9",
        "--speed",
        "0",
    ]);
    let (_, printed) = sim.control_addr();
    let [x, y, z, yaw] = printed_start(&printed);
    assert!(
        (x - first.start[0]).abs() < 1e-3 && (y - first.start[1]).abs() < 1e-3,
        "{printed}"
    );
    assert!(
        z < 0.3,
        "the drone stands on the floor under the episode's start: {printed}"
    );
    let dyaw = (yaw - first.start_yaw_rad).rem_euclid(std::f64::consts::TAU);
    assert!(dyaw.min(std::f64::consts::TAU - dyaw) < 1e-3, "{printed}");
}

#[test]
fn a_bare_mesh_gets_route_instructions() {
    let dir = folder("bare");
    let obj = write_room(&dir, false);
    let out = gta_sim()
        .args(["episodes", "--mesh", obj.to_str().unwrap(), "--count", "3"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let file: gta_sim::episode::EpisodeFile = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(file.episodes.len(), 3);
    for e in &file.episodes {
        let text = &e.instruction.instruction_text;
        assert!(text.contains("about") && text.contains(" m"), "{text}");
        assert!(!text.contains("box"), "nothing annotated to name: {text}");
        // Without --out the scene is named as given.
        assert_eq!(e.scene_id, obj.display().to_string());
    }
}

#[test]
fn a_malformed_obj_fails_with_its_file_and_line() {
    let dir = folder("bad");
    let bad = dir.join("bad.obj");
    std::fs::write(
        &bad,
        "v 0 0 0\nv 1 0 0\nv 1 1 0\n# a face past the vertices\nf 1 2 9\n",
    )
    .unwrap();
    let expected = format!("{}:5:", bad.display());
    for vehicle in ["drone", "rover"] {
        let out = gta_sim()
            .args([
                "serve",
                "--scene",
                bad.to_str().unwrap(),
                "--vehicle",
                vehicle,
            ])
            .args(["--ros-domain", "228", "--camera", "off"])
            .args(["--mavlink-listen", "udp:127.0.0.1:0", "--duration-s", "1"])
            .output()
            .unwrap();
        assert!(!out.status.success(), "{vehicle}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(&expected), "{vehicle}: {err}");
    }
    let out = gta_sim()
        .args(["episodes", "--mesh", bad.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains(&expected), "{err}");
    let missing = dir.join("missing.obj");
    let out = gta_sim()
        .args([
            "serve",
            "--scene",
            missing.to_str().unwrap(),
            "--vehicle",
            "drone",
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("missing.obj"),
        "{err}"
    );
}
