//! The traversability grid of the mirrored map, A* on it, and counterfactual rollouts.
//!
//! A cell (one voxel column) is traversable when its column is floor ([`ColumnClass::Floor`]:
//! a surface within a step of the robot's floor and nothing else below the cut, which sits at
//! robot height plus a margin) and no known non-floor column (obstacle, drop, void) lies within
//! the robot's radius. Unknown columns are never traversable, and do not inflate (else every
//! frontier would be unreachable). A* is 8-connected with integer costs (10 straight, 14
//! diagonal), never cuts a corner, and breaks ties in a fixed order, so paths are deterministic.
//!
//! A drone's grid ([`NavGrid::from_flight`]) is drone-aware instead: a cell is traversable iff
//! the robot's own `GoTo` validation would pass through it, by the same rule
//! ([`gta_proto::map::traverse`]): its column is free in the flight band (the flight height ±
//! the clearance), no obstacle column in that band lies within the clearance, and unknown
//! columns within the clearance of where the drone is count as free (the robot's start disk). A
//! goal must moreover be observed free itself ([`NavGrid::goal_allowed`]), and the path search
//! from the drone ([`NavGrid::astar_from_robot`]) starts in the drone's own cell whatever it
//! holds and stays in the box the robot searches, as the robot's does.
//!
//! A ground robot's grid ([`NavGrid::from_floor`]) follows the robot's validation the same way,
//! with the floor rule of [`gta_proto::map::traverse::floor_column`]: the top surface under the
//! body height is within a step of the robot's floor and the body band above it was observed
//! free; obstacle columns (something in the body band, a step, a drop) block the clearance disk
//! around them; unknown columns within the clearance of the robot count as free. A goal must have
//! a navigable surface under it ([`NavGrid::goal_allowed`]), and paths are searched from the
//! robot's cell ([`NavGrid::astar_from_robot`]).
//!
//! Both follow the robot in one more way: within the clearance of where the robot is, a cell
//! kept clear only by the clearance is traversable when no obstacle lies within the robot's own
//! radius (`body_radius_m`), so a robot standing in the margin can leave it.
//!
//! Build the grid once per reasoning step ([`NavGrid::from_map`]) and run every decode and
//! rollout of that step on it.

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use gta_proto::map::traverse::{self, ColumnState, FlightBand, FloorBand};
use gta_proto::map::{BLOCK_SIDE, BlockCache, VoxelMap};
use rayon::prelude::*;

use crate::columns::{ColumnClass, ColumnGrid, ColumnParams};

/// The robot's shape and what it can climb.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NavConfig {
    /// Clearance radius, metres.
    pub robot_radius_m: f64,
    /// The robot's own radius (the clearance less its margin), metres: what a path keeps from
    /// obstacles within the clearance of where the robot is ([`NavGrid::from_flight`],
    /// [`NavGrid::from_floor`]).
    pub body_radius_m: f64,
    /// Height of the robot, metres (the column cut is this plus 0.3 m above the floor).
    pub robot_height_m: f64,
    /// Largest step up or down that is still floor, metres.
    pub step_m: f64,
    /// Unobserved cells within this distance of where the robot is or has been count as
    /// traversable in a floor grid ([`NavGrid::from_columns_occupied`]): a camera does not see
    /// the ground right under the robot. (A drone's grid, [`NavGrid::from_flight`], uses the
    /// robot's own start disk instead: the clearance around where it is.)
    pub occupied_radius_m: f64,
}

impl Default for NavConfig {
    fn default() -> Self {
        Self {
            robot_radius_m: 0.2,
            body_radius_m: 0.2,
            robot_height_m: 0.5,
            step_m: 0.1,
            occupied_radius_m: 0.4,
        }
    }
}

/// Traversable cells over a [`ColumnGrid`].
#[derive(Debug, Clone)]
pub struct NavGrid {
    columns: ColumnGrid,
    free: Vec<bool>,
    /// Per cell: free before the clearance was taken around obstacles (what [`NavGrid::blocked`]
    /// tells a gap kept clear from the obstacle itself by).
    open: Vec<bool>,
    /// Per cell: free with the full clearance (`free` less the robot's way out of the margin
    /// it stands in): where a goal may be.
    clear: Vec<bool>,
    /// A drone's grid: its band and the flight-band class of every cell.
    flight: Option<Flight>,
    /// A ground robot's grid following its validation: its floor band and where a goal may be.
    floor: Option<Floor>,
}

/// What a ground robot's grid ([`NavGrid::from_floor`]) knows beyond the floor columns.
#[derive(Debug, Clone)]
struct Floor {
    band: FloorBand,
    /// The floor class of each cell, as the map has it (before the start disk).
    states: Vec<ColumnState>,
    /// Per cell: the robot's validation finds a navigable surface there (its column is free, or
    /// unknown within the start disk over a surface within a step of the floor).
    goal_ok: Vec<bool>,
}

/// What a drone-aware grid knows beyond the floor columns.
#[derive(Debug, Clone)]
struct Flight {
    band: FlightBand,
    /// The flight-band class of each cell, as the map has it (before the start disk).
    states: Vec<ColumnState>,
}

/// A ground robot's floor classes ([`traverse::floor_column`]) kept between steps, so that a
/// step classifies again only the columns whose voxels changed since the last (a mirror
/// applying deltas), and the columns its reach newly takes in. What it gives always equals
/// classifying afresh: a column reads the voxel columns beside it and the map's vertical
/// block bounds, so it is classified again when a block of its block column or of one beside
/// it changed; everything is when the floor band or the vertical bounds change, or the map is
/// older than what was kept.
#[derive(Debug, Clone, Default)]
pub struct FloorCache {
    kept: Option<KeptFloor>,
}

#[derive(Debug, Clone)]
struct KeptFloor {
    band: FloorBand,
    /// The map's block z bounds and version the classes were taken at.
    bounds_z: [i32; 2],
    version: u64,
    /// The columns' first global voxel index and size.
    origin: [i32; 2],
    nx: usize,
    ny: usize,
    /// Per column: its class, if taken and still valid.
    states: Vec<Option<ColumnState>>,
}

impl FloorCache {
    /// The floor class of every column of `columns` within `reach_m` of `position_xy` along
    /// both axes, on `map` with `band`; the others unknown. Exactly what classifying each
    /// column afresh gives.
    pub fn classify(
        &mut self,
        columns: &ColumnGrid,
        map: &VoxelMap,
        band: FloorBand,
        position_xy: [f64; 2],
        reach_m: f64,
    ) -> Vec<ColumnState> {
        let (nx, ny) = (columns.nx, columns.ny);
        let bounds_z = map.block_bounds().map_or([0, 0], |(lo, hi)| [lo.z, hi.z]);
        let origin = [columns.ix0, columns.iy0];
        let mut kept = match self.kept.take() {
            Some(k) if k.band == band && k.bounds_z == bounds_z && k.version <= map.version() => {
                k.invalidated(map).moved_to(origin, nx, ny)
            }
            _ => KeptFloor {
                band,
                bounds_z,
                version: map.version(),
                origin,
                nx,
                ny,
                states: vec![None; nx * ny],
            },
        };
        kept.version = map.version();
        let within = |i: usize, j: usize| {
            let [x, y] = columns.center(i, j);
            (x - position_xy[0]).abs() <= reach_m && (y - position_xy[1]).abs() <= reach_m
        };
        kept.states
            .par_chunks_mut(nx.max(1))
            .enumerate()
            .for_each(|(j, row)| {
                // Neighbouring columns of a row share their blocks.
                let mut cache = BlockCache::new(map);
                for (i, state) in row.iter_mut().enumerate() {
                    if state.is_none() && within(i, j) {
                        let [x, y] = columns.center(i, j);
                        *state = Some(traverse::floor_column_with(&mut cache, x, y, &band));
                    }
                }
            });
        let out = (0..ny)
            .flat_map(|j| (0..nx).map(move |i| (i, j)))
            .map(|(i, j)| match kept.states[j * nx + i] {
                Some(state) if within(i, j) => state,
                _ => ColumnState::Unknown,
            })
            .collect();
        self.kept = Some(kept);
        out
    }
}

