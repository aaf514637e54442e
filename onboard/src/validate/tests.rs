use gta_proto::map::{BLOCK_SIDE, BLOCK_VOXELS, Block, BlockKey, MapParams, VoxelMap};
use gta_proto::wire::AckReason;

use super::*;
use crate::geofence::Geofence;

/// Signed distance to an axis-aligned box (positive outside).
fn box_sdf(p: [f64; 3], lo: [f64; 3], hi: [f64; 3]) -> f64 {
    let mut outside = 0.0f64;
    let mut inside = f64::NEG_INFINITY;
    for a in 0..3 {
        let d = (lo[a] - p[a]).max(p[a] - hi[a]);
        outside += d.max(0.0).powi(2);
        inside = inside.max(d);
    }
    if outside > 0.0 {
        outside.sqrt()
    } else {
        inside
    }
}

#[derive(Clone, Copy)]
struct Room {
    /// The middle wall spans the whole room (no gap).
    closed: bool,
}

impl Room {
    /// A 4 m × 4 m room with 2.5 m walls, floor at z = 0; a 0.1 m wall at x = 2 from y = 0 to
    /// y = 3 (to 4 when closed), 2 m high; a 0.25 m platform at [3, 3.8] × [3, 3.8]; an
    /// unobserved patch of floor at [0.5, 1] × [2, 2.5].
    fn sdf(self, p: [f64; 3]) -> f64 {
        let floor = box_sdf(p, [-10.0, -10.0, -10.0], [14.0, 14.0, 0.0]);
        let walls = -box_sdf(p, [0.0, 0.0, -10.0], [4.0, 4.0, 10.0]);
        let wall_end = if self.closed { 4.0 } else { 3.0 };
        let middle = box_sdf(p, [1.95, -1.0, -1.0], [2.05, wall_end, 2.0]);
        let platform = box_sdf(p, [3.0, 3.0, -1.0], [3.8, 3.8, 0.25]);
        floor.min(walls).min(middle).min(platform)
    }

    fn observed(p: [f64; 3]) -> bool {
        !((0.5..1.0).contains(&p[0]) && (2.0..2.5).contains(&p[1]))
    }

    fn map(self) -> VoxelMap {
        let params = MapParams::new(0.05, 0.15).unwrap();
        let trunc = params.truncation_m;
        let mut map = VoxelMap::new(params);
        let mut edit = map.edit();
        for bz in -1..=6 {
            for by in -1..=11 {
                for bx in -1..=11 {
                    let key = BlockKey::new(bx, by, bz);
                    let mut block = Block::unobserved(trunc);
                    let o = key.origin_voxel();
                    for idx in 0..BLOCK_VOXELS {
                        let [x, y, z] = Block::coords(idx);
                        let g = [o[0] + x as i32, o[1] + y as i32, o[2] + z as i32];
                        let c = params.voxel_center(g);
                        let d = self.sdf(c);
                        if d > -f64::from(trunc) && Self::observed(c) {
                            block.tsdf[idx] = (d as f32).clamp(-trunc, trunc);
                            block.weight[idx] = 10.0;
                            block.color[idx] = [128, 128, 128];
                        }
                    }
                    let slot = edit.allocate(key).unwrap();
                    *edit.block_mut(slot).unwrap() = block;
                }
            }
        }
        assert_eq!(BLOCK_SIDE, 8);
        map
    }
}

fn rover() -> Params {
    Params {
        kind: VehicleKind::Rover,
        d_max_m: 3.0,
        clearance_m: 0.28,
        robot_radius_m: 0.18,
        body_height_m: 0.4,
        max_floor_step_m: 0.1,
        flight_height_m: 1.2,
        max_expansions: 400_000,
        start_free_radius_m: 0.28,
    }
}

fn drone() -> Params {
    Params {
        kind: VehicleKind::Drone,
        d_max_m: 5.0,
        clearance_m: 0.35,
        robot_radius_m: 0.25,
        ..rover()
    }
}

