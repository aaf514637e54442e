//! Point and ray queries: interpolated signed distance, ray casting, the top surface under a
//! point, and free / occupied / unknown.
//!
//! All positions are world points in metres (`f64`). Interpolation runs over voxel centres
//! (`(g + ½)·s`), so a query point has eight surrounding centres that may lie in up to eight
//! different blocks. A query that needs a voxel that is not allocated or not observed (weight 0)
//! has no answer rather than a made-up one.

use super::storage::{BLOCK_SIDE, Block, BlockKey, MAX_BLOCK_COORD, VoxelMap, floor};

/// What the map knows about a point (see [`VoxelMap::occupancy_at`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Occupancy {
    /// The voxel holding the point is unallocated or was never observed.
    Unknown,
    /// Observed and in front of the surface (stored distance `> 0`).
    Free,
    /// Observed and at or behind the surface (stored distance `<= 0`).
    Occupied,
}

/// The map's field at a point, trilinearly interpolated from the eight surrounding voxel centres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SdfSample {
    /// Truncated signed distance, metres.
    pub sdf: f32,
    /// Gradient of the interpolated distance (metres per metre, so near the surface and inside
    /// the truncation band about a unit vector pointing to the free side). Zero where the field
    /// is flat, e.g. in the clamped `±truncation` plateaus.
    pub gradient: [f32; 3],
    /// Colour, interpolated per channel and rounded.
    pub color: [u8; 3],
}

/// The first surface a ray meets (see [`VoxelMap::ray_cast`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RayHit {
    /// Distance from the origin along the (normalised) direction, metres.
    pub distance_m: f64,
    /// The hit point, metres.
    pub point: [f64; 3],
    /// Unit surface normal pointing to the free side (the interpolated gradient at the hit);
    /// zero if the gradient vanishes there.
    pub normal: [f64; 3],
    /// Surface colour at the hit.
    pub color: [u8; 3],
}

/// Step, as a fraction of the known positive distance, that ray marching takes in free space.
/// Below 1 so that a distance that overestimates the true one a little (projective TSDF) still
/// does not jump over the zero crossing.
const SAFE_STEP_FRACTION: f64 = 0.8;
/// Regula falsi iterations that refine a bracketed zero crossing.
const REFINE_ITERATIONS: usize = 4;

/// Corner `c` of an interpolation cell sits at offset `(c & 1, (c >> 1) & 1, (c >> 2) & 1)`.
struct Corners {
    tsdf: [f32; 8],
    color: [[u8; 3]; 8],
}

#[inline]
fn observed(weight: f32) -> bool {
    weight > 0.0
}

/// The cell of voxel centres around `p`: its lowest corner voxel and the fractional position in
/// it (each in `[0, 1)`). `None` for non-finite or far out-of-range points.
fn cell_of(voxel_size_m: f32, p: [f64; 3]) -> Option<([i32; 3], [f64; 3])> {
    let s = f64::from(voxel_size_m);
    let limit = f64::from(MAX_BLOCK_COORD) * BLOCK_SIDE as f64 - 2.0;
    let mut g = [0i32; 3];
    let mut f = [0f64; 3];
    for axis in 0..3 {
        let u = p[axis] / s - 0.5;
        let fl = floor(u);
        if !fl.is_finite() || fl.abs() >= limit {
            return None;
        }
        g[axis] = fl as i32;
        f[axis] = u - fl;
    }
    Some((g, f))
}

/// Trilinear weights of the eight corners at fractional position `f`.
fn corner_weights(f: [f64; 3]) -> [f64; 8] {
    let mut w = [0.0; 8];
    for (c, wc) in w.iter_mut().enumerate() {
        let wx = if c & 1 == 1 { f[0] } else { 1.0 - f[0] };
        let wy = if c & 2 == 2 { f[1] } else { 1.0 - f[1] };
        let wz = if c & 4 == 4 { f[2] } else { 1.0 - f[2] };
        *wc = wx * wy * wz;
    }
    w
}

fn trilinear(v: &[f32; 8], f: [f64; 3]) -> f64 {
    corner_weights(f)
        .iter()
        .zip(v)
        .map(|(w, &x)| w * f64::from(x))
        .sum()
}

/// Gradient (per voxel) of the trilinear interpolant of `v` at `f`.
fn trilinear_gradient(v: &[f32; 8], f: [f64; 3]) -> [f64; 3] {
    let mut grad = [0.0; 3];
    for (axis, g) in grad.iter_mut().enumerate() {
        let bit = 1 << axis;
        for c in (0..8).filter(|c| c & bit == 0) {
            // Weight of this edge: the product of the other two axes' weights.
            let mut w = 1.0;
            for other in (0..3).filter(|&o| o != axis) {
                w *= if c & (1 << other) != 0 {
                    f[other]
                } else {
                    1.0 - f[other]
                };
            }
            *g += w * (f64::from(v[c | bit]) - f64::from(v[c]));
        }
    }
    grad
}

fn normalised(v: [f64; 3]) -> Option<[f64; 3]> {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    (n.is_finite() && n > 0.0).then(|| v.map(|x| x / n))
}

