//! Action decoding (paper Sec. IV-C, "Spatial Action Decoding"): a move `(view, u, v)` becomes
//! a validated waypoint or a typed error, never an unchecked point.
//!
//! 1. Aim: for an ego view, the pixel at `(u, v)` gives a ray from the keyframe's camera
//!    (`world_from_camera`, intrinsics) that is cast into the map; for the BEV, `(u, v)` gives
//!    world `(x, y)` through the [`BevTransform`] and the column's surface height.
//! 2. A point aimed farther than `d_max + snap_radius_m` from the robot is refused as too far
//!    at once (no snap could bring it within reach). Snap to the nearest cell a goal may be on
//!    within `snap_radius_m`
//!    ([`NavGrid::nearest_goal`]: traversable floor; a drone: its flight band observed free and
//!    clear; a rover's floor grid: a navigable surface observed under it). An ego
//!    ray that hits a wall or an object's side first backs off along the ray by the robot's
//!    radius, so the snap stays on the camera's side.
//! 3. Validate: horizontal distance from the robot `≤ d_max`, inside the geofence if there is
//!    one, and reachable by A* with clearance from the robot's own cell (on a grid that follows
//!    the robot's validation, a drone's or a rover's: the robot's own search,
//!    [`NavGrid::astar_from_robot`], so the robot accepts what is sent).
//!
//! Error texts are worded to be sent back to the model.

use gta_proto::map::VoxelMap;
use gta_proto::map::traverse::ColumnState;
use gta_proto::wire;
use nalgebra::{Isometry3, Point3};

use crate::answer::{Move, ViewRef};
use crate::columns::ColumnClass;
use crate::nav::{Blocked, Cell, NavGrid};
use crate::render::{BevTransform, PinholeCamera};

/// A horizontal polygon with a height range.
#[derive(Debug, Clone, PartialEq)]
pub struct Geofence {
    /// Corners in order, world `(x, y)`, metres.
    pub polygon_xy: Vec<[f64; 2]>,
    /// Lowest allowed z, metres.
    pub z_min_m: f64,
    /// Highest allowed z, metres.
    pub z_max_m: f64,
}

impl Geofence {
    /// Whether `p` is inside (even-odd rule; on an edge counts as either).
    pub fn contains(&self, p: [f64; 3]) -> bool {
        if !(self.z_min_m..=self.z_max_m).contains(&p[2]) {
            return false;
        }
        let poly = &self.polygon_xy;
        let mut inside = false;
        let mut j = poly.len().wrapping_sub(1);
        for i in 0..poly.len() {
            let (a, b) = (poly[i], poly[j]);
            if (a[1] > p[1]) != (b[1] > p[1])
                && p[0] < (b[0] - a[0]) * (p[1] - a[1]) / (b[1] - a[1]) + a[0]
            {
                inside = !inside;
            }
            j = i;
        }
        inside
    }
}

/// Limits of decoding.
#[derive(Debug, Clone, PartialEq)]
pub struct DecodeConfig {
    /// Largest horizontal distance from the robot to the waypoint, metres.
    pub d_max_m: f64,
    /// How far from the aimed point a floor cell may be, metres.
    pub snap_radius_m: f64,
    /// How far from the robot its own cell may be searched (it may stand inside the
    /// clearance band), metres.
    pub start_snap_radius_m: f64,
    /// Longest ego-view ray, metres.
    pub max_ray_m: f64,
    /// Backoff along an ego ray that hit a non-floor surface, metres (the robot radius).
    pub backoff_m: f64,
    /// Waypoint height above the floor (0 for a ground robot, the cruise height of a drone),
    /// metres.
    pub target_height_m: f64,
    /// The geofence, if any.
    pub geofence: Option<Geofence>,
    /// A drone: the world z it flies at (the onboard `motion.flight_height_m`), metres. The
    /// step then plans on a drone-aware grid ([`NavGrid::from_flight`]) and the waypoint is at
    /// this height. `None` for a ground robot.
    pub flight_height_m: Option<f64>,
    /// A move shorter than this, aimed further away, is refused ([`DecodeError::NoProgress`]),
    /// metres: the nearest reachable floor is where the robot already stands.
    pub min_move_m: f64,
}

