//! A brain that answers from a recording ([`super::record`]): the recorded replies and errors,
//! in order, offline and deterministic (the latency and usage are the recorded ones too).
//!
//! Each robot's requests are answered from that robot's exchanges, in their recorded order, so
//! a server that ran several robots at once replays the same whichever robot asks first (their
//! requests interleave differently from run to run). A recording without robot ids (older
//! files) is one sequence for whichever robot asks.
//!
//! A request whose purpose differs from the robot's next recorded one means the run has left
//! the recording's path: it is [`BrainError::Unavailable`] with both purposes named, and the
//! recording does not advance. With [`ReplayBrain::strict`], the request's text must also be
//! the recorded text.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Mutex, PoisonError};
use std::time::Duration;

use base64::Engine as _;
use serde_json::Value;

use super::record::{RecordError, TOPIC_EXCHANGE, TOPIC_IMAGE};
use super::{Brain, BrainError, BrainFuture, ChatReply, ChatRequest, Part, Purpose, Usage};

/// One recorded exchange.
#[derive(Debug, Clone)]
pub struct Recorded {
    /// The robot whose episode asked (empty in recordings that did not say).
    pub robot_id: String,
    /// The request's purpose.
    pub purpose: Purpose,
    /// The request's text parts, joined by newlines.
    pub text: String,
    /// The answer, or the error the brain gave.
    pub outcome: Result<ChatReply, RecordedError>,
    /// The whole record as written.
    pub raw: Value,
}

/// A recorded [`BrainError`] (cloneable).
#[derive(Debug, Clone, PartialEq)]
pub enum RecordedError {
    /// [`BrainError::Timeout`].
    Timeout {
        /// The timeout.
        timeout: Duration,
        /// Attempts made.
        attempts: u32,
    },
    /// [`BrainError::Exhausted`].
    Exhausted {
        /// Attempts made.
        attempts: u32,
        /// The last failure.
        last: String,
    },
    /// [`BrainError::Refused`].
    Refused(String),
    /// [`BrainError::Unavailable`].
    Unavailable(String),
}

impl From<&RecordedError> for BrainError {
    fn from(e: &RecordedError) -> Self {
        match e.clone() {
            RecordedError::Timeout { timeout, attempts } => Self::Timeout { timeout, attempts },
            RecordedError::Exhausted { attempts, last } => Self::Exhausted { attempts, last },
            RecordedError::Refused(m) => Self::Refused(m),
            RecordedError::Unavailable(m) => Self::Unavailable(m),
        }
    }
}

/// A recorded image.
#[derive(Debug, Clone)]
pub struct RecordedImage {
    /// Its label (`"bev"`, `"view 0"`, …).
    pub label: String,
    /// The PNG.
    pub png: Vec<u8>,
    /// Its SHA-256, hex.
    pub sha256: String,
}

/// The brain that answers from a recording.
#[derive(Debug)]
pub struct ReplayBrain {
    path: PathBuf,
    exchanges: Vec<Recorded>,
    images: Vec<RecordedImage>,
    /// Each robot's exchanges (indices into `exchanges`, in order).
    by_robot: BTreeMap<String, Vec<usize>>,
    /// How many of each robot's exchanges were replayed.
    next: Mutex<BTreeMap<String, usize>>,
    strict: bool,
}

/// The text parts of a request, joined by newlines.
pub fn request_text(request: &ChatRequest) -> String {
    let mut out = Vec::new();
    for m in &request.messages {
        for p in &m.parts {
            if let Part::Text(t) = p {
                out.push(t.as_str());
            }
        }
    }
    out.join("\n")
}

fn recorded_text(raw: &Value) -> String {
    let mut out = Vec::new();
    for m in raw["messages"].as_array().into_iter().flatten() {
        for p in m["parts"].as_array().into_iter().flatten() {
            if p["type"] == "text"
                && let Some(t) = p["text"].as_str()
            {
                out.push(t);
            }
        }
    }
    out.join("\n")
}

fn attempts(v: &Value) -> u32 {
    v["attempts"]
        .as_u64()
        .and_then(|a| u32::try_from(a).ok())
        .unwrap_or(1)
}

