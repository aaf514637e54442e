//! The companion-computer runtime of gta.
//!
//! - [`hal`]: the clock (and, later, the hardware traits) the logic takes its inputs from.
//! - [`config`]: the TOML configuration.
//! - [`geofence`]: the area and ceiling the robot must stay in.
//! - [`pose`]: the pose buffer (SE(3) interpolation to capture times), NED → z-up world
//!   conversions, camera extrinsics with the servo angle.
//! - [`preflight`]: the checks of `gta-onboard check`.
//! - [`safety`]: the safety supervisor, a pure state machine.
//! - [`topo`]: the paper's topological graph (visit counts, loop alert, vertical awareness).
//! - [`keyframe`]: which frames become keyframes for the server.
//! - [`validate`]: `GoTo` validation on the local TSDF (geofence, `d_max`, surface, path).
//! - [`mapping`]: projective TSDF integration of depth frames into the shared
//!   [`gta_proto::map::VoxelMap`].
//!
//! It depends on `gta-proto` and never on `gta-offboard`.

pub mod config;
pub mod geofence;
pub mod hal;
pub mod keyframe;
pub mod mapping;
pub mod pose;
pub mod preflight;
pub mod safety;
pub mod topo;
pub mod validate;
