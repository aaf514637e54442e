//! Synthetic maps for tests and benches: a box room with boxes in it (tables, walls,
//! cabinets), written straight into a [`VoxelMap`] as a truncated signed distance, so that
//! nothing here depends on the robot's integration code.
//!
//! Voxels are observed as a depth camera would leave them: free space and the truncation band
//! in front of and just behind every surface are observed, space deeper inside a solid is not,
//! and an optional rectangle of the floor plan is left entirely unobserved (unexplored).

use gta_proto::map::{BLOCK_VOXELS, Block, BlockKey, MapError, MapParams, VoxelMap};

/// An axis-aligned solid box.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SolidBox {
    /// Lowest corner, metres.
    pub min: [f64; 3],
    /// Highest corner, metres.
    pub max: [f64; 3],
    /// Its colour.
    pub color: [u8; 3],
}

impl SolidBox {
    /// Signed distance from `p` to the box (negative inside).
    pub fn sdf(&self, p: [f64; 3]) -> f64 {
        let mut outside = 0.0f64;
        let mut inside = f64::NEG_INFINITY;
        for ((lo, hi), q) in self.min.iter().zip(&self.max).zip(&p) {
            let d = (lo - q).max(q - hi);
            outside += d.max(0.0).powi(2);
            inside = inside.max(d);
        }
        outside.sqrt() + inside.min(0.0)
    }
}

/// A box room: floor at z = 0 over `[0, size_x] × [0, size_y]`, walls all round, a ceiling at
/// `height_m`, and solid boxes inside.
#[derive(Debug, Clone, PartialEq)]
pub struct Room {
    /// Extent along x, metres.
    pub size_x_m: f64,
    /// Extent along y, metres.
    pub size_y_m: f64,
    /// Ceiling height, metres.
    pub height_m: f64,
    /// Solids in the room.
    pub boxes: Vec<SolidBox>,
    /// An `[x_min, y_min, x_max, y_max]` rectangle left unobserved (never seen).
    pub unobserved_xy: Option<[f64; 4]>,
    /// Floor colour.
    pub floor_color: [u8; 3],
    /// Wall colour.
    pub wall_color: [u8; 3],
    /// Ceiling colour.
    pub ceiling_color: [u8; 3],
}

/// Table colour of [`Room::with_table`].
pub const TABLE_COLOR: [u8; 3] = [60, 90, 170];

impl Room {
    /// The standard test room: 6 m × 4 m × 2.5 m with a 1.2 m × 0.8 m table, 0.75 m high, at
    /// `x ∈ [3.4, 4.6], y ∈ [1.6, 2.4]`; the strip `x > 5.2, y > 2.8` is unobserved.
    pub fn with_table() -> Self {
        Self {
            size_x_m: 6.0,
            size_y_m: 4.0,
            height_m: 2.5,
            boxes: vec![SolidBox {
                min: [3.4, 1.6, 0.0],
                max: [4.6, 2.4, 0.75],
                color: TABLE_COLOR,
            }],
            unobserved_xy: Some([5.2, 2.8, 6.5, 4.5]),
            floor_color: [170, 130, 90],
            wall_color: [205, 200, 190],
            ceiling_color: [235, 235, 235],
        }
    }

    /// A large room for benches: `side_m × side_m`, with `n` pillars and tables spread on a
    /// regular pattern.
    pub fn large(side_m: f64, n: usize) -> Self {
        let mut boxes = Vec::with_capacity(n);
        let per_row = (n as f64).sqrt().ceil().max(1.0) as usize;
        let pitch = side_m / (per_row as f64 + 1.0);
        for i in 0..n {
            let cx = pitch * ((i % per_row) as f64 + 1.0);
            let cy = pitch * ((i / per_row) as f64 + 1.0);
            let (half, top) = if i % 2 == 0 {
                ([0.6, 0.4], 0.75)
            } else {
                ([0.2, 0.2], 2.5)
            };
            boxes.push(SolidBox {
                min: [cx - half[0], cy - half[1], 0.0],
                max: [cx + half[0], cy + half[1], top],
                color: if i % 2 == 0 {
                    TABLE_COLOR
                } else {
                    [120, 120, 120]
                },
            });
        }
        Self {
            size_x_m: side_m,
            size_y_m: side_m,
            height_m: 2.5,
            boxes,
            unobserved_xy: None,
            floor_color: [170, 130, 90],
            wall_color: [205, 200, 190],
            ceiling_color: [235, 235, 235],
        }
    }

