//! The reasoning server of gta (runs on a workstation).
//!
//! It mirrors each robot's map from the deltas of [`gta_proto`], renders what the multimodal model
//! sees, builds the prompts, calls the model and turns its answer into a validated waypoint.
//! It depends on `gta-proto` only and never on `gta-onboard`. The server itself is built by the
//! offboard issue; so far the crate holds nothing but this contract.
