//! The channels of a recording, their schemas (`ros2msg` definitions for the ROS 2 messages a
//! common MCAP viewer shows, gta.proto's `FileDescriptorSet` for gta's own messages) and the ROS 2
//! messages `gta_proto::ros` has no struct for (`PointCloud2`, `rcl_interfaces/Log`).

use gta_proto::ros::msgs::{Header, Time};
use serde::{Deserialize, Serialize};

/// Message encoding of the ROS 2 channels: CDR with its 4-byte encapsulation header.
pub const CDR: &str = "cdr";
/// Schema encoding of the ROS 2 channels.
pub const ROS2MSG: &str = "ros2msg";
/// Message and schema encoding of gta's own channels.
pub const PROTOBUF: &str = "protobuf";

/// The CDR little-endian encapsulation header MCAP's `cdr` encoding puts before the payload.
pub const CDR_LE_HEADER: [u8; 4] = [0, 1, 0, 0];

/// Frame of the world (z up) in transforms and point clouds.
pub const WORLD_FRAME: &str = "world";
/// Frame of the robot's body.
pub const BODY_FRAME: &str = "base_link";
/// Frame the camera's images are in when the capture did not name one.
pub const CAMERA_FRAME: &str = "camera_color_optical_frame";

/// A channel of the recording: topic, schema name, and whether it is a ROS 2 (`cdr`) or
/// protobuf channel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Channel {
    /// The colour image, `sensor_msgs/msg/Image` `rgb8`.
    Color,
    /// The depth image registered to colour, `sensor_msgs/msg/Image` `16UC1` or `32FC1`.
    Depth,
    /// The intrinsics of both, `sensor_msgs/msg/CameraInfo`.
    CameraInfo,
    /// Robot and camera poses, `tf2_msgs/msg/TFMessage` (`world → base_link`,
    /// `world → camera`).
    Tf,
    /// The camera pose each integrated frame was fused with (`tf2_msgs/msg/TFMessage`, one
    /// transform `world → camera`, stamped with the frame): what `replay` integrates.
    Integrated,
    /// Surface points of the map, `sensor_msgs/msg/PointCloud2` in `world`.
    MapPoints,
    /// Map deltas as sent to the server, `gta.v1.MapDelta`.
    MapDelta,
    /// Keyframes, `gta.v1.Keyframe`.
    Keyframe,
    /// The topological graph, `gta.v1.TopoGraph`.
    TopoGraph,
    /// Commands from the server, `gta.v1.Downlink`.
    Downlink,
    /// Answers to commands, `gta.v1.CommandAck`.
    CommandAck,
    /// Alerts, `gta.v1.Alert`.
    Alert,
    /// The robot's state, `gta.v1.State`.
    State,
    /// Warn+ log lines, `rcl_interfaces/msg/Log`.
    Log,
}

impl Channel {
    /// Every channel, in the order they are registered in a recording.
    pub const ALL: [Self; 14] = [
        Self::Color,
        Self::Depth,
        Self::CameraInfo,
        Self::Tf,
        Self::Integrated,
        Self::MapPoints,
        Self::MapDelta,
        Self::Keyframe,
        Self::TopoGraph,
        Self::Downlink,
        Self::CommandAck,
        Self::Alert,
        Self::State,
        Self::Log,
    ];

