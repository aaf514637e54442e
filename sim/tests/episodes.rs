//! Episode generation: instructions are true for their paths, the same seed gives the same
//! house and episodes, files round-trip through the R2R-CE layout, and the shipped benchmark set
//! is exactly what its generator gives.

#![allow(
    clippy::unwrap_used,
    reason = "test helpers: a failure there is the test failing"
)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use gta_sim::episode::benchmark::{self, Benchmark};
use gta_sim::episode::generate::{
    DRONE_HEIGHT_M, EpisodeSpec, GenerateParams, Group, MIN_GEODESIC_M, generate_episodes,
};
use gta_sim::episode::instruction::{NEAR_M, ObjectRef, PASS_M, PathGeometry, Step, Turn};
use gta_sim::episode::{self, EpisodeFile, GroundTruthFile, TrajectoryFile};
use gta_sim::eval::{self, DistanceMode};
use gta_sim::metrics::Trajectory;
use gta_sim::truth::{CELL_M, GroundTruth, NavGrid, START_COLUMN, Vehicle};
use gta_sim::world::{Scene, generate_house};

fn xy(p: [f64; 3]) -> [f64; 2] {
    [p[0], p[1]]
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// The point at arc length `s` along a polyline (clamped), by walking its segments.
fn point_at(path: &[[f64; 2]], s: f64) -> [f64; 2] {
    let mut left = s.max(0.0);
    for w in path.windows(2) {
        let d = dist(w[0], w[1]);
        if left <= d && d > 0.0 {
            let t = left / d;
            return [
                w[0][0] + (w[1][0] - w[0][0]) * t,
                w[0][1] + (w[1][1] - w[0][1]) * t,
            ];
        }
        left -= d;
    }
    *path.last().unwrap()
}

fn length(path: &[[f64; 2]]) -> f64 {
    path.windows(2).map(|w| dist(w[0], w[1])).sum()
}

/// The heading change in degrees (counter-clockwise positive) from direction `a` to `b`.
fn turn_deg(a: [f64; 2], b: [f64; 2]) -> f64 {
    let ha = a[1].atan2(a[0]);
    let hb = b[1].atan2(b[0]);
    let mut d = (hb - ha).to_degrees();
    while d > 180.0 {
        d -= 360.0;
    }
    while d < -180.0 {
        d += 360.0;
    }
    d
}

/// Checks a stated turn against a measured heading change, with a few degrees of slack for the
/// generator's sampling.
fn assert_turn(turn: Turn, deg: f64, what: &str) {
    match turn {
        Turn::Left => assert!((45.0..=150.0).contains(&deg), "{what}: left but {deg:.1}°"),
        Turn::Right => assert!(
            (-150.0..=-45.0).contains(&deg),
            "{what}: right but {deg:.1}°"
        ),
        Turn::Around => assert!(deg.abs() >= 155.0, "{what}: around but {deg:.1}°"),
        Turn::Straight => assert!(deg.abs() <= 30.0, "{what}: straight but {deg:.1}°"),
    }
}

/// The distance from an object's footprint to the nearest point of a polyline (1 cm sampling).
fn approach(scene: &Scene, object: &ObjectRef, path: &[[f64; 2]]) -> f64 {
    let o = scene.object(&object.id).expect("the object exists");
    let total = length(path);
    let n = (total / 0.01).ceil() as usize;
    (0..=n)
        .map(|k| {
            o.footprint()
                .distance_to(point_at(path, total * k as f64 / n as f64))
        })
        .fold(f64::INFINITY, f64::min)
}

fn assert_object_named_right(scene: &Scene, object: &ObjectRef) {
    let o = scene.object(&object.id).expect("the object exists");
    assert_eq!(o.label, object.label);
    assert_eq!(o.colour.name, object.colour);
    assert_eq!(o.room, object.room);
    let twins = scene
        .objects_in(&o.room)
        .filter(|x| x.id != o.id && x.label == o.label)
        .collect::<Vec<_>>();
    assert!(
        twins.iter().all(|x| x.colour.name != o.colour.name),
        "{} is ambiguous in {}",
        object.phrase(),
        o.room
    );
    assert!(
        object.with_colour || twins.is_empty(),
        "{} without its colour is ambiguous",
        object.phrase()
    );
}

/// Everything an episode's instruction and info claim, checked against the scene's geometry.
fn check_episode(scene: &Scene, truth: &GroundTruth, spec: &EpisodeSpec) {
    let gta = spec
        .gta
        .as_ref()
        .expect("generated episodes carry info.gta");
    let grid = truth.grid(gta.vehicle);
    let id = spec.episode_id.to_string();
    let path: Vec<[f64; 2]> = spec.reference_path.iter().map(|&p| xy(p)).collect();
    let what = format!("{} episode {id}: {:?}", scene.scene_id, spec.instruction);

    // The path: from the start to the goal, through navigable free space, geodesic.
    assert_eq!(spec.reference_path.first(), Some(&spec.start), "{what}");
    assert_eq!(spec.reference_path.last(), Some(&spec.goal), "{what}");
    let z = if gta.vehicle == Vehicle::Drone {
        DRONE_HEIGHT_M
    } else {
        0.0
    };
    assert!(spec.reference_path.iter().all(|p| p[2] == z), "{what}");
    for w in path.windows(2) {
        assert!(
            grid.grid().line_free(w[0], w[1]),
            "{what}: segment {w:?} is blocked"
        );
    }
    let d = spec.geodesic_distance_m.unwrap();
    assert!(d >= MIN_GEODESIC_M, "{what}: {d} m is too short");
    assert!(
        (length(&path) - d).abs() < 0.01,
        "{what}: length {} vs {d}",
        length(&path)
    );
    let measured = grid
        .geodesic_distance(xy(spec.start), xy(spec.goal))
        .unwrap();
    assert!(
        (measured - d).abs() < 0.01,
        "{what}: geodesic {measured} vs {d}"
    );

    // The rooms and the group.
    let geometry = PathGeometry::new(scene, &path).unwrap();
    let rooms: Vec<&str> = geometry.runs.iter().map(|r| r.room.as_str()).collect();
    assert_eq!(rooms, gta.rooms, "{what}");
    assert_eq!(
        scene.room_at(xy(spec.goal)).unwrap().id,
        gta.goal_room,
        "{what}"
    );
    assert_eq!(gta.rooms.last(), Some(&gta.goal_room), "{what}");
    assert!(
        gta.group.admits(rooms.len(), d),
        "{what}: not {}",
        gta.group.name()
    );

    // Each step, against the geometry.
    let text = &spec.instruction;
    let mut cursor = 0;
    let mut said = |phrase: &str| {
        let found = text[cursor..].find(phrase);
        assert!(found.is_some(), "{what}: {phrase:?} not said in order");
        cursor += found.unwrap() + phrase.len();
    };
    let mut enters = 0;
    let (mut lefts, mut rights, mut arounds) = (0, 0, 0);
    let mut count = |turn: Turn| match turn {
        Turn::Left => lefts += 1,
        Turn::Right => rights += 1,
        Turn::Around => arounds += 1,
        Turn::Straight => {}
    };
    for step in &gta.steps {
        match step {
            Step::Orient { turn } => {
                let heading = [spec.start_yaw_rad.cos(), spec.start_yaw_rad.sin()];
                let ahead = point_at(&path, 1.0);
                let deg = turn_deg(heading, [ahead[0] - path[0][0], ahead[1] - path[0][1]]);
                assert_turn(*turn, deg, &format!("{what}: at the start"));
                count(*turn);
            }
            Step::Exit { room } => {
                assert_eq!(room.id, rooms[0], "{what}");
                said(&room.name);
            }
            Step::Enter { room, turn } => {
                enters += 1;
                assert_eq!(room.id, rooms[enters], "{what}");
                said(&room.name);
                if let Some(turn) = turn {
                    // The crossing: where the path first enters the room.
                    let run = &geometry.runs[enters];
                    let s = geometry.arc_m[run.first];
                    let c = point_at(&path, s);
                    let before = point_at(&path, s - 1.5);
                    let after = point_at(&path, s + 1.5);
                    let deg = turn_deg(
                        [c[0] - before[0], c[1] - before[1]],
                        [after[0] - c[0], after[1] - c[1]],
                    );
                    assert_turn(*turn, deg, &format!("{what}: into {}", room.name));
                    count(*turn);
                }
            }
            Step::Pass { object } => {
                assert_object_named_right(scene, object);
                assert!(gta.rooms.contains(&object.room), "{what}");
                assert_ne!(Some(&object.id), gta.goal_object.as_ref(), "{what}");
                let a = approach(scene, object, &path);
                assert!(
                    a <= PASS_M + 0.02,
                    "{what}: passes {} at {a:.2} m",
                    object.phrase()
                );
                said(&object.phrase());
            }
            Step::StopNear { object } | Step::Find { object, .. } => {
                assert_object_named_right(scene, object);
                assert_eq!(Some(&object.id), gta.goal_object.as_ref(), "{what}");
                assert_eq!(object.room, gta.goal_room, "{what}");
                let o = scene.object(&object.id).unwrap();
                let near = o.footprint().distance_to(xy(spec.goal));
                assert!(
                    near < NEAR_M,
                    "{what}: the goal is {near:.2} m from the object"
                );
                if let Step::Find { room, .. } = step {
                    assert_eq!(gta.group, Group::ObjectGoal, "{what}");
                    assert_eq!(room.id, object.room, "{what}");
                    // "find the lamp in the office" or "go to the office and find the lamp".
                    assert!(text.contains(&object.phrase()), "{what}");
                    assert!(text.contains(&room.name), "{what}");
                } else {
                    said(&object.phrase());
                }
            }
            Step::Through { room } => {
                // Said right after entering it, and the path leaves it again.
                assert_eq!(room.id, rooms[enters], "{what}");
                assert!(enters + 1 < rooms.len(), "{what}: through the last room");
                said("through it");
            }
            Step::StopIn { room } => {
                assert_eq!(room.id, gta.goal_room, "{what}");
                // "… into the bathroom and stop there" names it once.
                if !text.ends_with(" there.") {
                    said(&room.name);
                }
            }
        }
    }
    // Turns are only said where the steps say them.
    let lower = text.to_lowercase();
    let words = |w: &str| lower.matches(w).count();
    assert_eq!(words("left"), lefts, "{what}");
    assert_eq!(words("right"), rights, "{what}");
    assert_eq!(words("around") + words("turn back"), arounds, "{what}");
    if gta.group != Group::ObjectGoal {
        assert_eq!(
            enters + 1,
            rooms.len(),
            "{what}: every room entered is said"
        );
    }
}

#[test]
fn instructions_are_true_for_their_paths() {
    let mut groups = BTreeMap::new();
    let mut texts = std::collections::BTreeSet::new();
    for seed in [1, 2, 3, 5, 8, 13, 21, 34] {
        let scene = generate_house(seed);
        let truth = GroundTruth::new(&scene);
        for vehicle in [Vehicle::Rover, Vehicle::Drone] {
            let params = GenerateParams {
                vehicle,
                ..GenerateParams::new(&scene, 10)
            };
            let specs = generate_episodes(&scene, &truth, &params);
            assert!(
                specs.len() >= 8,
                "seed {seed} {vehicle:?}: {} episodes",
                specs.len()
            );
            for spec in &specs {
                check_episode(&scene, &truth, spec);
                *groups.entry(spec.gta.as_ref().unwrap().group).or_insert(0) += 1;
                texts.insert(spec.instruction.clone());
            }
        }
    }
    // Every group is made, and the phrasing varies.
    assert_eq!(groups.len(), 4, "{groups:?}");
    assert!(texts.len() > 100, "{} distinct instructions", texts.len());
    let all: String = texts.into_iter().collect::<Vec<_>>().join(" ");
    for word in [
        "walk", "go", "head", "move", "exit", "leave", "past", "through", "until", "left", "right",
        "make a", "stop", "wait", "near", "next to", "find", "into",
    ] {
        assert!(all.to_lowercase().contains(word), "never says {word:?}");
    }
}

#[test]
fn same_seed_gives_the_same_house_and_episodes() {
    let episodes = |seed: u64| {
        let scene = generate_house(seed);
        let truth = GroundTruth::new(&scene);
        let specs = generate_episodes(&scene, &truth, &GenerateParams::new(&scene, 5));
        (scene, specs)
    };
    let (scene_a, a) = episodes(11);
    let (scene_b, b) = episodes(11);
    assert_eq!(scene_a, scene_b);
    assert_eq!(a, b);
    assert_eq!(a.len(), 5);
    let (_, c) = episodes(12);
    assert_ne!(a[0].instruction, c[0].instruction);
    // A different episode seed in the same house gives other episodes.
    let truth = GroundTruth::new(&scene_a);
    let other = generate_episodes(
        &scene_a,
        &truth,
        &GenerateParams {
            seed: 99,
            ..GenerateParams::new(&scene_a, 5)
        },
    );
    assert_ne!(other, a);
}

#[test]
fn generated_episodes_round_trip_through_the_r2r_ce_layout() {
    let scene = generate_house(4);
    let truth = GroundTruth::new(&scene);
    let specs = generate_episodes(&scene, &truth, &GenerateParams::new(&scene, 5));
    let file = EpisodeFile {
        episodes: specs.iter().map(EpisodeSpec::to_episode).collect(),
        extra: BTreeMap::new(),
    };
    let text = serde_json::to_string(&file).unwrap();
    let value: serde_json::Value = serde_json::from_str(&text).unwrap();
    // The R2R-CE fields, y up: the rover's positions are on the floor (y = 0).
    let e = &value["episodes"][0];
    for key in [
        "episode_id",
        "trajectory_id",
        "scene_id",
        "start_position",
        "start_rotation",
        "goals",
        "reference_path",
        "instruction",
        "info",
    ] {
        assert!(e.get(key).is_some(), "missing {key}");
    }
    assert_eq!(e["start_position"][1], 0.0);
    assert_eq!(e["goals"][0]["radius"], 3.0);
    assert!(e["info"]["geodesic_distance"].as_f64().unwrap() >= MIN_GEODESIC_M);
    let back: EpisodeFile = episode::from_json(&text, "episodes").unwrap();
    let again: Vec<EpisodeSpec> = back
        .episodes
        .iter()
        .map(|e| EpisodeSpec::from_episode(e).unwrap())
        .collect();
    assert_eq!(again, specs);
}

fn benchmark_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("benchmark")
}