impl KeptFloor {
    /// Forgets the columns that read a block changed since the classes were taken: those of
    /// its block column and one voxel column beyond each side.
    fn invalidated(mut self, map: &VoxelMap) -> Self {
        let side = BLOCK_SIDE as i32;
        for slot in 0..map.block_count() {
            if map.changed_in(slot).is_none_or(|v| v <= self.version) {
                continue;
            }
            let Some(key) = map.key_at(slot) else {
                continue;
            };
            let range = |b: i32, origin: i32, n: usize| {
                let lo = (b * side - 1 - origin).max(0);
                let hi = (b * side + side - origin).min(n as i32 - 1);
                lo..=hi
            };
            for j in range(key.y, self.origin[1], self.ny) {
                for i in range(key.x, self.origin[0], self.nx) {
                    self.states[j as usize * self.nx + i as usize] = None;
                }
            }
        }
        self
    }

    /// The same classes over columns starting at global voxel `origin`, `nx` × `ny` (the map
    /// grew); columns new to it are not classified.
    fn moved_to(self, origin: [i32; 2], nx: usize, ny: usize) -> Self {
        if origin == self.origin && nx == self.nx && ny == self.ny {
            return self;
        }
        let mut states = vec![None; nx * ny];
        for j in 0..self.ny {
            for i in 0..self.nx {
                let (gi, gj) = (self.origin[0] + i as i32, self.origin[1] + j as i32);
                let (a, b) = (gi - origin[0], gj - origin[1]);
                if a >= 0 && b >= 0 && (a as usize) < nx && (b as usize) < ny {
                    states[b as usize * nx + a as usize] = self.states[j * self.nx + i];
                }
            }
        }
        Self {
            origin,
            nx,
            ny,
            states,
            ..self
        }
    }
}

/// A grid cell `(i, j)` (`i` along x).
pub type Cell = (usize, usize);

/// Why a path search found no path ([`NavGrid::blocked_from_robot`], [`NavGrid::blocked`]): the
/// reachable cell nearest the goal, and what the next cell from there towards the goal holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Blocked {
    /// The reachable cell nearest the goal.
    pub reached: Cell,
    /// The cell beyond it, towards the goal.
    pub beyond: Cell,
    /// What that cell is.
    pub blockage: Blockage,
}

/// How far past a cell kept clear [`NavGrid::blocked`] looks for what it is kept clear of.
const CLEARANCE_LOOK_CELLS: usize = 12;

/// What stops a path ([`Blocked`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Blockage {
    /// Space the map has not observed.
    Unknown,
    /// An obstacle (or, for a ground robot, a step or a drop).
    Obstacle,
    /// Free space too close to an obstacle for the robot's clearance.
    Clearance,
    /// The edge of the area one move may search (the robot's box) or of the map.
    Limit,
}

impl Blockage {
    /// In words, for the model.
    pub fn describe(self) -> &'static str {
        match self {
            Self::Unknown => "unknown (never observed) space",
            Self::Obstacle => "an obstacle",
            Self::Clearance => "a gap narrower than the robot's clearance",
            Self::Limit => "the limit of one move",
        }
    }
}

impl NavGrid {
    /// The grid of `map` for a robot standing on the floor at `floor_z_m`.
    pub fn from_map(map: &VoxelMap, floor_z_m: f64, config: &NavConfig) -> Self {
        let params = ColumnParams {
            step_m: config.step_m,
            ..ColumnParams::for_robot(floor_z_m, config.robot_height_m)
        };
        Self::from_columns(ColumnGrid::from_map(map, params), config.robot_radius_m)
    }

    /// The grid over already computed columns (the BEV's, when the parameters agree).
    pub fn from_columns(columns: ColumnGrid, robot_radius_m: f64) -> Self {
        Self::from_columns_occupied(columns, robot_radius_m, &[], 0.0)
    }

    /// [`NavGrid::from_columns`], where the cells within `occupied_radius_m` of each of
    /// `occupied` (world x, y: where the robot is and has been) count as floor when the map saw
    /// no floor there (`Unknown`, or `Void`: free space over ground never seen): the robot has
    /// stood or flown there, and a camera does not see the ground right under the robot (a
    /// drone's forward camera first sees the floor some way ahead). Observed obstacles and
    /// drops below the floor stay blocking.
    pub fn from_columns_occupied(
        columns: ColumnGrid,
        robot_radius_m: f64,
        occupied: &[[f64; 2]],
        occupied_radius_m: f64,
    ) -> Self {
        let (nx, ny) = (columns.nx, columns.ny);
        let mut been = vec![false; nx * ny];
        let ro = (occupied_radius_m / columns.cell_m).max(0.0);
        let roi = ro.ceil() as i64;
        for p in occupied {
            let ci = (p[0] / columns.cell_m).floor() as i64 - i64::from(columns.ix0);
            let cj = (p[1] / columns.cell_m).floor() as i64 - i64::from(columns.iy0);
            for dj in -roi..=roi {
                for di in -roi..=roi {
                    let (a, b) = (ci + di, cj + dj);
                    if ((di * di + dj * dj) as f64) <= ro * ro
                        && a >= 0
                        && b >= 0
                        && (a as usize) < nx
                        && (b as usize) < ny
                    {
                        been[b as usize * nx + a as usize] = true;
                    }
                }
            }
        }
        let mut free = vec![false; nx * ny];
        for j in 0..ny {
            for i in 0..nx {
                free[j * nx + i] = columns.cell(i, j).is_some_and(|c| {
                    c.class == ColumnClass::Floor
                        || (been[j * nx + i]
                            && matches!(c.class, ColumnClass::Unknown | ColumnClass::Void))
                });
            }
        }
        let r = (robot_radius_m / columns.cell_m).max(0.0);
        let ri = r.ceil() as i64;
        let mut disk = Vec::new();
        for dj in -ri..=ri {
            for di in -ri..=ri {
                if ((di * di + dj * dj) as f64) <= r * r {
                    disk.push((di, dj));
                }
            }
        }
        let mut inflated = free.clone();
        for j in 0..ny {
            for i in 0..nx {
                let blocking = columns.cell(i, j).is_some_and(|c| match c.class {
                    ColumnClass::Obstacle | ColumnClass::Below => true,
                    ColumnClass::Void => !been[j * nx + i],
                    _ => false,
                });
                if !blocking {
                    continue;
                }
                for &(di, dj) in &disk {
                    let (a, b) = (i as i64 + di, j as i64 + dj);
                    if a >= 0 && b >= 0 && (a as usize) < nx && (b as usize) < ny {
                        inflated[b as usize * nx + a as usize] = false;
                    }
                }
            }
        }
        Self {
            columns,
            clear: inflated.clone(),
            free: inflated,
            open: free,
            flight: None,
            floor: None,
        }
    }

