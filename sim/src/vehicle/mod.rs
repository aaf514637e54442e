//! Vehicles: the simulated drone (a `MuJoCo` quadrotor behind an emulated flight controller)
//! and the rover (a differential drive, driven by the emulated Nav2 in [`crate::ros2`]).

pub mod drone;
pub mod fc;
pub mod rover;