fn fence() -> Geofence {
    Geofence::new_box([0.0, 0.0], [4.0, 4.0], 2.0).unwrap()
}

#[test]
fn rover_goes_round_the_wall_through_the_gap() {
    let map = Room { closed: false }.map();
    let ok = validate_goto(
        &map,
        Some(&fence()),
        &rover(),
        [1.0, 1.0, 0.0],
        [3.0, 1.0, 0.0],
    )
    .unwrap();
    assert!(
        ok.goal_m[2].abs() < 0.01,
        "goal on the floor: {:?}",
        ok.goal_m
    );
    assert_eq!(ok.path_m.first().unwrap()[..2], [1.0, 1.0]);
    assert_eq!(ok.path_m.last().unwrap()[..2], [3.0, 1.0]);
    // Round the wall's end at y = 3 with clearance: at least 2·hypot(1, 2.28) ≈ 5 m.
    assert!(
        ok.path_length_m > 4.9 && ok.path_length_m < 6.5,
        "{}",
        ok.path_length_m
    );
    for p in &ok.path_m {
        // Never through the wall, always with clearance from it and the room's walls (cell
        // centres are checked against voxel centres: allow half a cell diagonal).
        let wall = box_sdf([p[0], p[1], 1.0], [1.95, -1.0, -1.0], [2.05, 3.0, 2.0]);
        assert!(wall > 0.28 - 0.036, "{wall} m from the wall at {p:?}");
        assert!(
            p[0] > 0.27 && p[0] < 3.73 && p[1] > 0.27 && p[1] < 3.73,
            "{p:?}"
        );
    }
}

#[test]
fn rover_rejects_a_target_behind_a_closed_wall_as_unreachable() {
    let map = Room { closed: true }.map();
    let err = validate_goto(
        &map,
        Some(&fence()),
        &rover(),
        [1.0, 1.0, 0.0],
        [3.0, 1.0, 0.0],
    )
    .unwrap_err();
    assert_eq!(
        err,
        Rejection::Unreachable {
            clearance_m: 0.28,
            search_limit: false
        }
    );
    let ack = err.to_ack(42);
    assert_eq!((ack.command_id, ack.accepted), (42, false));
    assert_eq!(ack.reason(), AckReason::Unreachable);
    assert!(
        ack.reason_text.contains("no path with 0.28 m clearance"),
        "{}",
        ack.reason_text
    );
}

#[test]
fn the_search_is_bounded() {
    let map = Room { closed: false }.map();
    let params = Params {
        max_expansions: 50,
        ..rover()
    };
    let err = validate_goto(&map, None, &params, [1.0, 1.0, 0.0], [3.0, 1.0, 0.0]).unwrap_err();
    assert_eq!(
        err,
        Rejection::Unreachable {
            clearance_m: 0.28,
            search_limit: true
        }
    );
}

#[test]
fn rover_rejections_name_the_reason() {
    let map = Room { closed: false }.map();
    let check =
        |target: [f64; 3]| validate_goto(&map, Some(&fence()), &rover(), [1.0, 1.0, 0.0], target);
    // Outside the geofence (before d_max).
    let err = check([4.5, 1.0, 0.0]).unwrap_err();
    assert!(
        matches!(
            err,
            Rejection::OutsideGeofence {
                violation: Violation::Outside,
                ..
            }
        ),
        "{err}"
    );
    assert_eq!(err.ack_reason(), AckReason::OutsideGeofence);
    // Beyond d_max.
    let err = check([3.5, 3.5, 0.0]).unwrap_err();
    assert!(matches!(err, Rejection::TooFar { .. }), "{err}");
    assert!(err.to_string().contains("beyond d_max = 3.00 m"), "{err}");
    // On the platform: not the current floor.
    let err = validate_goto(&map, None, &rover(), [2.5, 3.4, 0.0], [3.4, 3.4, 0.25]).unwrap_err();
    let Rejection::NotFloor {
        height_change_m, ..
    } = err
    else {
        panic!("{err}")
    };
    assert!((height_change_m - 0.25).abs() < 0.03, "{height_change_m}");
    // Next to the wall.
    let err = check([1.8, 1.0, 0.0]).unwrap_err();
    assert_eq!(err, Rejection::NoClearance { clearance_m: 0.28 });
    assert_eq!(err.ack_reason(), AckReason::Unsafe);
    // The unobserved patch.
    let err = check([0.75, 2.25, 0.0]).unwrap_err();
    assert!(
        matches!(
            err,
            Rejection::Unknown {
                what: "a floor",
                ..
            }
        ),
        "{err}"
    );
    // Not finite.
    assert!(matches!(
        check([f64::NAN, 0.0, 0.0]),
        Err(Rejection::NotFinite { .. })
    ));
    // A target next to the unobserved patch is fine, and so is the way round it.
    assert!(check([0.75, 2.9, 0.0]).is_ok());
}

