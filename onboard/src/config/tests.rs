use std::path::PathBuf;

use super::*;

fn example(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("config")
        .join(name)
}

const MINIMAL: &str = "[robot]\nid = \"r1\"\nkind = \"rover\"\n";

fn minimal() -> Config {
    Config::from_toml_str(MINIMAL).unwrap()
}

fn errors(c: &Config) -> ValidationErrors {
    c.validate().expect_err("expected validation errors")
}

#[test]
fn example_configs_parse_and_validate() {
    let drone = Config::load(&example("sim-drone.toml")).unwrap();
    assert_eq!(drone.robot.kind, VehicleKind::Drone);
    assert_eq!(drone.autopilot.backend, AutopilotBackend::Mavlink);
    assert_eq!(
        MavlinkLink::parse(&drone.autopilot.url).unwrap(),
        MavlinkLink::UdpIn("127.0.0.1:14540".parse().unwrap())
    );
    assert_eq!(drone.scan_mode(), ScanMode::Rotate);
    assert!(drone.geofence().is_some());
    assert_eq!(drone.motion.d_max_m(drone.robot.kind), 5.0);

    let rover = Config::load(&example("sim-rover.toml")).unwrap();
    assert_eq!(rover.robot.kind, VehicleKind::Rover);
    assert_eq!(rover.autopilot.backend, AutopilotBackend::Nav2);
    assert_eq!(rover.autopilot.distro, Nav2Distro::Jazzy);
    assert_eq!(rover.scan_mode(), ScanMode::Servo);
    assert_eq!(rover.motion.d_max_m(rover.robot.kind), 3.0);
    // The rover's camera looks forward from 0.3 m up, 0.03 m ahead of the servo axis.
    let bc = rover.extrinsics.extrinsics().body_from_camera(0.0);
    assert!((bc.translation.vector - nalgebra::Vector3::new(0.03, 0.0, 0.3)).norm() < 1e-12);
    assert!((bc.rotation * nalgebra::Vector3::z() - nalgebra::Vector3::x()).norm() < 1e-12);
}

#[test]
fn only_the_identity_is_required_and_everything_else_has_defaults() {
    let c = minimal();
    c.validate().unwrap();
    assert_eq!(c.camera.backend, CameraBackend::Ros2);
    assert_eq!(c.mapping.voxel_size_m, 0.05);
    assert_eq!(c.topo.merge_radius_m, 0.8);
    assert_eq!(c.topo.loop_threshold, 3);
    assert_eq!(c.motion.d_max_m(VehicleKind::Rover), 3.0);
    assert_eq!(c.motion.d_max_m(VehicleKind::Drone), 5.0);
    assert_eq!(
        c.safety_limits(),
        crate::safety::Limits {
            clearance_m: c.motion.robot_radius_m,
            ..crate::safety::Limits::default()
        }
    );
    assert_eq!(c.geofence(), None);

    let err = Config::from_toml_str("[robot]\nkind = \"rover\"\n").unwrap_err();
    assert!(err.to_string().contains("id"), "{err}");
    let err = Config::from_toml_str("[camera]\nbackend = \"ros2\"\n").unwrap_err();
    assert!(err.to_string().contains("robot"), "{err}");
}

#[test]
fn unknown_fields_are_refused_with_their_name() {
    for (text, field) in [
        (format!("{MINIMAL}colour = 1\n"), "colour"),
        (
            format!("{MINIMAL}[camera]\nbackend = \"ros2\"\ncolor_topik = \"/x\"\n"),
            "color_topik",
        ),
        (
            format!("{MINIMAL}[mapping]\nvoxel_size = 0.05\n"),
            "voxel_size",
        ),
        (
            format!("{MINIMAL}[extrinsics]\nservo_from_camera = {{ xyz = [0, 0, 0] }}\n"),
            "xyz",
        ),
        (format!("{MINIMAL}[nonsense]\n"), "nonsense"),
    ] {
        let err = Config::from_toml_str(&text).unwrap_err();
        assert!(err.to_string().contains(field), "{field}: {err}");
    }
}

