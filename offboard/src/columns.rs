//! The map seen from above: per voxel column, the highest surface below a ceiling cut and what
//! kind of ground that is. Shared by the BEV render and the traversability grid.
//!
//! A column is scanned from the cut downward, voxel by voxel (block by block, so each block is
//! looked up once per column of blocks). The first observed free voxel directly above an
//! observed occupied one is the column's surface; its height is the zero crossing interpolated
//! between the two voxel centres.

use gta_proto::map::{BLOCK_SIDE, Block, BlockKey, VoxelMap};
use rayon::prelude::*;

/// What a column of the map holds below the cut.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ColumnClass {
    /// Nothing in the column was ever observed.
    Unknown,
    /// A surface within `step_m` of the floor level: ground the robot stands on.
    Floor,
    /// A surface higher than `step_m` above the floor level, or occupied space with no surface
    /// on top below the cut (inside a wall or a tall object).
    Obstacle,
    /// A surface more than `step_m` below the floor level (a lower level, a drop).
    Below,
    /// Observed free space with no surface seen under it.
    Void,
}

/// One column.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Column {
    /// What it is.
    pub class: ColumnClass,
    /// Height of its surface, metres (`NaN` where there is none).
    pub height_m: f32,
    /// Colour of its surface (black where there is none).
    pub color: [u8; 3],
}

impl Column {
    const UNKNOWN: Self = Self {
        class: ColumnClass::Unknown,
        height_m: f32::NAN,
        color: [0; 3],
    };
}

/// Where the scan cuts and what counts as floor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ColumnParams {
    /// World z of the floor the robot stands on, metres.
    pub floor_z_m: f64,
    /// World z above which the map is ignored (robot height plus a margin above the floor, so
    /// that ceilings and overhangs the robot passes under do not hide the ground).
    pub cut_z_m: f64,
    /// Largest height difference from `floor_z_m` that still counts as floor, metres.
    pub step_m: f64,
}

impl ColumnParams {
    /// Cut at `floor_z_m + robot_height_m + 0.3 m`, 10 cm steps.
    pub fn for_robot(floor_z_m: f64, robot_height_m: f64) -> Self {
        Self {
            floor_z_m,
            cut_z_m: floor_z_m + robot_height_m + 0.3,
            step_m: 0.1,
        }
    }
}

/// Columns over a rectangle of voxel columns `[ix0, ix0 + nx) × [iy0, iy0 + ny)`.
#[derive(Debug, Clone)]
pub struct ColumnGrid {
    /// Global voxel index (x) of the first column.
    pub ix0: i32,
    /// Global voxel index (y) of the first column.
    pub iy0: i32,
    /// Columns along x.
    pub nx: usize,
    /// Columns along y.
    pub ny: usize,
    /// Side of a column, metres (the voxel size).
    pub cell_m: f64,
    /// The parameters it was computed with.
    pub params: ColumnParams,
    cells: Vec<Column>,
    /// The map's block bounds and version it was computed from.
    source: Option<((BlockKey, BlockKey), u64)>,
}

#[derive(Clone, Copy)]
struct ScanState {
    above: Option<(f32, [u8; 3])>,
    done: bool,
    saw_occupied: bool,
    saw_free: bool,
}

