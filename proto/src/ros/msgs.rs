//! ROS 2 messages as hand-written serde structs (moved from `gta-sim`'s `ros2::msgs`; the same
//! names and layouts): each struct's fields are in exactly the order
//! of its `.msg` / `.action` definition (CDR has no field names, so order *is* the layout), and
//! each carries the empty [`ros2_client::Message`] marker. Fixed-size arrays (`float64[36]`) go
//! without a length, sequences and strings with a `u32` length, as ROS 2's CDR does.

use serde::de::{self, SeqAccess, Visitor};
use serde::ser::SerializeTuple;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

use ros2_client::Message;

macro_rules! message {
    ($($t:ty),* $(,)?) => { $(impl Message for $t {})* };
}

/// `builtin_interfaces/Time`: `int32 sec`, `uint32 nanosec`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Time {
    /// Seconds.
    pub sec: i32,
    /// Nanoseconds within the second, `[0, 1e9)`.
    pub nanosec: u32,
}

impl Time {
    /// From nanoseconds (simulation time).
    pub fn from_ns(ns: i64) -> Self {
        Self {
            sec: ns.div_euclid(1_000_000_000) as i32,
            nanosec: ns.rem_euclid(1_000_000_000) as u32,
        }
    }

    /// To nanoseconds.
    pub fn to_ns(self) -> i64 {
        i64::from(self.sec) * 1_000_000_000 + i64::from(self.nanosec)
    }
}

/// `builtin_interfaces/Duration`: `int32 sec`, `uint32 nanosec`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Duration {
    /// Seconds.
    pub sec: i32,
    /// Nanoseconds within the second.
    pub nanosec: u32,
}

impl Duration {
    /// From seconds (negative or NaN gives zero).
    pub fn from_s(s: f64) -> Self {
        let ns = if s.is_finite() && s > 0.0 {
            (s * 1e9).round() as i64
        } else {
            0
        };
        let t = Time::from_ns(ns);
        Self {
            sec: t.sec,
            nanosec: t.nanosec,
        }
    }

    /// To seconds.
    pub fn to_s(self) -> f64 {
        f64::from(self.sec) + f64::from(self.nanosec) * 1e-9
    }
}

/// `std_msgs/Header`: `builtin_interfaces/Time stamp`, `string frame_id`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Header {
    /// Capture time.
    pub stamp: Time,
    /// The frame the data is in.
    pub frame_id: String,
}

impl Header {
    /// A header at simulation time `ns` in `frame_id`.
    pub fn new(ns: i64, frame_id: &str) -> Self {
        Self {
            stamp: Time::from_ns(ns),
            frame_id: frame_id.to_owned(),
        }
    }
}

/// `geometry_msgs/Point`: `float64 x, y, z`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Point {
    /// x.
    pub x: f64,
    /// y.
    pub y: f64,
    /// z.
    pub z: f64,
}

/// `geometry_msgs/Vector3`: `float64 x, y, z`.
pub type Vector3 = Point;

/// `geometry_msgs/Quaternion`: `float64 x, y, z, w` (default `w = 1`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    /// x.
    pub x: f64,
    /// y.
    pub y: f64,
    /// z.
    pub z: f64,
    /// w.
    pub w: f64,
}

impl Default for Quaternion {
    fn default() -> Self {
        Self {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }
    }
}

impl Quaternion {
    /// A rotation by `yaw` about z.
    pub fn from_yaw(yaw: f64) -> Self {
        Self {
            x: 0.0,
            y: 0.0,
            z: (yaw / 2.0).sin(),
            w: (yaw / 2.0).cos(),
        }
    }

    /// From a nalgebra unit quaternion.
    pub fn from_unit(q: &nalgebra::UnitQuaternion<f64>) -> Self {
        Self {
            x: q.i,
            y: q.j,
            z: q.k,
            w: q.w,
        }
    }

