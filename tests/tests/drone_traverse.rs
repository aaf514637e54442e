//! The server's drone grid and the robot's `GoTo` validation agree (issues 5 and 6): on a map
//! the robot's own TSDF integrator builds from depth frames of a two-room scene with a doorway,
//! every target the offboard grid calls reachable for the drone is accepted by onboard
//! `validate_goto` with the same map, and every one it calls unreachable is refused; and every
//! waypoint the offboard decoding makes of a random BEV move is accepted. The same two hold for
//! the rover's floor grid (`NavGrid::from_floor`) on the map its low, level camera leaves, with a
//! bench the rover passes under.

use gta_offboard::answer::{Move, ViewRef};
use gta_offboard::columns::{ColumnGrid, ColumnParams};
use gta_offboard::decode::{DecodeConfig, DecodeInputs, decode_move};
use gta_offboard::nav::NavGrid;
use gta_offboard::render::{BevConfig, BevOverlay, Pose2, render_bev};
use gta_offboard::synth::{Room, SolidBox};
use gta_onboard::config::VehicleKind;
use gta_onboard::mapping::{
    CameraIntrinsics, DepthFrame, DepthImage, IntegratorConfig, TsdfIntegrator,
};
use gta_onboard::validate::{Params, validate_goto};
use gta_proto::map::traverse::{FlightBand, FloorBand};
use gta_proto::map::{MapParams, VoxelMap};
use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

const FLIGHT_HEIGHT_M: f64 = 1.2;
/// The example drone config's robot radius 0.25 m + margin 0.15 m.
const CLEARANCE_M: f64 = 0.4;
const RADIUS_M: f64 = 0.25;
const D_MAX_M: f64 = 5.0;

/// Two rooms, 8 m × 4 m × 2.5 m in all, split by a wall at x ∈ [3.9, 4.1] with a doorway at
/// y ∈ [1.5, 2.5] up to 2.1 m; a table, a tall cabinet, and a lamp hanging into the flight band.
fn scene() -> Room {
    let b = |min: [f64; 3], max: [f64; 3]| SolidBox {
        min,
        max,
        color: [100, 100, 100],
    };
    Room {
        size_x_m: 8.0,
        size_y_m: 4.0,
        height_m: 2.5,
        boxes: vec![
            b([3.9, 0.0, 0.0], [4.1, 1.5, 2.5]),
            b([3.9, 2.5, 0.0], [4.1, 4.0, 2.5]),
            b([3.9, 1.5, 2.1], [4.1, 2.5, 2.5]),
            b([1.0, 0.6, 0.0], [2.2, 1.4, 0.75]),
            b([6.2, 0.0, 0.0], [7.0, 0.6, 2.0]),
            b([2.4, 2.8, 1.45], [2.8, 3.2, 1.65]),
        ],
        unobserved_xy: None,
        ..Room::with_table()
    }
}

/// The drone camera of the simulator: 25° down, 87° × 58° field of view, here 96 × 64 pixels.
fn intrinsics() -> CameraIntrinsics {
    intrinsics_of(96, 64)
}

/// A camera of the same field of view, `w` × `h` pixels.
fn intrinsics_of(w: u32, h: u32) -> CameraIntrinsics {
    let fx = f64::from(w) / 2.0 / (87f64.to_radians() / 2.0).tan();
    CameraIntrinsics {
        width: w,
        height: h,
        fx,
        fy: fx,
        cx: f64::from(w - 1) / 2.0,
        cy: f64::from(h - 1) / 2.0,
    }
}

/// A camera at `at` facing `yaw`, `tilt_deg` down.
fn camera_pose(at: [f64; 3], yaw: f64, tilt_deg: f64) -> Isometry3<f64> {
    let tilt = tilt_deg.to_radians();
    let f = Vector3::new(tilt.cos() * yaw.cos(), tilt.cos() * yaw.sin(), -tilt.sin());
    let r = Vector3::new(yaw.sin(), -yaw.cos(), 0.0);
    let d = f.cross(&r);
    let rot = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[r, d, f]));
    Isometry3::from_parts(
        Translation3::new(at[0], at[1], at[2]),
        UnitQuaternion::from_rotation_matrix(&rot),
    )
}

/// z-depth of the scene seen from `pose`, by sphere tracing its signed distance.
fn render_depth(room: &Room, k: &CameraIntrinsics, pose: &Isometry3<f64>) -> Vec<f32> {
    let mut out = vec![0.0f32; k.pixel_count()];
    for v in 0..k.height {
        for u in 0..k.width {
            let dc = Vector3::new(
                (f64::from(u) - k.cx) / k.fx,
                (f64::from(v) - k.cy) / k.fy,
                1.0,
            )
            .normalize();
            let dw = pose.rotation * dc;
            let o = pose.translation.vector;
            let mut t = 0.0;
            while t < 6.0 {
                let p = o + dw * t;
                let d = room.sdf([p.x, p.y, p.z]).0;
                if d < 1e-3 {
                    out[(v * k.width + u) as usize] = (t * dc.z) as f32;
                    break;
                }
                t += d.max(2e-3);
            }
        }
    }
    out
}