    /// The topic.
    pub fn topic(self) -> &'static str {
        match self {
            Self::Color => "/camera/color/image_raw",
            Self::Depth => "/camera/aligned_depth_to_color/image_raw",
            Self::CameraInfo => "/camera/color/camera_info",
            Self::Tf => "/tf",
            Self::Integrated => "/gta/mapping/integrated",
            Self::MapPoints => "/gta/map/points",
            Self::MapDelta => "/gta/map/delta",
            Self::Keyframe => "/gta/keyframe",
            Self::TopoGraph => "/gta/topo_graph",
            Self::Downlink => "/gta/downlink",
            Self::CommandAck => "/gta/command_ack",
            Self::Alert => "/gta/alert",
            Self::State => "/gta/state",
            Self::Log => "/rosout",
        }
    }

    /// The schema name (`pkg/msg/Type` or `gta.v1.Type`).
    pub fn schema_name(self) -> &'static str {
        match self {
            Self::Color | Self::Depth => "sensor_msgs/msg/Image",
            Self::CameraInfo => "sensor_msgs/msg/CameraInfo",
            Self::Tf | Self::Integrated => "tf2_msgs/msg/TFMessage",
            Self::MapPoints => "sensor_msgs/msg/PointCloud2",
            Self::Log => "rcl_interfaces/msg/Log",
            Self::MapDelta => "gta.v1.MapDelta",
            Self::Keyframe => "gta.v1.Keyframe",
            Self::TopoGraph => "gta.v1.TopoGraph",
            Self::Downlink => "gta.v1.Downlink",
            Self::CommandAck => "gta.v1.CommandAck",
            Self::Alert => "gta.v1.Alert",
            Self::State => "gta.v1.State",
        }
    }

    /// Whether the channel holds a ROS 2 message (`cdr`) rather than a protobuf one.
    pub fn is_ros(self) -> bool {
        matches!(
            self,
            Self::Color
                | Self::Depth
                | Self::CameraInfo
                | Self::Tf
                | Self::Integrated
                | Self::MapPoints
                | Self::Log
        )
    }

    /// The message encoding (`cdr` or `protobuf`).
    pub fn message_encoding(self) -> &'static str {
        if self.is_ros() { CDR } else { PROTOBUF }
    }

    /// The schema encoding (`ros2msg` or `protobuf`).
    pub fn schema_encoding(self) -> &'static str {
        if self.is_ros() { ROS2MSG } else { PROTOBUF }
    }

    /// The schema data: the `.msg` definition with its dependencies, or the
    /// `FileDescriptorSet`.
    pub fn schema_data(self) -> &'static [u8] {
        match self {
            Self::Color | Self::Depth => IMAGE_MSG.as_bytes(),
            Self::CameraInfo => CAMERA_INFO_MSG.as_bytes(),
            Self::Tf | Self::Integrated => TF_MESSAGE_MSG.as_bytes(),
            Self::MapPoints => POINT_CLOUD2_MSG.as_bytes(),
            Self::Log => LOG_MSG.as_bytes(),
            _ => gta_proto::wire::FILE_DESCRIPTOR_SET,
        }
    }

    /// The channel of a topic, if it is one of ours.
    pub fn from_topic(topic: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|c| c.topic() == topic)
    }
}

/// A `cdr` message: the encapsulation header and the CDR payload.
pub fn cdr_message<T: Serialize>(value: &T) -> Vec<u8> {
    let body = gta_proto::ros::msgs::to_cdr(value);
    let mut out = Vec::with_capacity(body.len() + 4);
    out.extend_from_slice(&CDR_LE_HEADER);
    out.extend_from_slice(&body);
    out
}

/// A `cdr` message decoded (the encapsulation header checked: little-endian CDR only).
pub fn from_cdr_message<T: for<'de> Deserialize<'de>>(data: &[u8]) -> Option<T> {
    use ros2_client::dds::rustdds::CDRDeserializerAdapter;
    use ros2_client::dds::rustdds::RepresentationIdentifier;
    use ros2_client::dds::rustdds::no_key::DeserializerAdapter as _;
    let (head, body) = data.split_at_checked(4)?;
    if head != CDR_LE_HEADER {
        return None;
    }
    CDRDeserializerAdapter::<T>::from_bytes(body, RepresentationIdentifier::CDR_LE).ok()
}

