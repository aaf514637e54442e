//! The gta software-in-the-loop simulator.
//!
//! It plays everything outside the companion computer (physics, cameras, flight controller, Nav2)
//! over the interfaces real hardware uses. It depends on `gta-proto`, and on `gta-onboard` and
//! `gta-offboard` only as libraries where a single-process mode needs them.
//!
//! What is here so far:
//! - [`physics`]: `MuJoCo` 3.17.0 through mujoco-rs, linked to the library from the `PyPI` wheel,
//!   which the build fetches itself (see `sim/README.md`).
//! - [`world`]: procedural houses from a seed (rooms with named wall colours, doorways,
//!   labelled furniture with named colours), their description and their MJCF.
//! - [`truth`]: per-vehicle navigability grids, geodesic distances and shortest paths.
//! - [`metrics`], [`episode`], [`eval`]: the VLN-CE metrics, R2R-CE episode files and scoring;
//!   episodes generated from a house with R2R-style instructions, and the shipped benchmark set.
//! - [`camera`]: headless RGB-D cameras (EGL + `MuJoCo`'s renderer), exact z-depth, a
//!   RealSense-like depth model, `CameraInfo` intrinsics, ray-cast ground truth.
//!
//! - [`clock`]: the lockstep simulation clock and its pacing (real time × speed, as fast as
//!   possible, paused); [`control`]: pausing, stepping and pacing a running simulator from
//!   outside (in process, or over a loopback TCP line protocol).
//! - [`vehicle`], [`mavlink_fc`], [`serve`]: the quadrotor, its emulated flight controller
//!   (PX4-like or ArduPilot-like) and its `MAVLink` 2 link over UDP, behind `gta-sim serve`.
//!
//! - [`vehicle::rover`], [`ros2`]: the differential-drive rover behind an emulated Nav2 over
//!   ROS 2 (ros2-client, loopback-only DDS), its topics and camera, behind `gta-sim serve`.
//!
//! - [`world::storey`], [`episode::stairs`]: an optional second storey reached by stairs (the
//!   drone flies up, the rover cannot), its per-floor ground truth and stair episodes.
//!
//! - [`world::mesh_scene`]: static scenes from OBJ meshes (real scans): their MJCF (one mesh
//!   geom per connected piece) and ground truth by ray casting the triangles, behind
//!   `gta-sim scene --mesh` and `gta-sim metrics` (geodesic); not yet behind `serve` / `episodes`.

pub mod camera;
pub mod clock;
pub mod control;
pub mod episode;
pub mod eval;
pub mod mavlink_fc;
pub mod metrics;
pub mod mission;
pub mod physics;
pub mod rng;
pub mod ros2;
pub mod serve;
pub mod truth;
pub mod vehicle;
pub mod world;
