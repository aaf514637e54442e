//! Projective TSDF integration of one RGB-D frame into a [`VoxelMap`] (algorithm in the docs of
//! [`crate::mapping`]).

// The per-voxel code combines comparisons with `&` on purpose: short-circuit `&&` would put a
// branch in loops that must stay branch-free to vectorise.
#![allow(clippy::needless_bitwise_bool)]

use gta_proto::map::{
    BLOCK_SIDE, BLOCK_VOXELS, Block, BlockKey, MAX_BLOCK_COORD, MapError, VoxelMap,
};
use nalgebra::{Rotation3, UnitQuaternion};
use rayon::prelude::*;

use super::frame::{DepthFrame, DepthImage};

/// Voxels closer to the camera plane than this (metres, camera z) are never updated.
const MIN_VOXEL_Z_M: f32 = 1e-3;
/// Blocks per parallel work item (each item zeroes one 10 kB scratch).
const PARALLEL_CHUNK_BLOCKS: usize = 8;
/// Above this many cells the per-frame block de-duplication grid falls back to sort + dedup.
const MAX_DEDUP_GRID_CELLS: usize = 1 << 21;

/// Which signed distance one observation gives a voxel whose centre lies at camera depth `z` on
/// a pixel that measured depth `d` (both z-depths).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum SignedDistance {
    /// `(d − z) · ‖(x/z, y/z, 1)‖`: the z-depth difference scaled to the distance along the
    /// voxel's viewing ray, as `Open3D`'s legacy integrator does. On the shared benchmark this
    /// gives 1.43 mm mean surface error at 5 cm voxels against 1.75 mm for [`Self::ZDepth`]
    /// (the narrower band behind the surface off the optical axis smears less at depth edges).
    /// Costs one square root per voxel.
    #[default]
    AlongRay,
    /// `d − z`: the plain projective z-depth difference.
    ZDepth,
}

/// How much one observation of a voxel counts in the weighted running average.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ObservationWeight {
    /// Every observation weighs 1.
    Constant,
    /// Weight falls with the square of the measured depth `d`, normalised to 1 at and below
    /// `reference_depth_m`: `w = min(1, (reference_depth_m / d)²)`. Depth noise of structured
    /// light and stereo cameras grows with `d²`, so far measurements count less.
    FallingWithDepth {
        /// Depth (metres) at and below which an observation weighs 1.
        reference_depth_m: f32,
    },
}

impl ObservationWeight {
    /// The weight of one observation whose pixel measured depth `depth_m`.
    #[inline]
    pub fn weight(self, depth_m: f32) -> f32 {
        match self {
            Self::Constant => 1.0,
            Self::FallingWithDepth { reference_depth_m } => {
                (reference_depth_m * reference_depth_m / (depth_m * depth_m)).min(1.0)
            }
        }
    }
}

/// Settings of a [`TsdfIntegrator`].
#[derive(Debug, Clone, PartialEq)]
pub struct IntegratorConfig {
    /// Measurements closer than this (metres, z-depth) are ignored.
    pub min_depth_m: f32,
    /// Measurements farther than this (metres, z-depth) are ignored.
    pub max_depth_m: f32,
    /// Cap of a voxel's accumulated weight. Once reached, the running average keeps this weight,
    /// so the map can still follow change. The wire quantises weight to a saturating `u8`, so
    /// caps above 255 are not seen by the mirror.
    pub max_weight: f32,
    /// Weight of one observation.
    pub weighting: ObservationWeight,
    /// The signed distance of one observation.
    pub distance: SignedDistance,
    /// Whether to fuse the colour image (when a frame has one).
    pub integrate_color: bool,
    /// Worker threads; 0 = one per available core. With 1, integration runs on the calling
    /// thread and no pool is built.
    pub threads: usize,
    /// Side (pixels) of the image tiles the block allocation works on; 0 = derived from the
    /// block size and `max_depth_m` (about half a block at maximum depth). 1 visits every
    /// pixel. Allocation is conservative for every tile size: the tile size changes the time and
    /// how many blocks beyond the band get allocated, never which voxels get updated.
    pub allocation_tile_px: u32,
    /// Most blocks one frame may touch; a frame that would touch more is refused with
    /// [`IntegrateError::TooManyBlocks`] before anything is written (a guard against settings
    /// where one pixel's footprint covers thousands of blocks). A 640×480 frame touches about
    /// 200 blocks at 5 cm voxels and 1 000 – 3 000 at 2 cm.
    pub max_blocks_per_frame: usize,
    /// Also allocate the blocks between the camera and the nearest surface of each image tile,
    /// so the space a ray passed through is integrated as observed free space (the kernel
    /// updates every allocated voxel in front of its surface with `+truncation`). Without it
    /// only the truncation band around surfaces is ever allocated and open space stays unknown,
    /// which a planner that demands observed free space cannot fly or drive through. Costs more
    /// blocks per frame (and map size and uplink bytes).
    pub carve_free_space: bool,
}

impl Default for IntegratorConfig {
    fn default() -> Self {
        Self {
            min_depth_m: 0.1,
            max_depth_m: 5.0,
            max_weight: 255.0,
            weighting: ObservationWeight::Constant,
            distance: SignedDistance::AlongRay,
            integrate_color: true,
            threads: 0,
            allocation_tile_px: 0,
            max_blocks_per_frame: 1 << 16,
            carve_free_space: false,
        }
    }
}

impl IntegratorConfig {
    /// Checks the settings; the error names the offending field.
    pub fn validate(&self) -> Result<(), IntegrateError> {
        let bad = |field, value: f32, why| {
            Err(IntegrateError::InvalidConfig {
                field,
                value: f64::from(value),
                why,
            })
        };
        if !(self.min_depth_m.is_finite() && self.min_depth_m > 0.0) {
            return bad("min_depth_m", self.min_depth_m, "must be finite and > 0");
        }
        if !(self.max_depth_m.is_finite() && self.max_depth_m > self.min_depth_m) {
            return bad(
                "max_depth_m",
                self.max_depth_m,
                "must be finite and > min_depth_m",
            );
        }
        if !(self.max_weight.is_finite() && self.max_weight > 0.0) {
            return bad("max_weight", self.max_weight, "must be finite and > 0");
        }
        if let ObservationWeight::FallingWithDepth { reference_depth_m } = self.weighting
            && !(reference_depth_m.is_finite() && reference_depth_m > 0.0)
        {
            return bad(
                "weighting.reference_depth_m",
                reference_depth_m,
                "must be finite and > 0",
            );
        }
        Ok(())
    }
}

