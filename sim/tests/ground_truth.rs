//! Ground truth: navigability grids, geodesic distances and shortest paths, room and object
//! lookup.

use gta_sim::rng::Rng;
use gta_sim::truth::{DistanceField, NavGrid, Vehicle, VehicleProfile};
use gta_sim::world::{
    Axis, Colour, Doorway, Geom, Object, Rect, Room, RoomKind, Scene, Shape, Side, WallSegment,
    generate_house,
};

fn colour() -> Colour {
    Colour::new("white", [255, 255, 255])
}

fn wall(room: &str, side: Side, k: usize, min: [f64; 2], max: [f64; 2]) -> WallSegment {
    let r = Rect::new(min, max);
    WallSegment {
        room: room.to_owned(),
        side,
        lintel: false,
        geom: Geom {
            name: format!("wall:{room}:{}:{k}", side.letter()),
            shape: Shape::Box {
                half_size: [r.size_x() / 2.0, r.size_y() / 2.0, 1.3],
            },
            centre: [r.centre()[0], r.centre()[1], 1.3],
            colour: colour(),
            collides: true,
        },
    }
}

fn room(id: &str, kind: RoomKind, rect: Rect) -> Room {
    Room {
        id: id.to_owned(),
        kind,
        name: kind.name().to_owned(),
        level: 0,
        polygon: rect.corners(),
        interior: rect.expanded(-0.06),
        rect,
        wall_colour: colour(),
        floor_colour: colour(),
    }
}

/// Walls of a room, 6 cm thick inside its rectangle, with an optional 1 m opening in its east
/// wall centred at `door_y`.
fn walls_of(
    id: &str,
    r: Rect,
    east_door_y: Option<f64>,
    west_door_y: Option<f64>,
) -> Vec<WallSegment> {
    let t = 0.06;
    let mut walls = vec![
        wall(id, Side::South, 0, r.min, [r.max[0], r.min[1] + t]),
        wall(id, Side::North, 0, [r.min[0], r.max[1] - t], r.max),
    ];
    for (side, x0, x1, door) in [
        (Side::East, r.max[0] - t, r.max[0], east_door_y),
        (Side::West, r.min[0], r.min[0] + t, west_door_y),
    ] {
        match door {
            None => walls.push(wall(id, side, 0, [x0, r.min[1]], [x1, r.max[1]])),
            Some(y) => {
                walls.push(wall(id, side, 0, [x0, r.min[1]], [x1, y - 0.5]));
                walls.push(wall(id, side, 1, [x0, y + 0.5], [x1, r.max[1]]));
            }
        }
    }
    walls
}

