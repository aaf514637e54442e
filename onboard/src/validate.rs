//! `GoTo` validation on the robot's own TSDF: a target is accepted only if it is inside the
//! geofence, within `d_max`, on a navigable surface, and reachable with clearance. Otherwise it
//! is refused with a typed [`Rejection`] whose text goes into the `CommandAck`.
//!
//! The checks, in order:
//! 1. the target is finite;
//! 2. it is inside the geofence (the drone's flight point also under the ceiling);
//! 3. its horizontal distance from the robot is at most `d_max`;
//! 4. it is on a navigable surface. Rover: the top surface under the target, searched down from
//!    `body_height_m` above the current floor, is within `max_floor_step_m` of the current floor
//!    (the robot's z), and nothing occupied is in the body's height band above it. Drone: the
//!    flight point `(x, y, flight_height_m)` and the band `±clearance` around it are observed
//!    free space;
//! 5. nothing occupied is within the clearance (robot radius + margin) of it, horizontally;
//! 6. a path exists: A* on a 2D grid of voxel-sized cells over the bounding box of robot and
//!    target grown by `d_max`, 8-connected without cutting corners, where a cell is passable if
//!    its column is free as in 4 (rover floor / drone flight band), farther than the clearance
//!    from every obstacle column, and inside the geofence; unknown columns are not passable but
//!    do not grow. The robot's own cell is always passable (it is there). Columns are classified
//!    when the search first reaches them, so a direct path reads little of the map; the search is
//!    bounded by a number of expanded cells.
//!
//! The column classification of 4 and 6 is [`gta_proto::map::traverse`], shared with the
//! server's planning grid, so that what the server plans to is what the robot accepts.
//!
//! The result is the goal point for the local planner (rover: on the floor; drone: at flight
//! height) and the grid path to it. While the robot follows a path, [`path_obstacle_distance`]
//! gives the safety supervisor its obstacle input on the growing map.

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use gta_proto::map::VoxelMap;
use gta_proto::map::traverse::{self, ColumnState, FlightBand, FloorBand};
use gta_proto::wire::{AckReason, CommandAck};
use thiserror::Error;

use crate::config::{Config, VehicleKind};
use crate::geofence::{Geofence, Violation};

/// Why a target was refused. The display text is the `CommandAck` reason text.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum Rejection {
    /// A coordinate is NaN or infinite.
    #[error("target {target_m:?} is not a finite point")]
    NotFinite {
        /// The target.
        target_m: [f64; 3],
    },
    /// Outside the geofence or above its ceiling.
    #[error("target ({:.2}, {:.2}, {:.2}) is {}", target_m[0], target_m[1], target_m[2], match violation { Violation::Outside => "outside the geofence", Violation::TooHigh => "above the geofence ceiling" })]
    OutsideGeofence {
        /// The point checked.
        target_m: [f64; 3],
        /// How it breaks the fence.
        violation: Violation,
    },
    /// Farther than `d_max`.
    #[error("target is {distance_m:.2} m away, beyond d_max = {d_max_m:.2} m")]
    TooFar {
        /// Horizontal distance from the robot.
        distance_m: f64,
        /// The limit.
        d_max_m: f64,
    },
    /// The map knows no surface under the target (rover), or not the space there (drone).
    #[error("the local map has not observed {what} at ({x:.2}, {y:.2})")]
    Unknown {
        /// What is missing ("a floor", "the flight height").
        what: &'static str,
        /// Target x.
        x: f64,
        /// Target y.
        y: f64,
    },
    /// The surface under the target is not the floor the rover is on.
    #[error(
        "the surface at the target is {height_change_m:+.2} m from the current floor (a step of at most {max_step_m:.2} m is navigable)"
    )]
    NotFloor {
        /// Target surface height minus current floor height.
        height_change_m: f64,
        /// The limit.
        max_step_m: f64,
    },
    /// Something occupied is at the target or too close to it.
    #[error("target is within {clearance_m:.2} m of an obstacle")]
    NoClearance {
        /// The clearance.
        clearance_m: f64,
    },
    /// No path with clearance.
    #[error("no path with {clearance_m:.2} m clearance to the target in the local map{}", if *search_limit { " (search limit reached)" } else { "" })]
    Unreachable {
        /// The clearance.
        clearance_m: f64,
        /// Whether the search stopped at its limit rather than running out of cells.
        search_limit: bool,
    },
}