/// Why a frame (or a configuration) was refused. Nothing is written to the map when
/// [`TsdfIntegrator::integrate`] returns an error.
#[derive(Debug, thiserror::Error)]
pub enum IntegrateError {
    /// A setting of [`IntegratorConfig`] is out of range.
    #[error("invalid integrator config: {field} = {value} ({why})")]
    InvalidConfig {
        /// Which setting.
        field: &'static str,
        /// Its value.
        value: f64,
        /// What is wrong with it.
        why: &'static str,
    },
    /// An image buffer does not match the intrinsics' `width · height`.
    #[error("{field}: buffer holds {len} values, expected {expected} for {width}x{height}")]
    BufferSize {
        /// `depth` or `color`.
        field: &'static str,
        /// Values in the buffer.
        len: usize,
        /// Values expected.
        expected: usize,
        /// Image width from the intrinsics.
        width: u32,
        /// Image height from the intrinsics.
        height: u32,
    },
    /// A number of the frame (intrinsics, depth scale, pose) cannot describe a camera.
    #[error("invalid frame: {field} = {value} ({why})")]
    InvalidFrame {
        /// Which value, e.g. `intrinsics.fx` or `world_from_camera.translation`.
        field: &'static str,
        /// The value (for a vector, its first offending component).
        value: f64,
        /// What is wrong with it.
        why: &'static str,
    },
    /// The frame would touch more blocks than [`IntegratorConfig::max_blocks_per_frame`].
    #[error("the frame touches {blocks} blocks, more than max_blocks_per_frame = {limit}")]
    TooManyBlocks {
        /// Blocks the frame would touch (an upper bound when far above the limit).
        blocks: usize,
        /// The limit.
        limit: usize,
    },
    /// The worker pool could not be started.
    #[error("could not start the integration thread pool: {0}")]
    ThreadPool(#[from] rayon::ThreadPoolBuildError),
    /// The map refused a change (not expected after validation).
    #[error(transparent)]
    Map(#[from] MapError),
}

/// What one [`TsdfIntegrator::integrate`] call did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct IntegrationStats {
    /// Pixels with a depth inside `[min_depth_m, max_depth_m]`.
    pub valid_pixels: u64,
    /// Blocks this frame allocated (new to the map). Only blocks that received an observation
    /// are allocated.
    pub blocks_allocated: u64,
    /// Blocks the frame visited: every candidate block already in the map (all stamped with the
    /// new map version) and every new candidate (integrated into scratch first).
    pub blocks_visited: u64,
    /// Visited blocks in which at least one voxel was updated.
    pub blocks_updated: u64,
    /// Voxels updated.
    pub voxels_updated: u64,
    /// Map version after the frame.
    pub map_version: u64,
}

/// Fuses depth frames into a [`VoxelMap`] by projective TSDF integration. Holds its worker pool
/// and scratch buffers, so one integrator per map (or per camera) is the intended use.
#[derive(Debug)]
pub struct TsdfIntegrator {
    config: IntegratorConfig,
    threads: usize,
    pool: Option<rayon::ThreadPool>,
    scratch: Scratch,
    /// Use the AVX2 + FMA build of the voxel kernel.
    avx2: bool,
}

/// Whether this CPU runs the AVX2 + FMA build of the voxel kernel.
fn wide_vectors_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Per-frame buffers kept between frames so integration does not allocate in steady state.
#[derive(Debug)]
struct Scratch {
    /// Above this many cells the per-frame de-duplication grid falls back to sort + dedup.
    dedup_grid_cells: usize,
    ranges: Vec<KeyRange>,
    stamps: Vec<u32>,
    generation: u32,
    keys: Vec<BlockKey>,
    slots: Vec<usize>,
    /// Candidates not in the map yet, and the scratch blocks they are integrated into.
    fresh_keys: Vec<BlockKey>,
    fresh_blocks: Vec<Block>,
    tmin: Vec<f32>,
    tmax: Vec<f32>,
}

/// An inclusive box of block keys.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct KeyRange {
    lo: [i32; 3],
    hi: [i32; 3],
}

impl TsdfIntegrator {
    /// An integrator with checked settings and, for more than one thread, its own worker pool.
    pub fn new(config: IntegratorConfig) -> Result<Self, IntegrateError> {
        config.validate()?;
        let threads = if config.threads == 0 {
            std::thread::available_parallelism().map_or(1, std::num::NonZero::get)
        } else {
            config.threads
        };
        let pool = if threads > 1 {
            Some(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .thread_name(|i| format!("tsdf-{i}"))
                    .build()?,
            )
        } else {
            None
        };
        Ok(Self {
            config,
            threads,
            pool,
            scratch: Scratch::default(),
            avx2: wide_vectors_available(),
        })
    }

    /// Forces the sort + dedup path above `cells` grid cells (tests of that path).
    #[cfg(test)]
    pub(super) fn set_dedup_grid_cells(&mut self, cells: usize) {
        self.scratch.dedup_grid_cells = cells;
    }

    /// The settings.
    pub fn config(&self) -> &IntegratorConfig {
        &self.config
    }

    /// Worker threads in use (1 = the calling thread).
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Whether the voxel kernel runs its AVX2 + FMA build (chosen when the CPU has both).
    pub fn wide_vectors(&self) -> bool {
        self.avx2
    }

    /// Turns the AVX2 + FMA build of the voxel kernel off (`false`) or back on where the CPU
    /// has it; both builds give bit-identical maps, so this only changes speed (for
    /// benchmarks). Asking for it on a CPU without AVX2 leaves it off.
    pub fn set_wide_vectors(&mut self, enabled: bool) {
        self.avx2 = enabled && wide_vectors_available();
    }

    /// Integrates one frame: allocates the blocks its truncation band touches, then updates every
    /// voxel of those blocks that projects onto a valid pixel and is not more than the
    /// truncation behind the measured surface. Runs inside one [`VoxelMap::edit`], so the map
    /// version advances by one and every visited block is stamped with it. On error nothing is
    /// written and the version is unchanged.
    pub fn integrate(
        &mut self,
        map: &mut VoxelMap,
        frame: &DepthFrame<'_>,
    ) -> Result<IntegrationStats, IntegrateError> {
        let geo = Geometry::new(frame, &self.config, map)?;
        let color = if self.config.integrate_color {
            frame.color
        } else {
            None
        };
        match frame.depth {
            DepthImage::U16 {
                data,
                metres_per_unit,
            } => {
                let depth = U16Depth::new(data, geo.width, metres_per_unit, &self.config);
                self.integrate_with(map, &geo, &depth, color)
            }
            DepthImage::F32(data) => {
                let depth = F32Depth {
                    data,
                    width: geo.width,
                    min_m: self.config.min_depth_m,
                    max_m: self.config.max_depth_m,
                };
                self.integrate_with(map, &geo, &depth, color)
            }
        }
    }