impl DecodeConfig {
    /// A ground robot (DESIGN §5: `d_max` = 3 m).
    pub fn ground() -> Self {
        Self {
            d_max_m: 3.0,
            snap_radius_m: 0.75,
            start_snap_radius_m: 0.5,
            max_ray_m: 10.0,
            backoff_m: 0.2,
            target_height_m: 0.0,
            geofence: None,
            flight_height_m: None,
            min_move_m: 0.25,
        }
    }

    /// A drone (DESIGN §5: `d_max` = 5 m), flying 1 m above the floor.
    pub fn drone() -> Self {
        Self {
            d_max_m: 5.0,
            // the onboard default flight height (`motion.flight_height_m`)
            target_height_m: 1.2,
            flight_height_m: Some(1.2),
            ..Self::ground()
        }
    }
}

/// The camera of one ego view.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EgoCamera {
    /// Its view id (0..=3).
    pub view_id: u8,
    /// The keyframe it shows.
    pub keyframe_id: u64,
    /// Camera pose of the keyframe.
    pub world_from_camera: Isometry3<f64>,
    /// Its intrinsics.
    pub camera: PinholeCamera,
}

/// What decoding looks at.
#[derive(Debug, Clone, Copy)]
pub struct DecodeInputs<'a> {
    /// The mirrored map.
    pub map: &'a VoxelMap,
    /// Its traversability grid for this step.
    pub grid: &'a NavGrid,
    /// The transform of the BEV the model saw.
    pub bev: &'a BevTransform,
    /// The ego views the model saw.
    pub ego: &'a [EgoCamera],
    /// The robot's position (on or above its floor), metres.
    pub robot: Point3<f64>,
}

/// A validated waypoint. Only [`decode_move`] makes one (the type cannot be built outside this
/// crate), so a `GoTo` from [`Waypoint::to_goto`] always went through the checks.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub struct Waypoint {
    /// The goal, world metres (floor height plus the target height).
    pub target_m: [f64; 3],
    /// The view the move referred to.
    pub view: ViewRef,
    /// Where the move pointed before snapping (ray hit or BEV surface point).
    pub aimed_m: [f64; 3],
    /// Horizontal distance from the aimed point to the target, metres.
    pub snap_m: f64,
    /// Horizontal distance from the robot to the target, metres.
    pub distance_m: f64,
    /// Length of the planned path, metres.
    pub path_length_m: f64,
    /// The planned path's cells, world points on the floor.
    pub path: Vec<[f64; 3]>,
}

impl Waypoint {
    /// The `GoTo` command for this waypoint.
    pub fn to_goto(&self, command_id: u64, speed_mps: f64) -> wire::GoTo {
        wire::GoTo {
            command_id,
            target_m: Some(wire::Vec3 {
                x: self.target_m[0],
                y: self.target_m[1],
                z: self.target_m[2],
            }),
            yaw_rad: None,
            speed_mps,
        }
    }
}

