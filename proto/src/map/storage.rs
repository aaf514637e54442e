//! Sparse block storage, parameters and dirty tracking.

use std::sync::{Mutex, MutexGuard, PoisonError};

use rustc_hash::FxHashMap;

/// Voxels along one side of a block.
pub const BLOCK_SIDE: usize = 8;
/// Voxels in one block.
pub const BLOCK_VOXELS: usize = BLOCK_SIDE * BLOCK_SIDE * BLOCK_SIDE;
/// Largest absolute block coordinate on any axis. Keeps every global voxel index inside `i32`
/// with room to spare (at 5 cm voxels this is ±419 km).
pub const MAX_BLOCK_COORD: i32 = 1 << 20;

/// Errors from building or changing a map.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MapError {
    /// A block coordinate lies outside `±MAX_BLOCK_COORD`.
    #[error("block key {key:?} is out of range (|coordinate| must be <= {MAX_BLOCK_COORD})")]
    KeyOutOfRange {
        /// The offending key.
        key: BlockKey,
    },
    /// Map parameters that cannot describe a map.
    #[error("invalid map parameters: {field} = {value} ({why})")]
    InvalidParams {
        /// Which parameter.
        field: &'static str,
        /// Its value.
        value: f32,
        /// What is wrong with it.
        why: &'static str,
    },
}

/// `v.floor()` for finite `v` of magnitude below 2⁶², NaN and infinities passed through (the
/// callers reject them): the map's voxel lookups floor three coordinates each, and on a
/// baseline x86-64 target `f64::floor` is a library call.
#[inline]
pub(crate) fn floor(v: f64) -> f64 {
    if !v.is_finite() || v.abs() >= 4.0e18 {
        return v.floor();
    }
    let t = v as i64 as f64;
    if t > v { t - 1.0 } else { t }
}

/// Integer coordinates of a block: block `key` holds global voxels `key·8 .. key·8 + 7`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct BlockKey {
    /// Block x.
    pub x: i32,
    /// Block y.
    pub y: i32,
    /// Block z.
    pub z: i32,
}

impl BlockKey {
    /// A key, without range checks (see [`BlockKey::in_range`]).
    pub const fn new(x: i32, y: i32, z: i32) -> Self {
        Self { x, y, z }
    }

    /// Whether every coordinate lies within `±MAX_BLOCK_COORD`.
    pub const fn in_range(self) -> bool {
        self.x.abs() <= MAX_BLOCK_COORD
            && self.y.abs() <= MAX_BLOCK_COORD
            && self.z.abs() <= MAX_BLOCK_COORD
    }

    /// The block holding global voxel `g`, and the voxel's index inside that block.
    pub const fn of_voxel(g: [i32; 3]) -> (Self, usize) {
        let side = BLOCK_SIDE as i32;
        let key = Self::new(
            g[0].div_euclid(side),
            g[1].div_euclid(side),
            g[2].div_euclid(side),
        );
        let local = Block::index(
            g[0].rem_euclid(side) as usize,
            g[1].rem_euclid(side) as usize,
            g[2].rem_euclid(side) as usize,
        );
        (key, local)
    }

    /// Global index of this block's voxel `(0, 0, 0)`.
    pub const fn origin_voxel(self) -> [i32; 3] {
        let side = BLOCK_SIDE as i32;
        [self.x * side, self.y * side, self.z * side]
    }
}

/// Resolution and truncation of a map.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MapParams {
    /// Side of one voxel, metres.
    pub voxel_size_m: f32,
    /// Truncation distance of the signed distance, metres.
    pub truncation_m: f32,
}

impl MapParams {
    /// Checked parameters: both finite and positive, truncation at least one voxel.
    pub fn new(voxel_size_m: f32, truncation_m: f32) -> Result<Self, MapError> {
        if !(voxel_size_m.is_finite() && voxel_size_m > 0.0) {
            return Err(MapError::InvalidParams {
                field: "voxel_size_m",
                value: voxel_size_m,
                why: "must be finite and > 0",
            });
        }
        if !(truncation_m.is_finite() && truncation_m >= voxel_size_m) {
            return Err(MapError::InvalidParams {
                field: "truncation_m",
                value: truncation_m,
                why: "must be finite and at least one voxel",
            });
        }
        Ok(Self {
            voxel_size_m,
            truncation_m,
        })
    }