    fn integrate_with<D: DepthSampler>(
        &mut self,
        map: &mut VoxelMap,
        geo: &Geometry,
        depth: &D,
        color: Option<&[u8]>,
    ) -> Result<IntegrationStats, IntegrateError> {
        let valid_pixels = self.collect_candidates(geo, depth)?;
        if let Some(color) = color {
            touch_bytes(color);
        }
        let step = geo.voxel_step();
        let along_ray = self.config.distance == SignedDistance::AlongRay;
        let (falling, reference_sq) = match self.config.weighting {
            ObservationWeight::Constant => (false, 1.0),
            ObservationWeight::FallingWithDepth { reference_depth_m } => {
                (true, reference_depth_m * reference_depth_m)
            }
        };
        let trunc = geo.trunc as f32;
        let kernel = Kernel {
            depth,
            color,
            width: geo.width as i32,
            height: geo.height as i32,
            trunc,
            max_weight: self.config.max_weight,
            reference_sq,
            voxel_m: geo.voxel,
            proj: geo.proj,
            proj_t: geo.proj_t,
            offsets: Kernel::<D>::offsets(step),
            cx: geo.cx as f32,
            cy: geo.cy as f32,
            inv_fx: (1.0 / geo.fx) as f32,
            inv_fy: (1.0 / geo.fy) as f32,
            avx2: self.avx2,
        };
        // Voxels updated per block of a run of blocks, with one scratch for the run.
        let run = |chunk: &mut [(BlockKey, &mut Block, u32)]| {
            let mut lanes = Lanes::new();
            for (key, block, updated) in chunk {
                let key = *key;
                *updated = match (falling, along_ray) {
                    (false, true) => kernel.dispatch::<false, true>(key, block, &mut lanes),
                    (true, true) => kernel.dispatch::<true, true>(key, block, &mut lanes),
                    (false, false) => kernel.dispatch::<false, false>(key, block, &mut lanes),
                    (true, false) => kernel.dispatch::<true, false>(key, block, &mut lanes),
                };
            }
        };
        let pool = self.pool.as_ref();
        let run_all = |items: &mut [(BlockKey, &mut Block, u32)]| match pool {
            Some(pool) => pool.install(|| {
                items.par_chunks_mut(PARALLEL_CHUNK_BLOCKS).for_each(run);
            }),
            None => run(items),
        };
        let scratch = &mut self.scratch;
        // Candidates the map does not hold yet are integrated into scratch blocks first and
        // only those that received an observation are allocated: no empty block ever enters
        // the map, whatever the allocation over-estimated.
        scratch.slots.clear();
        scratch.fresh_keys.clear();
        for &key in &scratch.keys {
            match map.slot(key) {
                Some(slot) => scratch.slots.push(slot),
                None => scratch.fresh_keys.push(key),
            }
        }
        let fresh = scratch.fresh_keys.len();
        for block in scratch.fresh_blocks.iter_mut().take(fresh) {
            block.tsdf.fill(trunc);
            block.weight.fill(0.0);
            block.color.fill([0; 3]);
        }
        let reused = scratch.fresh_blocks.len();
        scratch
            .fresh_blocks
            .extend((reused..fresh).map(|_| Block::unobserved(trunc)));
        let mut items: Vec<(BlockKey, &mut Block, u32)> = scratch
            .fresh_keys
            .iter()
            .zip(scratch.fresh_blocks.iter_mut())
            .map(|(&key, block)| (key, block, 0))
            .collect();
        run_all(&mut items);
        let (mut voxels_updated, mut blocks_updated) = (0u64, 0u64);
        let mut edit = map.edit();
        let version = edit.version();
        let existing = scratch.slots.len();
        scratch.slots.sort_unstable();
        let mut kept = Vec::new();
        for (key, block, updated) in items {
            if updated > 0 {
                scratch.slots.push(edit.allocate(key)?);
                kept.push(block);
                voxels_updated += u64::from(updated);
                blocks_updated += 1;
            }
        }
        let blocks_allocated = kept.len() as u64;
        let mut blocks = edit.blocks_mut(&scratch.slots);
        // blocks_mut returns slot order: the existing blocks first, then the new ones (appended
        // in allocation order)
        let split = existing.min(blocks.len());
        let (old, new) = blocks.split_at_mut(split);
        for ((_, block), fresh_block) in new.iter_mut().zip(&kept) {
            block.clone_from(fresh_block);
        }
        let mut items: Vec<(BlockKey, &mut Block, u32)> = old
            .iter_mut()
            .map(|(key, block)| (*key, &mut **block, 0))
            .collect();
        run_all(&mut items);
        for (_, _, updated) in &items {
            voxels_updated += u64::from(*updated);
            blocks_updated += u64::from(*updated > 0);
        }
        Ok(IntegrationStats {
            valid_pixels,
            blocks_allocated,
            blocks_visited: (existing + fresh) as u64,
            blocks_updated,
            voxels_updated,
            map_version: version,
        })
    }

    /// Fills `scratch.keys` with the sorted, unique keys of the blocks the frame's truncation
    /// band touches (less those wholly outside the view); returns the number of valid pixels.
    /// Reads only the frame: runs before the map is touched.
    fn collect_candidates<D: DepthSampler>(
        &mut self,
        geo: &Geometry,
        depth: &D,
    ) -> Result<u64, IntegrateError> {
        let scratch = &mut self.scratch;
        scratch.ranges.clear();
        scratch.keys.clear();
        let tile = if self.config.allocation_tile_px == 0 {
            geo.auto_tile_px(self.config.max_depth_m)
        } else {
            (self.config.allocation_tile_px as usize).min(64)
        };
        let (w, h) = (geo.width, geo.height);
        let tiles_x = w.div_ceil(tile);
        let mut geo_tiles = geo.clone();
        let (hx, hy) = (0.5 * tile as f64 / geo.fx, 0.5 * tile as f64 / geo.fy);
        geo_tiles.lateral_cache = ((tile, tile), (hx * hx + hy * hy).sqrt() / geo.block);
        let geo = &geo_tiles;
        scratch.tmin.resize(tiles_x, 0.0);
        scratch.tmax.resize(tiles_x, 0.0);
        let mut valid = 0u64;
        let (carve, near) = (self.config.carve_free_space, self.config.min_depth_m);
        for v0 in (0..h).step_by(tile) {
            let th = tile.min(h - v0);
            valid += depth.scan_band(v0, v0 + th, tile, &mut scratch.tmin, &mut scratch.tmax);
            for (tx, (&lo, &hi)) in scratch.tmin.iter().zip(&scratch.tmax).enumerate() {
                if lo <= hi {
                    let x0 = tx * tile;
                    let rect = Rect {
                        u0: x0,
                        v0,
                        w: tile.min(w - x0),
                        h: th,
                    };
                    geo.tile_ranges(depth, rect, lo, hi, &mut scratch.ranges);
                    // In front of the tile's nearest surface every ray of the tile is free:
                    // one band over the whole tile, from the nearest usable depth.
                    if carve && lo > near {
                        geo.push_band(rect, f64::from(near), f64::from(lo), &mut scratch.ranges);
                    }
                }
            }
        }
        scratch.dedup_ranges(self.config.max_blocks_per_frame)?;
        if scratch.keys.len() > self.config.max_blocks_per_frame {
            return Err(IntegrateError::TooManyBlocks {
                blocks: scratch.keys.len(),
                limit: self.config.max_blocks_per_frame,
            });
        }
        scratch.keys.retain(|&key| geo.block_may_be_seen(key));
        scratch.keys.sort_unstable();
        Ok(valid)
    }
}

impl Default for Scratch {
    fn default() -> Self {
        Self {
            dedup_grid_cells: MAX_DEDUP_GRID_CELLS,
            ranges: Vec::new(),
            stamps: Vec::new(),
            generation: 0,
            keys: Vec::new(),
            slots: Vec::new(),
            fresh_keys: Vec::new(),
            fresh_blocks: Vec::new(),
            tmin: Vec::new(),
            tmax: Vec::new(),
        }
    }
}

impl Scratch {
    /// Unique keys of all `ranges` into `keys` (unsorted). Refuses keys beyond the map's range.
    fn dedup_ranges(&mut self, max_blocks: usize) -> Result<(), IntegrateError> {
        let Some(first) = self.ranges.first() else {
            return Ok(());
        };
        // Refuse before enumerating anything absurd (a tiny image at long range with small
        // voxels: one pixel's footprint can cover thousands of blocks).
        let raw: usize = self
            .ranges
            .iter()
            .map(|r| {
                (0..3)
                    .map(|a| (i64::from(r.hi[a]) - i64::from(r.lo[a]) + 1) as usize)
                    .fold(1usize, usize::saturating_mul)
            })
            .fold(0usize, usize::saturating_add);
        if raw / 64 > max_blocks {
            return Err(IntegrateError::TooManyBlocks {
                blocks: raw,
                limit: max_blocks,
            });
        }
        let (mut lo, mut hi) = (first.lo, first.hi);
        for r in &self.ranges {
            for a in 0..3 {
                lo[a] = lo[a].min(r.lo[a]);
                hi[a] = hi[a].max(r.hi[a]);
            }
        }
        for a in 0..3 {
            if lo[a] < -MAX_BLOCK_COORD || hi[a] > MAX_BLOCK_COORD {
                return Err(IntegrateError::InvalidFrame {
                    field: "world_from_camera.translation",
                    value: f64::from(if lo[a] < -MAX_BLOCK_COORD {
                        lo[a]
                    } else {
                        hi[a]
                    }),
                    why: "the frame reaches blocks beyond the map's coordinate range",
                });
            }
        }
        let dims = [0, 1, 2].map(|a| (i64::from(hi[a]) - i64::from(lo[a]) + 1) as usize);
        let cells = dims[0].saturating_mul(dims[1]).saturating_mul(dims[2]);
        if cells > self.dedup_grid_cells {
            for r in &self.ranges {
                for z in r.lo[2]..=r.hi[2] {
                    for y in r.lo[1]..=r.hi[1] {
                        for x in r.lo[0]..=r.hi[0] {
                            self.keys.push(BlockKey::new(x, y, z));
                        }
                    }
                }
            }
            self.keys.sort_unstable();
            self.keys.dedup();
            return Ok(());
        }
        if self.stamps.len() < cells {
            self.stamps.resize(cells, 0);
        }
        self.generation = self.generation.wrapping_add(1);
        if self.generation == 0 {
            self.stamps.fill(0);
            self.generation = 1;
        }
        let generation = self.generation;
        for r in &self.ranges {
            for z in r.lo[2]..=r.hi[2] {
                for y in r.lo[1]..=r.hi[1] {
                    let row = ((z - lo[2]) as usize * dims[1] + (y - lo[1]) as usize) * dims[0];
                    for x in r.lo[0]..=r.hi[0] {
                        if let Some(stamp) = self.stamps.get_mut(row + (x - lo[0]) as usize)
                            && *stamp != generation
                        {
                            *stamp = generation;
                            self.keys.push(BlockKey::new(x, y, z));
                        }
                    }
                }
            }
        }
        Ok(())
    }
}