    /// A drone's grid over `columns` (which give the cells and the floor the BEV shows): a cell
    /// is traversable iff the robot at `position_xy` would pass through it in its `GoTo`
    /// validation with `band` (see the module docs).
    pub fn from_flight(
        columns: ColumnGrid,
        map: &VoxelMap,
        band: FlightBand,
        robot_radius_m: f64,
        position_xy: [f64; 2],
    ) -> Self {
        let (nx, ny) = (columns.nx, columns.ny);
        let states: Vec<ColumnState> = (0..ny)
            .into_par_iter()
            .flat_map_iter(|j| {
                let columns = &columns;
                // Neighbouring columns of a row share their blocks.
                let mut cache = BlockCache::new(map);
                (0..nx).map(move |i| {
                    let [x, y] = columns.center(i, j);
                    traverse::flight_column_with(&mut cache, x, y, &band)
                })
            })
            .collect();
        let mut free = vec![false; nx * ny];
        for j in 0..ny {
            for i in 0..nx {
                let k = j * nx + i;
                let [x, y] = columns.center(i, j);
                free[k] = match states[k] {
                    ColumnState::Free => true,
                    ColumnState::Obstacle => false,
                    // The robot is there; its camera does not see the space it is in.
                    ColumnState::Unknown => {
                        (x - position_xy[0]).hypot(y - position_xy[1]) <= band.clearance_m
                    }
                };
            }
        }
        let (inflated, clear) = inflate_escaping(
            &free,
            &states,
            &columns,
            band.clearance_m,
            robot_radius_m,
            position_xy,
        );
        Self {
            columns,
            free: inflated,
            open: free,
            clear,
            flight: Some(Flight { band, states }),
            floor: None,
        }
    }

    /// A ground robot's grid over `columns` (which give the cells and the BEV's floor): a cell is
    /// traversable iff the robot at `position_xy` would pass through it in its `GoTo` validation
    /// with `band` (its own z as the floor), `clearance_m` (robot radius + margin) and
    /// `start_free_radius_m` (unobserved floor within this of the robot counts as free: the
    /// camera's blind zone, at least the clearance); see the module docs.
    pub fn from_floor(
        columns: ColumnGrid,
        map: &VoxelMap,
        band: FloorBand,
        clearance_m: f64,
        robot_radius_m: f64,
        start_free_radius_m: f64,
        position_xy: [f64; 2],
    ) -> Self {
        Self::from_floor_within(
            columns,
            map,
            band,
            clearance_m,
            robot_radius_m,
            start_free_radius_m,
            position_xy,
            f64::INFINITY,
        )
    }

    /// [`NavGrid::from_floor`] with only the columns within `reach_m` of `position_xy` along
    /// both axes classified; the others are left unknown without sampling the map (classifying
    /// a column costs a band scan and a walk down the column; a whole 20 m × 20 m map took
    /// about 100 ms). A step's decoding and rollouts look no farther than twice the move limit
    /// plus the snap radius and the clearance (see [`reach_for_moves`]), so within that the
    /// grid is the same.
    #[allow(clippy::too_many_arguments)] // from_floor's, and the reach
    pub fn from_floor_within(
        columns: ColumnGrid,
        map: &VoxelMap,
        band: FloorBand,
        clearance_m: f64,
        robot_radius_m: f64,
        start_free_radius_m: f64,
        position_xy: [f64; 2],
        reach_m: f64,
    ) -> Self {
        let states = FloorCache::default().classify(&columns, map, band, position_xy, reach_m);
        Self::from_floor_states(
            columns,
            map,
            band,
            states,
            clearance_m,
            robot_radius_m,
            start_free_radius_m,
            position_xy,
        )
    }

    /// [`NavGrid::from_floor_within`] with the floor classes of `columns` already taken
    /// ([`FloorCache::classify`]).
    #[allow(clippy::too_many_arguments)] // from_floor's, and the classes
    pub fn from_floor_states(
        columns: ColumnGrid,
        map: &VoxelMap,
        band: FloorBand,
        states: Vec<ColumnState>,
        clearance_m: f64,
        robot_radius_m: f64,
        start_free_radius_m: f64,
        position_xy: [f64; 2],
    ) -> Self {
        let start_free_radius_m = start_free_radius_m.max(clearance_m);
        let (nx, ny) = (columns.nx, columns.ny);
        assert_eq!(states.len(), nx * ny, "one floor class per column");
        let mut free = vec![false; nx * ny];
        let mut goal_ok = vec![false; nx * ny];
        for j in 0..ny {
            for i in 0..nx {
                let k = j * nx + i;
                let [x, y] = columns.center(i, j);
                (free[k], goal_ok[k]) = match states[k] {
                    ColumnState::Free => (true, true),
                    ColumnState::Obstacle => (false, false),
                    // The robot is there; its camera does not see the ground it stands on. A
                    // goal there still needs a surface (the robot checks the target's floor).
                    ColumnState::Unknown => {
                        let (dx, dy) = (x - position_xy[0], y - position_xy[1]);
                        let near = dx.abs() <= start_free_radius_m
                            && dy.abs() <= start_free_radius_m
                            && dx.hypot(dy) <= start_free_radius_m;
                        let surface = near
                            && map
                                .top_surface_height(x, y, band.floor_z_m + band.body_height_m)
                                .is_some_and(|h| (h - band.floor_z_m).abs() <= band.max_step_m);
                        (near, surface)
                    }
                };
            }
        }
        let (inflated, clear) = inflate_escaping(
            &free,
            &states,
            &columns,
            clearance_m,
            robot_radius_m,
            position_xy,
        );
        Self {
            columns,
            free: inflated,
            open: free,
            clear,
            flight: None,
            floor: Some(Floor {
                band,
                states,
                goal_ok,
            }),
        }
    }

    /// The floor band of a ground robot's grid built by [`NavGrid::from_floor`]; `None`
    /// otherwise.
    pub fn floor_band(&self) -> Option<&FloorBand> {
        self.floor.as_ref().map(|f| &f.band)
    }

    /// Whether this grid follows the robot's own `GoTo` validation ([`NavGrid::from_flight`],
    /// [`NavGrid::from_floor`]): paths are then planned by [`NavGrid::astar_from_robot`].
    pub fn follows_robot(&self) -> bool {
        self.flight.is_some() || self.floor.is_some()
    }

    /// The flight band of a drone's grid ([`NavGrid::from_flight`]); `None` for a floor grid.
    pub fn flight_band(&self) -> Option<&FlightBand> {
        self.flight.as_ref().map(|f| &f.band)
    }

