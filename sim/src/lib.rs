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
//! - [`metrics`], [`episode`], [`eval`]: the VLN-CE metrics, R2R-CE episode files and scoring.
//! - [`camera`]: headless RGB-D cameras (EGL + `MuJoCo`'s renderer), exact z-depth, a
//!   RealSense-like depth model, `CameraInfo` intrinsics, ray-cast ground truth.
//!
//! Still to come: vehicles (drone behind a `MAVLink` flight controller, rover behind Nav2),
//! the simulation clock, episode generation, and a second storey.

pub mod camera;
pub mod clock;
pub mod episode;
pub mod eval;
pub mod mavlink_fc;
pub mod metrics;
pub mod physics;
pub mod rng;
pub mod ros2;
pub mod serve;
pub mod truth;
pub mod vehicle;
pub mod world;