    /// Side of one block, metres.
    pub fn block_size_m(&self) -> f32 {
        self.voxel_size_m * BLOCK_SIDE as f32
    }

    /// Global index of the voxel containing world point `p` (metres). `None` for non-finite
    /// points or points whose block would be out of range.
    pub fn voxel_of(&self, p: [f64; 3]) -> Option<[i32; 3]> {
        let mut g = [0i32; 3];
        for (gi, &pi) in g.iter_mut().zip(&p) {
            *gi = self.voxel_index(pi)?;
        }
        Some(g)
    }

    /// The voxel index along one axis of world coordinate `v` (metres): what
    /// [`MapParams::voxel_of`] gives on each axis; `None` when not finite or out of range.
    pub fn voxel_index(&self, v: f64) -> Option<i32> {
        let s = f64::from(self.voxel_size_m);
        let limit = f64::from(MAX_BLOCK_COORD) * BLOCK_SIDE as f64;
        let u = floor(v / s);
        if !u.is_finite() || u.abs() >= limit {
            return None;
        }
        Some(u as i32)
    }

    /// World position (metres) of the centre of global voxel `g`.
    pub fn voxel_center(&self, g: [i32; 3]) -> [f64; 3] {
        let s = f64::from(self.voxel_size_m);
        g.map(|gi| (f64::from(gi) + 0.5) * s)
    }
}

/// One voxel's content.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Voxel {
    /// Truncated signed distance, metres, in `[-truncation_m, truncation_m]`.
    pub tsdf: f32,
    /// Accumulated weight; 0 means never observed.
    pub weight: f32,
    /// Colour, RGB8.
    pub color: [u8; 3],
}

/// 8³ voxels, stored as structure of arrays, x fastest: `index = x + 8·(y + 8·z)`.
#[derive(Clone, PartialEq)]
pub struct Block {
    /// Truncated signed distance per voxel, metres.
    pub tsdf: [f32; BLOCK_VOXELS],
    /// Weight per voxel; 0 = unobserved.
    pub weight: [f32; BLOCK_VOXELS],
    /// RGB8 colour per voxel.
    pub color: [[u8; 3]; BLOCK_VOXELS],
}

impl std::fmt::Debug for Block {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let observed = self.weight.iter().filter(|&&w| w > 0.0).count();
        f.debug_struct("Block")
            .field("observed_voxels", &observed)
            .finish_non_exhaustive()
    }
}

impl Block {
    /// A block with every voxel unobserved (weight 0, distance `truncation_m`, black).
    pub fn unobserved(truncation_m: f32) -> Self {
        Self {
            tsdf: [truncation_m; BLOCK_VOXELS],
            weight: [0.0; BLOCK_VOXELS],
            color: [[0; 3]; BLOCK_VOXELS],
        }
    }

    /// Index of local voxel `(x, y, z)`, each in `0..8`.
    #[inline]
    pub const fn index(x: usize, y: usize, z: usize) -> usize {
        x + BLOCK_SIDE * (y + BLOCK_SIDE * z)
    }

    /// Local `(x, y, z)` of voxel `index`.
    #[inline]
    pub const fn coords(index: usize) -> [usize; 3] {
        [
            index % BLOCK_SIDE,
            (index / BLOCK_SIDE) % BLOCK_SIDE,
            index / (BLOCK_SIDE * BLOCK_SIDE),
        ]
    }

    /// The voxel at `index`.
    #[inline]
    pub fn voxel(&self, index: usize) -> Voxel {
        Voxel {
            tsdf: self.tsdf[index],
            weight: self.weight[index],
            color: self.color[index],
        }
    }
}

