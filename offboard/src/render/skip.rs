//! Ray casting that skips empty blocks, for rendering many rays.
//!
//! [`VoxelMap::ray_cast`] marches in steps of at most `0.8 · truncation` through observed free
//! space, which is most of a room. Here every allocated block whose 512 voxels are all
//! observed with the distance at the truncation (so no surface can lie inside it) is marked
//! empty, and a ray walks the block grid (3D DDA), calling `ray_cast` only on the runs of
//! non-empty blocks, widened by two voxels on each side so that a crossing in an interpolation
//! cell across a block border is still bracketed. Unallocated blocks hold nothing known and are
//! skipped too (as `ray_cast` does). The hits are those of `ray_cast`, up to where its samples
//! fall.

use gta_proto::map::{BLOCK_VOXELS, RayHit, VoxelMap};

const UNALLOCATED: u8 = 0;
const EMPTY: u8 = 1;
const BUSY: u8 = 2;

/// A map with its empty blocks marked.
#[derive(Debug)]
pub struct SkipCaster<'a> {
    map: &'a VoxelMap,
    lo: [i32; 3],
    dims: [usize; 3],
    class: Vec<u8>,
    block_m: f64,
    voxel_m: f64,
}

impl<'a> SkipCaster<'a> {
    /// Marks the empty blocks of `map` (one pass over all voxels).
    pub fn new(map: &'a VoxelMap) -> Self {
        let voxel_m = f64::from(map.params().voxel_size_m);
        let block_m = f64::from(map.params().block_size_m());
        let trunc = map.params().truncation_m;
        let Some((lo, hi)) = map.block_bounds() else {
            return Self {
                map,
                lo: [0; 3],
                dims: [0; 3],
                class: Vec::new(),
                block_m,
                voxel_m,
            };
        };
        let lo = [lo.x, lo.y, lo.z];
        let dims = [
            (hi.x - lo[0] + 1) as usize,
            (hi.y - lo[1] + 1) as usize,
            (hi.z - lo[2] + 1) as usize,
        ];
        let mut class = vec![UNALLOCATED; dims[0] * dims[1] * dims[2]];
        for (key, block) in map.blocks() {
            let empty = (0..BLOCK_VOXELS)
                .all(|i| block.weight[i] > 0.0 && block.tsdf[i] >= trunc * (1.0 - 1e-6));
            let i = ((key.z - lo[2]) as usize * dims[1] + (key.y - lo[1]) as usize) * dims[0]
                + (key.x - lo[0]) as usize;
            class[i] = if empty { EMPTY } else { BUSY };
        }
        Self {
            map,
            lo,
            dims,
            class,
            block_m,
            voxel_m,
        }
    }

    /// The map.
    pub fn map(&self) -> &VoxelMap {
        self.map
    }

    fn class_of(&self, k: [i64; 3]) -> u8 {
        let mut idx = 0usize;
        for axis in (0..3).rev() {
            let c = k[axis] - i64::from(self.lo[axis]);
            if c < 0 || c >= self.dims[axis] as i64 {
                return UNALLOCATED;
            }
            idx = idx * self.dims[axis] + c as usize;
        }
        self.class[idx]
    }

