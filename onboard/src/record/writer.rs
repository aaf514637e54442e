//! The writer thread: serialises the queued items and writes them to the MCAP file.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::sync::mpsc::Receiver;

use gta_proto::ros::msgs::{
    Bytes, CameraInfo, Header, Image, Quaternion, TfMessage, Time, Transform, TransformStamped,
    Vector3,
};
use gta_proto::wire::Timestamp;
use nalgebra::Isometry3;

use super::schemas::{self, Channel, Log, POINT_FIELD_FLOAT32, PointCloud2, PointField};
use super::{Item, META_RECORDING, RecordError, RecorderOptions, Shared, enforce_quota};
use crate::ros2::capture::{CapturedFrame, DepthData};

/// A `Write + Seek` that counts the bytes written (the file's size so far).
struct Counting<W> {
    inner: W,
    pos: u64,
    shared: Arc<Shared>,
}

impl<W: Write> Write for Counting<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.pos += n as u64;
        self.shared.bytes.fetch_max(self.pos, Ordering::Relaxed);
        Ok(n)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

impl<W: Write + Seek> Seek for Counting<W> {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        self.pos = self.inner.seek(pos)?;
        Ok(self.pos)
    }
}

pub(super) struct Writer {
    mcap: Option<mcap::Writer<Counting<BufWriter<File>>>>,
    channels: BTreeMap<Channel, u16>,
    sequence: BTreeMap<Channel, u32>,
    shared: Arc<Shared>,
    path: PathBuf,
    dir: PathBuf,
    quota_bytes: u64,
    min_free_bytes: u64,
    quota_check_bytes: u64,
    next_check: u64,
}

fn mcap_err(what: &'static str) -> impl FnOnce(mcap::McapError) -> RecordError {
    move |source| RecordError::Mcap { what, source }
}

fn log_time(t: Timestamp) -> u64 {
    u64::try_from(i64::from(t)).unwrap_or(0)
}

fn ros_time(t: Timestamp) -> Time {
    Time::from_ns(i64::from(t))
}

fn transform(iso: &Isometry3<f64>) -> Transform {
    let t = iso.translation.vector;
    Transform {
        translation: Vector3 {
            x: t.x,
            y: t.y,
            z: t.z,
        },
        rotation: Quaternion::from_unit(&iso.rotation),
    }
}

impl Writer {
    pub(super) fn create(
        path: &Path,
        options: &RecorderOptions,
        metadata: BTreeMap<String, String>,
        shared: Arc<Shared>,
    ) -> Result<Self, RecordError> {
        let file = File::create_new(path).map_err(|source| RecordError::Io {
            what: "creating",
            path: path.to_owned(),
            source,
        })?;
        let sink = Counting {
            inner: BufWriter::with_capacity(1 << 20, file),
            pos: 0,
            shared: Arc::clone(&shared),
        };
        let mut mcap = mcap::WriteOptions::new()
            .profile("ros2")
            .library(concat!("gta-onboard ", env!("CARGO_PKG_VERSION")))
            .compression(Some(mcap::Compression::Zstd))
            .compression_level(options.compression_level)
            .chunk_size(Some(1 << 20))
            .create(sink)
            .map_err(mcap_err("creating the writer"))?;
        mcap.write_metadata(&mcap::records::Metadata {
            name: META_RECORDING.to_owned(),
            metadata,
        })
        .map_err(mcap_err("writing metadata"))?;
        let mut channels = BTreeMap::new();
        for c in Channel::ALL {
            let schema = mcap
                .add_schema(c.schema_name(), c.schema_encoding(), c.schema_data())
                .map_err(mcap_err("adding a schema"))?;
            let id = mcap
                .add_channel(schema, c.topic(), c.message_encoding(), &BTreeMap::new())
                .map_err(mcap_err("adding a channel"))?;
            channels.insert(c, id);
        }
        Ok(Self {
            mcap: Some(mcap),
            channels,
            sequence: BTreeMap::new(),
            shared,
            path: path.to_owned(),
            dir: options.dir.clone(),
            quota_bytes: options.quota_bytes,
            min_free_bytes: options.min_free_bytes,
            quota_check_bytes: options.quota_check_bytes.max(1),
            next_check: options.quota_check_bytes.max(1),
        })
    }