/// splitmix64: the test's randomness, from a seed.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// The map a drone's camera leaves after flying `route` (a 4-view scan at each point).
fn mapped(room: &Room, route: &[[f64; 2]]) -> VoxelMap {
    mapped_by(room, route, FLIGHT_HEIGHT_M, 25.0, intrinsics())
}

/// The map a camera `height_m` up and `tilt_deg` down leaves after a 4-view scan at each point
/// of `route`.
fn mapped_by(
    room: &Room,
    route: &[[f64; 2]],
    height_m: f64,
    tilt_deg: f64,
    k: CameraIntrinsics,
) -> VoxelMap {
    let mut map = VoxelMap::new(MapParams::new(0.05, 0.15).expect("map parameters"));
    let mut integrator = TsdfIntegrator::new(IntegratorConfig {
        threads: 1,
        carve_free_space: true,
        integrate_color: false,
        ..IntegratorConfig::default()
    })
    .expect("integrator config");
    for p in route {
        for view in 0..4 {
            let pose = camera_pose(
                [p[0], p[1], height_m],
                f64::from(view) * std::f64::consts::FRAC_PI_2,
                tilt_deg,
            );
            let depth = render_depth(room, &k, &pose);
            integrator
                .integrate(
                    &mut map,
                    &DepthFrame {
                        intrinsics: k,
                        world_from_camera: pose,
                        depth: DepthImage::F32(&depth),
                        color: None,
                    },
                )
                .expect("integrating a depth frame");
        }
    }
    map
}

fn onboard_params() -> Params {
    Params {
        kind: VehicleKind::Drone,
        d_max_m: D_MAX_M,
        clearance_m: CLEARANCE_M,
        robot_radius_m: RADIUS_M,
        body_height_m: 0.5,
        max_floor_step_m: 0.1,
        flight_height_m: FLIGHT_HEIGHT_M,
        max_expansions: 400_000,
        start_free_radius_m: CLEARANCE_M,
    }
}

fn drone_grid(map: &VoxelMap, robot: [f64; 2]) -> NavGrid {
    let columns = ColumnGrid::from_map(map, ColumnParams::for_robot(0.0, 0.5));
    NavGrid::from_flight(
        columns,
        map,
        FlightBand {
            flight_height_m: FLIGHT_HEIGHT_M,
            clearance_m: CLEARANCE_M,
        },
        RADIUS_M,
        robot,
    )
}

#[test]
fn every_target_the_drone_grid_reaches_the_robot_accepts_and_no_other() {
    let room = scene();
    // Routes of different coverage: the first room only; up to the doorway; through it; and
    // one that ends in the doorway inside the clearance of its jamb (0.33 m from the jamb's
    // columns, clearance 0.4 m, radius 0.25 m: the robot may leave the margin it stands in).
    let routes: [&[[f64; 2]]; 4] = [
        &[[1.5, 2.5]],
        &[[1.5, 2.5], [3.2, 2.0]],
        &[[1.5, 2.5], [3.2, 2.0], [5.0, 2.0]],
        &[[1.5, 2.5], [3.2, 2.0], [4.0, 1.8]],
    ];
    let params = onboard_params();
    let mut rng = Rng(0x5eed_d00e);
    let (mut accepted, mut refused, mut beyond_door) = (0, 0, 0);
    for route in routes {
        let map = mapped(&room, route);
        let robot = *route.last().unwrap();
        let grid = drone_grid(&map, robot);
        let cols = grid.columns();
        for _ in 0..150 {
            let (x, y) = (rng.uniform(-0.5, 8.5), rng.uniform(-0.5, 4.5));
            let Some(cell) = cols.cell_of(x, y) else {
                continue;
            };
            let [cx, cy] = cols.center(cell.0, cell.1);
            if (cx - robot[0]).hypot(cy - robot[1]) > D_MAX_M {
                continue;
            }
            let offboard =
                grid.goal_allowed(cell) && grid.astar_from_robot(robot, cell, D_MAX_M).is_some();
            let onboard = validate_goto(
                &map,
                None,
                &params,
                [robot[0], robot[1], FLIGHT_HEIGHT_M],
                [cx, cy, FLIGHT_HEIGHT_M],
            );
            assert_eq!(
                offboard,
                onboard.is_ok(),
                "robot at {robot:?}, target ({cx:.3}, {cy:.3}): offboard says {}, onboard {onboard:?}",
                if offboard { "reachable" } else { "unreachable" }
            );
            if offboard {
                accepted += 1;
                if (cx - 4.0) * (robot[0] - 4.0) < 0.0 {
                    beyond_door += 1;
                }
            } else {
                refused += 1;
            }
        }
    }
    // Not vacuous: both answers occur, and paths through the doorway are among the accepted.
    assert!(
        accepted > 50 && refused > 50 && beyond_door > 5,
        "{accepted} accepted, {refused} refused, {beyond_door} through the doorway"
    );
}