impl VoxelMap {
    /// The eight voxels of the cell whose lowest corner is `g0`, if all are observed.
    fn corners(&self, g0: [i32; 3]) -> Option<Corners> {
        let mut out = Corners {
            tsdf: [0.0; 8],
            color: [[0; 3]; 8],
        };
        let (key0, local0) = BlockKey::of_voxel(g0);
        let [lx, ly, lz] = Block::coords(local0);
        if lx + 1 < BLOCK_SIDE && ly + 1 < BLOCK_SIDE && lz + 1 < BLOCK_SIDE {
            // The whole cell lies in one block.
            let block = self.block(key0)?;
            for c in 0..8 {
                let i = Block::index(lx + (c & 1), ly + ((c >> 1) & 1), lz + (c >> 2));
                if !observed(block.weight[i]) {
                    return None;
                }
                out.tsdf[c] = block.tsdf[i];
                out.color[c] = block.color[i];
            }
            return Some(out);
        }
        let mut cached: Option<(BlockKey, &Block)> = None;
        for c in 0..8 {
            let g = [
                g0[0] + (c & 1) as i32,
                g0[1] + ((c >> 1) & 1) as i32,
                g0[2] + (c >> 2) as i32,
            ];
            let (key, i) = BlockKey::of_voxel(g);
            let block = match cached {
                Some((k, b)) if k == key => b,
                _ => {
                    let b = self.block(key)?;
                    cached = Some((key, b));
                    b
                }
            };
            if !observed(block.weight[i]) {
                return None;
            }
            out.tsdf[c] = block.tsdf[i];
            out.color[c] = block.color[i];
        }
        Some(out)
    }

    /// Truncated signed distance at `p` (metres), trilinearly interpolated over the eight voxel
    /// centres around `p` (across block borders). `None` if any of them is unallocated or
    /// unobserved, or `p` is not finite. Exact for a field that is linear over the cell.
    pub fn sdf_at(&self, p: [f64; 3]) -> Option<f32> {
        let (g0, f) = cell_of(self.params().voxel_size_m, p)?;
        let corners = self.corners(g0)?;
        Some(trilinear(&corners.tsdf, f) as f32)
    }

    /// Distance, gradient and colour at `p`, all from the same eight voxels as
    /// [`VoxelMap::sdf_at`] (and `None` in the same cases). For shading and rendering.
    pub fn sample_at(&self, p: [f64; 3]) -> Option<SdfSample> {
        let s = f64::from(self.params().voxel_size_m);
        let (g0, f) = cell_of(self.params().voxel_size_m, p)?;
        let corners = self.corners(g0)?;
        let grad = trilinear_gradient(&corners.tsdf, f);
        let w = corner_weights(f);
        let mut color = [0u8; 3];
        for (ch, out) in color.iter_mut().enumerate() {
            let v: f64 = w
                .iter()
                .zip(&corners.color)
                .map(|(wc, rgb)| wc * f64::from(rgb[ch]))
                .sum();
            *out = v.round().clamp(0.0, 255.0) as u8;
        }
        Some(SdfSample {
            sdf: trilinear(&corners.tsdf, f) as f32,
            gradient: grad.map(|g| (g / s) as f32),
            color,
        })
    }

    /// Whether the point is free, occupied or unknown, from the single voxel whose cell contains
    /// `p` (no interpolation, so it answers wherever that voxel is observed). Threshold: the
    /// stored distance `<= 0` (the voxel centre is on or behind the surface) is
    /// [`Occupancy::Occupied`], `> 0` is [`Occupancy::Free`]; an unallocated or unobserved voxel
    /// (weight 0), a non-finite or out-of-range `p`, is [`Occupancy::Unknown`]. Space further
    /// behind a surface than the truncation band is normally never observed, so it is unknown.
    pub fn occupancy_at(&self, p: [f64; 3]) -> Occupancy {
        let Some(g) = self.params().voxel_of(p) else {
            return Occupancy::Unknown;
        };
        match self.voxel(g) {
            Some(v) if observed(v.weight) => {
                if v.tsdf <= 0.0 {
                    Occupancy::Occupied
                } else {
                    Occupancy::Free
                }
            }
            _ => Occupancy::Unknown,
        }
    }

