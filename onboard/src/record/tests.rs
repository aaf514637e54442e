//! Tests of the recorder and replay: recordings of synthetic frames read back with the `mcap`
//! crate's reader, replayed, and the disk quota.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    reason = "test code: a failed unwrap is a failed test"
)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

use gta_proto::map::VoxelMap;
use gta_proto::ros::msgs::{CameraInfo, Image, TfMessage};
use gta_proto::wire::{self, Timestamp};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};

use super::replay::{ReplayOptions, replay};
use super::schemas::{self, Channel, Log, PointCloud2};
use super::{LogLevel, META_FINAL, META_RECORDING, Recorder, RecorderOptions, hex};
use crate::config::Config;
use crate::hal::ManualClock;
use crate::mapping::{CameraIntrinsics, TsdfIntegrator};
use crate::ros2::capture::{CapturedFrame, DepthData};

/// A fresh, empty directory under the target's temp dir.
pub(crate) fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("gta-record-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn config() -> Config {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/sim-drone.toml");
    Config::load(&path).unwrap()
}

fn options(dir: &Path) -> RecorderOptions {
    RecorderOptions {
        dir: dir.to_owned(),
        quota_bytes: 1 << 30,
        min_free_bytes: 0,
        queue_items: 1024,
        queue_bytes: 256 << 20,
        map_points_period: Duration::from_secs(1),
        compression_level: 1,
        quota_check_bytes: 1 << 20,
    }
}

const W: u32 = 80;
const H: u32 = 60;

fn intrinsics() -> CameraIntrinsics {
    CameraIntrinsics {
        width: W,
        height: H,
        fx: 48.0,
        fy: 48.0,
        cx: 39.5,
        cy: 29.5,
    }
}

/// A camera at `eye` looking horizontally at heading `yaw` (optical frame: x right, y down, z
/// forward; world z up).
fn camera(eye: [f64; 3], yaw: f64) -> Isometry3<f64> {
    let fwd = Vector3::new(yaw.cos(), yaw.sin(), 0.0);
    let right = fwd.cross(&Vector3::z()).normalize();
    let down = fwd.cross(&right);
    let rot = nalgebra::Rotation3::from_basis_unchecked(&[right, down, fwd]);
    Isometry3::from_parts(
        Translation3::from(Point3::from(eye).coords),
        UnitQuaternion::from_rotation_matrix(&rot),
    )
}

/// A frame of the inside of a 4 m × 4 m × 2.5 m box room centred on the origin, seen from
/// `pose`: depth in mm, colour by which wall was hit.
fn render(stamp_ns: i64, pose: &Isometry3<f64>) -> CapturedFrame {
    let k = intrinsics();
    let o = pose.translation.vector;
    let mut depth = vec![0u16; k.pixel_count()];
    let mut color = vec![0u8; 3 * k.pixel_count()];
    // planes n·p = c, seen from inside
    let planes = [
        (Vector3::x(), 2.0, [200, 40, 40]),
        (-Vector3::x(), 2.0, [40, 200, 40]),
        (Vector3::y(), 2.0, [40, 40, 200]),
        (-Vector3::y(), 2.0, [200, 200, 40]),
        (Vector3::z(), 2.5, [200, 200, 200]),
        (-Vector3::z(), 0.0, [90, 60, 30]),
    ];
    for v in 0..H {
        for u in 0..W {
            let ray_c = Vector3::new(
                (f64::from(u) - k.cx) / k.fx,
                (f64::from(v) - k.cy) / k.fy,
                1.0,
            );
            let ray_w = pose.rotation * ray_c;
            let mut best: Option<(f64, [u8; 3])> = None;
            for (n, c, rgb) in &planes {
                let denom = n.dot(&ray_w);
                if denom.abs() < 1e-9 {
                    continue;
                }
                let t = (c - n.dot(&o)) / denom;
                if t > 0.0 && best.is_none_or(|(b, _)| t < b) {
                    best = Some((t, *rgb));
                }
            }
            let i = (u + W * v) as usize;
            if let Some((t, rgb)) = best {
                // t is along ray_c, whose z is 1: t is the z-depth
                let mm = (t * 1000.0).round();
                if mm < 4000.0 {
                    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
                    {
                        depth[i] = mm as u16;
                    }
                    let stripe = u8::from((u / 8 + v / 8) % 2 == 0) * 40;
                    color[3 * i..3 * i + 3].copy_from_slice(&rgb.map(|x| x - stripe.min(x)));
                }
            }
        }
    }
    CapturedFrame {
        stamp: Timestamp::from_ns(stamp_ns),
        frame_id: "camera_color_optical_frame".to_owned(),
        intrinsics: k,
        depth: DepthData::Millimetres(depth),
        color,
    }
}