/// A pixel rectangle.
#[derive(Debug, Clone, Copy)]
struct Rect {
    u0: usize,
    v0: usize,
    w: usize,
    h: usize,
}

/// Everything about the frame's camera the integration needs, checked.
#[derive(Debug, Clone)]
struct Geometry {
    width: usize,
    height: usize,
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    /// Camera centre in the world, in blocks.
    origin_blocks: [f64; 3],
    inv_fx: f64,
    inv_fy: f64,
    inv_block: f64,
    /// Norms of the side planes of the view frustum `(U + ½Z, (W − ½)Z − U, V + ½Z, (H − ½)Z −
    /// V)` as linear forms of the camera point.
    plane_norms: [f64; 4],
    /// `((w, h), lateral)` of [`Geometry::push_band`] for the usual tile size.
    lateral_cache: ((usize, usize), f64),
    /// `world_from_camera` rotation, rows.
    rot: [[f64; 3]; 3],
    /// `camera_from_world` followed by the intrinsics: `[U, V, Z] = proj · p_world + proj_t`
    /// with `U / Z = fx·x/z + cx` and `V / Z = fy·y/z + cy` (camera point `(x, y, z)`).
    proj: [[f64; 3]; 3],
    proj_t: [f64; 3],
    voxel: f64,
    block: f64,
    trunc: f64,
    max_depth: f64,
}

impl Geometry {
    /// Validates the frame against the map and the settings; no error means the frame can be
    /// integrated without any later failure.
    fn new(
        frame: &DepthFrame<'_>,
        config: &IntegratorConfig,
        map: &VoxelMap,
    ) -> Result<Self, IntegrateError> {
        let k = &frame.intrinsics;
        let bad = |field, value: f64, why| Err(IntegrateError::InvalidFrame { field, value, why });
        if k.width == 0 || k.height == 0 {
            let value = if k.width == 0 { k.width } else { k.height };
            let field = if k.width == 0 {
                "intrinsics.width"
            } else {
                "intrinsics.height"
            };
            return bad(field, f64::from(value), "must be > 0");
        }
        for (field, value) in [("intrinsics.fx", k.fx), ("intrinsics.fy", k.fy)] {
            if !(value.is_finite() && value > 0.0) {
                return bad(field, value, "focal length must be finite and > 0");
            }
        }
        for (field, value) in [("intrinsics.cx", k.cx), ("intrinsics.cy", k.cy)] {
            if !value.is_finite() {
                return bad(field, value, "principal point must be finite");
            }
        }
        let pixels = k.pixel_count();
        if pixels >= 1 << 23 {
            return bad(
                "intrinsics.width",
                f64::from(k.width),
                "images of 2^23 pixels or more are not supported",
            );
        }
        if frame.depth.len() != pixels {
            return Err(IntegrateError::BufferSize {
                field: "depth",
                len: frame.depth.len(),
                expected: pixels,
                width: k.width,
                height: k.height,
            });
        }
        if let DepthImage::U16 {
            metres_per_unit, ..
        } = frame.depth
            && !(metres_per_unit.is_finite() && metres_per_unit > 0.0)
        {
            return bad(
                "depth.metres_per_unit",
                f64::from(metres_per_unit),
                "must be finite and > 0",
            );
        }
        if let Some(color) = frame.color
            && color.len() != 3 * pixels
        {
            return Err(IntegrateError::BufferSize {
                field: "color",
                len: color.len(),
                expected: 3 * pixels,
                width: k.width,
                height: k.height,
            });
        }
        let pose = &frame.world_from_camera;
        let t = pose.translation.vector;
        if let Some(&value) = t.iter().find(|v| !v.is_finite()) {
            return bad("world_from_camera.translation", value, "must be finite");
        }
        let q = pose.rotation.quaternion().coords;
        if let Some(&value) = q.iter().find(|v| !v.is_finite()) {
            return bad("world_from_camera.rotation", value, "must be finite");
        }
        let norm = q.norm();
        if (norm - 1.0).abs() > 1e-3 {
            return bad(
                "world_from_camera.rotation",
                norm,
                "quaternion must have unit norm",
            );
        }
        let rot: Rotation3<f64> = UnitQuaternion::new_normalize(*pose.rotation.quaternion()).into();
        let params = map.params();
        let voxel = f64::from(params.voxel_size_m);
        let block = voxel * BLOCK_SIDE as f64;
        let trunc = f64::from(params.truncation_m);
        let max_depth = f64::from(config.max_depth_m);
        // The farthest any touched block can be from the camera centre.
        let corner = |c: f64, n: u32, f: f64| (c + 0.5).max(f64::from(n) - 0.5 - c) / f;
        let (ex, ey) = (corner(k.cx, k.width, k.fx), corner(k.cy, k.height, k.fy));
        let ray_len = (ex * ex + ey * ey + 1.0).sqrt();
        let reach = (max_depth + trunc) * ray_len + 2.0 * block;
        let limit = f64::from(MAX_BLOCK_COORD) * block;
        if let Some(&value) = t.iter().find(|v| v.abs() + reach >= limit) {
            return bad(
                "world_from_camera.translation",
                value,
                "the frame would reach beyond the map's coordinate range",
            );
        }
        let r = rot.matrix();
        let rows = [0, 1, 2].map(|i| [r[(i, 0)], r[(i, 1)], r[(i, 2)]]);
        // camera_from_world = Rᵀ (p − t)
        let rt = [0, 1, 2].map(|i| [r[(0, i)], r[(1, i)], r[(2, i)]]);
        let tc = [0, 1, 2].map(|i| -(rt[i][0] * t[0] + rt[i][1] * t[1] + rt[i][2] * t[2]));
        let (ox, oy) = (k.cx, k.cy);
        let proj = [
            [0, 1, 2].map(|j| k.fx * rt[0][j] + ox * rt[2][j]),
            [0, 1, 2].map(|j| k.fy * rt[1][j] + oy * rt[2][j]),
            rt[2],
        ];
        let proj_t = [k.fx * tc[0] + ox * tc[2], k.fy * tc[1] + oy * tc[2], tc[2]];
        Ok(Self {
            width: k.width as usize,
            height: k.height as usize,
            fx: k.fx,
            fy: k.fy,
            cx: k.cx,
            cy: k.cy,
            origin_blocks: [t[0] / block, t[1] / block, t[2] / block],
            inv_fx: 1.0 / k.fx,
            inv_fy: 1.0 / k.fy,
            inv_block: 1.0 / block,
            lateral_cache: ((0, 0), 0.0),
            plane_norms: [
                k.fx.hypot(k.cx + 0.5),
                k.fx.hypot(f64::from(k.width) - 0.5 - k.cx),
                k.fy.hypot(k.cy + 0.5),
                k.fy.hypot(f64::from(k.height) - 0.5 - k.cy),
            ],
            rot: rows,
            proj,
            proj_t,
            voxel,
            block,
            trunc,
            max_depth,
        })
    }

