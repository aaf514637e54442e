//! Interop with a non-Rust DDS: Eclipse Cyclone DDS from `PyPI` (`cyclonedds`, the Python
//! binding) subscribes to the simulated rover's `/odom` (`sim/tests/py/odom_cyclone.py`) while
//! this test drives the rover with `/cmd_vel` over ros2-client; the samples Cyclone decodes must be
//! the rover's: frames, rising sim-time stamps, and the motion commanded. Loopback only, a
//! test-private domain.

#![allow(
    clippy::unwrap_used,
    reason = "test helpers: a failure there is the test failing"
)]

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::Duration;

use gta_sim::ros2::msgs::Twist;
use gta_sim::ros2::node::{self, loopback_context, reliable_qos, topics};
use ros2_client::{NodeName, NodeOptions};

#[test]
fn cyclone_dds_python_peer_receives_odom() {
    let domain = 100 + (std::process::id() % 30) as u16 * 4 + 3;
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/py/odom_cyclone.py");
    let check = Command::new("python3")
        .args(["-c", "import cyclonedds.domain"])
        .status()
        .expect("python3 is needed for the Cyclone DDS interop test");
    assert!(
        check.success(),
        "the Cyclone DDS peer is missing: python3 -m pip install --break-system-packages cyclonedds==11.0.1"
    );
    let mut sim = Command::new(env!("CARGO_BIN_EXE_gta-sim"))
        .args([
            "serve",
            "--scene",
            "3",
            "--vehicle",
            "rover",
            "--camera",
            "off",
        ])
        .args(["--ros-domain", &domain.to_string(), "--speed", "1"])
        .args(["--duration-s", "60"])
        .stdout(Stdio::null())
        .spawn()
        .expect("starting gta-sim serve");
    let ctx = loopback_context(domain).unwrap();
    let mut n = ctx
        .new_node(
            NodeName::new("/", "gta_test_teleop").unwrap(),
            NodeOptions::new().enable_rosout(false),
        )
        .unwrap();
    let cmd_vel = node::publisher::<Twist>(
        &mut n,
        topics::CMD_VEL,
        ("geometry_msgs", "Twist"),
        &reliable_qos(10),
    )
    .unwrap();
    let mut peer = Command::new("python3")
        .args([script, &domain.to_string(), "150", "30"])
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let stdout = peer.stdout.take().unwrap();
    let reader = std::thread::spawn(move || {
        BufReader::new(stdout)
            .lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(&l.unwrap()).unwrap())
            .collect::<Vec<_>>()
    });
    // Drive forward at 0.2 m/s until the peer has what it wants.
    let mut forward = Twist::default();
    forward.linear.x = 0.2;
    let status = loop {
        let _ = cmd_vel.publish(forward);
        if let Some(status) = peer.try_wait().unwrap() {
            break status;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let samples = reader.join().unwrap();
    let _ = sim.kill();
    let _ = sim.wait();
    assert!(
        status.success(),
        "the Cyclone peer got {} /odom samples, not 150 (exit {status})",
        samples.len()
    );
    let mut last_stamp = -1;
    for s in &samples {
        assert_eq!(s["frame_id"], "odom");
        assert_eq!(s["child_frame_id"], "base_link");
        let stamp = s["stamp_ns"].as_i64().unwrap();
        assert!(
            stamp > last_stamp,
            "stamps must rise: {stamp} after {last_stamp}"
        );
        assert_eq!(
            stamp % 20_000_000,
            0,
            "odom is published at 50 Hz of sim time"
        );
        last_stamp = stamp;
        let q: Vec<f64> = (0..4)
            .map(|i| s["orientation"][i].as_f64().unwrap())
            .collect();
        let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!((norm - 1.0).abs() < 1e-6, "{s}");
    }
    // 150 samples at 50 Hz: 3 s of odometry, the rover driving for most of it.
    let last = samples.last().unwrap();
    let x = last["position"][0].as_f64().unwrap();
    assert!(x > 0.2, "the rover moved {x} m in odom: {last}");
    assert!(
        (last["linear_x"].as_f64().unwrap() - 0.2).abs() < 0.02,
        "{last}"
    );
    assert!(last["position"][1].as_f64().unwrap().abs() < 0.05, "{last}");
}