#[test]
fn drone_flies_round_the_wall_at_flight_height_and_rejects_it_closed() {
    let map = Room { closed: false }.map();
    let ok = validate_goto(
        &map,
        Some(&fence()),
        &drone(),
        [1.0, 1.0, 1.2],
        [3.0, 1.0, 0.0],
    )
    .unwrap();
    assert_eq!(ok.goal_m, [3.0, 1.0, 1.2]);
    assert!(ok.path_m.iter().all(|p| p[2] == 1.2));
    assert!(ok.path_length_m > 4.9, "{}", ok.path_length_m);
    // Taking off from the floor plans the same way.
    let from_ground = validate_goto(
        &map,
        Some(&fence()),
        &drone(),
        [1.0, 1.0, 0.0],
        [3.0, 1.0, 0.0],
    )
    .unwrap();
    assert_eq!(from_ground.path_length_m, ok.path_length_m);

    let closed = Room { closed: true }.map();
    let err = validate_goto(
        &closed,
        Some(&fence()),
        &drone(),
        [1.0, 1.0, 1.2],
        [3.0, 1.0, 0.0],
    )
    .unwrap_err();
    assert!(matches!(err, Rejection::Unreachable { .. }), "{err}");
    // Flying above the 2 m wall at 2.4 m (band 2.05 to 2.75 m) passes, but not under the
    // fence's 2 m ceiling.
    let high = Params {
        flight_height_m: 2.4,
        ..drone()
    };
    let err = validate_goto(
        &closed,
        Some(&fence()),
        &high,
        [1.0, 1.0, 1.2],
        [3.0, 1.0, 0.0],
    )
    .unwrap_err();
    assert!(
        matches!(
            err,
            Rejection::OutsideGeofence {
                violation: Violation::TooHigh,
                ..
            }
        ),
        "{err}"
    );
    let ok = validate_goto(&closed, None, &high, [1.0, 1.0, 1.2], [3.0, 1.0, 0.0]).unwrap();
    assert!(
        (ok.path_length_m - 2.0).abs() < 0.05,
        "straight over the wall: {}",
        ok.path_length_m
    );
}

#[test]
fn drone_rejects_unobserved_flight_space() {
    let map = Room { closed: false }.map();
    // Outside the mapped blocks (no fence given): nothing is known there.
    let err = validate_goto(&map, None, &drone(), [3.0, 2.0, 1.2], [6.0, 2.0, 0.0]).unwrap_err();
    assert!(
        matches!(
            err,
            Rejection::Unknown {
                what: "the flight height",
                ..
            }
        ),
        "{err}"
    );
}