fn parse_exchange(raw: Value) -> Result<Recorded, String> {
    let purpose: Purpose = serde_json::from_value(raw["purpose"].clone())
        .map_err(|e| format!("bad purpose {}: {e}", raw["purpose"]))?;
    let outcome = if raw["reply"].is_object() {
        let r = &raw["reply"];
        let usage: Usage = serde_json::from_value(r["usage"].clone()).unwrap_or_default();
        Ok(ChatReply {
            text: r["text"].as_str().ok_or("reply without text")?.to_owned(),
            model: r["model"].as_str().unwrap_or_default().to_owned(),
            usage,
            latency: Duration::from_secs_f64(r["latency_s"].as_f64().unwrap_or(0.0).max(0.0)),
            attempts: attempts(r),
        })
    } else {
        let e = &raw["error"];
        let message = e["message"].as_str().unwrap_or_default().to_owned();
        Err(match e["kind"].as_str() {
            Some("timeout") => RecordedError::Timeout {
                timeout: Duration::from_secs_f64(e["timeout_s"].as_f64().unwrap_or(0.0).max(0.0)),
                attempts: attempts(e),
            },
            Some("exhausted") => RecordedError::Exhausted {
                attempts: attempts(e),
                last: message,
            },
            Some("refused") => RecordedError::Refused(message),
            Some("unavailable") => RecordedError::Unavailable(message),
            other => return Err(format!("neither a reply nor a known error ({other:?})")),
        })
    };
    Ok(Recorded {
        robot_id: raw["robot_id"].as_str().unwrap_or_default().to_owned(),
        purpose,
        text: recorded_text(&raw),
        outcome,
        raw,
    })
}

impl ReplayBrain {
    /// Reads the recording at `path`.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, RecordError> {
        let path = path.as_ref().to_path_buf();
        let bytes = std::fs::read(&path).map_err(|source| RecordError::Io {
            path: path.clone(),
            source,
        })?;
        let format = |message: String| RecordError::Format {
            path: path.clone(),
            message,
        };
        let stream = mcap::MessageStream::new(&bytes).map_err(|source| RecordError::Mcap {
            path: path.clone(),
            what: "opening",
            source,
        })?;
        let mut exchanges = Vec::new();
        let mut images = Vec::new();
        for m in stream {
            let m = m.map_err(|source| RecordError::Mcap {
                path: path.clone(),
                what: "reading a message",
                source,
            })?;
            let topic = m.channel.topic.as_str();
            if topic != TOPIC_EXCHANGE && topic != TOPIC_IMAGE {
                continue;
            }
            let v: Value = serde_json::from_slice(&m.data)
                .map_err(|e| format(format!("a {topic} message is not JSON: {e}")))?;
            if topic == TOPIC_IMAGE {
                let png = base64::engine::general_purpose::STANDARD
                    .decode(v["data"].as_str().unwrap_or_default())
                    .map_err(|e| format(format!("an image is not base64: {e}")))?;
                images.push(RecordedImage {
                    label: v["frame_id"].as_str().unwrap_or_default().to_owned(),
                    sha256: v["sha256"].as_str().unwrap_or_default().to_owned(),
                    png,
                });
            } else {
                let n = exchanges.len();
                exchanges
                    .push(parse_exchange(v).map_err(|e| format(format!("exchange {n}: {e}")))?);
            }
        }
        let mut by_robot: BTreeMap<String, Vec<usize>> = BTreeMap::new();
        for (i, e) in exchanges.iter().enumerate() {
            by_robot.entry(e.robot_id.clone()).or_default().push(i);
        }
        Ok(Self {
            path,
            exchanges,
            images,
            by_robot,
            next: Mutex::new(BTreeMap::new()),
            strict: false,
        })
    }

    /// Also requires each request's text to be the recorded text.
    #[must_use]
    pub fn strict(mut self, strict: bool) -> Self {
        self.strict = strict;
        self
    }

    /// The recorded exchanges, in order.
    pub fn exchanges(&self) -> &[Recorded] {
        &self.exchanges
    }

    /// The recorded images (each distinct PNG once), in order.
    pub fn images(&self) -> &[RecordedImage] {
        &self.images
    }

    /// Exchanges not replayed yet.
    pub fn remaining(&self) -> usize {
        let next = self.next.lock().unwrap_or_else(PoisonError::into_inner);
        self.exchanges
            .len()
            .saturating_sub(next.values().sum::<usize>())
    }

    /// Whose exchanges answer `robot_id`: its own, or the one sequence of a recording without
    /// robot ids.
    fn sequence_of(&self, robot_id: &str) -> Option<(&str, &[usize])> {
        if let Some((k, v)) = self.by_robot.get_key_value(robot_id) {
            return Some((k.as_str(), v.as_slice()));
        }
        match self.by_robot.get_key_value("") {
            Some((k, v)) if self.by_robot.len() == 1 => Some((k.as_str(), v.as_slice())),
            _ => None,
        }
    }

    fn answer(&self, request: &ChatRequest) -> Result<ChatReply, BrainError> {
        let who = if request.robot_id.is_empty() {
            String::new()
        } else {
            format!(" of robot {:?}", request.robot_id)
        };
        let Some((key, sequence)) = self.sequence_of(&request.robot_id) else {
            let robots: Vec<&str> = self.by_robot.keys().map(String::as_str).collect();
            return Err(BrainError::Unavailable(format!(
                "replay of {}: no recorded exchanges{who}; the recording has robots {robots:?}",
                self.path.display()
            )));
        };
        let mut next = self.next.lock().unwrap_or_else(PoisonError::into_inner);
        let i = next.get(key).copied().unwrap_or(0);
        let Some(rec) = sequence.get(i).map(|&at| &self.exchanges[at]) else {
            return Err(BrainError::Unavailable(format!(
                "replay of {}: no recorded answer left for request {i}{who} ({:?}); the \
                 recording holds {} exchanges for it",
                self.path.display(),
                request.purpose,
                sequence.len()
            )));
        };
        if rec.purpose != request.purpose {
            return Err(BrainError::Unavailable(format!(
                "replay of {}: request {i}{who} is for {:?} but the recording has {:?} there; the \
                 run has left the recorded path",
                self.path.display(),
                request.purpose,
                rec.purpose
            )));
        }
        if self.strict && rec.text != request_text(request) {
            return Err(BrainError::Unavailable(format!(
                "replay of {}: request {i}{who} ({:?}) has other text than the recorded one; the \
                 run has left the recorded path",
                self.path.display(),
                request.purpose
            )));
        }
        next.insert(key.to_owned(), i + 1);
        rec.outcome.clone().map_err(|e| BrainError::from(&e))
    }
}

