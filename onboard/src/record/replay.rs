//! `gta-onboard replay`: re-runs mapping from a recording and compares the map's content hash
//! with the one the recording ended with.
//!
//! The file is read in one streaming pass (the `mcap` crate's sans-io reader: memory stays at
//! a chunk and a frame, whatever the file's size). The config comes from the `gta.recording`
//! metadata; every message on `/gta/mapping/integrated` integrates the colour and depth images
//! of the same stamp that precede it, with the recorded camera pose, into a fresh map with the
//! recorded mapping settings. Integration is bit-identical for any thread count, so the hash
//! equals the recorded one unless frames were lost (the recorder's drop counter, in
//! `gta.final`) or the mapping changed.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::time::Duration;

use gta_proto::map::VoxelMap;
use gta_proto::ros::msgs::{CameraInfo, TfMessage};
use gta_proto::wire::Timestamp;
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};

use super::schemas::{self, Channel};
use super::{META_CHECKPOINT, META_FINAL, META_RECORDING, hex};
use crate::config::Config;
use crate::hal::{Clock, duration_between};
use crate::mapping::{CameraIntrinsics, DepthFrame, DepthImage, TsdfIntegrator};
use crate::ros2::capture::intrinsics_from_info;

/// Errors of a replay.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// The file cannot be read.
    #[error("reading {path}: {source}")]
    Io {
        /// The recording.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// Not a valid MCAP file.
    #[error("{path} is not a valid MCAP file: {source}")]
    Mcap {
        /// The recording.
        path: PathBuf,
        /// What the reader found.
        #[source]
        source: mcap::McapError,
    },
    /// The recording has no `gta.recording` metadata before its first frame.
    #[error("{0} has no gta.recording metadata (not a gta-onboard recording?)")]
    NoConfig(PathBuf),
    /// The stored config does not parse.
    #[error("the config stored in the recording is invalid: {0}")]
    Config(String),
    /// Mapping refused a frame or its settings.
    #[error("mapping: {0}")]
    Mapping(String),
}

/// How to replay.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ReplayOptions {
    /// Pace integration at this multiple of the recorded rate (`None`: as fast as possible).
    pub rate: Option<f64>,
    /// Mapping threads (`None`: as the recorded config says).
    pub threads: Option<usize>,
}

/// What a replay found.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplayReport {
    /// The robot that recorded it.
    pub robot_id: String,
    /// The config, as stored.
    pub config_toml: String,
    /// Messages read.
    pub messages: u64,
    /// Colour + depth frames read.
    pub frames: u64,
    /// Frames integrated.
    pub integrated: u64,
    /// Integrated-pose messages without a matching frame (not integrated).
    pub unmatched: u64,
    /// Frames the integrator refused (as it did when recording: the map is left alone).
    pub refused: u64,
    /// The map after replay: content hash (hex) and version.
    pub content_hash: String,
    /// Its version.
    pub map_version: u64,
    /// The `gta.final` metadata, if the recording was finished.
    pub recorded: Option<BTreeMap<String, String>>,
    /// Checkpoints (`gta.checkpoint`) whose hash the replayed map had at their version.
    pub checkpoints_equal: u64,
    /// Checkpoints whose hash differed at their version (the first: map version, hash).
    pub checkpoints_different: u64,
    /// The first differing checkpoint's map version.
    pub first_difference: Option<u64>,
    /// Checkpoints at another version than the replayed map's (frames lost before them).
    pub checkpoints_skipped: u64,
    /// Time spent, on the clock given to [`replay`].
    pub elapsed: Duration,
    /// Time spent in integration alone.
    pub integrate_time: Duration,
}

impl ReplayReport {
    /// The recorded final content hash, if any.
    pub fn recorded_hash(&self) -> Option<&str> {
        self.recorded
            .as_ref()
            .and_then(|m| m.get("content_hash"))
            .map(String::as_str)
    }

