//! DDS plumbing both ROS 2 sides share (moved from `gta-sim`'s `ros2::node`, same names): a
//! loopback-only participant, the `QoS` profiles the robot's topics and the Nav2 action use,
//! ROS names and the topic names.
//!
//! ros2-client's `Context::new()` ignores `ROS_DOMAIN_ID` ([`domain_id_from_env`] reads it), and
//! a `QoS` mismatch between a publisher and a subscriber fails silently (no samples), so both
//! sides take their profiles from here.

use std::net::Ipv4Addr;

use ros2_client::action::{ActionClientQosPolicies, ActionServerQosPolicies};
use ros2_client::dds::rustdds::DomainParticipantBuilder;
use ros2_client::qos::{Durability, History, Reliability, WhenFull};
use ros2_client::{
    ActionTypeName, Context, MessageTypeName, Name, Node, Publisher, QosProfile, Subscription,
};

/// Errors from the DDS side.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Making a participant, node, topic or endpoint failed.
    #[error("ROS 2 (DDS): {0}")]
    Dds(String),
    /// `ROS_DOMAIN_ID` is not a domain id.
    #[error("ROS_DOMAIN_ID={0:?} is not a domain id (0..=232)")]
    BadDomain(String),
}

/// A DDS error as [`Error::Dds`].
pub fn dds<E: std::fmt::Debug>(e: E) -> Error {
    Error::Dds(format!("{e:?}"))
}

/// The largest ROS 2 domain id.
pub const MAX_DOMAIN_ID: u16 = 232;

/// `ROS_DOMAIN_ID` from the environment (ros2-client's `Context::new()` ignores it).
pub fn domain_id_from_env() -> Result<Option<u16>, Error> {
    match std::env::var("ROS_DOMAIN_ID") {
        Ok(s) if s.trim().is_empty() => Ok(None),
        Ok(s) => s
            .trim()
            .parse::<u16>()
            .ok()
            .filter(|d| *d <= MAX_DOMAIN_ID)
            .map(Some)
            .ok_or(Error::BadDomain(s)),
        Err(_) => Ok(None),
    }
}

/// A DDS participant on `domain_id` that uses only 127.0.0.1: no multicast on any other
/// interface, only loopback locators advertised, discovery to the local well-known ports.
pub fn loopback_context(domain_id: u16) -> Result<Context, Error> {
    if domain_id > MAX_DOMAIN_ID {
        return Err(Error::BadDomain(domain_id.to_string()));
    }
    let participant = DomainParticipantBuilder::new(domain_id)
        .with_only_networks([Ipv4Addr::LOCALHOST])
        .build()
        .map_err(dds)?;
    Context::from_domain_participant(participant).map_err(dds)
}

/// A DDS participant on `domain_id` on every interface (a robot whose ROS 2 peers run on other
/// computers).
pub fn context(domain_id: u16) -> Result<Context, Error> {
    if domain_id > MAX_DOMAIN_ID {
        return Err(Error::BadDomain(domain_id.to_string()));
    }
    let participant = DomainParticipantBuilder::new(domain_id)
        .build()
        .map_err(dds)?;
    Context::from_domain_participant(participant).map_err(dds)
}

/// `QoS` for sensor streams: best effort, the last few samples.
pub fn sensor_qos() -> QosProfile {
    QosProfile::subscription_default()
        .reliability(Reliability::BestEffort)
        .history(History::KeepLast { depth: 5 })
}

/// `QoS` for state streams (`/odom`, `/tf`, `/clock`): reliable, volatile.
pub fn reliable_qos(depth: usize) -> QosProfile {
    QosProfile::publisher_default()
        .reliability(Reliability::Reliable {
            when_full: WhenFull::Wait(std::time::Duration::from_millis(20)),
        })
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth })
}

