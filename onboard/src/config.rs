//! The runtime's configuration: one TOML file (`deny_unknown_fields` everywhere), parsed into
//! [`Config`] and checked by [`Config::validate`], whose errors name the field.
//!
//! Everything has a default except the robot's identity (`robot.id`, `robot.kind`). Secrets are
//! never in the file: `server.token_env` names the environment variable that holds the token.
//! Every backend is chosen here; one whose cargo feature this build lacks (the RealSense camera)
//! is a validation error naming the feature. The example configs for the simulated vehicles are
//! `onboard/config/sim-drone.toml` and `onboard/config/sim-rover.toml`.

use std::fmt;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::geofence::Geofence;
use crate::mapping::IntegratorConfig;
use crate::pose::{self, Extrinsics};
use crate::{keyframe, safety, topo};

/// What kind of robot this is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum VehicleKind {
    /// A multirotor: holds by hovering, lands when it must stop for good.
    Drone,
    /// A ground robot: holds and stops by standing still.
    Rover,
}

/// Errors of loading a config.
#[derive(Debug, Error)]
pub enum Error {
    /// The file could not be read.
    #[error("cannot read config {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// Not valid TOML, an unknown field, a wrong type or a missing required field.
    #[error("config {origin}: {message}")]
    Parse {
        /// The file, or `<string>`.
        origin: String,
        /// What the parser says (with line and column).
        message: String,
    },
    /// Parsed, but some values are not acceptable.
    #[error("config {origin} is invalid:\n{errors}")]
    Invalid {
        /// The file, or `<string>`.
        origin: String,
        /// Every problem found.
        errors: ValidationErrors,
    },
    /// The token's environment variable is not set (or not Unicode).
    #[error("environment variable {var} (server.token_env) is not set")]
    MissingToken {
        /// The variable's name.
        var: String,
    },
}

/// One problem with one field.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FieldError {
    /// Dotted path of the field, e.g. `camera.backend`.
    pub field: String,
    /// What is wrong.
    pub message: String,
}

impl fmt::Display for FieldError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.field, self.message)
    }
}

/// Every problem [`Config::validate`] found, in the order of the file's sections.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct ValidationErrors(pub Vec<FieldError>);

impl ValidationErrors {
    /// Whether a problem names `field`.
    pub fn names(&self, field: &str) -> bool {
        self.0.iter().any(|e| e.field == field)
    }

    fn push(&mut self, field: &str, message: impl Into<String>) {
        self.0.push(FieldError {
            field: field.to_owned(),
            message: message.into(),
        });
    }
}

impl fmt::Display for ValidationErrors {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (i, e) in self.0.iter().enumerate() {
            if i > 0 {
                writeln!(f)?;
            }
            write!(f, "  {e}")?;
        }
        Ok(())
    }
}

impl std::error::Error for ValidationErrors {}

/// The whole configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Identity (required).
    pub robot: Robot,
    /// Where frames come from.
    #[serde(default)]
    pub camera: Camera,
    /// ROS 2 settings shared by the ROS 2 camera and Nav2.
    #[serde(default)]
    pub ros2: Ros2,
    /// What moves the robot.
    #[serde(default)]
    pub autopilot: Autopilot,
    /// The reasoning server.
    #[serde(default)]
    pub server: Server,
    /// TSDF integration.
    #[serde(default)]
    pub mapping: Mapping,
    /// The pose buffer.
    #[serde(default)]
    pub pose: PoseSettings,
    /// Where the camera sits.
    #[serde(default)]
    pub extrinsics: ExtrinsicsConfig,
    /// The camera servo, if there is one.
    #[serde(default)]
    pub servo: Servo,
    /// The 4-view scan.
    #[serde(default)]
    pub scan: Scan,
    /// The area the robot must stay in (absent: none).
    #[serde(default)]
    pub geofence: Option<GeofenceConfig>,
    /// Goal limits, speeds and the robot's size.
    #[serde(default)]
    pub motion: Motion,
    /// The safety supervisor's timings and thresholds.
    #[serde(default)]
    pub safety: Safety,
    /// The topological graph.
    #[serde(default)]
    pub topo: Topo,
    /// Keyframe selection.
    #[serde(default)]
    pub keyframes: Keyframes,
    /// MCAP recording.
    #[serde(default)]
    pub recording: Recording,
}

/// `[robot]`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Robot {
    /// Unique name of the robot, as the server knows it.
    pub id: String,
    /// `drone` or `rover`.
    pub kind: VehicleKind,
}

/// Camera backends.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CameraBackend {
    /// ROS 2 image topics (colour, aligned depth, camera info).
    Ros2,
    /// Frames from an MCAP recording.
    Replay,
    /// An Intel RealSense through librealsense (feature `realsense`).
    Realsense,
}

impl CameraBackend {
    /// The cargo feature the backend needs, if any.
    pub fn feature(self) -> Option<&'static str> {
        match self {
            Self::Realsense => Some("realsense"),
            Self::Ros2 | Self::Replay => None,
        }
    }

    /// Whether this build has the backend.
    pub fn compiled_in(self) -> bool {
        match self {
            Self::Realsense => cfg!(feature = "realsense"),
            Self::Ros2 | Self::Replay => true,
        }
    }
}

