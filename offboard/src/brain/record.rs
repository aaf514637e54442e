//! Every request to a brain and its answer, recorded to MCAP ([`RecordingBrain`]).
//!
//! Two channels, both JSON with a JSON-Schema schema so a common viewer shows them:
//! - [`TOPIC_EXCHANGE`] (`gta.MllmExchange`): one message per request — purpose, the messages
//!   (text, and images by label, size and SHA-256), the answer schema, the reply (text, model,
//!   usage, latency, attempts) or the error, and the recorder's own timing.
//! - [`TOPIC_IMAGE`] (`foxglove.CompressedImage`): each distinct PNG once, base64, written just
//!   before the first exchange that uses it (a second turn repeats the first turn's images;
//!   they are not written again).
//!
//! Each exchange ends its chunk, so a crash loses at most the request in flight.
//! [`super::replay::ReplayBrain`] answers from such a file.

use std::collections::{BTreeMap, HashSet};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, PoisonError};

use base64::Engine as _;
use serde_json::{Value, json};

use super::{Brain, BrainError, BrainFuture, ChatReply, ChatRequest, Part, Usage};
use crate::link::Clock;

/// The exchange channel's topic.
pub const TOPIC_EXCHANGE: &str = "/mllm/exchange";
/// The image channel's topic.
pub const TOPIC_IMAGE: &str = "/mllm/image";
/// The exchange schema's name.
pub const SCHEMA_EXCHANGE: &str = "gta.MllmExchange";
/// The version of the exchange layout, in the file's metadata.
pub const FORMAT_VERSION: u32 = 1;

/// Why a recording cannot be written or read.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// The file.
    #[error("{path}: {source}")]
    Io {
        /// The recording.
        path: PathBuf,
        /// What the OS said.
        source: std::io::Error,
    },
    /// The MCAP layer.
    #[error("{path}: MCAP error while {what}: {source}")]
    Mcap {
        /// The recording.
        path: PathBuf,
        /// What was being done.
        what: &'static str,
        /// What the MCAP library said.
        source: mcap::McapError,
    },
    /// A record that is not what this version writes.
    #[error("{path}: {message}")]
    Format {
        /// The recording.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
}

/// The JSON Schema of an exchange message.
pub fn exchange_schema() -> Value {
    let usage = json!({
        "type": "object",
        "properties": {
            "prompt_tokens": {"type": "integer"},
            "completion_tokens": {"type": "integer"}
        }
    });
    json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": SCHEMA_EXCHANGE,
        "type": "object",
        "required": ["seq", "brain", "purpose", "messages", "request_ns", "answer_ns"],
        "properties": {
            "seq": {"type": "integer", "description": "0-based request number in this file"},
            "robot_id": {"type": "string", "description": "the robot whose episode asked"},
            "brain": {"type": "string"},
            "purpose": {"type": "string", "enum": ["checklist", "step", "propose", "rollouts"]},
            "messages": {"type": "array", "items": {
                "type": "object",
                "properties": {
                    "role": {"type": "string"},
                    "parts": {"type": "array", "items": {
                        "type": "object",
                        "properties": {
                            "type": {"type": "string", "enum": ["text", "image"]},
                            "text": {"type": "string"},
                            "label": {"type": "string"},
                            "bytes": {"type": "integer"},
                            "sha256": {"type": "string"}
                        }
                    }}
                }
            }},
            "schema_name": {"type": ["string", "null"]},
            "schema": {"description": "the answer's JSON schema, or null"},
            "context": {"type": ["object", "null"], "properties": {
                "position": {"type": "array", "items": {"type": "number"}},
                "yaw_rad": {"type": "number"}
            }},
            "reply": {"type": ["object", "null"], "properties": {
                "text": {"type": "string"},
                "model": {"type": "string"},
                "usage": usage,
                "latency_s": {"type": "number"},
                "attempts": {"type": "integer"}
            }},
            "error": {"type": ["object", "null"], "properties": {
                "kind": {"type": "string", "enum": ["timeout", "exhausted", "refused", "unavailable"]},
                "message": {"type": "string"},
                "attempts": {"type": "integer"},
                "timeout_s": {"type": "number"}
            }},
            "request_ns": {"type": "integer"},
            "answer_ns": {"type": "integer"}
        }
    })
}

