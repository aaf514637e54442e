//! The gta software-in-the-loop simulator.
//!
//! It plays everything outside the companion computer (physics, cameras, flight controller, Nav2)
//! over the interfaces real hardware uses. It depends on `gta-proto`, and on `gta-onboard` and
//! `gta-offboard` only as libraries where a single-process mode needs them. The simulator is built
//! by the simulator issue; so far the crate holds nothing but this contract.