/// `[camera]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Camera {
    /// `ros2`, `replay` or `realsense`.
    pub backend: CameraBackend,
    /// ROS 2: colour image topic.
    pub color_topic: String,
    /// ROS 2: depth image topic, aligned to colour (`16UC1` or `32FC1`).
    pub depth_topic: String,
    /// ROS 2: `CameraInfo` topic of the colour (= aligned depth) camera.
    pub info_topic: String,
    /// Replay: the recording to read frames from.
    pub replay_path: Option<PathBuf>,
    /// RealSense: the device's serial number (absent: the first one found).
    pub realsense_serial: Option<String>,
    /// RealSense: colour and depth stream size, `[width, height]` (absent: 640×480).
    pub realsense_resolution: Option<[u32; 2]>,
    /// RealSense: frames per second of both streams (absent: 15).
    pub realsense_fps: Option<u32>,
    /// Frames older than this when they arrive are dropped, seconds.
    pub max_frame_age_s: f64,
}

impl Default for Camera {
    fn default() -> Self {
        Self {
            backend: CameraBackend::Ros2,
            color_topic: "/camera/camera/color/image_raw".to_owned(),
            depth_topic: "/camera/camera/aligned_depth_to_color/image_raw".to_owned(),
            info_topic: "/camera/camera/color/camera_info".to_owned(),
            replay_path: None,
            realsense_serial: None,
            realsense_resolution: None,
            realsense_fps: None,
            max_frame_age_s: 0.5,
        }
    }
}

/// `[ros2]`.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Ros2 {
    /// DDS domain (absent: `ROS_DOMAIN_ID`, else 0).
    pub domain_id: Option<u16>,
    /// Keep DDS on 127.0.0.1 (tests, and a robot whose ROS 2 peers run on the same computer).
    pub loopback_only: bool,
}

/// Autopilot backends.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AutopilotBackend {
    /// A flight controller over MAVLink.
    Mavlink,
    /// Nav2's `NavigateToPose` over ROS 2.
    Nav2,
}

/// Flight-controller firmware (MAVLink).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MavlinkFlavor {
    /// PX4: OFFBOARD mode, setpoints streamed at ≥ 10 Hz.
    Px4,
    /// ArduPilot: GUIDED mode, position targets.
    Ardupilot,
}

/// ROS 2 distributions whose Nav2 action layout we speak.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Nav2Distro {
    /// ROS 2 Jazzy.
    Jazzy,
    /// ROS 2 Humble.
    Humble,
}

/// How DDS names ROS 2 services and actions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ServiceMapping {
    /// Fast DDS.
    Enhanced,
    /// Cyclone DDS.
    Cyclone,
}

/// `[autopilot]`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Autopilot {
    /// `mavlink` or `nav2`.
    pub backend: AutopilotBackend,
    /// MAVLink: `px4` or `ardupilot`.
    pub flavor: MavlinkFlavor,
    /// MAVLink: the link, `udpin:HOST:PORT` (`udp:` means the same), `udpout:HOST:PORT`,
    /// `tcpout:HOST:PORT` (`tcp:` means the same) or `serial:DEVICE:BAUD`.
    pub url: String,
    /// MAVLink: our system id.
    pub system_id: u8,
    /// MAVLink: our component id (191 = onboard computer).
    pub component_id: u8,
    /// Nav2: `jazzy` or `humble`.
    pub distro: Nav2Distro,
    /// Nav2: the `NavigateToPose` action's name.
    pub action_name: String,
    /// Nav2: `enhanced` (Fast DDS) or `cyclone` (Cyclone DDS).
    pub service_mapping: ServiceMapping,
    /// Nav2: where the rover's pose comes from: `odometry` (the odometry topic, in its
    /// `odom_frame`) or `tf` (`/tf`: `base_frame` in `map_frame`, through `odom_frame` when they
    /// differ, as a localizer such as AMCL publishes `map → odom`).
    pub pose_source: RoverPoseSource,
    /// Nav2: the odometry topic poses come from (`pose_source = "odometry"`).
    pub odom_topic: String,
    /// Nav2: the map frame (`pose_source = "tf"`: the world frame, and the frame goals are sent
    /// in).
    pub map_frame: String,
    /// Nav2: the odometry frame (`pose_source = "odometry"`: the world frame, and the frame
    /// goals are sent in).
    pub odom_frame: String,
    /// Nav2: the robot's base frame (`pose_source = "tf"`).
    pub base_frame: String,
}

/// Where a rover's pose comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RoverPoseSource {
    /// `nav_msgs/Odometry` on `odom_topic`.
    Odometry,
    /// `/tf`: `map_frame → [odom_frame →] base_frame`.
    Tf,
}

impl Autopilot {
    /// The frame a rover's poses are in and its Nav2 goals are sent in.
    pub fn world_frame(&self) -> &str {
        match self.pose_source {
            RoverPoseSource::Odometry => &self.odom_frame,
            RoverPoseSource::Tf => &self.map_frame,
        }
    }
}

impl Default for Autopilot {
    fn default() -> Self {
        Self {
            backend: AutopilotBackend::Mavlink,
            flavor: MavlinkFlavor::Px4,
            url: "udpin:127.0.0.1:14540".to_owned(),
            system_id: 1,
            component_id: 191,
            distro: Nav2Distro::Jazzy,
            action_name: "/navigate_to_pose".to_owned(),
            service_mapping: ServiceMapping::Enhanced,
            pose_source: RoverPoseSource::Odometry,
            odom_topic: "/odom".to_owned(),
            map_frame: "map".to_owned(),
            odom_frame: "odom".to_owned(),
            base_frame: "base_link".to_owned(),
        }
    }
}

