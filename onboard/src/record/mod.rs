//! Always-on MCAP recording (DESIGN §4): everything that crosses a part of `gta-onboard`,
//! with schemas a common MCAP viewer shows, and [`replay`] of a recording.
//!
//! ```text
//! let mut rec = Recorder::create(&config.recording, &config.robot.id, &config.to_toml()?, clock.now())?;
//! rec.record_frame(&frame, Some(&world_from_camera));  // after integrating it
//! rec.record_pose(stamp, &world_from_body, Some(&world_from_camera));
//! rec.record_map(now, &map);                            // a point cloud every few seconds
//! rec.record_map_delta(now, &delta); rec.record_alert(now, &alert); …
//! rec.finish(now, &map)?;                               // the final content hash
//! ```
//!
//! **Never blocks the caller for long.** Every `record_*` call encodes nothing heavier than a
//! copy and hands the item to a writer thread through a bounded queue (a number of items and a
//! number of bytes); when the queue is full the item is dropped and counted
//! ([`RecorderStats::dropped`]). The writer serialises (ROS 2 CDR or protobuf) and writes zstd
//! chunks.
//!
//! **Channels** ([`schemas::Channel`]): colour and depth as `sensor_msgs/msg/Image`,
//! `sensor_msgs/msg/CameraInfo`, poses as `tf2_msgs/msg/TFMessage` on `/tf`, the map's surface
//! as `sensor_msgs/msg/PointCloud2`, warn+ logs as `rcl_interfaces/msg/Log` (all `cdr` with
//! `ros2msg` schemas); gta's own messages (`MapDelta`, `Keyframe`, `TopoGraph`, `Downlink`,
//! `CommandAck`, `Alert`, `State`) as `protobuf` with gta.proto's `FileDescriptorSet`. The
//! camera pose each integrated frame was fused with goes to `/gta/mapping/integrated`, right
//! after the frame's images: that is what [`replay`] integrates again.
//!
//! **Metadata**: `gta.recording` (robot id, start time, the config as TOML, written first, so a
//! truncated file still has it) and `gta.final` (the map's content hash and version, the
//! counts of frames and drops; written by [`Recorder::finish`]).
//!
//! **Disk**: before the file is created and every few MiB, recordings in the directory are
//! deleted oldest first (never the running one) until they fit `quota_mib` and the disk keeps
//! `min_free_mib`. When that is not enough, or a write fails (disk full), recording stops: the
//! file is closed as far as possible and [`Recorder::error`] says why (an alert for the
//! caller); the robot keeps running.

pub mod replay;
pub mod schemas;

mod quota;
mod writer;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use gta_proto::map::VoxelMap;
use gta_proto::wire::{self, Timestamp};
use nalgebra::Isometry3;

use crate::ros2::capture::CapturedFrame;

pub use quota::{enforce_quota, recordings_in};
pub use schemas::Channel;

/// Name of the metadata record written when recording starts.
pub const META_RECORDING: &str = "gta.recording";
/// Name of the metadata records [`Recorder::record_map`] writes with each cloud: the map's
/// content hash at a map version, which [`replay`] checks when it reaches that version (so even
/// a recording that was never finished can be checked).
pub const META_CHECKPOINT: &str = "gta.checkpoint";
/// Name of the metadata record written by [`Recorder::finish`].
pub const META_FINAL: &str = "gta.final";
/// Extension of recording files.
pub const EXTENSION: &str = "mcap";

/// Errors of the recorder.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// A file system operation failed.
    #[error("{what} {path}: {source}")]
    Io {
        /// What was being done.
        what: &'static str,
        /// On which path.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// The MCAP writer or reader failed.
    #[error("MCAP {what}: {source}")]
    Mcap {
        /// What was being done.
        what: &'static str,
        /// The error.
        #[source]
        source: mcap::McapError,
    },
    /// The quota or the free space cannot be kept even with every old recording deleted.
    #[error("no room for recording in {dir}: {why}")]
    NoRoom {
        /// The recording directory.
        dir: PathBuf,
        /// Quota or free space, with the numbers.
        why: String,
    },
    /// The writer thread panicked or went away.
    #[error("the recording writer thread ended unexpectedly")]
    WriterGone,
}

