//! The hardware abstraction layer: the traits the runtime takes its inputs through, so that the
//! logic runs unchanged on the robot, in the simulator and in replay.
//!
//! - [`Clock`]: where time comes from ([`SystemClock`] on hardware, [`ManualClock`] in tests and
//!   replay). Nothing outside this module reads the OS clock.

mod clock;

pub use clock::{Clock, ManualClock, SystemClock, add_duration, duration_between};
