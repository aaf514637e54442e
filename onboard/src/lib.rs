//! The companion-computer runtime of gta.
//!
//! - [`mapping`]: projective TSDF integration of depth frames into the shared
//!   [`gta_proto::map::VoxelMap`].
//!
//! It depends on `gta-proto` and never on `gta-offboard`.

pub mod mapping;