    /// Signed distance of the scene at `p` (positive in free space) and the colour of the
    /// nearest surface.
    pub fn sdf(&self, p: [f64; 3]) -> (f64, [u8; 3]) {
        let faces = [
            (p[2], self.floor_color),
            (self.height_m - p[2], self.ceiling_color),
            (p[0], self.wall_color),
            (self.size_x_m - p[0], self.wall_color),
            (p[1], self.wall_color),
            (self.size_y_m - p[1], self.wall_color),
        ];
        let mut best = faces[0];
        for f in &faces[1..] {
            if f.0 < best.0 {
                best = *f;
            }
        }
        for b in &self.boxes {
            let d = b.sdf(p);
            if d < best.0 {
                best = (d, b.color);
            }
        }
        best
    }

    fn observed(&self, p: [f64; 3], sdf: f64, truncation_m: f64) -> bool {
        if sdf <= -truncation_m {
            return false;
        }
        !self
            .unobserved_xy
            .is_some_and(|r| p[0] >= r[0] && p[1] >= r[1] && p[0] <= r[2] && p[1] <= r[3])
    }

    /// The room as a map with the given resolution: every block that touches the room (walls,
    /// floor and ceiling included, with their truncation band) is allocated in one edit.
    pub fn build(&self, params: MapParams) -> Result<VoxelMap, MapError> {
        let mut map = VoxelMap::new(params);
        let trunc = f64::from(params.truncation_m);
        let block_m = f64::from(params.block_size_m());
        let lo = [-trunc, -trunc, -trunc].map(|v| (v / block_m).floor() as i32);
        let hi = [
            self.size_x_m + trunc,
            self.size_y_m + trunc,
            self.height_m + trunc,
        ]
        .map(|v| (v / block_m).floor() as i32);
        let mut edit = map.edit();
        for bz in lo[2]..=hi[2] {
            for by in lo[1]..=hi[1] {
                for bx in lo[0]..=hi[0] {
                    let key = BlockKey::new(bx, by, bz);
                    let slot = edit.allocate(key)?;
                    let Some(block) = edit.block_mut(slot) else {
                        continue;
                    };
                    self.fill_block(params, key, block);
                }
            }
        }
        Ok(map)
    }

    fn fill_block(&self, params: MapParams, key: BlockKey, block: &mut Block) {
        let trunc = f64::from(params.truncation_m);
        let o = key.origin_voxel();
        for i in 0..BLOCK_VOXELS {
            let [x, y, z] = Block::coords(i);
            let c = params.voxel_center([o[0] + x as i32, o[1] + y as i32, o[2] + z as i32]);
            let (d, color) = self.sdf(c);
            if self.observed(c, d, trunc) {
                block.tsdf[i] = d.clamp(-trunc, trunc) as f32;
                block.weight[i] = 1.0;
                block.color[i] = color;
            }
        }
    }
}

/// Four walls, `thickness_m` thick and 2.5 m high, closing the square `[lo, hi]²` in x and y
/// (a closet with no door: its floor is observed but cannot be reached).
pub fn closet(lo: f64, hi: f64, thickness_m: f64) -> [SolidBox; 4] {
    let wall = |min: [f64; 3], max: [f64; 3]| SolidBox {
        min,
        max,
        color: [90, 90, 90],
    };
    let t = thickness_m;
    [
        wall([lo, lo, 0.0], [hi, lo + t, 2.5]),
        wall([lo, hi - t, 0.0], [hi, hi, 2.5]),
        wall([lo, lo, 0.0], [lo + t, hi, 2.5]),
        wall([hi - t, lo, 0.0], [hi, hi, 2.5]),
    ]
}

/// The standard map resolution (DESIGN §5): 5 cm voxels, 15 cm truncation.
pub fn default_params() -> MapParams {
    MapParams {
        voxel_size_m: 0.05,
        truncation_m: 0.15,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gta_proto::map::Occupancy;

    #[test]
    fn room_has_floor_table_and_unknown_corner() {
        let map = Room::with_table().build(default_params()).unwrap();
        let h = |x, y| map.top_surface_height(x, y, 1.5);
        assert!(
            h(1.0, 1.0).is_some_and(|z| z.abs() < 0.01),
            "{:?}",
            h(1.0, 1.0)
        );
        assert!(h(4.0, 2.0).is_some_and(|z| (z - 0.75).abs() < 0.01));
        assert_eq!(map.occupancy_at([1.0, 1.0, 1.0]), Occupancy::Free);
        assert_eq!(map.occupancy_at([5.8, 3.5, 1.0]), Occupancy::Unknown);
        assert_eq!(map.occupancy_at([4.0, 2.0, 0.3]), Occupancy::Unknown);
        let hit = map
            .ray_cast([1.0, 2.0, 0.5], [1.0, 0.0, 0.0], 10.0)
            .unwrap();
        assert!((hit.point[0] - 3.4).abs() < 0.01, "{hit:?}");
        assert_eq!(hit.color, TABLE_COLOR);
    }
}