    /// The heading (rotation about z) it represents; `None` for a zero quaternion.
    pub fn yaw(&self) -> Option<f64> {
        let n = (self.x * self.x + self.y * self.y + self.z * self.z + self.w * self.w).sqrt();
        if n.is_nan() || n <= 1e-9 {
            return None;
        }
        let (x, y, z, w) = (self.x / n, self.y / n, self.z / n, self.w / n);
        Some((2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z)))
    }
}

/// `geometry_msgs/Pose`: `Point position`, `Quaternion orientation`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Pose {
    /// Position.
    pub position: Point,
    /// Orientation.
    pub orientation: Quaternion,
}

/// `geometry_msgs/PoseStamped`: `std_msgs/Header header`, `Pose pose`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct PoseStamped {
    /// Header.
    pub header: Header,
    /// Pose.
    pub pose: Pose,
}

/// `geometry_msgs/Twist`: `Vector3 linear`, `Vector3 angular`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Twist {
    /// Linear velocity.
    pub linear: Vector3,
    /// Angular velocity.
    pub angular: Vector3,
}

/// A fixed-size `float64[N]` array (serde's derive stops at 32 elements).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct F64Array<const N: usize>(pub [f64; N]);

impl<const N: usize> Default for F64Array<N> {
    fn default() -> Self {
        Self([0.0; N])
    }
}

impl<const N: usize> Serialize for F64Array<N> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut t = s.serialize_tuple(N)?;
        for v in &self.0 {
            t.serialize_element(v)?;
        }
        t.end()
    }
}

impl<'de, const N: usize> Deserialize<'de> for F64Array<N> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V<const N: usize>;
        impl<'de, const N: usize> Visitor<'de> for V<N> {
            type Value = F64Array<N>;
            fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                write!(f, "{N} float64 values")
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Self::Value, A::Error> {
                let mut out = [0.0; N];
                for (i, slot) in out.iter_mut().enumerate() {
                    *slot = seq
                        .next_element()?
                        .ok_or_else(|| de::Error::invalid_length(i, &self))?;
                }
                Ok(F64Array(out))
            }
        }
        d.deserialize_tuple(N, V::<N>)
    }
}

/// `geometry_msgs/PoseWithCovariance`: `Pose pose`, `float64[36] covariance`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct PoseWithCovariance {
    /// Pose.
    pub pose: Pose,
    /// Row-major 6×6 covariance (x, y, z, rot x, rot y, rot z).
    pub covariance: F64Array<36>,
}

/// `geometry_msgs/TwistWithCovariance`: `Twist twist`, `float64[36] covariance`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct TwistWithCovariance {
    /// Twist.
    pub twist: Twist,
    /// Row-major 6×6 covariance.
    pub covariance: F64Array<36>,
}

/// `nav_msgs/Odometry`: `std_msgs/Header header`, `string child_frame_id`,
/// `geometry_msgs/PoseWithCovariance pose`, `geometry_msgs/TwistWithCovariance twist`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Odometry {
    /// Header (frame `odom`).
    pub header: Header,
    /// The body frame (`base_link`).
    pub child_frame_id: String,
    /// Pose in `header.frame_id`.
    pub pose: PoseWithCovariance,
    /// Twist in `child_frame_id`.
    pub twist: TwistWithCovariance,
}

/// `geometry_msgs/Transform`: `Vector3 translation`, `Quaternion rotation`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Transform {
    /// Translation.
    pub translation: Vector3,
    /// Rotation.
    pub rotation: Quaternion,
}

/// `geometry_msgs/TransformStamped`: `std_msgs/Header header`, `string child_frame_id`,
/// `Transform transform`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct TransformStamped {
    /// Header (the parent frame).
    pub header: Header,
    /// The child frame.
    pub child_frame_id: String,
    /// `parent_from_child`.
    pub transform: Transform,
}

/// `tf2_msgs/TFMessage`: `geometry_msgs/TransformStamped[] transforms`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct TfMessage {
    /// Transforms.
    pub transforms: Vec<TransformStamped>,
}

/// `rosgraph_msgs/Clock`: `builtin_interfaces/Time clock`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Clock {
    /// Simulation time.
    pub clock: Time,
}

/// `std_msgs/Float64`: `float64 data`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Float64 {
    /// Value.
    pub data: f64,
}

