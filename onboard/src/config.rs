//! The runtime's configuration.

use serde::{Deserialize, Serialize};

/// What kind of robot this is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum VehicleKind {
    /// A multirotor: holds by hovering, lands when it must stop for good.
    Drone,
    /// A ground robot: holds and stops by standing still.
    Rover,
}