/// How to record (from `[recording]`, plus the recorder's own limits).
#[derive(Debug, Clone, PartialEq)]
pub struct RecorderOptions {
    /// Directory of the recordings (created if missing).
    pub dir: PathBuf,
    /// The most the recordings in `dir` may take together, bytes.
    pub quota_bytes: u64,
    /// Free space the disk must keep, bytes.
    pub min_free_bytes: u64,
    /// Most items waiting for the writer.
    pub queue_items: usize,
    /// Most bytes (images mostly) waiting for the writer.
    pub queue_bytes: usize,
    /// Period of the map point cloud written by [`Recorder::record_map`].
    pub map_points_period: Duration,
    /// zstd level of the chunks.
    pub compression_level: u32,
    /// Bytes written between two quota checks.
    pub quota_check_bytes: u64,
}

impl RecorderOptions {
    /// From the config's `[recording]`, with the recorder's default limits.
    pub fn from_config(c: &crate::config::Recording) -> Self {
        Self {
            dir: c.dir.clone(),
            quota_bytes: c.quota_mib.saturating_mul(1 << 20),
            min_free_bytes: c.min_free_mib.saturating_mul(1 << 20),
            queue_items: 256,
            queue_bytes: 48 << 20,
            map_points_period: Duration::from_secs(2),
            compression_level: 1,
            quota_check_bytes: 8 << 20,
        }
    }
}

/// Counters of a recorder.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RecorderStats {
    /// Items taken by the queue.
    pub queued: u64,
    /// Items dropped: queue full, or recording stopped.
    pub dropped: u64,
    /// Integrated frames among the dropped ones (a replay of this recording cannot reproduce
    /// the map).
    pub dropped_integrated: u64,
    /// Messages written.
    pub messages: u64,
    /// Bytes written to the file (compressed).
    pub bytes: u64,
    /// Old recordings deleted for the quota.
    pub deleted_files: u64,
}

/// Severity of a log line (`rcl_interfaces/msg/Log` levels).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum LogLevel {
    /// 30.
    Warn,
    /// 40.
    Error,
    /// 50.
    Fatal,
}

impl LogLevel {
    fn code(self) -> u8 {
        match self {
            Self::Warn => 30,
            Self::Error => 40,
            Self::Fatal => 50,
        }
    }
}

/// What [`Recorder::finish`] stored.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Finished {
    /// The file.
    pub path: PathBuf,
    /// The map's content hash, hex.
    pub content_hash: String,
    /// The counters at the end.
    pub stats: RecorderStats,
}

/// State shared by the caller's side and the writer thread.
#[derive(Debug, Default)]
struct Shared {
    queued_bytes: AtomicUsize,
    queued: AtomicU64,
    dropped: AtomicU64,
    dropped_integrated: AtomicU64,
    messages: AtomicU64,
    bytes: AtomicU64,
    deleted_files: AtomicU64,
    error: Mutex<Option<String>>,
}

impl Shared {
    fn set_error(&self, e: String) {
        if let Ok(mut g) = self.error.lock()
            && g.is_none()
        {
            *g = Some(e);
        }
    }

    fn error(&self) -> Option<String> {
        self.error.lock().ok().and_then(|g| g.clone())
    }
}

