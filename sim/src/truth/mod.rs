//! Ground truth of a scene: a navigability grid for each vehicle, geodesic distances and
//! shortest paths on it.
//!
//! A vehicle's grid has 5 cm cells. A cell is navigable when its centre lies inside a room and
//! farther than the vehicle's inflation radius (its radius plus a margin) from every solid geom
//! that reaches into the vehicle's height band: the rover sees everything from the floor to
//! 0.5 m, the drone everything between 1.0 m and 1.6 m (its flight band). Geodesic distances
//! are any-angle shortest paths over navigable cells ([`geodesic`]).

pub mod geodesic;
pub mod grid;

use serde::{Deserialize, Serialize};

pub use geodesic::DistanceField;
pub use grid::Grid;

use crate::world::{Rect, Scene};

/// The cell size of the ground-truth grids.
pub const CELL_M: f64 = 0.05;

/// The vehicles the simulator has.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Vehicle {
    /// A TurtleBot-4-like differential-drive robot.
    Rover,
    /// A small indoor quadrotor.
    Drone,
}

impl Vehicle {
    /// Both vehicles.
    pub const ALL: [Vehicle; 2] = [Vehicle::Rover, Vehicle::Drone];

    /// The vehicle's footprint and the height band its grid is cut at.
    pub fn profile(self) -> VehicleProfile {
        match self {
            Self::Rover => VehicleProfile {
                radius_m: 0.17,
                margin_m: 0.05,
                band_m: [0.0, 0.5],
            },
            Self::Drone => VehicleProfile {
                radius_m: 0.2,
                margin_m: 0.05,
                band_m: [1.0, 1.6],
            },
        }
    }

    /// Its name in files and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::Rover => "rover",
            Self::Drone => "drone",
        }
    }
}

/// What an episode's start must leave free, whichever vehicle runs it: the wider footprint (the
/// drone's) from the floor up to the top of the drone's flight band, since the drone takes off
/// there (a start under a table suits the rover's grid but not a take-off).
pub const START_COLUMN: VehicleProfile = VehicleProfile {
    radius_m: 0.2,
    margin_m: 0.05,
    band_m: [0.0, 1.6],
};

/// What a vehicle's navigability grid is built from.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct VehicleProfile {
    /// The radius of the vehicle's footprint.
    pub radius_m: f64,
    /// Extra clearance kept from obstacles.
    pub margin_m: f64,
    /// Geoms overlapping `[low, high]` (m above the floor) are obstacles.
    pub band_m: [f64; 2],
}

impl VehicleProfile {
    /// How far obstacles are grown: radius plus margin.
    pub fn inflation_m(&self) -> f64 {
        self.radius_m + self.margin_m
    }
}

/// One vehicle's navigability grid of a scene.
#[derive(Debug, Clone)]
pub struct NavGrid {
    profile: VehicleProfile,
    grid: Grid,
}

impl NavGrid {
    /// The grid of `vehicle` in `scene` at [`CELL_M`].
    pub fn new(scene: &Scene, vehicle: Vehicle) -> Self {
        Self::with_profile(scene, vehicle.profile(), CELL_M)
    }

    /// The grid for any profile and cell size.
    pub fn with_profile(scene: &Scene, profile: VehicleProfile, cell_m: f64) -> Self {
        let mut grid = Grid::new(scene.bounds.expanded(cell_m), cell_m, false);
        for room in &scene.rooms {
            grid.set_free_inside(&room.rect);
        }
        let inflation = profile.inflation_m();
        for geom in scene.solid_geoms() {
            let [z0, z1] = geom.z_range();
            if z1 > profile.band_m[0] && z0 < profile.band_m[1] {
                grid.block(&geom.footprint(), inflation);
            }
        }
        Self { profile, grid }
    }

    /// The grid of `vehicle` on one storey of a scene: the floor of the rooms of `level`, whose
    /// floor is at `floor_z_m`, with the geoms in the vehicle's band above that floor as
    /// obstacles and `holes` (openings in that floor, a stairwell) blocked.
    pub fn for_level(
        scene: &Scene,
        vehicle: Vehicle,
        level: u32,
        floor_z_m: f64,
        holes: &[Rect],
    ) -> Self {
        let profile = vehicle.profile();
        let mut grid = Grid::new(scene.bounds.expanded(CELL_M), CELL_M, false);
        for room in scene.rooms.iter().filter(|r| r.level == level) {
            grid.set_free_inside(&room.rect);
        }
        let inflation = profile.inflation_m();
        let band = [floor_z_m + profile.band_m[0], floor_z_m + profile.band_m[1]];
        for geom in scene.solid_geoms() {
            let [z0, z1] = geom.z_range();
            if z1 > band[0] && z0 < band[1] {
                grid.block(&geom.footprint(), inflation);
            }
        }
        for hole in holes {
            grid.block(&crate::world::Footprint::Rect(*hole), inflation);
        }
        Self { profile, grid }
    }

