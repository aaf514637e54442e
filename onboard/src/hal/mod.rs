//! The hardware abstraction layer: the traits the runtime takes its inputs through, so that the
//! logic runs unchanged on the robot, in the simulator and in replay.
//!
//! - [`Clock`]: where time comes from ([`SystemClock`] on hardware, [`ManualClock`] in tests and
//!   replay). Nothing outside this module reads the OS clock.

// One clock for all of gta: it lives in gta-proto so the server and the simulator share it.
pub use gta_proto::clock::{Clock, ManualClock, SystemClock, add_duration, duration_between};
