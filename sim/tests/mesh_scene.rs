//! Mesh (OBJ) scenes: the shipped two-room scan (`tests/data/two_rooms.obj`, Y up, two 4 m × 4 m
//! rooms side by side, a 1 m doorway at y 1.5–2.5 in the middle wall at x = 4, a red box in the
//! east room) loads into `MuJoCo`, its walls stop a body thrown at them while the doorway lets
//! one through, and its ground truth has the doorway's geodesic distances.

#![allow(
    clippy::unwrap_used,
    reason = "test helpers: a failure there is the test failing"
)]

use std::path::Path;

use gta_sim::physics::Physics;
use gta_sim::truth::Vehicle;
use gta_sim::world::mesh_scene::{self, MeshTruth, UpAxis};

fn scene() -> mesh_scene::MeshScene {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/two_rooms.obj");
    mesh_scene::load(&path).unwrap()
}

#[test]
fn the_scan_loads_with_its_pieces_colours_and_annotations() {
    let s = scene();
    assert_eq!(s.sidecar.up, UpAxis::Y);
    // Nine boxes, each a connected piece.
    assert_eq!(s.pieces.len(), 9);
    let red = s.pieces.iter().find(|p| p.name == "mesh:box:0").unwrap();
    assert_eq!(red.rgb, [0.8, 0.1, 0.1]);
    // Y up became Z up: the box stands 0.8 m tall on the floor, at y 0.5–1.5.
    let z = red
        .vertices
        .iter()
        .map(|v| v[2])
        .fold(f64::NEG_INFINITY, f64::max);
    let y = red
        .vertices
        .iter()
        .map(|v| v[1])
        .fold(f64::INFINITY, f64::min);
    assert!((z - 0.8).abs() < 1e-9 && (y - 0.5).abs() < 1e-9, "{z} {y}");
    assert_eq!(s.sidecar.rooms.len(), 2);
    assert_eq!(s.sidecar.objects[0].label, "box");
    assert!((s.bounds.max[0] - 8.1).abs() < 1e-9);
}

#[test]
fn in_mujoco_the_walls_stop_a_ball_and_the_doorway_lets_one_through() {
    let s = scene();
    let balls = concat!(
        "    <body name=\"wall_ball\" pos=\"2 0.8 0.2\"><freejoint/>",
        "<geom type=\"sphere\" size=\"0.17\" mass=\"1\"/></body>\n",
        "    <body name=\"door_ball\" pos=\"2 2 0.2\"><freejoint/>",
        "<geom type=\"sphere\" size=\"0.17\" mass=\"1\"/></body>\n",
    );
    // Gravity tilted towards +x pushes both balls east at 3 m/s².
    let mjcf =
        mesh_scene::write_mjcf(&s, balls).replace("gravity=\"0 0 -9.81\"", "gravity=\"3 0 -9.81\"");
    let mut physics = Physics::from_mjcf(&mjcf).unwrap();
    assert_eq!(physics.geom_count(), 11);
    while physics.time_s() < 3.0 {
        physics.step();
    }
    let wall = physics.body_position("wall_ball").unwrap();
    let door = physics.body_position("door_ball").unwrap();
    println!("after 3 s: wall ball at {wall:?}, door ball at {door:?}");
    assert!(wall[0] < 3.95 - 0.15, "through the wall: {wall:?}");
    assert!(wall[2] > 0.1 && door[2] > 0.1, "through the floor");
    assert!(door[0] > 4.5, "the doorway is closed: {door:?}");
    assert!(door[0] < 8.0 - 0.15, "through the east wall: {door:?}");
}