/// Why a move cannot be executed. The texts go back to the model.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DecodeError {
    /// The move names an ego view that was not shown.
    #[error("view {view} was not among the images of this step")]
    NoSuchView {
        /// The view.
        view: ViewRef,
    },
    /// The ego ray meets nothing known.
    #[error(
        "the point (u={u:.0}, v={v:.0}) of view {view} shows nothing the map knows within {range_m:.0} m (sky, an opening, or unmapped space); pick a point on the floor"
    )]
    NothingHit {
        /// The view.
        view: ViewRef,
        /// Its u.
        u: f64,
        /// Its v.
        v: f64,
        /// Ray length, metres.
        range_m: f64,
    },
    /// The BEV point lies in unknown space.
    #[error(
        "the point (u={u:.0}, v={v:.0}) of the bird's-eye view is in unknown (never observed) space; pick a point on observed floor"
    )]
    UnknownSpace {
        /// Its u.
        u: f64,
        /// Its v.
        v: f64,
    },
    /// No traversable floor near the aimed point.
    #[error(
        "there is no floor the robot can stand on within {radius_m:.2} m of the point (u={u:.0}, v={v:.0}) of view {view} (it is {what}); pick a point on open floor"
    )]
    NoFloorNearby {
        /// The view.
        view: ViewRef,
        /// Its u.
        u: f64,
        /// Its v.
        v: f64,
        /// Search radius, metres.
        radius_m: f64,
        /// What is there.
        what: &'static str,
    },
    /// Too far from the robot.
    #[error(
        "the point (u={u:.0}, v={v:.0}) of view {view} is {distance_m:.1} m away; a move may go at most {d_max_m:.1} m"
    )]
    TooFar {
        /// The view.
        view: ViewRef,
        /// Its u.
        u: f64,
        /// Its v.
        v: f64,
        /// Its distance, metres.
        distance_m: f64,
        /// The limit, metres.
        d_max_m: f64,
    },
    /// Aimed away from the robot, but the nearest floor a move can reach near it is where the
    /// robot stands: a move there goes nowhere.
    #[error(
        "the point (u={u:.0}, v={v:.0}) of view {view} is {aimed_m:.1} m away, but the nearest floor a move can reach near it is only {reach_m:.2} m from you (what lies beyond is an obstacle or not observed): pick another point"
    )]
    NoProgress {
        /// The view.
        view: ViewRef,
        /// Its u.
        u: f64,
        /// Its v.
        v: f64,
        /// How far the aimed point is, metres.
        aimed_m: f64,
        /// How far the reachable floor is, metres.
        reach_m: f64,
    },
    /// Outside the geofence.
    #[error("the point (u={u:.0}, v={v:.0}) of view {view} lies outside the allowed area")]
    OutsideGeofence {
        /// The view.
        view: ViewRef,
        /// Its u.
        u: f64,
        /// Its v.
        v: f64,
    },
    /// The robot's own cell is not on traversable floor.
    #[error(
        "the robot's own position is not on mapped, traversable floor, so no path can be planned"
    )]
    RobotOffGrid,
    /// No path with clearance.
    #[error(
        "the point (u={u:.0}, v={v:.0}) of view {view} cannot be reached from where you are without passing obstacles or unknown space{detail}"
    )]
    Unreachable {
        /// The view.
        view: ViewRef,
        /// Its u.
        u: f64,
        /// Its v.
        v: f64,
        /// Where the way is blocked and by what (`"; the way is blocked by … at (u, v) of the
        /// bird's-eye view, … m from you"`), or empty.
        detail: String,
    },
}

/// [`DecodeError::Unreachable`], saying where the way is blocked (in the BEV's grid, which
/// every model sees) when the search knows.
fn unreachable(
    inputs: &DecodeInputs<'_>,
    view: ViewRef,
    u: f64,
    v: f64,
    blocked: Option<Blocked>,
) -> DecodeError {
    let detail = blocked.map_or_else(String::new, |b| {
        let [x, y, _] = inputs.grid.point(b.beyond);
        let [bu, bv] = inputs.bev.world_to_uv(x, y);
        let from_robot = (x - inputs.robot.x).hypot(y - inputs.robot.y);
        format!(
            "; the way is blocked by {} at (u={:.0}, v={:.0}) of the bird's-eye view, {:.1} m \
             from you",
            b.blockage.describe(),
            bu.clamp(0.0, 1000.0),
            bv.clamp(0.0, 1000.0),
            from_robot
        )
    });
    DecodeError::Unreachable { view, u, v, detail }
}

fn describe(class: ColumnClass) -> &'static str {
    match class {
        ColumnClass::Unknown => "unknown space",
        ColumnClass::Floor => "floor too close to obstacles",
        ColumnClass::Obstacle => "on or inside an obstacle",
        ColumnClass::Below => "below the robot's floor",
        ColumnClass::Void => "open space with no floor seen",
    }
}