/// One item for the writer thread.
enum Item {
    Frame {
        frame: Box<CapturedFrame>,
        world_from_camera: Option<Isometry3<f64>>,
    },
    Tf {
        stamp: Timestamp,
        transforms: Vec<(&'static str, String, Isometry3<f64>)>,
    },
    Points {
        stamp: Timestamp,
        /// x, y, z, rgb (packed) as f32, little-endian, 16 bytes a point.
        data: Vec<u8>,
    },
    Proto {
        channel: Channel,
        stamp: Timestamp,
        bytes: Vec<u8>,
    },
    Log {
        stamp: Timestamp,
        level: LogLevel,
        name: String,
        msg: String,
    },
    /// A metadata record; `final_counts`: add the drop counters (the `gta.final` record).
    Meta {
        name: &'static str,
        metadata: std::collections::BTreeMap<String, String>,
        final_counts: bool,
    },
}

impl std::fmt::Debug for Item {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let kind = match self {
            Self::Frame { .. } => "Frame",
            Self::Tf { .. } => "Tf",
            Self::Points { .. } => "Points",
            Self::Proto { .. } => "Proto",
            Self::Log { .. } => "Log",
            Self::Meta { .. } => "Meta",
        };
        write!(f, "{kind}({} bytes)", self.size())
    }
}

impl Item {
    fn size(&self) -> usize {
        match self {
            Self::Frame { frame, .. } => {
                frame.color.len()
                    + match &frame.depth {
                        crate::ros2::capture::DepthData::Millimetres(d) => 2 * d.len(),
                        crate::ros2::capture::DepthData::Metres(d) => 4 * d.len(),
                    }
            }
            Self::Points { data, .. } => data.len(),
            Self::Proto { bytes, .. } => bytes.len(),
            Self::Log { msg, .. } => msg.len(),
            Self::Tf { .. } | Self::Meta { .. } => 64,
        }
    }
}

/// The always-on MCAP recorder. Dropping it without [`Recorder::finish`] closes the file
/// without a final hash.
#[derive(Debug)]
pub struct Recorder {
    tx: Option<SyncSender<Item>>,
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
    path: PathBuf,
    options: RecorderOptions,
    camera_frame: String,
    last_points: Option<Timestamp>,
    frames: u64,
    integrated: u64,
}

impl Recorder {
    /// Starts a recording in `recording.dir`: `gta-<robot_id>-<UTC start>.mcap`, the config
    /// (`config_toml`, the output of `Config::to_toml`) in its metadata. Old recordings are
    /// deleted first as the quota needs.
    pub fn create(
        recording: &crate::config::Recording,
        robot_id: &str,
        config_toml: &str,
        start: Timestamp,
    ) -> Result<Self, RecordError> {
        Self::with_options(
            RecorderOptions::from_config(recording),
            robot_id,
            config_toml,
            start,
        )
    }

