//! Closed-loop missions end to end (issue 6): `gta-sim run` starts the simulator, `gta-onboard`
//! and `gta-offboard` as processes talking over the real transports on 127.0.0.1 (MAVLink/UDP,
//! ROS 2 on a private loopback DDS domain, gRPC/TLS with per-run credentials), starts the
//! benchmark episode through the operator API and scores it on the simulator's truth.
//!
//! - the oracle drone behind the PX4-like and the ArduPilot-like flight controller reaches the
//!   goal of episode 101 (SR 1), with the world paused while the brain thinks;
//! - the oracle rover behind the emulated Nav2 (ROS 2) reaches the same goal (SR 1, SPL > 0.8);
//! - the same episode twice in lockstep (`--lockstep`: the robot steps the simulator) flies the
//!   same trajectory within 1 cm, step for step;
//! - a 5 s cut of the robot's link mid-move (`--link-cut 2:5`): the drone holds, reconnects, the
//!   mirror resyncs (hash equal), the server resumes the move and the episode still succeeds;
//! - the `openai` brain against the loopback OpenAI-compatible server (`gta_tests::openai_server`,
//!   a stand-in for a paid model): a 429 with `Retry-After` is waited out, a malformed answer is
//!   sent back with its error, and the episode ends on the model's `stop`.
//!
//! The missions run one at a time (they share the two cores); each takes about a minute with
//! the debug binaries.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Mutex, MutexGuard, PoisonError};

use gta_tests::openai_server::{OpenAiServer, Reply};
use gta_tests::workspace;
use serde_json::Value;

/// DDS domains of these missions. Every valid id (0–232) is used by some test; these are shared
/// with tests in other binaries, which cargo runs one binary at a time.
const DOMAIN_PX4: u16 = 211;
const DOMAIN_ARDUPILOT: u16 = 212;
const DOMAIN_OPENAI: u16 = 213;
const DOMAIN_ROVER: u16 = 214;
const DOMAIN_LINK_CUT: u16 = 215;
const DOMAIN_LOCKSTEP: u16 = 216;
const DOMAIN_MESH: u16 = 217;

/// The missions' camera stream.
const CAMERA: &str = "160x120@15";

/// One mission at a time, and the three binaries built once (debug, same target directory).
fn mission_lock() -> MutexGuard<'static, ()> {
    static LOCK: Mutex<()> = Mutex::new(());
    let guard = LOCK.lock().unwrap_or_else(PoisonError::into_inner);
    workspace::build(&["gta-sim", "gta-onboard", "gta-offboard"]);
    guard
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gta-mission-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// `gta-sim run ARGS --out DIR`; its stdout, stderr and exit status.
fn run(args: &[&str], out: &Path, env: &[(&str, &str)]) -> (String, String, bool) {
    let sim = workspace::debug_path("gta-sim");
    let mut c = Command::new(&sim);
    // A quarter of the default camera's pixels: each frame is a quarter of the DDS fragments,
    // so a loaded machine running the debug binaries still delivers whole frames.
    c.arg("run")
        .args(["--camera", CAMERA])
        .args(args)
        .arg("--out")
        .arg(out);
    // the model endpoint only where the test gives one
    for k in [
        "GTA_MLLM_BASE_URL",
        "GTA_MLLM_MODEL",
        "GTA_MLLM_API_KEY",
        "GTA_MLLM_PRESET",
    ] {
        c.env_remove(k);
    }
    c.envs(env.iter().copied());
    let o = c
        .output()
        .unwrap_or_else(|e| panic!("cannot run {}: {e}", sim.display()));
    (
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
        o.status.success(),
    )
}