/// Decodes and validates `mv` (see the module docs).
pub fn decode_move(
    inputs: &DecodeInputs<'_>,
    mv: &Move,
    config: &DecodeConfig,
) -> Result<Waypoint, DecodeError> {
    let (view, u, v) = (mv.view, mv.u, mv.v);
    let (aimed, snap_from) = match view {
        ViewRef::Bev => {
            let [x, y] = inputs.bev.uv_to_world(u, v);
            let col = inputs.grid.columns().at(x, y);
            // A drone may aim where the floor was not seen but its flight band was.
            let band_seen = inputs
                .grid
                .flight_state_at(x, y)
                .is_some_and(|st| st != ColumnState::Unknown);
            if col.class == ColumnClass::Unknown && !band_seen {
                return Err(DecodeError::UnknownSpace { u, v });
            }
            let z = if col.height_m.is_finite() {
                f64::from(col.height_m)
            } else {
                inputs.grid.columns().params.floor_z_m
            };
            ([x, y, z], [x, y])
        }
        ViewRef::Ego(id) => {
            let cam = inputs
                .ego
                .iter()
                .find(|c| c.view_id == id)
                .ok_or(DecodeError::NoSuchView { view })?;
            let [px, py] =
                crate::views::uv_to_pixel(u, v, cam.camera.width_px, cam.camera.height_px);
            let dir = (cam.world_from_camera.rotation * cam.camera.ray(px, py)).normalize();
            let o = cam.world_from_camera.translation.vector;
            let hit = inputs
                .map
                .ray_cast([o.x, o.y, o.z], [dir.x, dir.y, dir.z], config.max_ray_m)
                .ok_or(DecodeError::NothingHit {
                    view,
                    u,
                    v,
                    range_m: config.max_ray_m,
                })?;
            let mut from = [hit.point[0], hit.point[1]];
            if hit.normal[2] < 0.7 {
                let h = dir.x.hypot(dir.y);
                if h > 1e-9 {
                    from[0] -= dir.x / h * config.backoff_m;
                    from[1] -= dir.y / h * config.backoff_m;
                }
            }
            (hit.point, from)
        }
    };
    let r = inputs.robot;
    // Aimed so far that no point it snaps to is within reach: too far, whatever lies there (a
    // step's grid is classified only as far as its moves reach, `nav::reach_for_moves`).
    let snap_from_m = (snap_from[0] - r.x).hypot(snap_from[1] - r.y);
    if snap_from_m > config.d_max_m + config.snap_radius_m {
        return Err(DecodeError::TooFar {
            view,
            u,
            v,
            distance_m: snap_from_m,
            d_max_m: config.d_max_m,
        });
    }
    let goal = inputs
        .grid
        .nearest_goal(snap_from[0], snap_from[1], config.snap_radius_m)
        .ok_or_else(|| DecodeError::NoFloorNearby {
            view,
            u,
            v,
            radius_m: config.snap_radius_m,
            what: describe(inputs.grid.columns().at(aimed[0], aimed[1]).class),
        })?;
    let floor = inputs.grid.point(goal);
    let target = match inputs.grid.flight_band() {
        Some(band) => [floor[0], floor[1], band.flight_height_m],
        None => [floor[0], floor[1], floor[2] + config.target_height_m],
    };
    let distance_m = (target[0] - r.x).hypot(target[1] - r.y);
    let aimed_m = (aimed[0] - r.x).hypot(aimed[1] - r.y);
    if distance_m < config.min_move_m && aimed_m > config.min_move_m {
        return Err(DecodeError::NoProgress {
            view,
            u,
            v,
            aimed_m,
            reach_m: distance_m,
        });
    }
    if distance_m > config.d_max_m {
        return Err(DecodeError::TooFar {
            view,
            u,
            v,
            distance_m,
            d_max_m: config.d_max_m,
        });
    }
    if let Some(fence) = &config.geofence
        && !fence.contains(target)
    {
        return Err(DecodeError::OutsideGeofence { view, u, v });
    }
    let cells = if inputs.grid.follows_robot() {
        // The robot's own search: from its cell, within its box.
        if inputs.grid.columns().cell_of(r.x, r.y).is_none() {
            return Err(DecodeError::RobotOffGrid);
        }
        let path = inputs
            .grid
            .astar_from_robot([r.x, r.y], goal, config.d_max_m);
        let Some(cells) = path else {
            let blocked = inputs
                .grid
                .blocked_from_robot([r.x, r.y], goal, config.d_max_m);
            return Err(unreachable(inputs, view, u, v, blocked));
        };
        cells
    } else {
        let start: Cell = inputs
            .grid
            .nearest_traversable(r.x, r.y, config.start_snap_radius_m)
            .ok_or(DecodeError::RobotOffGrid)?;
        let Some(cells) = inputs.grid.astar(start, goal) else {
            let blocked = inputs.grid.blocked(start, goal);
            return Err(unreachable(inputs, view, u, v, blocked));
        };
        cells
    };
    Ok(Waypoint {
        target_m: target,
        view,
        aimed_m: aimed,
        snap_m: (floor[0] - aimed[0]).hypot(floor[1] - aimed[1]),
        distance_m,
        path_length_m: inputs.grid.path_length_m(&cells),
        path: cells.into_iter().map(|c| inputs.grid.point(c)).collect(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::columns::{ColumnGrid, ColumnParams};
    use crate::nav::NavConfig;
    use crate::render::{BevConfig, BevOverlay, Pose2, camera_looking_along, render_bev};
    use crate::synth::{Room, closet, default_params};

    struct Scene {
        map: VoxelMap,
        grid: NavGrid,
        bev: BevTransform,
        ego: Vec<EgoCamera>,
    }

    fn scene() -> Scene {
        let map = Room::with_table().build(default_params()).unwrap();
        let nav = NavConfig::default();
        let grid = NavGrid::from_map(&map, 0.0, &nav);
        let columns = ColumnGrid::from_map(&map, ColumnParams::for_robot(0.0, nav.robot_height_m));
        let overlay = BevOverlay {
            agent: Pose2 {
                x_m: 2.0,
                y_m: 1.0,
                yaw_rad: 0.0,
            },
            trajectory: &[],
            waypoints: &[],
        };
        let bev = render_bev(&columns, &overlay, &BevConfig::default()).transform;
        let ego = vec![EgoCamera {
            view_id: 0,
            keyframe_id: 7,
            // At (2, 1), 1 m up, facing +x, 30° down.
            world_from_camera: camera_looking_along(
                Point3::new(2.0, 1.0, 1.0),
                0.0,
                std::f64::consts::FRAC_PI_6,
            ),
            camera: PinholeCamera::d435_scaled(640, 480),
        }];
        Scene {
            map,
            grid,
            bev,
            ego,
        }
    }

    fn inputs(s: &Scene) -> DecodeInputs<'_> {
        DecodeInputs {
            map: &s.map,
            grid: &s.grid,
            bev: &s.bev,
            ego: &s.ego,
            robot: Point3::new(2.0, 1.0, 0.3),
        }
    }

    fn bev_move(s: &Scene, x: f64, y: f64) -> Move {
        let [u, v] = s.bev.world_to_uv(x, y);
        Move {
            view: ViewRef::Bev,
            u,
            v,
        }
    }

    #[test]
    fn bev_point_on_open_floor_decodes_to_itself() {
        let s = scene();
        let w = decode_move(
            &inputs(&s),
            &bev_move(&s, 3.0, 3.0),
            &DecodeConfig::ground(),
        )
        .unwrap();
        assert!(
            (w.target_m[0] - 3.0).abs() < 0.05 && (w.target_m[1] - 3.0).abs() < 0.05,
            "{w:?}"
        );
        assert!(w.target_m[2].abs() < 0.01);
        assert!(w.snap_m < 0.05);
        assert!(w.path_length_m >= w.distance_m - 1e-9);
        let goto = w.to_goto(9, 0.5);
        assert_eq!(goto.command_id, 9);
        assert!((goto.target_m.unwrap().x - w.target_m[0]).abs() < 1e-12);
        // A drone flies above the same floor point, and may go further.
        let far = bev_move(&s, 5.0, 0.5);
        assert!(matches!(
            decode_move(&inputs(&s), &far, &DecodeConfig::ground()),
            Err(DecodeError::TooFar { .. })
        ));
        let w = decode_move(&inputs(&s), &far, &DecodeConfig::drone()).unwrap();
        assert!((w.target_m[2] - DecodeConfig::drone().target_height_m).abs() < 0.01);
    }

    #[test]
    fn bev_point_on_the_table_snaps_beside_it() {
        let s = scene();
        let w = decode_move(
            &inputs(&s),
            &bev_move(&s, 3.5, 2.0),
            &DecodeConfig::ground(),
        )
        .unwrap();
        assert!(w.target_m[0] < 3.4 - 0.15, "{w:?}");
        assert!((w.aimed_m[2] - 0.75).abs() < 0.02, "{w:?}");
        // The table's centre is further than the snap radius from any free floor.
        let e = decode_move(
            &inputs(&s),
            &bev_move(&s, 4.0, 2.0),
            &DecodeConfig {
                snap_radius_m: 0.3,
                ..DecodeConfig::ground()
            },
        )
        .unwrap_err();
        assert!(
            matches!(
                e,
                DecodeError::NoFloorNearby {
                    what: "on or inside an obstacle",
                    ..
                }
            ),
            "{e}"
        );
        assert!(
            e.to_string().contains("no floor the robot can stand on"),
            "{e}"
        );
    }

    /// Benchmark episode 902 (drone): beyond a doorway the flight band was unobserved, every
    /// aimed point snapped back to where the robot hovered, and 30 steps "reached" a point 2 cm
    /// away. Such a move is refused, saying so.
    #[test]
    fn a_move_that_snaps_back_onto_the_robot_is_refused_as_no_progress() {
        let s = scene();
        let config = DecodeConfig::ground();
        let aim = bev_move(&s, 3.5, 2.0);
        let w = decode_move(&inputs(&s), &aim, &config).unwrap();
        // Now standing where that move ended, aim at the table again.
        let there = DecodeInputs {
            robot: Point3::new(w.target_m[0], w.target_m[1], 0.3),
            ..inputs(&s)
        };
        let e = decode_move(&there, &aim, &config).unwrap_err();
        let DecodeError::NoProgress {
            aimed_m, reach_m, ..
        } = e
        else {
            panic!("{e}");
        };
        assert!(aimed_m > 0.25 && reach_m < 0.25, "{e}");
        assert!(e.to_string().contains("pick another point"), "{e}");
        // A point really close by, aimed as close, is an ordinary short move.
        let near = bev_move(&s, w.target_m[0] - 0.1, w.target_m[1]);
        assert!(decode_move(&there, &near, &config).is_ok());
    }

    #[test]
    fn bev_point_in_unknown_space_is_refused() {
        let s = scene();
        let e =
            decode_move(&inputs(&s), &bev_move(&s, 5.8, 3.6), &DecodeConfig::drone()).unwrap_err();
        assert!(matches!(e, DecodeError::UnknownSpace { .. }), "{e}");
    }

    #[test]
    fn ego_pixel_ray_lands_on_the_floor_where_the_camera_looks() {
        let s = scene();
        // The image centre: 30° down from 1 m up hits the floor 1/tan(30°) = 1.73 m ahead.
        let mv = Move {
            view: ViewRef::Ego(0),
            u: 500.0,
            v: 500.0,
        };
        let w = decode_move(&inputs(&s), &mv, &DecodeConfig::ground()).unwrap();
        assert!((w.aimed_m[0] - (2.0 + 1.732)).abs() < 0.02, "{w:?}");
        assert!(
            (w.aimed_m[1] - 1.0).abs() < 0.02 && w.aimed_m[2].abs() < 0.01,
            "{w:?}"
        );
        assert!(w.snap_m < 0.05);
        // Left half of the image is +y (the camera's x axis points to -y when facing +x).
        let left = Move { u: 200.0, ..mv };
        let w = decode_move(&inputs(&s), &left, &DecodeConfig::ground()).unwrap();
        assert!(w.aimed_m[1] > 1.2, "{w:?}");
        // View 3 was not shown; the top of the image looks at the far wall, too far away.
        let e = decode_move(
            &inputs(&s),
            &Move {
                view: ViewRef::Ego(3),
                ..mv
            },
            &DecodeConfig::ground(),
        );
        assert_eq!(
            e,
            Err(DecodeError::NoSuchView {
                view: ViewRef::Ego(3)
            })
        );
        let top = Move { v: 0.0, ..mv };
        let e = decode_move(&inputs(&s), &top, &DecodeConfig::ground()).unwrap_err();
        assert!(matches!(e, DecodeError::TooFar { .. }), "{e}");
    }

    #[test]
    fn ego_decoding_agrees_with_the_imagined_render_pixel_for_pixel() {
        use crate::render::{ImaginedConfig, render_imagined};
        use crate::synth::TABLE_COLOR;
        let s = scene();
        let cam = PinholeCamera::d435_scaled(64, 48);
        let pose = camera_looking_along(Point3::new(2.0, 2.0, 1.2), 0.0, 0.4);
        let view = render_imagined(&s.map, &pose, &cam, &ImaginedConfig::default());
        let ego = [EgoCamera {
            view_id: 2,
            keyframe_id: 1,
            world_from_camera: pose,
            camera: cam,
        }];
        let mut inputs = inputs(&s);
        inputs.ego = &ego;
        inputs.robot = Point3::new(2.0, 2.0, 0.3);
        let config = DecodeConfig {
            d_max_m: 10.0,
            snap_radius_m: 1.5,
            ..DecodeConfig::ground()
        };
        let mut table_pixels = 0;
        for py in (0..48).step_by(3) {
            for px in (0..64).step_by(3) {
                let c = view.image.get(px, py).unwrap();
                // Table pixels are blue-dominant (shaded TABLE_COLOR); the room is not.
                let is_table = c[2] > c[0] + 40 && c[2] <= TABLE_COLOR[2];
                let mv = Move {
                    view: ViewRef::Ego(2),
                    u: (px as f64 + 0.5) / 64.0 * 1000.0,
                    v: (py as f64 + 0.5) / 48.0 * 1000.0,
                };
                let Ok(w) = decode_move(&inputs, &mv, &config) else {
                    continue;
                };
                let a = w.aimed_m;
                let on_table =
                    (3.39..=4.61).contains(&a[0]) && (1.59..=2.41).contains(&a[1]) && a[2] > 0.0;
                assert_eq!(is_table, on_table, "pixel ({px}, {py}) {c:?} aimed {a:?}");
                table_pixels += usize::from(is_table);
            }
        }
        assert!(table_pixels > 10, "{table_pixels}");
    }

    #[test]
    fn geofence_and_unreachable_targets_are_refused() {
        let s = scene();
        let fence = Geofence {
            polygon_xy: vec![[0.0, 0.0], [2.5, 0.0], [2.5, 4.0], [0.0, 4.0]],
            z_min_m: -1.0,
            z_max_m: 3.0,
        };
        assert!(fence.contains([1.0, 1.0, 0.0]));
        assert!(!fence.contains([3.0, 1.0, 0.0]));
        assert!(!fence.contains([1.0, 1.0, 5.0]));
        let config = DecodeConfig {
            geofence: Some(fence),
            ..DecodeConfig::ground()
        };
        let e = decode_move(&inputs(&s), &bev_move(&s, 3.0, 2.0), &config).unwrap_err();
        assert!(matches!(e, DecodeError::OutsideGeofence { .. }), "{e}");
        assert!(decode_move(&inputs(&s), &bev_move(&s, 1.5, 2.0), &config).is_ok());
        // A robot standing in unknown space has no start cell.
        let mut off = inputs(&s);
        off.robot = Point3::new(5.8, 3.6, 0.3);
        let e = decode_move(&off, &bev_move(&s, 4.5, 3.3), &DecodeConfig::ground()).unwrap_err();
        assert_eq!(e, DecodeError::RobotOffGrid);
        // The floor of a closed closet is there but cannot be reached.
        let mut room = Room::with_table();
        room.boxes.extend(closet(0.4, 1.6, 0.1));
        let map = room.build(default_params()).unwrap();
        let grid = NavGrid::from_map(&map, 0.0, &NavConfig::default());
        let mut closed = inputs(&s);
        closed.map = &map;
        closed.grid = &grid;
        let e = decode_move(&closed, &bev_move(&s, 1.0, 1.0), &DecodeConfig::ground()).unwrap_err();
        assert!(matches!(e, DecodeError::Unreachable { .. }), "{e}");
        assert!(e.to_string().contains("cannot be reached"), "{e}");
        // and says what is in the way: the closet's wall, between the robot and the goal
        assert!(
            e.to_string()
                .contains("the way is blocked by an obstacle at (u="),
            "{e}"
        );
    }
}