impl ColumnGrid {
    /// The columns of every allocated block column of `map` (empty for an empty map).
    pub fn from_map(map: &VoxelMap, params: ColumnParams) -> Self {
        let s = f64::from(map.params().voxel_size_m);
        let Some((lo, hi)) = map.block_bounds() else {
            return Self {
                ix0: 0,
                iy0: 0,
                nx: 0,
                ny: 0,
                cell_m: s,
                params,
                cells: Vec::new(),
                source: None,
            };
        };
        let side = BLOCK_SIDE as i32;
        let nbx = (hi.x - lo.x + 1) as usize;
        let nby = (hi.y - lo.y + 1) as usize;
        let nx = nbx * BLOCK_SIDE;
        let ny = nby * BLOCK_SIDE;
        // Highest voxel layer whose centre is at or below the cut.
        let top_gz = ((params.cut_z_m / s) - 0.5).floor();
        let top_gz =
            top_gz.clamp(f64::from(lo.z * side - 1), f64::from((hi.z + 1) * side - 1)) as i32;
        let bottom_gz = lo.z * side;
        // One row of block columns per task; each writes only its own cells.
        let rows: Vec<Vec<Column>> = (0..nby)
            .into_par_iter()
            .map(|by| {
                let mut row = vec![Column::UNKNOWN; nx * BLOCK_SIDE];
                for bx in 0..nbx {
                    let cols = scan_block_column(
                        map,
                        [lo.x + bx as i32, lo.y + by as i32],
                        top_gz,
                        bottom_gz,
                        s,
                        &params,
                    );
                    for ly in 0..BLOCK_SIDE {
                        for lx in 0..BLOCK_SIDE {
                            row[ly * nx + bx * BLOCK_SIDE + lx] = cols[ly * BLOCK_SIDE + lx];
                        }
                    }
                }
                row
            })
            .collect();
        Self {
            ix0: lo.x * side,
            iy0: lo.y * side,
            nx,
            ny,
            cell_m: s,
            params,
            cells: rows.concat(),
            source: Some(((lo, hi), map.version())),
        }
    }

    /// Brings the grid up to date with `map` after changes (a mirror applying deltas between
    /// steps): only the columns of blocks changed since the grid was computed are scanned
    /// again, unless the map's block bounds grew, its resolution or the parameters changed, in
    /// which case the whole grid is rebuilt. Returns how many block columns were scanned. The
    /// result equals [`ColumnGrid::from_map`] on the same map.
    pub fn refresh(&mut self, map: &VoxelMap, params: ColumnParams) -> usize {
        let s = f64::from(map.params().voxel_size_m);
        let bounds = map.block_bounds();
        let Some(((lo, hi), version)) = self.source else {
            *self = Self::from_map(map, params);
            return self.nx * self.ny / (BLOCK_SIDE * BLOCK_SIDE);
        };
        if bounds != Some((lo, hi)) || params != self.params || s != self.cell_m {
            *self = Self::from_map(map, params);
            return self.nx * self.ny / (BLOCK_SIDE * BLOCK_SIDE);
        }
        let mut changed: Vec<(i32, i32)> = (0..map.block_count())
            .filter(|&slot| map.changed_in(slot).is_some_and(|v| v > version))
            .filter_map(|slot| map.key_at(slot))
            .map(|k| (k.x, k.y))
            .collect();
        changed.sort_unstable();
        changed.dedup();
        let side = BLOCK_SIDE as i32;
        let top_gz = ((params.cut_z_m / s) - 0.5).floor();
        let top_gz =
            top_gz.clamp(f64::from(lo.z * side - 1), f64::from((hi.z + 1) * side - 1)) as i32;
        let bottom_gz = lo.z * side;
        for &(bx, by) in &changed {
            let cols = scan_block_column(map, [bx, by], top_gz, bottom_gz, s, &params);
            let i0 = ((bx - lo.x) * side) as usize;
            let j0 = ((by - lo.y) * side) as usize;
            for ly in 0..BLOCK_SIDE {
                for lx in 0..BLOCK_SIDE {
                    self.cells[(j0 + ly) * self.nx + i0 + lx] = cols[ly * BLOCK_SIDE + lx];
                }
            }
        }
        self.source = Some(((lo, hi), map.version()));
        changed.len()
    }

    /// The column at grid cell `(i, j)` (`i` along x).
    pub fn cell(&self, i: usize, j: usize) -> Option<&Column> {
        (i < self.nx && j < self.ny).then(|| &self.cells[j * self.nx + i])
    }

    /// Grid cell of world `(x, y)`, if inside.
    pub fn cell_of(&self, x: f64, y: f64) -> Option<(usize, usize)> {
        let i = (x / self.cell_m).floor() - f64::from(self.ix0);
        let j = (y / self.cell_m).floor() - f64::from(self.iy0);
        (i >= 0.0 && j >= 0.0 && i < self.nx as f64 && j < self.ny as f64)
            .then_some((i as usize, j as usize))
    }

