//! The recorder's MCAP read by a third-party reader: the Python `mcap` package (PyPI
//! `mcap==1.6.0`, installed by `.ci/run`) through `tests/py/read_mcap.py`, which lists the
//! channels, schemas and metadata and decodes the images as their channels declare. The test
//! fails with a clear message if Python or the package is missing.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    reason = "test code: a failed unwrap is a failed test"
)]

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use gta_onboard::config::Config;
use gta_onboard::mapping::{CameraIntrinsics, TsdfIntegrator};
use gta_onboard::record::{Channel, LogLevel, Recorder, RecorderOptions, hex};
use gta_onboard::ros2::capture::{CapturedFrame, DepthData};
use gta_proto::map::VoxelMap;
use gta_proto::wire::{self, Timestamp};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use serde_json::Value;

const W: u32 = 64;
const H: u32 = 48;
const T0: i64 = 1_765_000_000_000_000_000;

/// A camera 1.2 m up looking along +x (optical z) at a wall 2 m away.
fn camera() -> Isometry3<f64> {
    let fwd = Vector3::x();
    let right = fwd.cross(&Vector3::z());
    let down = fwd.cross(&right);
    let rot = nalgebra::Rotation3::from_basis_unchecked(&[right, down, fwd]);
    Isometry3::from_parts(
        Translation3::new(0.0, 0.0, 1.2),
        UnitQuaternion::from_rotation_matrix(&rot),
    )
}

fn frame(i: i64) -> CapturedFrame {
    let k = CameraIntrinsics {
        width: W,
        height: H,
        fx: 40.0,
        fy: 40.0,
        cx: 31.5,
        cy: 23.5,
    };
    let n = k.pixel_count();
    let mut color = Vec::with_capacity(3 * n);
    for p in 0..n {
        let (u, v) = (p % W as usize, p / W as usize);
        #[allow(clippy::cast_possible_truncation)]
        color.extend_from_slice(&[(4 * u) as u8, (5 * v) as u8, 77]);
    }
    CapturedFrame {
        stamp: Timestamp::from_ns(T0 + i * 66_666_667),
        frame_id: "camera_color_optical_frame".to_owned(),
        intrinsics: k,
        depth: DepthData::Millimetres(vec![2000; n]),
        color,
    }
}

#[test]
fn python_mcap_reads_the_recording() {
    let dir = std::env::temp_dir().join(format!("gta-mcap-python-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let config =
        Config::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("config/sim-drone.toml")).unwrap();
    let mut options = RecorderOptions::from_config(&config.recording);
    options.dir.clone_from(&dir);
    options.min_free_bytes = 0;
    options.map_points_period = Duration::ZERO;
    let toml = config.to_toml().unwrap();
    let mut rec =
        Recorder::with_options(options, &config.robot.id, &toml, Timestamp::from_ns(T0)).unwrap();
    let mut map = VoxelMap::new(config.mapping.map_params().unwrap());
    let mut integrator = TsdfIntegrator::new(config.mapping.integrator_config()).unwrap();
    let cam = camera();
    for i in 0..3 {
        let f = frame(i);
        integrator.integrate(&mut map, &f.depth_frame(cam)).unwrap();
        assert!(rec.record_frame(&f, Some(&cam)));
        assert!(rec.record_pose(f.stamp, &Isometry3::translation(0.0, 0.0, 1.2), Some(&cam)));
        assert!(rec.record_map(f.stamp, &map));
    }
    let now = Timestamp::from_ns(T0 + 1_000_000_000);
    rec.record_alert(
        now,
        &wire::Alert {
            text: "hold".to_owned(),
            ..Default::default()
        },
    );
    rec.record_ack(now, &wire::CommandAck::default());
    rec.record_log(now, LogLevel::Warn, "gta", "a warning");
    let fin = rec.finish(now, &map).unwrap();

    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/py/read_mcap.py");
    let out = Command::new("python3")
        .arg(&script)
        .arg(&fin.path)
        .output()
        .unwrap_or_else(|e| panic!("python3 is needed for this test: {e}"));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.code() != Some(2),
        "the Python mcap package is missing (python3 -m pip install --break-system-packages mcap==1.6.0): {stderr}"
    );
    assert!(out.status.success(), "read_mcap.py failed: {stderr}");
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();

    // Every channel with its schema name and encodings.
    for c in Channel::ALL {
        let got = &v["channels"][c.topic()];
        assert_eq!(got[0], c.schema_name(), "{}", c.topic());
        assert_eq!(got[1], c.schema_encoding(), "{}", c.topic());
        assert_eq!(got[2], c.message_encoding(), "{}", c.topic());
    }
    let counts = &v["counts"];
    assert_eq!(counts["/camera/color/image_raw"], 3);
    assert_eq!(counts["/camera/aligned_depth_to_color/image_raw"], 3);
    assert_eq!(counts["/camera/color/camera_info"], 3);
    assert_eq!(counts["/tf"], 3);
    assert_eq!(counts["/gta/mapping/integrated"], 3);
    assert_eq!(counts["/gta/map/points"], 3);
    assert_eq!(counts["/gta/alert"], 1);
    assert_eq!(counts["/gta/command_ack"], 1);
    assert_eq!(counts["/rosout"], 1);

    // The images decode as declared, with the values written.
    let color = &v["images"]["/camera/color/image_raw"];
    assert_eq!(color["encoding"], "rgb8");
    assert_eq!(
        (color["width"].as_u64(), color["height"].as_u64()),
        (Some(64), Some(48))
    );
    assert_eq!(color["sample"], serde_json::json!([0, 0, 77]));
    assert_eq!(color["stamp"].as_i64(), Some(T0));
    assert_eq!(color["log_time"].as_i64(), Some(T0));
    assert_eq!(color["frame_id"], "camera_color_optical_frame");
    let depth = &v["images"]["/camera/aligned_depth_to_color/image_raw"];
    assert_eq!(depth["encoding"], "16UC1");
    assert_eq!(depth["sample"], serde_json::json!([2000]));

    // The map cloud: x, y, z, rgb, with points on the wall 2 m ahead (world x ≈ 2).
    let pc = &v["pointcloud"];
    assert!(pc["points"].as_u64().unwrap() > 100, "{pc}");
    let names: Vec<&str> = pc["fields"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f[0].as_str().unwrap())
        .collect();
    assert_eq!(names, ["x", "y", "z", "rgb"]);
    let x = pc["first"][0].as_f64().unwrap();
    assert!((x - 2.0).abs() < 0.1, "{pc}");

    // Metadata: the config and the final hash.
    let meta = &v["metadata"];
    assert_eq!(meta["gta.recording"]["config_toml"], toml.as_str());
    assert_eq!(meta["gta.recording"]["robot_id"], "sim-drone");
    assert_eq!(
        meta["gta.final"]["content_hash"],
        hex(&map.content_hash()).as_str()
    );
    let _ = std::fs::remove_dir_all(&dir);
}
