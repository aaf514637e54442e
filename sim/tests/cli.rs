//! The `gta-sim` binary end to end: `scene` writes deterministic MJCF and annotations, `metrics`
//! scores trajectories against R2R-CE episode files.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use gta_sim::episode::world_to_habitat;
use gta_sim::truth::{NavGrid, Vehicle};
use gta_sim::world::{RoomKind, generate_house};
use serde_json::{Value, json};

fn gta_sim(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_gta-sim"))
        .args(args)
        .output()
        .expect("gta-sim runs")
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("gta-sim-cli-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("a temporary directory");
    dir
}

fn path(p: &Path) -> &str {
    p.to_str().expect("temporary paths are UTF-8")
}

#[test]
fn scene_writes_the_same_mjcf_and_annotations_for_the_same_seed() {
    let dir = temp_dir("scene");
    let (xml_a, xml_b, json_a) = (dir.join("a.xml"), dir.join("b.xml"), dir.join("a.json"));
    let out = gta_sim(&[
        "scene",
        "--seed",
        "7",
        "--out",
        path(&xml_a),
        "--json",
        path(&json_a),
        "--check",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("ground truth") && stderr.contains(" ms"),
        "{stderr}"
    );
    assert!(
        stderr.contains("per step"),
        "--check loads and steps MuJoCo: {stderr}"
    );
    let out = gta_sim(&["scene", "--seed", "7", "--out", path(&xml_b)]);
    assert!(out.status.success());
    let (a, b) = (
        std::fs::read(&xml_a).unwrap(),
        std::fs::read(&xml_b).unwrap(),
    );
    assert_eq!(a, b, "byte-identical MJCF");
    // Without --out the MJCF goes to stdout.
    let out = gta_sim(&["scene", "--seed", "7"]);
    assert_eq!(out.stdout, a);

    let annotations: Value = serde_json::from_slice(&std::fs::read(&json_a).unwrap()).unwrap();
    let scene = &annotations["scene"];
    assert_eq!(scene["scene_id"], "gta:seed:7");
    assert!(scene["rooms"].as_array().unwrap().len() >= 5);
    let object = &scene["objects"][0];
    assert!(object["id"].as_str().unwrap().starts_with("obj:"));
    assert!(object["colour"]["name"].is_string() && object["label"].is_string());
    assert_eq!(annotations["ground_truth"][0]["vehicle"], "rover");
    assert_eq!(annotations["ground_truth"][1]["vehicle"], "drone");
    assert!(
        annotations["ground_truth"][0]["navigable_area_m2"]
            .as_f64()
            .unwrap()
            > 10.0
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Positions every `step` metres along a polyline, both ends included, as Habitat points.
fn densify(path: &[[f64; 2]], step: f64) -> Vec<[f64; 3]> {
    let mut out = vec![world_to_habitat([path[0][0], path[0][1], 0.0])];
    for w in path.windows(2) {
        let (p, q) = (w[0], w[1]);
        let n = ((q[0] - p[0]).hypot(q[1] - p[1]) / step).ceil().max(1.0) as usize;
        for k in 1..=n {
            let t = k as f64 / n as f64;
            out.push(world_to_habitat([
                p[0] + t * (q[0] - p[0]),
                p[1] + t * (q[1] - p[1]),
                0.0,
            ]));
        }
    }
    out
}

struct Fixture {
    dir: PathBuf,
    episodes: PathBuf,
    trajectories: PathBuf,
    gt: PathBuf,
}

/// Two episodes in the house of seed 12 (hallway → living room): one followed perfectly, one
/// where the agent stops at once; and one episode in a scene that is not a gta house.
fn fixture(name: &str, with_foreign: bool) -> Fixture {
    let scene = generate_house(12);
    let grid = NavGrid::new(&scene, Vehicle::Rover);
    let start = grid
        .navigable_point_in(&scene.rooms[0].interior)
        .expect("the hallway has floor");
    let living = scene
        .rooms
        .iter()
        .find(|r| r.kind == RoomKind::LivingRoom)
        .expect("every house has a living room");
    let goal = grid
        .navigable_point_in(&living.interior)
        .expect("the living room has floor");
    let path = grid
        .shortest_path(start, goal)
        .expect("the living room is reachable");
    let reference = densify(&path, 0.25);
    let start_h = world_to_habitat([start[0], start[1], 0.0]);
    let goal_h = world_to_habitat([goal[0], goal[1], 0.0]);
    let episode = |id: u64, scene_id: &str| {
        json!({
            "episode_id": id,
            "trajectory_id": id,
            "scene_id": scene_id,
            "start_position": start_h,
            "start_rotation": [0.0, 0.0, 0.0, 1.0],
            "info": {"geodesic_distance": 0.0},
            "goals": [{"position": goal_h, "radius": 3.0}],
            "reference_path": [start_h, goal_h],
            "instruction": {"instruction_text": "Walk from the hallway into the living room and stop by the sofa."}
        })
    };
    let mut episodes = vec![episode(1, "gta:seed:12"), episode(2, "gta:seed:12")];
    let mut trajectories = json!({
        "1": {"positions": reference, "stop_called": true},
        "2": {"positions": [start_h, start_h], "stop_called": true},
    });
    if with_foreign {
        episodes.push(episode(3, "mp3d/zsNo4HB9uLZ/zsNo4HB9uLZ.glb"));
        trajectories["3"] = json!({"positions": [start_h, goal_h], "stop_called": true});
    }
    let gt = json!({
        "1": {"locations": reference, "forward_steps": 10},
        "2": {"locations": reference},
        "3": {"locations": [start_h, goal_h]},
    });
    let dir = temp_dir(name);
    let write = |file: &str, value: &Value| {
        let p = dir.join(file);
        let text = serde_json::to_string_pretty(value).expect("JSON encodes");
        std::fs::write(&p, text).expect("the fixture is written");
        p
    };
    Fixture {
        episodes: write(
            "episodes.json",
            &json!({"episodes": episodes, "instruction_vocab": {}}),
        ),
        trajectories: write("trajectories.json", &trajectories),
        gt: write("val_gt.json", &gt),
        dir,
    }
}

fn report(out: &Output) -> Value {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("the report is JSON")
}

fn close(v: &Value, expected: f64) -> bool {
    v.as_f64().is_some_and(|x| (x - expected).abs() < 1e-6)
}

#[test]
fn metrics_scores_geodesic_episodes() {
    let f = fixture("geodesic", false);
    let r = report(&gta_sim(&[
        "metrics",
        "--episodes",
        path(&f.episodes),
        "--trajectories",
        path(&f.trajectories),
        "--gt",
        path(&f.gt),
    ]));
    assert_eq!(r["distance"], "geodesic");
    // No --vehicle: each episode on its own vehicle's grid (these carry no info.gta and are in
    // a one-storey house: the rover's), named per episode.
    assert_eq!(r["vehicle"], Value::Null);
    let (perfect, idle) = (&r["episodes"][0], &r["episodes"][1]);
    assert_eq!(perfect["vehicle"], "rover");
    assert_eq!(idle["vehicle"], "rover");
    assert_eq!(perfect["episode_id"], "1");
    assert!(close(&perfect["distance_to_goal"], 0.0), "{perfect}");
    assert!(
        close(&perfect["success"], 1.0) && close(&perfect["spl"], 1.0),
        "{perfect}"
    );
    assert!(close(&perfect["ndtw"], 1.0) && close(&perfect["ndtw_fastdtw"], 1.0));
    // The geodesic start distance is the path length of the followed shortest path.
    assert!(close(
        &perfect["start_distance_to_goal"],
        perfect["path_length"].as_f64().unwrap()
    ));
    let d0 = idle["start_distance_to_goal"].as_f64().unwrap();
    assert!(d0 > 3.0, "the goal is more than 3 m away: {d0}");
    assert!(close(&idle["success"], 0.0) && close(&idle["path_length"], 0.0));
    assert!(close(&idle["distance_to_goal"], d0));
    assert_eq!(idle["steps_taken"], 1);
    assert_eq!(r["mean"]["episodes"], 2);
    assert!(close(&r["mean"]["success"], 0.5));

    // Without --gt nDTW uses each episode's two-point reference_path instead.
    let r = report(&gta_sim(&[
        "metrics",
        "--episodes",
        path(&f.episodes),
        "--trajectories",
        path(&f.trajectories),
    ]));
    assert!(r["episodes"][0]["ndtw"].as_f64().unwrap() < 1.0);
    std::fs::remove_dir_all(&f.dir).unwrap();
}

#[test]
fn geodesic_metrics_refuse_foreign_scenes_and_euclidean_scores_them() {
    let f = fixture("foreign", true);
    let out = gta_sim(&[
        "metrics",
        "--episodes",
        path(&f.episodes),
        "--trajectories",
        path(&f.trajectories),
        "--distance",
        "geodesic",
    ]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("geodesic distances need a gta scene")
            && stderr.contains("--distance euclidean"),
        "{stderr}"
    );
    let r = report(&gta_sim(&[
        "metrics",
        "--episodes",
        path(&f.episodes),
        "--trajectories",
        path(&f.trajectories),
        "--distance",
        "euclidean",
    ]));
    assert_eq!(r["distance"], "euclidean");
    assert!(r.get("vehicle").is_none());
    assert_eq!(r["episodes"].as_array().unwrap().len(), 3);
    let foreign = &r["episodes"][2];
    assert_eq!(foreign["scene_id"], "mp3d/zsNo4HB9uLZ/zsNo4HB9uLZ.glb");
    assert!(close(&foreign["distance_to_goal"], 0.0) && close(&foreign["success"], 1.0));
    // Euclidean distances never exceed geodesic ones: the idle episode's d0 is the straight line.
    let idle = &r["episodes"][1];
    assert!(
        idle["start_distance_to_goal"].as_f64().unwrap()
            <= r["episodes"][0]["path_length"].as_f64().unwrap()
    );
    std::fs::remove_dir_all(&f.dir).unwrap();
}

#[test]
fn metrics_report_missing_trajectories() {
    let f = fixture("missing", false);
    std::fs::write(
        &f.trajectories,
        r#"{"1": {"positions": [[0, 0, 0]], "stop_called": false}}"#,
    )
    .unwrap();
    let out = gta_sim(&[
        "metrics",
        "--episodes",
        path(&f.episodes),
        "--trajectories",
        path(&f.trajectories),
    ]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("no trajectory for episode(s) 2"),
        "{stderr}"
    );
    std::fs::remove_dir_all(&f.dir).unwrap();
}