#[test]
fn the_shipped_benchmark_is_what_its_generator_gives() {
    let set = Benchmark::build();
    let differ = set.differences(&benchmark_dir()).unwrap();
    assert!(
        differ.is_empty(),
        "regenerate with `cargo run -p gta-sim -- benchmark --out sim/benchmark` (and bump the \
         generator version if the change is deliberate): {differ:?}"
    );
    let houses = benchmark::SEEDS.count();
    assert!(houses >= 20);
    assert_eq!(set.episodes.len(), houses * benchmark::EPISODES_PER_HOUSE);
    let long = set.count(Group::LongHorizon);
    assert!(3 * long >= set.episodes.len(), "{long} long-horizon");
    // A stale or missing set is reported, file by file.
    let stale = std::env::temp_dir().join(format!("gta-sim-stale-{}", std::process::id()));
    set.write(&stale).unwrap();
    let gt = stale.join(format!("{}_gt.json", benchmark::NAME));
    std::fs::write(&gt, "{}\n").unwrap();
    let differ = set.differences(&stale).unwrap();
    assert_eq!(differ, vec![gt.display().to_string()]);
    std::fs::remove_dir_all(&stale).unwrap();
    let ids: std::collections::BTreeSet<String> = set
        .episodes
        .iter()
        .map(|e| e.episode_id.to_string())
        .collect();
    assert_eq!(ids.len(), set.episodes.len());
    // Some with stairs: the drone's, in the two-storey houses of the same seeds.
    assert!(
        set.stairs.len() >= 10,
        "{} stair episodes",
        set.stairs.len()
    );
    for e in &set.stairs {
        assert!(e.scene_id.ends_with(":2f"), "{}", e.scene_id);
        assert!(!ids.contains(&e.episode_id.to_string()), "{}", e.episode_id);
        let (first, last) = (e.start, e.goal);
        assert!(
            last[2] - first[2] > 2.0,
            "{}: it goes upstairs",
            e.episode_id
        );
        let id = e.episode_id.to_string().parse::<u64>().unwrap();
        let rebuilt = benchmark::episode(id).expect("found by id");
        assert_eq!(rebuilt, e.to_episode(), "{id}");
    }
}

