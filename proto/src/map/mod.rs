//! The shared TSDF voxel map.
//!
//! Space is cut into cubic voxels of side `voxel_size_m`; voxel `g = (i, j, k)` (global integer
//! index) covers `[g·s, (g+1)·s)` on each axis and has its centre at `(g + ½)·s`. Voxels are
//! grouped into blocks of [`BLOCK_SIDE`]³ keyed by [`BlockKey`] (`g = key·8 + local`). Only
//! blocks that something touched are stored. A voxel holds a truncated signed distance in metres
//! (clamped to `±truncation_m`, positive in front of the surface), an integration weight (0 means
//! never observed) and an RGB colour.
//!
//! Every change goes through [`VoxelMap::edit`], which advances the map's version and stamps each
//! block it hands out with that version; this is the dirty tracking that map deltas are built on.
//!
//! - storage: [`VoxelMap`], [`Block`], [`BlockKey`], [`MapParams`], versioned [`MapEdit`]s.
//! - queries: [`VoxelMap::sdf_at`], [`VoxelMap::sample_at`], [`VoxelMap::ray_cast`],
//!   [`VoxelMap::top_surface_height`], [`VoxelMap::occupancy_at`].
//! - traversability: [`traverse`], the column rule the robot's `GoTo` validation and the
//!   server's planning grid share.
//! - surface: [`VoxelMap::extract_mesh`] (marching cubes with a derived case table) and
//!   [`Mesh::write_ply`].
//! - link: [`VoxelMap::delta_since`], [`VoxelMap::snapshot`], [`VoxelMap::apply`],
//!   [`VoxelMap::content_hash`]; the payload layout is documented in [`delta`].

pub mod delta;
mod mesh;
mod query;
mod storage;
pub mod traverse;

pub use delta::{
    ApplyOutcome, DecodeLimits, DecodedDelta, Delta, DeltaError, QuantBlock, dequantise_tsdf,
    dequantise_weight, quantise_tsdf, quantise_weight,
};
pub use mesh::{AMBIGUOUS_FACE_RULE, CaseTable, Mesh, case_table, corner_offset, edge_start};
pub use query::{BlockCache, Occupancy, RayHit, SdfSample};
pub use storage::{
    BLOCK_SIDE, BLOCK_VOXELS, Block, BlockKey, MAX_BLOCK_COORD, MapEdit, MapError, MapParams,
    Voxel, VoxelMap,
};