    /// The first surface along the ray from `origin` in direction `dir` (need not be unit
    /// length) within `max_distance_m`: the first zero crossing from positive (free) to
    /// non-positive distance, located by linear interpolation between the two samples that
    /// bracket it and refined by a few regula falsi steps on the interpolated field.
    ///
    /// Marching: in known free space the step is `max(voxel, 0.8·sdf)`, which never passes a
    /// surface whose distance field the map holds (a crossing is always bracketed by two
    /// samples at most one voxel apart near the surface, and no step exceeds
    /// `0.8·truncation`); in unknown space (unobserved voxels) it is one voxel, and unallocated
    /// blocks are skipped whole (nothing in them is known). A long step from free space that
    /// lands in unknown space is walked again in half voxels, so a surface observed only as a
    /// thin band (floor at grazing incidence) is not stepped over. Crossings from negative to positive
    /// (leaving an object, e.g. when the origin is inside one) are not hits; neither is a
    /// positive sample followed by unknown space.
    ///
    /// Returns `None` when nothing is hit, and for invalid input: a non-finite origin or
    /// direction, a zero direction, or a `max_distance_m` that is not finite and positive.
    pub fn ray_cast(&self, origin: [f64; 3], dir: [f64; 3], max_distance_m: f64) -> Option<RayHit> {
        if !(origin.iter().all(|x| x.is_finite()) && max_distance_m.is_finite()) {
            return None;
        }
        if max_distance_m <= 0.0 {
            return None;
        }
        let dir = normalised(dir)?;
        let s = f64::from(self.params().voxel_size_m);
        let block_m = s * BLOCK_SIDE as f64;
        let at = |t: f64| -> [f64; 3] {
            [
                origin[0] + t * dir[0],
                origin[1] + t * dir[1],
                origin[2] + t * dir[2],
            ]
        };

        // Clip to the box of allocated blocks: nothing outside it is known.
        let (lo, hi) = self.block_bounds()?;
        let box_lo = [lo.x, lo.y, lo.z].map(|k| f64::from(k) * block_m);
        let box_hi = [hi.x, hi.y, hi.z].map(|k| f64::from(k + 1) * block_m);
        let (mut t_enter, mut t_exit) = (0.0f64, max_distance_m);
        for axis in 0..3 {
            if dir[axis] == 0.0 {
                if origin[axis] < box_lo[axis] || origin[axis] > box_hi[axis] {
                    return None;
                }
                continue;
            }
            let a = (box_lo[axis] - origin[axis]) / dir[axis];
            let b = (box_hi[axis] - origin[axis]) / dir[axis];
            t_enter = t_enter.max(a.min(b));
            t_exit = t_exit.min(a.max(b));
        }
        if t_enter > t_exit {
            return None;
        }

        let min_advance = 1e-3 * s;
        let fine = 0.5 * s;
        let mut t = t_enter;
        let mut prev: Option<(f64, f64)> = None;
        // After a long step from free space landed in unknown space, the stretch up to there is
        // walked again in half voxels: a thin band of observed surface (floor seen at grazing
        // incidence: the clamped distance right above it, nothing observed below) lies between.
        let mut fine_until = f64::NEG_INFINITY;
        loop {
            let p = at(t);
            let step = if let Some(d) = self.sdf_at(p) {
                let d = f64::from(d);
                if let Some((tp, dp)) = prev
                    && dp > 0.0
                    && d <= 0.0
                {
                    return Some(self.refine_hit(origin, dir, (tp, dp), (t, d)));
                }
                prev = Some((t, d));
                if t < fine_until {
                    fine
                } else {
                    s.max(SAFE_STEP_FRACTION * d.abs())
                }
            } else {
                if let Some((tp, dp)) = prev
                    && dp > 0.0
                    && t - tp > fine + min_advance
                {
                    fine_until = t;
                    t = tp + fine;
                    continue;
                }
                prev = None;
                self.unallocated_exit(origin, dir, t).unwrap_or(s)
            };
            if t >= t_exit {
                return None;
            }
            t = (t + step.max(min_advance)).min(t_exit);
        }
    }

    /// If the point at `t` along the ray lies in an unallocated block (so nothing in that block
    /// is known), the distance from `t` to just past where the ray leaves that block.
    fn unallocated_exit(&self, origin: [f64; 3], dir: [f64; 3], t: f64) -> Option<f64> {
        let p = [0, 1, 2].map(|k| origin[k] + t * dir[k]);
        let (key, _) = BlockKey::of_voxel(self.params().voxel_of(p)?);
        if self.block(key).is_some() {
            return None;
        }
        let block_m = f64::from(self.params().block_size_m());
        let k = [key.x, key.y, key.z];
        let mut exit = f64::INFINITY;
        for axis in 0..3 {
            if dir[axis] != 0.0 {
                let face = if dir[axis] > 0.0 {
                    k[axis] + 1
                } else {
                    k[axis]
                };
                exit = exit.min((f64::from(face) * block_m - origin[axis]) / dir[axis]);
            }
        }
        Some((exit - t).max(0.0) + 1e-3 * f64::from(self.params().voxel_size_m))
    }

    /// The zero crossing between `a` (positive) and `b` (non-positive), as a hit.
    fn refine_hit(&self, origin: [f64; 3], dir: [f64; 3], a: (f64, f64), b: (f64, f64)) -> RayHit {
        let at = |t: f64| -> [f64; 3] {
            [
                origin[0] + t * dir[0],
                origin[1] + t * dir[1],
                origin[2] + t * dir[2],
            ]
        };
        let ((mut ta, mut da), (mut tb, mut db)) = (a, b);
        let interpolate = |ta: f64, da: f64, tb: f64, db: f64| ta + da / (da - db) * (tb - ta);
        let mut t = interpolate(ta, da, tb, db);
        for _ in 0..REFINE_ITERATIONS {
            let Some(d) = self.sdf_at(at(t)) else { break };
            let d = f64::from(d);
            if d == 0.0 {
                break;
            }
            if d > 0.0 {
                (ta, da) = (t, d);
            } else {
                (tb, db) = (t, d);
            }
            t = interpolate(ta, da, tb, db);
        }
        let point = at(t);
        // Both bracket ends are known, the refined point normally is too; if not, take the
        // surface attributes from the nearer known end.
        let sample = self
            .sample_at(point)
            .or_else(|| self.sample_at(at(if t - ta < tb - t { ta } else { tb })));
        let (normal, color) = sample.map_or(([0.0; 3], [0; 3]), |s| {
            (
                normalised(s.gradient.map(f64::from)).unwrap_or([0.0; 3]),
                s.color,
            )
        });
        RayHit {
            distance_m: t,
            point,
            normal,
            color,
        }
    }