impl Rejection {
    /// The wire reason.
    pub fn ack_reason(&self) -> AckReason {
        match self {
            Self::NotFinite { .. } => AckReason::Invalid,
            Self::OutsideGeofence { .. } => AckReason::OutsideGeofence,
            Self::TooFar { .. } | Self::Unreachable { .. } => AckReason::Unreachable,
            Self::Unknown { .. } | Self::NotFloor { .. } | Self::NoClearance { .. } => {
                AckReason::Unsafe
            }
        }
    }

    /// The refusal as a `CommandAck`.
    pub fn to_ack(&self, command_id: u64) -> CommandAck {
        CommandAck {
            command_id,
            accepted: false,
            reason: self.ack_reason().into(),
            reason_text: self.to_string(),
        }
    }
}

/// Settings of the validation.
#[derive(Debug, Clone, PartialEq)]
pub struct Params {
    /// The vehicle.
    pub kind: VehicleKind,
    /// Farthest target, horizontal metres.
    pub d_max_m: f64,
    /// Robot radius + margin, metres.
    pub clearance_m: f64,
    /// The robot's own radius, metres: within the clearance of where it is, a path may pass
    /// closer to obstacles than the clearance but never closer than this (it leaves the margin
    /// it already stands in).
    pub robot_radius_m: f64,
    /// Rover: the height band above the floor the body needs free, metres.
    pub body_height_m: f64,
    /// Rover: largest navigable height change of the floor, metres.
    pub max_floor_step_m: f64,
    /// Drone: world z the drone flies at, metres.
    pub flight_height_m: f64,
    /// Most cells the path search expands.
    pub max_expansions: usize,
    /// Unobserved columns within this of the robot count as free (at least the clearance: the
    /// robot fills that space; a rover's camera may not see the floor farther out either).
    pub start_free_radius_m: f64,
}

impl Params {
    /// The settings from a config.
    pub fn from_config(config: &Config) -> Self {
        Self {
            kind: config.robot.kind,
            d_max_m: config.motion.d_max_m(config.robot.kind),
            clearance_m: config.motion.clearance_m(),
            robot_radius_m: config.motion.robot_radius_m,
            body_height_m: config.motion.robot_height_m,
            max_floor_step_m: config.motion.max_floor_step_m,
            flight_height_m: config.motion.flight_height_m,
            max_expansions: 400_000,
            start_free_radius_m: config.motion.start_free_radius_m(),
        }
    }
}

/// An accepted target.
#[derive(Debug, Clone, PartialEq)]
pub struct Validated {
    /// Where the local planner drives to: rover on the floor, drone at flight height.
    pub goal_m: [f64; 3],
    /// The grid path from the robot's cell to the goal's cell, cell centres at the goal's z.
    pub path_m: Vec<[f64; 3]>,
    /// Its length, metres.
    pub path_length_m: f64,
}

/// What a column of the grid holds (the shared rule's classes).
type Column = ColumnState;