impl Brain for ReplayBrain {
    fn name(&self) -> String {
        format!("replay:{}", self.path.display())
    }

    fn complete<'a>(&'a self, request: &'a ChatRequest) -> BrainFuture<'a> {
        let result = self.answer(request);
        Box::pin(async move { result })
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;
    use crate::brain::record::RecordingBrain;
    use crate::brain::{Message, Role};
    use crate::link::SystemClock;

    /// A brain answering from a fixed list (the recorder's input; the real client is tested
    /// against a real HTTP server in gta-tests).
    #[derive(Debug)]
    struct Listed(Mutex<Vec<Result<ChatReply, RecordedError>>>);

    impl Brain for Listed {
        fn name(&self) -> String {
            "listed".into()
        }

        fn complete<'a>(&'a self, _: &'a ChatRequest) -> BrainFuture<'a> {
            let r = self
                .0
                .lock()
                .unwrap_or_else(PoisonError::into_inner)
                .remove(0);
            Box::pin(async move { r.map_err(|e| BrainError::from(&e)) })
        }
    }

    fn reply(text: &str) -> ChatReply {
        ChatReply {
            text: text.into(),
            model: "m".into(),
            usage: Usage {
                prompt_tokens: 10,
                completion_tokens: 3,
            },
            latency: Duration::from_millis(250),
            attempts: 2,
        }
    }

    fn request(purpose: Purpose, text: &str, png: &[u8]) -> ChatRequest {
        ChatRequest {
            robot_id: "r1".into(),
            purpose,
            messages: vec![Message {
                role: Role::User,
                parts: vec![
                    Part::Text(text.into()),
                    Part::Png {
                        label: "bev".into(),
                        bytes: Arc::from(png),
                    },
                ],
            }],
            schema: None,
            context: None,
        }
    }

    #[tokio::test]
    async fn record_then_replay() {
        let dir = std::env::temp_dir().join(format!("gta-replay-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let path = dir.join("brain.mcap");
        let listed = Listed(Mutex::new(vec![
            Ok(reply("{\"checklist\": [\"a\"]}")),
            Err(RecordedError::Timeout {
                timeout: Duration::from_secs(3),
                attempts: 4,
            }),
            Ok(reply("{\"x\": 1}")),
        ]));
        let rec =
            RecordingBrain::create(listed, &path, Arc::new(SystemClock::new())).expect("create");
        let reqs = [
            request(Purpose::Checklist, "decompose", b"png-a"),
            request(Purpose::Step, "step 1", b"png-b"),
            request(Purpose::Step, "step 2", b"png-b"),
        ];
        let mut live = Vec::new();
        for r in &reqs {
            live.push(rec.complete(r).await.map_err(|e| e.to_string()));
        }
        rec.finish().expect("finish");

        let replay = ReplayBrain::open(&path).expect("open").strict(true);
        assert_eq!(replay.exchanges().len(), 3);
        // The same PNG twice is stored once.
        assert_eq!(replay.images().len(), 2);
        assert_eq!(replay.images()[0].png, b"png-a");
        assert_eq!(replay.images()[1].label, "bev");
        for (r, l) in reqs.iter().zip(&live) {
            let got = replay.complete(r).await.map_err(|e| e.to_string());
            assert_eq!(&got, l);
        }
        let e = replay.complete(&reqs[0]).await.expect_err("nothing left");
        assert!(e.to_string().contains("no recorded answer left"), "{e}");

        let replay = ReplayBrain::open(&path).expect("open").strict(true);
        let e = replay
            .complete(&reqs[1])
            .await
            .expect_err("purpose differs");
        assert!(
            e.to_string().contains("Step") && e.to_string().contains("Checklist"),
            "{e}"
        );
        assert_eq!(replay.remaining(), 3, "a mismatch does not advance");
        let e = replay
            .complete(&request(Purpose::Checklist, "other text", b"png-a"))
            .await
            .expect_err("text differs");
        assert!(
            e.to_string().contains("other text than the recorded"),
            "{e}"
        );
        std::fs::remove_dir_all(&dir).expect("cleanup");
    }

    fn from(robot: &str, purpose: Purpose, text: &str) -> ChatRequest {
        ChatRequest {
            robot_id: robot.into(),
            ..request(purpose, text, b"png")
        }
    }

    #[tokio::test]
    async fn several_robots_replay_their_own_exchanges_whatever_the_order() {
        let dir = std::env::temp_dir().join(format!("gta-replay-robots-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let path = dir.join("brain.mcap");
        // Recorded interleaved: a, b, a, b.
        let listed = Listed(Mutex::new(vec![
            Ok(reply("a checklist")),
            Ok(reply("b checklist")),
            Ok(reply("a step")),
            Ok(reply("b step")),
        ]));
        let rec =
            RecordingBrain::create(listed, &path, Arc::new(SystemClock::new())).expect("create");
        for (robot, purpose, text) in [
            ("a", Purpose::Checklist, "ca"),
            ("b", Purpose::Checklist, "cb"),
            ("a", Purpose::Step, "sa"),
            ("b", Purpose::Step, "sb"),
        ] {
            rec.complete(&from(robot, purpose, text))
                .await
                .expect("live");
        }
        rec.finish().expect("finish");

        // Replayed in another order: b first, then a.
        let replay = ReplayBrain::open(&path).expect("open").strict(true);
        assert_eq!(replay.exchanges()[1].robot_id, "b");
        for (robot, purpose, text, want) in [
            ("b", Purpose::Checklist, "cb", "b checklist"),
            ("b", Purpose::Step, "sb", "b step"),
            ("a", Purpose::Checklist, "ca", "a checklist"),
        ] {
            let got = replay
                .complete(&from(robot, purpose, text))
                .await
                .expect("replayed");
            assert_eq!(got.text, want);
        }
        assert_eq!(replay.remaining(), 1);
        let e = replay
            .complete(&from("b", Purpose::Step, "sb"))
            .await
            .expect_err("b has no more");
        assert!(e.to_string().contains("robot \"b\""), "{e}");
        let e = replay
            .complete(&from("c", Purpose::Checklist, "cc"))
            .await
            .expect_err("c was not recorded");
        assert!(e.to_string().contains("[\"a\", \"b\"]"), "{e}");
        let got = replay
            .complete(&from("a", Purpose::Step, "sa"))
            .await
            .expect("a's step");
        assert_eq!(got.text, "a step");
        assert_eq!(replay.remaining(), 0);

        // A recording without robot ids is one sequence for whoever asks.
        let old = dir.join("old.mcap");
        let listed = Listed(Mutex::new(vec![Ok(reply("only"))]));
        let rec =
            RecordingBrain::create(listed, &old, Arc::new(SystemClock::new())).expect("create");
        rec.complete(&from("", Purpose::Checklist, "c"))
            .await
            .expect("live");
        rec.finish().expect("finish");
        let replay = ReplayBrain::open(&old).expect("open");
        let got = replay
            .complete(&from("any", Purpose::Checklist, "c"))
            .await
            .expect("any robot");
        assert_eq!(got.text, "only");
        std::fs::remove_dir_all(&dir).expect("cleanup");
    }
}