    /// Tile side for allocation: a tile's footprint at maximum depth spans about half a block.
    fn auto_tile_px(&self, max_depth_m: f32) -> usize {
        let f = self.fx.min(self.fy);
        let px = (0.5 * f * self.block / f64::from(max_depth_m)).floor();
        (px as usize).clamp(1, 64)
    }

    /// Change of `[U, V, Z]` for one voxel step along world x, y and z.
    fn voxel_step(&self) -> [[f32; 3]; 3] {
        [0, 1, 2].map(|a| [0, 1, 2].map(|r| (self.proj[r][a] * self.voxel) as f32))
    }

    /// Appends key boxes covering the truncation band of every pixel of `rect`, whose valid
    /// depths lie in `[dmin, dmax]`. Tiles whose depth spread exceeds a block are split into
    /// quarters (down to single pixels) so depth edges do not allocate the free space between
    /// the two sides.
    fn tile_ranges<D: DepthSampler>(
        &self,
        depth: &D,
        rect: Rect,
        dmin: f32,
        dmax: f32,
        out: &mut Vec<KeyRange>,
    ) {
        if f64::from(dmax - dmin) > self.block && (rect.w > 1 || rect.h > 1) {
            let (w0, h0) = (rect.w.div_ceil(2), rect.h.div_ceil(2));
            for (du, w) in [(0, w0), (w0, rect.w - w0)] {
                for (dv, h) in [(0, h0), (h0, rect.h - h0)] {
                    if w == 0 || h == 0 {
                        continue;
                    }
                    let sub = Rect {
                        u0: rect.u0 + du,
                        v0: rect.v0 + dv,
                        w,
                        h,
                    };
                    let (lo, hi) = depth.rect_range(sub);
                    if lo <= hi {
                        self.tile_ranges(depth, sub, lo, hi, out);
                    }
                }
            }
            return;
        }
        self.push_band(rect, f64::from(dmin), f64::from(dmax), out);
    }

    /// Key boxes of the band `[dmin − trunc, dmax + trunc]` (z-depth) over the footprint of
    /// `rect`: the segment along the rectangle's centre ray, cut into pieces no longer than two
    /// blocks, each grown by the footprint's lateral half-diagonal at the piece's far end.
    fn push_band(&self, rect: Rect, dmin: f64, dmax: f64, out: &mut Vec<KeyRange>) {
        // (via u32: usize -> f64 is a long instruction sequence on x86-64 without AVX-512)
        let px = |x: usize| f64::from(x as u32);
        let uc = px(rect.u0) + (px(rect.w) - 1.0) * 0.5;
        let vc = px(rect.v0) + (px(rect.h) - 1.0) * 0.5;
        // lateral half-diagonal of the footprint per metre of depth, in blocks
        let lateral = if (rect.w, rect.h) == self.lateral_cache.0 {
            self.lateral_cache.1
        } else {
            let (hx, hy) = (
                0.5 * px(rect.w) * self.inv_fx,
                0.5 * px(rect.h) * self.inv_fy,
            );
            (hx * hx + hy * hy).sqrt() * self.inv_block
        };
        let (xc, yc) = ((uc - self.cx) * self.inv_fx, (vc - self.cy) * self.inv_fy);
        let r = &self.rot;
        let ib = self.inv_block;
        // the centre ray in blocks per metre of depth
        let dir = [
            (r[0][0] * xc + r[0][1] * yc + r[0][2]) * ib,
            (r[1][0] * xc + r[1][1] * yc + r[1][2]) * ib,
            (r[2][0] * xc + r[2][1] * yc + r[2][2]) * ib,
        ];
        let t0 = (dmin - self.trunc).max(0.0);
        let t1 = dmax + self.trunc;
        // pieces no longer than two blocks along the ray (one in the common case)
        let len_sq = (t1 - t0) * (t1 - t0) * (dir[0] * dir[0] + dir[1] * dir[1] + dir[2] * dir[2]);
        let (pieces, step): (u32, f64) = if len_sq <= 4.0 {
            (1, t1 - t0)
        } else {
            let p = ((0.5 * len_sq.sqrt()) as u32)
                .saturating_add(1)
                .min(1 << 16);
            (p, (t1 - t0) / f64::from(p))
        };
        let o = &self.origin_blocks;
        for i in 0..pieces {
            let ta = t0 + step * f64::from(i);
            let tb = ta + step;
            let m = tb * lateral + 1e-4;
            let mut range = KeyRange {
                lo: [0; 3],
                hi: [0; 3],
            };
            for a in 0..3 {
                let pa = o[a] + ta * dir[a];
                let pb = o[a] + tb * dir[a];
                let (lo, hi) = if pa < pb { (pa, pb) } else { (pb, pa) };
                range.lo[a] = floor_i32(lo - m);
                range.hi[a] = floor_i32(hi + m);
            }
            // neighbouring tiles often give the same box
            if out.last() != Some(&range) {
                out.push(range);
            }
        }
    }

    /// False only when no voxel centre of block `key` can project into the image in front of
    /// the camera within reach of a measurement.
    fn block_may_be_seen(&self, key: BlockKey) -> bool {
        let o = key.origin_voxel();
        let s = self.voxel;
        // Quick test of the sphere around the voxel centres against the view frustum (planes
        // through the camera centre and the outer pixel edges, and the depth range); only a
        // sphere that straddles a plane gets the exact corner test below.
        let half = 0.5 * (BLOCK_SIDE as f64) * s;
        let c = [
            f64::from(o[0]) * s + half,
            f64::from(o[1]) * s + half,
            f64::from(o[2]) * s + half,
        ];
        let p = &self.proj;
        let t = &self.proj_t;
        let uc = p[0][0] * c[0] + p[0][1] * c[1] + p[0][2] * c[2] + t[0];
        let vc = p[1][0] * c[0] + p[1][1] * c[1] + p[1][2] * c[2] + t[1];
        let zc = p[2][0] * c[0] + p[2][1] * c[1] + p[2][2] * c[2] + t[2];
        let radius = (half - 0.5 * s) * 3f64.sqrt();
        let [nl, nr, nt, nb] = self.plane_norms;
        let (wf, hf) = (self.width as f64 - 0.5, self.height as f64 - 0.5);
        let dist = [
            (uc + 0.5 * zc) / nl,
            (wf * zc - uc) / nr,
            (vc + 0.5 * zc) / nt,
            (hf * zc - vc) / nb,
            zc - f64::from(MIN_VOXEL_Z_M),
            self.max_depth + self.trunc - zc,
        ];
        if dist.iter().any(|&d| d < -radius) {
            return false;
        }
        if dist.iter().all(|&d| d > radius) {
            return true;
        }
        let lo = [
            (f64::from(o[0]) + 0.5) * s,
            (f64::from(o[1]) + 0.5) * s,
            (f64::from(o[2]) + 0.5) * s,
        ];
        let span = (BLOCK_SIDE as f64 - 1.0) * s;
        let p = &self.proj;
        let base = [
            p[0][0] * lo[0] + p[0][1] * lo[1] + p[0][2] * lo[2] + self.proj_t[0],
            p[1][0] * lo[0] + p[1][1] * lo[1] + p[1][2] * lo[2] + self.proj_t[1],
            p[2][0] * lo[0] + p[2][1] * lo[1] + p[2][2] * lo[2] + self.proj_t[2],
        ];
        let (mut zmin, mut zmax) = (f64::INFINITY, f64::NEG_INFINITY);
        let (mut umin, mut umax) = (f64::INFINITY, f64::NEG_INFINITY);
        let (mut vmin, mut vmax) = (f64::INFINITY, f64::NEG_INFINITY);
        for c in 0..8u32 {
            let (dx, dy, dz) = (
                f64::from(c & 1) * span,
                f64::from(c >> 1 & 1) * span,
                f64::from(c >> 2 & 1) * span,
            );
            let u = base[0] + p[0][0] * dx + p[0][1] * dy + p[0][2] * dz;
            let v = base[1] + p[1][0] * dx + p[1][1] * dy + p[1][2] * dz;
            let z = base[2] + p[2][0] * dx + p[2][1] * dy + p[2][2] * dz;
            zmin = zmin.min(z);
            zmax = zmax.max(z);
            if z > 0.0 {
                let inv = 1.0 / z;
                umin = umin.min(u * inv);
                umax = umax.max(u * inv);
                vmin = vmin.min(v * inv);
                vmax = vmax.max(v * inv);
            }
        }
        if zmax <= f64::from(MIN_VOXEL_Z_M) || zmin > self.max_depth + self.trunc {
            return false;
        }
        if zmin <= 0.0 {
            return true; // straddles the camera plane: keep (conservative)
        }
        // pixel centres at integers: pixel 0 starts at -0.5
        let margin = 1e-6;
        umax >= -0.5 - margin
            && umin < self.width as f64 - 0.5 + margin
            && vmax >= -0.5 - margin
            && vmin < self.height as f64 - 0.5 + margin
    }
}