/// A parsed MAVLink link address.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum MavlinkLink {
    /// Listen for UDP at this address.
    UdpIn(SocketAddr),
    /// Send UDP to this address.
    UdpOut(SocketAddr),
    /// Connect over TCP.
    TcpOut(SocketAddr),
    /// A serial port.
    Serial {
        /// The device, e.g. `/dev/ttyS1`.
        device: String,
        /// Baud rate.
        baud: u32,
    },
}

impl MavlinkLink {
    /// Parses `scheme:address` (see [`Autopilot::url`]).
    pub fn parse(url: &str) -> Result<Self, String> {
        let (scheme, rest) = url
            .split_once(':')
            .ok_or_else(|| format!("{url:?} has no scheme (udpin:, udpout:, tcpout:, serial:)"))?;
        let addr = |s: &str| {
            s.parse::<SocketAddr>()
                .map_err(|_| format!("{s:?} is not an IP address and port"))
        };
        match scheme {
            "udp" | "udpin" => addr(rest).map(Self::UdpIn),
            "udpout" => addr(rest).map(Self::UdpOut),
            "tcp" | "tcpout" => addr(rest).map(Self::TcpOut),
            "serial" => {
                let (device, baud) = rest
                    .rsplit_once(':')
                    .ok_or_else(|| format!("{url:?}: serial needs DEVICE:BAUD"))?;
                let baud: u32 = baud
                    .parse()
                    .map_err(|_| format!("{url:?}: baud rate {baud:?} is not a number"))?;
                if device.is_empty() || baud == 0 {
                    return Err(format!(
                        "{url:?}: serial needs a device and a non-zero baud rate"
                    ));
                }
                Ok(Self::Serial {
                    device: device.to_owned(),
                    baud,
                })
            }
            other => Err(format!(
                "unknown scheme {other:?} (udpin:, udpout:, tcpout:, serial:)"
            )),
        }
    }

    /// The address in the form the `mavlink` crate's `connect` takes.
    pub fn to_mavlink_address(&self) -> String {
        match self {
            Self::UdpIn(a) => format!("udpin:{a}"),
            Self::UdpOut(a) => format!("udpout:{a}"),
            Self::TcpOut(a) => format!("tcpout:{a}"),
            Self::Serial { device, baud } => format!("serial:{device}:{baud}"),
        }
    }
}

/// `[server]`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Server {
    /// `HOST:PORT` of `gta-offboard`.
    pub address: String,
    /// The environment variable that holds the robot's token.
    pub token_env: String,
    /// The server's certificate (PEM) to pin (absent: the uplink cannot start).
    pub server_cert: Option<PathBuf>,
    /// SHA-256 fingerprint of the server's certificate (64 hex digits, `:` allowed); pinned
    /// instead of, or checked against, `server_cert`.
    pub fingerprint: Option<String>,
    /// Uplink byte-rate budget, bytes per second, all messages together (0: no limit).
    pub uplink_budget_bytes_per_s: u64,
}

impl Default for Server {
    fn default() -> Self {
        Self {
            address: "127.0.0.1:50051".to_owned(),
            token_env: "GTA_ROBOT_TOKEN".to_owned(),
            server_cert: None,
            fingerprint: None,
            uplink_budget_bytes_per_s: 250_000,
        }
    }
}

impl Server {
    /// Reads the token from the environment variable `token_env`.
    pub fn token(&self) -> Result<String, Error> {
        std::env::var(&self.token_env).map_err(|_| Error::MissingToken {
            var: self.token_env.clone(),
        })
    }

    /// The host and port of `address`.
    pub fn host_port(&self) -> Result<(&str, u16), String> {
        let (host, port) = self
            .address
            .rsplit_once(':')
            .ok_or_else(|| format!("{:?} is not HOST:PORT", self.address))?;
        let host = host.trim_start_matches('[').trim_end_matches(']');
        let port: u16 = port
            .parse()
            .map_err(|_| format!("port {port:?} is not a number in 1..=65535"))?;
        if host.is_empty() || port == 0 {
            return Err(format!("{:?} is not HOST:PORT", self.address));
        }
        Ok((host, port))
    }
}

/// `[mapping]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Mapping {
    /// Voxel edge, metres.
    pub voxel_size_m: f32,
    /// Truncation distance, metres (at least one voxel).
    pub truncation_m: f32,
    /// Depth measurements closer than this are ignored, metres.
    pub min_depth_m: f32,
    /// Depth measurements farther than this are ignored, metres.
    pub max_depth_m: f32,
    /// Integration threads (0: one per core).
    pub threads: usize,
    /// Integrate the space in front of surfaces as observed free space
    /// ([`IntegratorConfig::carve_free_space`]); `GoTo` validation needs it to see open space
    /// as free.
    pub carve_free_space: bool,
}

impl Default for Mapping {
    fn default() -> Self {
        Self {
            voxel_size_m: 0.05,
            truncation_m: 0.15,
            min_depth_m: 0.1,
            max_depth_m: 5.0,
            threads: 1,
            carve_free_space: true,
        }
    }
}

impl Mapping {
    /// The integrator's settings.
    pub fn integrator_config(&self) -> IntegratorConfig {
        IntegratorConfig {
            min_depth_m: self.min_depth_m,
            max_depth_m: self.max_depth_m,
            threads: self.threads,
            carve_free_space: self.carve_free_space,
            ..IntegratorConfig::default()
        }
    }