#[test]
fn every_decoded_drone_waypoint_is_accepted_by_the_robot() {
    let room = scene();
    let route = [[1.5, 2.5], [3.3, 2.0]];
    let map = mapped(&room, &route);
    let robot = [3.3, 2.0];
    let grid = drone_grid(&map, robot);
    let overlay = BevOverlay {
        agent: Pose2 {
            x_m: robot[0],
            y_m: robot[1],
            yaw_rad: 0.0,
        },
        trajectory: &route,
        waypoints: &[],
    };
    let bev = render_bev(grid.columns(), &overlay, &BevConfig::default());
    let decode = DecodeConfig::drone();
    assert_eq!(decode.flight_height_m, Some(FLIGHT_HEIGHT_M));
    let inputs = DecodeInputs {
        map: &map,
        grid: &grid,
        bev: &bev.transform,
        ego: &[],
        robot: Point3::new(robot[0], robot[1], FLIGHT_HEIGHT_M),
    };
    let params = onboard_params();
    let mut rng = Rng(7);
    let (mut ok, mut through_door) = (0, 0);
    for _ in 0..300 {
        let mv = Move {
            view: ViewRef::Bev,
            u: rng.uniform(0.0, 1000.0),
            v: rng.uniform(0.0, 1000.0),
        };
        let Ok(w) = decode_move(&inputs, &mv, &decode) else {
            continue;
        };
        assert!((w.target_m[2] - FLIGHT_HEIGHT_M).abs() < 1e-9, "{w:?}");
        let r = validate_goto(
            &map,
            None,
            &params,
            [robot[0], robot[1], FLIGHT_HEIGHT_M],
            w.target_m,
        );
        assert!(
            r.is_ok(),
            "decoded {mv:?} to {:?}, which the robot refuses: {}",
            w.target_m,
            r.unwrap_err()
        );
        ok += 1;
        if w.target_m[0] > 4.1 {
            through_door += 1;
        }
    }
    assert!(
        ok > 20 && through_door > 0,
        "{ok} decoded, {through_door} through the door"
    );
}

/// The rover of `onboard/config/sim-rover.toml`: robot radius 0.18 m + margin 0.1 m, body
/// height 0.45 m, step 0.1 m, `d_max` 3 m.
const ROVER_CLEARANCE_M: f64 = 0.28;
const ROVER_RADIUS_M: f64 = 0.18;
const ROVER_BODY_M: f64 = 0.45;
const ROVER_STEP_M: f64 = 0.1;
const ROVER_D_MAX_M: f64 = 3.0;
/// The rover's blind zone: unobserved floor within this of it counts as free (both sides).
const ROVER_BLIND_M: f64 = 0.6;
/// The mapping camera: the simulated rover's, 0.3 m up and level (floor at grazing incidence).
const ROVER_CAMERA_M: f64 = 0.3;
const ROVER_TILT_DEG: f64 = 0.0;

/// [`scene`] with a bench top at z ∈ [0.55, 0.8] the rover passes under.
fn rover_scene() -> Room {
    let mut room = scene();
    room.boxes.push(SolidBox {
        min: [0.3, 2.8, 0.55],
        max: [1.1, 3.6, 0.8],
        color: [100, 100, 100],
    });
    room
}

fn rover_params() -> Params {
    Params {
        kind: VehicleKind::Rover,
        d_max_m: ROVER_D_MAX_M,
        clearance_m: ROVER_CLEARANCE_M,
        robot_radius_m: ROVER_RADIUS_M,
        body_height_m: ROVER_BODY_M,
        max_floor_step_m: ROVER_STEP_M,
        flight_height_m: FLIGHT_HEIGHT_M,
        max_expansions: 400_000,
        start_free_radius_m: ROVER_BLIND_M,
    }
}

fn rover_grid(map: &VoxelMap, robot: [f64; 2]) -> NavGrid {
    let columns = ColumnGrid::from_map(map, ColumnParams::for_robot(0.0, ROVER_BODY_M));
    NavGrid::from_floor(
        columns,
        map,
        FloorBand {
            floor_z_m: 0.0,
            max_step_m: ROVER_STEP_M,
            body_height_m: ROVER_BODY_M,
        },
        ROVER_CLEARANCE_M,
        ROVER_RADIUS_M,
        ROVER_BLIND_M,
        robot,
    )
}

