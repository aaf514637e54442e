//! TSDF integration: depth frames fused into the shared [`gta_proto::map::VoxelMap`].
//!
//! [`TsdfIntegrator::integrate`] is projective integration (as in `Open3D`'s legacy
//! `ScalableTSDFVolume` and voxblox's "projective" integrator), per frame:
//!
//! 1. **Validate** the frame (buffer sizes, intrinsics, depth scale, pose, map range). A bad
//!    frame is refused with an error naming the field before anything is written.
//! 2. **Find the blocks the truncation band touches.** The image is cut into square tiles whose
//!    footprint at maximum depth is about half a block (15 px at 5 cm voxels, 6 px at 2 cm, for
//!    a 385 px focal length and 5 m range). One vectorised pass over the depth image gives each
//!    tile's smallest and largest valid depth `[dmin, dmax]`; the band `[dmin − trunc, dmax +
//!    trunc]` along the tile's centre ray is cut into pieces no longer than two blocks, and each
//!    piece's bounding box, grown by the tile footprint's lateral half-diagonal at its far end,
//!    contains the band of every pixel of the tile. So no block the band touches is missed,
//!    whatever the tile size (tests compare against tiles of one pixel). Tiles whose depth
//!    spreads over more than a block (depth edges) are split into quarters down to single
//!    pixels, so the free space behind an edge is not swept. The boxes are de-duplicated on a
//!    per-frame grid, blocks wholly outside the view frustum dropped and the keys sorted: the
//!    result is deterministic.
//! 3. **Update** every voxel of those blocks, in parallel over blocks (blocks are independent,
//!    so the result is bit-identical for any thread count). A voxel centre is moved into the
//!    camera (`x` right, `y` down, `z` forward) and projected to the pixel
//!    `(round(fx·x/z + cx), round(fy·y/z + cy))` (pixel centres at integer coordinates). It is
//!    skipped when outside the image, when the pixel has no depth `d` in
//!    `[min_depth_m, max_depth_m]`, or when its signed distance is below `−trunc` (more than the
//!    truncation behind the surface). The signed distance is, by default
//!    ([`SignedDistance::AlongRay`]), the projective z-depth difference `d − z` scaled to the
//!    distance along the voxel's viewing ray, `(d − z)·‖(x/z, y/z, 1)‖`, as `Open3D`'s legacy
//!    integrator does; [`SignedDistance::ZDepth`] keeps the plain `d − z`. The observation
//!    `min(sdf, trunc)` is fused by the weighted running average `S ← (W·S + w·obs) / (W + w)`,
//!    `W ← min(W + w, max_weight)`, so voxels in front of the surface are carved towards free
//!    (`+trunc`). Colour is fused by the same average, only for voxels near the surface
//!    (`|sdf| < trunc`); a black voxel counts as not yet coloured and takes the observed colour
//!    (free-space observations raise a voxel's weight but carry no colour).
//!    Candidate blocks the map does not hold yet are integrated into scratch blocks first and
//!    only those that received an observation are allocated, so no empty block enters the map.
//!
//! The whole frame is one [`gta_proto::map::VoxelMap::edit`]: the map version advances by one
//! per frame and every visited block is stamped with it (dirty for the next map delta).
//!
//! Performance notes: the per-voxel work runs in passes over the 512 voxels of a block so that
//! the arithmetic vectorises (rounding and pixel indices through float bit tricks, selects on
//! bit masks, no integer multiplies); only the depth and colour gathers are scalar. The kernel
//! is compiled for baseline x86-64 (SSE2) and again with AVX2 + FMA, picked at run time
//! ([`TsdfIntegrator::wide_vectors`]); both give bit-identical maps. `tsdf-bench` measures it
//! on the shared dataset (`--kernel portable` forces the baseline build).

mod frame;
mod tsdf;

pub use frame::{CameraIntrinsics, DepthFrame, DepthImage};
pub use tsdf::{
    IntegrateError, IntegrationStats, IntegratorConfig, ObservationWeight, SignedDistance,
    TsdfIntegrator,
};

#[cfg(test)]
mod tests;
