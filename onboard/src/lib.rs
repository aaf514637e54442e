//! The companion-computer runtime of gta.
//!
//! - [`hal`]: the clock (and, later, the hardware traits) the logic takes its inputs from.
//! - [`mapping`]: projective TSDF integration of depth frames into the shared
//!   [`gta_proto::map::VoxelMap`].
//!
//! It depends on `gta-proto` and never on `gta-offboard`.

pub mod hal;
pub mod mapping;
