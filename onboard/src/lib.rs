//! The companion-computer runtime of gta.
//!
//! - [`hal`]: the clock (and, later, the hardware traits) the logic takes its inputs from.
//! - [`config`]: the TOML configuration.
//! - [`control`]: the drone's local planner and `GoTo` executor (setpoints, progress).
//! - [`geofence`]: the area and ceiling the robot must stay in.
//! - [`pose`]: the pose buffer (SE(3) interpolation to capture times), NED → z-up world
//!   conversions, camera extrinsics with the servo angle.
//! - [`preflight`]: the checks of `gta-onboard check`.
//! - [`safety`]: the safety supervisor, a pure state machine.
//! - [`topo`]: the paper's topological graph (visit counts, loop alert, vertical awareness).
//! - [`keyframe`]: which frames become keyframes for the server.
//! - [`validate`]: `GoTo` validation on the local TSDF (geofence, `d_max`, surface, path).
//! - [`mavlink`]: the drone's flight controller over MAVLink 2 (PX4 or ArduPilot).
//! - [`ros2`]: the ROS 2 camera, odometry and Nav2 client (ros2-client, no ROS 2 install).
//! - [`record`]: the always-on MCAP recorder and `replay` of a recording.
//! - [`notify`]: systemd's `sd_notify` (`READY=1`, `WATCHDOG=1`), std only.
//! - [`servo`]: the camera servo on Linux sysfs PWM (calibration, rate limit, angle over time).
//! - [`realsense`]: RealSense frameset conversion and hardware-timestamp mapping (plain Rust).
//! - [`runtime`]: `gta-onboard run`, the run loop that ties the parts together.
//! - [`mapping`]: projective TSDF integration of depth frames into the shared
//!   [`gta_proto::map::VoxelMap`].
//!
//! It depends on `gta-proto` and never on `gta-offboard`.

pub mod config;
pub mod control;
pub mod geofence;
pub mod hal;
pub mod keyframe;
pub mod lockstep;
pub mod mapping;
pub mod mavlink;
pub mod notify;
pub mod pose;
pub mod preflight;
pub mod realsense;
pub mod record;
pub mod ros2;
pub mod runtime;
pub mod safety;
pub mod servo;
pub mod topo;
pub mod uplink;
pub mod validate;