/// A sparse TSDF voxel map: blocks allocated on demand, each stamped with the version that last
/// changed it.
#[derive(Debug, Clone)]
pub struct VoxelMap {
    params: MapParams,
    version: u64,
    keys: Vec<BlockKey>,
    blocks: Vec<Block>,
    changed_in: Vec<u64>,
    index: FxHashMap<BlockKey, u32>,
    /// Smallest and largest block coordinates on each axis over all allocated blocks.
    bounds: Option<(BlockKey, BlockKey)>,
    /// Per-slot digests for [`VoxelMap::content_hash`], each with the `changed_in` stamp it
    /// was computed at, so a hash re-quantises only the blocks changed since the last one.
    digests: DigestCache,
}

/// Per-slot `(changed_in stamp, digest)` of the quantised block; `None`: not computed or
/// invalidated. Behind a mutex because hashing takes `&self`.
#[derive(Debug, Default)]
pub(crate) struct DigestCache(Mutex<Vec<Option<(u64, u128)>>>);

impl DigestCache {
    pub(crate) fn lock(&self) -> MutexGuard<'_, Vec<Option<(u64, u128)>>> {
        // The cache holds no invariant a panic could break: every entry is checked against
        // its block's stamp before use.
        self.0.lock().unwrap_or_else(PoisonError::into_inner)
    }

    fn invalidate(&mut self, slot: usize) {
        let v = self.0.get_mut().unwrap_or_else(PoisonError::into_inner);
        if let Some(e) = v.get_mut(slot) {
            *e = None;
        }
    }

    fn clear(&mut self) {
        self.0
            .get_mut()
            .unwrap_or_else(PoisonError::into_inner)
            .clear();
    }
}

impl Clone for DigestCache {
    fn clone(&self) -> Self {
        Self(Mutex::new(self.lock().clone()))
    }
}

impl VoxelMap {
    /// An empty map at version 0.
    pub fn new(params: MapParams) -> Self {
        Self {
            params,
            version: 0,
            keys: Vec::new(),
            blocks: Vec::new(),
            changed_in: Vec::new(),
            index: FxHashMap::default(),
            bounds: None,
            digests: DigestCache::default(),
        }
    }

    /// The map's resolution and truncation.
    pub fn params(&self) -> &MapParams {
        &self.params
    }

    /// Version of the last change (0 for a map nothing has changed).
    pub fn version(&self) -> u64 {
        self.version
    }

    /// Number of allocated blocks.
    pub fn block_count(&self) -> usize {
        self.blocks.len()
    }

    /// Whether no block is allocated.
    pub fn is_empty(&self) -> bool {
        self.blocks.is_empty()
    }

    /// Slot of the block at `key`, if allocated. Slots are stable for the map's lifetime.
    #[inline]
    pub fn slot(&self, key: BlockKey) -> Option<usize> {
        self.index.get(&key).map(|&i| i as usize)
    }

    /// The block at `key`, if allocated.
    #[inline]
    pub fn block(&self, key: BlockKey) -> Option<&Block> {
        self.slot(key).map(|i| &self.blocks[i])
    }

    /// The block in `slot` (see [`VoxelMap::slot`]).
    pub fn block_at(&self, slot: usize) -> Option<&Block> {
        self.blocks.get(slot)
    }

    /// Key of the block in `slot`.
    pub fn key_at(&self, slot: usize) -> Option<BlockKey> {
        self.keys.get(slot).copied()
    }

    /// Version that last changed the block in `slot`.
    pub fn changed_in(&self, slot: usize) -> Option<u64> {
        self.changed_in.get(slot).copied()
    }

    /// All allocated blocks with their keys, in allocation order.
    pub fn blocks(&self) -> impl ExactSizeIterator<Item = (BlockKey, &Block)> {
        self.keys.iter().copied().zip(&self.blocks)
    }

    /// The smallest and the largest block coordinate on each axis over all allocated blocks (the
    /// corners of the block-aligned box that holds the whole map); `None` for an empty map.
    pub fn block_bounds(&self) -> Option<(BlockKey, BlockKey)> {
        self.bounds
    }

    /// Keys of all allocated blocks, sorted (the order everything serialised uses).
    pub fn sorted_keys(&self) -> Vec<BlockKey> {
        let mut keys = self.keys.clone();
        keys.sort_unstable();
        keys
    }