#[test]
fn params_from_the_example_rover_config_validate_the_room() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config/sim-rover.toml");
    let config = crate::config::Config::load(&path).unwrap();
    let params = Params::from_config(&config);
    assert_eq!(params.kind, VehicleKind::Rover);
    assert_eq!(params.d_max_m, 3.0);
    assert!((params.clearance_m - 0.28).abs() < 1e-12);
    let map = Room { closed: false }.map();
    let fence = config.geofence();
    assert!(
        validate_goto(
            &map,
            fence.as_ref(),
            &params,
            [1.0, 1.0, 0.0],
            [3.0, 1.0, 0.0]
        )
        .is_ok()
    );
    let closed = Room { closed: true }.map();
    let err = validate_goto(
        &closed,
        fence.as_ref(),
        &params,
        [1.0, 1.0, 0.0],
        [3.0, 1.0, 0.0],
    )
    .unwrap_err();
    assert_eq!(err.ack_reason(), AckReason::Unreachable);
}

#[test]
fn obstacle_distance_along_a_path_finds_what_blocks_it() {
    let open = Room { closed: false }.map();
    let closed = Room { closed: true }.map();
    let path = validate_goto(&open, None, &rover(), [1.0, 1.0, 0.0], [3.0, 1.0, 0.0])
        .unwrap()
        .path_m;
    // On the map it was planned on, nothing is in the way.
    assert_eq!(
        path_obstacle_distance(&open, &rover(), [1.0, 1.0, 0.0], &path),
        None
    );
    // The gap has closed: the obstacle is where the path crosses x = 1.95 near y ≈ 3.5.
    let d = path_obstacle_distance(&closed, &rover(), [1.0, 1.0, 0.0], &path).unwrap();
    let crossing = path
        .windows(2)
        .scan(0.0, |acc, w| {
            let start = *acc;
            *acc += (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]);
            Some((start, w[1][0]))
        })
        .find(|&(_, x)| x >= 1.95)
        .unwrap()
        .0;
    assert!((d - crossing).abs() < 0.2, "{d} vs {crossing}");
    // From a point further along, the distance shrinks by about the way travelled.
    let mid = path[path.len() / 3];
    let d2 = path_obstacle_distance(&closed, &rover(), mid, &path).unwrap();
    assert!(d2 < d, "{d2} < {d}");
    // A straight path into the wall from 0.2 m away.
    let d = path_obstacle_distance(
        &open,
        &rover(),
        [1.75, 1.0, 0.0],
        &[[1.75, 1.0, 0.0], [1.9, 1.0, 0.0], [2.5, 1.0, 0.0]],
    )
    .unwrap();
    assert!(
        (d - 0.2).abs() <= 0.06,
        "within a voxel or so of 0.2 m: {d}"
    );
    assert_eq!(
        path_obstacle_distance(&open, &rover(), [1.0, 1.0, 0.0], &[]),
        None
    );
}

#[test]
fn a_rover_standing_in_the_margin_of_a_wall_may_leave_it_never_closer_than_its_body() {
    let map = Room { closed: false }.map();
    // 0.2 m from the wall's nearest columns: inside the 0.28 m clearance, outside the 0.18 m
    // robot radius (the map grew around it, or the controller cut a corner).
    let start = [1.77, 1.0, 0.0];
    let away = validate_goto(&map, None, &rover(), start, [1.0, 1.0, 0.0]).expect("it may leave");
    for p in &away.path_m {
        assert!(
            1.975 - p[0] > 0.18 - 1e-9,
            "the path passes {:.3} m from the wall",
            1.975 - p[0]
        );
    }
    // Farther than the clearance from where it stands, the clearance holds again: along the
    // wall to a point still in its margin is refused.
    let along = validate_goto(&map, None, &rover(), start, [1.77, 2.5, 0.0]).unwrap_err();
    assert!(matches!(along, Rejection::NoClearance { .. }), "{along:?}");
    // Without the robot's own radius to spare (it is as wide as its clearance) it is stuck.
    let wide = Params {
        robot_radius_m: 0.28,
        ..rover()
    };
    let stuck = validate_goto(&map, None, &wide, start, [1.0, 1.0, 0.0]).unwrap_err();
    assert!(matches!(stuck, Rejection::Unreachable { .. }), "{stuck:?}");
}