    /// The map's parameters.
    pub fn map_params(&self) -> Result<gta_proto::map::MapParams, gta_proto::map::MapError> {
        gta_proto::map::MapParams::new(self.voxel_size_m, self.truncation_m)
    }
}

/// `[pose]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PoseSettings {
    /// Poses held for interpolation.
    pub buffer_len: usize,
    /// Poses further apart than this do not interpolate, seconds.
    pub max_gap_s: f64,
    /// A frame at most this far after the newest pose gets the newest pose, seconds.
    pub future_tolerance_s: f64,
}

impl Default for PoseSettings {
    fn default() -> Self {
        let d = pose::BufferParams::default();
        Self {
            buffer_len: d.capacity,
            max_gap_s: d.max_gap.as_secs_f64(),
            future_tolerance_s: d.future_tolerance.as_secs_f64(),
        }
    }
}

/// A rigid transform in a config: translation and roll-pitch-yaw (about x, then y, then z, in
/// the parent frame: `R = Rz(yaw)·Ry(pitch)·Rx(roll)`).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Transform {
    /// Translation, metres.
    pub xyz_m: [f64; 3],
    /// Roll, pitch, yaw, radians.
    pub rpy_rad: [f64; 3],
}

impl Transform {
    /// As an isometry.
    pub fn isometry(&self) -> Isometry3<f64> {
        let [x, y, z] = self.xyz_m;
        let [r, p, yaw] = self.rpy_rad;
        Isometry3::from_parts(
            Translation3::new(x, y, z),
            UnitQuaternion::from_euler_angles(r, p, yaw),
        )
    }

    fn finite(&self) -> bool {
        self.xyz_m
            .iter()
            .chain(&self.rpy_rad)
            .all(|v| v.is_finite())
    }
}

/// `[extrinsics]`: `T_bc(θ) = body_from_servo_base · Rz(θ) · servo_from_camera`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ExtrinsicsConfig {
    /// The servo's base in the body frame (FLU); its z axis is the servo's axis. Identity for a
    /// camera without a servo.
    pub body_from_servo_base: Transform,
    /// The camera in the servo's turning frame, given as the camera *link* (FLU: x along the
    /// viewing direction); the optical rotation (x right, y down, z forward) is applied on top.
    pub servo_from_camera: Transform,
}

impl ExtrinsicsConfig {
    /// The extrinsics, the optical-frame rotation included.
    pub fn extrinsics(&self) -> Extrinsics {
        let link = self.servo_from_camera.isometry();
        Extrinsics {
            body_from_servo_base: self.body_from_servo_base.isometry(),
            servo_from_camera: Isometry3::from_parts(
                link.translation,
                link.rotation * pose::flu_from_optical(),
            ),
        }
    }
}

/// `[servo]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Servo {
    /// Whether the camera sits on a servo.
    pub enabled: bool,
    /// Smallest angle, radians.
    pub min_angle_rad: f64,
    /// Largest angle, radians.
    pub max_angle_rad: f64,
    /// Turning rate, radians per second.
    pub rate_radps: f64,
    /// Wait after reaching an angle before the frame counts, seconds.
    pub settle_s: f64,
    /// `[servo.pwm]`: drive the servo on Linux sysfs PWM (absent: its angle comes from ROS 2).
    pub pwm: Option<crate::servo::PwmConfig>,
}

impl Default for Servo {
    fn default() -> Self {
        Self {
            enabled: false,
            min_angle_rad: -std::f64::consts::PI,
            max_angle_rad: std::f64::consts::PI,
            rate_radps: 1.5,
            settle_s: 0.3,
            pwm: None,
        }
    }
}

/// How the 4-view scan turns the camera.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ScanMode {
    /// Servo sweep.
    Servo,
    /// Rotate the whole robot in place (drone yaw, rover base).
    Rotate,
}

/// `[scan]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Scan {
    /// `servo` or `rotate` (absent: `servo` when `servo.enabled`, else `rotate`).
    pub mode: Option<ScanMode>,
    /// Turning rate when rotating in place, radians per second.
    pub rotate_rate_radps: f64,
}

impl Default for Scan {
    fn default() -> Self {
        Self {
            mode: None,
            rotate_rate_radps: 0.5,
        }
    }
}

/// `[geofence]`: either a box (`box_min_m`, `box_max_m`) or a polygon (`polygon_m`), and a
/// ceiling.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GeofenceConfig {
    /// Lower `(x, y)` corner of a box, metres.
    pub box_min_m: Option<[f64; 2]>,
    /// Upper `(x, y)` corner of a box, metres.
    pub box_max_m: Option<[f64; 2]>,
    /// Corners of a polygon, metres.
    pub polygon_m: Option<Vec<[f64; 2]>>,
    /// Ceiling, world z metres (absent: none).
    pub max_altitude_m: Option<f64>,
}

impl GeofenceConfig {
    /// The geofence, or what is wrong with it.
    pub fn geofence(&self) -> Result<Geofence, String> {
        let ceiling = self.max_altitude_m.unwrap_or(f64::INFINITY);
        let fence = match (&self.box_min_m, &self.box_max_m, &self.polygon_m) {
            (Some(min), Some(max), None) => Geofence::new_box(*min, *max, ceiling),
            (None, None, Some(corners)) => Geofence::new_polygon(corners.clone(), ceiling),
            _ => {
                return Err("give either box_min_m and box_max_m, or polygon_m".to_owned());
            }
        };
        fence.map_err(|e| e.to_string())
    }
}

