//! The drone's ROS 2 side over real DDS (ros2-client, loopback only): `gta-sim serve --vehicle
//! drone --camera 320x240@15` publishes `/clock`, `/tf` `base_link` → the camera's optical frame
//! and the realsense-ros-named camera topics (`rgb8` colour, `16UC1` aligned depth,
//! `CameraInfo`), all stamped with simulation time, beside its `MAVLink` link.
//!
//! Test-private DDS domains: 1 and 232 (no other test uses them; 0 is every tool's default).

#![allow(
    clippy::unwrap_used,
    reason = "test helpers: a failure there is the test failing"
)]

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use gta_sim::ros2::msgs::{CameraInfo, Clock, Image, TfMessage};
use gta_sim::ros2::node::{self, loopback_context, reliable_qos, sensor_qos, topics};
use gta_sim::vehicle::drone;
use ros2_client::{NodeName, NodeOptions, Subscription};

fn latest<T: serde::de::DeserializeOwned + 'static>(sub: &Subscription<T>, into: &mut Vec<T>) {
    while let Ok(Some((m, _))) = sub.take() {
        into.push(m);
    }
}

#[test]
fn the_drone_publishes_clock_tf_and_its_camera_over_ros2() {
    let domain: u16 = if std::process::id().is_multiple_of(2) {
        1
    } else {
        232
    };
    let mut sim = Command::new(env!("CARGO_BIN_EXE_gta-sim"))
        .args(["serve", "--scene", "3", "--vehicle", "drone"])
        .args(["--mavlink-listen", "udp:127.0.0.1:0"])
        .args(["--mavlink", "udp:127.0.0.1:9"])
        .args(["--ros-domain", &domain.to_string()])
        .args([
            "--camera",
            "320x240@15",
            "--speed",
            "1",
            "--duration-s",
            "60",
        ])
        .stdout(Stdio::null())
        .spawn()
        .expect("starting gta-sim serve");
    let ctx = loopback_context(domain).unwrap();
    let mut n = ctx
        .new_node(
            NodeName::new("/", "gta_test_drone_camera").unwrap(),
            NodeOptions::new().enable_rosout(false),
        )
        .unwrap();
    let reliable = reliable_qos(50);
    let sensor = sensor_qos();
    let clock: Subscription<Clock> =
        node::subscription(&mut n, topics::CLOCK, ("rosgraph_msgs", "Clock"), &reliable).unwrap();
    let tf: Subscription<TfMessage> =
        node::subscription(&mut n, topics::TF, ("tf2_msgs", "TFMessage"), &reliable).unwrap();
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

    let (mut clocks, mut tfs, mut colors, mut depths, mut infos) =
        (vec![], vec![], vec![], vec![], vec![]);
    #[allow(clippy::disallowed_methods, reason = "a test's wall-clock timeout")]
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(30) {
        latest(&clock, &mut clocks);
        latest(&tf, &mut tfs);
        latest(&color, &mut colors);
        latest(&depth, &mut depths);
        latest(&info, &mut infos);
        if colors.len() >= 3
            && depths.len() >= 3
            && infos.len() >= 3
            && clocks.len() > 50
            && !tfs.is_empty()
        {
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    // Loopback only: every endpoint the simulator announced is at 127.0.0.1, none multicast.
    let writers = ctx.domain_participant().discovered_writers();
    assert!(
        writers
            .iter()
            .any(|w| w.publication_topic_data.topic_name == "rt/clock"),
        "the simulator's /clock writer was not discovered"
    );
    for w in &writers {
        let proxy = &w.writer_proxy;
        for loc in &proxy.unicast_locator_list {
            let text = format!("{loc:?}");
            assert!(
                text.contains("127.0.0.1"),
                "{} announced at {text}",
                w.publication_topic_data.topic_name
            );
        }
        assert!(proxy.multicast_locator_list.is_empty());
    }
    let _ = sim.kill();
    let _ = sim.wait();

    // /clock: 100 Hz of simulation time, rising.
    assert!(clocks.len() > 50, "{} clock messages", clocks.len());
    for w in clocks.windows(2) {
        assert!(w[1].clock.to_ns() > w[0].clock.to_ns());
    }
    assert!(clocks.iter().all(|c| c.clock.to_ns() % 10_000_000 == 0));
    // /tf: base_link → the optical frame, where the MJCF puts the camera, looking forward and
    // down by the camera's pitch (optical z along body x tilted down).
    let tf = tfs.last().expect("no tf");
    assert_eq!(tf.transforms.len(), 1);
    let cam = &tf.transforms[0];
    assert_eq!(
        (cam.header.frame_id.as_str(), cam.child_frame_id.as_str()),
        ("base_link", "camera_color_optical_frame")
    );
    assert_eq!(cam.header.stamp.to_ns() % 100_000_000, 0);
    let t = cam.transform.translation;
    let [cx, cy, cz] = drone::CAMERA_POS;
    assert!(
        (t.x - cx).abs() < 1e-6 && (t.y - cy).abs() < 1e-6 && (t.z - cz).abs() < 1e-6,
        "{t:?}"
    );
    let q = cam.transform.rotation;
    let r =
        nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q.w, q.x, q.y, q.z));
    let forward = r * nalgebra::Vector3::z();
    let (sp, cp) = drone::CAMERA_PITCH_DOWN_RAD.sin_cos();
    assert!(
        (forward - nalgebra::Vector3::new(cp, 0.0, -sp)).norm() < 1e-3,
        "{forward:?}"
    );
    // Camera: realsense-ros encodings and sizes, sim-time stamps on the 15 Hz grid.
    let c = colors.last().expect("no colour image");
    assert_eq!(
        (c.encoding.as_str(), c.width, c.height, c.step),
        ("rgb8", 320, 240, 960)
    );
    assert_eq!(c.data.0.len(), 320 * 240 * 3);
    assert_eq!(c.header.frame_id, "camera_color_optical_frame");
    let period_ns = 1_000_000_000.0 / 15.0;
    for img in colors.iter().chain(&depths) {
        let ns = img.header.stamp.to_ns();
        let k = (ns as f64 / period_ns).round();
        // On the frame grid to within one 2 ms physics step.
        assert!((ns as f64 - k * period_ns).abs() <= 2e6, "stamp {ns}");
    }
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
    assert!(i.k[0] > 100.0 && i.k[8] == 1.0, "{i:?}");
    // The images' stamps are simulation time: within what /clock has shown.
    let last_clock = clocks.last().unwrap().clock.to_ns();
    assert!(c.header.stamp.to_ns() <= last_clock + 100_000_000);
    assert!(
        colors
            .iter()
            .any(|c| depths.iter().any(|d| d.header.stamp == c.header.stamp)),
        "colour and depth frames share stamps"
    );
}