    /// [`Recorder::create`] with explicit options.
    pub fn with_options(
        options: RecorderOptions,
        robot_id: &str,
        config_toml: &str,
        start: Timestamp,
    ) -> Result<Self, RecordError> {
        std::fs::create_dir_all(&options.dir).map_err(|source| RecordError::Io {
            what: "creating",
            path: options.dir.clone(),
            source,
        })?;
        let shared = Arc::new(Shared::default());
        let deleted = enforce_quota(
            &options.dir,
            None,
            options.quota_bytes,
            options.min_free_bytes,
        )?;
        shared.deleted_files.store(deleted, Ordering::Relaxed);
        let path = unique_path(&options.dir, robot_id, start);
        let mut meta = std::collections::BTreeMap::new();
        meta.insert("robot_id".to_owned(), robot_id.to_owned());
        meta.insert("start_ns".to_owned(), i64::from(start).to_string());
        meta.insert("config_toml".to_owned(), config_toml.to_owned());
        meta.insert(
            "protocol_version".to_owned(),
            wire::PROTOCOL_VERSION.to_string(),
        );
        let w = writer::Writer::create(&path, &options, meta, Arc::clone(&shared))?;
        let (tx, rx) = std::sync::mpsc::sync_channel(options.queue_items.max(1));
        let thread = std::thread::Builder::new()
            .name("gta-recorder".to_owned())
            .spawn(move || w.run(&rx))
            .map_err(|source| RecordError::Io {
                what: "spawning the writer thread for",
                path: path.clone(),
                source,
            })?;
        Ok(Self {
            tx: Some(tx),
            shared,
            thread: Some(thread),
            path,
            options,
            camera_frame: schemas::CAMERA_FRAME.to_owned(),
            last_points: None,
            frames: 0,
            integrated: 0,
        })
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The counters.
    pub fn stats(&self) -> RecorderStats {
        let s = &self.shared;
        RecorderStats {
            queued: s.queued.load(Ordering::Relaxed),
            dropped: s.dropped.load(Ordering::Relaxed),
            dropped_integrated: s.dropped_integrated.load(Ordering::Relaxed),
            messages: s.messages.load(Ordering::Relaxed),
            bytes: s.bytes.load(Ordering::Relaxed),
            deleted_files: s.deleted_files.load(Ordering::Relaxed),
        }
    }

    /// Bytes waiting for the writer (a converter that must not drop waits for this to fall).
    pub fn queued_bytes(&self) -> usize {
        self.shared.queued_bytes.load(Ordering::Relaxed)
    }

    /// Why recording stopped (disk full, quota), if it did: alert-worthy, not fatal.
    pub fn error(&self) -> Option<String> {
        self.shared.error()
    }

    fn send(&self, item: Item) -> bool {
        let size = item.size();
        let integrated = matches!(
            item,
            Item::Frame {
                world_from_camera: Some(_),
                ..
            }
        );
        let s = &self.shared;
        let accepted = self.tx.as_ref().is_some_and(|tx| {
            if s.queued_bytes.load(Ordering::Relaxed) + size > self.options.queue_bytes {
                return false;
            }
            s.queued_bytes.fetch_add(size, Ordering::Relaxed);
            match tx.try_send(item) {
                Ok(()) => true,
                Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => {
                    s.queued_bytes.fetch_sub(size, Ordering::Relaxed);
                    false
                }
            }
        });
        if accepted {
            s.queued.fetch_add(1, Ordering::Relaxed);
        } else {
            s.dropped.fetch_add(1, Ordering::Relaxed);
            if integrated {
                s.dropped_integrated.fetch_add(1, Ordering::Relaxed);
            }
        }
        accepted
    }

    /// A colour + depth frame (and its `CameraInfo`). `world_from_camera`: the pose it was
    /// integrated into the map with, `None` if it was not integrated. Frames must be recorded
    /// in integration order. Returns whether it was queued.
    pub fn record_frame(
        &mut self,
        frame: &CapturedFrame,
        world_from_camera: Option<&Isometry3<f64>>,
    ) -> bool {
        if !frame.frame_id.is_empty() && frame.frame_id != self.camera_frame {
            frame.frame_id.clone_into(&mut self.camera_frame);
        }
        self.frames += 1;
        if world_from_camera.is_some() {
            self.integrated += 1;
        }
        self.send(Item::Frame {
            frame: Box::new(frame.clone()),
            world_from_camera: world_from_camera.copied(),
        })
    }

    /// The robot's pose at `stamp` (`world → base_link` on `/tf`), and the camera's when known
    /// (`world → <camera frame>`).
    pub fn record_pose(
        &mut self,
        stamp: Timestamp,
        world_from_body: &Isometry3<f64>,
        world_from_camera: Option<&Isometry3<f64>>,
    ) -> bool {
        let mut transforms = vec![(
            schemas::WORLD_FRAME,
            schemas::BODY_FRAME.to_owned(),
            *world_from_body,
        )];
        if let Some(c) = world_from_camera {
            transforms.push((schemas::WORLD_FRAME, self.camera_frame.clone(), *c));
        }
        self.send(Item::Tf { stamp, transforms })
    }

    /// The map's surface as a point cloud and a checkpoint of its content hash
    /// ([`META_CHECKPOINT`]), if [`RecorderOptions::map_points_period`] has passed since the last
    /// one (or there was none). Call it after integrating a frame (before or after recording
    /// the frame: replay checks a checkpoint when its map reaches the checkpoint's version).
    /// Extracting the points and hashing read the whole map on the caller's thread (a few ms
    /// for a room at 5 cm). Returns whether a cloud was queued.
    pub fn record_map(&mut self, now: Timestamp, map: &VoxelMap) -> bool {
        let due = self.last_points.is_none_or(|last| {
            crate::hal::duration_between(last, now) >= self.options.map_points_period
        });
        if !due {
            return false;
        }
        self.last_points = Some(now);
        self.record_checkpoint(now, map);
        self.record_map_now(now, map)
    }

    /// A checkpoint of the map's content hash at its current version ([`META_CHECKPOINT`]).
    pub fn record_checkpoint(&mut self, now: Timestamp, map: &VoxelMap) -> bool {
        let mut metadata = std::collections::BTreeMap::new();
        metadata.insert("content_hash".to_owned(), hex(&map.content_hash()));
        metadata.insert("map_version".to_owned(), map.version().to_string());
        metadata.insert("stamp_ns".to_owned(), i64::from(now).to_string());
        self.send(Item::Meta {
            name: META_CHECKPOINT,
            metadata,
            final_counts: false,
        })
    }

    /// The map's surface as a point cloud, now.
    pub fn record_map_now(&mut self, now: Timestamp, map: &VoxelMap) -> bool {
        let data = surface_points(map);
        self.send(Item::Points { stamp: now, data })
    }

    /// A map delta as sent to the server.
    pub fn record_map_delta(&mut self, stamp: Timestamp, delta: &wire::MapDelta) -> bool {
        self.proto(Channel::MapDelta, stamp, delta)
    }

    /// A keyframe.
    pub fn record_keyframe(&mut self, stamp: Timestamp, keyframe: &wire::Keyframe) -> bool {
        self.proto(Channel::Keyframe, stamp, keyframe)
    }

    /// The topological graph.
    pub fn record_topo_graph(&mut self, stamp: Timestamp, graph: &wire::TopoGraph) -> bool {
        self.proto(Channel::TopoGraph, stamp, graph)
    }

    /// A command from the server (the whole downlink envelope).
    pub fn record_command(&mut self, stamp: Timestamp, command: &wire::Downlink) -> bool {
        self.proto(Channel::Downlink, stamp, command)
    }

    /// An answer to a command.
    pub fn record_ack(&mut self, stamp: Timestamp, ack: &wire::CommandAck) -> bool {
        self.proto(Channel::CommandAck, stamp, ack)
    }

    /// An alert (every safety decision is one).
    pub fn record_alert(&mut self, stamp: Timestamp, alert: &wire::Alert) -> bool {
        self.proto(Channel::Alert, stamp, alert)
    }

    /// The robot's state.
    pub fn record_state(&mut self, stamp: Timestamp, state: &wire::State) -> bool {
        self.proto(Channel::State, stamp, state)
    }

    /// A warn+ log line from logger `name`.
    pub fn record_log(&mut self, stamp: Timestamp, level: LogLevel, name: &str, msg: &str) -> bool {
        self.send(Item::Log {
            stamp,
            level,
            name: name.to_owned(),
            msg: msg.to_owned(),
        })
    }

    fn proto<M: prost::Message>(&self, channel: Channel, stamp: Timestamp, msg: &M) -> bool {
        self.send(Item::Proto {
            channel,
            stamp,
            bytes: msg.encode_to_vec(),
        })
    }

    /// Writes the final map's content hash and version (`gta.final`), waits for the writer
    /// and closes the file. This waits for the queue to drain (it blocks).
    pub fn finish(mut self, now: Timestamp, map: &VoxelMap) -> Result<Finished, RecordError> {
        let hash = hex(&map.content_hash());
        let mut metadata = std::collections::BTreeMap::new();
        metadata.insert("content_hash".to_owned(), hash.clone());
        metadata.insert("map_version".to_owned(), map.version().to_string());
        metadata.insert("frames".to_owned(), self.frames.to_string());
        metadata.insert("integrated_frames".to_owned(), self.integrated.to_string());
        metadata.insert("end_ns".to_owned(), i64::from(now).to_string());
        let item = Item::Meta {
            name: META_FINAL,
            metadata,
            final_counts: true,
        };
        // The final record waits for room: it must not be dropped.
        let sent = self.tx.as_ref().is_some_and(|tx| tx.send(item).is_ok());
        self.close();
        if !sent {
            return Err(RecordError::WriterGone);
        }
        if let Some(e) = self.shared.error() {
            return Err(RecordError::NoRoom {
                dir: self.options.dir.clone(),
                why: e,
            });
        }
        Ok(Finished {
            path: self.path.clone(),
            content_hash: hash,
            stats: self.stats(),
        })
    }

    fn close(&mut self) {
        self.tx = None;
        if let Some(t) = self.thread.take()
            && t.join().is_err()
        {
            self.shared
                .set_error("the recording writer thread panicked".to_owned());
        }
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        self.close();
    }
}

/// Lower-case hex of bytes.
pub fn hex(bytes: &[u8]) -> String {
    use std::fmt::Write as _;
    bytes.iter().fold(String::new(), |mut s, b| {
        let _ = write!(s, "{b:02x}");
        s
    })
}

/// `gta-<robot>-<YYYYmmddTHHMMSS.mmmZ>.mcap` in `dir`, with `-N` added if it exists.
fn unique_path(dir: &Path, robot_id: &str, start: Timestamp) -> PathBuf {
    let robot: String = robot_id
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect();
    let base = format!("gta-{robot}-{}", utc_name(i64::from(start)));
    let mut path = dir.join(format!("{base}.{EXTENSION}"));
    let mut n = 1;
    while path.exists() {
        path = dir.join(format!("{base}-{n}.{EXTENSION}"));
        n += 1;
    }
    path
}

/// A Unix time in ns as `YYYYmmddTHHMMSS.mmmZ` (UTC).
fn utc_name(ns: i64) -> String {
    let secs = ns.div_euclid(1_000_000_000);
    let ms = ns.rem_euclid(1_000_000_000) / 1_000_000;
    let days = secs.div_euclid(86_400);
    let tod = secs.rem_euclid(86_400);
    // Howard Hinnant's civil_from_days.
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}{m:02}{d:02}T{:02}{:02}{:02}.{ms:03}Z",
        tod / 3600,
        (tod / 60) % 60,
        tod % 60
    )
}

