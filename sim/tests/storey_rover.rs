//! The rover in a two-storey house (`gta:seed:N:2f`, issue 3): it cannot climb stairs, so
//! - the grid its Nav2 plans on (the ground floor's) has every cell of the stair blocked;
//! - its episodes stay on the ground floor (`gta-sim episodes --stairs --vehicle rover`), with
//!   geodesic references that score SR 1 and never touch the stair;
//! - `gta-sim serve --vehicle rover` in the house runs it on the ground floor (also at one of
//!   those episodes' start), and refuses a start on the upper floor or on the steps.
//!
//! Test-private DDS domain: 229.

#![allow(
    clippy::unwrap_used,
    reason = "test helpers: a failure there is the test failing"
)]

use std::io::{BufRead as _, BufReader, Write as _};
use std::net::{SocketAddr, TcpStream};
use std::process::{Command, Stdio};
use std::time::Duration;

use gta_sim::episode::generate::{from_file, to_file};
use gta_sim::episode::stairs::one_storey_episodes;
use gta_sim::eval::{self, DistanceMode};
use gta_sim::serve::SceneSpec;
use gta_sim::truth::Vehicle;
use gta_sim::world::storey::{StoreyTruth, generate_two_storey_house};

/// The first seed with a two-storey house.
fn first_seed() -> u64 {
    (1..=20)
        .find(|&s| generate_two_storey_house(s).is_some())
        .unwrap()
}

#[test]
fn the_rovers_grid_blocks_the_whole_stair() {
    let seed = first_seed();
    let house = generate_two_storey_house(seed).unwrap();
    let world = SceneSpec::TwoStorey(seed).world(Vehicle::Rover).unwrap();
    let grid = world.grid.unwrap();
    let f = house.stair.footprint;
    let mut cells = 0;
    let mut x = f.min[0];
    while x <= f.max[0] {
        let mut y = f.min[1];
        while y <= f.max[1] {
            assert!(
                !grid.is_navigable([x, y]),
                "the rover on the stair at {x}, {y}"
            );
            cells += 1;
            y += 0.05;
        }
        x += 0.05;
    }
    assert!(cells > 100, "{cells}");
    assert!(grid.is_navigable(house.stair.entry));
    assert!(grid.is_navigable(world.start));
    // The ground floor's rooms, not the upper ones (same rectangles one storey up).
    let start_room = house
        .scene
        .rooms
        .iter()
        .find(|r| r.interior.contains(world.start))
        .unwrap();
    assert_eq!(start_room.level, 0);
}

#[test]
fn the_rovers_episodes_stay_on_the_ground_floor_and_score() {
    let seed = first_seed();
    let house = generate_two_storey_house(seed).unwrap();
    let specs = one_storey_episodes(&house, Vehicle::Rover, 5, seed * 100);
    assert_eq!(specs.len(), 5, "{specs:?}");
    assert_eq!(
        specs,
        one_storey_episodes(&house, Vehicle::Rover, 5, seed * 100)
    );
    let truth = StoreyTruth::new(&house);
    let grid = truth.grid(Vehicle::Rover, 0);
    let stair = house.stair.footprint.expanded(0.1);
    for e in &specs {
        assert_eq!(e.scene_id, format!("gta:seed:{seed}:2f"));
        let gta = e.gta.as_ref().unwrap();
        assert_eq!(gta.vehicle, Vehicle::Rover);
        for room in &gta.rooms {
            assert_eq!(house.scene.room(room).unwrap().level, 0, "{room}");
        }
        for p in &e.reference_path {
            assert!(p[2] == 0.0, "{e:?}");
            assert!(grid.is_navigable([p[0], p[1]]), "{p:?} of {}", e.episode_id);
            assert!(!stair.contains([p[0], p[1]]), "{p:?} on the stair");
        }
        assert!(!e.instruction.contains("upstairs"), "{}", e.instruction);
    }
    // Following each reference and stopping at its end is a success, scored on the rover's
    // ground-floor geodesic of the two-storey house.
    let file = to_file(&specs);
    let trajectories = file
        .episodes
        .iter()
        .map(|e| {
            (
                e.episode_id.to_string(),
                gta_sim::metrics::Trajectory {
                    positions: e.reference_path.clone(),
                    stop_called: true,
                },
            )
        })
        .collect();
    let report = eval::evaluate(
        &file,
        None,
        &trajectories,
        DistanceMode::Geodesic,
        Some(Vehicle::Rover),
    )
    .unwrap();
    for e in &report.episodes {
        assert_eq!(e.metrics.success, 1.0, "{e:?}");
        assert!((e.metrics.spl - 1.0).abs() < 0.02, "{e:?}");
    }
}