    /// The first surface along the ray, as [`VoxelMap::ray_cast`] finds it; `dir` need not be
    /// unit length.
    pub fn cast(&self, origin: [f64; 3], dir: [f64; 3], max_distance_m: f64) -> Option<RayHit> {
        let n = (dir[0] * dir[0] + dir[1] * dir[1] + dir[2] * dir[2]).sqrt();
        let valid = n.is_finite()
            && n > 0.0
            && max_distance_m.is_finite()
            && max_distance_m > 0.0
            && origin.iter().all(|v| v.is_finite());
        if !valid || self.class.is_empty() {
            return None;
        }
        let d = dir.map(|v| v / n);
        // Clip to the box of the block grid.
        let box_lo = [0, 1, 2].map(|a| f64::from(self.lo[a]) * self.block_m);
        let box_hi =
            [0, 1, 2].map(|a| (f64::from(self.lo[a]) + self.dims[a] as f64) * self.block_m);
        let (mut t0, mut t1) = (0.0f64, max_distance_m);
        for a in 0..3 {
            if d[a] == 0.0 {
                if origin[a] < box_lo[a] || origin[a] > box_hi[a] {
                    return None;
                }
                continue;
            }
            let p = (box_lo[a] - origin[a]) / d[a];
            let q = (box_hi[a] - origin[a]) / d[a];
            t0 = t0.max(p.min(q));
            t1 = t1.min(p.max(q));
        }
        if t0 > t1 {
            return None;
        }
        // 3D DDA over blocks from t0.
        let start = [0, 1, 2].map(|a| origin[a] + (t0 + 1e-9) * d[a]);
        let mut k = [0, 1, 2].map(|a| (start[a] / self.block_m).floor() as i64);
        let step = [0, 1, 2].map(|a| if d[a] > 0.0 { 1i64 } else { -1 });
        let mut t_next = [0, 1, 2].map(|a| {
            if d[a] == 0.0 {
                f64::INFINITY
            } else {
                let face = (k[a] + i64::from(d[a] > 0.0)) as f64 * self.block_m;
                (face - origin[a]) / d[a]
            }
        });
        let t_delta = [0, 1, 2].map(|a| {
            if d[a] == 0.0 {
                f64::INFINITY
            } else {
                self.block_m / d[a].abs()
            }
        });
        let margin = 2.0 * self.voxel_m;
        let mut t = t0;
        let mut run: Option<f64> = None;
        loop {
            let t_out = t_next[0].min(t_next[1]).min(t_next[2]).min(t1);
            let busy = self.class_of(k) == BUSY;
            match (busy, run) {
                (true, None) => run = Some(t),
                (false, Some(ts)) => {
                    if let Some(hit) = self.cast_run(origin, d, ts - margin, t + margin, t1) {
                        return Some(hit);
                    }
                    run = None;
                }
                _ => {}
            }
            if t_out >= t1 {
                break;
            }
            t = t_out;
            let a = if t_next[0] <= t_next[1] && t_next[0] <= t_next[2] {
                0
            } else if t_next[1] <= t_next[2] {
                1
            } else {
                2
            };
            k[a] += step[a];
            t_next[a] += t_delta[a];
        }
        run.and_then(|ts| self.cast_run(origin, d, ts - margin, t1, t1))
    }

    fn cast_run(&self, o: [f64; 3], d: [f64; 3], ta: f64, tb: f64, t_max: f64) -> Option<RayHit> {
        let ta = ta.max(0.0);
        let tb = tb.min(t_max);
        if tb <= ta {
            return None;
        }
        let start = [0, 1, 2].map(|a| o[a] + ta * d[a]);
        let mut hit = self.map.ray_cast(start, d, tb - ta)?;
        hit.distance_m += ta;
        Some(hit)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::{Room, default_params};
    use gta_proto::map::BlockKey;

    fn is_empty(c: &SkipCaster<'_>, key: BlockKey) -> bool {
        c.class_of([key.x, key.y, key.z].map(i64::from)) == EMPTY
    }

    /// `(hits, rays, mismatches)` over a fixed fan of rays.
    fn compare(room: &Room) -> (usize, usize, usize) {
        let map = room.build(default_params()).unwrap();
        let c = SkipCaster::new(&map);
        // The middle of the room, 1.2 m up, is free space far from every surface.
        assert!(is_empty(&c, BlockKey::new(5, 5, 3)));
        let (mut hits, mut n, mut bad) = (0, 0, 0);
        for i in 0..600 {
            let a = f64::from(i) * 0.37;
            let b = f64::from(i % 23) * 0.13 - 1.4;
            let dir = [a.cos() * b.cos(), a.sin() * b.cos(), b.sin()];
            let o = [
                0.5 + f64::from(i % 11) * 0.45,
                0.4 + f64::from(i % 7) * 0.5,
                0.3 + f64::from(i % 5) * 0.4,
            ];
            n += 1;
            match (map.ray_cast(o, dir, 8.0), c.cast(o, dir, 8.0)) {
                (None, None) => {}
                (Some(p), Some(f)) if (p.distance_m - f.distance_m).abs() < 2e-3 => hits += 1,
                _ => bad += 1,
            }
        }
        (hits, n, bad)
    }

    #[test]
    fn hits_match_plain_ray_casting() {
        // Everything observed: the same hits.
        let mut room = Room::with_table();
        room.unobserved_xy = None;
        let (hits, n, bad) = compare(&room);
        assert_eq!(bad, 0);
        assert!(hits > n / 2, "{hits} of {n}");
        // Next to unobserved space, where a sample falling on an unobserved voxel breaks the
        // bracket, the two may differ for rays grazing the unknown border; rarely.
        let (_, n, bad) = compare(&Room::with_table());
        assert!(bad * 50 <= n, "{bad} of {n}");
    }
}