/// Observed voxels within ¾ of a voxel of the surface (one or two layers: a surface halfway
/// between voxel centres keeps both), as `PointCloud2` data (x, y, z, rgb packed in an f32, 16
/// bytes a point), in block-key order.
pub fn surface_points(map: &VoxelMap) -> Vec<u8> {
    let params = *map.params();
    let band = 0.75 * params.voxel_size_m;
    let mut out = Vec::new();
    for key in map.sorted_keys() {
        let Some(block) = map.block(key) else {
            continue;
        };
        let origin = key.origin_voxel();
        for i in 0..gta_proto::map::BLOCK_VOXELS {
            if block.weight[i] <= 0.0 || block.tsdf[i].abs() >= band {
                continue;
            }
            let [x, y, z] = gta_proto::map::Block::coords(i);
            #[allow(clippy::cast_possible_truncation, clippy::cast_possible_wrap)]
            let g = [
                origin[0] + x as i32,
                origin[1] + y as i32,
                origin[2] + z as i32,
            ];
            let c = params.voxel_center(g);
            for v in c {
                #[allow(clippy::cast_possible_truncation)]
                out.extend_from_slice(&(v as f32).to_le_bytes());
            }
            let [r, gr, b] = block.color[i];
            let rgb = (u32::from(r) << 16) | (u32::from(gr) << 8) | u32::from(b);
            out.extend_from_slice(&rgb.to_le_bytes());
        }
    }
    out
}

#[cfg(test)]
mod tests;