#[test]
fn wrong_enum_values_are_parse_errors() {
    let err = Config::from_toml_str("[robot]\nid = \"r\"\nkind = \"boat\"\n").unwrap_err();
    assert!(err.to_string().contains("boat"), "{err}");
    let err =
        Config::from_toml_str(&format!("{MINIMAL}[autopilot]\nflavor = \"inav\"\n")).unwrap_err();
    assert!(err.to_string().contains("inav"), "{err}");
}

#[test]
fn a_backend_not_compiled_in_is_an_error_naming_the_feature() {
    let mut c = minimal();
    c.camera.backend = CameraBackend::Realsense;
    if cfg!(feature = "realsense") {
        c.validate().unwrap();
    } else {
        let e = errors(&c);
        assert!(e.names("camera.backend"), "{e}");
        assert!(e.to_string().contains("`realsense`"), "{e}");
    }
}

#[test]
fn a_rover_pose_from_tf_needs_distinct_named_frames_and_sets_the_goal_frame() {
    let mut c = minimal();
    c.autopilot.backend = AutopilotBackend::Nav2;
    c.validate().unwrap();
    assert_eq!(
        c.autopilot.world_frame(),
        "odom",
        "odometry: goals in its frame"
    );
    c.autopilot.pose_source = RoverPoseSource::Tf;
    c.validate().unwrap();
    assert_eq!(c.autopilot.world_frame(), "map");
    c.autopilot.base_frame = "/map".into();
    assert!(errors(&c).names("autopilot.base_frame"));
    c.autopilot.base_frame = "base_link".into();
    c.autopilot.odom_frame = "  ".into();
    assert!(errors(&c).names("autopilot.odom_frame"));
    let parsed = Config::from_toml_str(&format!(
        "{MINIMAL}[autopilot]\nbackend = \"nav2\"\npose_source = \"tf\"\nmap_frame = \"world\"\n"
    ))
    .unwrap();
    assert_eq!(parsed.autopilot.world_frame(), "world");
    assert!(
        Config::from_toml_str(&format!("{MINIMAL}[autopilot]\npose_source = \"gps\"\n")).is_err()
    );
}

#[test]
fn realsense_stream_settings_are_checked_and_belong_to_its_backend() {
    let mut c = minimal();
    c.camera.realsense_resolution = Some([640, 480]);
    c.camera.realsense_fps = Some(30);
    let e = errors(&c);
    assert!(e.names("camera.realsense_resolution"), "{e}");
    assert!(e.names("camera.realsense_fps"), "{e}");
    assert!(
        e.to_string().contains("only used by the realsense backend"),
        "{e}"
    );

    c.camera.backend = CameraBackend::Realsense;
    c.camera.realsense_resolution = Some([0, 480]);
    c.camera.realsense_fps = Some(0);
    c.camera.realsense_serial = Some(String::new());
    let e = errors(&c);
    assert!(e.names("camera.realsense_resolution"), "{e}");
    assert!(e.names("camera.realsense_fps"), "{e}");
    assert!(e.names("camera.realsense_serial"), "{e}");

    c.camera.realsense_resolution = Some([848, 480]);
    c.camera.realsense_fps = Some(30);
    c.camera.realsense_serial = Some("123622270811".into());
    if cfg!(feature = "realsense") {
        c.validate().unwrap();
    } else {
        let e = errors(&c);
        assert!(!e.names("camera.realsense_fps"), "{e}");
        assert!(e.names("camera.backend"), "only the missing feature: {e}");
    }
}