    /// World `(x, y)` of the centre of cell `(i, j)`.
    pub fn center(&self, i: usize, j: usize) -> [f64; 2] {
        [
            (f64::from(self.ix0) + i as f64 + 0.5) * self.cell_m,
            (f64::from(self.iy0) + j as f64 + 0.5) * self.cell_m,
        ]
    }

    /// The column under world `(x, y)`; unknown outside the grid.
    pub fn at(&self, x: f64, y: f64) -> Column {
        self.cell_of(x, y)
            .and_then(|(i, j)| self.cell(i, j).copied())
            .unwrap_or(Column::UNKNOWN)
    }

    /// World `[x_min, y_min, x_max, y_max]` of the columns that are not unknown; `None` if all
    /// are.
    pub fn known_bounds(&self) -> Option<[f64; 4]> {
        let mut b: Option<[usize; 4]> = None;
        for j in 0..self.ny {
            for i in 0..self.nx {
                if self.cells[j * self.nx + i].class != ColumnClass::Unknown {
                    b = Some(match b {
                        None => [i, j, i, j],
                        Some([a, c, d, e]) => [a.min(i), c.min(j), d.max(i), e.max(j)],
                    });
                }
            }
        }
        b.map(|[i0, j0, i1, j1]| {
            let lo = self.center(i0, j0);
            let hi = self.center(i1, j1);
            let h = self.cell_m / 2.0;
            [lo[0] - h, lo[1] - h, hi[0] + h, hi[1] + h]
        })
    }
}