const START_NS: i64 = 1_765_000_000_000_000_000;
const FRAMES: usize = 8;

/// What [`write_recording`] produced.
struct Written {
    path: PathBuf,
    map: VoxelMap,
    integrated: usize,
}

/// Writes a recording of [`FRAMES`] frames (every third not integrated), their poses, map
/// clouds and one message of every other kind. `lie_about`: a frame index integrated into the
/// map but recorded as not integrated (so replay cannot reproduce the map).
fn write_recording(dir: &Path, lie_about: Option<usize>) -> Written {
    let config = config();
    let mut rec = Recorder::with_options(
        options(dir),
        &config.robot.id,
        &config.to_toml().unwrap(),
        Timestamp::from_ns(START_NS),
    )
    .unwrap();
    let mut integrator = TsdfIntegrator::new(config.mapping.integrator_config()).unwrap();
    let mut map = VoxelMap::new(config.mapping.map_params().unwrap());
    let mut integrated = 0;
    for i in 0..FRAMES {
        let stamp = START_NS + i64::try_from(i).unwrap() * 66_666_667;
        #[allow(clippy::cast_precision_loss)]
        let yaw = i as f64 * 0.7;
        let body = Isometry3::from_parts(
            Translation3::new(0.1 * yaw, 0.0, 1.2),
            UnitQuaternion::from_euler_angles(0.0, 0.0, yaw),
        );
        let cam = camera([0.1 * yaw, 0.0, 1.2], yaw);
        let frame = render(stamp, &cam);
        let integrate = i % 3 != 2;
        if integrate {
            integrator
                .integrate(&mut map, &frame.depth_frame(cam))
                .unwrap();
            integrated += 1;
        }
        let recorded_pose = (integrate && lie_about != Some(i)).then_some(&cam);
        assert!(rec.record_frame(&frame, recorded_pose));
        assert!(rec.record_pose(Timestamp::from_ns(stamp), &body, Some(&cam)));
        rec.record_map(Timestamp::from_ns(stamp), &map);
    }
    let now = Timestamp::from_ns(START_NS + 1_000_000_000);
    assert!(rec.record_map(now, &map), "a second has passed");
    let delta = map.snapshot().unwrap();
    assert!(rec.record_map_delta(
        now,
        &wire::MapDelta {
            delta_seq: 1,
            version: map.version(),
            block_count: u32::try_from(map.block_count()).unwrap(),
            payload: delta.bytes.clone(),
            content_hash: map.content_hash().to_vec(),
            full: true,
            ..Default::default()
        }
    ));
    assert!(rec.record_keyframe(
        now,
        &wire::Keyframe {
            keyframe_id: 1,
            color_jpeg: vec![0xff, 0xd8, 0xff, 0xd9],
            ..Default::default()
        }
    ));
    assert!(rec.record_topo_graph(now, &wire::TopoGraph::default()));
    assert!(rec.record_command(
        now,
        &wire::Downlink {
            msg_seq: 3,
            ..Default::default()
        }
    ));
    assert!(rec.record_ack(
        now,
        &wire::CommandAck {
            command_id: 3,
            accepted: true,
            ..Default::default()
        }
    ));
    assert!(rec.record_alert(
        now,
        &wire::Alert {
            text: "hold: link lost".to_owned(),
            ..Default::default()
        }
    ));
    assert!(rec.record_state(now, &wire::State::default()));
    assert!(rec.record_log(now, LogLevel::Warn, "gta.safety", "link lost: holding"));
    let path = rec.path().to_owned();
    let finished = rec.finish(now, &map).unwrap();
    assert_eq!(finished.stats.dropped, 0);
    assert_eq!(finished.content_hash, hex(&map.content_hash()));
    Written {
        path,
        map,
        integrated,
    }
}