    /// Height (world z, metres) of the highest upward-facing surface at `(x, y)` strictly below
    /// `z_max`: the first crossing from free above to occupied below met going down from
    /// `z_max`. If `z_max` is inside an object, the top of that object (above `z_max`) does not
    /// count and the search goes on below it. `None` if there is no such surface in the map, or
    /// for non-finite `x`, `y` or a NaN `z_max` (`+∞` means the top of the map).
    ///
    /// The field is the one [`VoxelMap::sdf_at`] interpolates: along a vertical line it is
    /// linear between two voxel-centre levels, so the column is walked level by level (the
    /// bilinear mix of the four voxel columns around `(x, y)`) and the crossing found exactly
    /// between the two levels that bracket it, where [`VoxelMap::ray_cast`] would march and
    /// refine. A level with an unobserved voxel among its four is unknown: a crossing is never
    /// taken across it (a positive level followed by unknown space is no surface).
    pub fn top_surface_height(&self, x: f64, y: f64, z_max: f64) -> Option<f64> {
        BlockCache::new(self).top_surface_height(x, y, z_max)
    }
}

/// A map's blocks looked up by key with the last few kept: for runs of nearby queries (the
/// columns of a grid row), which then mostly skip the map's hash index. Answers exactly what
/// the map's own queries answer.
pub struct BlockCache<'m> {
    map: &'m VoxelMap,
    slots: [Option<(BlockKey, Option<&'m Block>)>; 16],
}

impl std::fmt::Debug for BlockCache<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BlockCache")
            .field("kept", &self.slots.iter().flatten().count())
            .finish_non_exhaustive()
    }
}

impl<'m> BlockCache<'m> {
    /// An empty cache over `map`.
    pub fn new(map: &'m VoxelMap) -> Self {
        Self {
            map,
            slots: [None; 16],
        }
    }

    /// The map.
    pub fn map(&self) -> &'m VoxelMap {
        self.map
    }

    /// [`VoxelMap::block`].
    #[inline]
    pub fn block(&mut self, key: BlockKey) -> Option<&'m Block> {
        let h = (key.x as u32)
            .wrapping_mul(0x9e37_79b1)
            .wrapping_add((key.y as u32).wrapping_mul(0x85eb_ca77))
            .wrapping_add((key.z as u32).wrapping_mul(0xc2b2_ae3d));
        let slot = &mut self.slots[(h >> 28) as usize];
        match *slot {
            Some((k, b)) if k == key => b,
            _ => {
                let b = self.map.block(key);
                *slot = Some((key, b));
                b
            }
        }
    }

    /// [`VoxelMap::top_surface_height`].
    pub fn top_surface_height(&mut self, x: f64, y: f64, z_max: f64) -> Option<f64> {
        if !(x.is_finite() && y.is_finite()) || z_max.is_nan() {
            return None;
        }
        let map = self.map;
        let (lo, hi) = map.block_bounds()?;
        let block_m = f64::from(map.params().block_size_m());
        let top = f64::from(hi.z + 1) * block_m;
        let bottom = f64::from(lo.z) * block_m;
        let start = z_max.min(top);
        if start <= bottom {
            return None;
        }
        let (g, f) = cell_of(map.params().voxel_size_m, [x, y, start])?;
        let s = f64::from(map.params().voxel_size_m);
        let mut levels = ColumnLevels::new(self, [g[0], g[1]], [f[0], f[1]]);
        // The start itself, inside the cell between levels g.z and g.z + 1.
        let mut prev = match (levels.at(g[2]), levels.at(g[2] + 1)) {
            (Some(a), Some(b)) => Some((start, a + f[2] * (b - a))),
            _ => None,
        };
        let lowest = lo.z * BLOCK_SIDE as i32;
        for k in (lowest..=g[2]).rev() {
            let Some(d) = levels.at(k) else {
                prev = None;
                continue;
            };
            let z = (f64::from(k) + 0.5) * s;
            if let Some((zp, dp)) = prev
                && dp > 0.0
                && d <= 0.0
            {
                return Some(zp + dp / (dp - d) * (z - zp));
            }
            prev = Some((z, d));
        }
        None
    }
}

/// The interpolated field of one vertical line through a map, level by level: the bilinear mix
/// of the four voxel columns around it at each voxel-centre height, with the blocks of the
/// current block layer looked up once.
struct ColumnLevels<'c, 'm> {
    cache: &'c mut BlockCache<'m>,
    /// Per corner column `c` (offset `(c & 1, c >> 1)` from the lowest): its block column and
    /// its local `(x, y)` in it.
    keys: [[i32; 2]; 4],
    local: [[usize; 2]; 4],
    /// Weights of the four columns.
    w: [f64; 4],
    /// The block layer (block z) `blocks` holds, and its block for each corner column.
    layer: Option<i32>,
    blocks: [Option<&'m Block>; 4],
}

impl<'c, 'm> ColumnLevels<'c, 'm> {
    /// The line through the cell of voxel columns whose lowest is `g`, at fraction `f` in it.
    fn new(cache: &'c mut BlockCache<'m>, g: [i32; 2], f: [f64; 2]) -> Self {
        let side = BLOCK_SIDE as i32;
        let mut keys = [[0; 2]; 4];
        let mut local = [[0; 2]; 4];
        for c in 0..4 {
            let v = [g[0] + (c & 1) as i32, g[1] + (c >> 1) as i32];
            keys[c] = v.map(|a| a.div_euclid(side));
            local[c] = v.map(|a| a.rem_euclid(side) as usize);
        }
        Self {
            cache,
            keys,
            local,
            w: [
                (1.0 - f[0]) * (1.0 - f[1]),
                f[0] * (1.0 - f[1]),
                (1.0 - f[0]) * f[1],
                f[0] * f[1],
            ],
            layer: None,
            blocks: [None; 4],
        }
    }