fn scan_block_column(
    map: &VoxelMap,
    b: [i32; 2],
    top_gz: i32,
    bottom_gz: i32,
    s: f64,
    params: &ColumnParams,
) -> [Column; BLOCK_SIDE * BLOCK_SIDE] {
    let side = BLOCK_SIDE as i32;
    let mut out = [Column::UNKNOWN; BLOCK_SIDE * BLOCK_SIDE];
    let mut state = [ScanState {
        above: None,
        done: false,
        saw_occupied: false,
        saw_free: false,
    }; BLOCK_SIDE * BLOCK_SIDE];
    let occupied_floor_z = params.floor_z_m - params.step_m;
    let mut remaining = BLOCK_SIDE * BLOCK_SIDE;
    let mut bz = top_gz.div_euclid(side);
    while bz * side + side > bottom_gz && remaining > 0 {
        let block: Option<&Block> = map.block(BlockKey::new(b[0], b[1], bz));
        let lz_top = (top_gz - bz * side).min(side - 1);
        for lz in (0..=lz_top).rev() {
            let gz = bz * side + lz;
            let zc = (f64::from(gz) + 0.5) * s;
            for (c, st) in state.iter_mut().enumerate() {
                if st.done {
                    continue;
                }
                let voxel = block.map(|blk| {
                    let i = Block::index(c % BLOCK_SIDE, c / BLOCK_SIDE, lz as usize);
                    (blk.weight[i], blk.tsdf[i], blk.color[i])
                });
                match voxel {
                    Some((w, d, color)) if w > 0.0 => {
                        if d > 0.0 {
                            st.saw_free = true;
                            st.above = Some((d, color));
                        } else {
                            if let Some((da, ca)) = st.above {
                                let h = zc + s - s * f64::from(da) / f64::from(da - d);
                                let class = if h > params.floor_z_m + params.step_m {
                                    ColumnClass::Obstacle
                                } else if h < params.floor_z_m - params.step_m {
                                    ColumnClass::Below
                                } else {
                                    ColumnClass::Floor
                                };
                                out[c] = Column {
                                    class,
                                    height_m: h as f32,
                                    color: if da < -d { ca } else { color },
                                };
                                st.done = true;
                                remaining -= 1;
                                continue;
                            }
                            if zc > occupied_floor_z {
                                st.saw_occupied = true;
                            }
                            st.above = None;
                        }
                    }
                    _ => st.above = None,
                }
            }
        }
        bz -= 1;
    }
    for (c, st) in state.iter().enumerate() {
        if !st.done {
            out[c].class = if st.saw_occupied {
                ColumnClass::Obstacle
            } else if st.saw_free {
                ColumnClass::Void
            } else {
                ColumnClass::Unknown
            };
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::{Room, TABLE_COLOR, default_params};

    #[test]
    fn room_columns_are_floor_table_wall_and_unknown() {
        let map = Room::with_table().build(default_params()).unwrap();
        let grid = ColumnGrid::from_map(&map, ColumnParams::for_robot(0.0, 1.0));
        let floor = grid.at(1.02, 1.02);
        assert_eq!(floor.class, ColumnClass::Floor);
        assert!(floor.height_m.abs() < 0.01, "{floor:?}");
        let table = grid.at(4.0, 2.0);
        assert_eq!(table.class, ColumnClass::Obstacle);
        assert!((table.height_m - 0.75).abs() < 0.01, "{table:?}");
        assert_eq!(table.color, TABLE_COLOR);
        assert_eq!(grid.at(-0.05, 2.0).class, ColumnClass::Obstacle);
        assert_eq!(grid.at(5.8, 3.5).class, ColumnClass::Unknown);
        assert_eq!(grid.at(50.0, 3.5).class, ColumnClass::Unknown);
        let b = grid.known_bounds().unwrap();
        assert!(b[0] < -0.1 && b[2] > 6.1, "{b:?}");
    }

    #[test]
    fn refresh_rescans_only_changed_block_columns_and_equals_a_rebuild() {
        let params = ColumnParams::for_robot(0.0, 1.0);
        let mut map = Room::with_table().build(default_params()).unwrap();
        let mut grid = ColumnGrid::from_map(&map, params);
        assert_eq!(grid.refresh(&map, params), 0);
        // A box appears on the floor at (1.0, 1.0): rewrite the voxels of its block column.
        let boxed = {
            let mut room = Room::with_table();
            room.boxes.push(crate::synth::SolidBox {
                min: [0.9, 0.9, 0.0],
                max: [1.1, 1.1, 0.5],
                color: [10, 200, 10],
            });
            room.build(default_params()).unwrap()
        };
        let key_x = (1.0f64 / 0.4).floor() as i32;
        {
            let mut edit = map.edit();
            for (key, block) in boxed.blocks() {
                if key.x == key_x && key.y == key_x {
                    let slot = edit.allocate(key).unwrap();
                    *edit.block_mut(slot).unwrap() = block.clone();
                }
            }
        }
        let scanned = grid.refresh(&map, params);
        assert_eq!(scanned, 1);
        let full = ColumnGrid::from_map(&map, params);
        assert_eq!(grid.at(1.0, 1.0).class, ColumnClass::Obstacle);
        for j in 0..full.ny {
            for i in 0..full.nx {
                let (a, b) = (grid.cell(i, j).unwrap(), full.cell(i, j).unwrap());
                assert!(
                    a.class == b.class
                        && a.color == b.color
                        && (a.height_m == b.height_m
                            || (a.height_m.is_nan() && b.height_m.is_nan())),
                    "({i}, {j}): {a:?} vs {b:?}"
                );
            }
        }
        // Other parameters: a rebuild.
        let low = ColumnParams {
            cut_z_m: 0.4,
            ..params
        };
        assert_eq!(grid.refresh(&map, low), full.nx * full.ny / 64);
    }

    #[test]
    fn a_low_cut_sees_under_the_table() {
        let map = Room::with_table().build(default_params()).unwrap();
        let params = ColumnParams {
            floor_z_m: 0.0,
            cut_z_m: 0.5,
            step_m: 0.1,
        };
        let grid = ColumnGrid::from_map(&map, params);
        // Below the table top, the table is solid (unobserved inside, occupied near its sides):
        // its centre column holds no observed voxel under the cut but the floor's band.
        let c = grid.at(4.0, 2.0);
        assert_ne!(c.class, ColumnClass::Floor, "{c:?}");
        assert_eq!(grid.at(1.0, 1.0).class, ColumnClass::Floor);
    }
}
