//! Vehicles: the simulated drone (a `MuJoCo` quadrotor behind an emulated flight controller).
//! The rover is still to come.

pub mod drone;
pub mod fc;
pub mod rover;