#[test]
fn validation_errors_name_the_field() {
    type Change = Box<dyn Fn(&mut Config)>;
    let cases: Vec<(&str, Change)> = vec![
        ("robot.id", Box::new(|c| c.robot.id = "has space".into())),
        ("robot.id", Box::new(|c| c.robot.id = String::new())),
        (
            "camera.color_topic",
            Box::new(|c| c.camera.color_topic = "relative".into()),
        ),
        (
            "camera.replay_path",
            Box::new(|c| c.camera.backend = CameraBackend::Replay),
        ),
        (
            "camera.replay_path",
            Box::new(|c| c.camera.replay_path = Some("x.mcap".into())),
        ),
        (
            "camera.max_frame_age_s",
            Box::new(|c| c.camera.max_frame_age_s = -1.0),
        ),
        ("ros2.domain_id", Box::new(|c| c.ros2.domain_id = Some(300))),
        (
            "autopilot.url",
            Box::new(|c| c.autopilot.url = "udp:localhost".into()),
        ),
        (
            "autopilot.url",
            Box::new(|c| c.autopilot.url = "serial:/dev/ttyS1".into()),
        ),
        (
            "autopilot.url",
            Box::new(|c| c.autopilot.url = "bluetooth:1".into()),
        ),
        (
            "autopilot.system_id",
            Box::new(|c| c.autopilot.system_id = 0),
        ),
        (
            "autopilot.action_name",
            Box::new(|c| {
                c.autopilot.backend = AutopilotBackend::Nav2;
                c.autopilot.action_name = String::new();
            }),
        ),
        (
            "autopilot.backend",
            Box::new(|c| {
                c.robot.kind = VehicleKind::Drone;
                c.autopilot.backend = AutopilotBackend::Nav2;
            }),
        ),
        (
            "server.address",
            Box::new(|c| c.server.address = "nohost".into()),
        ),
        (
            "server.address",
            Box::new(|c| c.server.address = "host:99999".into()),
        ),
        (
            "server.token_env",
            Box::new(|c| c.server.token_env = "secret-token-value".into()),
        ),
        (
            "mapping.voxel_size_m",
            Box::new(|c| c.mapping.voxel_size_m = 0.0),
        ),
        (
            "mapping.truncation_m",
            Box::new(|c| c.mapping.truncation_m = 0.01),
        ),
        (
            "mapping.max_depth_m",
            Box::new(|c| c.mapping.max_depth_m = 0.05),
        ),
        ("pose.buffer_len", Box::new(|c| c.pose.buffer_len = 1)),
        ("pose.max_gap_s", Box::new(|c| c.pose.max_gap_s = 0.0)),
        (
            "extrinsics.servo_from_camera",
            Box::new(|c| c.extrinsics.servo_from_camera.xyz_m[0] = f64::NAN),
        ),
        (
            "scan.mode",
            Box::new(|c| c.scan.mode = Some(ScanMode::Servo)),
        ),
        (
            "servo.min_angle_rad",
            Box::new(|c| {
                c.servo.enabled = true;
                c.servo.min_angle_rad = 0.0;
                c.servo.max_angle_rad = 3.2;
            }),
        ),
        (
            "servo.rate_radps",
            Box::new(|c| {
                c.servo.enabled = true;
                c.servo.rate_radps = 0.0;
            }),
        ),
        (
            "geofence",
            Box::new(|c| c.geofence = Some(GeofenceConfig::default())),
        ),
        (
            "geofence",
            Box::new(|c| {
                c.geofence = Some(GeofenceConfig {
                    box_min_m: Some([1.0, 1.0]),
                    box_max_m: Some([0.0, 2.0]),
                    ..GeofenceConfig::default()
                });
            }),
        ),
        (
            "motion.d_max_m",
            Box::new(|c| c.motion.d_max_m = Some(-3.0)),
        ),
        (
            "motion.robot_radius_m",
            Box::new(|c| c.motion.robot_radius_m = f64::NAN),
        ),
        (
            "motion.flight_height_m",
            Box::new(|c| {
                c.robot.kind = VehicleKind::Drone;
                c.geofence = Some(GeofenceConfig {
                    box_min_m: Some([-1.0, -1.0]),
                    box_max_m: Some([1.0, 1.0]),
                    polygon_m: None,
                    max_altitude_m: Some(1.0),
                });
            }),
        ),
        (
            "safety.link_timeout_s",
            Box::new(|c| c.safety.link_timeout_s = 1.5),
        ),
        (
            "safety.link_land_after_s",
            Box::new(|c| c.safety.link_land_after_s = 0.2),
        ),
        (
            "safety.battery_low_percent",
            Box::new(|c| c.safety.battery_low_percent = 50.0),
        ),
        (
            "safety.battery_warn_percent",
            Box::new(|c| c.safety.battery_warn_percent = 120.0),
        ),
        (
            "motion.robot_height_m",
            Box::new(|c| c.motion.robot_height_m = 0.05),
        ),
        (
            "topo.merge_radius_m",
            Box::new(|c| c.topo.merge_radius_m = 0.0),
        ),
        (
            "keyframes.heading_bin_rad",
            Box::new(|c| c.keyframes.heading_bin_rad = -1.0),
        ),
        (
            "recording.dir",
            Box::new(|c| c.recording.dir = PathBuf::new()),
        ),
        (
            "recording.quota_mib",
            Box::new(|c| c.recording.quota_mib = 0),
        ),
    ];
    for (field, change) in cases {
        let mut c = minimal();
        change(&mut c);
        let e = errors(&c);
        assert!(
            e.names(field),
            "expected an error naming {field}, got:\n{e}"
        );
    }
}