/// The JSON Schema of Foxglove's `CompressedImage` in JSON encoding (`data` in base64), with
/// the image's SHA-256 as an extra field.
fn image_schema() -> Value {
    json!({
        "title": "foxglove.CompressedImage",
        "type": "object",
        "properties": {
            "timestamp": {"type": "object", "properties": {
                "sec": {"type": "integer"}, "nsec": {"type": "integer"}
            }},
            "frame_id": {"type": "string"},
            "data": {"type": "string", "contentEncoding": "base64"},
            "format": {"type": "string"},
            "sha256": {"type": "string"}
        }
    })
}

/// The lowercase hex SHA-256 of `bytes`.
pub fn sha256_hex(bytes: &[u8]) -> String {
    use std::fmt::Write as _;
    let d = ring::digest::digest(&ring::digest::SHA256, bytes);
    let mut s = String::with_capacity(64);
    for b in d.as_ref() {
        let _ = write!(s, "{b:02x}");
    }
    s
}

/// The error as recorded.
pub(crate) fn error_json(e: &BrainError) -> Value {
    match e {
        BrainError::Timeout { timeout, attempts } => json!({
            "kind": "timeout", "message": e.to_string(), "attempts": attempts,
            "timeout_s": timeout.as_secs_f64()
        }),
        BrainError::Exhausted { attempts, last } => json!({
            "kind": "exhausted", "message": last, "attempts": attempts
        }),
        BrainError::Refused(m) => json!({"kind": "refused", "message": m}),
        BrainError::Unavailable(m) => json!({"kind": "unavailable", "message": m}),
    }
}

fn reply_json(r: &ChatReply) -> Value {
    json!({
        "text": r.text,
        "model": r.model,
        "usage": r.usage,
        "latency_s": r.latency.as_secs_f64(),
        "attempts": r.attempts,
    })
}

struct Sink {
    writer: mcap::Writer<BufWriter<File>>,
    exchange: u16,
    image: u16,
    seq: u32,
    images_written: HashSet<String>,
}

/// A brain that records every request and answer of the brain it wraps, and forwards them
/// unchanged.
pub struct RecordingBrain<B> {
    inner: B,
    path: PathBuf,
    clock: Arc<dyn Clock>,
    sink: Mutex<Option<Sink>>,
    error: Mutex<Option<String>>,
}

impl<B: std::fmt::Debug> std::fmt::Debug for RecordingBrain<B> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RecordingBrain")
            .field("inner", &self.inner)
            .field("path", &self.path)
            .finish_non_exhaustive()
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

impl<B: Brain> RecordingBrain<B> {
    /// Records `inner`'s traffic into a new file at `path` (replaced if it exists).
    pub fn create(
        inner: B,
        path: impl AsRef<Path>,
        clock: Arc<dyn Clock>,
    ) -> Result<Self, RecordError> {
        let path = path.as_ref().to_path_buf();
        let mcap_err = |what| {
            let path = path.clone();
            move |source| RecordError::Mcap { path, what, source }
        };
        let file = File::create(&path).map_err(|source| RecordError::Io {
            path: path.clone(),
            source,
        })?;
        let mut writer = mcap::WriteOptions::new()
            .profile("")
            .library(concat!("gta-offboard ", env!("CARGO_PKG_VERSION")))
            .compression(Some(mcap::Compression::Zstd))
            .create(BufWriter::new(file))
            .map_err(mcap_err("creating the writer"))?;
        writer
            .write_metadata(&mcap::records::Metadata {
                name: "gta.mllm".into(),
                metadata: BTreeMap::from([
                    ("format_version".into(), FORMAT_VERSION.to_string()),
                    ("brain".into(), inner.name()),
                ]),
            })
            .map_err(mcap_err("writing metadata"))?;
        let schema = writer
            .add_schema(
                SCHEMA_EXCHANGE,
                "jsonschema",
                exchange_schema().to_string().as_bytes(),
            )
            .map_err(mcap_err("adding a schema"))?;
        let exchange = writer
            .add_channel(schema, TOPIC_EXCHANGE, "json", &BTreeMap::new())
            .map_err(mcap_err("adding a channel"))?;
        let schema = writer
            .add_schema(
                "foxglove.CompressedImage",
                "jsonschema",
                image_schema().to_string().as_bytes(),
            )
            .map_err(mcap_err("adding a schema"))?;
        let image = writer
            .add_channel(schema, TOPIC_IMAGE, "json", &BTreeMap::new())
            .map_err(mcap_err("adding a channel"))?;
        Ok(Self {
            inner,
            path,
            clock,
            sink: Mutex::new(Some(Sink {
                writer,
                exchange,
                image,
                seq: 0,
                images_written: HashSet::new(),
            })),
            error: Mutex::new(None),
        })
    }

    /// The wrapped brain.
    pub fn inner(&self) -> &B {
        &self.inner
    }