    /// The field at voxel level `k` (height `(k + ½)·s`); `None` if any of its four voxels is
    /// unallocated or unobserved.
    fn at(&mut self, k: i32) -> Option<f64> {
        let side = BLOCK_SIDE as i32;
        let layer = k.div_euclid(side);
        if self.layer != Some(layer) {
            // Usually all four columns lie in one block column: each block is looked up once.
            for c in 0..4 {
                self.blocks[c] = if let Some(e) = (0..c).find(|&e| self.keys[e] == self.keys[c]) {
                    self.blocks[e]
                } else {
                    let [x, y] = self.keys[c];
                    self.cache.block(BlockKey::new(x, y, layer))
                };
            }
            self.layer = Some(layer);
        }
        let lz = k.rem_euclid(side) as usize;
        let mut v = 0.0;
        for c in 0..4 {
            let block = self.blocks[c]?;
            let i = Block::index(self.local[c][0], self.local[c][1], lz);
            if !observed(block.weight[i]) {
                return None;
            }
            v += self.w[c] * f64::from(block.tsdf[i]);
        }
        Some(v)
    }
}

/// [`VoxelMap::occupancy_at`] down one vertical line (a column's band), with the block layer
/// last looked up kept.
pub(crate) struct OccupancyColumn<'c, 'm> {
    cache: &'c mut BlockCache<'m>,
    /// The line's voxel column: its block column and local `(x, y)`; `None` outside the range
    /// of voxel indices (everything there is unknown).
    column: Option<([i32; 2], [usize; 2])>,
    last: Option<(i32, Option<&'m Block>)>,
}

impl<'c, 'm> OccupancyColumn<'c, 'm> {
    pub(crate) fn new(cache: &'c mut BlockCache<'m>, x: f64, y: f64) -> Self {
        let side = BLOCK_SIDE as i32;
        let column = cache.map().params().voxel_of([x, y, 0.0]).map(|g| {
            (
                [g[0].div_euclid(side), g[1].div_euclid(side)],
                [
                    g[0].rem_euclid(side) as usize,
                    g[1].rem_euclid(side) as usize,
                ],
            )
        });
        Self {
            cache,
            column,
            last: None,
        }
    }

