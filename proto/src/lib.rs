//! What both sides of gta share: the wire protocol and the voxel map it describes.
//!
//! - [`map`]: the sparse TSDF voxel map (8³-voxel blocks), its queries, dirty tracking, the
//!   quantised + zstd map deltas that cross the link, and the content hash both sides compare.
//!
//! This crate does no I/O and has no async runtime; `gta-onboard` and `gta-offboard` both depend
//! on it and never on each other.
#![warn(missing_docs)]

pub mod map;