#[test]
fn the_shipped_benchmark_loads_and_its_references_score_perfectly() {
    let dir = benchmark_dir();
    let file: EpisodeFile = episode::load(&dir.join(format!("{}.json", benchmark::NAME))).unwrap();
    let gt: GroundTruthFile =
        episode::load(&dir.join(format!("{}_gt.json", benchmark::NAME))).unwrap();
    assert_eq!(file.episodes.len(), gt.len());
    let mut scenes: BTreeMap<String, (Scene, GroundTruth)> = BTreeMap::new();
    let mut trajectories = TrajectoryFile::new();
    for e in &file.episodes {
        let spec = EpisodeSpec::from_episode(e).unwrap();
        let (scene, truth) = scenes.entry(e.scene_id.clone()).or_insert_with(|| {
            let seed = Scene::parse_seed_scene_id(&e.scene_id).unwrap();
            let scene = generate_house(seed);
            let truth = GroundTruth::new(&scene);
            (scene, truth)
        });
        check_episode(scene, truth, &spec);
        // Nothing over or beside the start the drone could not take off through.
        let column = NavGrid::with_profile(scene, START_COLUMN, CELL_M);
        assert!(
            column.is_navigable([spec.start[0], spec.start[1]]),
            "{}: the start's column is not free",
            e.episode_id
        );
        let id = e.episode_id.to_string();
        let dense = &gt[&id].locations;
        assert_eq!(dense.first(), Some(&e.start_position));
        assert_eq!(dense.last(), Some(&e.goals[0].position));
        trajectories.insert(
            id,
            Trajectory {
                positions: dense.clone(),
                stop_called: true,
            },
        );
    }
    // An agent that follows the dense reference and stops scores success 1, SPL ≈ 1, nDTW 1.
    let report = eval::evaluate(
        &file,
        Some(&gt),
        &trajectories,
        DistanceMode::Geodesic,
        None,
    )
    .unwrap();
    // No vehicle chosen: each episode is scored on the grid of the vehicle it was made for.
    assert!(
        report
            .episodes
            .iter()
            .all(|e| e.vehicle == Some(benchmark::VEHICLE))
    );
    assert_eq!(report.vehicle, None);
    let mean = report.mean.unwrap();
    assert_eq!(mean.success, 1.0);
    assert!(mean.spl > 0.99, "SPL {}", mean.spl);
    assert!(mean.ndtw > 0.999, "nDTW {}", mean.ndtw);
    assert!(mean.distance_to_goal < 0.01);
}