/// `[motion]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Motion {
    /// Farthest accepted goal from the current position, metres (absent: 5.0 for a drone, 3.0
    /// for a rover, DESIGN §5).
    pub d_max_m: Option<f64>,
    /// Speed limit, metres per second.
    pub max_speed_mps: f64,
    /// Yaw-rate limit, radians per second.
    pub max_yaw_rate_radps: f64,
    /// The robot's radius (the circle or sphere it fits in), metres.
    pub robot_radius_m: f64,
    /// Clearance kept beyond the radius, metres.
    pub clearance_margin_m: f64,
    /// Drone: the height goals are flown at, metres above the floor.
    pub flight_height_m: f64,
    /// Rover: a goal's floor may differ from the current floor by at most this, metres.
    pub max_floor_step_m: f64,
    /// Rover: the robot's height, camera included; this band above the floor must be free,
    /// metres.
    pub robot_height_m: f64,
    /// Rover: the camera does not see the floor closer than this to the robot's centre (its
    /// lowest ray meets the floor there), metres. Floor the map has not observed within this of
    /// the robot counts as free for planning (the robot stands on it; an obstacle seen there
    /// still blocks). Absent: the clearance.
    pub blind_radius_m: Option<f64>,
}

impl Default for Motion {
    fn default() -> Self {
        Self {
            d_max_m: None,
            max_speed_mps: 0.5,
            max_yaw_rate_radps: 1.0,
            robot_radius_m: 0.2,
            clearance_margin_m: 0.1,
            flight_height_m: 1.2,
            max_floor_step_m: 0.1,
            robot_height_m: 0.5,
            blind_radius_m: None,
        }
    }
}

impl Motion {
    /// `d_max` for this kind of vehicle.
    pub fn d_max_m(&self, kind: VehicleKind) -> f64 {
        self.d_max_m.unwrap_or(match kind {
            VehicleKind::Drone => 5.0,
            VehicleKind::Rover => 3.0,
        })
    }

    /// Radius plus margin: the clearance paths keep from obstacles, metres.
    pub fn clearance_m(&self) -> f64 {
        self.robot_radius_m + self.clearance_margin_m
    }

    /// How far around the robot unobserved space counts as free for planning: the rover's
    /// [`Motion::blind_radius_m`], else the clearance (the space the robot itself fills).
    pub fn start_free_radius_m(&self) -> f64 {
        self.blind_radius_m
            .unwrap_or_else(|| self.clearance_m())
            .max(self.clearance_m())
    }
}

/// `[safety]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Safety {
    /// Server silence that holds, seconds (keep it so that hold happens within 1 s).
    pub link_timeout_s: f64,
    /// Server silence after which a drone lands and a rover stays stopped, seconds.
    pub link_land_after_s: f64,
    /// Flight-controller / Nav2 silence that stops setpoints, seconds.
    pub autopilot_timeout_s: f64,
    /// Camera silence that holds, seconds.
    pub camera_timeout_s: f64,
    /// Pose silence that holds, seconds.
    pub pose_timeout_s: f64,
    /// An obstacle along the path closer than this stops, metres (absent: robot radius).
    pub clearance_m: Option<f64>,
    /// Battery warning threshold, percent.
    pub battery_warn_percent: f32,
    /// Battery land / stop threshold, percent.
    pub battery_low_percent: f32,
    /// Battery alerts clear this far above their threshold, percent.
    pub battery_hysteresis_percent: f32,
}

impl Default for Safety {
    fn default() -> Self {
        let d = safety::Limits::default();
        Self {
            link_timeout_s: d.link_timeout.as_secs_f64(),
            link_land_after_s: d.link_land_after.as_secs_f64(),
            autopilot_timeout_s: d.autopilot_timeout.as_secs_f64(),
            camera_timeout_s: d.camera_timeout.as_secs_f64(),
            pose_timeout_s: d.pose_timeout.as_secs_f64(),
            clearance_m: None,
            battery_warn_percent: d.battery_warn_percent,
            battery_low_percent: d.battery_low_percent,
            battery_hysteresis_percent: d.battery_hysteresis_percent,
        }
    }
}

/// `[topo]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Topo {
    /// `δ_merge`, metres.
    pub merge_radius_m: f64,
    /// `τ_loop`.
    pub loop_threshold: u32,
    /// Vertical awareness threshold, metres.
    pub vertical_threshold_m: f64,
}

impl Default for Topo {
    fn default() -> Self {
        let d = topo::Params::default();
        Self {
            merge_radius_m: d.merge_radius_m,
            loop_threshold: d.loop_threshold,
            vertical_threshold_m: d.vertical_threshold_m,
        }
    }
}

/// `[keyframes]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Keyframes {
    /// Movement that makes a keyframe, metres.
    pub position_bin_m: f64,
    /// Turn that makes a keyframe, radians.
    pub heading_bin_rad: f64,
}

impl Default for Keyframes {
    fn default() -> Self {
        let d = keyframe::Params::default();
        Self {
            position_bin_m: d.position_bin_m,
            heading_bin_rad: d.heading_bin_rad,
        }
    }
}

/// `[recording]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Recording {
    /// Where MCAP files go (relative: to the working directory).
    pub dir: PathBuf,
    /// The most the recordings may take together, MiB (oldest deleted first).
    pub quota_mib: u64,
    /// Free space the disk must keep, MiB.
    pub min_free_mib: u64,
}

impl Default for Recording {
    fn default() -> Self {
        Self {
            dir: PathBuf::from("recordings"),
            quota_mib: 4096,
            min_free_mib: 512,
        }
    }
}