fn ask(writer: &mut TcpStream, reader: &mut BufReader<TcpStream>, req: &str) -> serde_json::Value {
    writer.write_all(format!("{req}\n").as_bytes()).unwrap();
    let mut line = String::new();
    reader.read_line(&mut line).unwrap();
    let v: serde_json::Value = serde_json::from_str(&line).unwrap();
    assert_eq!(v["ok"], true, "{req}: {v}");
    v
}

#[test]
fn the_rover_is_served_on_the_ground_floor_of_a_two_storey_house() {
    let seed = first_seed();
    let dir = std::env::temp_dir().join(format!("gta-storey-rover-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let episodes = dir.join("rover_2f.json");
    let out = Command::new(env!("CARGO_BIN_EXE_gta-sim"))
        .args(["episodes", "--seed", &seed.to_string(), "--stairs"])
        .args(["--vehicle", "rover", "--count", "3"])
        .args(["--out", episodes.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let specs = from_file(&gta_sim::episode::load(&episodes).unwrap()).unwrap();
    assert_eq!(specs.len(), 3);
    let first = &specs[0];
    let mut child = Command::new(env!("CARGO_BIN_EXE_gta-sim"))
        .args(["serve", "--vehicle", "rover", "--episode"])
        .arg(first.episode_id.to_string())
        .args(["--episodes", episodes.to_str().unwrap()])
        .args(["--ros-domain", "229", "--camera", "off", "--speed", "0"])
        .args(["--control", "tcp:127.0.0.1:0", "--duration-s", "600"])
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stdout = BufReader::new(child.stdout.take().unwrap());
    let mut printed = String::new();
    let addr: SocketAddr = loop {
        let mut line = String::new();
        if stdout.read_line(&mut line).unwrap() == 0 {
            let _ = child.kill();
            panic!("serve ended before its control port:\n{printed}");
        }
        printed.push_str(&line);
        if let Some(rest) = line.strip_prefix("control listening tcp:") {
            break rest.split_whitespace().next().unwrap().parse().unwrap();
        }
    };
    let stream = TcpStream::connect(addr).unwrap();
    stream
        .set_read_timeout(Some(Duration::from_mins(1)))
        .unwrap();
    let mut writer = stream.try_clone().unwrap();
    let mut reader = BufReader::new(stream);
    let s = ask(&mut writer, &mut reader, "step 300");
    let _ = child.kill();
    let _ = child.wait();
    let _ = std::fs::remove_dir_all(&dir);
    assert!(
        printed.contains(&format!("gta:seed:{seed}:2f")),
        "{printed}"
    );
    let p = &s["position"];
    let (x, y, z) = (
        p[0].as_f64().unwrap(),
        p[1].as_f64().unwrap(),
        p[2].as_f64().unwrap(),
    );
    assert!(
        (x - first.start[0]).abs() < 0.02 && (y - first.start[1]).abs() < 0.02,
        "{s} vs {:?}",
        first.start
    );
    assert!(z.abs() < 0.2, "on the ground floor: {s}");

    // Upstairs and on the steps: refused, saying why.
    let house = generate_two_storey_house(seed).unwrap();
    let on_steps = house.stair.footprint.centre();
    for (start, z, why) in [
        (house.stair.exit, "2.6", "cannot climb"),
        (on_steps, "0", "not navigable"),
    ] {
        let out = Command::new(env!("CARGO_BIN_EXE_gta-sim"))
            .args([
                "serve",
                "--scene",
                &format!("{seed}:2f"),
                "--vehicle",
                "rover",
            ])
            .arg("--start")
            .arg(format!("{},{},0", start[0], start[1]))
            .args(["--start-z", z, "--ros-domain", "229", "--camera", "off"])
            .output()
            .unwrap();
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(why), "{err}");
    }
}