#[test]
fn every_target_the_rover_grid_reaches_the_robot_accepts_and_no_other() {
    let room = rover_scene();
    // the last route ends in the doorway 0.245 m from its jamb's columns (clearance 0.28 m,
    // radius 0.18 m)
    let routes: [&[[f64; 2]]; 4] = [
        &[[1.5, 2.5]],
        &[[1.5, 2.5], [3.2, 2.0]],
        &[[1.5, 2.5], [3.2, 2.0], [5.0, 2.0]],
        &[[1.5, 2.5], [3.2, 2.0], [4.0, 1.72]],
    ];
    let params = rover_params();
    let mut rng = Rng(0x5eed_0e0e);
    let (mut accepted, mut refused, mut beyond_door, mut under_bench) = (0, 0, 0, 0);
    for route in routes {
        let map = mapped_by(&room, route, ROVER_CAMERA_M, ROVER_TILT_DEG, intrinsics());
        let robot = *route.last().unwrap();
        let grid = rover_grid(&map, robot);
        let cols = grid.columns();
        for _ in 0..200 {
            let (x, y) = (rng.uniform(-0.5, 8.5), rng.uniform(-0.5, 4.5));
            let Some(cell) = cols.cell_of(x, y) else {
                continue;
            };
            let [cx, cy] = cols.center(cell.0, cell.1);
            if (cx - robot[0]).hypot(cy - robot[1]) > ROVER_D_MAX_M {
                continue;
            }
            let offboard = grid.goal_allowed(cell)
                && grid.astar_from_robot(robot, cell, ROVER_D_MAX_M).is_some();
            let onboard = validate_goto(
                &map,
                None,
                &params,
                [robot[0], robot[1], 0.0],
                [cx, cy, 0.0],
            );
            assert_eq!(
                offboard,
                onboard.is_ok(),
                "robot at {robot:?}, target ({cx:.3}, {cy:.3}): offboard says {}, onboard {onboard:?}",
                if offboard { "reachable" } else { "unreachable" }
            );
            if offboard {
                accepted += 1;
                if (cx - 4.0) * (robot[0] - 4.0) < 0.0 {
                    beyond_door += 1;
                }
                if (0.3..1.1).contains(&cx) && (2.8..3.6).contains(&cy) {
                    under_bench += 1;
                }
            } else {
                refused += 1;
            }
        }
    }
    assert!(
        accepted > 30 && refused > 30 && beyond_door > 0 && under_bench > 0,
        "{accepted} accepted, {refused} refused, {beyond_door} through the doorway, \
         {under_bench} under the bench"
    );
}

#[test]
fn every_decoded_rover_waypoint_is_accepted_by_the_robot() {
    let room = rover_scene();
    let route = [[1.5, 2.5], [3.3, 2.0]];
    let map = mapped_by(&room, &route, ROVER_CAMERA_M, ROVER_TILT_DEG, intrinsics());
    let robot = [3.3, 2.0];
    let grid = rover_grid(&map, robot);
    let overlay = BevOverlay {
        agent: Pose2 {
            x_m: robot[0],
            y_m: robot[1],
            yaw_rad: 0.0,
        },
        trajectory: &route,
        waypoints: &[],
    };
    let bev = render_bev(grid.columns(), &overlay, &BevConfig::default());
    let decode = DecodeConfig::ground();
    assert_eq!(decode.d_max_m, ROVER_D_MAX_M);
    let inputs = DecodeInputs {
        map: &map,
        grid: &grid,
        bev: &bev.transform,
        ego: &[],
        robot: Point3::new(robot[0], robot[1], 0.0),
    };
    let params = rover_params();
    let mut rng = Rng(11);
    let (mut ok, mut through_door) = (0, 0);
    for _ in 0..300 {
        let mv = Move {
            view: ViewRef::Bev,
            u: rng.uniform(0.0, 1000.0),
            v: rng.uniform(0.0, 1000.0),
        };
        let Ok(w) = decode_move(&inputs, &mv, &decode) else {
            continue;
        };
        let r = validate_goto(&map, None, &params, [robot[0], robot[1], 0.0], w.target_m);
        assert!(
            r.is_ok(),
            "decoded {mv:?} to {:?}, which the robot refuses: {}",
            w.target_m,
            r.unwrap_err()
        );
        ok += 1;
        if w.target_m[0] > 4.1 {
            through_door += 1;
        }
    }
    assert!(ok > 10, "{ok} decoded, {through_door} through the door");
}