/// Message counts per topic, the channels (topic → schema name, schema encoding, message
/// encoding) and the metadata records of a recording, read with the `mcap` crate.
type Channels = BTreeMap<String, (String, String, String)>;
type Metadata = BTreeMap<String, BTreeMap<String, String>>;

fn read_back(path: &Path) -> (BTreeMap<String, usize>, Channels, Metadata) {
    let bytes = std::fs::read(path).unwrap();
    let mut counts = BTreeMap::new();
    let mut channels = BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        *counts.entry(m.channel.topic.clone()).or_insert(0) += 1;
        let s = m.channel.schema.as_ref().unwrap();
        channels.insert(
            m.channel.topic.clone(),
            (
                s.name.clone(),
                s.encoding.clone(),
                m.channel.message_encoding.clone(),
            ),
        );
        // Every ROS 2 message decodes as its schema says.
        match m.channel.topic.as_str() {
            "/camera/color/image_raw" | "/camera/aligned_depth_to_color/image_raw" => {
                let img: Image = schemas::from_cdr_message(&m.data).unwrap();
                assert_eq!((img.width, img.height), (W, H));
                assert_eq!(img.data.0.len(), (img.step * img.height) as usize);
            }
            "/camera/color/camera_info" => {
                let info: CameraInfo = schemas::from_cdr_message(&m.data).unwrap();
                assert!((info.k[0] - 48.0).abs() < 1e-12);
            }
            "/tf" | "/gta/mapping/integrated" => {
                let tf: TfMessage = schemas::from_cdr_message(&m.data).unwrap();
                assert_eq!(tf.transforms[0].header.frame_id, "world");
            }
            "/gta/map/points" => {
                let pc: PointCloud2 = schemas::from_cdr_message(&m.data).unwrap();
                assert_eq!(pc.data.0.len(), (pc.width * pc.point_step) as usize);
            }
            "/rosout" => {
                let log: Log = schemas::from_cdr_message(&m.data).unwrap();
                assert_eq!(log.level, 30);
            }
            _ => {}
        }
    }
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let mut metadata = BTreeMap::new();
    for index in &summary.metadata_indexes {
        let m = mcap::read::metadata(&bytes, index).unwrap();
        metadata.insert(m.name, m.metadata);
    }
    (counts, channels, metadata)
}