    /// The flight-band class of the column under world `(x, y)` in a drone's grid, as the map
    /// has it; `None` for a floor grid. Unknown outside the grid.
    pub fn flight_state_at(&self, x: f64, y: f64) -> Option<ColumnState> {
        let f = self.flight.as_ref()?;
        Some(
            self.columns
                .cell_of(x, y)
                .map_or(ColumnState::Unknown, |(i, j)| {
                    f.states[j * self.columns.nx + i]
                }),
        )
    }

    /// Whether a goal may be on cell `c`: it is traversable with the full clearance and, in a
    /// drone's grid, its flight
    /// band was observed free (the robot refuses a target whose flight height it has not seen,
    /// even beside it); in a ground robot's [`NavGrid::from_floor`] grid, a surface within a
    /// step of the floor was observed under it.
    pub fn goal_allowed(&self, c: Cell) -> bool {
        let k = c.1 * self.columns.nx + c.0;
        self.traversable(c)
            && self.clear[k]
            && self
                .flight
                .as_ref()
                .is_none_or(|f| f.states[k] == ColumnState::Free)
            && self.floor.as_ref().is_none_or(|f| f.goal_ok[k])
    }

    /// The cell a goal may be on ([`NavGrid::goal_allowed`]) nearest to world `(x, y)` within
    /// `radius_m` (ties as [`NavGrid::nearest_traversable`]).
    pub fn nearest_goal(&self, x: f64, y: f64, radius_m: f64) -> Option<Cell> {
        self.nearest_where(x, y, radius_m, |c| self.goal_allowed(c))
    }

    /// The columns under the grid.
    pub fn columns(&self) -> &ColumnGrid {
        &self.columns
    }

    /// Whether cell `c` is traversable.
    pub fn traversable(&self, c: Cell) -> bool {
        c.0 < self.columns.nx && c.1 < self.columns.ny && self.free[c.1 * self.columns.nx + c.0]
    }

    /// World `(x, y, z)` of cell `c`: its centre on the column's surface (a drone's grid: at
    /// the flight height).
    pub fn point(&self, c: Cell) -> [f64; 3] {
        let [x, y] = self.columns.center(c.0, c.1);
        if let Some(f) = &self.flight {
            return [x, y, f.band.flight_height_m];
        }
        // A cell with no surface seen (traversable because the robot has been there) is at the
        // floor's height.
        let z = self
            .columns
            .cell(c.0, c.1)
            .map(|col| f64::from(col.height_m))
            .filter(|z| z.is_finite())
            .unwrap_or(self.columns.params.floor_z_m);
        [x, y, z]
    }

    /// The traversable cell nearest to world `(x, y)` within `radius_m` (ties: lower `j`, then
    /// lower `i`).
    pub fn nearest_traversable(&self, x: f64, y: f64, radius_m: f64) -> Option<Cell> {
        self.nearest_where(x, y, radius_m, |c| self.traversable(c))
    }

    fn nearest_where(
        &self,
        x: f64,
        y: f64,
        radius_m: f64,
        ok: impl Fn(Cell) -> bool,
    ) -> Option<Cell> {
        let s = self.columns.cell_m;
        let ci = (x / s).floor() - f64::from(self.columns.ix0);
        let cj = (y / s).floor() - f64::from(self.columns.iy0);
        if !(ci.is_finite() && cj.is_finite()) {
            return None;
        }
        let r = (radius_m / s).ceil() as i64;
        let (ci, cj) = (ci as i64, cj as i64);
        let mut best: Option<(f64, Cell)> = None;
        for j in (cj - r).max(0)..=(cj + r).min(self.columns.ny as i64 - 1) {
            for i in (ci - r).max(0)..=(ci + r).min(self.columns.nx as i64 - 1) {
                let c = (i as usize, j as usize);
                if !ok(c) {
                    continue;
                }
                let [px, py] = self.columns.center(c.0, c.1);
                let d2 = (px - x).powi(2) + (py - y).powi(2);
                if d2 <= radius_m * radius_m && best.is_none_or(|(bd, _)| d2 < bd) {
                    best = Some((d2, c));
                }
            }
        }
        best.map(|(_, c)| c)
    }

    /// The shortest traversable path from `start` to `goal` (both included), or `None`.
    pub fn astar(&self, start: Cell, goal: Cell) -> Option<Vec<Cell>> {
        if !(self.traversable(start) && self.traversable(goal)) {
            return None;
        }
        self.search(start, goal, None).ok()
    }

    /// The robot's own search, as its `GoTo` validation runs it: from the cell of world
    /// `robot_xy`, which counts as passable whatever it holds (the robot is there, possibly
    /// inside the clearance band), to `goal`, over the cells of the box around both grown by
    /// `margin_m` on every side (the robot's `d_max`, at least 1 m). `None` when the robot is
    /// off the grid, `goal` is not traversable or no path exists.
    pub fn astar_from_robot(
        &self,
        robot_xy: [f64; 2],
        goal: Cell,
        margin_m: f64,
    ) -> Option<Vec<Cell>> {
        let start = self.columns.cell_of(robot_xy[0], robot_xy[1])?;
        if !self.traversable(goal) {
            return None;
        }
        let bounds = self.robot_box(robot_xy, goal, margin_m);
        self.search(start, goal, Some(bounds)).ok()
    }

    /// The box [`NavGrid::astar_from_robot`] searches: around the robot and `goal`, grown by
    /// `margin_m` (at least 1 m), in cells of this grid (`[i_min, j_min, i_max, j_max]`).
    fn robot_box(&self, robot_xy: [f64; 2], goal: Cell, margin_m: f64) -> [i64; 4] {
        // The robot's box, in global voxel columns, as cells of this grid.
        let s = self.columns.cell_m;
        let margin = margin_m.max(1.0);
        let [gx, gy] = self.columns.center(goal.0, goal.1);
        let lo = |a: f64, b: f64| ((a.min(b) - margin) / s).floor();
        let (x0, y0) = (lo(robot_xy[0], gx), lo(robot_xy[1], gy));
        let n = |a: f64, b: f64, o: f64| (((a.max(b) + margin) - o * s) / s).ceil() + 1.0;
        let (nx, ny) = (n(robot_xy[0], gx, x0), n(robot_xy[1], gy, y0));
        let i0 = x0 - f64::from(self.columns.ix0);
        let j0 = y0 - f64::from(self.columns.iy0);
        [i0, j0, i0 + nx - 1.0, j0 + ny - 1.0].map(|v| v as i64)
    }

    /// Why [`NavGrid::astar_from_robot`] finds no path, or `None` when it finds one (or the
    /// robot is off the grid, or `goal` is not traversable).
    pub fn blocked_from_robot(
        &self,
        robot_xy: [f64; 2],
        goal: Cell,
        margin_m: f64,
    ) -> Option<Blocked> {
        let start = self.columns.cell_of(robot_xy[0], robot_xy[1])?;
        if !self.traversable(goal) {
            return None;
        }
        let bounds = self.robot_box(robot_xy, goal, margin_m);
        let reached = self.search(start, goal, Some(bounds)).err()?;
        Some(self.blockage(start, reached, goal, Some(bounds)))
    }

