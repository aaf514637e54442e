//! The vehicles' ROS 2 side: for the rover an emulated Nav2 ([`nav2`]) behind a `NavigateToPose`
//! action server and the robot's topics, for the drone `/clock`, `/tf` and its camera ([`drone`]),
//! over ros2-client (`RustDDS`) without a ROS 2 installation.

pub mod camera;
pub mod costmap;
pub mod drone;
pub mod msgs;
pub mod nav2;
pub mod node;
pub mod server;