    /// The recording's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The first error writing the recording, if any (answers are forwarded regardless).
    pub fn record_error(&self) -> Option<String> {
        lock(&self.error).clone()
    }

    /// Writes the file's summary and closes it; later requests are forwarded unrecorded.
    /// Also reports an earlier write error.
    pub fn finish(&self) -> Result<(), RecordError> {
        if let Some(mut sink) = lock(&self.sink).take() {
            sink.writer.finish().map_err(|source| RecordError::Mcap {
                path: self.path.clone(),
                what: "finishing",
                source,
            })?;
        }
        match self.record_error() {
            Some(message) => Err(RecordError::Format {
                path: self.path.clone(),
                message: format!("a request could not be recorded: {message}"),
            }),
            None => Ok(()),
        }
    }

    fn write(
        &self,
        request: &ChatRequest,
        result: &Result<ChatReply, BrainError>,
        request_ns: i64,
        answer_ns: i64,
    ) -> Result<(), mcap::McapError> {
        let mut guard = lock(&self.sink);
        let Some(sink) = guard.as_mut() else {
            return Ok(());
        };
        let log_time = u64::try_from(request_ns).unwrap_or(0);
        let mut messages = Vec::with_capacity(request.messages.len());
        for m in &request.messages {
            let mut parts = Vec::with_capacity(m.parts.len());
            for p in &m.parts {
                match p {
                    Part::Text(t) => parts.push(json!({"type": "text", "text": t})),
                    Part::Png { label, bytes } => {
                        let sha = sha256_hex(bytes);
                        if sink.images_written.insert(sha.clone()) {
                            let msg = json!({
                                "timestamp": {
                                    "sec": request_ns.div_euclid(1_000_000_000),
                                    "nsec": request_ns.rem_euclid(1_000_000_000),
                                },
                                "frame_id": label,
                                "data": base64::engine::general_purpose::STANDARD.encode(bytes),
                                "format": "png",
                                "sha256": sha,
                            });
                            sink.writer.write_to_known_channel(
                                &mcap::records::MessageHeader {
                                    channel_id: sink.image,
                                    sequence: sink.seq,
                                    log_time,
                                    publish_time: log_time,
                                },
                                msg.to_string().as_bytes(),
                            )?;
                        }
                        parts.push(json!({
                            "type": "image", "label": label, "bytes": bytes.len(), "sha256": sha
                        }));
                    }
                }
            }
            messages.push(json!({"role": m.role, "parts": parts}));
        }
        let (reply, error) = match result {
            Ok(r) => (reply_json(r), Value::Null),
            Err(e) => (Value::Null, error_json(e)),
        };
        let record = json!({
            "seq": sink.seq,
            "robot_id": request.robot_id,
            "brain": self.inner.name(),
            "purpose": request.purpose,
            "messages": messages,
            "schema_name": request.schema.as_ref().map(|s| s.name.clone()),
            "schema": request.schema.as_ref().map(|s| s.schema.clone()),
            "context": request.context.map(|c| json!({
                "position": c.position, "yaw_rad": c.yaw_rad
            })),
            "reply": reply,
            "error": error,
            "request_ns": request_ns,
            "answer_ns": answer_ns,
        });
        sink.writer.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: sink.exchange,
                sequence: sink.seq,
                log_time: u64::try_from(answer_ns).unwrap_or(log_time),
                publish_time: log_time,
            },
            record.to_string().as_bytes(),
        )?;
        sink.seq += 1;
        // Ends the chunk and flushes: the exchange is on disk.
        sink.writer.flush()
    }
}

impl<B> Drop for RecordingBrain<B> {
    fn drop(&mut self) {
        if let Some(mut sink) = self.sink.get_mut().ok().and_then(Option::take) {
            // Nothing to report to in a drop; `finish` is the checked way.
            let _ = sink.writer.finish();
        }
    }
}

impl<B: Brain> Brain for RecordingBrain<B> {
    fn name(&self) -> String {
        self.inner.name()
    }

    fn cost_usd(&self, usage: Usage) -> Option<f64> {
        self.inner.cost_usd(usage)
    }

    fn complete<'a>(&'a self, request: &'a ChatRequest) -> BrainFuture<'a> {
        Box::pin(async move {
            let t0 = self.clock.now();
            let result = self.inner.complete(request).await;
            let t1 = self.clock.now();
            if let Err(e) = self.write(request, &result, t0.ns, t1.ns) {
                let mut err = lock(&self.error);
                if err.is_none() {
                    *err = Some(e.to_string());
                }
            }
            result
        })
    }
}