/// Validates `target_m` for a robot at `position_m` on `map`.
pub fn validate_goto(
    map: &VoxelMap,
    geofence: Option<&Geofence>,
    params: &Params,
    position_m: [f64; 3],
    target_m: [f64; 3],
) -> Result<Validated, Rejection> {
    if !target_m.iter().chain(&position_m).all(|v| v.is_finite()) {
        return Err(Rejection::NotFinite { target_m });
    }
    let [x, y, _] = target_m;
    let floor_z = position_m[2];
    let goal_z = match params.kind {
        VehicleKind::Rover => floor_z,
        VehicleKind::Drone => params.flight_height_m,
    };
    let checked = match params.kind {
        VehicleKind::Rover => target_m,
        VehicleKind::Drone => [x, y, goal_z],
    };
    if let Some(violation) = geofence.and_then(|g| g.violation(checked)) {
        return Err(Rejection::OutsideGeofence {
            target_m: checked,
            violation,
        });
    }
    let distance_m = (x - position_m[0]).hypot(y - position_m[1]);
    if distance_m > params.d_max_m {
        return Err(Rejection::TooFar {
            distance_m,
            d_max_m: params.d_max_m,
        });
    }

    let probe = Probe {
        map,
        params,
        floor_z,
    };
    let mut goal_m = [x, y, goal_z];
    match params.kind {
        VehicleKind::Rover => {
            let Some(surface) = map.top_surface_height(x, y, floor_z + params.body_height_m) else {
                return Err(Rejection::Unknown {
                    what: "a floor",
                    x,
                    y,
                });
            };
            let dh = surface - floor_z;
            if dh.abs() > params.max_floor_step_m {
                return Err(Rejection::NotFloor {
                    height_change_m: dh,
                    max_step_m: params.max_floor_step_m,
                });
            }
            goal_m[2] = surface;
        }
        VehicleKind::Drone => {
            if probe.column(x, y) == Column::Unknown {
                return Err(Rejection::Unknown {
                    what: "the flight height",
                    x,
                    y,
                });
            }
        }
    }

    let mut grid = Grid::new(&probe, geofence, position_m, target_m);
    let goal_cell = grid.cell_of(x, y);
    let start_cell = grid.cell_of(position_m[0], position_m[1]);
    match (goal_cell, start_cell) {
        (Some(g), Some(s)) => {
            if grid.column(g) == Column::Obstacle || grid.near_obstacle(g) {
                return Err(Rejection::NoClearance {
                    clearance_m: params.clearance_m,
                });
            }
            let (cells, search_limit) = grid.a_star(s, g, params.max_expansions);
            let Some(cells) = cells else {
                return Err(Rejection::Unreachable {
                    clearance_m: params.clearance_m,
                    search_limit,
                });
            };
            let mut path_m: Vec<[f64; 3]> = cells
                .iter()
                .map(|&c| {
                    let (cx, cy) = grid.center(c);
                    [cx, cy, goal_m[2]]
                })
                .collect();
            // The ends are the robot and the goal themselves.
            if let Some(first) = path_m.first_mut() {
                *first = [position_m[0], position_m[1], goal_m[2]];
            }
            if let Some(last) = path_m.last_mut() {
                *last = goal_m;
            }
            let path_length_m = path_m
                .windows(2)
                .map(|w| (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]))
                .sum();
            Ok(Validated {
                goal_m,
                path_m,
                path_length_m,
            })
        }
        // Cannot happen: the grid covers both points. Refuse rather than guess.
        _ => Err(Rejection::Unreachable {
            clearance_m: params.clearance_m,
            search_limit: false,
        }),
    }
}

/// The safety supervisor's obstacle input: the distance along `path_m` from the robot at
/// `position_m` to the first point whose column is an obstacle for this vehicle (rover:
/// something occupied in the body's band above the floor, or no floor; drone: something occupied
/// in the flight band), sampled every voxel. `None` when the remaining path is clear or empty.
/// The path's part behind the robot (before the path point nearest to it) is skipped. Unknown
/// columns do not count: a path validated on the map runs through known space.
pub fn path_obstacle_distance(
    map: &VoxelMap,
    params: &Params,
    position_m: [f64; 3],
    path_m: &[[f64; 3]],
) -> Option<f64> {
    let probe = Probe {
        map,
        params,
        floor_z: position_m[2],
    };
    let nearest = path_m
        .iter()
        .enumerate()
        .map(|(i, p)| (i, (p[0] - position_m[0]).hypot(p[1] - position_m[1])))
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(i, _)| i)?;
    let step = probe.voxel_m();
    let mut along = 0.0;
    let mut from = [position_m[0], position_m[1]];
    for p in &path_m[nearest..] {
        let to = [p[0], p[1]];
        let len = (to[0] - from[0]).hypot(to[1] - from[1]);
        let n = (len / step).ceil().max(1.0) as usize;
        for k in 1..=n {
            let s = k as f64 / n as f64;
            let x = from[0] + (to[0] - from[0]) * s;
            let y = from[1] + (to[1] - from[1]) * s;
            if probe.column(x, y) == Column::Obstacle {
                return Some(along + len * s);
            }
        }
        along += len;
        from = to;
    }
    None
}

/// Column queries against the map.
struct Probe<'a> {
    map: &'a VoxelMap,
    params: &'a Params,
    floor_z: f64,
}

impl Probe<'_> {
    fn voxel_m(&self) -> f64 {
        f64::from(self.map.params().voxel_size_m)
    }

    /// What the column at `(x, y)` holds for this vehicle: the shared rule of
    /// [`gta_proto::map::traverse`] (the server's drone grid uses the same).
    fn column(&self, x: f64, y: f64) -> Column {
        match self.params.kind {
            VehicleKind::Rover => traverse::floor_column(
                self.map,
                x,
                y,
                &FloorBand {
                    floor_z_m: self.floor_z,
                    max_step_m: self.params.max_floor_step_m,
                    body_height_m: self.params.body_height_m,
                },
            ),
            VehicleKind::Drone => traverse::flight_column(
                self.map,
                x,
                y,
                &FlightBand {
                    flight_height_m: self.params.flight_height_m,
                    clearance_m: self.params.clearance_m,
                },
            ),
        }
    }
}