#[test]
fn ground_truth_goes_through_the_doorway() {
    let s = scene();
    let truth = MeshTruth::new(&s);
    for vehicle in Vehicle::ALL {
        let grid = truth.grid(vehicle);
        let r = grid.profile().inflation_m();
        assert!(grid.is_navigable([2.0, 2.0]) && grid.is_navigable([6.0, 2.0]));
        assert!(!grid.is_navigable([4.0, 0.8]), "{vehicle:?}: in the wall");
        assert!(
            !grid.is_navigable([2.0, 0.1]),
            "{vehicle:?}: at the south wall"
        );
        assert!(!grid.is_navigable([9.0, 2.0]), "{vehicle:?}: outside");
        // The rover goes round the box, the drone flies over it.
        assert_eq!(grid.is_navigable([7.0, 1.0]), vehicle == Vehicle::Drone);
        let straight = grid.geodesic_distance([2.0, 2.0], [6.0, 2.0]).unwrap();
        assert!((straight - 4.0).abs() < 0.02, "{vehicle:?}: {straight}");
        // From the north of one room to the north of the other: round the doorway's corners.
        let (x0, x1, y) = (3.95 - r, 4.05 + r, 2.5 - r);
        let expected = 2.0 * (x0 - 2.0).hypot(3.5 - y) + (x1 - x0);
        let d = grid.geodesic_distance([2.0, 3.5], [6.0, 3.5]).unwrap();
        println!("{vehicle:?}: geodesic {d:.3} m, expected {expected:.3} m");
        assert!((d - expected).abs() < 0.1, "{vehicle:?}: {d} vs {expected}");
    }
}

/// The shipped scan written again into `dir` with everything `lift` metres higher (the file's
/// Y, the sidecar's object too), and `floor_z` in its sidecar when given.
fn lifted_scan(dir: &Path, lift: f64, floor_z: Option<f64>) -> std::path::PathBuf {
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data");
    let obj: String = std::fs::read_to_string(data.join("two_rooms.obj"))
        .unwrap()
        .lines()
        .map(|l| match l.strip_prefix("v ") {
            Some(v) => {
                let c: Vec<f64> = v.split_whitespace().map(|x| x.parse().unwrap()).collect();
                format!("v {} {} {}\n", c[0], c[1] + lift, c[2])
            }
            None => format!("{l}\n"),
        })
        .collect();
    std::fs::create_dir_all(dir).unwrap();
    std::fs::copy(data.join("two_rooms.mtl"), dir.join("two_rooms.mtl")).unwrap();
    let path = dir.join("two_rooms.obj");
    std::fs::write(&path, obj).unwrap();
    let mut side: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data.join("two_rooms.gta.json")).unwrap())
            .unwrap();
    let z = side["objects"][0]["position"][2].as_f64().unwrap();
    side["objects"][0]["position"][2] = (z + lift).into();
    if let Some(f) = floor_z {
        side["floor_z"] = f.into();
    }
    std::fs::write(dir.join("two_rooms.gta.json"), side.to_string()).unwrap();
    path
}

#[test]
fn a_scan_whose_floor_is_not_at_zero_is_moved_down_onto_it() {
    let base = std::env::temp_dir().join(format!("gta-sim-lifted-{}", std::process::id()));
    let flat = scene();
    assert!(flat.floor_offset_m.abs() < 1e-9, "{}", flat.floor_offset_m);
    let truth = MeshTruth::new(&flat);
    // Found from the geometry, and given in the sidecar (a wrong guess there is obeyed).
    for (name, floor_z, expected) in [
        ("found", None, 1.3),
        ("given", Some(1.3), 1.3),
        ("given wrong", Some(0.0), 0.0),
    ] {
        let path = lifted_scan(&base.join(name.replace(' ', "_")), 1.3, floor_z);
        let lifted = mesh_scene::load(&path).unwrap();
        assert!(
            (lifted.floor_offset_m - expected).abs() < 1e-9,
            "{name}: {}",
            lifted.floor_offset_m
        );
        if expected == 0.0 {
            // Left 1.3 m up, the floor is not where the vehicles stand: nothing is navigable.
            assert!(
                !MeshTruth::new(&lifted)
                    .grid(Vehicle::Rover)
                    .is_navigable([2.0, 2.0])
            );
            continue;
        }
        let (o, f) = (&lifted.sidecar.objects[0], &flat.sidecar.objects[0]);
        assert_eq!(o.label, f.label);
        assert!(
            o.position
                .iter()
                .zip(f.position)
                .all(|(a, b)| (a - b).abs() < 1e-9),
            "{name}: the box at {:?}",
            o.position
        );
        let low = lifted
            .pieces
            .iter()
            .flat_map(|p| &p.vertices)
            .map(|v| v[2])
            .fold(f64::INFINITY, f64::min);
        assert!(
            (low + 0.1).abs() < 1e-9,
            "{name}: the floor slab's bottom at {low}"
        );
        let moved = MeshTruth::new(&lifted);
        for vehicle in Vehicle::ALL {
            for p in [[2.0, 2.0], [6.0, 2.0], [4.0, 0.8], [7.0, 1.0], [2.0, 0.1]] {
                assert_eq!(
                    moved.grid(vehicle).is_navigable(p),
                    truth.grid(vehicle).is_navigable(p),
                    "{name} {vehicle:?} {p:?}"
                );
            }
            let d = |t: &MeshTruth| {
                t.grid(vehicle)
                    .geodesic_distance([2.0, 3.5], [6.0, 3.5])
                    .unwrap()
            };
            assert!((d(&moved) - d(&truth)).abs() < 1e-9, "{name} {vehicle:?}");
        }
    }
    std::fs::remove_dir_all(&base).unwrap();
}