fn read_json(path: &Path) -> Value {
    let text = std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// What every finished run leaves in its folder.
fn check_folder(out: &Path) {
    for f in [
        "episode.json",
        "metrics.json",
        "transcript.html",
        "sim.log",
        "onboard.log",
        "offboard.log",
    ] {
        assert!(out.join(f).is_file(), "{f} missing in {}", out.display());
    }
    let png = std::fs::read(out.join("trajectory.png")).expect("trajectory.png");
    assert!(png.starts_with(b"\x89PNG"), "trajectory.png is not a PNG");
    let transcript = std::fs::read_to_string(out.join("transcript.html")).expect("transcript");
    assert!(
        transcript.contains("trajectory.png"),
        "the transcript shows the picture"
    );
    // the robot's recording
    let robot = out.join("recording");
    let mcaps = std::fs::read_dir(&robot)
        .unwrap_or_else(|e| panic!("{}: {e}", robot.display()))
        .flatten()
        .filter(|e| {
            e.path()
                .extension()
                .is_some_and(|x| x.eq_ignore_ascii_case("mcap"))
        })
        .count();
    assert!(mcaps >= 1, "no MCAP recording in {}", robot.display());
}

/// A finished oracle mission.
struct Mission {
    /// `metrics.json`.
    metrics: Value,
    stdout: String,
    /// The robot's log.
    robot_log: String,
    /// The simulator's true trajectory (10 Hz): simulation time and position.
    truth: Vec<(f64, [f64; 3])>,
}

/// The oracle brain on episode 101 (unless `args` name another) with `vehicle` (`args` pick
/// it), scored on the truth: SR 1, SPL above `min_spl`, NE under 3 m.
fn oracle(name: &str, args: &[&str], domain: u16, min_spl: f64) -> Mission {
    let _one = mission_lock();
    let out = scratch(name);
    let domain = domain.to_string();
    let mut all = vec![
        "--brain",
        "oracle",
        "--ros-domain",
        &domain,
        "--max-time-s",
        "240",
    ];
    if !args.contains(&"--episode") {
        all.extend(["--episode", "101"]);
    }
    all.extend_from_slice(args);
    let (stdout, stderr, ok) = run(&all, &out, &[]);
    assert!(
        ok,
        "gta-sim run failed\nstdout:\n{stdout}\nstderr:\n{stderr}"
    );
    assert!(stdout.starts_with("brain: oracle"), "{stdout}");
    assert!(
        stdout.contains("the world is paused while the brain thinks")
            || stdout.contains("the world, which stands still while the brain thinks"),
        "{stdout}"
    );
    check_folder(&out);
    // the scores went to the server's episode history too (a refusal would be noted)
    assert!(!stdout.contains("metrics not attached"), "{stdout}");
    let m = read_json(&out.join("metrics.json"));
    assert_eq!(m["status"], "stopped", "{m:#}\n{stdout}");
    let metrics = &m["metrics"];
    assert_eq!(metrics["success"].as_f64(), Some(1.0), "{m:#}\n{stdout}");
    assert!(
        metrics["spl"].as_f64().is_some_and(|s| s > min_spl),
        "{m:#}\n{stdout}"
    );
    assert!(
        metrics["distance_to_goal"]
            .as_f64()
            .is_some_and(|d| d < 3.0),
        "{m:#}"
    );
    // the mirror ends with the robot's map
    assert_eq!(m["link"]["hash_matches"], true, "{m:#}");
    let robot_log = std::fs::read_to_string(out.join("onboard.log")).unwrap_or_default();
    let report = read_json(&out.join("sim-report.json"));
    let truth = report["trajectory"]
        .as_array()
        .expect("the simulator's trajectory")
        .iter()
        .map(|s| {
            let p = |i: usize| s["position"][i].as_f64().expect("a position");
            (s["t_s"].as_f64().expect("a time"), [p(0), p(1), p(2)])
        })
        .collect();
    let _ = std::fs::remove_dir_all(&out);
    Mission {
        metrics: m,
        stdout,
        robot_log,
        truth,
    }
}

#[test]
fn the_oracle_drone_reaches_the_goal_behind_px4() {
    oracle("drone-px4", &["--autopilot", "px4"], DOMAIN_PX4, 0.5);
}

#[test]
fn the_oracle_drone_reaches_the_goal_behind_ardupilot() {
    oracle(
        "drone-ardupilot",
        &["--autopilot", "ardupilot"],
        DOMAIN_ARDUPILOT,
        0.5,
    );
}

/// A 5 s cut of the robot's link to the server while the drone moves at step 2 (the runner's
/// relay closes the TLS session and refuses new ones): the robot holds, dials in again, the
/// mirror resyncs from the new session's snapshot, the server resumes the held move, and the
/// episode still succeeds.
#[test]
fn the_oracle_drone_rides_out_a_5_s_link_cut_and_still_reaches_the_goal() {
    let Mission {
        metrics: m,
        stdout,
        robot_log,
        ..
    } = oracle(
        "drone-link-cut",
        &["--autopilot", "px4", "--link-cut", "2:5"],
        DOMAIN_LINK_CUT,
        0.5,
    );
    assert!(
        stdout.contains("link cut for 5.0 s during step 2"),
        "{stdout}"
    );
    assert!(stdout.contains("link cut over"), "{stdout}");
    let link = &m["link"];
    assert_eq!(link["cut"]["happened"], true, "{m:#}");
    assert!(link["cut"]["connections_cut"].as_u64() >= Some(1), "{m:#}");
    assert!(link["reconnects"].as_u64() >= Some(1), "{m:#}");
    // the robot held when the link went (its safety supervisor's alerts), was let go again
    // after the link came back (the server's Resume), and never came to land for it
    let held = robot_log.find("server link lost: no message");
    let cleared = robot_log.find("link_lost cleared");
    assert!(
        held.is_some() && cleared > held,
        "no link hold then release in the robot's log:\n{robot_log}"
    );
    assert!(!robot_log.contains("server link lost for"), "{robot_log}");
}

/// Lockstep (`--lockstep`): the robot steps the simulator and takes in everything each step
/// produced before it decides again, and the world stands still while the server thinks. Twice
/// the same episode: the same steps, and the true trajectories (10 Hz, same simulation times)
/// within 1 cm of each other all the way.
#[test]
fn the_same_episode_twice_in_lockstep_flies_the_same_trajectory_within_1_cm() {
    same_twice_in_lockstep(
        "lockstep",
        &["--autopilot", "px4", "--lockstep"],
        DOMAIN_LOCKSTEP,
    );
}

/// The rover in lockstep: each tick names the requests the robot sent over ROS 2 (its Nav2
/// goals, result requests, servo commands), which the simulator takes in before it steps, and
/// the robot waits for the odometry, servo state and Nav2 answers the steps produced. Twice the
/// same episode drives the same trajectory.
#[test]
fn the_same_rover_episode_twice_in_lockstep_drives_the_same_trajectory_within_1_cm() {
    same_twice_in_lockstep(
        "rover-lockstep",
        &["--vehicle", "rover", "--lockstep"],
        DOMAIN_ROVER,
    );
}

/// Runs the oracle mission of `args` twice and asserts the same steps and the same true
/// trajectory within 1 cm up to where the episode ended.
fn same_twice_in_lockstep(name: &str, args: &[&str], domain: u16) {
    let a = oracle(&format!("{name}-a"), args, domain, 0.5);
    let b = oracle(&format!("{name}-b"), args, domain, 0.5);
    for m in [&a, &b] {
        assert!(m.stdout.contains("time: lockstep"), "{}", m.stdout);
        assert_eq!(m.metrics["time"]["lockstep"], true, "{:#}", m.metrics);
        assert!(
            !m.robot_log.contains("did not arrive"),
            "a tick went on without what the simulator sent:\n{}",
            m.robot_log
        );
    }
    // The same steps with the same outcomes. (Where a move points in the BEV's [0, 1000] grid
    // is left out: the grid spans what the server's mirror had explored, and its pose history
    // is sampled on the server's clock, not the simulation's.)
    let steps = |m: &Mission| -> Vec<String> {
        m.stdout
            .lines()
            .filter(|l| l.starts_with("step "))
            .map(|l| match (l.find(" to ("), l.find(") in view")) {
                (Some(i), Some(j)) if i < j => format!("{}{}", &l[..i], &l[j + 1..]),
                _ => l.to_owned(),
            })
            .collect()
    };
    assert_eq!(steps(&a), steps(&b), "the same steps");
    // The episode ends where the robot last had nothing to do; after that it lets the simulator
    // run free to land, on wall time, so only the episode itself is compared.
    let end = |m: &Mission| -> f64 {
        m.robot_log
            .lines()
            .rev()
            .filter(|l| l.contains("lockstep: nothing to do"))
            .find_map(|l| l.split_once('[')?.1.split_once(']')?.0.parse::<f64>().ok())
            .expect("the robot went idle at the end")
    };
    let (end_a, end_b) = (end(&a), end(&b));
    assert!(
        (end_a - end_b).abs() < 1e-9,
        "the episodes end at {end_a} s and {end_b} s"
    );
    let within = |m: &Mission| -> Vec<(f64, [f64; 3])> {
        m.truth
            .iter()
            .copied()
            .filter(|(t, _)| *t <= end_a)
            .collect()
    };
    let (ta_all, tb_all) = (within(&a), within(&b));
    assert!(ta_all.len() > 100, "{} samples", ta_all.len());
    assert_eq!(ta_all.len(), tb_all.len(), "the same duration");
    let mut worst = (0.0_f64, 0.0);
    for ((ta, pa), (tb, pb)) in ta_all.iter().zip(&tb_all) {
        assert!((ta - tb).abs() < 1e-9, "samples at {ta} s and {tb} s");
        let d = (0..3).map(|i| (pa[i] - pb[i]).powi(2)).sum::<f64>().sqrt();
        if d > worst.0 {
            worst = (d, *ta);
        }
    }
    assert!(
        worst.0 <= 0.01,
        "the trajectories part by {:.4} m at {:.1} s",
        worst.0,
        worst.1
    );
    eprintln!(
        "lockstep: {} samples to the end at {end_a:.3} s, at most {:.4} m apart (at {:.1} s)",
        ta_all.len(),
        worst.0,
        worst.1
    );
}

/// An episode of an episode file on a mesh scene (`gta-sim episodes --mesh` on the two-room OBJ
/// of `sim/tests/data`; the file names the OBJ beside it): `gta-sim run --episodes FILE
/// --episode 2` serves the mesh, starts the drone at the episode's start, and scores the run on
/// the mesh's truth.
#[test]
fn the_oracle_drone_flies_an_episode_of_a_mesh_scene_episode_file() {
    let dir = scratch("mesh-episodes");
    std::fs::create_dir_all(&dir).expect("scratch");
    let data = workspace::root().join("sim/tests/data");
    for f in ["two_rooms.obj", "two_rooms.mtl", "two_rooms.gta.json"] {
        std::fs::copy(data.join(f), dir.join(f)).expect("copy the mesh scene");
    }
    let episodes = dir.join("episodes.json");
    let made = Command::new(workspace::debug_path("gta-sim"))
        .args(["episodes", "--mesh"])
        .arg(dir.join("two_rooms.obj"))
        .args(["--count", "3", "--out"])
        .arg(&episodes)
        .output()
        .expect("gta-sim episodes");
    assert!(
        made.status.success(),
        "{}",
        String::from_utf8_lossy(&made.stderr)
    );
    let file = read_json(&episodes);
    let third = &file["episodes"][2];
    assert_eq!(third["scene_id"], "two_rooms.obj", "{third:#}");
    let text = third["instruction"]["instruction_text"]
        .as_str()
        .expect("an instruction")
        .to_owned();
    let path = episodes.to_string_lossy().into_owned();
    let m = oracle(
        "mesh",
        &["--episodes", &path, "--episode", "2", "--lockstep"],
        DOMAIN_MESH,
        0.5,
    );
    assert!(m.stdout.contains(&text), "{}", m.stdout);
    assert!(
        m.metrics["scene_id"]
            .as_str()
            .is_some_and(|s| s.ends_with("two_rooms.obj")),
        "{:#}",
        m.metrics
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// The rover behind the emulated Nav2 over ROS 2: the floor its level camera sees at grazing
/// incidence is enough for the server's waypoints and the robot's validation alike.
#[test]
fn the_oracle_rover_reaches_the_goal_through_nav2() {
    oracle("rover", &["--vehicle", "rover"], DOMAIN_ROVER, 0.8);
}

#[test]
fn the_openai_brain_waits_out_a_429_retries_a_malformed_answer_and_stops() {
    let _one = mission_lock();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .expect("runtime");
    let server = rt
        .block_on(OpenAiServer::start(Some("sk-loopback-test")))
        .expect("loopback model server");
    let checklist = r#"{"checklist": ["Leave the room", "Stop by the goal"]}"#;
    let stop = r#"{"reasoning": "I am done.", "checklist": [{"done": true, "item": "Leave the room"}, {"done": true, "item": "Stop by the goal"}], "action": {"kind": "stop"}}"#;
    server.push([
        Reply::Text(checklist.into()),
        // step 1: rate limited once, then an answer that is not the schema, then stop
        Reply::Status(429, Some(1)),
        Reply::Text("I think we should go left.".into()),
        Reply::Text(stop.into()),
    ]);
    let out = scratch("openai");
    let base = server.base_url();
    let domain = DOMAIN_OPENAI.to_string();
    let (stdout, stderr, ok) = run(
        &[
            "--episode",
            "101",
            "--ros-domain",
            &domain,
            "--max-time-s",
            "180",
        ],
        &out,
        &[
            ("GTA_MLLM_BASE_URL", &base),
            ("GTA_MLLM_MODEL", "loopback-test-model"),
            ("GTA_MLLM_API_KEY", "sk-loopback-test"),
        ],
    );
    assert!(
        ok,
        "gta-sim run failed\nstdout:\n{stdout}\nstderr:\n{stderr}"
    );
    assert!(stdout.starts_with("brain: openai"), "{stdout}");
    check_folder(&out);
    // the server's record of every model request and answer (replayable)
    assert!(out.join("model.mcap").is_file(), "model.mcap missing");
    let m = read_json(&out.join("metrics.json"));
    assert_eq!(m["status"], "stopped", "{m:#}\n{stdout}");
    assert_eq!(m["steps"], 1, "{m:#}");
    // it stopped where it started: not a success, and scored as such
    assert_eq!(m["metrics"]["success"].as_f64(), Some(0.0), "{m:#}");
    // the wire: checklist, the 429, its retry (the malformed answer), the retry with the error
    let got = server.received();
    assert_eq!(got.len(), 4, "{} requests", got.len());
    for r in &got {
        assert_eq!(r.body["model"], "loopback-test-model");
        assert_eq!(r.authorization.as_deref(), Some("Bearer sk-loopback-test"));
    }
    assert!(
        got[1].image_urls().len() >= 2,
        "a step shows the BEV and ego views"
    );
    let waited_s = (got[2].at.ns - got[1].at.ns) as f64 / 1e9;
    assert!(
        waited_s >= 0.9,
        "Retry-After 1 s honoured, waited {waited_s:.2} s"
    );
    let last = got[3].text();
    assert!(
        last.contains("go left") || last.to_lowercase().contains("json"),
        "the retry carries the error of the malformed answer:\n{last}"
    );
    // the transcript keeps the malformed answer and its error
    let ep = read_json(&out.join("episode.json"));
    let exchanges = ep["steps"][0]["exchanges"].as_array().expect("exchanges");
    assert!(
        exchanges.iter().any(
            |x| x["reply"].as_str().is_some_and(|r| r.contains("go left")) && !x["error"].is_null()
        ),
        "{exchanges:#?}"
    );
    let _ = std::fs::remove_dir_all(&out);
    drop(server);
}