    /// Writes items until the queue closes, then finishes the file.
    pub(super) fn run(mut self, rx: &Receiver<Item>) {
        while let Ok(item) = rx.recv() {
            let size = item.size();
            if self.mcap.is_some() {
                if let Err(e) = self.item(item) {
                    self.stop(&e.to_string());
                }
            } else {
                // Stopped: what still comes is dropped.
                self.shared.dropped.fetch_add(1, Ordering::Relaxed);
            }
            self.shared.queued_bytes.fetch_sub(size, Ordering::Relaxed);
        }
        if let Some(mut m) = self.mcap.take()
            && let Err(e) = m.finish().and_then(|_| {
                let mut sink = m.into_inner();
                sink.flush().map_err(mcap::McapError::from)
            })
        {
            self.shared
                .set_error(format!("closing {}: {e}", self.path.display()));
        }
    }

    /// Stops recording: closes the file as far as possible and records why.
    fn stop(&mut self, why: &str) {
        self.shared.set_error(format!(
            "recording to {} stopped: {why}",
            self.path.display()
        ));
        if let Some(mut m) = self.mcap.take() {
            // Best effort: the disk may be full.
            let _ = m.finish();
        }
    }

    fn item(&mut self, item: Item) -> Result<(), RecordError> {
        match item {
            Item::Frame {
                frame,
                world_from_camera,
            } => self.frame(&frame, world_from_camera.as_ref())?,
            Item::Tf { stamp, transforms } => {
                let msg = TfMessage {
                    transforms: transforms
                        .iter()
                        .map(|(parent, child, iso)| TransformStamped {
                            header: Header {
                                stamp: ros_time(stamp),
                                frame_id: (*parent).to_owned(),
                            },
                            child_frame_id: child.clone(),
                            transform: transform(iso),
                        })
                        .collect(),
                };
                self.write(Channel::Tf, stamp, &schemas::cdr_message(&msg))?;
            }
            Item::Points { stamp, data } => {
                let fields = ["x", "y", "z", "rgb"]
                    .iter()
                    .zip(0u32..)
                    .map(|(name, i)| PointField {
                        name: (*name).to_owned(),
                        offset: 4 * i,
                        datatype: POINT_FIELD_FLOAT32,
                        count: 1,
                    })
                    .collect();
                let n = u32::try_from(data.len() / 16).unwrap_or(u32::MAX);
                let msg = PointCloud2 {
                    header: Header {
                        stamp: ros_time(stamp),
                        frame_id: schemas::WORLD_FRAME.to_owned(),
                    },
                    height: 1,
                    width: n,
                    fields,
                    is_bigendian: false,
                    point_step: 16,
                    row_step: n.saturating_mul(16),
                    data: Bytes(data),
                    is_dense: true,
                };
                self.write(Channel::MapPoints, stamp, &schemas::cdr_message(&msg))?;
            }
            Item::Proto {
                channel,
                stamp,
                bytes,
            } => self.write(channel, stamp, &bytes)?,
            Item::Log {
                stamp,
                level,
                name,
                msg,
            } => {
                let log = Log {
                    stamp: ros_time(stamp),
                    level: level.code(),
                    name,
                    msg,
                    ..Log::default()
                };
                self.write(Channel::Log, stamp, &schemas::cdr_message(&log))?;
            }
            Item::Meta {
                name,
                mut metadata,
                final_counts,
            } => {
                if final_counts {
                    let s = &self.shared;
                    metadata.insert(
                        "dropped".to_owned(),
                        s.dropped.load(Ordering::Relaxed).to_string(),
                    );
                    metadata.insert(
                        "dropped_integrated".to_owned(),
                        s.dropped_integrated.load(Ordering::Relaxed).to_string(),
                    );
                }
                if let Some(m) = self.mcap.as_mut() {
                    m.write_metadata(&mcap::records::Metadata {
                        name: name.to_owned(),
                        metadata,
                    })
                    .map_err(mcap_err("writing metadata"))?;
                }
            }
        }
        self.check_quota()
    }