#[test]
fn metrics_score_geodesically_on_a_mesh_scene() {
    use gta_sim::episode::{EpisodeFile, TrajectoryFile, world_to_habitat};
    use gta_sim::eval::{self, DistanceMode};
    use gta_sim::metrics::Trajectory;

    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/two_rooms.obj");
    let (start, goal) = (
        world_to_habitat([2.0, 3.5, 0.0]),
        world_to_habitat([6.0, 3.5, 0.0]),
    );
    let json = serde_json::json!({"episodes": [{
        "episode_id": 1,
        "scene_id": path.display().to_string(),
        "start_position": start,
        "start_rotation": [0.0, 0.0, 0.0, 1.0],
        "goals": [{"position": goal, "radius": 3.0}],
        "reference_path": [start, goal],
        "instruction": {"instruction_text": "go through the doorway"},
    }]});
    let file: EpisodeFile = serde_json::from_value(json).unwrap();
    // Stopping at the start: 4 m straight, but the geodesic goes round the doorway (≈ 4.75 m).
    let trajectories: TrajectoryFile = [(
        "1".to_owned(),
        Trajectory {
            positions: vec![start],
            stop_called: true,
        },
    )]
    .into();
    let geodesic = eval::evaluate(
        &file,
        None,
        &trajectories,
        DistanceMode::Geodesic,
        Some(Vehicle::Rover),
    )
    .unwrap();
    let ne = geodesic.episodes[0].metrics.distance_to_goal;
    assert!((ne - 4.77).abs() < 0.1, "NE {ne}");
    let straight = eval::evaluate(
        &file,
        None,
        &trajectories,
        DistanceMode::Euclidean,
        Some(Vehicle::Rover),
    )
    .unwrap();
    assert!((straight.episodes[0].metrics.distance_to_goal - 4.0).abs() < 1e-9);
}

#[test]
fn the_camera_sees_the_mesh_wall_at_its_distance() {
    use gta_sim::camera::{CameraConfig, Intrinsics, RgbdCamera, world_from_optical};
    use nalgebra::{Isometry3, Translation3, UnitQuaternion};

    let s = scene();
    let mut physics = Physics::from_mjcf(&mesh_scene::write_mjcf(&s, "")).unwrap();
    physics.data_mut().forward();
    let config = CameraConfig {
        intrinsics: Intrinsics::d435_at(320, 240),
        ..CameraConfig::default()
    };
    let mut cam = RgbdCamera::new(physics.model(), config).unwrap();
    // In the west room at (2, 0.75, 1.2), looking +x at the middle wall's face (x = 3.95).
    let pose = world_from_optical(&Isometry3::from_parts(
        Translation3::new(2.0, 0.75, 1.2),
        UnitQuaternion::identity(),
    ));
    let frame = cam.render(&mut physics, &pose, 0).unwrap();
    let depth = frame.depth_at(160, 120);
    let rgb = frame.rgb_at(160, 120);
    println!("centre pixel: depth {depth} m, colour {rgb:?}");
    assert!((f64::from(depth) - 1.95).abs() < 0.02, "depth {depth}");
    // The middle wall is blue.
    assert!(rgb[2] > rgb[0] + 40 && rgb[2] > rgb[1] + 30, "{rgb:?}");
}

#[test]
fn the_cli_writes_a_mesh_scenes_mjcf() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/two_rooms.obj");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_gta-sim"))
        .args(["scene", "--check", "--mesh"])
        .arg(&path)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(
        stderr.contains("9 pieces") && stderr.contains("MuJoCo loaded 9 geoms"),
        "{stderr}"
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("name=\"mesh:box:0\""));
    let bad = std::process::Command::new(env!("CARGO_BIN_EXE_gta-sim"))
        .args(["scene", "--mesh", "no/such.obj"])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("no/such.obj"));
}