/// `sensor_msgs/JointState`: `std_msgs/Header header`, `string[] name`, `float64[] position`,
/// `float64[] velocity`, `float64[] effort`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct JointState {
    /// Header.
    pub header: Header,
    /// Joint names.
    pub name: Vec<String>,
    /// Positions (rad).
    pub position: Vec<f64>,
    /// Velocities (rad/s).
    pub velocity: Vec<f64>,
    /// Efforts (N·m).
    pub effort: Vec<f64>,
}

/// A `uint8[]` written as one length and the raw bytes (what CDR makes of a sequence of octets,
/// without serialising a megabyte one element at a time).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Bytes(pub Vec<u8>);

impl Serialize for Bytes {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_bytes(&self.0)
    }
}

impl<'de> Deserialize<'de> for Bytes {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        Vec::<u8>::deserialize(d).map(Bytes)
    }
}

/// `sensor_msgs/Image`: `std_msgs/Header header`, `uint32 height`, `uint32 width`,
/// `string encoding`, `uint8 is_bigendian`, `uint32 step`, `uint8[] data`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Image {
    /// Header (the optical frame).
    pub header: Header,
    /// Rows.
    pub height: u32,
    /// Columns.
    pub width: u32,
    /// `rgb8`, `16UC1`, …
    pub encoding: String,
    /// 0: little-endian.
    pub is_bigendian: u8,
    /// Bytes per row.
    pub step: u32,
    /// Row-major pixels.
    pub data: Bytes,
}

/// `sensor_msgs/RegionOfInterest`: `uint32 x_offset`, `uint32 y_offset`, `uint32 height`,
/// `uint32 width`, `bool do_rectify`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct RegionOfInterest {
    /// Left column.
    pub x_offset: u32,
    /// Top row.
    pub y_offset: u32,
    /// Rows (0: full image).
    pub height: u32,
    /// Columns (0: full image).
    pub width: u32,
    /// Whether the region is rectified.
    pub do_rectify: bool,
}

/// `sensor_msgs/CameraInfo`: `std_msgs/Header header`, `uint32 height`, `uint32 width`,
/// `string distortion_model`, `float64[] d`, `float64[9] k`, `float64[9] r`, `float64[12] p`,
/// `uint32 binning_x`, `uint32 binning_y`, `RegionOfInterest roi`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct CameraInfo {
    /// Header (the optical frame).
    pub header: Header,
    /// Rows.
    pub height: u32,
    /// Columns.
    pub width: u32,
    /// `plumb_bob`.
    pub distortion_model: String,
    /// Distortion coefficients.
    pub d: Vec<f64>,
    /// Intrinsic matrix, row-major.
    pub k: [f64; 9],
    /// Rectification, row-major.
    pub r: [f64; 9],
    /// Projection, row-major 3×4.
    pub p: [f64; 12],
    /// Binning (0 or 1: none).
    pub binning_x: u32,
    /// Binning.
    pub binning_y: u32,
    /// Region of interest (all zero: the full image).
    pub roi: RegionOfInterest,
}

/// `nav2_msgs/action/NavigateToPose` goal (Humble and Jazzy alike):
/// `geometry_msgs/PoseStamped pose`, `string behavior_tree`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct NavigateToPoseGoal {
    /// Where to go.
    pub pose: PoseStamped,
    /// A behaviour tree file (ignored here).
    pub behavior_tree: String,
}

/// `nav2_msgs/action/NavigateToPose` feedback (Humble and Jazzy alike):
/// `geometry_msgs/PoseStamped current_pose`, `builtin_interfaces/Duration navigation_time`,
/// `builtin_interfaces/Duration estimated_time_remaining`, `int16 number_of_recoveries`,
/// `float32 distance_remaining`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct NavigateToPoseFeedback {
    /// The robot's pose.
    pub current_pose: PoseStamped,
    /// Since the goal started.
    pub navigation_time: Duration,
    /// Time left.
    pub estimated_time_remaining: Duration,
    /// Recoveries so far.
    pub number_of_recoveries: i16,
    /// Path length left, m.
    pub distance_remaining: f32,
}