#[test]
fn all_problems_are_reported_at_once() {
    let mut c = minimal();
    c.robot.id = String::new();
    c.mapping.voxel_size_m = -1.0;
    c.recording.quota_mib = 0;
    let e = errors(&c);
    assert_eq!(e.0.len(), 3, "{e}");
    let text = Error::Invalid {
        origin: "x.toml".into(),
        errors: e,
    }
    .to_string();
    assert!(
        text.contains("robot.id")
            && text.contains("mapping.voxel_size_m")
            && text.contains("recording.quota_mib"),
        "{text}"
    );
}

#[test]
fn mavlink_urls_parse_into_links() {
    assert_eq!(
        MavlinkLink::parse("udp:127.0.0.1:14540")
            .unwrap()
            .to_mavlink_address(),
        "udpin:127.0.0.1:14540"
    );
    assert_eq!(
        MavlinkLink::parse("tcp:127.0.0.1:5760").unwrap(),
        MavlinkLink::TcpOut("127.0.0.1:5760".parse().unwrap())
    );
    assert_eq!(
        MavlinkLink::parse("serial:/dev/ttyS1:921600").unwrap(),
        MavlinkLink::Serial {
            device: "/dev/ttyS1".into(),
            baud: 921_600
        }
    );
    assert_eq!(
        MavlinkLink::parse("serial:/dev/ttyS1:921600")
            .unwrap()
            .to_mavlink_address(),
        "serial:/dev/ttyS1:921600"
    );
    assert!(MavlinkLink::parse("serial:/dev/ttyS1:0").is_err());
    assert!(MavlinkLink::parse("udpout:[::1]:14550").is_ok());
}

#[test]
fn the_token_comes_from_the_named_environment_variable() {
    let mut c = minimal();
    // A variable name no one sets; PATH is set in every test environment.
    c.server.token_env = "GTA_TEST_TOKEN_THAT_IS_NOT_SET_5B1F".into();
    let err = c.server.token().unwrap_err();
    assert!(
        err.to_string()
            .contains("GTA_TEST_TOKEN_THAT_IS_NOT_SET_5B1F"),
        "{err}"
    );
    c.server.token_env = "PATH".into();
    assert!(!c.server.token().unwrap().is_empty());
    // The file has no field for the token itself.
    let err = Config::from_toml_str(&format!("{MINIMAL}[server]\ntoken = \"abc\"\n")).unwrap_err();
    assert!(err.to_string().contains("token"), "{err}");
}

#[test]
fn the_toml_written_for_the_recording_reads_back_the_same() {
    for name in ["sim-drone.toml", "sim-rover.toml"] {
        let c = Config::load(&example(name)).unwrap();
        let text = c.to_toml().unwrap();
        assert_eq!(Config::from_toml_str(&text).unwrap(), c, "{name}:\n{text}");
    }
}

#[test]
fn servo_scan_angles_are_checked_modulo_a_turn() {
    let servo = |min: f64, max: f64| Servo {
        enabled: true,
        min_angle_rad: min,
        max_angle_rad: max,
        ..Servo::default()
    };
    assert_eq!(
        servo(-std::f64::consts::PI, std::f64::consts::PI).missing_scan_angle(),
        None
    );
    // 0..270°: all four.
    assert_eq!(servo(0.0, 4.72).missing_scan_angle(), None);
    // −90°..+90° misses 180°.
    let missing = servo(-1.6, 1.6).missing_scan_angle().unwrap();
    assert!((missing - std::f64::consts::PI).abs() < 1e-12);
}
