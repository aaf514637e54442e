//! The ROS 2 camera over real DDS (ros2-client/RustDDS on 127.0.0.1, a test-private domain): a
//! publisher in this process plays the camera driver with tiny images; the capture thread
//! pairs them, counts a bad image, a stale frame and an out-of-order frame as drops, and its
//! bounded channel drops the oldest frames when nobody reads.

#![allow(
    clippy::unwrap_used,
    reason = "test helpers: a failure there is the test failing"
)]

use std::sync::Arc;
use std::time::{Duration, Instant};

use gta_onboard::hal::ManualClock;
use gta_onboard::ros2::capture::{self, CameraTopics, CaptureParams, CaptureStats, DepthData};
use gta_onboard::ros2::{Ros2Camera, node};
use gta_proto::ros::msgs::{Bytes, CameraInfo, Header, Image};
use gta_proto::ros::node::{loopback_context, publisher, sensor_qos};
use gta_proto::wire::Timestamp;
use ros2_client::Publisher;

const W: u32 = 8;
const H: u32 = 6;

/// Outside the ranges gta-sim's ROS 2 tests and the rover tests use.
fn domain() -> u16 {
    98 + (std::process::id() % 2) as u16
}

struct Driver {
    color: Publisher<Image>,
    depth: Publisher<Image>,
    info: Publisher<CameraInfo>,
}

fn ms(t: i64) -> i64 {
    t * 1_000_000
}

impl Driver {
    fn info(&self) {
        self.info
            .publish(CameraInfo {
                header: Header::new(0, "cam"),
                height: H,
                width: W,
                distortion_model: "plumb_bob".into(),
                k: [4.0, 0.0, 3.5, 0.0, 4.0, 2.5, 0.0, 0.0, 1.0],
                ..CameraInfo::default()
            })
            .unwrap();
    }

    fn pair(&self, stamp_ns: i64, depth_width: u32) {
        self.depth
            .publish(Image {
                header: Header::new(stamp_ns, "cam"),
                height: H,
                width: depth_width,
                encoding: "16UC1".into(),
                is_bigendian: 0,
                step: depth_width * 2,
                data: Bytes(
                    (0..depth_width * H)
                        .flat_map(|_| 1500u16.to_le_bytes())
                        .collect(),
                ),
            })
            .unwrap();
        self.color
            .publish(Image {
                header: Header::new(stamp_ns, "cam"),
                height: H,
                width: W,
                encoding: "rgb8".into(),
                is_bigendian: 0,
                step: W * 3,
                data: Bytes(vec![200; (W * H * 3) as usize]),
            })
            .unwrap();
    }
}

fn wait_for(
    what: &str,
    frames: &capture::FrameReceiver,
    mut done: impl FnMut(&CaptureStats) -> bool,
    mut retry: impl FnMut(),
) -> CaptureStats {
    #[allow(clippy::disallowed_methods, reason = "a test's wall-clock timeout")]
    let t0 = Instant::now();
    loop {
        let s = frames.stats();
        if done(&s) {
            return s;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "timed out waiting for {what}: {s:?}"
        );
        retry();
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn ros2_capture_counts_bad_stale_and_out_of_order_frames_and_its_channel_drops_the_oldest() {
    let d = domain();
    let pub_ctx = loopback_context(d).unwrap();
    let mut pub_node = node(&pub_ctx, "gta_test_camera_driver").unwrap();
    let topics = CameraTopics {
        color: "/test/color".into(),
        depth: "/test/depth".into(),
        info: "/test/info".into(),
    };
    let qos = sensor_qos();
    let driver = Driver {
        color: publisher(&mut pub_node, &topics.color, ("sensor_msgs", "Image"), &qos).unwrap(),
        depth: publisher(&mut pub_node, &topics.depth, ("sensor_msgs", "Image"), &qos).unwrap(),
        info: publisher(
            &mut pub_node,
            &topics.info,
            ("sensor_msgs", "CameraInfo"),
            &qos,
        )
        .unwrap(),
    };
    let sub_ctx = loopback_context(d).unwrap();
    let mut sub_node = node(&sub_ctx, "gta_test_capture").unwrap();
    let camera = Ros2Camera::new(&mut sub_node, &topics, CaptureParams::default()).unwrap();
    // Arrival times: 10 s on the camera's clock.
    let clock = ManualClock::new(Timestamp::from_ns(ms(10_000)));
    let (frames, thread) = capture::spawn(
        move || camera,
        Arc::new(clock.clone()),
        2,
        Duration::from_millis(2),
    )
    .unwrap();

    // Discovery: until a first frame goes through.
    let mut stamp = ms(9_000);
    let s = wait_for(
        "a first frame",
        &frames,
        |s| s.delivered >= 1,
        || {
            stamp += ms(10);
            driver.info();
            driver.pair(stamp, W);
        },
    );
    let first = frames.recv_timeout(Duration::from_secs(1)).unwrap();
    assert_eq!(first.intrinsics.width, W);
    assert_eq!(
        first.depth,
        DepthData::Millimetres(vec![1500; (W * H) as usize])
    );
    assert_eq!(first.color.len(), (W * H * 3) as usize);
    let consumed = 1 + u64::from(frames.try_recv().is_some());

    // A depth image whose size does not match the CameraInfo.
    let bad = s.bad_image;
    let s = wait_for(
        "a bad image",
        &frames,
        |s| s.bad_image > bad,
        || {
            stamp += ms(10);
            driver.pair(stamp, W + 1);
        },
    );
    assert!(s.bad_image > bad);

    // A frame 2 s old on arrival (limit 0.5 s).
    let old = s.too_old;
    wait_for(
        "a stale frame",
        &frames,
        |s| s.too_old > old,
        || {
            driver.pair(ms(8_000), W);
        },
    );

    // A frame older than the last delivered one (but young enough).
    let last = stamp + ms(500);
    stamp = last;
    let before = frames.stats().delivered;
    wait_for(
        "a newer frame",
        &frames,
        |s| s.delivered > before,
        || {
            stamp += ms(1);
            driver.pair(stamp, W);
        },
    );
    let ooo = frames.stats().out_of_order;
    wait_for(
        "an out-of-order frame",
        &frames,
        |s| s.out_of_order > ooo,
        || {
            driver.pair(last - ms(100), W);
        },
    );

    // Nobody reads: the channel keeps its newest 2 frames and counts the rest.
    for _ in 0..6 {
        stamp += ms(10);
        driver.pair(stamp, W);
        std::thread::sleep(Duration::from_millis(20));
    }
    let s = wait_for("the overflow", &frames, |s| s.queue_overflow >= 3, || {});
    let mut held = 0;
    let mut newest = 0;
    while let Some(f) = frames.try_recv() {
        held += 1;
        newest = f.stamp.ns;
    }
    let s2 = frames.stats();
    assert_eq!(held, 2, "{s:?}");
    assert_eq!(s2.delivered, consumed + s2.queue_overflow + held, "{s2:?}");
    assert!(
        newest <= stamp && newest > stamp - ms(60),
        "{newest} vs {stamp}"
    );
    assert!(thread.stop());
}