fn secs(s: f64) -> Duration {
    Duration::try_from_secs_f64(s).unwrap_or(Duration::ZERO)
}

fn valid_env_name(name: &str) -> bool {
    let mut chars = name.chars();
    chars
        .next()
        .is_some_and(|c| c.is_ascii_uppercase() || c == '_')
        && chars.all(|c| c.is_ascii_uppercase() || c.is_ascii_digit() || c == '_')
}

/// Checks that need only the field's value.
struct Checker(ValidationErrors);

impl Checker {
    fn positive(&mut self, field: &str, v: f64) {
        if !(v.is_finite() && v > 0.0) {
            self.0
                .push(field, format!("must be a positive number, got {v}"));
        }
    }

    fn non_negative(&mut self, field: &str, v: f64) {
        if !(v.is_finite() && v >= 0.0) {
            self.0.push(field, format!("must be a number ≥ 0, got {v}"));
        }
    }

    fn percent(&mut self, field: &str, v: f32) {
        if !(0.0..=100.0).contains(&v) {
            self.0
                .push(field, format!("must be a percentage in 0..=100, got {v}"));
        }
    }

    fn topic(&mut self, field: &str, v: &str) {
        if !v.starts_with('/') || v.len() < 2 || v.contains(char::is_whitespace) {
            self.0
                .push(field, format!("{v:?} is not an absolute ROS 2 name"));
        }
    }
}

impl Config {
    /// Parses TOML (no validation).
    pub fn from_toml_str(text: &str) -> Result<Self, Error> {
        toml::from_str(text).map_err(|e| Error::Parse {
            origin: "<string>".to_owned(),
            message: e.to_string(),
        })
    }

    /// Reads, parses and validates a config file.
    pub fn load(path: &Path) -> Result<Self, Error> {
        let text = std::fs::read_to_string(path).map_err(|source| Error::Io {
            path: path.to_owned(),
            source,
        })?;
        let origin = path.display().to_string();
        let config: Self = toml::from_str(&text).map_err(|e| Error::Parse {
            origin: origin.clone(),
            message: e.to_string(),
        })?;
        config
            .validate()
            .map_err(|errors| Error::Invalid { origin, errors })?;
        Ok(config)
    }