    fn check_quota(&mut self) -> Result<(), RecordError> {
        let pos = self.shared.bytes.load(Ordering::Relaxed);
        if pos < self.next_check {
            return Ok(());
        }
        self.next_check = pos + self.quota_check_bytes;
        let deleted = enforce_quota(
            &self.dir,
            Some((&self.path, pos)),
            self.quota_bytes,
            self.min_free_bytes,
        )?;
        self.shared
            .deleted_files
            .fetch_add(deleted, Ordering::Relaxed);
        Ok(())
    }

    fn frame(
        &mut self,
        frame: &CapturedFrame,
        world_from_camera: Option<&Isometry3<f64>>,
    ) -> Result<(), RecordError> {
        let k = frame.intrinsics;
        let stamp = frame.stamp;
        let frame_id = if frame.frame_id.is_empty() {
            schemas::CAMERA_FRAME.to_owned()
        } else {
            frame.frame_id.clone()
        };
        let header = Header {
            stamp: ros_time(stamp),
            frame_id: frame_id.clone(),
        };
        let info = CameraInfo {
            header: header.clone(),
            height: k.height,
            width: k.width,
            distortion_model: "plumb_bob".to_owned(),
            d: vec![0.0; 5],
            k: [k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [
                k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
            ],
            ..CameraInfo::default()
        };
        self.write(Channel::CameraInfo, stamp, &schemas::cdr_message(&info))?;
        let color = Image {
            header: header.clone(),
            height: k.height,
            width: k.width,
            encoding: "rgb8".to_owned(),
            is_bigendian: 0,
            step: 3 * k.width,
            data: Bytes(frame.color.clone()),
        };
        self.write(Channel::Color, stamp, &schemas::cdr_message(&color))?;
        let (encoding, step, data) = match &frame.depth {
            DepthData::Millimetres(d) => (
                "16UC1",
                2 * k.width,
                d.iter().flat_map(|v| v.to_le_bytes()).collect(),
            ),
            DepthData::Metres(d) => (
                "32FC1",
                4 * k.width,
                d.iter().flat_map(|v| v.to_le_bytes()).collect(),
            ),
        };
        let depth = Image {
            header,
            height: k.height,
            width: k.width,
            encoding: encoding.to_owned(),
            is_bigendian: 0,
            step,
            data: Bytes(data),
        };
        self.write(Channel::Depth, stamp, &schemas::cdr_message(&depth))?;
        if let Some(pose) = world_from_camera {
            let msg = TfMessage {
                transforms: vec![TransformStamped {
                    header: Header {
                        stamp: ros_time(stamp),
                        frame_id: schemas::WORLD_FRAME.to_owned(),
                    },
                    child_frame_id: frame_id,
                    transform: transform(pose),
                }],
            };
            self.write(Channel::Integrated, stamp, &schemas::cdr_message(&msg))?;
        }
        Ok(())
    }

    fn write(
        &mut self,
        channel: Channel,
        stamp: Timestamp,
        data: &[u8],
    ) -> Result<(), RecordError> {
        let Some(m) = self.mcap.as_mut() else {
            return Ok(());
        };
        let Some(&channel_id) = self.channels.get(&channel) else {
            return Ok(());
        };
        let seq = self.sequence.entry(channel).or_insert(0);
        *seq = seq.wrapping_add(1);
        let t = log_time(stamp);
        m.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id,
                sequence: *seq,
                log_time: t,
                publish_time: t,
            },
            data,
        )
        .map_err(mcap_err("writing a message"))?;
        self.shared.messages.fetch_add(1, Ordering::Relaxed);
        Ok(())
    }
}
