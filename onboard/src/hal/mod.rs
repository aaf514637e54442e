//! The hardware abstraction layer: the traits the runtime takes its inputs through, so that the
//! logic runs unchanged on the robot, in the simulator and in replay.
//!
//! - [`Clock`]: where time comes from ([`SystemClock`] on hardware, [`ManualClock`] in tests and
//!   replay). Nothing outside this module reads the OS clock.

// One clock for all of gta: it lives in gta-proto so the server and the simulator share it.
pub use gta_proto::clock::{Clock, ManualClock, SystemClock, add_duration, duration_between};

/// A bound in wall time on a wait that is measured on a [`Clock`]: a clock that stands still (a
/// paused simulator, or one in lockstep while the robot waits) must not make the wait endless.
#[derive(Debug, Clone, Copy)]
pub struct WallDeadline(std::time::Instant);

impl WallDeadline {
    /// `limit` of wall time from now.
    #[expect(
        clippy::disallowed_methods,
        reason = "the bound is on wall time by definition: the robot's clock may stand still"
    )]
    pub fn after(limit: std::time::Duration) -> Self {
        Self(std::time::Instant::now() + limit)
    }

    /// Whether it has passed.
    #[expect(
        clippy::disallowed_methods,
        reason = "the bound is on wall time by definition: the robot's clock may stand still"
    )]
    pub fn passed(&self) -> bool {
        std::time::Instant::now() >= self.0
    }
}
