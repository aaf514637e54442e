//! The model behind the reasoning, as one chat-completion interface.
//!
//! A step talks to its [`Brain`] in [`ChatRequest`]s: a few messages of text and PNG images,
//! optionally a JSON schema the answer must follow, and what the request is for. Every
//! implementation answers with text that goes through the same parsers
//! ([`crate::answer`]), so a brain that is not a model (the simulation-only oracle, the
//! replay of a recording) exercises everything but the model itself.
//!
//! Implementations (submodules): the OpenAI-compatible HTTP client, the replay of a recorded
//! session, and the oracle (privileged: it reads the episode's reference path; simulation only).

use std::fmt;
use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::time::Duration;

use crate::render::bev::BevTransform;

pub mod openai;
pub mod oracle;
pub mod record;
pub mod replay;

/// Who says a message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// Instructions for the whole conversation.
    System,
    /// The server (prompt text and images).
    User,
    /// The model (its earlier answers, in a multi-turn step).
    Assistant,
}

/// One part of a message.
#[derive(Clone, PartialEq, Eq)]
pub enum Part {
    /// Text.
    Text(String),
    /// A PNG image; `label` names it in logs and transcripts (`"bev"`, `"view 0"`, …).
    Png {
        /// What the image is.
        label: String,
        /// The encoded PNG.
        bytes: Arc<[u8]>,
    },
}

impl fmt::Debug for Part {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Text(t) => f.debug_tuple("Text").field(&t.len()).finish(),
            Self::Png { label, bytes } => f
                .debug_struct("Png")
                .field("label", label)
                .field("bytes", &bytes.len())
                .finish(),
        }
    }
}

/// One message of a conversation.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Message {
    /// Who says it.
    pub role: Role,
    /// Text and images, in order.
    pub parts: Vec<Part>,
}

impl Message {
    /// A text-only message.
    pub fn text(role: Role, text: impl Into<String>) -> Self {
        Self {
            role,
            parts: vec![Part::Text(text.into())],
        }
    }
}

/// What a request is for (the parser its answer goes to).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Purpose {
    /// The checklist at the start of an episode ([`crate::answer::parse_checklist_answer`]).
    Checklist,
    /// A step asking for one move or stop ([`crate::answer::parse_step_answer`]).
    Step,
    /// The first turn of a counterfactual step ([`crate::answer::parse_proposal`]).
    Propose,
    /// The second turn of a counterfactual step, after the rollouts
    /// ([`crate::answer::parse_step_answer`]).
    Rollouts,
}

/// A JSON schema the answer must follow (OpenAI `response_format` `json_schema`).
#[derive(Debug, Clone, PartialEq)]
pub struct ResponseSchema {
    /// The schema's name (`[a-zA-Z0-9_-]`).
    pub name: String,
    /// The schema.
    pub schema: serde_json::Value,
}

/// What the server knows about the step a request belongs to. Not sent to a model; a brain
/// that computes its answer (the oracle) uses it to express a world point in the request's
/// images.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepContext {
    /// The robot's position, world metres.
    pub position: [f64; 3],
    /// The robot's heading, radians about world z from world x.
    pub yaw_rad: f64,
    /// The BEV image's world ↔ `[0, 1000]²` transform (the BEV is always image 1).
    pub bev: BevTransform,
}

/// One request to a brain.
#[derive(Debug, Clone)]
pub struct ChatRequest {
    /// The robot whose episode asks (recorded, so that a replay of several robots answers each
    /// from its own exchanges; empty where no robot is involved). Not sent to a model.
    pub robot_id: String,
    /// What it is for.
    pub purpose: Purpose,
    /// The conversation so far, ending with the server's message.
    pub messages: Vec<Message>,
    /// The answer's schema, where the request has one.
    pub schema: Option<ResponseSchema>,
    /// The step's context (`None` for the checklist request).
    pub context: Option<StepContext>,
}

/// Tokens a request used, as the provider reports them (zero when it does not).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Usage {
    /// Prompt (input) tokens.
    pub prompt_tokens: u64,
    /// Completion (output) tokens.
    pub completion_tokens: u64,
}

impl std::ops::AddAssign for Usage {
    fn add_assign(&mut self, rhs: Self) {
        self.prompt_tokens += rhs.prompt_tokens;
        self.completion_tokens += rhs.completion_tokens;
    }
}

/// A brain's answer.
#[derive(Debug, Clone, PartialEq)]
pub struct ChatReply {
    /// The answer's text (for the parsers).
    pub text: String,
    /// The model that answered, as the provider names it (or the brain's name).
    pub model: String,
    /// Tokens used.
    pub usage: Usage,
    /// Wall time of the request, retries included.
    pub latency: Duration,
    /// Attempts it took (1 when the first one answered).
    pub attempts: u32,
}

/// Why a brain gave no answer. The episode records it; a step whose brain fails holds the
/// robot.
#[derive(Debug, thiserror::Error)]
pub enum BrainError {
    /// No answer within the timeout, after every retry.
    #[error("the model did not answer within {timeout:?} ({attempts} attempts)")]
    Timeout {
        /// The per-request timeout.
        timeout: Duration,
        /// Attempts made.
        attempts: u32,
    },
    /// The provider kept refusing or failing (429, 5xx, connection errors) until the retries
    /// ran out.
    #[error("the model endpoint failed {attempts} times; last: {last}")]
    Exhausted {
        /// Attempts made.
        attempts: u32,
        /// The last failure.
        last: String,
    },
    /// An error retrying cannot fix (401, 400, a reply that is not a chat completion).
    #[error("the model endpoint refused the request: {0}")]
    Refused(String),
    /// The brain cannot answer this request at all (the oracle asked about a step without
    /// context, a replay with no recorded answer left).
    #[error("{0}")]
    Unavailable(String),
}

/// The future a brain returns.
pub type BrainFuture<'a> = Pin<Box<dyn Future<Output = Result<ChatReply, BrainError>> + Send + 'a>>;

/// A source of answers.
pub trait Brain: Send + Sync + fmt::Debug {
    /// A short name for logs, transcripts and the operator page (`"openai:gpt-4o"`,
    /// `"oracle (privileged)"`, `"replay:FILE"`).
    fn name(&self) -> String;

    /// Answers one request.
    fn complete<'a>(&'a self, request: &'a ChatRequest) -> BrainFuture<'a>;

    /// What `usage` costs with this brain, USD; `None` when it has no price (the oracle, a
    /// replay, a model configured without one).
    fn cost_usd(&self, usage: Usage) -> Option<f64> {
        let _ = usage;
        None
    }
}