/// `nav2_msgs/action/NavigateToPose` result in Jazzy: `uint16 error_code`, `string error_msg`
/// (constants `NONE=0`, `UNKNOWN=9000`, `FAILED_TO_LOAD_BEHAVIOR_TREE=9001`, `TF_ERROR=9002`,
/// `TIMEOUT=9003` take no space).
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct NavigateToPoseResultJazzy {
    /// 0 on success, else the code of the failing server.
    pub error_code: u16,
    /// Why it failed.
    pub error_msg: String,
}

/// `std_msgs/Empty`: no fields; ROS 2's IDL gives an empty struct one `uint8` member
/// (`structure_needs_at_least_one_member`), so it is one byte on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Empty {
    /// Always 0.
    pub structure_needs_at_least_one_member: u8,
}

/// `nav2_msgs/action/NavigateToPose` result in Humble: `std_msgs/Empty result`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct NavigateToPoseResultHumble {
    /// Nothing.
    pub result: Empty,
}

message!(
    Time,
    Duration,
    Header,
    Point,
    Quaternion,
    Pose,
    PoseStamped,
    Twist,
    PoseWithCovariance,
    TwistWithCovariance,
    Odometry,
    Transform,
    TransformStamped,
    TfMessage,
    Clock,
    Float64,
    JointState,
    Image,
    RegionOfInterest,
    CameraInfo,
    NavigateToPoseGoal,
    NavigateToPoseFeedback,
    NavigateToPoseResultJazzy,
    Empty,
    NavigateToPoseResultHumble,
);

/// The ROS 2 distribution whose Nav2 action layout the server speaks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Distro {
    /// Humble: the result is `std_msgs/Empty`.
    Humble,
    /// Jazzy: the result carries `error_code` and `error_msg`.
    #[default]
    Jazzy,
}

impl std::str::FromStr for Distro {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "humble" => Ok(Self::Humble),
            "jazzy" => Ok(Self::Jazzy),
            _ => Err(format!("unknown ROS 2 distro {s:?} (humble or jazzy)")),
        }
    }
}

/// A `NavigateToPose` result layout.
pub trait NavResult: Message + Clone + Send + 'static {
    /// The result of a goal that ended with `error_code` (0: success) and `error_msg`.
    fn from_outcome(error_code: u16, error_msg: &str) -> Self;
}

impl NavResult for NavigateToPoseResultJazzy {
    fn from_outcome(error_code: u16, error_msg: &str) -> Self {
        Self {
            error_code,
            error_msg: error_msg.to_owned(),
        }
    }
}

impl NavResult for NavigateToPoseResultHumble {
    fn from_outcome(_: u16, _: &str) -> Self {
        Self::default()
    }
}

