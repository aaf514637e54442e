//! The optional second storey: same seed → same two-storey house; `MuJoCo` loads it; the stair's
//! steps stop the rover and the drone reaches the upper floor through the stairwell, by the
//! ground truth; the rest of the seed's single-storey house is kept.

#![allow(
    clippy::unwrap_used,
    reason = "test helpers: a failure there is the test failing"
)]

use gta_sim::physics::Physics;
use gta_sim::truth::Vehicle;
use gta_sim::world::storey::{StoreyTruth, generate_two_storey_house, parse_scene_id};
use gta_sim::world::{generate_house, mjcf};

#[test]
fn most_seeds_get_a_stair_and_the_same_seed_the_same_house() {
    let built: Vec<u64> = (1..=20)
        .filter(|&s| generate_two_storey_house(s).is_some())
        .collect();
    println!("two-storey houses for seeds {built:?}");
    assert!(
        built.len() >= 12,
        "only seeds {built:?} have room for a stair"
    );
    let seed = built[0];
    let a = generate_two_storey_house(seed).unwrap();
    assert_eq!(Some(&a), generate_two_storey_house(seed).as_ref());
    assert_eq!(
        mjcf::write_mjcf(&a.scene),
        mjcf::write_mjcf(&a.scene.clone())
    );
    assert_eq!(parse_scene_id(&a.scene.scene_id), Some(seed));
    // The single-storey house of the seed is what it was: the upper floor only adds.
    let ground = generate_house(seed);
    assert_eq!(a.scene.rooms[..ground.rooms.len()], ground.rooms[..]);
    assert_eq!(a.scene.walls[..ground.walls.len()], ground.walls[..]);
    // Furniture where the stair goes is left out; the rest stays.
    let kept = a.scene.objects.len() - 2;
    assert!(
        kept + 3 >= ground.objects.len(),
        "{kept} of {}",
        ground.objects.len()
    );
    assert!(
        a.scene.objects[..kept]
            .iter()
            .all(|o| ground.objects.contains(o))
    );
    assert_eq!(a.scene.rooms.len(), 2 * ground.rooms.len());
    assert!(
        a.scene
            .rooms
            .iter()
            .skip(ground.rooms.len())
            .all(|r| r.level == 1)
    );
}

#[test]
fn the_rover_stays_downstairs_and_the_drone_flies_up_the_stairwell() {
    let seed = (1..=20)
        .find(|&s| generate_two_storey_house(s).is_some())
        .unwrap();
    let house = generate_two_storey_house(seed).unwrap();
    let xml = mjcf::write_mjcf(&house.scene);
    let physics = Physics::from_mjcf(&xml).unwrap();
    assert!(xml.contains("name=\"obj:stairs:0:step_11\""));
    assert!(physics.geom_count() > mjcf::geom_count(&generate_house(seed)));

    let truth = StoreyTruth::new(&house);
    let stair = truth.stair();
    let h = stair.storey_height_m;
    assert!((stair.rise_m * stair.steps as f64 - h).abs() < 1e-9);
    let mid = stair.footprint.centre();
    for v in Vehicle::ALL {
        // The steps are an obstacle on the ground floor, the opening a hole upstairs.
        assert!(!truth.is_navigable(v, [mid[0], mid[1], 0.0]), "{v:?}");
        assert!(!truth.is_navigable(v, [mid[0], mid[1], h]), "{v:?}");
        assert!(
            truth.is_navigable(v, [stair.entry[0], stair.entry[1], 0.0]),
            "{v:?}"
        );
        assert!(
            truth.is_navigable(v, [stair.exit[0], stair.exit[1], h]),
            "{v:?}"
        );
    }
    // Every upper room: the drone gets there from the ground floor, the rover does not.
    let start = truth
        .grid(Vehicle::Drone, 0)
        .navigable_point_in(&house.scene.rooms[1].interior)
        .unwrap();
    let start = [start[0], start[1], 0.0];
    for room in house.scene.rooms.iter().filter(|r| r.level == 1) {
        let goal = truth
            .grid(Vehicle::Drone, 1)
            .navigable_point_in(&room.interior)
            .unwrap();
        let goal = [goal[0], goal[1], h];
        let d = truth
            .geodesic_distance(Vehicle::Drone, start, goal)
            .unwrap_or_else(|| panic!("drone cannot reach {}", room.id));
        let straight = ((goal[0] - start[0]).hypot(goal[1] - start[1])).hypot(h);
        assert!(
            d >= straight - 1e-9 && d >= stair.climb_m(),
            "{d} {straight}"
        );
        assert_eq!(
            truth.geodesic_distance(Vehicle::Drone, goal, start),
            Some(d)
        );
        assert_eq!(truth.geodesic_distance(Vehicle::Rover, start, goal), None);
    }
    // Same floor: the floor's own geodesic.
    let upstairs = [stair.exit[0], stair.exit[1], h];
    assert_eq!(
        truth.geodesic_distance(Vehicle::Rover, upstairs, upstairs),
        Some(0.0)
    );
}

/// The first seed with a two-storey house.
fn first_seed() -> u64 {
    (1..=20)
        .find(|&s| generate_two_storey_house(s).is_some())
        .unwrap()
}