    /// The voxel with global index `g`; `None` if its block is not allocated.
    #[inline]
    pub fn voxel(&self, g: [i32; 3]) -> Option<Voxel> {
        let (key, local) = BlockKey::of_voxel(g);
        self.block(key).map(|b| b.voxel(local))
    }

    /// Starts a change. The map's version advances by one now; every block the returned
    /// [`MapEdit`] allocates or hands out mutably is stamped with the new version.
    pub fn edit(&mut self) -> MapEdit<'_> {
        self.version += 1;
        MapEdit { map: self }
    }

    /// Sets the version without touching blocks. For a mirror that receives a map from a delta.
    pub(crate) fn set_version(&mut self, version: u64) {
        self.version = version;
    }

    /// Inserts the block at `key`, or overwrites it if allocated, and stamps it `changed_in`.
    /// The caller has checked `key.in_range()`. Returns the slot.
    pub(crate) fn put_block(&mut self, key: BlockKey, block: Block, changed_in: u64) -> usize {
        debug_assert!(key.in_range(), "put_block with out-of-range key {key:?}");
        if let Some(slot) = self.slot(key) {
            self.blocks[slot] = block;
            self.changed_in[slot] = changed_in;
            // The stamp alone could repeat (a block rewritten at the version it had).
            self.digests.invalidate(slot);
            return slot;
        }
        self.push_block(key, block, changed_in)
    }

    /// Drops every block (the version stays), keeping the allocations for reuse.
    pub(crate) fn clear_blocks(&mut self) {
        self.keys.clear();
        self.blocks.clear();
        self.changed_in.clear();
        self.index.clear();
        self.bounds = None;
        self.digests.clear();
    }

    /// The digest cache of [`VoxelMap::content_hash`].
    pub(crate) fn digest_cache(&self) -> &DigestCache {
        &self.digests
    }

    fn push_block(&mut self, key: BlockKey, block: Block, changed_in: u64) -> usize {
        let slot = self.blocks.len();
        self.keys.push(key);
        self.blocks.push(block);
        self.changed_in.push(changed_in);
        self.index.insert(key, slot as u32);
        self.bounds = Some(match self.bounds {
            None => (key, key),
            Some((lo, hi)) => (
                BlockKey::new(lo.x.min(key.x), lo.y.min(key.y), lo.z.min(key.z)),
                BlockKey::new(hi.x.max(key.x), hi.y.max(key.y), hi.z.max(key.z)),
            ),
        });
        slot
    }
}

/// A change in progress (see [`VoxelMap::edit`]).
#[derive(Debug)]
pub struct MapEdit<'a> {
    map: &'a mut VoxelMap,
}