    /// Whether the replayed hash equals the recorded final one (`None`: the recording has
    /// none).
    pub fn matches(&self) -> Option<bool> {
        self.recorded_hash().map(|h| h == self.content_hash)
    }

    /// The verdict of `gta-onboard replay`: no checkpoint differs, and the final hash is equal
    /// (or, for a recording that was never finished, at least one checkpoint was checked).
    pub fn ok(&self) -> bool {
        self.checkpoints_different == 0 && self.matches().unwrap_or(self.checkpoints_equal > 0)
    }
}

/// The last colour or depth image read, waiting for its pose.
#[derive(Default)]
struct Pending {
    intrinsics: Option<CameraIntrinsics>,
    color: Option<(i64, Vec<u8>)>,
    depth: Option<(i64, Depth)>,
}

enum Depth {
    U16(Vec<u16>),
    F32(Vec<f32>),
}

/// A `sensor_msgs/Image` read without serde (a byte at a time would be slow for megabytes).
struct RawImage<'a> {
    stamp_ns: i64,
    height: u32,
    width: u32,
    encoding: &'a str,
    data: &'a [u8],
}

/// Parses a `cdr` `sensor_msgs/Image` (little-endian only).
fn parse_image(msg: &[u8]) -> Option<RawImage<'_>> {
    let (head, b) = msg.split_at_checked(4)?;
    if head != schemas::CDR_LE_HEADER {
        return None;
    }
    let mut at = 0usize;
    let u32_at = |at: &mut usize| -> Option<u32> {
        *at = at.next_multiple_of(4);
        let v = u32::from_le_bytes(b.get(*at..*at + 4)?.try_into().ok()?);
        *at += 4;
        Some(v)
    };
    let sec = u32_at(&mut at)?.cast_signed();
    let nanosec = u32_at(&mut at)?;
    let n = u32_at(&mut at)? as usize;
    at += n; // frame_id
    let height = u32_at(&mut at)?;
    let width = u32_at(&mut at)?;
    let n = u32_at(&mut at)? as usize;
    let enc = b.get(at..at + n)?;
    let encoding = std::str::from_utf8(enc.strip_suffix(&[0]).unwrap_or(enc)).ok()?;
    at += n;
    at += 1; // is_bigendian
    let _step = u32_at(&mut at)?;
    let n = u32_at(&mut at)? as usize;
    let data = b.get(at..at + n)?;
    Some(RawImage {
        stamp_ns: i64::from(sec) * 1_000_000_000 + i64::from(nanosec),
        height,
        width,
        encoding,
        data,
    })
}

fn pose_of(tf: &TfMessage) -> Option<(i64, Isometry3<f64>)> {
    let t = tf.transforms.first()?;
    let q = t.transform.rotation;
    let v = t.transform.translation;
    let rot = UnitQuaternion::try_new(Quaternion::new(q.w, q.x, q.y, q.z), 1e-9)?;
    Some((
        t.header.stamp.to_ns(),
        Isometry3::from_parts(Translation3::new(v.x, v.y, v.z), rot),
    ))
}

/// The mapping state of a replay, built once the config is known.
struct Mapper {
    map: VoxelMap,
    integrator: TsdfIntegrator,
}