#[test]
fn the_cli_writes_episodes_and_checks_the_benchmark() {
    let exe = env!("CARGO_BIN_EXE_gta-sim");
    let dir = std::env::temp_dir().join(format!("gta-sim-episodes-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("episodes.json");
    let gt = dir.join("episodes_gt.json");
    let status = std::process::Command::new(exe)
        .args([
            "episodes",
            "--seed",
            "6",
            "--count",
            "4",
            "--vehicle",
            "drone",
            "--out",
        ])
        .arg(&out)
        .arg("--gt")
        .arg(&gt)
        .status()
        .unwrap();
    assert!(status.success());
    let file: EpisodeFile = episode::load(&out).unwrap();
    assert_eq!(file.episodes.len(), 4);
    assert!(
        file.episodes
            .iter()
            .all(|e| e.start_position[1] == DRONE_HEIGHT_M)
    );
    let gt: GroundTruthFile = episode::load(&gt).unwrap();
    assert_eq!(gt.len(), 4);
    let check = std::process::Command::new(exe)
        .args(["benchmark", "--check", "--out"])
        .arg(benchmark_dir())
        .output()
        .unwrap();
    assert!(
        check.status.success(),
        "{}",
        String::from_utf8_lossy(&check.stderr)
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn the_shipped_stair_episodes_are_scored_on_the_drones_grid_without_a_vehicle_given() {
    let dir = benchmark_dir();
    let stairs = format!("{}_stairs", benchmark::NAME);
    let file: EpisodeFile = episode::load(&dir.join(format!("{stairs}.json"))).unwrap();
    let gt: GroundTruthFile = episode::load(&dir.join(format!("{stairs}_gt.json"))).unwrap();
    // They carry no `info.gta`; a two-storey house's episode is the drone's.
    assert!(
        file.episodes
            .iter()
            .all(|e| e.extra.get("info").and_then(|i| i.get("gta")).is_none())
    );
    let followed: TrajectoryFile = file
        .episodes
        .iter()
        .take(3)
        .map(|e| {
            let id = e.episode_id.to_string();
            let positions = gt[&id].locations.clone();
            (
                id,
                Trajectory {
                    positions,
                    stop_called: true,
                },
            )
        })
        .collect();
    let three = EpisodeFile {
        episodes: file.episodes[..3].to_vec(),
        extra: BTreeMap::new(),
    };
    let report =
        eval::evaluate(&three, Some(&gt), &followed, DistanceMode::Geodesic, None).unwrap();
    for e in &report.episodes {
        assert_eq!(e.vehicle, Some(Vehicle::Drone), "{}", e.episode_id);
        assert_eq!(e.metrics.success, 1.0, "{e:?}");
    }
    // Chosen for all, the rover cannot score them: it has no way up.
    assert!(
        eval::evaluate(
            &three,
            Some(&gt),
            &followed,
            DistanceMode::Geodesic,
            Some(Vehicle::Rover)
        )
        .is_err()
    );
}
