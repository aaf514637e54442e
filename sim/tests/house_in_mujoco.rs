//! Generated houses load in `MuJoCo` (through mujoco-rs and the `libmujoco` the build fetched) and
//! behave physically.

use gta_sim::physics::Physics;
use gta_sim::truth::{NavGrid, Vehicle};
use gta_sim::world::{generate_house, mjcf};

#[test]
fn generated_houses_load_with_every_geom_named() {
    for seed in 0..4 {
        let scene = generate_house(seed);
        let xml = mjcf::write_mjcf(&scene);
        let mut physics = Physics::from_mjcf(&xml).unwrap();
        assert_eq!(
            physics.geom_count(),
            mjcf::geom_count(&scene),
            "seed {seed}"
        );
        assert_eq!(physics.light_count(), scene.rooms.len());
        assert_eq!(physics.body_count(), 1 + scene.objects.len());
        assert!(physics.geom_id("floor").is_some());
        for wall in &scene.walls {
            assert!(
                physics.geom_id(&wall.geom.name).is_some(),
                "{}",
                wall.geom.name
            );
        }
        for object in &scene.objects {
            for part in &object.parts {
                let id = physics.geom_id(&part.name).unwrap();
                let name = physics.geom_name(id).unwrap();
                assert_eq!(
                    scene.object_of_geom(name).map(|o| o.id.as_str()),
                    Some(object.id.as_str())
                );
            }
        }
        for _ in 0..50 {
            physics.step();
        }
        assert!(physics.time_s() > 0.0);
    }
}

#[test]
fn a_ball_dropped_in_the_hallway_comes_to_rest_on_the_floor() {
    let scene = generate_house(5);
    let hallway = &scene.rooms[0];
    let grid = NavGrid::new(&scene, Vehicle::Rover);
    let [x, y] = grid.navigable_point_in(&hallway.interior).unwrap();
    let probe = format!(
        "    <body name=\"probe\" pos=\"{x} {y} 1.2\"><freejoint/><geom name=\"probe\" type=\"sphere\" size=\"0.1\" rgba=\"1 0 0 1\"/></body>\n  </worldbody>"
    );
    let xml = mjcf::write_mjcf(&scene).replace("  </worldbody>", &probe);
    let mut physics = Physics::from_mjcf(&xml).unwrap();
    for _ in 0..1500 {
        physics.step();
    }
    let [px, py, pz] = physics.body_position("probe").unwrap();
    assert!(
        (pz - 0.1).abs() < 0.01,
        "the ball rests on the floor: z = {pz}"
    );
    assert!(
        (px - x).abs() < 0.05 && (py - y).abs() < 0.05,
        "and did not wander"
    );
}
