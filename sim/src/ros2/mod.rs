//! The rover's ROS 2 side: an emulated Nav2 ([`nav2`]) behind a `NavigateToPose` action server,
//! and the robot's topics, over ros2-client (`RustDDS`) without a ROS 2 installation.

pub mod camera;
pub mod msgs;
pub mod nav2;
pub mod node;
pub mod server;
