//! The ROS 2 side of the runtime (DESIGN §7, ros2-client on `RustDDS`, no ROS 2 installation;
//! messages from [`gta_proto::ros`]):
//!
//! - [`capture`]: the camera's colour, aligned depth and `CameraInfo` topics paired into frames
//!   for the TSDF integrator.
//! - [`odom`]: `/odom` (and optionally `/tf`) into the pose buffer, the servo's joint state into
//!   the angle buffer.
//! - [`nav2`]: the rover's autopilot, Nav2's `NavigateToPose` action client.
//! - [`SimClock`]: `/clock` followed into a [`ManualClock`] (ROS's `use_sim_time`), for a
//!   robot in a simulator whose stamps are simulation time.

pub mod capture;
pub mod nav2;
pub mod odom;

use gta_proto::ros::msgs::Clock as ClockMsg;
use gta_proto::ros::node::{
    Error as DdsError, context, domain_id_from_env, loopback_context, reliable_qos, subscription,
    topics,
};
use gta_proto::wire::Timestamp;
use ros2_client::{Context, Node, NodeName, NodeOptions, Subscription};

use crate::hal::ManualClock;

pub use capture::{CaptureParams, CaptureStats, CapturedFrame, FramePairer, Ros2Camera};
pub use nav2::{Nav2Client, Nav2Error, Nav2Event, Nav2Outcome, Nav2Params};
pub use odom::{PoseSource, Ros2Pose};

/// The participant of the `[ros2]` section: its domain (else `ROS_DOMAIN_ID`, else 0), on
/// 127.0.0.1 only when `loopback_only`.
pub fn context_from_config(c: &crate::config::Ros2) -> Result<Context, DdsError> {
    let domain = match c.domain_id {
        Some(d) => d,
        None => domain_id_from_env()?.unwrap_or(0),
    };
    if c.loopback_only {
        loopback_context(domain)
    } else {
        context(domain)
    }
}

/// A node named `name` (no `/rosout`).
pub fn node(ctx: &Context, name: &str) -> Result<Node, DdsError> {
    let name = NodeName::new("/", name).map_err(gta_proto::ros::node::dds)?;
    ctx.new_node(name, NodeOptions::new().enable_rosout(false))
        .map_err(gta_proto::ros::node::dds)
}

/// `/clock` into a [`ManualClock`]: simulation time for logic whose inputs are stamped with it.
pub struct SimClock {
    sub: Subscription<ClockMsg>,
    clock: ManualClock,
    received: bool,
}

impl std::fmt::Debug for SimClock {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SimClock")
            .field("clock", &self.clock)
            .field("received", &self.received)
            .finish_non_exhaustive()
    }
}

impl SimClock {
    /// Subscribes to `/clock`; the clock starts at 0.
    pub fn new(node: &mut Node) -> Result<Self, DdsError> {
        Ok(Self {
            sub: subscription(
                node,
                topics::CLOCK,
                ("rosgraph_msgs", "Clock"),
                &reliable_qos(1),
            )?,
            clock: ManualClock::new(Timestamp::from_ns(0)),
            received: false,
        })
    }

    /// Takes the messages that arrived; returns the time (it never goes backwards).
    pub fn poll(&mut self) -> Timestamp {
        self.poll_count();
        crate::hal::Clock::now(&self.clock)
    }

    /// Takes the messages that arrived, like [`Self::poll`]; returns how many there were.
    pub fn poll_count(&mut self) -> usize {
        let mut n = 0;
        while let Ok(Some((m, _))) = self.sub.take() {
            n += 1;
            self.received = true;
            self.clock.set(Timestamp::from_ns(m.clock.to_ns()));
        }
        n
    }

    /// Whether any `/clock` message arrived.
    pub fn received(&self) -> bool {
        self.received
    }

    /// The clock (clones share the time).
    pub fn clock(&self) -> ManualClock {
        self.clock.clone()
    }
}
