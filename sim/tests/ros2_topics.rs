//! The rover's topics over real DDS (ros2-client, loopback only, a test-private domain):
//! `/clock`, `/tf`, `/servo/state` answering `/servo/command`, and the realsense-ros-named camera
//! topics (`rgb8` colour, `16UC1` aligned depth, `CameraInfo`), all stamped with simulation time;
//! every endpoint the simulator announces is on 127.0.0.1 only.

#![allow(
    clippy::unwrap_used,
    reason = "test helpers: a failure there is the test failing"
)]

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use gta_sim::ros2::msgs::{CameraInfo, Clock, Float64, Image, JointState, TfMessage};
use gta_sim::ros2::node::{self, loopback_context, reliable_qos, sensor_qos, topics};
use gta_sim::vehicle::rover;
use ros2_client::{NodeName, NodeOptions, Subscription};

fn latest<T: serde::de::DeserializeOwned + 'static>(sub: &Subscription<T>, into: &mut Vec<T>) {
    while let Ok(Some((m, _))) = sub.take() {
        into.push(m);
    }
}

#[test]
fn ros2_clock_tf_servo_and_camera_topics() {
    let domain = 10 + (std::process::id() % 80) as u16;
    let mut sim = Command::new(env!("CARGO_BIN_EXE_gta-sim"))
        .args(["serve", "--scene", "3", "--vehicle", "rover"])
        .args([
            "--camera",
            "320x240@10",
            "--speed",
            "1",
            "--duration-s",
            "60",
        ])
        // The domain from the environment, as ROS 2 tools take it (the other tests pass
        // --ros-domain).
        .env("ROS_DOMAIN_ID", domain.to_string())
        .stdout(Stdio::null())
        .spawn()
        .expect("starting gta-sim serve");
    let ctx = loopback_context(domain).unwrap();
    let mut n = ctx
        .new_node(
            NodeName::new("/", "gta_test_topics").unwrap(),
            NodeOptions::new().enable_rosout(false),
        )
        .unwrap();
    let reliable = reliable_qos(50);
    let sensor = sensor_qos();
    let clock: Subscription<Clock> =
        node::subscription(&mut n, topics::CLOCK, ("rosgraph_msgs", "Clock"), &reliable).unwrap();
    let tf: Subscription<TfMessage> =
        node::subscription(&mut n, topics::TF, ("tf2_msgs", "TFMessage"), &reliable).unwrap();
    let servo: Subscription<JointState> = node::subscription(
        &mut n,
        topics::SERVO_STATE,
        ("sensor_msgs", "JointState"),
        &reliable,
    )
    .unwrap();
    let color: Subscription<Image> =
        node::subscription(&mut n, topics::COLOR, ("sensor_msgs", "Image"), &sensor).unwrap();
    let depth: Subscription<Image> =
        node::subscription(&mut n, topics::DEPTH, ("sensor_msgs", "Image"), &sensor).unwrap();
    let info: Subscription<CameraInfo> = node::subscription(
        &mut n,
        topics::CAMERA_INFO,
        ("sensor_msgs", "CameraInfo"),
        &sensor,
    )
    .unwrap();
    let command = node::publisher::<Float64>(
        &mut n,
        topics::SERVO_COMMAND,
        ("std_msgs", "Float64"),
        &reliable,
    )
    .unwrap();

    let (mut clocks, mut tfs, mut servos, mut colors, mut depths, mut infos) =
        (vec![], vec![], vec![], vec![], vec![], vec![]);
    #[allow(clippy::disallowed_methods, reason = "a test's wall-clock timeout")]
    let t0 = Instant::now();
    let mut commanded = false;
    while t0.elapsed() < Duration::from_secs(30) {
        latest(&clock, &mut clocks);
        latest(&tf, &mut tfs);
        latest(&servo, &mut servos);
        latest(&color, &mut colors);
        latest(&depth, &mut depths);
        latest(&info, &mut infos);
        if !commanded && !servos.is_empty() {
            command.publish(Float64 { data: 1.0 }).unwrap();
            commanded = true;
        }
        let turned = servos
            .last()
            .is_some_and(|s: &JointState| (s.position[0] - 1.0).abs() < 0.02);
        if turned && colors.len() >= 3 && depths.len() >= 3 && infos.len() >= 3 && clocks.len() > 50
        {
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    // Loopback only: every endpoint the simulator announced is reachable at 127.0.0.1 and
    // nowhere else, and none announces multicast.
    let writers = ctx.domain_participant().discovered_writers();
    assert!(
        writers
            .iter()
            .any(|w| w.publication_topic_data.topic_name == "rt/odom"),
        "the simulator's /odom writer was not discovered"
    );
    for w in &writers {
        let proxy = &w.writer_proxy;
        assert!(!proxy.unicast_locator_list.is_empty());
        for loc in &proxy.unicast_locator_list {
            let text = format!("{loc:?}");
            assert!(
                text.contains("127.0.0.1"),
                "{} announced at {text}",
                w.publication_topic_data.topic_name
            );
        }
        assert!(
            proxy.multicast_locator_list.is_empty(),
            "{:?}",
            proxy.multicast_locator_list
        );
    }
    let _ = sim.kill();
    let _ = sim.wait();

    // /clock: 100 Hz of simulation time, rising.
    assert!(clocks.len() > 50, "{} clock messages", clocks.len());
    for w in clocks.windows(2) {
        assert!(w[1].clock.to_ns() > w[0].clock.to_ns());
    }
    assert!(clocks.iter().all(|c| c.clock.to_ns() % 10_000_000 == 0));
    // The servo follows its command.
    let last = servos.last().expect("no servo state");
    assert_eq!(last.name, [rover::SERVO]);
    assert!((last.position[0] - 1.0).abs() < 0.02, "{last:?}");
    // /tf: odom → base_link and base_link → the camera's optical frame on the turned servo in
    // every message, and map → odom (the emulated localization, identity) in every fifth.
    let tf = tfs.last().expect("no tf");
    let find = |msg: &TfMessage, parent: &str, child: &str| {
        msg.transforms
            .iter()
            .find(|t| t.header.frame_id == parent && t.child_frame_id == child)
            .cloned()
    };
    assert!(find(tf, "odom", "base_link").is_some(), "{tf:?}");
    let localized: Vec<_> = tfs.iter().filter_map(|m| find(m, "map", "odom")).collect();
    assert!(
        !localized.is_empty() && localized.len() * 3 < tfs.len(),
        "map → odom in {} of {} /tf messages",
        localized.len(),
        tfs.len()
    );
    assert!(localized.iter().all(|t| t.transform.translation.x == 0.0
        && t.transform.translation.y == 0.0
        && t.transform.translation.z == 0.0));
    let cam = find(tf, "base_link", "camera_color_optical_frame").expect("no camera transform");
    let t = cam.transform.translation;
    // 0.03 m in front of the servo axis, turned 1 rad, 0.3 m up.
    assert!((t.x - 0.03 * 1f64.cos()).abs() < 0.005 && (t.y - 0.03 * 1f64.sin()).abs() < 0.005);
    assert!((t.z - rover::SERVO_POS[2]).abs() < 0.01, "{t:?}");
    // Camera: realsense-ros encodings and sizes, sim-time stamps on the 10 Hz schedule.
    let c = colors.last().expect("no colour image");
    assert_eq!(
        (c.encoding.as_str(), c.width, c.height, c.step),
        ("rgb8", 320, 240, 960)
    );
    assert_eq!(c.data.0.len(), 320 * 240 * 3);
    assert_eq!(c.header.frame_id, "camera_color_optical_frame");
    assert_eq!(c.header.stamp.to_ns() % 100_000_000, 0);
    let d = depths.last().expect("no depth image");
    assert_eq!(
        (d.encoding.as_str(), d.width, d.height, d.step),
        ("16UC1", 320, 240, 640)
    );
    let mm: Vec<u16> = d
        .data
        .0
        .chunks_exact(2)
        .map(|b| u16::from_le_bytes([b[0], b[1]]))
        .collect();
    let valid = mm.iter().filter(|&&v| v > 0).count();
    assert!(valid > mm.len() / 2, "{valid} of {} depth pixels", mm.len());
    assert!(mm.iter().all(|&v| v == 0 || (50..=20_000).contains(&v)));
    let i = infos.last().expect("no camera info");
    assert_eq!(
        (i.width, i.height, i.distortion_model.as_str()),
        (320, 240, "plumb_bob")
    );
    assert!(
        i.k[0] > 100.0 && (i.k[0] - i.k[4]).abs() < 1e-9 && i.k[8] == 1.0,
        "{i:?}"
    );
    assert!(
        colors
            .iter()
            .any(|c| depths.iter().any(|d| d.header.stamp == c.header.stamp)),
        "colour and depth frames share stamps"
    );
}