#[test]
fn in_mujoco_the_drone_flies_up_the_stairwell_and_lands_upstairs() {
    use gta_sim::serve::{DroneSim, SceneSpec};
    use gta_sim::vehicle::drone::{STANDING_HEIGHT_M, StartPose};
    use gta_sim::vehicle::fc::{Autopilot, Mode, Setpoint};

    let seed = first_seed();
    let house = generate_two_storey_house(seed).unwrap();
    let stair = house.stair.clone();
    let h = stair.storey_height_m;
    let yaw = stair.direction[1].atan2(stair.direction[0]);
    let mut sim = DroneSim::with_start(
        &SceneSpec::TwoStorey(seed),
        Autopilot::ArduPilot,
        Some(StartPose::on_ground(
            stair.entry[0],
            stair.entry[1],
            0.0,
            yaw,
        )),
    )
    .unwrap();
    let run = |sim: &mut DroneSim, seconds: f64, target: Option<[f64; 3]>| {
        for _ in 0..(seconds / 0.002).round() as u64 {
            if let Some(p) = target {
                let (fc, s) = sim.fc_and_state();
                fc.position_target(
                    Setpoint {
                        position: p.map(Some),
                        yaw_rad: Some(yaw),
                        ..Setpoint::default()
                    },
                    &s,
                );
            }
            sim.step();
        }
    };
    run(&mut sim, 1.0, None);
    let (fc, s) = sim.fc_and_state();
    fc.set_mode(Mode::Guided, &s).unwrap();
    fc.arm().unwrap();
    fc.takeoff(Some(1.2), &s).unwrap();
    run(&mut sim, 5.0, None);
    // Up the diagonal over the steps, in 40 waypoints, to 1.2 m over the upper floor.
    for k in 1..=40 {
        let f = f64::from(k) / 40.0;
        let p = [
            stair.entry[0] + f * (stair.exit[0] - stair.entry[0]),
            stair.entry[1] + f * (stair.exit[1] - stair.entry[1]),
            1.2 + f * h,
        ];
        run(&mut sim, 0.4, Some(p));
    }
    run(&mut sim, 4.0, Some([stair.exit[0], stair.exit[1], h + 1.2]));
    let s = sim.state();
    assert!(
        (s.position.x - stair.exit[0]).hypot(s.position.y - stair.exit[1]) < 0.2
            && (s.position.z - h - 1.2).abs() < 0.15,
        "{s:?} vs {stair:?}"
    );
    let (fc, s) = sim.fc_and_state();
    fc.land(&s).unwrap();
    run(&mut sim, 10.0, None);
    let s = sim.state();
    assert!(!sim.fc().armed(), "still armed at {s:?}");
    assert!(
        (s.position.z - h - STANDING_HEIGHT_M).abs() < 0.05,
        "standing upstairs: {s:?}"
    );
    assert_eq!(sim.fc().collisions(), 0);
}

#[test]
fn in_mujoco_the_rover_cannot_climb_the_first_step() {
    use gta_sim::vehicle::rover::{RoverSim, Twist, start_on_ground};

    let house = generate_two_storey_house(first_seed()).unwrap();
    let stair = house.stair.clone();
    let yaw = stair.direction[1].atan2(stair.direction[0]);
    let mut sim = RoverSim::from_mjcf(
        &mjcf::write_mjcf(&house.scene),
        start_on_ground(stair.entry[0], stair.entry[1], 0.0, yaw),
    )
    .unwrap();
    sim.command(Twist {
        linear_mps: 0.3,
        angular_radps: 0.0,
    });
    // 8 s at 0.3 m/s would carry it 2.4 m, most of the way up.
    for _ in 0..4000 {
        sim.step();
    }
    let s = sim.state();
    let [dx, dy] = stair.direction;
    let along = |p: [f64; 2]| p[0] * dx + p[1] * dy;
    let first_step = along(stair.entry) + 0.3;
    assert!(
        along([s.position.x, s.position.y]) < first_step + 0.05,
        "the rover got onto the stair: {s:?}"
    );
    assert!(s.position.z < 0.2, "{s:?}");
    assert!(sim.collisions() > 0);
}

#[test]
fn stair_episodes_send_the_drone_upstairs_along_its_geodesic() {
    use gta_sim::episode::generate::{DRONE_HEIGHT_M, to_file};
    use gta_sim::episode::stairs::stair_episodes;

    let house = generate_two_storey_house(first_seed()).unwrap();
    let episodes = stair_episodes(&house, 3, 500);
    assert!(!episodes.is_empty());
    assert_eq!(episodes, stair_episodes(&house, 3, 500));
    let truth = StoreyTruth::new(&house);
    let h = house.stair.storey_height_m;
    for e in &episodes {
        println!("{}: {}", e.episode_id, e.instruction);
        assert!(e.instruction.contains("stairs") && e.instruction.contains("up"));
        assert!((e.start[2] - DRONE_HEIGHT_M).abs() < 1e-9);
        assert!((e.goal[2] - h - DRONE_HEIGHT_M).abs() < 1e-3);
        assert_eq!(e.reference_path.first(), Some(&e.start));
        assert_eq!(e.reference_path.last(), Some(&e.goal));
        let d = truth
            .geodesic_distance(Vehicle::Drone, e.start, e.goal)
            .unwrap();
        let g = e.geodesic_distance_m.unwrap();
        assert!((g - d).abs() < 0.05 * d, "path {g} vs geodesic {d}");
        let room = house
            .scene
            .rooms
            .iter()
            .find(|r| r.level == 1 && r.interior.contains([e.goal[0], e.goal[1]]))
            .unwrap();
        assert!(e.instruction.contains(&room.name), "{}", e.instruction);
    }
    // The R2R-CE layout keeps the floors apart (Habitat y up).
    let file = to_file(&episodes);
    let (p, _) = file.episodes[0].start_world();
    assert!((p[2] - DRONE_HEIGHT_M).abs() < 1e-3);
    assert_eq!(file.episodes[0].scene_id, house.scene.scene_id);
}