/// Replays `path`: integrates every recorded frame again and compares the content hash.
/// `clock` paces the replay (with [`ReplayOptions::rate`]) and times it.
pub fn replay(
    path: &Path,
    options: &ReplayOptions,
    clock: &dyn Clock,
) -> Result<ReplayReport, ReplayError> {
    let io = |source| ReplayError::Io {
        path: path.to_owned(),
        source,
    };
    let bad = |source| ReplayError::Mcap {
        path: path.to_owned(),
        source,
    };
    let mut file =
        std::io::BufReader::with_capacity(1 << 20, std::fs::File::open(path).map_err(io)?);
    let mut reader = mcap::sans_io::LinearReader::new();
    let started = clock.now();
    let mut channels: BTreeMap<u16, Channel> = BTreeMap::new();
    let mut mapper: Option<Mapper> = None;
    let mut pending = Pending::default();
    let mut report = ReplayReport {
        robot_id: String::new(),
        config_toml: String::new(),
        messages: 0,
        frames: 0,
        integrated: 0,
        unmatched: 0,
        refused: 0,
        content_hash: String::new(),
        map_version: 0,
        recorded: None,
        checkpoints_equal: 0,
        checkpoints_different: 0,
        first_difference: None,
        checkpoints_skipped: 0,
        elapsed: Duration::ZERO,
        integrate_time: Duration::ZERO,
    };
    // (first integrated stamp, when it was integrated) for pacing
    let mut pace: Option<(i64, Timestamp)> = None;
    // checkpoints not yet reached: map version -> recorded hash
    let mut checkpoints: BTreeMap<u64, String> = BTreeMap::new();
    while let Some(event) = reader.next_event() {
        match event.map_err(bad)? {
            mcap::sans_io::LinearReadEvent::ReadRequest(n) => {
                let buf = reader.insert(n);
                let read = loop {
                    match file.read(buf) {
                        Ok(r) => break r,
                        Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                        Err(e) => return Err(io(e)),
                    }
                };
                reader.notify_read(read);
            }
            mcap::sans_io::LinearReadEvent::Record { data, opcode } => {
                match mcap::parse_record(opcode, data).map_err(bad)? {
                    mcap::records::Record::Channel(c) => {
                        if let Some(ch) = Channel::from_topic(&c.topic) {
                            channels.insert(c.id, ch);
                        }
                    }
                    mcap::records::Record::Metadata(m) if m.name == META_RECORDING => {
                        let toml = m.metadata.get("config_toml").cloned().unwrap_or_default();
                        let config = Config::from_toml_str(&toml)
                            .map_err(|e| ReplayError::Config(e.to_string()))?;
                        let params = config
                            .mapping
                            .map_params()
                            .map_err(|e| ReplayError::Config(e.to_string()))?;
                        let mut ic = config.mapping.integrator_config();
                        if let Some(t) = options.threads {
                            ic.threads = t;
                        }
                        let integrator = TsdfIntegrator::new(ic)
                            .map_err(|e| ReplayError::Mapping(e.to_string()))?;
                        mapper = Some(Mapper {
                            map: VoxelMap::new(params),
                            integrator,
                        });
                        report.robot_id = m.metadata.get("robot_id").cloned().unwrap_or_default();
                        report.config_toml = toml;
                    }
                    mcap::records::Record::Metadata(c) if c.name == META_CHECKPOINT => {
                        let version = c.metadata.get("map_version").and_then(|v| v.parse().ok());
                        let hash = c.metadata.get("content_hash").cloned();
                        match (mapper.as_ref(), version, hash) {
                            (Some(m), Some(v), Some(h)) if v >= m.map.version() => {
                                // checked when the replayed map reaches version v (now, or
                                // after the frame it follows, for a recorder that wrote the
                                // checkpoint before the frame)
                                checkpoints.insert(v, h);
                                check(m, &mut checkpoints, &mut report);
                            }
                            _ => report.checkpoints_skipped += 1,
                        }
                    }
                    mcap::records::Record::Metadata(m) if m.name == META_FINAL => {
                        report.recorded = Some(m.metadata);
                    }
                    mcap::records::Record::Message { header, data } => {
                        report.messages += 1;
                        let Some(&ch) = channels.get(&header.channel_id) else {
                            continue;
                        };
                        match ch {
                            Channel::CameraInfo => {
                                if let Some(info) = schemas::from_cdr_message::<CameraInfo>(&data) {
                                    pending.intrinsics = intrinsics_from_info(&info).ok();
                                }
                            }
                            Channel::Color => {
                                if let Some(img) = parse_image(&data) {
                                    pending.color = Some((img.stamp_ns, img.data.to_vec()));
                                }
                            }
                            Channel::Depth => {
                                report.frames += 1;
                                pending.depth = parse_image(&data).and_then(|img| {
                                    let d = match img.encoding {
                                        "16UC1" => Depth::U16(
                                            img.data
                                                .chunks_exact(2)
                                                .map(|c| u16::from_le_bytes([c[0], c[1]]))
                                                .collect(),
                                        ),
                                        "32FC1" => Depth::F32(
                                            img.data
                                                .chunks_exact(4)
                                                .map(|c| {
                                                    f32::from_le_bytes([c[0], c[1], c[2], c[3]])
                                                })
                                                .collect(),
                                        ),
                                        _ => return None,
                                    };
                                    let _ = (img.width, img.height);
                                    Some((img.stamp_ns, d))
                                });
                            }
                            Channel::Integrated => {
                                let Some(m) = mapper.as_mut() else {
                                    return Err(ReplayError::NoConfig(path.to_owned()));
                                };
                                let pose = schemas::from_cdr_message::<TfMessage>(&data)
                                    .as_ref()
                                    .and_then(pose_of);
                                let Some((stamp, world_from_camera)) = pose else {
                                    report.unmatched += 1;
                                    continue;
                                };
                                let (Some(k), Some((cs, color)), Some((ds, depth))) =
                                    (pending.intrinsics, &pending.color, &pending.depth)
                                else {
                                    report.unmatched += 1;
                                    continue;
                                };
                                if *cs != stamp || *ds != stamp {
                                    report.unmatched += 1;
                                    continue;
                                }
                                if let Some(rate) = options.rate {
                                    wait(clock, &mut pace, stamp, rate);
                                }
                                let frame = DepthFrame {
                                    intrinsics: k,
                                    world_from_camera,
                                    depth: match depth {
                                        Depth::U16(d) => DepthImage::U16 {
                                            data: d,
                                            metres_per_unit: 0.001,
                                        },
                                        Depth::F32(d) => DepthImage::F32(d),
                                    },
                                    color: Some(color),
                                };
                                let t0 = clock.now();
                                let result = m.integrator.integrate(&mut m.map, &frame);
                                report.integrate_time += duration_between(t0, clock.now());
                                if result.is_ok() {
                                    report.integrated += 1;
                                    check(m, &mut checkpoints, &mut report);
                                } else {
                                    report.refused += 1;
                                }
                            }
                            _ => {}
                        }
                    }
                    _ => {}
                }
            }
        }
    }
    let Some(m) = mapper else {
        return Err(ReplayError::NoConfig(path.to_owned()));
    };
    report.checkpoints_skipped += checkpoints.len() as u64;
    report.content_hash = hex(&m.map.content_hash());
    report.map_version = m.map.version();
    report.elapsed = duration_between(started, clock.now());
    Ok(report)
}

/// Checks the checkpoint at the map's version, if there is one, and drops those it passed.
fn check(m: &Mapper, checkpoints: &mut BTreeMap<u64, String>, report: &mut ReplayReport) {
    let v = m.map.version();
    while let Some(entry) = checkpoints.first_entry() {
        if *entry.key() > v {
            break;
        }
        let (cv, hash) = entry.remove_entry();
        if cv < v {
            report.checkpoints_skipped += 1;
        } else if hash == hex(&m.map.content_hash()) {
            report.checkpoints_equal += 1;
        } else {
            report.checkpoints_different += 1;
            report.first_difference.get_or_insert(v);
        }
    }
}

/// Sleeps until the frame stamped `stamp` is due at `rate` times the recorded pace.
fn wait(clock: &dyn Clock, pace: &mut Option<(i64, Timestamp)>, stamp: i64, rate: f64) {
    let now = clock.now();
    let &mut (s0, w0) = pace.get_or_insert((stamp, now));
    let recorded = Duration::from_nanos(u64::try_from(stamp - s0).unwrap_or(0));
    let due = recorded.div_f64(rate.max(1e-6));
    let spent = duration_between(w0, now);
    if let Some(left) = due.checked_sub(spent) {
        std::thread::sleep(left);
    }
}