/// `x` rounded to the nearest integer (ties to even), for `|x| < 2²²`: adding 1.5·2²³ leaves
/// the integer in the low mantissa bits. Vectorises without SSE4.1's `roundps`, unlike
/// `f32::round`.
#[inline]
fn round_small(x: f32) -> i32 {
    const MAGIC: f32 = 12_582_912.0; // 1.5 · 2^23
    ((x + MAGIC).to_bits() as i32).wrapping_sub(MAGIC.to_bits() as i32)
}

/// Reads one byte per cache line of `bytes`: a sequential sweep the hardware prefetcher turns
/// into full-bandwidth streaming, so the random reads that follow hit the cache.
#[inline(never)]
fn touch_bytes(bytes: &[u8]) {
    let acc = bytes.iter().step_by(64).fold(0u8, |a, &b| a ^ b);
    std::hint::black_box(acc);
}

/// `x` rounded to the nearest integer (ties to even), as `f32`, for `|x| < 2²²`.
#[inline]
fn round_f32(x: f32) -> f32 {
    const MAGIC: f32 = 12_582_912.0; // 1.5 · 2^23
    (x + MAGIC) - MAGIC
}

/// An integral `x` in `[0, 2²³)` as `i32`, through the mantissa bits (no saturating cast).
#[inline]
fn to_index(x: f32) -> i32 {
    const MAGIC: f32 = 8_388_608.0; // 2^23
    ((x + MAGIC).to_bits() as i32).wrapping_sub(MAGIC.to_bits() as i32)
}

/// `a` where `mask` is all ones, `b` where it is zero (branch-free, vectorises).
#[inline]
fn select_bits(mask: u32, a: f32, b: f32) -> f32 {
    f32::from_bits((a.to_bits() & mask) | (b.to_bits() & !mask))
}

/// `floor(x)` as `i32` (saturating), without a libm call.
#[inline]
fn floor_i32(x: f64) -> i32 {
    let t = x as i32;
    t - i32::from(f64::from(t) > x)
}

/// Reads depth in metres from a frame's depth buffer.
trait DepthSampler: Sync {
    /// A stored depth value.
    type Raw: Copy + Default;
    /// The stored value at `pixel`; a negative index or one past the buffer reads as an invalid
    /// value.
    fn raw(&self, pixel: i32) -> Self::Raw;
    /// Depth in metres of a stored value, `−∞` when it is not a measurement within
    /// `[min_depth_m, max_depth_m]` (so every `sdf = d − z` test fails). Branch-free.
    fn metres(&self, raw: Self::Raw) -> f32;
    /// For the rows `v0..v1` cut into tiles `tile` pixels wide: the smallest and largest valid
    /// depth (metres) of each tile into `tmin` / `tmax` (`∞` / `−∞` when none). Returns the
    /// number of valid pixels.
    fn scan_band(
        &self,
        v0: usize,
        v1: usize,
        tile: usize,
        tmin: &mut [f32],
        tmax: &mut [f32],
    ) -> u64;
    /// Smallest and largest valid depth (metres) of `rect` (`(∞, −∞)` when none).
    fn rect_range(&self, rect: Rect) -> (f32, f32);
}

/// Integer depth, validity decided on the raw value so tile ranges and voxels agree exactly.
struct U16Depth<'a> {
    data: &'a [u16],
    width: usize,
    scale: f32,
    /// Valid raw values are `lo ..= lo + span`; `lo >= 1`.
    lo: u16,
    span: u16,
    /// No raw value is valid (the depth range is empty at this scale).
    none_valid: bool,
}

impl<'a> U16Depth<'a> {
    fn new(data: &'a [u16], width: usize, scale: f32, config: &IntegratorConfig) -> Self {
        // The raw range whose metres `raw as f32 * scale` pass the same f32 test as
        // [`F32Depth`]: estimate, then step to the exact edges.
        let (min, max) = (config.min_depth_m, config.max_depth_m);
        let ok = |r: u32| {
            let d = r as f32 * scale;
            r > 0 && d >= min && d <= max
        };
        let estimate = |x: f32| (f64::from(x) / f64::from(scale)).clamp(1.0, 65535.0) as u32;
        let mut lo = estimate(min);
        while lo > 1 && ok(lo - 1) {
            lo -= 1;
        }
        while lo <= 65535 && !ok(lo) {
            lo += 1;
        }
        let mut hi = estimate(max).max(lo);
        while hi < 65535 && ok(hi + 1) {
            hi += 1;
        }
        while hi >= lo && !ok(hi) {
            hi -= 1;
        }
        let none_valid = lo > 65535 || hi < lo;
        let (lo, span) = if none_valid {
            (1, 0)
        } else {
            (lo as u16, (hi - lo) as u16)
        };
        Self {
            data,
            width,
            scale,
            lo,
            span,
            none_valid,
        }
    }
}