/// The search grid: one cell per voxel column, each classified when the search first needs it
/// (a direct path looks at a small part of the box).
struct Grid<'a> {
    probe: &'a Probe<'a>,
    geofence: Option<&'a Geofence>,
    x0: f64,
    y0: f64,
    cell_m: f64,
    nx: usize,
    ny: usize,
    column: Vec<Option<Column>>,
    near_obstacle: Vec<Option<bool>>,
    /// Per cell: an obstacle column lies within the robot's own radius.
    touching_obstacle: Vec<Option<bool>>,
    /// Cell offsets within the clearance (a disk).
    disk: Vec<(isize, isize)>,
    /// Cell offsets within the robot's own radius.
    body_disk: Vec<(isize, isize)>,
    /// Where the robot is: unseen columns within the start-free radius of it are free (the
    /// robot is there; its camera does not see the space it occupies, nor a rover's floor
    /// right around it).
    start_xy: [f64; 2],
}

impl<'a> Grid<'a> {
    fn new(
        probe: &'a Probe<'a>,
        geofence: Option<&'a Geofence>,
        start: [f64; 3],
        goal: [f64; 3],
    ) -> Self {
        let cell_m = probe.voxel_m();
        let margin = probe.params.d_max_m.max(1.0);
        // Align to voxel columns so each cell is one column.
        let x0 = ((start[0].min(goal[0]) - margin) / cell_m).floor() * cell_m;
        let y0 = ((start[1].min(goal[1]) - margin) / cell_m).floor() * cell_m;
        let nx = (((start[0].max(goal[0]) + margin) - x0) / cell_m).ceil() as usize + 1;
        let ny = (((start[1].max(goal[1]) + margin) - y0) / cell_m).ceil() as usize + 1;
        let disk = traverse::clearance_disk(probe.params.clearance_m, cell_m);
        let body_disk = traverse::clearance_disk(
            probe.params.robot_radius_m.min(probe.params.clearance_m),
            cell_m,
        );
        Self {
            start_xy: [start[0], start[1]],
            probe,
            geofence,
            x0,
            y0,
            cell_m,
            nx,
            ny,
            column: vec![None; nx * ny],
            near_obstacle: vec![None; nx * ny],
            touching_obstacle: vec![None; nx * ny],
            disk,
            body_disk,
        }
    }

    /// What column `c` holds.
    fn column(&mut self, c: usize) -> Column {
        if let Some(col) = self.column[c] {
            return col;
        }
        let (x, y) = self.center(c);
        let mut col = self.probe.column(x, y);
        if col == Column::Unknown
            && (x - self.start_xy[0]).hypot(y - self.start_xy[1])
                <= self.probe.params.start_free_radius_m
        {
            col = Column::Free;
        }
        self.column[c] = Some(col);
        col
    }

    /// Whether an obstacle column of the grid is within the clearance of cell `c`.
    fn near_obstacle(&mut self, c: usize) -> bool {
        self.obstacle_within(c, false)
    }

    /// Whether an obstacle column of the grid is within the robot's own radius of cell `c`.
    fn touching_obstacle(&mut self, c: usize) -> bool {
        self.obstacle_within(c, true)
    }

    /// Whether an obstacle column lies within the clearance disk (`body`: the robot's own
    /// radius) of cell `c`; each answer is worked out once.
    fn obstacle_within(&mut self, c: usize, body: bool) -> bool {
        let cached = if body {
            self.touching_obstacle[c]
        } else {
            self.near_obstacle[c]
        };
        if let Some(near) = cached {
            return near;
        }
        let (i, j) = ((c % self.nx) as isize, (c / self.nx) as isize);
        let n = if body {
            self.body_disk.len()
        } else {
            self.disk.len()
        };
        let mut near = false;
        for k in 0..n {
            let (di, dj) = if body {
                self.body_disk[k]
            } else {
                self.disk[k]
            };
            let (ii, jj) = (i + di, j + dj);
            if ii >= 0
                && jj >= 0
                && (ii as usize) < self.nx
                && (jj as usize) < self.ny
                && self.column(jj as usize * self.nx + ii as usize) == Column::Obstacle
            {
                near = true;
                break;
            }
        }
        if body {
            self.touching_obstacle[c] = Some(near);
        } else {
            self.near_obstacle[c] = Some(near);
        }
        near
    }