    /// Why [`NavGrid::astar`] finds no path, or `None` when it finds one (or either end is not
    /// traversable).
    pub fn blocked(&self, start: Cell, goal: Cell) -> Option<Blocked> {
        if !(self.traversable(start) && self.traversable(goal)) {
            return None;
        }
        let reached = self.search(start, goal, None).err()?;
        Some(self.blockage(start, reached, goal, None))
    }

    /// What lies beyond `reached` (the reachable cell nearest `goal`) towards the goal.
    fn blockage(
        &self,
        start: Cell,
        reached: Cell,
        goal: Cell,
        bounds: Option<[i64; 4]>,
    ) -> Blocked {
        let step = |a: usize, b: usize| (b as i64 - a as i64).signum();
        let (di, dj) = (step(reached.0, goal.0), step(reached.1, goal.1));
        // the diagonal towards the goal first, then each axis
        let mut candidates = vec![(di, dj)];
        if di != 0 && dj != 0 {
            candidates.extend([(di, 0), (0, dj)]);
        }
        let inside = |a: i64, b: i64| {
            a >= 0
                && b >= 0
                && (a as usize) < self.columns.nx
                && (b as usize) < self.columns.ny
                && bounds
                    .is_none_or(|[i0, j0, i1, j1]| (i0..=i1).contains(&a) && (j0..=j1).contains(&b))
        };
        for (di, dj) in candidates {
            let (a, b) = (reached.0 as i64 + di, reached.1 as i64 + dj);
            if !inside(a, b) {
                return Blocked {
                    reached,
                    beyond: (a.max(0) as usize, b.max(0) as usize),
                    blockage: Blockage::Limit,
                };
            }
            let c = (a as usize, b as usize);
            if c != start && !self.traversable(c) {
                // Free space kept clear of something: name the something, when it is near.
                let mut far = (a, b);
                for _ in 0..CLEARANCE_LOOK_CELLS {
                    if self.class_of((far.0 as usize, far.1 as usize)) != Blockage::Clearance {
                        break;
                    }
                    let next = (far.0 + di, far.1 + dj);
                    if !inside(next.0, next.1) {
                        break;
                    }
                    far = next;
                }
                let far = (far.0 as usize, far.1 as usize);
                let (beyond, blockage) = match self.class_of(far) {
                    Blockage::Clearance => (c, Blockage::Clearance),
                    other => (far, other),
                };
                return Blocked {
                    reached,
                    beyond,
                    blockage,
                };
            }
        }
        // only a corner rule stopped it
        Blocked {
            reached,
            beyond: (
                (reached.0 as i64 + di) as usize,
                (reached.1 as i64 + dj) as usize,
            ),
            blockage: Blockage::Clearance,
        }
    }

    /// What a non-traversable cell holds.
    fn class_of(&self, c: Cell) -> Blockage {
        let k = c.1 * self.columns.nx + c.0;
        if self.open[k] {
            return Blockage::Clearance;
        }
        let state = self
            .flight
            .as_ref()
            .map(|f| f.states[k])
            .or_else(|| self.floor.as_ref().map(|f| f.states[k]));
        match state {
            Some(ColumnState::Unknown) => Blockage::Unknown,
            Some(ColumnState::Obstacle) => Blockage::Obstacle,
            Some(ColumnState::Free) => Blockage::Clearance,
            None => match self.columns.cell(c.0, c.1).map(|col| col.class) {
                Some(ColumnClass::Unknown) | None => Blockage::Unknown,
                Some(ColumnClass::Floor) => Blockage::Clearance,
                Some(_) => Blockage::Obstacle,
            },
        }
    }

    /// A* from `start` (passable by definition) to `goal` over traversable cells, inside
    /// `bounds` (`[i_min, j_min, i_max, j_max]`, inclusive) when given. With no path: the
    /// reached cell nearest the goal (by the heuristic; ties: the one reached first).
    fn search(&self, start: Cell, goal: Cell, bounds: Option<[i64; 4]>) -> Result<Vec<Cell>, Cell> {
        let nx = self.columns.nx;
        let idx = |c: Cell| c.1 * nx + c.0;
        let inside = |a: i64, b: i64| {
            bounds.is_none_or(|[i0, j0, i1, j1]| (i0..=i1).contains(&a) && (j0..=j1).contains(&b))
        };
        let passable = |c: Cell| c == start || self.traversable(c);
        let h = |c: Cell| -> u32 {
            let dx = c.0.abs_diff(goal.0) as u32;
            let dy = c.1.abs_diff(goal.1) as u32;
            10 * dx.max(dy) + 4 * dx.min(dy)
        };
        let n = self.free.len();
        let mut g = vec![u32::MAX; n];
        let mut parent = vec![usize::MAX; n];
        let mut closed = vec![false; n];
        let mut open = BinaryHeap::new();
        g[idx(start)] = 0;
        open.push(Reverse((h(start), 0u32, idx(start))));
        let mut nearest = (h(start), start);
        while let Some(Reverse((_, gc, i))) = open.pop() {
            if closed[i] {
                continue;
            }
            closed[i] = true;
            let c = (i % nx, i / nx);
            if h(c) < nearest.0 {
                nearest = (h(c), c);
            }
            if c == goal {
                let mut path = vec![c];
                let mut k = i;
                while parent[k] != usize::MAX {
                    k = parent[k];
                    path.push((k % nx, k / nx));
                }
                path.reverse();
                return Ok(path);
            }
            for (di, dj) in [
                (1i64, 0i64),
                (-1, 0),
                (0, 1),
                (0, -1),
                (1, 1),
                (1, -1),
                (-1, 1),
                (-1, -1),
            ] {
                let (a, b) = (c.0 as i64 + di, c.1 as i64 + dj);
                if a < 0 || b < 0 || !inside(a, b) {
                    continue;
                }
                let nb = (a as usize, b as usize);
                if !passable(nb) {
                    continue;
                }
                let diagonal = di != 0 && dj != 0;
                if diagonal && !(passable((a as usize, c.1)) && passable((c.0, b as usize))) {
                    continue;
                }
                let ng = gc + if diagonal { 14 } else { 10 };
                let k = idx(nb);
                if ng < g[k] {
                    g[k] = ng;
                    parent[k] = i;
                    open.push(Reverse((ng + h(nb), ng, k)));
                }
            }
        }
        Err(nearest.1)
    }

    /// Length of a cell path, metres.
    pub fn path_length_m(&self, path: &[Cell]) -> f64 {
        path.windows(2)
            .map(|w| {
                let a = self.columns.center(w[0].0, w[0].1);
                let b = self.columns.center(w[1].0, w[1].1);
                (a[0] - b[0]).hypot(a[1] - b[1])
            })
            .sum()
    }