/// CDR little-endian bytes of a message, without the 4-byte encapsulation header (what
/// ros2-client puts after it).
pub fn to_cdr<T: Serialize>(value: &T) -> Vec<u8> {
    use ros2_client::dds::rustdds::CDRSerializerAdapter;
    use ros2_client::dds::rustdds::no_key::SerializerAdapter as _;
    CDRSerializerAdapter::<T>::to_bytes(value)
        .map(|b| b.to_vec())
        .unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Little-endian helpers for writing expected bytes by hand, each with CDR's alignment (a
    /// value of size n starts at a multiple of n from the start of the payload).
    #[derive(Default)]
    struct Cdr(Vec<u8>);

    impl Cdr {
        fn align(&mut self, n: usize) {
            while !self.0.len().is_multiple_of(n) {
                self.0.push(0);
            }
        }
        fn u8(&mut self, v: u8) -> &mut Self {
            self.0.push(v);
            self
        }
        fn u16(&mut self, v: u16) -> &mut Self {
            self.align(2);
            self.0.extend(v.to_le_bytes());
            self
        }
        fn i16(&mut self, v: i16) -> &mut Self {
            self.align(2);
            self.0.extend(v.to_le_bytes());
            self
        }
        fn u32(&mut self, v: u32) -> &mut Self {
            self.align(4);
            self.0.extend(v.to_le_bytes());
            self
        }
        fn i32(&mut self, v: i32) -> &mut Self {
            self.align(4);
            self.0.extend(v.to_le_bytes());
            self
        }
        fn f32(&mut self, v: f32) -> &mut Self {
            self.align(4);
            self.0.extend(v.to_le_bytes());
            self
        }
        fn f64(&mut self, v: f64) -> &mut Self {
            self.align(8);
            self.0.extend(v.to_le_bytes());
            self
        }
        /// A string: u32 length including the NUL, the bytes, the NUL.
        fn string(&mut self, s: &str) -> &mut Self {
            self.u32(s.len() as u32 + 1);
            self.0.extend(s.as_bytes());
            self.0.push(0);
            self
        }
    }

    fn pose_stamped() -> PoseStamped {
        PoseStamped {
            header: Header {
                stamp: Time {
                    sec: 12,
                    nanosec: 500_000_000,
                },
                frame_id: "map".into(),
            },
            pose: Pose {
                position: Point {
                    x: 1.5,
                    y: -2.0,
                    z: 0.0,
                },
                orientation: Quaternion::from_yaw(0.0),
            },
        }
    }

    fn expect_pose_stamped(c: &mut Cdr) {
        // std_msgs/Header: Time (i32 sec, u32 nanosec), string frame_id
        c.i32(12).u32(500_000_000).string("map");
        // geometry_msgs/Pose: Point (3 × f64), Quaternion (x, y, z, w)
        c.f64(1.5).f64(-2.0).f64(0.0);
        c.f64(0.0).f64(0.0).f64(0.0).f64(1.0);
    }

    /// The golden bytes, written out in full, of the goal pinned below (so a change in the
    /// hand-written encoder above cannot hide a change in the layout).
    #[rustfmt::skip]
    const GOAL_BYTES: [u8; 79] = [
        12, 0, 0, 0, 0x00, 0x65, 0xcd, 0x1d,          // stamp: sec 12, nanosec 5e8
        4, 0, 0, 0, b'm', b'a', b'p', 0,               // frame_id "map"
        0, 0, 0, 0, 0, 0, 0xf8, 0x3f,                  // x 1.5
        0, 0, 0, 0, 0, 0, 0, 0xc0,                     // y -2.0
        0, 0, 0, 0, 0, 0, 0, 0,                        // z
        0, 0, 0, 0, 0, 0, 0, 0,                        // qx
        0, 0, 0, 0, 0, 0, 0, 0,                        // qy
        0, 0, 0, 0, 0, 0, 0, 0,                        // qz
        0, 0, 0, 0, 0, 0, 0xf0, 0x3f,                  // qw 1.0
        3, 0, 0, 0, b'b', b't', 0,                     // behavior_tree "bt" (+ NUL)
    ];

    #[test]
    fn navigate_to_pose_goal_layout_is_pinned() {
        let goal = NavigateToPoseGoal {
            pose: pose_stamped(),
            behavior_tree: "bt".into(),
        };
        let bytes = to_cdr(&goal);
        let mut c = Cdr::default();
        expect_pose_stamped(&mut c);
        c.string("bt");
        assert_eq!(bytes, c.0);
        assert_eq!(bytes, GOAL_BYTES);
        let back: NavigateToPoseGoal = from_cdr(&bytes);
        assert_eq!(back, goal);
    }

    fn from_cdr<T: for<'de> Deserialize<'de>>(bytes: &[u8]) -> T {
        use ros2_client::dds::rustdds::CDRDeserializerAdapter;
        use ros2_client::dds::rustdds::RepresentationIdentifier;
        use ros2_client::dds::rustdds::no_key::DeserializerAdapter as _;
        CDRDeserializerAdapter::<T>::from_bytes(bytes, RepresentationIdentifier::CDR_LE).unwrap()
    }

    #[test]
    fn navigate_to_pose_feedback_layout_is_pinned() {
        let fb = NavigateToPoseFeedback {
            current_pose: pose_stamped(),
            navigation_time: Duration {
                sec: 3,
                nanosec: 250,
            },
            estimated_time_remaining: Duration { sec: 7, nanosec: 0 },
            number_of_recoveries: 2,
            distance_remaining: 1.25,
        };
        let bytes = to_cdr(&fb);
        let mut c = Cdr::default();
        expect_pose_stamped(&mut c);
        c.i32(3).u32(250).i32(7).u32(0).i16(2).f32(1.25);
        assert_eq!(bytes, c.0);
        // 72 bytes of pose, 16 of durations, i16 at 88, 2 bytes pad, f32 at 92.
        assert_eq!(bytes.len(), 96);
        assert_eq!(&bytes[88..96], &[2, 0, 0, 0, 0x00, 0x00, 0xa0, 0x3f]);
    }

    #[test]
    fn navigate_to_pose_result_layouts_differ_by_distro() {
        use ros2_client::dds::rustdds::CDRDeserializerAdapter;
        use ros2_client::dds::rustdds::RepresentationIdentifier;
        use ros2_client::dds::rustdds::no_key::DeserializerAdapter as _;
        let jazzy = NavigateToPoseResultJazzy::from_outcome(206, "goal occupied");
        let bytes = to_cdr(&jazzy);
        let mut c = Cdr::default();
        c.u16(206).string("goal occupied");
        assert_eq!(bytes, c.0);
        assert_eq!(&bytes[..8], &[206, 0, 0, 0, 14, 0, 0, 0]);
        let humble = NavigateToPoseResultHumble::from_outcome(206, "ignored");
        assert_eq!(to_cdr(&humble), vec![0u8]);
        // A Jazzy reader cannot read a Humble result (one byte): the mismatch is loud.
        assert!(
            CDRDeserializerAdapter::<NavigateToPoseResultJazzy>::from_bytes(
                &[0u8],
                RepresentationIdentifier::CDR_LE
            )
            .is_err()
        );
    }

    #[test]
    fn odometry_and_image_layouts() {
        let odom = Odometry {
            header: Header::new(1_000_000_001, "odom"),
            child_frame_id: "base_link".into(),
            ..Odometry::default()
        };
        let bytes = to_cdr(&odom);
        let mut c = Cdr::default();
        c.i32(1).u32(1).string("odom").string("base_link");
        for _ in 0..3 {
            c.f64(0.0);
        }
        c.f64(0.0).f64(0.0).f64(0.0).f64(1.0);
        for _ in 0..36 {
            c.f64(0.0);
        }
        for _ in 0..6 {
            c.f64(0.0);
        }
        for _ in 0..36 {
            c.f64(0.0);
        }
        assert_eq!(bytes, c.0);
        let back: Odometry = from_cdr(&bytes);
        assert_eq!(back, odom);

        let image = Image {
            header: Header::new(0, "f"),
            height: 1,
            width: 2,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: 6,
            data: Bytes(vec![1, 2, 3, 4, 5, 6]),
        };
        let bytes = to_cdr(&image);
        let mut c = Cdr::default();
        c.i32(0)
            .u32(0)
            .string("f")
            .u32(1)
            .u32(2)
            .string("rgb8")
            .u8(0)
            .u32(6);
        c.u32(6);
        c.0.extend([1, 2, 3, 4, 5, 6]);
        assert_eq!(bytes, c.0);
        let back: Image = from_cdr(&bytes);
        assert_eq!(back, image);
    }

    #[test]
    fn time_and_yaw_conversions() {
        assert_eq!(
            Time::from_ns(-1),
            Time {
                sec: -1,
                nanosec: 999_999_999
            }
        );
        assert_eq!(Time::from_ns(2_500_000_000).to_ns(), 2_500_000_000);
        assert!((Quaternion::from_yaw(2.0).yaw().unwrap() - 2.0).abs() < 1e-12);
        assert_eq!(
            Quaternion {
                x: 0.0,
                y: 0.0,
                z: 0.0,
                w: 0.0
            }
            .yaw(),
            None
        );
        assert!((Duration::from_s(1.5).to_s() - 1.5).abs() < 1e-12);
    }
}
