//! Traversability of a map column: the one rule the robot's `GoTo` validation and the server's
//! planning grid share, so a target the server plans to is a target the robot accepts.
//!
//! A column is the vertical line through world `(x, y)` (in practice a voxel column's centre).
//! It is classified for a vehicle as [`ColumnState::Free`], [`ColumnState::Obstacle`] or
//! [`ColumnState::Unknown`]:
//!
//! - a drone ([`FlightBand`]): the band `flight_height_m ± clearance_m` is sampled every voxel.
//!   Anything occupied in it makes an obstacle. Otherwise the column is free when the whole band
//!   was observed free, or when at least the flight height itself was (a camera that looks ahead
//!   and down often leaves the top of the band unseen at a target; the flight executor watches
//!   the path for obstacles in flight); else it is unknown.
//! - a ground robot ([`FloorBand`]): the band from just above a navigable step
//!   (`floor_z_m + max_step_m + ½ voxel`) to `floor_z_m + body_height_m` is sampled every voxel;
//!   anything occupied in it makes an obstacle. The top surface under `floor_z_m + body_height_m`
//!   must be within `max_step_m` of the floor (else obstacle: a step, a drop), and must exist
//!   (else unknown). A column with part of its band unobserved is unknown.
//!
//! How a planner uses the classes (both sides do this): a cell is passable when its column is
//! free and no obstacle column lies within the clearance of it horizontally
//! ([`clearance_disk`]); unknown columns are not passable but do not grow. Within the clearance
//! of where the robot is, a free cell is passable when no obstacle column lies within the robot's
//! own radius of it: a robot that stands in the margin (the map grew around it, a controller cut
//! a corner) may leave it, never by passing closer to an obstacle than its own body.

use super::query::OccupancyColumn;
use super::{BlockCache, Occupancy, VoxelMap};

/// What a column holds for a vehicle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ColumnState {
    /// The vehicle may be there.
    Free,
    /// Something observed blocks it.
    Obstacle,
    /// Not observed enough to tell.
    Unknown,
}

/// A drone's flight band.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlightBand {
    /// World z the drone flies at, metres.
    pub flight_height_m: f64,
    /// Half the band's height, and the horizontal clearance kept from obstacles (robot radius +
    /// margin), metres.
    pub clearance_m: f64,
}

/// A ground robot's floor and body.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FloorBand {
    /// World z of the floor the robot stands on, metres.
    pub floor_z_m: f64,
    /// Largest navigable height change of the floor, metres.
    pub max_step_m: f64,
    /// Height above the floor the body needs free, metres.
    pub body_height_m: f64,
}

/// Samples the column at `(x, y)` over `[lo, hi]` every voxel (`hi` included): `(occupied,
/// unknown)`, whether something occupied was met (the scan stops there) and whether an
/// unobserved sample was met before it.
fn sample_band(cache: &mut BlockCache<'_>, x: f64, y: f64, lo: f64, hi: f64) -> (bool, bool) {
    let s = f64::from(cache.map().params().voxel_size_m);
    let mut unknown = false;
    let steps = ((hi - lo) / s).ceil().max(0.0) as usize;
    let mut column = OccupancyColumn::new(cache, x, y);
    for i in 0..=steps {
        let z = (lo + i as f64 * s).min(hi);
        match column.at(z) {
            Occupancy::Occupied => return (true, unknown),
            Occupancy::Unknown => unknown = true,
            Occupancy::Free => {}
        }
    }
    (false, unknown)
}

/// The column at `(x, y)` for a drone flying in `band` (see the module docs).
pub fn flight_column(map: &VoxelMap, x: f64, y: f64, band: &FlightBand) -> ColumnState {
    flight_column_with(&mut BlockCache::new(map), x, y, band)
}

/// [`flight_column`] looking blocks up through `cache` (for a run of nearby columns).
pub fn flight_column_with(
    cache: &mut BlockCache<'_>,
    x: f64,
    y: f64,
    band: &FlightBand,
) -> ColumnState {
    let (occupied, unknown) = sample_band(
        cache,
        x,
        y,
        band.flight_height_m - band.clearance_m,
        band.flight_height_m + band.clearance_m,
    );
    if occupied {
        ColumnState::Obstacle
    } else if !unknown || cache.map().occupancy_at([x, y, band.flight_height_m]) == Occupancy::Free
    {
        ColumnState::Free
    } else {
        ColumnState::Unknown
    }
}