    /// Fraction of the columns within `radius_m` of world `(x, y)` that are unknown (columns
    /// outside the grid count as unknown).
    pub fn unknown_fraction_around(&self, x: f64, y: f64, radius_m: f64) -> f64 {
        let s = self.columns.cell_m;
        let r = (radius_m / s).ceil() as i64;
        let (mut total, mut unknown) = (0usize, 0usize);
        for dj in -r..=r {
            for di in -r..=r {
                let px = x + di as f64 * s;
                let py = y + dj as f64 * s;
                if (px - x).powi(2) + (py - y).powi(2) > radius_m * radius_m {
                    continue;
                }
                total += 1;
                if self.columns.at(px, py).class == ColumnClass::Unknown {
                    unknown += 1;
                }
            }
        }
        if total == 0 {
            0.0
        } else {
            unknown as f64 / total as f64
        }
    }
}

/// Radius around a rollout's end over which unknown space is measured, metres.
pub const ROLLOUT_UNKNOWN_RADIUS_M: f64 = 1.5;
/// How far from the requested points a rollout looks for traversable cells, metres.
pub const ROLLOUT_SNAP_RADIUS_M: f64 = 0.75;

/// What going from one point to another would mean (a counterfactual rollout).
#[derive(Debug, Clone, PartialEq)]
pub struct Rollout {
    /// A traversable path exists.
    pub reachable: bool,
    /// Its length, metres (`None` when unreachable).
    pub path_length_m: Option<f64>,
    /// The path, world points on the floor, with collinear points dropped (empty when
    /// unreachable).
    pub path: Vec<[f64; 3]>,
    /// Where it ends: the traversable point nearest to the requested end (the requested end
    /// itself when there is none nearby).
    pub end: [f64; 3],
    /// Fraction of unknown columns within [`ROLLOUT_UNKNOWN_RADIUS_M`] of the end.
    pub unknown_fraction_around_end: f64,
    /// Floor height at the end minus floor height at the start, metres (0 if either is
    /// unknown).
    pub height_change_m: f64,
}

/// Rolls a move from `from` to `to` (world points) out on `grid`.
pub fn rollout(grid: &NavGrid, from: [f64; 3], to: [f64; 3]) -> Rollout {
    let start = grid.nearest_traversable(from[0], from[1], ROLLOUT_SNAP_RADIUS_M);
    let goal = grid.nearest_traversable(to[0], to[1], ROLLOUT_SNAP_RADIUS_M);
    let end = goal.map_or(to, |g| grid.point(g));
    let path = match (start, goal) {
        (Some(s), Some(g)) => grid.astar(s, g),
        _ => None,
    };
    let height_change_m = match (start, goal) {
        (Some(s), Some(g)) => {
            let d = grid.point(g)[2] - grid.point(s)[2];
            if d.is_finite() { d } else { 0.0 }
        }
        _ => 0.0,
    };
    let unknown_fraction_around_end =
        grid.unknown_fraction_around(end[0], end[1], ROLLOUT_UNKNOWN_RADIUS_M);
    match path {
        Some(cells) => Rollout {
            reachable: true,
            path_length_m: Some(grid.path_length_m(&cells)),
            path: simplify(&cells)
                .into_iter()
                .map(|c| grid.point(c))
                .collect(),
            end,
            unknown_fraction_around_end,
            height_change_m,
        },
        None => Rollout {
            reachable: false,
            path_length_m: None,
            path: Vec::new(),
            end,
            unknown_fraction_around_end,
            height_change_m,
        },
    }
}

/// [`rollout`] on a grid built from `map` for this one query (build the grid once per step
/// and call [`rollout`] when there are several).
pub fn rollout_on_map(
    map: &VoxelMap,
    floor_z_m: f64,
    config: &NavConfig,
    from: [f64; 3],
    to: [f64; 3],
) -> Rollout {
    rollout(&NavGrid::from_map(map, floor_z_m, config), from, to)
}

/// `free` with every cell within `disk` of an obstacle column cleared (the clearance rule both
/// robot-following grids share).
fn inflate(
    free: &[bool],
    states: &[ColumnState],
    nx: usize,
    ny: usize,
    disk: &[(isize, isize)],
) -> Vec<bool> {
    let mut inflated = free.to_vec();
    // The disk row by row: each row of a disk is one run of cells.
    let mut rows: Vec<(isize, isize, isize)> = Vec::new();
    for &(di, dj) in disk {
        match rows.iter_mut().find(|r| r.0 == dj) {
            Some(r) => (r.1, r.2) = (r.1.min(di), r.2.max(di)),
            None => rows.push((dj, di, di)),
        }
    }
    let obstacle = |i: usize, j: usize| states[j * nx + i] == ColumnState::Obstacle;
    for j in 0..ny {
        for i in 0..nx {
            if !obstacle(i, j) {
                continue;
            }
            // An obstacle with obstacles on all four sides keeps out nothing its neighbours do
            // not: any cell within the clearance of it is, along a staircase towards that
            // cell, as near to the last obstacle before the first other cell.
            if i > 0
                && j > 0
                && i + 1 < nx
                && j + 1 < ny
                && obstacle(i - 1, j)
                && obstacle(i + 1, j)
                && obstacle(i, j - 1)
                && obstacle(i, j + 1)
            {
                continue;
            }
            for &(dj, lo, hi) in &rows {
                let b = j as isize + dj;
                if b < 0 || b as usize >= ny {
                    continue;
                }
                let lo = (i as isize + lo).max(0) as usize;
                let hi = (i as isize + hi).min(nx as isize - 1);
                if hi < lo as isize {
                    continue;
                }
                let row = b as usize * nx;
                inflated[row + lo..=row + hi as usize].fill(false);
            }
        }
    }
    inflated
}

/// How far from the robot (along either axis) a step's grid must be classified for moves of at
/// most `d_max_m` snapped within `snap_radius_m` with `clearance_m`: a goal lies within
/// `d_max_m` (a point aimed farther than `d_max_m + snap_radius_m` is refused as too far before
/// it is snapped), the robot's search box is the robot and goal grown by `d_max_m` (at least
/// 1 m), and its cells need the columns within the clearance around them; one cell's margin.
pub fn reach_for_moves(d_max_m: f64, snap_radius_m: f64, clearance_m: f64, cell_m: f64) -> f64 {
    d_max_m + d_max_m.max(1.0) + snap_radius_m + clearance_m + cell_m
}

/// `free` less the clearance around obstacle columns, except within the clearance of
/// `position_xy`, where only the robot's own radius is kept (the shared rule of
/// [`traverse`]: a robot standing in the margin may leave it); and `free` less the clearance
/// everywhere.
fn inflate_escaping(
    free: &[bool],
    states: &[ColumnState],
    columns: &ColumnGrid,
    clearance_m: f64,
    robot_radius_m: f64,
    position_xy: [f64; 2],
) -> (Vec<bool>, Vec<bool>) {
    let (nx, ny) = (columns.nx, columns.ny);
    let disk = traverse::clearance_disk(clearance_m, columns.cell_m);
    let clear = inflate(free, states, nx, ny, &disk);
    let mut inflated = clear.clone();
    let body = traverse::clearance_disk(robot_radius_m.min(clearance_m), columns.cell_m);
    let touching = inflate(free, states, nx, ny, &body);
    for j in 0..ny {
        for i in 0..nx {
            let k = j * nx + i;
            if inflated[k] || !touching[k] {
                continue;
            }
            let [x, y] = columns.center(i, j);
            if (x - position_xy[0]).hypot(y - position_xy[1]) <= clearance_m {
                inflated[k] = true;
            }
        }
    }
    (inflated, clear)
}