/// `concat!` for `&str` constants (std's `concat!` takes only literals).
macro_rules! const_format_concat {
    ($($s:expr),+ $(,)?) => {{
        const PARTS: &[&str] = &[$($s),+];
        const LEN: usize = {
            let mut n = 0;
            let mut i = 0;
            while i < PARTS.len() {
                n += PARTS[i].len();
                i += 1;
            }
            n
        };
        const BYTES: [u8; LEN] = {
            let mut out = [0u8; LEN];
            let mut at = 0;
            let mut i = 0;
            while i < PARTS.len() {
                let p = PARTS[i].as_bytes();
                let mut j = 0;
                while j < p.len() {
                    out[at] = p[j];
                    at += 1;
                    j += 1;
                }
                i += 1;
            }
            out
        };
        match std::str::from_utf8(&BYTES) {
            Ok(s) => s,
            Err(_) => panic!("not UTF-8"),
        }
    }};
}

const HEADER_DEPS: &str =
    "================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
";

const IMAGE_MSG: &str = const_format_concat!(
    "std_msgs/Header header
uint32 height
uint32 width
string encoding
uint8 is_bigendian
uint32 step
uint8[] data
",
    HEADER_DEPS
);

const CAMERA_INFO_MSG: &str = const_format_concat!(
    "std_msgs/Header header
uint32 height
uint32 width
string distortion_model
float64[] d
float64[9] k
float64[9] r
float64[12] p
uint32 binning_x
uint32 binning_y
RegionOfInterest roi
",
    HEADER_DEPS,
    "================================================================================
MSG: sensor_msgs/RegionOfInterest
uint32 x_offset
uint32 y_offset
uint32 height
uint32 width
bool do_rectify
"
);

const TF_MESSAGE_MSG: &str = const_format_concat!(
    "geometry_msgs/TransformStamped[] transforms
================================================================================
MSG: geometry_msgs/TransformStamped
std_msgs/Header header
string child_frame_id
Transform transform
",
    HEADER_DEPS,
    "================================================================================
MSG: geometry_msgs/Transform
Vector3 translation
Quaternion rotation
================================================================================
MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z
================================================================================
MSG: geometry_msgs/Quaternion
float64 x
float64 y
float64 z
float64 w
"
);

const POINT_CLOUD2_MSG: &str = const_format_concat!(
    "std_msgs/Header header
uint32 height
uint32 width
PointField[] fields
bool is_bigendian
uint32 point_step
uint32 row_step
uint8[] data
bool is_dense
",
    HEADER_DEPS,
    "================================================================================
MSG: sensor_msgs/PointField
string name
uint32 offset
uint8 datatype
uint32 count
"
);

const LOG_MSG: &str = "builtin_interfaces/Time stamp
uint8 level
string name
string msg
string file
string function
uint32 line
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
";

/// `sensor_msgs/PointField`: `string name`, `uint32 offset`, `uint8 datatype`, `uint32 count`.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct PointField {
    /// Field name (`x`, `rgb`, …).
    pub name: String,
    /// Byte offset within a point.
    pub offset: u32,
    /// `FLOAT32` = 7, `UINT32` = 6, …
    pub datatype: u8,
    /// Elements (1).
    pub count: u32,
}

/// `PointField.FLOAT32`.
pub const POINT_FIELD_FLOAT32: u8 = 7;

/// `sensor_msgs/PointCloud2`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct PointCloud2 {
    /// Header (the frame of the points).
    pub header: Header,
    /// Rows (1: unordered).
    pub height: u32,
    /// Points per row.
    pub width: u32,
    /// The fields of a point.
    pub fields: Vec<PointField>,
    /// 0: little-endian.
    pub is_bigendian: bool,
    /// Bytes per point.
    pub point_step: u32,
    /// Bytes per row.
    pub row_step: u32,
    /// The points.
    pub data: gta_proto::ros::msgs::Bytes,
    /// No invalid points.
    pub is_dense: bool,
}

/// `rcl_interfaces/msg/Log`.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Log {
    /// When.
    pub stamp: Time,
    /// `DEBUG` 10, `INFO` 20, `WARN` 30, `ERROR` 40, `FATAL` 50.
    pub level: u8,
    /// The logger's name.
    pub name: String,
    /// The text.
    pub msg: String,
    /// Source file.
    pub file: String,
    /// Function.
    pub function: String,
    /// Line.
    pub line: u32,
}
