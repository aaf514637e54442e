//! ROS 2 without a ROS 2 installation (feature `ros2`; DESIGN §7): the messages both the
//! simulator's rover and the onboard runtime speak, as hand-written serde structs
//! ([`msgs`], with golden-bytes tests of their CDR layouts), and the DDS plumbing they share
//! ([`node`]: loopback-only participants, `QoS` profiles, names) over ros2-client on `RustDDS`.

pub mod msgs;
pub mod node;