/// Drops the cells where the path goes straight on.
fn simplify(cells: &[Cell]) -> Vec<Cell> {
    if cells.len() <= 2 {
        return cells.to_vec();
    }
    let dir = |a: Cell, b: Cell| (b.0 as i64 - a.0 as i64, b.1 as i64 - a.1 as i64);
    let mut out = vec![cells[0]];
    for w in cells.windows(3) {
        if dir(w[0], w[1]) != dir(w[1], w[2]) {
            out.push(w[1]);
        }
    }
    out.push(cells[cells.len() - 1]);
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::{Room, closet, default_params};

    fn room_grid(room: &Room) -> NavGrid {
        let map = room.build(default_params()).unwrap();
        NavGrid::from_map(&map, 0.0, &NavConfig::default())
    }

    /// A rover's floor grid of the test room with the robot at `robot` (clearance 0.28 m, body
    /// radius `body_m`).
    fn rover_grid(robot: [f64; 2], body_m: f64) -> NavGrid {
        let map = Room::with_table().build(default_params()).unwrap();
        let columns = ColumnGrid::from_map(&map, ColumnParams::for_robot(0.0, 0.45));
        let band = FloorBand {
            floor_z_m: 0.0,
            max_step_m: 0.1,
            body_height_m: 0.45,
        };
        NavGrid::from_floor(columns, &map, band, 0.28, body_m, 0.28, robot)
    }

    /// A step's floor grid classified only within the reach of its moves plans every move the
    /// same as the whole grid, and leaves the rest unknown.
    #[test]
    fn a_floor_grid_classified_within_reach_plans_every_move_like_the_whole_one() {
        let map = Room::with_table().build(default_params()).unwrap();
        let columns = ColumnGrid::from_map(&map, ColumnParams::for_robot(0.0, 0.45));
        let band = FloorBand {
            floor_z_m: 0.0,
            max_step_m: 0.1,
            body_height_m: 0.45,
        };
        let robot = [0.8, 0.8];
        let d_max = 1.0;
        let reach = reach_for_moves(d_max, 0.2, 0.28, columns.cell_m);
        let whole = NavGrid::from_floor(columns.clone(), &map, band, 0.28, 0.18, 0.28, robot);
        let within =
            NavGrid::from_floor_within(columns, &map, band, 0.28, 0.18, 0.28, robot, reach);
        let (nx, ny) = (whole.columns().nx, whole.columns().ny);
        let (mut moves, mut cut) = (0, 0);
        for j in 0..ny {
            for i in 0..nx {
                let [x, y] = whole.columns().center(i, j);
                if (x - robot[0]).abs() > reach || (y - robot[1]).abs() > reach {
                    cut += usize::from(whole.traversable((i, j)));
                    assert!(
                        !within.traversable((i, j)),
                        "({x}, {y}) is beyond the reach"
                    );
                    continue;
                }
                if (x - robot[0]).hypot(y - robot[1]) > d_max {
                    continue;
                }
                moves += 1;
                assert_eq!(
                    whole.astar_from_robot(robot, (i, j), d_max),
                    within.astar_from_robot(robot, (i, j), d_max),
                    "to ({x}, {y})"
                );
            }
        }
        assert!(moves > 500 && cut > 500, "{moves} moves, {cut} cells cut");
    }

    /// Floor classes kept between steps equal classifying every column afresh, after the map
    /// changed near the robot, the robot moved, the map grew sideways and downwards.
    #[test]
    fn kept_floor_classes_equal_fresh_ones_as_the_map_changes_and_the_robot_moves() {
        use gta_proto::map::{Block, BlockKey};
        let mut map = Room::with_table().build(default_params()).unwrap();
        let params = ColumnParams::for_robot(0.0, 0.45);
        let band = FloorBand {
            floor_z_m: 0.0,
            max_step_m: 0.1,
            body_height_m: 0.45,
        };
        let reach = 1.6;
        let mut cache = FloorCache::default();
        let mut check = |map: &VoxelMap, robot: [f64; 2], what: &str| {
            let columns = ColumnGrid::from_map(map, params);
            let kept = cache.classify(&columns, map, band, robot, reach);
            let mut classes = [0usize; 3];
            for j in 0..columns.ny {
                for i in 0..columns.nx {
                    let [x, y] = columns.center(i, j);
                    let fresh = if (x - robot[0]).abs() <= reach && (y - robot[1]).abs() <= reach {
                        traverse::floor_column(map, x, y, &band)
                    } else {
                        ColumnState::Unknown
                    };
                    assert_eq!(kept[j * columns.nx + i], fresh, "{what}: ({x}, {y})");
                    classes[fresh as usize] += 1;
                }
            }
            classes
        };
        // Voxels in a box made occupied (a new obstacle seen), observed free, or unobserved.
        let paint = |map: &mut VoxelMap, lo: [f64; 3], hi: [f64; 3], sdf: f32, weight: f32| {
            let p = *map.params();
            let (g_lo, g_hi) = (p.voxel_of(lo).unwrap(), p.voxel_of(hi).unwrap());
            let mut edit = map.edit();
            for gz in g_lo[2]..=g_hi[2] {
                for gy in g_lo[1]..=g_hi[1] {
                    for gx in g_lo[0]..=g_hi[0] {
                        let (key, i) = BlockKey::of_voxel([gx, gy, gz]);
                        let slot = edit.allocate(key).unwrap();
                        let block: &mut Block = edit.block_mut(slot).unwrap();
                        block.tsdf[i] = sdf;
                        block.weight[i] = weight;
                    }
                }
            }
        };
        let first = check(&map, [1.0, 1.0], "first");
        assert!(first.iter().all(|&n| n > 50), "{first:?}");
        paint(&mut map, [1.5, 0.9, 0.0], [1.7, 1.1, 0.6], -0.02, 1.0);
        let pillar = check(&map, [1.0, 1.0], "a pillar");
        assert!(pillar[ColumnState::Obstacle as usize] > first[ColumnState::Obstacle as usize]);
        check(&map, [3.0, 1.2], "moved");
        paint(&mut map, [6.3, 1.0, -0.05], [7.5, 1.4, 0.5], 0.1, 1.0);
        check(&map, [5.5, 1.2], "grown sideways");
        paint(&mut map, [4.0, 1.0, -1.2], [4.1, 1.1, -1.1], 0.1, 1.0);
        check(&map, [5.5, 1.2], "grown downwards");
        // The first and the last voxel column of a block (x from 4.8 m to 5.2 m) unobserved: the
        // columns beside them in the next blocks read them.
        let before = check(&map, [5.5, 1.2], "before the edges");
        paint(&mut map, [4.81, 1.0, -0.1], [4.84, 1.3, 0.5], 0.0, 0.0);
        paint(&mut map, [5.16, 1.0, -0.1], [5.19, 1.3, 0.5], 0.0, 0.0);
        let after = check(&map, [5.5, 1.2], "block edges");
        assert!(after[ColumnState::Unknown as usize] > before[ColumnState::Unknown as usize]);
    }

    /// Inflating from the obstacles' boundaries, row by row, clears exactly what clearing the
    /// disk around every obstacle cell does: solid blocks, scattered cells, blocks at the
    /// grid's edges, unknown cells between.
    #[test]
    fn inflating_from_obstacle_boundaries_clears_what_every_obstacle_would() {
        let (nx, ny) = (37, 29);
        let states: Vec<ColumnState> = (0..nx * ny)
            .map(|k| {
                let (i, j) = (k % nx, k / nx);
                let solid = ((5..15).contains(&i) && (3..12).contains(&j))
                    || (i >= 30 && j < 8)
                    || (i < 3 && j > 20)
                    || (20..26).contains(&i) && (15..29).contains(&j);
                if solid || (i * 7 + j * 13) % 23 == 0 {
                    ColumnState::Obstacle
                } else if (i + j) % 5 == 0 {
                    ColumnState::Unknown
                } else {
                    ColumnState::Free
                }
            })
            .collect();
        let free: Vec<bool> = states.iter().map(|&s| s == ColumnState::Free).collect();
        for r in [0.0, 0.05, 0.12, 0.18, 0.28, 0.5] {
            let disk = traverse::clearance_disk(r, 0.05);
            let mut every = free.clone();
            for j in 0..ny {
                for i in 0..nx {
                    if states[j * nx + i] != ColumnState::Obstacle {
                        continue;
                    }
                    for &(di, dj) in &disk {
                        let (a, b) = (i as isize + di, j as isize + dj);
                        if a >= 0 && b >= 0 && (a as usize) < nx && (b as usize) < ny {
                            every[b as usize * nx + a as usize] = false;
                        }
                    }
                }
            }
            assert_eq!(
                inflate(&free, &states, nx, ny, &disk),
                every,
                "clearance {r} m"
            );
        }
    }

    #[test]
    fn a_robot_in_the_margin_of_a_wall_may_leave_it_as_the_robot_allows() {
        // 0.2 m from the wall at x = 0: inside the clearance, outside the robot's radius.
        let robot = [0.2, 2.0];
        let grid = rover_grid(robot, 0.18);
        let goal = grid.columns().cell_of(1.5, 2.0).unwrap();
        let path = grid
            .astar_from_robot(robot, goal, 3.0)
            .expect("it may leave");
        // (from the wall's nearest column centres, at x = -0.025; the robot's own cell aside)
        for &c in &path[1..] {
            let d = grid.point(c)[0] + 0.025;
            assert!(d > 0.18 - 1e-9, "the path passes {d:.3} m from the wall");
        }
        // with no radius to spare it is boxed in, and says so
        let wide = rover_grid(robot, 0.28);
        assert!(wide.astar_from_robot(robot, goal, 3.0).is_none());
        let b = wide.blocked_from_robot(robot, goal, 3.0).expect("blocked");
        assert_eq!(b.blockage, Blockage::Clearance, "{b:?}");
    }

    #[test]
    fn floor_is_traversable_with_clearance_from_walls_and_the_table() {
        let grid = room_grid(&Room::with_table());
        let c = |x, y| grid.columns().cell_of(x, y).unwrap();
        assert!(grid.traversable(c(1.0, 1.0)));
        // On the table, beside it within the radius, next to a wall: not.
        assert!(!grid.traversable(c(4.0, 2.0)));
        assert!(!grid.traversable(c(3.3, 2.0)));
        assert!(!grid.traversable(c(0.1, 2.0)));
        assert!(grid.traversable(c(3.1, 2.0)));
        // Unknown corner.
        assert!(!grid.traversable(c(5.8, 3.6)));
        let near = grid.nearest_traversable(4.0, 2.0, 1.0).unwrap();
        let p = grid.point(near);
        assert!(p[2].abs() < 0.01);
        let d = (p[0] - 4.0).hypot(p[1] - 2.0);
        assert!((0.55..0.75).contains(&d), "{p:?} {d}");
    }

    #[test]
    fn astar_goes_around_the_table_and_is_deterministic() {
        let grid = room_grid(&Room::with_table());
        let r = rollout(&grid, [2.5, 2.0, 0.0], [5.3, 2.0, 0.0]);
        assert!(r.reachable);
        let len = r.path_length_m.unwrap();
        // Straight would be 2.8 m; around the table (±0.4 m + clearance) is longer.
        assert!(len > 2.9 && len < 4.5, "{len}");
        for p in &r.path {
            // Distance to the table's footprint ≥ the radius, less half a cell.
            let dx = (3.4 - p[0]).max(p[0] - 4.6).max(0.0);
            let dy = (1.6 - p[1]).max(p[1] - 2.4).max(0.0);
            assert!(
                dx.hypot(dy) >= 0.175,
                "path point {p:?} too close to the table"
            );
        }
        assert_eq!(r, rollout(&grid, [2.5, 2.0, 0.0], [5.3, 2.0, 0.0]));
        let map = Room::with_table().build(default_params()).unwrap();
        let once = rollout_on_map(
            &map,
            0.0,
            &NavConfig::default(),
            [2.5, 2.0, 0.0],
            [5.3, 2.0, 0.0],
        );
        assert_eq!(once, r);
        assert!(r.height_change_m.abs() < 0.01);
    }

    #[test]
    fn a_closed_room_is_unreachable_and_the_unknown_corner_is_unknown() {
        let mut room = Room::with_table();
        // A closet of thin walls around [0.8, 1.8]².
        room.boxes.extend(closet(0.8, 1.8, 0.1));
        let grid = room_grid(&room);
        let r = rollout(&grid, [3.0, 3.0, 0.0], [1.3, 1.3, 0.0]);
        assert!(!r.reachable);
        assert_eq!(r.path_length_m, None);
        let open = rollout(&grid, [3.0, 3.0, 0.0], [2.5, 0.5, 0.0]);
        assert!(open.reachable);
        let towards_unknown = rollout(&grid, [3.0, 3.0, 0.0], [5.0, 3.3, 0.0]);
        assert!(
            towards_unknown.unknown_fraction_around_end > 0.1,
            "{towards_unknown:?}"
        );
        assert!(open.unknown_fraction_around_end < towards_unknown.unknown_fraction_around_end);
        // Why: the closet's wall, between the robot and the goal.
        let cell = |x: f64, y: f64| grid.nearest_traversable(x, y, 0.2).expect("floor");
        let (start, inside) = (cell(3.0, 3.0), cell(1.3, 1.3));
        let b = grid
            .blocked(start, inside)
            .expect("no path into the closet");
        assert_eq!(b.blockage, Blockage::Obstacle, "{b:?}");
        let [x, y, _] = grid.point(b.beyond);
        assert!(
            (0.7..=1.9).contains(&x) && (0.7..=1.9).contains(&y),
            "the wall is at ({x}, {y})"
        );
        assert_eq!(grid.blocked(start, cell(2.5, 0.5)), None, "there is a path");
    }

    #[test]
    fn simplify_keeps_corners_only() {
        let cells = [(0, 0), (1, 0), (2, 0), (3, 1), (4, 2), (4, 3)];
        assert_eq!(simplify(&cells), vec![(0, 0), (2, 0), (4, 2), (4, 3)]);
    }
}