    /// Exactly [`VoxelMap::occupancy_at`]`([x, y, z])`.
    pub(crate) fn at(&mut self, z: f64) -> Occupancy {
        let Some(([bx, by], [lx, ly])) = self.column else {
            return Occupancy::Unknown;
        };
        let Some(gz) = self.cache.map().params().voxel_index(z) else {
            return Occupancy::Unknown;
        };
        let side = BLOCK_SIDE as i32;
        let layer = gz.div_euclid(side);
        let block = match self.last {
            Some((l, b)) if l == layer => b,
            _ => {
                let b = self.cache.block(BlockKey::new(bx, by, layer));
                self.last = Some((layer, b));
                b
            }
        };
        let i = Block::index(lx, ly, gz.rem_euclid(side) as usize);
        match block {
            Some(b) if observed(b.weight[i]) => {
                if b.tsdf[i] <= 0.0 {
                    Occupancy::Occupied
                } else {
                    Occupancy::Free
                }
            }
            _ => Occupancy::Unknown,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map::{BLOCK_VOXELS, MapParams};

    /// A map holding `sdf` (metres, clamped to the truncation) in every voxel of the blocks
    /// `lo..=hi`; voxels where `observed` says no stay unobserved.
    pub(crate) fn map_from_fn(
        params: MapParams,
        lo: [i32; 3],
        hi: [i32; 3],
        sdf: impl Fn([f64; 3]) -> f64,
        observed: impl Fn([f64; 3]) -> bool,
    ) -> VoxelMap {
        let mut map = VoxelMap::new(params);
        let trunc = params.truncation_m;
        let mut edit = map.edit();
        for bz in lo[2]..=hi[2] {
            for by in lo[1]..=hi[1] {
                for bx in lo[0]..=hi[0] {
                    let key = BlockKey::new(bx, by, bz);
                    let slot = edit.allocate(key).unwrap();
                    let block = edit.block_mut(slot).unwrap();
                    let o = key.origin_voxel();
                    for i in 0..BLOCK_VOXELS {
                        let [x, y, z] = Block::coords(i);
                        let c = params.voxel_center([
                            o[0] + x as i32,
                            o[1] + y as i32,
                            o[2] + z as i32,
                        ]);
                        if observed(c) {
                            block.tsdf[i] = (sdf(c) as f32).clamp(-trunc, trunc);
                            block.weight[i] = 1.0;
                            block.color[i] = [200, 100, 50];
                        }
                    }
                }
            }
        }
        map
    }

    fn params() -> MapParams {
        MapParams::new(0.05, 0.15).unwrap()
    }

    /// Floor at z = 0.1 (occupied below), observed everywhere in a 2×2×2-block map.
    fn floor_map() -> VoxelMap {
        map_from_fn(params(), [-1, -1, -1], [0, 0, 0], |p| p[2] - 0.1, |_| true)
    }

    #[test]
    fn sdf_at_is_exact_on_a_plane_across_block_borders() {
        let n = [0.3f64, -0.5, 0.8];
        let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        let n = n.map(|x| x / len);
        let plane = move |p: [f64; 3]| n[0] * p[0] + n[1] * p[1] + n[2] * p[2] - 0.01;
        let map = map_from_fn(params(), [-1, -1, -1], [0, 0, 0], plane, |_| true);
        // Points near the plane (inside the band, so no clamping), on both sides of block borders.
        for p in [
            [0.0, 0.0, 0.01],
            [-0.013, 0.021, 0.0],
            [0.1, 0.1, 0.07],
            [-0.2, -0.1, -0.05],
        ] {
            let d = map.sdf_at(p).unwrap();
            assert!(
                (f64::from(d) - plane(p)).abs() < 1e-5,
                "{p:?}: {d} vs {}",
                plane(p)
            );
            let g = map.sample_at(p).unwrap().gradient;
            for axis in 0..3 {
                assert!((f64::from(g[axis]) - n[axis]).abs() < 1e-4, "{g:?}");
            }
        }
        // Outside the allocated blocks: no answer.
        assert_eq!(map.sdf_at([0.5, 0.0, 0.0]), None);
        assert_eq!(map.sdf_at([f64::NAN, 0.0, 0.0]), None);
    }

    #[test]
    fn sdf_at_needs_all_eight_voxels_observed() {
        let map = map_from_fn(
            params(),
            [0, 0, 0],
            [0, 0, 0],
            |p| p[2] - 0.2,
            |c| c[0] > 0.1,
        );
        // Corners at x = 0.125 and 0.175: all observed.
        assert!(map.sdf_at([0.15, 0.2, 0.2]).is_some());
        // Corners at x = 0.075 (unobserved) and 0.125.
        assert_eq!(map.sdf_at([0.1, 0.2, 0.2]), None);
    }

    #[test]
    fn occupancy_front_behind_and_unknown() {
        let map = floor_map();
        assert_eq!(map.occupancy_at([0.0, 0.0, 0.2]), Occupancy::Free);
        assert_eq!(map.occupancy_at([0.0, 0.0, 0.0]), Occupancy::Occupied);
        assert_eq!(map.occupancy_at([-0.3, 0.1, -0.2]), Occupancy::Occupied);
        // Outside the allocated blocks, and an allocated but unobserved voxel.
        assert_eq!(map.occupancy_at([0.0, 0.0, 0.5]), Occupancy::Unknown);
        assert_eq!(
            map.occupancy_at([f64::INFINITY, 0.0, 0.0]),
            Occupancy::Unknown
        );
        let partial = map_from_fn(params(), [0, 0, 0], [0, 0, 0], |p| p[2], |c| c[0] > 0.2);
        assert_eq!(partial.occupancy_at([0.1, 0.1, 0.1]), Occupancy::Unknown);
        assert_eq!(partial.occupancy_at([0.3, 0.1, 0.1]), Occupancy::Free);
    }

    #[test]
    fn ray_cast_hits_a_plane_at_the_analytic_distance() {
        let map = floor_map();
        // Straight down from z = 0.35: the floor at 0.1 is 0.25 away.
        let hit = map
            .ray_cast([0.01, 0.02, 0.35], [0.0, 0.0, -2.0], 5.0)
            .unwrap();
        assert!((hit.distance_m - 0.25).abs() < 1e-6, "{hit:?}");
        assert!((hit.point[2] - 0.1).abs() < 1e-6);
        assert!((hit.normal[2] - 1.0).abs() < 1e-6, "{hit:?}");
        assert_eq!(hit.color, [200, 100, 50]);
        // Oblique, starting outside the map's box (it is entered first).
        let dir = [0.6, 0.0, -0.8];
        let o = [-0.8, -0.2, 0.8];
        let hit = map.ray_cast(o, dir, 5.0).unwrap();
        let expected = (o[2] - 0.1) / 0.8;
        assert!(
            (hit.distance_m - expected).abs() < 1e-6,
            "{hit:?} vs {expected}"
        );
        // Too short, pointing away, starting inside, bad input.
        assert_eq!(map.ray_cast([0.0, 0.0, 0.35], [0.0, 0.0, -1.0], 0.2), None);
        assert_eq!(map.ray_cast([0.0, 0.0, 0.35], [0.0, 0.0, 1.0], 5.0), None);
        assert_eq!(map.ray_cast([0.0, 0.0, 0.0], [0.0, 0.0, -1.0], 5.0), None);
        assert_eq!(map.ray_cast([0.0, 0.0, 0.35], [0.0, 0.0, 0.0], 5.0), None);
        assert_eq!(
            map.ray_cast([0.0, 0.0, 0.35], [0.0, f64::NAN, -1.0], 5.0),
            None
        );
        assert_eq!(
            map.ray_cast([0.0, 0.0, 0.35], [0.0, 0.0, -1.0], f64::NAN),
            None
        );
    }

    #[test]
    fn ray_cast_hits_a_sphere_within_a_millimetre() {
        let p = MapParams::new(0.02, 0.06).unwrap();
        let (c, r) = ([0.03, -0.02, 0.01], 0.4);
        let sphere = move |q: [f64; 3]| {
            ((q[0] - c[0]).powi(2) + (q[1] - c[1]).powi(2) + (q[2] - c[2]).powi(2)).sqrt() - r
        };
        let map = map_from_fn(p, [-4, -4, -4], [3, 3, 3], sphere, |q| sphere(q) > -0.1);
        let mut worst = 0.0f64;
        for i in 0..40 {
            let a = f64::from(i) * 0.7;
            let b = f64::from(i) * 0.31 - 6.0;
            let dir = [a.cos() * b.cos(), a.sin() * b.cos(), b.sin()];
            let o = [
                c[0] - 0.55 * dir[0],
                c[1] - 0.55 * dir[1],
                c[2] - 0.55 * dir[2],
            ];
            // From 0.55 m out toward the centre: the sphere is 0.15 m away.
            let hit = map.ray_cast(o, dir, 2.0).unwrap();
            worst = worst.max((hit.distance_m - 0.15).abs());
            let radial = normalised([
                hit.point[0] - c[0],
                hit.point[1] - c[1],
                hit.point[2] - c[2],
            ])
            .unwrap();
            let dot: f64 = (0..3).map(|k| radial[k] * hit.normal[k]).sum();
            assert!(dot > 0.99, "normal {:?} vs radial {radial:?}", hit.normal);
        }
        assert!(worst < 1e-3, "worst distance error {worst} m");
    }

    #[test]
    fn ray_cast_finds_a_thin_wall_seen_edge_on_in_the_band() {
        // A slab 2 voxels thick with free space both sides: approached at a shallow angle the
        // ray must not step over it.
        let map = map_from_fn(
            params(),
            [-2, -2, -2],
            [1, 1, 1],
            |p| (p[2].abs() - 0.05).min(0.15),
            |_| true,
        );
        for k in 1..20 {
            let angle = f64::from(k) * 0.07;
            let dir = [angle.cos(), 0.0, -angle.sin()];
            let o = [-0.75, 0.0, 0.3];
            if let Some(hit) = map.ray_cast(o, dir, 3.0) {
                assert!((hit.point[2] - 0.05).abs() < 1e-3, "{hit:?}");
            } else {
                // Only rays that leave the map before reaching z = 0.05 may miss.
                let reach = (0.3 - 0.05) / angle.sin();
                assert!(o[0] + reach * angle.cos() > 0.8, "angle {angle} missed");
            }
        }
    }

    #[test]
    fn top_surface_on_floor_and_table() {
        // Floor at z = 0 (occupied below), a table top slab at z ∈ [0.7, 0.75] over x, y ∈
        // [0.2, 0.6]; free elsewhere. Observed everywhere in the blocks.
        let table = |p: [f64; 3]| {
            let dx = (0.2 - p[0]).max(p[0] - 0.6);
            let dy = (0.2 - p[1]).max(p[1] - 0.6);
            let dz = (0.7 - p[2]).max(p[2] - 0.75);
            let outside = [dx.max(0.0), dy.max(0.0), dz.max(0.0)];
            let out = (outside[0].powi(2) + outside[1].powi(2) + outside[2].powi(2)).sqrt();
            out + dx.max(dy).max(dz).min(0.0)
        };
        let scene = move |p: [f64; 3]| p[2].min(table(p));
        let map = map_from_fn(params(), [-1, -1, -1], [2, 2, 2], scene, |_| true);
        let h = |x, y, z| map.top_surface_height(x, y, z);
        let close = |a: Option<f64>, b: f64| a.is_some_and(|a| (a - b).abs() < 2e-3);
        assert!(close(h(0.4, 0.4, 1.2), 0.75), "{:?}", h(0.4, 0.4, 1.2));
        assert!(close(h(0.4, 0.4, f64::INFINITY), 0.75));
        assert!(close(h(0.9, 0.4, 1.2), 0.0), "{:?}", h(0.9, 0.4, 1.2));
        // Below the table top: the floor.
        assert!(close(h(0.4, 0.4, 0.6), 0.0), "{:?}", h(0.4, 0.4, 0.6));
        // Starting inside the table top: its top is above, the floor counts.
        assert!(close(h(0.4, 0.4, 0.72), 0.0), "{:?}", h(0.4, 0.4, 0.72));
        // Below the floor / outside the map.
        assert_eq!(h(0.4, 0.4, -0.1), None);
        assert_eq!(h(5.0, 0.4, 1.0), None);
        assert_eq!(h(f64::NAN, 0.4, 1.0), None);
    }

    /// The exact column walk finds the surface that sampling the interpolated field every
    /// half millimetre down the line finds (the definition, slowly), over a scene with a thin
    /// table top, a box and an unobserved patch, from heights above, between and inside them;
    /// and a plane exactly. (A marching ray cast can step over a table top one voxel thick.)
    #[test]
    fn the_column_walk_finds_the_first_crossing_of_the_interpolated_field() {
        let scene = |p: [f64; 3]| {
            let slab = |lo: [f64; 3], hi: [f64; 3]| {
                let d = [0, 1, 2].map(|a| (lo[a] - p[a]).max(p[a] - hi[a]));
                let out = d.map(|x| x.max(0.0));
                (out[0].powi(2) + out[1].powi(2) + out[2].powi(2)).sqrt()
                    + d[0].max(d[1]).max(d[2]).min(0.0)
            };
            p[2].min(slab([0.2, 0.2, 0.7], [0.6, 0.6, 0.75]))
                .min(slab([-0.5, -0.4, -1.0], [-0.2, 0.1, 0.33]))
        };
        let seen = |c: [f64; 3]| !(c[0] > 0.5 && c[1] < -0.1 && c[2] < 0.4);
        let map = map_from_fn(params(), [-1, -1, -1], [2, 2, 2], scene, seen);
        let (lo, _) = map.block_bounds().unwrap();
        let bottom = f64::from(lo.z) * f64::from(map.params().block_size_m());
        let dense = |x: f64, y: f64, z_max: f64| {
            let step = 5e-4;
            let mut prev: Option<(f64, f64)> = None;
            let mut z = z_max;
            while z > bottom {
                match map.sdf_at([x, y, z]).map(f64::from) {
                    Some(d) => {
                        if let Some((zp, dp)) = prev
                            && dp > 0.0
                            && d <= 0.0
                        {
                            return Some(zp + dp / (dp - d) * (z - zp));
                        }
                        prev = Some((z, d));
                    }
                    None => prev = None,
                }
                z -= step;
            }
            None
        };
        let (mut hits, mut misses) = (0, 0);
        for i in 0..23 {
            for j in 0..23 {
                for z in [0.05, 0.3, 0.72, 0.9, 1.4] {
                    let (x, y) = (-0.7 + 0.0697 * f64::from(i), -0.6 + 0.0631 * f64::from(j));
                    let walk = map.top_surface_height(x, y, z);
                    match (walk, dense(x, y, z)) {
                        (Some(a), Some(b)) => {
                            assert!((a - b).abs() < 1e-3, "({x}, {y}, {z}): {a} against {b}");
                            hits += 1;
                        }
                        (None, None) => misses += 1,
                        (a, b) => panic!("({x}, {y}, {z}): {a:?} against {b:?}"),
                    }
                }
            }
        }
        assert!(hits > 1000 && misses > 500, "{hits} hits, {misses} misses");
        // A plane: the field is linear, the crossing exact.
        let plane = map_from_fn(
            params(),
            [-1, -1, -1],
            [0, 0, 1],
            |p| p[2] - 0.013,
            |_| true,
        );
        let h = plane.top_surface_height(0.11, -0.07, 0.8).unwrap();
        assert!((h - 0.013).abs() < 1e-6, "{h}");
    }

    /// The column cursor answers exactly what `occupancy_at` answers, across block borders,
    /// unobserved voxels, unallocated space and non-finite heights.
    #[test]
    fn the_occupancy_column_is_occupancy_at() {
        let map = map_from_fn(
            params(),
            [-1, -1, -1],
            [1, 1, 1],
            |p| p[2] - 0.1 - 0.2 * p[0],
            |c| c[1] < 0.3,
        );
        let mut checked = [0usize; 3];
        for i in 0..41 {
            for j in 0..41 {
                let (x, y) = (-0.9 + 0.0451 * f64::from(i), -0.9 + 0.0449 * f64::from(j));
                let mut cache = BlockCache::new(&map);
                let mut column = OccupancyColumn::new(&mut cache, x, y);
                for k in 0..61 {
                    let z = -1.0 + 0.0333 * f64::from(k);
                    let expected = map.occupancy_at([x, y, z]);
                    assert_eq!(column.at(z), expected, "({x}, {y}, {z})");
                    checked[expected as usize] += 1;
                }
                assert_eq!(column.at(f64::NAN), Occupancy::Unknown);
            }
        }
        assert!(checked.iter().all(|&n| n > 1000), "{checked:?}");
    }

    #[test]
    fn a_floor_seen_at_grazing_incidence_is_found_from_any_height() {
        // A camera 0.3 m up sees floor 1.5 m away at sin θ = 0.2: the projective distance is
        // z / sin θ, clamped above, and observed only 3 cm below the surface (the band behind it
        // is the truncation along the ray). One layer of voxels on each side of z = 0 holds the
        // zero crossing; long steps through the clamped free space used to jump over it.
        let map = map_from_fn(
            params(),
            [-1, -1, -1],
            [0, 0, 1],
            |p| p[2] / 0.2,
            |c| c[2] > -0.03,
        );
        let mut z = 0.2;
        while z < 1.6 {
            for (x, y) in [(0.01, 0.02), (-0.33, 0.17), (0.29, -0.35)] {
                let h = map.top_surface_height(x, y, z);
                assert!(
                    h.is_some_and(|h| h.abs() < 5e-3),
                    "from z = {z:.3} at ({x}, {y}): {h:?}"
                );
            }
            z += 0.0137;
        }
        // A positive sample followed only by unknown space is still no surface.
        let no_floor = map_from_fn(
            params(),
            [-1, -1, -1],
            [0, 0, 1],
            |p| p[2] / 0.2,
            |c| c[2] > 0.0,
        );
        assert_eq!(no_floor.top_surface_height(0.01, 0.02, 1.0), None);
    }
}