    /// Every problem with the values, each naming its field.
    pub fn validate(&self) -> Result<(), ValidationErrors> {
        let mut c = Checker(ValidationErrors::default());
        let kind = self.robot.kind;

        // robot
        let id = &self.robot.id;
        if id.is_empty()
            || id.len() > 64
            || !id
                .chars()
                .all(|ch| ch.is_ascii_alphanumeric() || ch == '-' || ch == '_')
        {
            c.0.push(
                "robot.id",
                format!("{id:?} must be 1 to 64 characters of A-Z, a-z, 0-9, '-' and '_'"),
            );
        }

        // camera
        let cam = &self.camera;
        if !cam.backend.compiled_in() {
            let feature = cam.backend.feature().unwrap_or("?");
            c.0.push(
                "camera.backend",
                format!(
                    "backend {:?} is not in this build: rebuild gta-onboard with the cargo feature `{feature}`",
                    serde_name(&cam.backend)
                ),
            );
        }
        match cam.backend {
            CameraBackend::Ros2 => {
                c.topic("camera.color_topic", &cam.color_topic);
                c.topic("camera.depth_topic", &cam.depth_topic);
                c.topic("camera.info_topic", &cam.info_topic);
            }
            CameraBackend::Replay => {
                if cam
                    .replay_path
                    .as_ref()
                    .is_none_or(|p| p.as_os_str().is_empty())
                {
                    c.0.push("camera.replay_path", "the replay backend needs a recording");
                }
            }
            CameraBackend::Realsense => {}
        }
        if cam.backend != CameraBackend::Replay && cam.replay_path.is_some() {
            c.0.push("camera.replay_path", "only used by the replay backend");
        }
        if cam.backend != CameraBackend::Realsense {
            for (field, given) in [
                ("camera.realsense_serial", cam.realsense_serial.is_some()),
                (
                    "camera.realsense_resolution",
                    cam.realsense_resolution.is_some(),
                ),
                ("camera.realsense_fps", cam.realsense_fps.is_some()),
            ] {
                if given {
                    c.0.push(field, "only used by the realsense backend");
                }
            }
        }
        if let Some([w, h]) = cam.realsense_resolution
            && (w == 0 || h == 0 || w > 4096 || h > 4096)
        {
            c.0.push(
                "camera.realsense_resolution",
                format!("{w}x{h}: each side must be 1 to 4096 pixels"),
            );
        }
        if let Some(fps) = cam.realsense_fps
            && !(1..=300).contains(&fps)
        {
            c.0.push(
                "camera.realsense_fps",
                format!("{fps}: must be 1 to 300 frames per second"),
            );
        }
        if cam
            .realsense_serial
            .as_ref()
            .is_some_and(|s| s.is_empty() || s.contains('\0'))
        {
            c.0.push(
                "camera.realsense_serial",
                "must be the device's serial number (not empty, no NUL)",
            );
        }
        c.positive("camera.max_frame_age_s", cam.max_frame_age_s);

        // ros2
        if let Some(d) = self.ros2.domain_id
            && d > 232
        {
            c.0.push("ros2.domain_id", format!("must be in 0..=232, got {d}"));
        }

        // autopilot
        let ap = &self.autopilot;
        match (ap.backend, kind) {
            (AutopilotBackend::Mavlink, _) => {
                if let Err(e) = MavlinkLink::parse(&ap.url) {
                    c.0.push("autopilot.url", e);
                }
                if ap.system_id == 0 {
                    c.0.push("autopilot.system_id", "0 is the broadcast id");
                }
            }
            (AutopilotBackend::Nav2, VehicleKind::Rover) => {
                c.topic("autopilot.action_name", &ap.action_name);
                c.topic("autopilot.odom_topic", &ap.odom_topic);
                for (field, name) in [
                    ("autopilot.map_frame", &ap.map_frame),
                    ("autopilot.odom_frame", &ap.odom_frame),
                    ("autopilot.base_frame", &ap.base_frame),
                ] {
                    let bare = name.trim_start_matches('/');
                    if bare.is_empty() || bare.contains(char::is_whitespace) {
                        c.0.push(field, format!("{name:?} is not a frame name"));
                    }
                }
                if ap.pose_source == RoverPoseSource::Tf
                    && ap.base_frame.trim_start_matches('/') == ap.map_frame.trim_start_matches('/')
                {
                    c.0.push(
                        "autopilot.base_frame",
                        "the base frame cannot be the map frame",
                    );
                }
            }
            (AutopilotBackend::Nav2, VehicleKind::Drone) => {
                c.0.push(
                    "autopilot.backend",
                    "nav2 drives rovers; a drone needs mavlink",
                );
            }
        }

        // server
        if let Err(e) = self.server.host_port() {
            c.0.push("server.address", e);
        }
        if !valid_env_name(&self.server.token_env) {
            c.0.push(
                "server.token_env",
                format!(
                    "{:?} is not an environment variable name (A-Z, 0-9, '_'); the token itself never goes in the file",
                    self.server.token_env
                ),
            );
        }

        // mapping
        if let Err(e) = self.mapping.map_params() {
            let field = if e.to_string().contains("truncation") {
                "mapping.truncation_m"
            } else {
                "mapping.voxel_size_m"
            };
            c.0.push(field, e.to_string());
        }
        if let Err(e) = self.mapping.integrator_config().validate() {
            let field = match &e {
                crate::mapping::IntegrateError::InvalidConfig { field, .. } => {
                    format!("mapping.{field}")
                }
                _ => "mapping".to_owned(),
            };
            c.0.push(&field, e.to_string());
        }

        // pose
        if self.pose.buffer_len < 2 {
            c.0.push("pose.buffer_len", "must be at least 2");
        }
        c.positive("pose.max_gap_s", self.pose.max_gap_s);
        c.non_negative("pose.future_tolerance_s", self.pose.future_tolerance_s);

        // extrinsics
        if !self.extrinsics.body_from_servo_base.finite() {
            c.0.push("extrinsics.body_from_servo_base", "must be finite");
        }
        if !self.extrinsics.servo_from_camera.finite() {
            c.0.push("extrinsics.servo_from_camera", "must be finite");
        }

        // servo and scan
        let servo = &self.servo;
        if servo.enabled {
            if !(servo.min_angle_rad.is_finite()
                && servo.max_angle_rad.is_finite()
                && servo.min_angle_rad < servo.max_angle_rad)
            {
                c.0.push(
                    "servo.max_angle_rad",
                    "must be finite and above servo.min_angle_rad",
                );
            }
            c.positive("servo.rate_radps", servo.rate_radps);
            c.non_negative("servo.settle_s", servo.settle_s);
            if let Some(Err(e)) = servo.pwm.as_ref().map(crate::servo::PwmConfig::check) {
                c.0.push("servo.pwm", e);
            }
        }
        match self.scan_mode() {
            ScanMode::Servo if !servo.enabled => {
                c.0.push("scan.mode", "servo scan needs servo.enabled = true");
            }
            ScanMode::Servo => {
                if let Some(missing) = servo.missing_scan_angle() {
                    c.0.push(
                        "servo.min_angle_rad",
                        format!(
                            "the servo range cannot reach the scan angle {:.0}°",
                            missing.to_degrees()
                        ),
                    );
                }
            }
            ScanMode::Rotate => c.positive("scan.rotate_rate_radps", self.scan.rotate_rate_radps),
        }

        // geofence
        if let Some(g) = &self.geofence
            && let Err(e) = g.geofence()
        {
            c.0.push("geofence", e);
        }

        // motion
        let m = &self.motion;
        if let Some(d) = m.d_max_m {
            c.positive("motion.d_max_m", d);
        }
        c.positive("motion.max_speed_mps", m.max_speed_mps);
        c.positive("motion.max_yaw_rate_radps", m.max_yaw_rate_radps);
        c.positive("motion.robot_radius_m", m.robot_radius_m);
        c.non_negative("motion.clearance_margin_m", m.clearance_margin_m);
        c.positive("motion.flight_height_m", m.flight_height_m);
        c.non_negative("motion.max_floor_step_m", m.max_floor_step_m);
        c.positive("motion.robot_height_m", m.robot_height_m);
        if m.robot_height_m <= m.max_floor_step_m {
            c.0.push(
                "motion.robot_height_m",
                "must be above motion.max_floor_step_m",
            );
        }
        if kind == VehicleKind::Drone
            && let Some(g) = &self.geofence
            && let Some(ceiling) = g.max_altitude_m
            && m.flight_height_m >= ceiling
        {
            c.0.push(
                "motion.flight_height_m",
                format!(
                    "{} m is not below geofence.max_altitude_m = {ceiling} m",
                    m.flight_height_m
                ),
            );
        }

        // safety
        let s = &self.safety;
        c.positive("safety.link_timeout_s", s.link_timeout_s);
        if s.link_timeout_s >= 1.0 {
            c.0.push(
                "safety.link_timeout_s",
                format!("{} s: a lost link must hold within 1 s", s.link_timeout_s),
            );
        }
        c.positive("safety.link_land_after_s", s.link_land_after_s);
        if s.link_land_after_s < s.link_timeout_s {
            c.0.push(
                "safety.link_land_after_s",
                "must not be below safety.link_timeout_s",
            );
        }
        c.positive("safety.autopilot_timeout_s", s.autopilot_timeout_s);
        c.positive("safety.camera_timeout_s", s.camera_timeout_s);
        c.positive("safety.pose_timeout_s", s.pose_timeout_s);
        if let Some(cl) = s.clearance_m {
            c.positive("safety.clearance_m", cl);
        }
        c.percent("safety.battery_warn_percent", s.battery_warn_percent);
        c.percent("safety.battery_low_percent", s.battery_low_percent);
        if s.battery_low_percent > s.battery_warn_percent {
            c.0.push(
                "safety.battery_low_percent",
                "must not be above safety.battery_warn_percent",
            );
        }
        c.non_negative(
            "safety.battery_hysteresis_percent",
            f64::from(s.battery_hysteresis_percent),
        );

        // topo, keyframes
        c.positive("topo.merge_radius_m", self.topo.merge_radius_m);
        c.positive("topo.vertical_threshold_m", self.topo.vertical_threshold_m);
        c.positive("keyframes.position_bin_m", self.keyframes.position_bin_m);
        c.positive("keyframes.heading_bin_rad", self.keyframes.heading_bin_rad);

        // recording
        if self.recording.dir.as_os_str().is_empty() {
            c.0.push("recording.dir", "must not be empty");
        }
        if self.recording.quota_mib == 0 {
            c.0.push(
                "recording.quota_mib",
                "must be above 0 (recording is always on)",
            );
        }

        if c.0.0.is_empty() { Ok(()) } else { Err(c.0) }
    }