impl DepthSampler for U16Depth<'_> {
    type Raw = i32;

    #[inline]
    fn raw(&self, pixel: i32) -> i32 {
        i32::from(self.data.get(pixel as usize).copied().unwrap_or(0))
    }

    #[inline]
    fn metres(&self, raw: i32) -> f32 {
        let lo = i32::from(self.lo);
        let ok = (raw >= lo) & (raw <= lo + i32::from(self.span)) & !self.none_valid;
        if ok {
            raw as f32 * self.scale
        } else {
            f32::NEG_INFINITY
        }
    }

    fn scan_band(
        &self,
        v0: usize,
        v1: usize,
        tile: usize,
        tmin: &mut [f32],
        tmax: &mut [f32],
    ) -> u64 {
        tmin.fill(f32::INFINITY);
        tmax.fill(f32::NEG_INFINITY);
        if self.none_valid {
            return 0;
        }
        let w = self.width;
        // Per column over the band: with `key = raw − lo` (wrapping), a value is valid iff
        // `key <= span`, and every invalid key (0 or beyond the range) is larger than every valid
        // one, also after `span − key` (wrapping). So the smallest key is the smallest valid
        // value and the smallest `span − key` the largest, with no masks: two minima per pixel.
        // Biased to i16 (`^ 0x8000`) because SSE2 has signed 16-bit min only.
        let mut colmin = vec![i16::MAX; w];
        let mut colmax = vec![i16::MAX; w];
        // per-column count of valid pixels; a band is at most 64 rows, so u16 cannot overflow
        let mut colcount = vec![0u16; w];
        let (lo_raw, span) = (self.lo, self.span);
        let span_b = (span ^ 0x8000) as i16;
        for v in v0..v1.min(v0 + 64) {
            let Some(row) = self.data.get(v * w..(v + 1) * w) else {
                continue;
            };
            let cols = colmin
                .iter_mut()
                .zip(colmax.iter_mut())
                .zip(colcount.iter_mut());
            for (((mn, mx), n), &r) in cols.zip(row) {
                let key = r.wrapping_sub(lo_raw);
                let key_b = (key ^ 0x8000) as i16;
                *mn = (*mn).min(key_b);
                *mx = (*mx).min((span.wrapping_sub(key) ^ 0x8000) as i16);
                *n = n.wrapping_add(u16::from(key_b <= span_b));
            }
        }
        let valid = colcount.iter().map(|&n| u64::from(n)).sum();
        let unbias = |b: i16| b as u16 ^ 0x8000;
        let tiles = colmin.chunks(tile).zip(colmax.chunks(tile));
        for ((a, b), (cmin, cmax)) in tmin.iter_mut().zip(tmax.iter_mut()).zip(tiles) {
            let key_lo = unbias(cmin.iter().copied().min().unwrap_or(i16::MAX));
            let inv_hi = unbias(cmax.iter().copied().min().unwrap_or(i16::MAX));
            if key_lo <= span {
                // a valid value exists, so inv_hi <= span too
                *a = f32::from(lo_raw + key_lo) * self.scale;
                *b = f32::from(lo_raw + (span - inv_hi)) * self.scale;
            }
        }
        valid
    }

    fn rect_range(&self, rect: Rect) -> (f32, f32) {
        if self.none_valid {
            return (f32::INFINITY, f32::NEG_INFINITY);
        }
        // the wrapping-key trick of `scan_band`
        let (lo_raw, span) = (self.lo, self.span);
        let (mut key_lo, mut inv_hi) = (u16::MAX, u16::MAX);
        for v in rect.v0..rect.v0 + rect.h {
            let start = v * self.width + rect.u0;
            for &r in self.data.get(start..start + rect.w).unwrap_or(&[]) {
                let key = r.wrapping_sub(lo_raw);
                key_lo = key_lo.min(key);
                inv_hi = inv_hi.min(span.wrapping_sub(key));
            }
        }
        if key_lo <= span {
            (
                f32::from(lo_raw + key_lo) * self.scale,
                f32::from(lo_raw + (span - inv_hi)) * self.scale,
            )
        } else {
            (f32::INFINITY, f32::NEG_INFINITY)
        }
    }
}

/// Depth in metres.
struct F32Depth<'a> {
    data: &'a [f32],
    width: usize,
    min_m: f32,
    max_m: f32,
}

impl F32Depth<'_> {
    #[inline]
    fn valid(&self, d: f32) -> bool {
        (d >= self.min_m) & (d <= self.max_m)
    }
}

impl DepthSampler for F32Depth<'_> {
    type Raw = f32;

    #[inline]
    fn raw(&self, pixel: i32) -> f32 {
        self.data.get(pixel as usize).copied().unwrap_or(0.0)
    }

    #[inline]
    fn metres(&self, d: f32) -> f32 {
        if self.valid(d) { d } else { f32::NEG_INFINITY }
    }

    fn scan_band(
        &self,
        v0: usize,
        v1: usize,
        tile: usize,
        tmin: &mut [f32],
        tmax: &mut [f32],
    ) -> u64 {
        tmin.fill(f32::INFINITY);
        tmax.fill(f32::NEG_INFINITY);
        let w = self.width;
        let mut colmin = vec![f32::INFINITY; w];
        let mut colmax = vec![f32::NEG_INFINITY; w];
        let mut colcount = vec![0u32; w];
        for v in v0..v1 {
            let Some(row) = self.data.get(v * w..(v + 1) * w) else {
                continue;
            };
            let cols = colmin
                .iter_mut()
                .zip(colmax.iter_mut())
                .zip(colcount.iter_mut());
            for (((lo, hi), n), &d) in cols.zip(row) {
                let ok = self.valid(d);
                *lo = lo.min(if ok { d } else { f32::INFINITY });
                *hi = hi.max(if ok { d } else { f32::NEG_INFINITY });
                *n += u32::from(ok);
            }
        }
        let valid = colcount.iter().map(|&n| u64::from(n)).sum();
        let tiles = colmin.chunks(tile).zip(colmax.chunks(tile));
        for ((a, b), (cmin, cmax)) in tmin.iter_mut().zip(tmax.iter_mut()).zip(tiles) {
            *a = cmin.iter().copied().fold(f32::INFINITY, f32::min);
            *b = cmax.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        }
        valid
    }

    fn rect_range(&self, rect: Rect) -> (f32, f32) {
        let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
        for v in rect.v0..rect.v0 + rect.h {
            let start = v * self.width + rect.u0;
            for &d in self.data.get(start..start + rect.w).unwrap_or(&[]) {
                if self.valid(d) {
                    lo = lo.min(d);
                    hi = hi.max(d);
                }
            }
        }
        (lo, hi)
    }
}

/// The per-voxel update, shared by all workers.
struct Kernel<'a, D> {
    depth: &'a D,
    color: Option<&'a [u8]>,
    width: i32,
    height: i32,
    trunc: f32,
    max_weight: f32,
    /// `reference_depth_m²` of [`ObservationWeight::FallingWithDepth`].
    reference_sq: f32,
    voxel_m: f64,
    proj: [[f64; 3]; 3],
    proj_t: [f64; 3],
    cx: f32,
    cy: f32,
    inv_fx: f32,
    inv_fy: f32,
    /// `offsets[r][n]`: `[U, V, Z]` component `r` of block voxel `n` relative to voxel 0.
    offsets: Box<[[f32; BLOCK_VOXELS]; 3]>,
    /// Run the AVX2 + FMA build of the kernel (detected on this CPU, and allowed by config).
    avx2: bool,
}

/// Per-voxel intermediate results of one block (kept between the kernel's passes).
struct Lanes<R> {
    // (boxed and reused across blocks: zeroing 12 kB per block would cost more than the work)
    pix: [i32; BLOCK_VOXELS],
    lam: [f32; BLOCK_VOXELS],
    z: [f32; BLOCK_VOXELS],
    raw: [R; BLOCK_VOXELS],
    /// Share of the new observation in the colour average; 0 = do not fuse colour here.
    alpha: [f32; BLOCK_VOXELS],
}

impl<R: Copy + Default> Lanes<R> {
    fn new() -> Box<Self> {
        Box::new(Self {
            pix: [0; BLOCK_VOXELS],
            lam: [1.0; BLOCK_VOXELS],
            z: [0.0; BLOCK_VOXELS],
            raw: [R::default(); BLOCK_VOXELS],
            alpha: [0.0; BLOCK_VOXELS],
        })
    }
}