/// Two 4 × 3 m rooms side by side, joined by a 1 m doorway at y = `door_y` (or not at all).
fn two_rooms(door_y: Option<f64>) -> Scene {
    let a = Rect::new([0.0, 0.0], [4.0, 3.0]);
    let b = Rect::new([4.0, 0.0], [8.0, 3.0]);
    let mut walls = walls_of("office_0", a, door_y, None);
    walls.extend(walls_of("bedroom_0", b, None, door_y));
    Scene {
        scene_id: "test:two-rooms".to_owned(),
        seed: 0,
        generator_version: 0,
        wall_height_m: 2.6,
        bounds: Rect::new([0.0, 0.0], [8.0, 3.0]),
        rooms: vec![
            room("office_0", RoomKind::Office, a),
            room("bedroom_0", RoomKind::Bedroom, b),
        ],
        doorways: door_y
            .map(|y| Doorway {
                id: "door:0".to_owned(),
                rooms: ["office_0".to_owned(), "bedroom_0".to_owned()],
                centre: [4.0, y],
                width_m: 1.0,
                height_m: 2.1,
                wall_axis: Axis::Y,
            })
            .into_iter()
            .collect(),
        walls,
        objects: Vec::new(),
    }
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

#[test]
fn in_an_open_room_the_geodesic_is_the_straight_line() {
    let scene = two_rooms(None);
    let grid = NavGrid::new(&scene, Vehicle::Rover);
    let mut rng = Rng::new(11);
    let free = Rect::new([0.3, 0.3], [3.7, 2.7]);
    for _ in 0..50 {
        let a = [
            rng.range(free.min[0], free.max[0]),
            rng.range(free.min[1], free.max[1]),
        ];
        let b = [
            rng.range(free.min[0], free.max[0]),
            rng.range(free.min[1], free.max[1]),
        ];
        let d = grid.geodesic_distance(a, b).unwrap();
        // With any-angle paths the discretisation error in the open is zero: the start sees
        // the goal, and the path is the segment between them.
        assert!(
            (d - dist(a, b)).abs() < 1e-9,
            "{a:?} → {b:?}: {d} vs {}",
            dist(a, b)
        );
    }
}

#[test]
fn the_path_between_two_rooms_goes_through_their_doorway() {
    let scene = two_rooms(Some(0.8));
    let grid = NavGrid::new(&scene, Vehicle::Rover);
    let (a, b) = ([2.0, 2.5], [6.0, 2.5]);
    let d = grid.geodesic_distance(a, b).unwrap();
    assert!(d > dist(a, b) + 0.5, "the wall forces a detour: {d}");
    let path = grid.shortest_path(a, b).unwrap();
    assert_eq!(path.first(), Some(&a));
    assert_eq!(path.last(), Some(&b));
    assert!((DistanceField::length(&path) - d).abs() < 1e-9);
    // The crossing of the wall line x = 4 lies inside the opening (0.3 m ≤ y ≤ 1.3 m), with the
    // rover's clearance from the jambs.
    let crossing = path
        .windows(2)
        .find_map(|w| {
            let (p, q) = (w[0], w[1]);
            ((p[0] - 4.0) * (q[0] - 4.0) <= 0.0 && p[0] != q[0])
                .then(|| p[1] + (q[1] - p[1]) * (4.0 - p[0]) / (q[0] - p[0]))
        })
        .unwrap();
    let inflation = Vehicle::Rover.profile().inflation_m();
    assert!(
        crossing >= 0.3 + inflation - 0.05 && crossing <= 1.3 - inflation + 0.05,
        "crosses at y = {crossing}"
    );
    // Going round via the doorway is close to the true shortest route through its two corners.
    let (c1, c2) = ([4.0 - 0.06, 1.3 - inflation], [4.0 + 0.06, 1.3 - inflation]);
    let optimal = dist(a, c1) + dist(c1, c2) + dist(c2, b);
    assert!(
        d >= optimal - 0.08 && d <= optimal * 1.02,
        "{d} vs {optimal}"
    );
}

#[test]
fn rooms_without_a_doorway_are_unreachable_from_each_other() {
    let scene = two_rooms(None);
    let grid = NavGrid::new(&scene, Vehicle::Rover);
    assert!(grid.geodesic_distance([2.0, 1.5], [6.0, 1.5]).is_none());
    assert!(grid.shortest_path([2.0, 1.5], [6.0, 1.5]).is_none());
    // Outside the house, and far off the grid.
    assert!(grid.geodesic_distance([2.0, 1.5], [2.0, 4.0]).is_none());
    assert!(grid.geodesic_distance([-30.0, 1.5], [2.0, 1.5]).is_none());
}

#[test]
fn obstacles_are_inflated_and_points_near_them_snap() {
    let scene = two_rooms(None);
    let grid = NavGrid::new(&scene, Vehicle::Rover);
    // 0.1 m from the south wall's face: too close for the rover's 0.22 m clearance …
    let near = [2.0, 0.16];
    assert!(!grid.is_navigable(near));
    assert!(grid.is_navigable([2.0, 0.4]));
    // … but a rover standing there still has a distance (snapped onto the grid).
    let d = grid.geodesic_distance(near, [2.0, 2.0]).unwrap();
    assert!(d >= dist(near, [2.0, 2.0]) - 1e-9 && d < 1.9, "{d}");
}

#[test]
fn each_vehicle_sees_the_obstacles_in_its_height_band() {
    let mut scene = two_rooms(None);
    let part = |name: &str, centre: [f64; 3], half: [f64; 3]| Geom {
        name: name.to_owned(),
        shape: Shape::Box { half_size: half },
        centre,
        colour: colour(),
        collides: true,
    };
    // A coffee table (up to 0.45 m) and a shelf hanging at 1.2–1.5 m.
    for (id, centre, half) in [
        ("obj:coffee_table:0", [1.0, 1.5, 0.225], [0.3, 0.3, 0.225]),
        ("obj:shelf:0", [3.0, 1.5, 1.35], [0.3, 0.3, 0.15]),
    ] {
        scene.objects.push(Object {
            id: id.to_owned(),
            label: id.split(':').nth(1).unwrap().to_owned(),
            room: "office_0".to_owned(),
            colour: colour(),
            position: [centre[0], centre[1], 0.0],
            yaw_rad: 0.0,
            size_m: [0.6, 0.6, centre[2] + half[2]],
            parts: vec![part(&format!("{id}:body"), centre, half)],
        });
    }
    let rover = NavGrid::new(&scene, Vehicle::Rover);
    let drone = NavGrid::new(&scene, Vehicle::Drone);
    assert!(!rover.is_navigable([1.0, 1.5]) && drone.is_navigable([1.0, 1.5]));
    assert!(rover.is_navigable([3.0, 1.5]) && !drone.is_navigable([3.0, 1.5]));
    // A custom profile sees both.
    let tall = VehicleProfile {
        radius_m: 0.1,
        margin_m: 0.0,
        band_m: [0.0, 2.0],
    };
    let both = NavGrid::with_profile(&scene, tall, 0.05);
    assert!(!both.is_navigable([1.0, 1.5]) && !both.is_navigable([3.0, 1.5]));
}

/// Where segment `p`–`q` enters the box `r` (Liang–Barsky), if it does.
fn segment_hits(p: [f64; 2], q: [f64; 2], r: &Rect) -> bool {
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    let d = [q[0] - p[0], q[1] - p[1]];
    for axis in 0..2 {
        if d[axis] == 0.0 {
            if p[axis] < r.min[axis] || p[axis] > r.max[axis] {
                return false;
            }
        } else {
            let (a, b) = (
                (r.min[axis] - p[axis]) / d[axis],
                (r.max[axis] - p[axis]) / d[axis],
            );
            t0 = t0.max(a.min(b));
            t1 = t1.min(a.max(b));
        }
    }
    t0 <= t1
}

#[test]
fn in_generated_houses_geodesics_are_longer_than_straight_lines_and_avoid_walls() {
    let mut rng = Rng::new(5);
    for seed in 0..4 {
        let scene = generate_house(seed);
        for vehicle in Vehicle::ALL {
            let grid = NavGrid::new(&scene, vehicle);
            // From the middle of the hallway to a random navigable point of each room.
            let start = grid.navigable_point_in(&scene.rooms[0].interior).unwrap();
            let field = grid.distance_field(start).unwrap();
            for room in &scene.rooms {
                let Some(p) = field.reachable_point_in(&room.interior) else {
                    panic!(
                        "seed {seed} {vehicle:?}: {} unreachable from the hallway",
                        room.id
                    );
                };
                let target = [p[0] + rng.range(-0.02, 0.02), p[1] + rng.range(-0.02, 0.02)];
                let d = field.distance_from(target).unwrap();
                assert!(d >= dist(target, start) - 1e-9);
                let path = field.path_from(target).unwrap();
                assert!((DistanceField::length(&path) - d).abs() < 1e-6);
                for w in path.windows(2) {
                    for wall in &scene.walls {
                        let hits = match wall.geom.shape {
                            Shape::Box { half_size } => segment_hits(
                                w[0],
                                w[1],
                                &Rect::centred(
                                    [wall.geom.centre[0], wall.geom.centre[1]],
                                    [2.0 * half_size[0], 2.0 * half_size[1]],
                                ),
                            ),
                            Shape::Cylinder { .. } => false,
                        };
                        // Lintels are above both vehicles.
                        assert!(
                            wall.lintel || !hits,
                            "seed {seed} {vehicle:?}: path to {} crosses {}",
                            room.id,
                            wall.geom.name
                        );
                    }
                }
            }
        }
    }
}

#[test]
fn rooms_and_objects_are_looked_up() {
    let scene = generate_house(9);
    for room in &scene.rooms {
        assert_eq!(
            scene.room_at(room.interior.centre()).map(|r| &r.id),
            Some(&room.id)
        );
    }
    assert!(scene.room_at([-5.0, -5.0]).is_none());
    let mut ids: Vec<&str> = scene.objects.iter().map(|o| o.id.as_str()).collect();
    ids.sort_unstable();
    ids.dedup();
    assert_eq!(ids.len(), scene.objects.len(), "object ids are unique");
    for object in &scene.objects {
        assert_eq!(
            scene
                .room_at([object.position[0], object.position[1]])
                .map(|r| &r.id),
            Some(&object.room)
        );
        assert!(!object.colour.name.is_empty());
        let first = &object.parts[0].name;
        assert_eq!(scene.object_of_geom(first).map(|o| &o.id), Some(&object.id));
        assert_eq!(
            scene.object(&object.id).map(|o| &o.label),
            Some(&object.label)
        );
    }
    assert!(scene.object_of_geom("wall:hallway_0:n:0").is_none());
    let living = scene
        .rooms
        .iter()
        .find(|r| r.kind == RoomKind::LivingRoom)
        .unwrap();
    assert!(scene.objects_in(&living.id).any(|o| o.label == "sofa"));
    assert!(scene.doorways_of(&living.id).count() >= 1);
}

#[test]
#[ignore = "slow: 300 houses; run with `cargo test --release -p gta-sim -- --ignored`"]
fn in_many_houses_every_room_is_furnished_and_reachable_by_both_vehicles() {
    for seed in 0..300 {
        let scene = generate_house(seed);
        for room in &scene.rooms {
            let labels: Vec<&str> = scene
                .objects_in(&room.id)
                .map(|o| o.label.as_str())
                .collect();
            let needs: &[&str] = match room.kind {
                RoomKind::Bedroom => &["bed"],
                RoomKind::LivingRoom => &["sofa", "tv"],
                RoomKind::Kitchen => &["counter", "fridge"],
                RoomKind::Bathroom => &["toilet"],
                RoomKind::Office => &["desk"],
                RoomKind::DiningRoom => &["dining table"],
                RoomKind::Hallway => &[],
            };
            for need in needs {
                assert!(
                    labels.contains(need),
                    "seed {seed}: {} has no {need}",
                    room.id
                );
            }
        }
        for vehicle in Vehicle::ALL {
            let grid = NavGrid::new(&scene, vehicle);
            let start = grid.navigable_point_in(&scene.rooms[0].interior).unwrap();
            let field = grid.distance_field(start).unwrap();
            for room in &scene.rooms {
                assert!(
                    field.reachable_point_in(&room.interior).is_some(),
                    "seed {seed} {vehicle:?}: {} unreachable",
                    room.id
                );
            }
        }
    }
}