/// The column at `(x, y)` for a ground robot on `band` (see the module docs).
pub fn floor_column(map: &VoxelMap, x: f64, y: f64, band: &FloorBand) -> ColumnState {
    floor_column_with(&mut BlockCache::new(map), x, y, band)
}

/// [`floor_column`] looking blocks up through `cache` (for a run of nearby columns).
pub fn floor_column_with(
    cache: &mut BlockCache<'_>,
    x: f64,
    y: f64,
    band: &FloorBand,
) -> ColumnState {
    let s = f64::from(cache.map().params().voxel_size_m);
    let (occupied, unknown) = sample_band(
        cache,
        x,
        y,
        band.floor_z_m + band.max_step_m + 0.5 * s,
        band.floor_z_m + band.body_height_m,
    );
    if occupied {
        return ColumnState::Obstacle;
    }
    match cache.top_surface_height(x, y, band.floor_z_m + band.body_height_m) {
        Some(h) if (h - band.floor_z_m).abs() <= band.max_step_m => {}
        Some(_) => return ColumnState::Obstacle,
        None => return ColumnState::Unknown,
    }
    if unknown {
        ColumnState::Unknown
    } else {
        ColumnState::Free
    }
}

/// The cell offsets `(di, dj)` within `clearance_m` of a cell on a grid of `cell_m` cells
/// (centre distance `√(di² + dj²)·cell_m ≤ clearance_m`), row by row: the cells an obstacle
/// column keeps a vehicle out of.
pub fn clearance_disk(clearance_m: f64, cell_m: f64) -> Vec<(isize, isize)> {
    let r = (clearance_m / cell_m).max(0.0);
    let ri = r.ceil() as isize;
    (-ri..=ri)
        .flat_map(|dj| (-ri..=ri).map(move |di| (di, dj)))
        .filter(|&(di, dj)| ((di * di + dj * dj) as f64).sqrt() <= r)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map::{BLOCK_VOXELS, Block, BlockKey, MapParams};

    /// A 2 m × 2 m × 2.5 m patch of space over a floor at z = 0, observed where `seen(p)`; a
    /// pillar at [1.0, 1.2]² up to 2 m, a 0.3 m step at x > 1.6 and a shelf at z ∈ [1.0, 1.1]
    /// over y < 0.4.
    fn map(seen: impl Fn([f64; 3]) -> bool) -> VoxelMap {
        let params = MapParams::new(0.05, 0.15).unwrap();
        let trunc = f64::from(params.truncation_m);
        let mut map = VoxelMap::new(params);
        let boxes = [
            ([-1.0, -1.0, -1.0], [3.0, 3.0, 0.0]),
            ([1.0, 1.0, -1.0], [1.2, 1.2, 2.0]),
            ([1.6, -1.0, -1.0], [3.0, 3.0, 0.3]),
            ([-1.0, -1.0, 1.0], [3.0, 0.4, 1.1]),
        ];
        let sdf = |p: [f64; 3]| {
            boxes
                .iter()
                .map(|(lo, hi)| {
                    let mut out = 0.0f64;
                    let mut inside = f64::NEG_INFINITY;
                    for a in 0..3 {
                        let d = (lo[a] - p[a]).max(p[a] - hi[a]);
                        out += d.max(0.0).powi(2);
                        inside = inside.max(d);
                    }
                    if out > 0.0 { out.sqrt() } else { inside }
                })
                .fold(f64::INFINITY, f64::min)
        };
        let mut edit = map.edit();
        for bz in -1..=6 {
            for by in -1..=5 {
                for bx in -1..=5 {
                    let key = BlockKey::new(bx, by, bz);
                    let slot = edit.allocate(key).unwrap();
                    let block: &mut Block = edit.block_mut(slot).unwrap();
                    let o = key.origin_voxel();
                    for i in 0..BLOCK_VOXELS {
                        let [x, y, z] = Block::coords(i);
                        let c = params.voxel_center([
                            o[0] + x as i32,
                            o[1] + y as i32,
                            o[2] + z as i32,
                        ]);
                        let d = sdf(c);
                        if d > -trunc && seen(c) {
                            block.tsdf[i] = d.min(trunc) as f32;
                            block.weight[i] = 1.0;
                        }
                    }
                }
            }
        }
        map
    }

    const BAND: FlightBand = FlightBand {
        flight_height_m: 1.5,
        clearance_m: 0.3,
    };
    const FLOOR: FloorBand = FloorBand {
        floor_z_m: 0.0,
        max_step_m: 0.1,
        body_height_m: 0.5,
    };

    #[test]
    fn flight_band_free_obstacle_and_unknown() {
        let all = map(|_| true);
        assert_eq!(flight_column(&all, 0.5, 1.0, &BAND), ColumnState::Free);
        // The pillar reaches into the band; the step (0.3 m) and the shelf (1.1 m) do not.
        assert_eq!(flight_column(&all, 1.1, 1.1, &BAND), ColumnState::Obstacle);
        assert_eq!(flight_column(&all, 1.8, 1.0, &BAND), ColumnState::Free);
        assert_eq!(flight_column(&all, 0.5, 0.2, &BAND), ColumnState::Free);
        // Lower the flight: the shelf is in the band.
        let low = FlightBand {
            flight_height_m: 1.2,
            ..BAND
        };
        assert_eq!(flight_column(&all, 0.5, 0.2, &low), ColumnState::Obstacle);
        // Nothing seen, and outside the map: unknown.
        let none = map(|_| false);
        assert_eq!(flight_column(&none, 0.5, 1.0, &BAND), ColumnState::Unknown);
        assert_eq!(flight_column(&all, 40.0, 1.0, &BAND), ColumnState::Unknown);
        // Only below the flight height seen: unknown; the flight height seen but not above it:
        // free.
        let below = map(|p| p[2] < 1.45);
        assert_eq!(flight_column(&below, 0.5, 1.0, &BAND), ColumnState::Unknown);
        let up_to = map(|p| p[2] < 1.55);
        assert_eq!(flight_column(&up_to, 0.5, 1.0, &BAND), ColumnState::Free);
        // An obstacle seen in an otherwise unknown band still blocks.
        let pillar_only = map(|p| p[0] < 1.3 && p[0] > 0.9);
        assert_eq!(
            flight_column(&pillar_only, 1.1, 1.1, &BAND),
            ColumnState::Obstacle
        );
    }

    #[test]
    fn floor_band_free_obstacle_and_unknown() {
        let all = map(|_| true);
        assert_eq!(floor_column(&all, 0.5, 1.0, &FLOOR), ColumnState::Free);
        assert_eq!(floor_column(&all, 1.1, 1.1, &FLOOR), ColumnState::Obstacle);
        // The step is too high; from its top, the floor below is a drop.
        assert_eq!(floor_column(&all, 1.8, 1.0, &FLOOR), ColumnState::Obstacle);
        let on_step = FloorBand {
            floor_z_m: 0.3,
            ..FLOOR
        };
        assert_eq!(floor_column(&all, 1.8, 1.0, &on_step), ColumnState::Free);
        assert_eq!(
            floor_column(&all, 0.5, 1.0, &on_step),
            ColumnState::Obstacle
        );
        // The shelf is above the body.
        assert_eq!(floor_column(&all, 0.5, 0.2, &FLOOR), ColumnState::Free);
        let tall = FloorBand {
            body_height_m: 1.2,
            ..FLOOR
        };
        assert_eq!(floor_column(&all, 0.5, 0.2, &tall), ColumnState::Obstacle);
        // No floor seen: unknown; the floor seen but the body band not: unknown.
        let none = map(|_| false);
        assert_eq!(floor_column(&none, 0.5, 1.0, &FLOOR), ColumnState::Unknown);
        let floor_only = map(|p| p[2] < 0.1);
        assert_eq!(
            floor_column(&floor_only, 0.5, 1.0, &FLOOR),
            ColumnState::Unknown
        );
    }

    #[test]
    fn clearance_disk_is_the_cells_within_the_radius() {
        let d = clearance_disk(0.1, 0.05);
        assert_eq!(d.len(), 13);
        assert!(d.contains(&(2, 0)) && d.contains(&(1, 1)) && !d.contains(&(2, 1)));
        assert_eq!(clearance_disk(0.0, 0.05), vec![(0, 0)]);
        assert_eq!(clearance_disk(-1.0, 0.05), vec![(0, 0)]);
    }
}