impl MapEdit<'_> {
    /// The version this change writes.
    pub fn version(&self) -> u64 {
        self.map.version
    }

    /// The map as it stands, for reading during the change.
    pub fn map(&self) -> &VoxelMap {
        self.map
    }

    /// The slot of the block at `key`, allocating an unobserved block if there is none. A new
    /// block counts as changed.
    pub fn allocate(&mut self, key: BlockKey) -> Result<usize, MapError> {
        if let Some(slot) = self.map.slot(key) {
            return Ok(slot);
        }
        if !key.in_range() {
            return Err(MapError::KeyOutOfRange { key });
        }
        let block = Block::unobserved(self.map.params.truncation_m);
        let version = self.map.version;
        Ok(self.map.push_block(key, block, version))
    }

    /// The block in `slot`, mutably; it counts as changed.
    pub fn block_mut(&mut self, slot: usize) -> Option<&mut Block> {
        let version = self.map.version;
        let stamp = self.map.changed_in.get_mut(slot)?;
        *stamp = version;
        self.map.blocks.get_mut(slot)
    }

    /// The blocks in `slots` (sorted ascending, no repeats; others are ignored), mutably and all
    /// at once so they can be updated in parallel; they all count as changed. Returned in the
    /// order of `slots`, each with its key.
    pub fn blocks_mut(&mut self, slots: &[usize]) -> Vec<(BlockKey, &mut Block)> {
        let version = self.map.version;
        let mut out = Vec::with_capacity(slots.len());
        let mut wanted = slots.iter().copied().peekable();
        let items = self
            .map
            .keys
            .iter()
            .zip(self.map.blocks.iter_mut())
            .zip(self.map.changed_in.iter_mut())
            .enumerate();
        for (slot, ((key, block), stamp)) in items {
            let Some(&next) = wanted.peek() else { break };
            if next == slot {
                *stamp = version;
                out.push((*key, block));
                wanted.next();
                while wanted.peek() == Some(&slot) {
                    wanted.next();
                }
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_fast_floor_is_floor() {
        for k in -2000..2000 {
            let (big, small) = (f64::from(k) * 1500.37, f64::from(k) * 0.0137);
            for v in [big, small, f64::from(k), f64::from(k) * 0.05 / 0.05] {
                for x in [v, v + 0.5, v.next_up(), v.next_down()] {
                    assert_eq!(floor(x), x.floor(), "{x}");
                }
            }
        }
        for x in [
            0.0,
            -0.0,
            1e-300,
            -1e-300,
            0.999_999_999,
            -0.999_999_999,
            4.5e18,
            -9.1e18,
        ] {
            assert_eq!(floor(x), x.floor(), "{x}");
        }
        assert!(floor(f64::NAN).is_nan());
        assert_eq!(floor(f64::INFINITY), f64::INFINITY);
        assert_eq!(floor(f64::NEG_INFINITY), f64::NEG_INFINITY);
    }

    fn params() -> MapParams {
        MapParams::new(0.05, 0.15).unwrap()
    }

    #[test]
    fn voxel_index_round_trips_through_block_key() {
        for g in [[0, 0, 0], [7, 8, -1], [-9, -16, 15], [123, -456, 789]] {
            let (key, local) = BlockKey::of_voxel(g);
            let [x, y, z] = Block::coords(local);
            let o = key.origin_voxel();
            assert_eq!([o[0] + x as i32, o[1] + y as i32, o[2] + z as i32], g);
        }
    }

    #[test]
    fn voxel_of_point_uses_floor_and_centres_are_inside() {
        let p = params();
        assert_eq!(p.voxel_of([-0.01, 0.0, 0.049]), Some([-1, 0, 0]));
        let c = p.voxel_center([-1, 0, 0]);
        assert_eq!(p.voxel_of(c), Some([-1, 0, 0]));
        assert_eq!(p.voxel_of([f64::NAN, 0.0, 0.0]), None);
        assert_eq!(p.voxel_of([1e9, 0.0, 0.0]), None);
    }

    #[test]
    fn edit_stamps_touched_blocks_with_new_version() {
        let mut map = VoxelMap::new(params());
        let a = map.edit().allocate(BlockKey::new(0, 0, 0)).unwrap();
        let b = map.edit().allocate(BlockKey::new(1, 0, 0)).unwrap();
        assert_eq!((map.changed_in(a), map.changed_in(b)), (Some(1), Some(2)));
        {
            let mut edit = map.edit();
            let blocks = edit.blocks_mut(&[a]);
            assert_eq!(blocks.len(), 1);
        }
        assert_eq!((map.changed_in(a), map.changed_in(b)), (Some(3), Some(2)));
        assert_eq!(map.version(), 3);
    }

    #[test]
    fn out_of_range_key_is_refused_and_map_unchanged() {
        let mut map = VoxelMap::new(params());
        let err = map
            .edit()
            .allocate(BlockKey::new(MAX_BLOCK_COORD + 1, 0, 0));
        assert!(matches!(err, Err(MapError::KeyOutOfRange { .. })));
        assert!(map.is_empty());
    }

    #[test]
    fn bad_params_name_the_field() {
        let err = MapParams::new(0.0, 0.1).unwrap_err();
        assert!(err.to_string().contains("voxel_size_m"), "{err}");
        let err = MapParams::new(0.05, 0.01).unwrap_err();
        assert!(err.to_string().contains("truncation_m"), "{err}");
    }
}