    /// A grid built elsewhere (mesh scenes) for `profile`.
    pub fn from_grid(profile: VehicleProfile, grid: Grid) -> Self {
        Self { profile, grid }
    }

    /// The occupancy grid.
    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    /// The profile it was built for.
    pub fn profile(&self) -> &VehicleProfile {
        &self.profile
    }

    /// How far a query point may lie from a navigable cell centre and still be snapped onto it:
    /// the inflation radius plus one cell, so a vehicle touching an obstacle still has a
    /// position on the grid.
    pub fn snap_m(&self) -> f64 {
        self.profile.inflation_m() + self.grid.cell_m()
    }

    /// Whether the vehicle can be centred at `p`.
    pub fn is_navigable(&self, p: [f64; 2]) -> bool {
        self.grid.free_at(p)
    }

    /// The navigable cell centre inside `rect` nearest to its centre (ties to the lower cell
    /// index), if there is one. It may lie in a pocket that cannot be reached from elsewhere;
    /// [`DistanceField::reachable_point_in`] picks only points that reach a goal.
    pub fn navigable_point_in(&self, rect: &Rect) -> Option<[f64; 2]> {
        let target = rect.centre();
        let grid = &self.grid;
        let (x0, y0) = grid.cell_of(rect.min);
        let (x1, y1) = grid.cell_of(rect.max);
        let mut best: Option<([f64; 2], f64)> = None;
        for iy in y0..=y1 {
            for ix in x0..=x1 {
                let c = grid.centre(ix, iy);
                if !grid.is_free(ix, iy) || !rect.contains(c) {
                    continue;
                }
                let d = (c[0] - target[0]).hypot(c[1] - target[1]);
                if best.is_none_or(|(_, bd)| d < bd) {
                    best = Some((c, d));
                }
            }
        }
        best.map(|(c, _)| c)
    }

    /// The navigable floor area in square metres.
    pub fn navigable_area_m2(&self) -> f64 {
        self.grid.free_count() as f64 * self.grid.cell_m() * self.grid.cell_m()
    }

    /// Geodesic distances from every navigable point to `goal`; `None` if no navigable cell lies
    /// within [`NavGrid::snap_m`] of the goal.
    pub fn distance_field(&self, goal: [f64; 2]) -> Option<DistanceField<'_>> {
        DistanceField::new(&self.grid, goal, self.snap_m())
    }

    /// The geodesic distance from `a` to `b`, `None` if either is off the grid or `b` cannot be
    /// reached from `a`.
    pub fn geodesic_distance(&self, a: [f64; 2], b: [f64; 2]) -> Option<f64> {
        self.distance_field(b)?.distance_from(a)
    }

    /// The shortest path from `a` to `b` as a polyline from `a` to `b`.
    pub fn shortest_path(&self, a: [f64; 2], b: [f64; 2]) -> Option<Vec<[f64; 2]>> {
        self.distance_field(b)?.path_from(a)
    }
}

/// Both vehicles' grids of a scene.
#[derive(Debug, Clone)]
pub struct GroundTruth {
    /// The rover's grid.
    pub rover: NavGrid,
    /// The drone's grid.
    pub drone: NavGrid,
}

impl GroundTruth {
    /// Rasterises both grids.
    pub fn new(scene: &Scene) -> Self {
        Self {
            rover: NavGrid::new(scene, Vehicle::Rover),
            drone: NavGrid::new(scene, Vehicle::Drone),
        }
    }

    /// The grid of one vehicle.
    pub fn grid(&self, vehicle: Vehicle) -> &NavGrid {
        match vehicle {
            Vehicle::Rover => &self.rover,
            Vehicle::Drone => &self.drone,
        }
    }

    /// A summary for annotation files.
    pub fn summary(&self) -> Vec<GridSummary> {
        Vehicle::ALL
            .iter()
            .map(|&vehicle| {
                let nav = self.grid(vehicle);
                GridSummary {
                    vehicle,
                    profile: nav.profile,
                    cell_m: nav.grid.cell_m(),
                    origin: nav.grid.origin(),
                    cells: [nav.grid.nx(), nav.grid.ny()],
                    navigable_area_m2: nav.navigable_area_m2(),
                }
            })
            .collect()
    }
}

/// What an annotation file says about a vehicle's grid.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GridSummary {
    /// The vehicle.
    pub vehicle: Vehicle,
    /// Its profile.
    pub profile: VehicleProfile,
    /// The cell size.
    pub cell_m: f64,
    /// The corner of cell (0, 0).
    pub origin: [f64; 2],
    /// Cells along x and y.
    pub cells: [usize; 2],
    /// The navigable floor area.
    pub navigable_area_m2: f64,
}