    fn center(&self, c: usize) -> (f64, f64) {
        let (i, j) = (c % self.nx, c / self.nx);
        (
            self.x0 + (i as f64 + 0.5) * self.cell_m,
            self.y0 + (j as f64 + 0.5) * self.cell_m,
        )
    }

    fn cell_of(&self, x: f64, y: f64) -> Option<usize> {
        let i = ((x - self.x0) / self.cell_m).floor();
        let j = ((y - self.y0) / self.cell_m).floor();
        (i >= 0.0 && j >= 0.0 && (i as usize) < self.nx && (j as usize) < self.ny)
            .then(|| j as usize * self.nx + i as usize)
    }

    /// A cell a path may pass: inside the fence, free, and with the clearance from every
    /// obstacle; within the clearance of where the robot is, the robot's own radius is enough
    /// (the shared rule of [`traverse`]: it may leave the margin it stands in).
    fn passable(&mut self, c: usize) -> bool {
        let (x, y) = self.center(c);
        if !(self.geofence.is_none_or(|g| g.contains_xy(x, y)) && self.column(c) == Column::Free) {
            return false;
        }
        if !self.near_obstacle(c) {
            return true;
        }
        let escaping =
            (x - self.start_xy[0]).hypot(y - self.start_xy[1]) <= self.probe.params.clearance_m;
        escaping && !self.touching_obstacle(c)
    }

    /// The cells from `start` to `goal`, and whether the search hit its limit.
    fn a_star(
        &mut self,
        start: usize,
        goal: usize,
        max_expansions: usize,
    ) -> (Option<Vec<usize>>, bool) {
        const STRAIGHT: u64 = 1000;
        const DIAGONAL: u64 = 1414;
        let nx = self.nx;
        let (gi, gj) = ((goal % nx) as i64, (goal / nx) as i64);
        let h = move |c: usize| {
            let dx = ((c % nx) as i64 - gi).unsigned_abs();
            let dy = ((c / nx) as i64 - gj).unsigned_abs();
            let (lo, hi) = (dx.min(dy), dx.max(dy));
            DIAGONAL * lo + STRAIGHT * (hi - lo)
        };
        let n = self.nx * self.ny;
        let mut cost = vec![u64::MAX; n];
        let mut parent = vec![usize::MAX; n];
        let mut closed = vec![false; n];
        let mut open = BinaryHeap::new();
        cost[start] = 0;
        open.push(Reverse((h(start), start)));
        let mut expanded = 0usize;
        while let Some(Reverse((_, c))) = open.pop() {
            if closed[c] {
                continue;
            }
            if c == goal {
                let mut path = vec![goal];
                let mut at = goal;
                while at != start {
                    at = parent[at];
                    path.push(at);
                }
                path.reverse();
                return (Some(path), false);
            }
            closed[c] = true;
            expanded += 1;
            if expanded > max_expansions {
                return (None, true);
            }
            let (i, j) = ((c % self.nx) as isize, (c / self.nx) as isize);
            for (di, dj) in [
                (1, 0),
                (-1, 0),
                (0, 1),
                (0, -1),
                (1, 1),
                (1, -1),
                (-1, 1),
                (-1, -1),
            ] {
                let (ii, jj) = (i + di, j + dj);
                if ii < 0 || jj < 0 || ii as usize >= self.nx || jj as usize >= self.ny {
                    continue;
                }
                let nc = jj as usize * self.nx + ii as usize;
                if closed[nc] || !self.passable(nc) {
                    continue;
                }
                let step = if di != 0 && dj != 0 {
                    // No corner cutting: both orthogonal neighbours must be passable.
                    let a = j as usize * self.nx + ii as usize;
                    let b = jj as usize * self.nx + i as usize;
                    if !(self.passable(a) || a == start) || !(self.passable(b) || b == start) {
                        continue;
                    }
                    DIAGONAL
                } else {
                    STRAIGHT
                };
                let new_cost = cost[c] + step;
                if new_cost < cost[nc] {
                    cost[nc] = new_cost;
                    parent[nc] = c;
                    open.push(Reverse((new_cost + h(nc), nc)));
                }
            }
        }
        (None, false)
    }
}

#[cfg(test)]
mod tests;