    /// The scan mode, resolved.
    pub fn scan_mode(&self) -> ScanMode {
        self.scan.mode.unwrap_or(if self.servo.enabled {
            ScanMode::Servo
        } else {
            ScanMode::Rotate
        })
    }

    /// The geofence, if one is configured and valid.
    pub fn geofence(&self) -> Option<Geofence> {
        self.geofence.as_ref().and_then(|g| g.geofence().ok())
    }

    /// The safety supervisor's limits.
    pub fn safety_limits(&self) -> safety::Limits {
        let s = &self.safety;
        safety::Limits {
            link_timeout: secs(s.link_timeout_s),
            link_land_after: secs(s.link_land_after_s),
            autopilot_timeout: secs(s.autopilot_timeout_s),
            camera_timeout: secs(s.camera_timeout_s),
            pose_timeout: secs(s.pose_timeout_s),
            clearance_m: s.clearance_m.unwrap_or(self.motion.robot_radius_m),
            battery_warn_percent: s.battery_warn_percent,
            battery_low_percent: s.battery_low_percent,
            battery_hysteresis_percent: s.battery_hysteresis_percent,
        }
    }

    /// The pose buffer's limits.
    pub fn pose_buffer_params(&self) -> pose::BufferParams {
        pose::BufferParams {
            capacity: self.pose.buffer_len,
            max_gap: secs(self.pose.max_gap_s),
            future_tolerance: secs(self.pose.future_tolerance_s),
        }
    }

    /// The topological graph's thresholds.
    pub fn topo_params(&self) -> topo::Params {
        topo::Params {
            merge_radius_m: self.topo.merge_radius_m,
            loop_threshold: self.topo.loop_threshold,
            vertical_threshold_m: self.topo.vertical_threshold_m,
        }
    }

    /// The keyframe selector's thresholds.
    pub fn keyframe_params(&self) -> keyframe::Params {
        keyframe::Params {
            position_bin_m: self.keyframes.position_bin_m,
            heading_bin_rad: self.keyframes.heading_bin_rad,
        }
    }

    /// The config as TOML, every default spelled out (for the recording's metadata and the
    /// startup log; it holds no secrets).
    pub fn to_toml(&self) -> Result<String, toml::ser::Error> {
        toml::to_string(self)
    }
}

impl Servo {
    /// A scan angle (0, 90°, 180°, 270° of the heading) no angle in the servo's range reaches
    /// (modulo a full turn), if any.
    pub fn missing_scan_angle(&self) -> Option<f64> {
        use std::f64::consts::{FRAC_PI_2, TAU};
        let reachable = |a: f64| {
            (-2..=2).any(|k| {
                let v = a + f64::from(k) * TAU;
                v >= self.min_angle_rad - 1e-9 && v <= self.max_angle_rad + 1e-9
            })
        };
        (0..4)
            .map(|i| f64::from(i) * FRAC_PI_2)
            .find(|&a| !reachable(a))
    }
}

/// The name serde gives a unit variant.
pub(crate) fn serde_name<T: Serialize>(v: &T) -> String {
    serde_json::to_value(v)
        .ok()
        .and_then(|v| v.as_str().map(str::to_owned))
        .unwrap_or_default()
}

#[cfg(test)]
mod tests;