impl<D: DepthSampler> Kernel<'_, D> {
    /// Offsets of every voxel of a block from voxel 0 in `[U, V, Z]`.
    fn offsets(step: [[f32; 3]; 3]) -> Box<[[f32; BLOCK_VOXELS]; 3]> {
        let mut out = Box::new([[0f32; BLOCK_VOXELS]; 3]);
        for (r, row) in out.iter_mut().enumerate() {
            for (n, o) in row.iter_mut().enumerate() {
                let [i, j, k] = Block::coords(n).map(|c| c as f32);
                *o = i * step[0][r] + j * step[1][r] + k * step[2][r];
            }
        }
        out
    }

    /// Updates every voxel of one block; returns how many were updated. `FALLING` selects
    /// [`ObservationWeight::FallingWithDepth`] (else every observation weighs 1), `RAY`
    /// [`SignedDistance::AlongRay`] (else [`SignedDistance::ZDepth`]).
    ///
    /// Works in passes over all 512 voxels so the arithmetic ones vectorise: project, gather
    /// depth (scalar), fuse the distance, fuse colour (scalar, near the surface only).
    /// [`Kernel::integrate_block`] built for the widest vector unit this CPU has: the same
    /// source compiled once for baseline x86-64 (or the target's default) and once with AVX2 +
    /// FMA, chosen at run time. Only plain IEEE arithmetic is vectorised (no `mul_add`, no
    /// reductions), so both builds give bit-identical blocks.
    #[inline]
    fn dispatch<const FALLING: bool, const RAY: bool>(
        &self,
        key: BlockKey,
        block: &mut Block,
        lanes: &mut Lanes<D::Raw>,
    ) -> u32 {
        #[cfg(target_arch = "x86_64")]
        if self.avx2 {
            #[allow(unsafe_code)]
            // SAFETY: `avx2` is set only when `is_x86_feature_detected!` found both AVX2 and
            // FMA on this CPU, which is the one requirement of calling a function compiled with
            // `#[target_feature(enable = "avx2,fma")]`.
            return unsafe { self.integrate_block_avx2::<FALLING, RAY>(key, block, lanes) };
        }
        self.integrate_block_portable::<FALLING, RAY>(key, block, lanes)
    }

    #[inline(never)]
    fn integrate_block_portable<const FALLING: bool, const RAY: bool>(
        &self,
        key: BlockKey,
        block: &mut Block,
        lanes: &mut Lanes<D::Raw>,
    ) -> u32 {
        self.integrate_block::<FALLING, RAY>(key, block, lanes)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    #[inline(never)]
    fn integrate_block_avx2<const FALLING: bool, const RAY: bool>(
        &self,
        key: BlockKey,
        block: &mut Block,
        lanes: &mut Lanes<D::Raw>,
    ) -> u32 {
        self.integrate_block::<FALLING, RAY>(key, block, lanes)
    }

    // Inlined into both builds above, so that each is compiled for its own target features.
    #[allow(clippy::inline_always)]
    #[inline(always)]
    fn integrate_block<const FALLING: bool, const RAY: bool>(
        &self,
        key: BlockKey,
        block: &mut Block,
        lanes: &mut Lanes<D::Raw>,
    ) -> u32 {
        let o = key.origin_voxel();
        let s = self.voxel_m;
        let c = [
            (f64::from(o[0]) + 0.5) * s,
            (f64::from(o[1]) + 0.5) * s,
            (f64::from(o[2]) + 0.5) * s,
        ];
        let p = &self.proj;
        let t = &self.proj_t;
        let base_u = (p[0][0] * c[0] + p[0][1] * c[1] + p[0][2] * c[2] + t[0]) as f32;
        let base_v = (p[1][0] * c[0] + p[1][1] * c[1] + p[1][2] * c[2] + t[1]) as f32;
        let base_z = (p[2][0] * c[0] + p[2][1] * c[1] + p[2][2] * c[2] + t[2]) as f32;
        let width_f = self.width as f32;
        // pixel centres at integers: pixel i covers [i - 0.5, i + 0.5)
        let (u_end, v_end) = (width_f - 0.5, self.height as f32 - 0.5);
        // Pass 1 (vectorises): project every voxel centre to a pixel index (-1 = outside).
        let [ou, ov, oz] = &*self.offsets;
        let mut any = 0i32;
        for n in 0..BLOCK_VOXELS {
            let z = base_z + oz[n];
            let inv = 1.0 / z;
            let u = (base_u + ou[n]) * inv;
            let v = (base_v + ov[n]) * inv;
            // false for NaN; when true, |u|, |v| are small enough for `round_small`
            let inside =
                (z > MIN_VOXEL_Z_M) & (u >= -0.5) & (u < u_end) & (v >= -0.5) & (v < v_end);
            // the pixel index computed in f32 (exact below 2²³, checked in `Geometry::new`):
            // SSE2 has no 32-bit integer vector multiply
            let at = to_index(round_f32(v) * width_f + round_f32(u));
            lanes.pix[n] = if inside { at } else { -1 };
            lanes.z[n] = z;
            if RAY {
                let xn = (u - self.cx) * self.inv_fx;
                let yn = (v - self.cy) * self.inv_fy;
                lanes.lam[n] = (1.0 + xn * xn + yn * yn).sqrt();
            }
            any |= i32::from(inside);
        }
        if any == 0 {
            return 0;
        }
        // Pass 2: gather the depth values.
        for (raw, &at) in lanes.raw.iter_mut().zip(&lanes.pix) {
            *raw = self.depth.raw(at);
        }
        // Pass 3 (vectorises): weighted running average of the truncated distance.
        let (trunc, max_weight, reference_sq) = (self.trunc, self.max_weight, self.reference_sq);
        let mut updated = 0u32;
        let mut near = 0u32;
        for n in 0..BLOCK_VOXELS {
            let d = self.depth.metres(lanes.raw[n]);
            let sdf = if RAY {
                (d - lanes.z[n]) * lanes.lam[n]
            } else {
                d - lanes.z[n]
            };
            let upd = sdf >= -trunc; // false for invalid depth (-inf)
            // `if a < b { a } else { b }` rather than f32::min: one minps, no NaN fix-ups
            let obs = if sdf < trunc { sdf } else { trunc };
            let w = if FALLING {
                let w = reference_sq / (d * d);
                if w < 1.0 { w } else { 1.0 }
            } else {
                1.0
            };
            let (s0, w0) = (block.tsdf[n], block.weight[n]);
            let wn = w0 + w;
            let inv = 1.0 / wn;
            let s1 = (w0 * s0 + w * obs) * inv;
            // the average of values in [-trunc, trunc] may round one ulp outside
            let s1 = if s1 > -trunc { s1 } else { -trunc };
            let s1 = if s1 < trunc { s1 } else { trunc };
            let w1 = if wn < max_weight { wn } else { max_weight };
            // Bit selects, not `if upd { .. } else { s0 }`: LLVM turns a select against the
            // loaded value into a conditional store, which SSE2 can only do lane by lane.
            let keep = u32::from(upd).wrapping_neg();
            block.tsdf[n] = select_bits(keep, s1, s0);
            block.weight[n] = select_bits(keep, w1, w0);
            let is_near = upd & (sdf < trunc);
            lanes.alpha[n] = if is_near { w * inv } else { 0.0 };
            updated += u32::from(upd);
            near += u32::from(is_near);
        }
        // Pass 4: colour, only near the surface (|sdf| < trunc). A black voxel counts as not yet
        // coloured (free-space observations raise the weight but carry no colour).
        if let Some(color) = self.color
            && near > 0
        {
            for n in 0..BLOCK_VOXELS {
                let alpha = lanes.alpha[n];
                if alpha <= 0.0 {
                    continue;
                }
                let at = lanes.pix[n] as usize * 3;
                let Some(rgb) = color.get(at..).and_then(<[u8]>::first_chunk::<3>) else {
                    continue;
                };
                let c0 = block.color[n];
                block.color[n] = if c0 == [0, 0, 0] {
                    *rgb // never coloured: take the observation as it is
                } else {
                    // old + α (new − old) lies in [0, 255]: the rounding cannot leave u8
                    let mix = |old: u8, new: u8| {
                        let old = f32::from(old);
                        round_small(old + alpha * (f32::from(new) - old)) as u8
                    };
                    [mix(c0[0], rgb[0]), mix(c0[1], rgb[1]), mix(c0[2], rgb[2])]
                };
            }
        }
        updated
    }
}