/// The rclcpp action defaults, for a server.
pub fn action_server_qos() -> ActionServerQosPolicies {
    let service = reliable_qos(10);
    ActionServerQosPolicies {
        goal_service: service.clone(),
        result_service: service.clone(),
        cancel_service: service.clone(),
        feedback_publisher: service,
        status_publisher: reliable_qos(1).durability(Durability::TransientLocal),
    }
}

/// The rclcpp action defaults, for a client (matching [`action_server_qos`]).
pub fn action_client_qos() -> ActionClientQosPolicies {
    let service = reliable_qos(10);
    ActionClientQosPolicies {
        goal_service: service.clone(),
        result_service: service.clone(),
        cancel_service: service.clone(),
        feedback_subscription: service,
        status_subscription: reliable_qos(1).durability(Durability::TransientLocal),
    }
}

/// The action type `nav2_msgs/action/NavigateToPose`.
pub fn navigate_to_pose_type() -> ActionTypeName {
    ActionTypeName::new("nav2_msgs", "NavigateToPose")
}

/// A ROS name from a `/`-rooted path (`/camera/camera/color/image_raw`).
pub fn ros_name(path: &str) -> Result<Name, Error> {
    let path = path.trim_start_matches('/');
    let (ns, base) = path.rsplit_once('/').unwrap_or(("", path));
    Name::new(&format!("/{ns}"), base).map_err(dds)
}

/// The topic names and types.
pub mod topics {
    /// `rosgraph_msgs/Clock`.
    pub const CLOCK: &str = "/clock";
    /// `nav_msgs/Odometry`.
    pub const ODOM: &str = "/odom";
    /// `tf2_msgs/TFMessage`.
    pub const TF: &str = "/tf";
    /// `std_msgs/Float64`, rad.
    pub const SERVO_COMMAND: &str = "/servo/command";
    /// `sensor_msgs/JointState`.
    pub const SERVO_STATE: &str = "/servo/state";
    /// `geometry_msgs/Twist`.
    pub const CMD_VEL: &str = "/cmd_vel";
    /// `sensor_msgs/Image`, rgb8.
    pub const COLOR: &str = "/camera/camera/color/image_raw";
    /// `sensor_msgs/Image`, 16UC1 millimetres.
    pub const DEPTH: &str = "/camera/camera/aligned_depth_to_color/image_raw";
    /// `sensor_msgs/CameraInfo`.
    pub const CAMERA_INFO: &str = "/camera/camera/color/camera_info";
    /// The Nav2 action.
    pub const NAVIGATE_TO_POSE: &str = "/navigate_to_pose";
}

/// A topic's publisher made in one call.
pub fn publisher<T: serde::Serialize>(
    node: &mut Node,
    path: &str,
    (package, ty): (&str, &str),
    qos: &QosProfile,
) -> Result<Publisher<T>, Error> {
    let topic = node
        .create_topic(&ros_name(path)?, MessageTypeName::new(package, ty), qos)
        .map_err(dds)?;
    node.create_publisher(&topic, None).map_err(dds)
}

/// A topic's subscription made in one call.
pub fn subscription<T: 'static>(
    node: &mut Node,
    path: &str,
    (package, ty): (&str, &str),
    qos: &QosProfile,
) -> Result<Subscription<T>, Error> {
    let topic = node
        .create_topic(&ros_name(path)?, MessageTypeName::new(package, ty), qos)
        .map_err(dds)?;
    node.create_subscription(&topic, None).map_err(dds)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_split_into_namespace_and_base() {
        let node = ros2_client::NodeName::new("/", "x").expect("a valid node name");
        let n = ros_name(topics::COLOR).expect("a valid name");
        assert_eq!(
            n.to_dds_name("rt", &node, ""),
            "rt/camera/camera/color/image_raw"
        );
        let n = ros_name("/odom").expect("a valid name");
        assert_eq!(n.to_dds_name("rt", &node, ""), "rt/odom");
    }

    #[test]
    fn domain_ids_past_232_are_refused() {
        assert!(matches!(loopback_context(233), Err(Error::BadDomain(_))));
    }
}