#[test]
fn recording_has_the_channels_schemas_counts_and_metadata() {
    let dir = temp_dir("channels");
    let w = write_recording(&dir, None);
    let name = w.path.file_name().unwrap().to_str().unwrap();
    assert_eq!(name, "gta-sim-drone-20251206T054640.000Z.mcap", "{name}");
    let (counts, channels, metadata) = read_back(&w.path);
    let expect = |topic: &str, n: usize| {
        assert_eq!(counts.get(topic).copied(), Some(n), "{topic}: {counts:?}");
    };
    expect("/camera/color/image_raw", FRAMES);
    expect("/camera/aligned_depth_to_color/image_raw", FRAMES);
    expect("/camera/color/camera_info", FRAMES);
    expect("/tf", FRAMES);
    expect("/gta/mapping/integrated", w.integrated);
    // one at the first frame, one a second later (frames span half a second)
    expect("/gta/map/points", 2);
    for t in [
        "/gta/map/delta",
        "/gta/keyframe",
        "/gta/topo_graph",
        "/gta/downlink",
        "/gta/command_ack",
        "/gta/alert",
        "/gta/state",
        "/rosout",
    ] {
        expect(t, 1);
    }
    for c in Channel::ALL {
        let got = &channels[c.topic()];
        assert_eq!(got.0, c.schema_name());
        assert_eq!(got.1, c.schema_encoding());
        assert_eq!(got.2, c.message_encoding());
    }
    assert_eq!(channels["/gta/map/delta"].1, "protobuf");
    assert_eq!(channels["/tf"].1, "ros2msg");

    let rec = &metadata[META_RECORDING];
    assert_eq!(rec["robot_id"], "sim-drone");
    let stored = Config::from_toml_str(&rec["config_toml"]).unwrap();
    assert_eq!(stored, config());
    let fin = &metadata[META_FINAL];
    assert_eq!(fin["content_hash"], hex(&w.map.content_hash()));
    assert_eq!(fin["map_version"], w.map.version().to_string());
    assert_eq!(fin["dropped"], "0");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn protobuf_messages_decode_with_the_recorded_bytes() {
    use prost::Message as _;
    let dir = temp_dir("protobuf");
    let w = write_recording(&dir, None);
    let bytes = std::fs::read(&w.path).unwrap();
    let delta = mcap::MessageStream::new(&bytes)
        .unwrap()
        .map(Result::unwrap)
        .find(|m| m.channel.topic == "/gta/map/delta")
        .unwrap();
    let d = wire::MapDelta::decode(&delta.data[..]).unwrap();
    assert_eq!(d.content_hash, w.map.content_hash().to_vec());
    // Applying the recorded snapshot gives the same map.
    let mut mirror = VoxelMap::new(*w.map.params());
    mirror.apply_bytes(&d.payload).unwrap();
    assert_eq!(mirror.content_hash(), w.map.content_hash());
    // The schema is gta.proto's descriptor set.
    let schema = delta.channel.schema.as_ref().unwrap();
    assert_eq!(&schema.data[..], wire::FILE_DESCRIPTOR_SET);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn replay_reproduces_the_recorded_content_hash() {
    let dir = temp_dir("replay");
    let w = write_recording(&dir, None);
    let clock = ManualClock::new(Timestamp::from_ns(0));
    let r = replay(&w.path, &ReplayOptions::default(), &clock).unwrap();
    assert_eq!(r.robot_id, "sim-drone");
    assert_eq!(r.frames, FRAMES as u64);
    assert_eq!(r.integrated, w.integrated as u64);
    assert_eq!(r.unmatched, 0);
    assert_eq!(r.content_hash, hex(&w.map.content_hash()));
    assert_eq!(r.map_version, w.map.version());
    assert_eq!(r.matches(), Some(true));
    // the checkpoints at the first frame and a second later
    assert_eq!((r.checkpoints_equal, r.checkpoints_different), (2, 0));
    assert!(r.ok());
    // With another thread count too.
    let r2 = replay(
        &w.path,
        &ReplayOptions {
            rate: None,
            threads: Some(3),
        },
        &clock,
    )
    .unwrap();
    assert_eq!(r2.content_hash, r.content_hash);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn replay_of_a_recording_missing_a_frame_reports_a_mismatch() {
    let dir = temp_dir("mismatch");
    let w = write_recording(&dir, Some(3));
    let clock = ManualClock::new(Timestamp::from_ns(0));
    let r = replay(&w.path, &ReplayOptions::default(), &clock).unwrap();
    assert_eq!(r.integrated, w.integrated as u64 - 1);
    assert_eq!(r.recorded_hash(), Some(hex(&w.map.content_hash()).as_str()));
    assert_eq!(r.matches(), Some(false));
    assert!(!r.ok());
    // the first checkpoint (frame 0) still agrees; the last is at a version replay never had
    assert_eq!(r.checkpoints_equal, 1);
    assert_eq!(r.checkpoints_skipped, 1);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn an_unfinished_recording_replays_without_a_recorded_hash() {
    let dir = temp_dir("unfinished");
    let config = config();
    let mut rec = Recorder::with_options(
        options(&dir),
        "r1",
        &config.to_toml().unwrap(),
        Timestamp::from_ns(START_NS),
    )
    .unwrap();
    let mut integrator = TsdfIntegrator::new(config.mapping.integrator_config()).unwrap();
    let mut map = VoxelMap::new(config.mapping.map_params().unwrap());
    let cam = camera([0.0, 0.0, 1.2], 0.3);
    let frame = render(START_NS, &cam);
    integrator
        .integrate(&mut map, &frame.depth_frame(cam))
        .unwrap();
    rec.record_frame(&frame, Some(&cam));
    assert!(rec.record_map(frame.stamp, &map));
    let path = rec.path().to_owned();
    drop(rec);
    let r = replay(&path, &ReplayOptions::default(), &ManualClock::default()).unwrap();
    assert_eq!(r.integrated, 1);
    assert_eq!(r.matches(), None);
    // checked against the checkpoint instead
    assert_eq!(r.checkpoints_equal, 1);
    assert!(r.ok());
    let _ = std::fs::remove_dir_all(&dir);
}

fn fake_recording(dir: &Path, name: &str, bytes: usize, age_s: u64) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, vec![7u8; bytes]).unwrap();
    let f = std::fs::File::options().write(true).open(&path).unwrap();
    let t = std::time::SystemTime::UNIX_EPOCH + Duration::from_secs(1_700_000_000 - age_s);
    f.set_modified(t).unwrap();
    path
}

#[test]
fn quota_deletes_the_oldest_recordings_and_never_the_running_one() {
    let dir = temp_dir("quota");
    let oldest = fake_recording(&dir, "a.mcap", 1 << 20, 300);
    let older = fake_recording(&dir, "b.mcap", 1 << 20, 200);
    let old = fake_recording(&dir, "c.mcap", 1 << 20, 100);
    let other = fake_recording(&dir, "notes.txt", 4 << 20, 400);
    let mut opts = options(&dir);
    opts.quota_bytes = (2 << 20) + (1 << 19); // 2.5 MiB
    opts.quota_check_bytes = 1 << 18;
    opts.compression_level = 1;
    let config = config();
    let mut rec = Recorder::with_options(
        opts,
        "r1",
        &config.to_toml().unwrap(),
        Timestamp::from_ns(START_NS),
    )
    .unwrap();
    // At the start, the recordings must fit the quota: the oldest goes.
    assert!(!oldest.exists());
    assert!(older.exists() && old.exists() && other.exists());
    assert_eq!(rec.stats().deleted_files, 1);
    // Frames of noise (incompressible) until the running file needs the room of the others.
    let mut state = 0x1234_5678_u32;
    let mut noise = |n: usize| -> Vec<u8> {
        (0..n)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 17;
                state ^= state << 5;
                state.to_le_bytes()[0]
            })
            .collect()
    };
    let k = intrinsics();
    let mut i = 0;
    while rec.error().is_none() && i < 400 {
        let frame = CapturedFrame {
            stamp: Timestamp::from_ns(START_NS + i),
            frame_id: String::new(),
            intrinsics: k,
            depth: DepthData::Millimetres(vec![1000; k.pixel_count()]),
            color: noise(3 * k.pixel_count()),
        };
        rec.record_frame(&frame, None);
        i += 1;
        std::thread::sleep(Duration::from_millis(2));
    }
    // The running recording outgrew the quota alone: recording stopped, with a reason, after
    // deleting the other recordings; the non-recording file stays.
    let error = rec
        .error()
        .expect("recording stops when the quota cannot be kept");
    assert!(error.contains("quota"), "{error}");
    assert!(!older.exists() && !old.exists());
    assert!(other.exists());
    assert!(
        rec.path().exists(),
        "the running recording is never deleted"
    );
    assert_eq!(rec.stats().deleted_files, 3);
    // Later items are dropped and counted; nothing panics.
    let before = rec.stats().dropped;
    std::thread::sleep(Duration::from_millis(50));
    rec.record_log(Timestamp::from_ns(START_NS), LogLevel::Error, "t", "x");
    std::thread::sleep(Duration::from_millis(50));
    assert!(rec.stats().dropped > before);
    let path = rec.path().to_owned();
    let map = VoxelMap::new(config.mapping.map_params().unwrap());
    assert!(rec.finish(Timestamp::from_ns(START_NS), &map).is_err());
    // What was written before the stop is still a readable recording.
    let bytes = std::fs::read(&path).unwrap();
    let n = mcap::MessageStream::new(&bytes).unwrap().count();
    assert!(n > 0);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_full_queue_drops_and_counts() {
    let dir = temp_dir("queue");
    let mut opts = options(&dir);
    opts.queue_items = 2;
    opts.queue_bytes = 1 << 30;
    let config = config();
    let mut rec = Recorder::with_options(
        opts,
        "r1",
        &config.to_toml().unwrap(),
        Timestamp::from_ns(START_NS),
    )
    .unwrap();
    let cam = camera([0.0, 0.0, 1.2], 0.3);
    let frame = render(START_NS, &cam);
    let mut queued = 0u64;
    for _ in 0..50 {
        if rec.record_frame(&frame, Some(&cam)) {
            queued += 1;
        }
    }
    let s = rec.stats();
    assert!(s.dropped > 0, "{s:?}");
    assert_eq!(s.dropped + queued, 50);
    assert_eq!(s.dropped_integrated, s.dropped);
    let map = VoxelMap::new(config.mapping.map_params().unwrap());
    let fin = rec.finish(Timestamp::from_ns(START_NS), &map).unwrap();
    let (counts, _, metadata) = read_back(&fin.path);
    assert_eq!(
        counts["/camera/color/image_raw"] as u64, queued,
        "every queued frame is written"
    );
    assert_eq!(
        metadata[META_FINAL]["dropped_integrated"],
        s.dropped.to_string()
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn checkpoints_written_before_their_frame_are_checked_too() {
    let dir = temp_dir("order");
    let config = config();
    let mut rec = Recorder::with_options(
        options(&dir),
        "r1",
        &config.to_toml().unwrap(),
        Timestamp::from_ns(START_NS),
    )
    .unwrap();
    let mut integrator = TsdfIntegrator::new(config.mapping.integrator_config()).unwrap();
    let mut map = VoxelMap::new(config.mapping.map_params().unwrap());
    for i in 0..4 {
        let stamp = START_NS + i * 500_000_000;
        #[allow(clippy::cast_precision_loss)]
        let cam = camera([0.0, 0.0, 1.2], i as f64);
        let frame = render(stamp, &cam);
        integrator
            .integrate(&mut map, &frame.depth_frame(cam))
            .unwrap();
        // the run loop's order: the map right after integrating, then the frame
        rec.record_map(frame.stamp, &map);
        rec.record_frame(&frame, Some(&cam));
    }
    let fin = rec
        .finish(Timestamp::from_ns(START_NS + 2_000_000_000), &map)
        .unwrap();
    let r = replay(
        &fin.path,
        &ReplayOptions::default(),
        &ManualClock::default(),
    )
    .unwrap();
    // one cloud and checkpoint a second: at frames 0 and 2
    assert_eq!(
        (
            r.checkpoints_equal,
            r.checkpoints_different,
            r.checkpoints_skipped
        ),
        (2, 0, 0)
    );
    assert_eq!(r.matches(), Some(true));
    let _ = std::fs::remove_dir_all(&dir);
}
