//! The OpenAI-compatible Chat Completions client: OpenAI, Google Gemini's OpenAI-compatible
//! endpoint, and self-hosted vLLM / `SGLang` / Ollama (serving Qwen3-VL, say).
//!
//! One request is one `POST {base_url}/chat/completions` over HTTP/1.1 (rustls with the ring
//! provider for `https`): the messages with images as base64 PNG data URLs, and a
//! `response_format` as strong as the provider supports — a strict JSON schema, else JSON mode,
//! else nothing. Whatever comes back goes to the parsers of [`crate::answer`], which also find
//! a JSON object inside prose, so a weaker mode still works.
//!
//! Failures: 429 (honouring `Retry-After`), 408, 5xx, connection errors and timeouts are
//! retried with exponential backoff and seeded jitter; any other status is
//! [`BrainError::Refused`] with the provider's message, at once. [`Accounting`] sums requests,
//! attempts, tokens, cost and latency; anyone holding it can snapshot it.
//!
//! The API key comes only from an environment variable; it is never logged, recorded or
//! `Debug`-printed.

use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

use base64::Engine as _;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use tokio::sync::Semaphore;

use super::{Brain, BrainError, BrainFuture, ChatReply, ChatRequest, Message, Part, Role, Usage};
use crate::link::Clock;
use gta_proto::clock::duration_between;

/// Environment variable overriding the base URL (issue 6's end-to-end runs use it).
pub const ENV_BASE_URL: &str = "GTA_MLLM_BASE_URL";
/// Environment variable overriding the model.
pub const ENV_MODEL: &str = "GTA_MLLM_MODEL";
/// Environment variable holding an API key that overrides the preset's.
pub const ENV_API_KEY: &str = "GTA_MLLM_API_KEY";
/// Environment variable naming the preset for [`OpenAiConfig::from_env`] (default: `openai`
/// without a base URL, `vllm` with one).
pub const ENV_PRESET: &str = "GTA_MLLM_PRESET";

/// The longest a prose error message from a provider is quoted.
const MESSAGE_MAX_CHARS: usize = 300;

/// A provider, with its defaults.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Preset {
    /// OpenAI's API.
    #[serde(rename = "openai")]
    OpenAi,
    /// Google Gemini through its OpenAI-compatible endpoint.
    #[serde(rename = "gemini")]
    Gemini,
    /// A vLLM server (`vllm serve`).
    #[serde(rename = "vllm")]
    Vllm,
    /// An `SGLang` server.
    #[serde(rename = "sglang")]
    Sglang,
    /// An Ollama server's OpenAI-compatible API.
    #[serde(rename = "ollama")]
    Ollama,
}

impl Preset {
    /// The base URL when the config gives none.
    pub fn default_base_url(self) -> &'static str {
        match self {
            Self::OpenAi => "https://api.openai.com/v1",
            Self::Gemini => "https://generativelanguage.googleapis.com/v1beta/openai",
            Self::Vllm => "http://127.0.0.1:8000/v1",
            Self::Sglang => "http://127.0.0.1:30000/v1",
            Self::Ollama => "http://127.0.0.1:11434/v1",
        }
    }

    /// The strongest `response_format` the provider accepts.
    pub fn response_format(self) -> ResponseFormat {
        match self {
            Self::OpenAi | Self::Gemini | Self::Vllm | Self::Sglang => ResponseFormat::JsonSchema,
            Self::Ollama => ResponseFormat::JsonObject,
        }
    }

    /// The environment variable the key is read from when the config names none.
    pub fn api_key_env(self) -> &'static str {
        match self {
            Self::OpenAi => "OPENAI_API_KEY",
            Self::Gemini => "GEMINI_API_KEY",
            Self::Vllm => "VLLM_API_KEY",
            Self::Sglang => "SGLANG_API_KEY",
            Self::Ollama => "OLLAMA_API_KEY",
        }
    }

    /// Whether the provider needs a key (a self-hosted server usually does not).
    pub fn key_required(self) -> bool {
        matches!(self, Self::OpenAi | Self::Gemini)
    }

    /// The request field limiting the answer's length.
    fn max_tokens_field(self) -> &'static str {
        match self {
            Self::OpenAi => "max_completion_tokens",
            _ => "max_tokens",
        }
    }

    /// The name in configs and in [`Brain::name`].
    pub fn as_str(self) -> &'static str {
        match self {
            Self::OpenAi => "openai",
            Self::Gemini => "gemini",
            Self::Vllm => "vllm",
            Self::Sglang => "sglang",
            Self::Ollama => "ollama",
        }
    }
}

impl std::str::FromStr for Preset {
    type Err = ConfigError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "openai" => Ok(Self::OpenAi),
            "gemini" => Ok(Self::Gemini),
            "vllm" => Ok(Self::Vllm),
            "sglang" => Ok(Self::Sglang),
            "ollama" => Ok(Self::Ollama),
            other => Err(ConfigError::Invalid(format!(
                "unknown preset {other:?} (expected openai, gemini, vllm, sglang or ollama)"
            ))),
        }
    }
}

/// How the answer's format is requested.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ResponseFormat {
    /// `{"type": "json_schema", …}` with the request's schema (strict where the schema allows).
    JsonSchema,
    /// `{"type": "json_object"}` (JSON mode).
    JsonObject,
    /// No `response_format`; the parsers find the JSON in the text.
    None,
}

/// Retry backoff: the `n`-th retry waits `min(max_s, initial_s · 2ⁿ)` scaled by a jitter factor
/// in `[0.5, 1]` drawn from `seed`, and at least what a 429's `Retry-After` asks.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Backoff {
    /// The first retry's delay before jitter, seconds.
    pub initial_s: f64,
    /// The longest delay before jitter, seconds.
    pub max_s: f64,
    /// The longest `Retry-After` honoured, seconds; a 429 asking for longer ends the retries.
    pub max_retry_after_s: f64,
    /// Seed of the jitter.
    pub seed: u64,
}

impl Default for Backoff {
    fn default() -> Self {
        Self {
            initial_s: 0.5,
            max_s: 20.0,
            max_retry_after_s: 120.0,
            seed: 0,
        }
    }
}

/// A model's price, USD per million tokens.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Price {
    /// Per million prompt (input) tokens.
    pub input_usd_per_mtok: f64,
    /// Per million completion (output) tokens.
    pub output_usd_per_mtok: f64,
}

impl Price {
    /// The cost of `usage`, USD.
    pub fn cost_usd(&self, usage: Usage) -> f64 {
        (usage.prompt_tokens as f64 * self.input_usd_per_mtok
            + usage.completion_tokens as f64 * self.output_usd_per_mtok)
            / 1e6
    }
}

/// The client's configuration (`[brain.openai]` or similar in a TOML file).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OpenAiConfig {
    /// The provider; it gives the defaults below.
    pub preset: Preset,
    /// The API's base URL (ending in `/v1` or similar; `/chat/completions` is appended).
    #[serde(default)]
    pub base_url: Option<String>,
    /// The model's name, as the provider knows it.
    pub model: String,
    /// The environment variable holding the API key (default: the preset's).
    #[serde(default)]
    pub api_key_env: Option<String>,
    /// Per-attempt timeout, seconds (connect, send and the whole answer).
    #[serde(default = "default_timeout_s")]
    pub timeout_s: f64,
    /// Retries after the first attempt.
    #[serde(default = "default_max_retries")]
    pub max_retries: u32,
    /// Delays between attempts.
    #[serde(default)]
    pub backoff: Backoff,
    /// Requests in flight at once, over every episode using this client.
    #[serde(default = "default_max_concurrency")]
    pub max_concurrency: usize,
    /// Sampling temperature (provider default when absent).
    #[serde(default)]
    pub temperature: Option<f64>,
    /// The longest answer, tokens (provider default when absent).
    #[serde(default)]
    pub max_tokens: Option<u32>,
    /// Overrides the preset's `response_format` support.
    #[serde(default)]
    pub response_format: Option<ResponseFormat>,
    /// The model's price, for cost accounting (cost stays 0 without it).
    #[serde(default)]
    pub price: Option<Price>,
    /// Extra trusted root certificates (PEM) for an `https` endpoint signed by a private CA
    /// (a self-hosted server); the platform's roots stay trusted.
    #[serde(default)]
    pub ca_file: Option<PathBuf>,
}

fn default_timeout_s() -> f64 {
    120.0
}

fn default_max_retries() -> u32 {
    3
}

fn default_max_concurrency() -> usize {
    4
}

/// A configuration that cannot work.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// A value out of range or malformed.
    #[error("invalid model client config: {0}")]
    Invalid(String),
    /// The preset needs a key and its environment variable is unset or empty.
    #[error(
        "the {preset} model client needs an API key: set the environment variable {var} \
         (or name another one with api_key_env)"
    )]
    MissingKey {
        /// The preset.
        preset: &'static str,
        /// The variable that was read.
        var: String,
    },
    /// The HTTP client could not be built.
    #[error("cannot build the HTTP client: {0}")]
    Http(String),
}

impl OpenAiConfig {
    /// A config of `preset` for `model` with every default.
    pub fn new(preset: Preset, model: impl Into<String>) -> Self {
        Self {
            preset,
            base_url: None,
            model: model.into(),
            api_key_env: None,
            timeout_s: default_timeout_s(),
            max_retries: default_max_retries(),
            backoff: Backoff::default(),
            max_concurrency: default_max_concurrency(),
            temperature: None,
            max_tokens: None,
            response_format: None,
            price: None,
            ca_file: None,
        }
    }

    /// A config from `GTA_MLLM_MODEL`, `GTA_MLLM_BASE_URL`, `GTA_MLLM_API_KEY` and
    /// `GTA_MLLM_PRESET`; `None` when `GTA_MLLM_MODEL` is unset or empty.
    pub fn from_env() -> Option<Self> {
        Self::from_lookup(&|name| std::env::var(name).ok())
    }

    /// [`Self::from_env`] over any variable lookup (tests).
    pub fn from_lookup(get: &dyn Fn(&str) -> Option<String>) -> Option<Self> {
        let get = |name: &str| get(name).filter(|v| !v.trim().is_empty());
        let model = get(ENV_MODEL)?;
        let base_url = get(ENV_BASE_URL);
        let preset =
            get(ENV_PRESET)
                .and_then(|p| p.parse().ok())
                .unwrap_or(if base_url.is_some() {
                    Preset::Vllm
                } else {
                    Preset::OpenAi
                });
        let mut c = Self::new(preset, model);
        c.base_url = base_url;
        if get(ENV_API_KEY).is_some() {
            c.api_key_env = Some(ENV_API_KEY.to_owned());
        }
        Some(c)
    }

    /// Applies the `GTA_MLLM_*` overrides that are set to a config read from a file.
    pub fn apply_env_overrides(&mut self, get: &dyn Fn(&str) -> Option<String>) {
        let get = |name: &str| get(name).filter(|v| !v.trim().is_empty());
        if let Some(m) = get(ENV_MODEL) {
            self.model = m;
        }
        if let Some(u) = get(ENV_BASE_URL) {
            self.base_url = Some(u);
        }
        if get(ENV_API_KEY).is_some() {
            self.api_key_env = Some(ENV_API_KEY.to_owned());
        }
    }

    /// The base URL in effect, without a trailing `/`.
    pub fn effective_base_url(&self) -> &str {
        self.base_url
            .as_deref()
            .unwrap_or(self.preset.default_base_url())
            .trim_end_matches('/')
    }

    /// The `response_format` support in effect.
    pub fn effective_response_format(&self) -> ResponseFormat {
        self.response_format
            .unwrap_or(self.preset.response_format())
    }

    /// The environment variable the key is read from.
    pub fn effective_api_key_env(&self) -> &str {
        self.api_key_env
            .as_deref()
            .unwrap_or(self.preset.api_key_env())
    }

    /// The per-attempt timeout.
    pub fn timeout(&self) -> Duration {
        Duration::from_secs_f64(self.timeout_s)
    }

    /// Checks every value.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |m: String| Err(ConfigError::Invalid(m));
        if self.model.trim().is_empty() {
            return bad("model is empty".into());
        }
        let url = self.effective_base_url();
        if !(url.starts_with("http://") || url.starts_with("https://")) {
            return bad(format!(
                "base_url {url:?} is not an http:// or https:// URL"
            ));
        }
        if !(self.timeout_s.is_finite() && self.timeout_s > 0.0 && self.timeout_s <= 3600.0) {
            return bad(format!(
                "timeout_s = {} is not in (0, 3600]",
                self.timeout_s
            ));
        }
        if self.max_concurrency == 0 {
            return bad("max_concurrency = 0 (need at least 1)".into());
        }
        let b = &self.backoff;
        for (name, v) in [
            ("backoff.initial_s", b.initial_s),
            ("backoff.max_s", b.max_s),
            ("backoff.max_retry_after_s", b.max_retry_after_s),
        ] {
            if !(v.is_finite() && (0.0..=3600.0).contains(&v)) {
                return bad(format!("{name} = {v} is not in [0, 3600]"));
            }
        }
        if let Some(t) = self.temperature
            && !(t.is_finite() && (0.0..=2.0).contains(&t))
        {
            return bad(format!("temperature = {t} is not in [0, 2]"));
        }
        if let Some(p) = &self.price
            && !(p.input_usd_per_mtok.is_finite()
                && p.output_usd_per_mtok.is_finite()
                && p.input_usd_per_mtok >= 0.0
                && p.output_usd_per_mtok >= 0.0)
        {
            return bad("price: per-token prices must be finite and ≥ 0".into());
        }
        Ok(())
    }
}

/// Totals of a client's requests (one episode's, after [`Accounting::take`] at its start).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Totals {
    /// Requests answered or failed.
    pub requests: u64,
    /// Requests that ended in an error.
    pub failed: u64,
    /// HTTP attempts, retries included.
    pub attempts: u64,
    /// Prompt tokens of the answered requests.
    pub prompt_tokens: u64,
    /// Completion tokens of the answered requests.
    pub completion_tokens: u64,
    /// Cost of the answered requests, USD (0 without a configured price).
    pub cost_usd: f64,
    /// Wall time of every request, retries included, summed.
    pub latency: Duration,
}

/// Running [`Totals`], shared between a client and whoever reads them.
#[derive(Debug, Default)]
pub struct Accounting {
    totals: Mutex<Totals>,
}

impl Accounting {
    /// The totals so far.
    pub fn snapshot(&self) -> Totals {
        *self.totals.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// The totals so far, resetting them (call at an episode's start and end).
    pub fn take(&self) -> Totals {
        std::mem::take(&mut *self.totals.lock().unwrap_or_else(PoisonError::into_inner))
    }

    fn add(&self, f: impl FnOnce(&mut Totals)) {
        f(&mut self.totals.lock().unwrap_or_else(PoisonError::into_inner));
    }
}

/// The API key; its `Debug` never shows it.
struct ApiKey(String);

impl fmt::Debug for ApiKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("ApiKey(<redacted>)")
    }
}

/// What one HTTP attempt came to.
enum Attempt {
    /// A chat completion.
    Answer {
        text: String,
        model: Option<String>,
        usage: Usage,
    },
    /// Worth another try after at least `after`.
    Retry {
        why: String,
        after: Option<Duration>,
        timed_out: bool,
    },
    /// Not worth another try.
    Fatal(String),
}

/// The OpenAI-compatible client.
pub struct OpenAiClient {
    config: OpenAiConfig,
    endpoint: String,
    key: Option<ApiKey>,
    http: reqwest::Client,
    permits: Semaphore,
    clock: Arc<dyn Clock>,
    jitter: Mutex<u64>,
    accounting: Arc<Accounting>,
}

impl fmt::Debug for OpenAiClient {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("OpenAiClient")
            .field("preset", &self.config.preset)
            .field("endpoint", &self.endpoint)
            .field("model", &self.config.model)
            .field("key", &self.key.as_ref().map(|_| "<redacted>"))
            .finish_non_exhaustive()
    }
}

impl OpenAiClient {
    /// A client whose key comes from the process environment.
    pub fn new(config: OpenAiConfig, clock: Arc<dyn Clock>) -> Result<Self, ConfigError> {
        Self::with_env(config, clock, &|name| std::env::var(name).ok())
    }

    /// A client whose key comes from `get` (the environment, or a test's table).
    pub fn with_env(
        config: OpenAiConfig,
        clock: Arc<dyn Clock>,
        get: &dyn Fn(&str) -> Option<String>,
    ) -> Result<Self, ConfigError> {
        config.validate()?;
        let var = config.effective_api_key_env().to_owned();
        let key = get(&var)
            .map(|k| k.trim().to_owned())
            .filter(|k| !k.is_empty())
            .map(ApiKey);
        if key.is_none() && config.preset.key_required() {
            return Err(ConfigError::MissingKey {
                preset: config.preset.as_str(),
                var,
            });
        }
        let timeout = config.timeout();
        let http = reqwest::Client::builder()
            .tls_backend_preconfigured(tls_config(config.ca_file.as_deref())?)
            .timeout(timeout)
            .connect_timeout(timeout.min(Duration::from_secs(15)))
            .user_agent(concat!("gta-offboard/", env!("CARGO_PKG_VERSION")))
            .build()
            .map_err(|e| ConfigError::Http(error_chain(&e)))?;
        let endpoint = format!("{}/chat/completions", config.effective_base_url());
        Ok(Self {
            permits: Semaphore::new(config.max_concurrency),
            jitter: Mutex::new(config.backoff.seed),
            endpoint,
            key,
            http,
            clock,
            accounting: Arc::new(Accounting::default()),
            config,
        })
    }

    /// The config.
    pub fn config(&self) -> &OpenAiConfig {
        &self.config
    }

    /// The URL requests go to.
    pub fn endpoint(&self) -> &str {
        &self.endpoint
    }

    /// The running totals (shared: snapshot or take them at any time).
    pub fn accounting(&self) -> Arc<Accounting> {
        Arc::clone(&self.accounting)
    }

    /// The JSON body of `request`.
    pub fn request_body(&self, request: &ChatRequest) -> Value {
        let mut body = json!({
            "model": self.config.model,
            "messages": request.messages.iter().map(message_json).collect::<Vec<_>>(),
            "stream": false,
        });
        if let Some(t) = self.config.temperature {
            body["temperature"] = json!(t);
        }
        if let Some(n) = self.config.max_tokens {
            body[self.config.preset.max_tokens_field()] = json!(n);
        }
        if let Some(schema) = &request.schema {
            match self.config.effective_response_format() {
                ResponseFormat::JsonSchema => {
                    body["response_format"] = json!({
                        "type": "json_schema",
                        "json_schema": {
                            "name": schema.name,
                            "schema": schema.schema,
                            "strict": strict_compatible(&schema.schema),
                        }
                    });
                }
                ResponseFormat::JsonObject => {
                    body["response_format"] = json!({"type": "json_object"});
                }
                ResponseFormat::None => {}
            }
        }
        body
    }

    /// The delay before retry `n` (0-based): exponential, capped, seeded jitter in `[0.5, 1]`.
    fn backoff(&self, n: u32) -> Duration {
        let b = &self.config.backoff;
        let base = (b.initial_s * 2f64.powi(n.min(30) as i32)).min(b.max_s);
        let r = {
            let mut s = self.jitter.lock().unwrap_or_else(PoisonError::into_inner);
            splitmix64(&mut s)
        };
        let factor = 0.5 + 0.5 * ((r >> 11) as f64 / (1u64 << 53) as f64);
        Duration::from_secs_f64((base * factor).max(0.0))
    }

    async fn attempt(&self, body: &[u8]) -> Attempt {
        let timeout = self.config.timeout();
        let mut rb = self
            .http
            .post(&self.endpoint)
            .header(reqwest::header::CONTENT_TYPE, "application/json")
            .header(reqwest::header::ACCEPT, "application/json")
            .body(body.to_vec());
        if let Some(k) = &self.key {
            rb = rb.bearer_auth(&k.0);
        }
        let exchange = async {
            let resp = rb.send().await?;
            let status = resp.status();
            let retry_after = resp
                .headers()
                .get(reqwest::header::RETRY_AFTER)
                .and_then(|v| v.to_str().ok())
                .and_then(parse_retry_after);
            let bytes = resp.bytes().await?;
            Ok::<_, reqwest::Error>((status, retry_after, bytes))
        };
        let (status, retry_after, bytes) = match tokio::time::timeout(timeout, exchange).await {
            Err(_) => {
                return Attempt::Retry {
                    why: format!("no answer within {timeout:?}"),
                    after: None,
                    timed_out: true,
                };
            }
            Ok(Err(e)) if is_certificate_error(&e) => {
                return Attempt::Fatal(format!("TLS: {}", error_chain(&e)));
            }
            Ok(Err(e)) => {
                return Attempt::Retry {
                    why: if e.is_timeout() {
                        format!("no answer within {timeout:?}")
                    } else {
                        format!("connection error: {}", error_chain(&e))
                    },
                    after: None,
                    timed_out: e.is_timeout(),
                };
            }
            Ok(Ok(x)) => x,
        };
        let code = status.as_u16();
        if status.is_success() {
            return parse_completion(&bytes);
        }
        let what = format!("HTTP {status}: {}", provider_message(&bytes));
        if code == 429 || code == 408 || status.is_server_error() {
            Attempt::Retry {
                why: what,
                after: retry_after,
                timed_out: false,
            }
        } else {
            Attempt::Fatal(what)
        }
    }

    async fn run(&self, request: &ChatRequest) -> Result<ChatReply, BrainError> {
        let start = self.clock.now();
        let body = serde_json::to_vec(&self.request_body(request))
            .map_err(|e| BrainError::Unavailable(format!("cannot encode the request: {e}")))?;
        let max_attempts = self.config.max_retries.saturating_add(1);
        let mut last = String::new();
        let mut last_timed_out = false;
        let mut attempts = 0;
        let fail = |attempts: u32, err: BrainError| {
            let latency = duration_between(start, self.clock.now());
            self.accounting.add(|t| {
                t.requests += 1;
                t.failed += 1;
                t.attempts += u64::from(attempts);
                t.latency += latency;
            });
            Err(err)
        };
        while attempts < max_attempts {
            attempts += 1;
            let outcome = {
                let Ok(_permit) = self.permits.acquire().await else {
                    return fail(
                        attempts,
                        BrainError::Unavailable("the model client is shut down".into()),
                    );
                };
                self.attempt(&body).await
            };
            match outcome {
                Attempt::Answer { text, model, usage } => {
                    let latency = duration_between(start, self.clock.now());
                    let cost = self.config.price.map_or(0.0, |p| p.cost_usd(usage));
                    self.accounting.add(|t| {
                        t.requests += 1;
                        t.attempts += u64::from(attempts);
                        t.prompt_tokens += usage.prompt_tokens;
                        t.completion_tokens += usage.completion_tokens;
                        t.cost_usd += cost;
                        t.latency += latency;
                    });
                    return Ok(ChatReply {
                        text,
                        model: model.unwrap_or_else(|| self.config.model.clone()),
                        usage,
                        latency,
                        attempts,
                    });
                }
                Attempt::Fatal(why) => return fail(attempts, BrainError::Refused(why)),
                Attempt::Retry {
                    why,
                    after,
                    timed_out,
                } => {
                    last = why;
                    last_timed_out = timed_out;
                    if attempts >= max_attempts {
                        break;
                    }
                    let max_after = Duration::from_secs_f64(self.config.backoff.max_retry_after_s);
                    if let Some(a) = after
                        && a > max_after
                    {
                        last = format!(
                            "{last} (Retry-After {a:?} is longer than backoff.max_retry_after_s \
                             = {max_after:?}, so no more retries)"
                        );
                        last_timed_out = false;
                        break;
                    }
                    let delay = self.backoff(attempts - 1).max(after.unwrap_or_default());
                    tokio::time::sleep(delay).await;
                }
            }
        }
        let err = if last_timed_out {
            BrainError::Timeout {
                timeout: self.config.timeout(),
                attempts,
            }
        } else {
            BrainError::Exhausted { attempts, last }
        };
        fail(attempts, err)
    }
}

impl Brain for OpenAiClient {
    fn name(&self) -> String {
        format!("{}:{}", self.config.preset.as_str(), self.config.model)
    }

    fn cost_usd(&self, usage: Usage) -> Option<f64> {
        self.config.price.map(|p| p.cost_usd(usage))
    }

    fn complete<'a>(&'a self, request: &'a ChatRequest) -> BrainFuture<'a> {
        Box::pin(self.run(request))
    }
}

/// rustls with the ring provider and the platform's roots plus those of `ca_file` (only
/// `ca_file`'s, or none, where the platform has none: plain-HTTP endpoints still work).
fn tls_config(ca_file: Option<&Path>) -> Result<rustls::ClientConfig, ConfigError> {
    use rustls::pki_types::CertificateDer;
    use rustls::pki_types::pem::PemObject as _;
    #[allow(
        deprecated,
        reason = "ring is our provider (never aws-lc-rs); its lack of post-quantum key exchange \
                  is accepted"
    )]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let extra: Vec<CertificateDer<'static>> = match ca_file {
        None => Vec::new(),
        Some(path) => {
            let bad = |e: &dyn fmt::Display| {
                ConfigError::Invalid(format!("ca_file {}: {e}", path.display()))
            };
            let certs = CertificateDer::pem_file_iter(path)
                .map_err(|e| bad(&e))?
                .collect::<Result<Vec<_>, _>>()
                .map_err(|e| bad(&e))?;
            if certs.is_empty() {
                return Err(bad(&"no PEM certificate in it"));
            }
            certs
        }
    };
    let builder = rustls::ClientConfig::builder_with_provider(Arc::clone(&provider))
        .with_safe_default_protocol_versions()
        .map_err(|e| ConfigError::Http(format!("TLS versions: {e}")))?;
    let verifier = rustls_platform_verifier::Verifier::new_with_extra_roots(
        extra.iter().cloned(),
        Arc::clone(&provider),
    );
    let mut config = if let Ok(v) = verifier {
        builder
            .dangerous()
            .with_custom_certificate_verifier(Arc::new(v))
            .with_no_client_auth()
    } else {
        let mut roots = rustls::RootCertStore::empty();
        roots.add_parsable_certificates(extra);
        builder.with_root_certificates(roots).with_no_client_auth()
    };
    config.alpn_protocols = vec![b"http/1.1".to_vec()];
    Ok(config)
}

/// The message as Chat Completions JSON: a string for a single text part, else content parts
/// with images as `data:image/png;base64,…` URLs.
fn message_json(m: &Message) -> Value {
    let role = match m.role {
        Role::System => "system",
        Role::User => "user",
        Role::Assistant => "assistant",
    };
    if let [Part::Text(t)] = m.parts.as_slice() {
        return json!({"role": role, "content": t});
    }
    let parts: Vec<Value> = m
        .parts
        .iter()
        .map(|p| match p {
            Part::Text(t) => json!({"type": "text", "text": t}),
            Part::Png { bytes, .. } => json!({
                "type": "image_url",
                "image_url": {"url": png_data_url(bytes)},
            }),
        })
        .collect();
    json!({"role": role, "content": parts})
}

/// `data:image/png;base64,…`.
pub fn png_data_url(png: &[u8]) -> String {
    let mut s = String::from("data:image/png;base64,");
    base64::engine::general_purpose::STANDARD.encode_string(png, &mut s);
    s
}

/// Whether OpenAI's strict structured outputs accept `schema`: every object schema closes its
/// properties (`additionalProperties: false`) and requires all of them.
pub fn strict_compatible(schema: &Value) -> bool {
    match schema {
        Value::Object(o) => {
            if let Some(Value::Object(props)) = o.get("properties") {
                if o.get("additionalProperties") != Some(&Value::Bool(false)) {
                    return false;
                }
                let required: Vec<&str> = o
                    .get("required")
                    .and_then(Value::as_array)
                    .map(|r| r.iter().filter_map(Value::as_str).collect())
                    .unwrap_or_default();
                if !props.keys().all(|k| required.contains(&k.as_str())) {
                    return false;
                }
                if !props.values().all(strict_compatible) {
                    return false;
                }
            }
            o.iter()
                .filter(|(k, _)| k.as_str() != "properties")
                .all(|(_, v)| strict_compatible(v))
        }
        Value::Array(a) => a.iter().all(strict_compatible),
        _ => true,
    }
}

/// The answer of a 2xx body, or why it is not a chat completion.
fn parse_completion(bytes: &[u8]) -> Attempt {
    let v: Value = match serde_json::from_slice(bytes) {
        Ok(v) => v,
        Err(e) => {
            return Attempt::Fatal(format!(
                "the reply is not a chat completion (not JSON: {e}); it begins {:?}",
                excerpt(&String::from_utf8_lossy(bytes))
            ));
        }
    };
    let message = &v["choices"][0]["message"];
    if let Some(refusal) = message["refusal"].as_str().filter(|r| !r.is_empty()) {
        return Attempt::Fatal(format!("the model declined: {}", excerpt(refusal)));
    }
    let text = match &message["content"] {
        Value::String(s) => s.clone(),
        Value::Array(parts) => parts
            .iter()
            .filter_map(|p| p["text"].as_str())
            .collect::<Vec<_>>()
            .join(""),
        _ => {
            return Attempt::Fatal(format!(
                "the reply is not a chat completion (no choices[0].message.content); it begins \
                 {:?}",
                excerpt(&String::from_utf8_lossy(bytes))
            ));
        }
    };
    let text = strip_thinking(text);
    let usage = Usage {
        prompt_tokens: v["usage"]["prompt_tokens"].as_u64().unwrap_or(0),
        completion_tokens: v["usage"]["completion_tokens"].as_u64().unwrap_or(0),
    };
    Attempt::Answer {
        text,
        model: v["model"].as_str().map(str::to_owned),
        usage,
    }
}

/// The answer after a reasoning model's `<think>…</think>` block (Qwen3 "thinking" models
/// served without a reasoning parser put it in the content, and braces in it would be taken
/// for the answer's JSON).
fn strip_thinking(text: String) -> String {
    const END: &str = "</think>";
    match text.rfind(END) {
        Some(i) => text[i + END.len()..].trim_start().to_owned(),
        None => text,
    }
}

/// The provider's error message: `error.message` (OpenAI, vLLM), the same inside a list
/// (Gemini), `message`, or the body's text.
fn provider_message(bytes: &[u8]) -> String {
    if let Ok(v) = serde_json::from_slice::<Value>(bytes) {
        let v = if let Value::Array(a) = &v {
            a.first().cloned().unwrap_or(Value::Null)
        } else {
            v
        };
        for m in [
            &v["error"]["message"],
            &v["message"],
            &v["error"],
            &v["detail"],
        ] {
            if let Some(s) = m.as_str() {
                return excerpt(s);
            }
        }
    }
    let text = String::from_utf8_lossy(bytes);
    if text.trim().is_empty() {
        "(empty body)".into()
    } else {
        excerpt(text.trim())
    }
}

fn excerpt(s: &str) -> String {
    if s.chars().count() <= MESSAGE_MAX_CHARS {
        s.to_owned()
    } else {
        let mut e: String = s.chars().take(MESSAGE_MAX_CHARS).collect();
        e.push('…');
        e
    }
}

/// `Retry-After` in seconds (integer or decimal); an HTTP date is not honoured.
fn parse_retry_after(v: &str) -> Option<Duration> {
    let s: f64 = v.trim().parse().ok()?;
    (s.is_finite() && s >= 0.0).then(|| Duration::from_secs_f64(s.min(86_400.0)))
}

/// Whether a request failed on the server's certificate (retrying cannot fix that).
fn is_certificate_error(e: &reqwest::Error) -> bool {
    fn certificate(r: &rustls::Error) -> bool {
        matches!(
            r,
            rustls::Error::InvalidCertificate(_) | rustls::Error::NoCertificatesPresented
        )
    }
    let mut src: Option<&(dyn std::error::Error + 'static)> = Some(e);
    while let Some(inner) = src {
        if inner
            .downcast_ref::<rustls::Error>()
            .is_some_and(certificate)
        {
            return true;
        }
        // `io::Error::source` skips the error it wraps.
        if let Some(io) = inner.downcast_ref::<std::io::Error>()
            && io
                .get_ref()
                .and_then(|r| r.downcast_ref::<rustls::Error>())
                .is_some_and(certificate)
        {
            return true;
        }
        src = inner.source();
    }
    // Connectors may box the error where no downcast reaches it; rustls's own wording then.
    let chain = error_chain(e);
    chain.contains("invalid peer certificate") || chain.contains("no certificates presented")
}

/// An error with its sources, `a: b: c`.
fn error_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut src = e.source();
    while let Some(inner) = src {
        let m = inner.to_string();
        if !s.contains(&m) {
            s.push_str(": ");
            s.push_str(&m);
        }
        src = inner.source();
    }
    s
}

fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::brain::{Purpose, ResponseSchema};
    use crate::link::SystemClock;

    fn clock() -> Arc<dyn Clock> {
        Arc::new(SystemClock::new())
    }

    fn no_env(_: &str) -> Option<String> {
        None
    }

    #[test]
    fn config_refuses_unknown_fields() {
        let e = toml::from_str::<OpenAiConfig>("preset = \"openai\"\nmodel = \"m\"\ntimeout = 3\n")
            .expect_err("timeout is not a field");
        assert!(e.to_string().contains("unknown field `timeout`"), "{e}");
        let e = toml::from_str::<OpenAiConfig>(
            "preset = \"vllm\"\nmodel = \"m\"\n[backoff]\ninitial = 1\n",
        )
        .expect_err("backoff.initial is not a field");
        assert!(e.to_string().contains("unknown field `initial`"), "{e}");
        let e = toml::from_str::<OpenAiConfig>("preset = \"claude\"\nmodel = \"m\"\n")
            .expect_err("no such preset");
        assert!(e.to_string().contains("claude"), "{e}");
    }

    #[test]
    fn config_full_and_defaults() {
        let c: OpenAiConfig = toml::from_str(
            "preset = \"gemini\"\nmodel = \"gemini-2.5-flash\"\ntimeout_s = 30\nmax_retries = 5\n\
             max_concurrency = 2\ntemperature = 0.2\nmax_tokens = 800\n\
             [backoff]\ninitial_s = 0.1\nseed = 7\n\
             [price]\ninput_usd_per_mtok = 0.3\noutput_usd_per_mtok = 2.5\n",
        )
        .expect("valid");
        c.validate().expect("valid");
        assert_eq!(
            c.effective_base_url(),
            "https://generativelanguage.googleapis.com/v1beta/openai"
        );
        assert_eq!(c.effective_api_key_env(), "GEMINI_API_KEY");
        assert_eq!(c.effective_response_format(), ResponseFormat::JsonSchema);
        assert_eq!(c.backoff.max_s, 20.0);
        assert_eq!(c.backoff.seed, 7);
        let p = c.price.expect("price");
        let cost = p.cost_usd(Usage {
            prompt_tokens: 1_000_000,
            completion_tokens: 2_000_000,
        });
        assert!((cost - 5.3).abs() < 1e-9, "{cost}");

        let o: OpenAiConfig =
            toml::from_str("preset = \"ollama\"\nmodel = \"qwen3-vl\"\n").expect("valid");
        assert_eq!(o.effective_base_url(), "http://127.0.0.1:11434/v1");
        assert_eq!(o.effective_response_format(), ResponseFormat::JsonObject);
        assert_eq!(o.timeout_s, 120.0);
        assert_eq!(o.max_retries, 3);
        assert!(!o.preset.key_required());
        for (p, url) in [
            (Preset::OpenAi, "https://api.openai.com/v1"),
            (Preset::Vllm, "http://127.0.0.1:8000/v1"),
            (Preset::Sglang, "http://127.0.0.1:30000/v1"),
        ] {
            assert_eq!(OpenAiConfig::new(p, "m").effective_base_url(), url);
        }
    }

    #[test]
    fn config_out_of_range_is_refused() {
        let mut c = OpenAiConfig::new(Preset::Vllm, "m");
        c.timeout_s = 0.0;
        assert!(c.validate().unwrap_err().to_string().contains("timeout_s"));
        let mut c = OpenAiConfig::new(Preset::Vllm, "m");
        c.max_concurrency = 0;
        assert!(
            c.validate()
                .unwrap_err()
                .to_string()
                .contains("max_concurrency")
        );
        let mut c = OpenAiConfig::new(Preset::Vllm, "m");
        c.base_url = Some("127.0.0.1:8000/v1".into());
        assert!(c.validate().unwrap_err().to_string().contains("base_url"));
    }

    #[test]
    fn missing_key_names_the_variable() {
        let e = OpenAiClient::with_env(
            OpenAiConfig::new(Preset::OpenAi, "gpt-4o"),
            clock(),
            &no_env,
        )
        .expect_err("openai needs a key");
        assert!(e.to_string().contains("OPENAI_API_KEY"), "{e}");
        let mut c = OpenAiConfig::new(Preset::Gemini, "g");
        c.api_key_env = Some("MY_GEMINI_KEY".into());
        let e = OpenAiClient::with_env(c, clock(), &|n| {
            (n == "GEMINI_API_KEY").then(|| "k".to_owned())
        })
        .expect_err("the named variable is unset");
        assert!(e.to_string().contains("MY_GEMINI_KEY"), "{e}");
        // A self-hosted server needs none.
        OpenAiClient::with_env(OpenAiConfig::new(Preset::Vllm, "q"), clock(), &no_env)
            .expect("vllm without a key");
    }

    #[test]
    fn key_is_never_debug_printed() {
        let secret = "sk-very-secret-123";
        let c =
            OpenAiClient::with_env(OpenAiConfig::new(Preset::OpenAi, "gpt-4o"), clock(), &|n| {
                (n == "OPENAI_API_KEY").then(|| secret.to_owned())
            })
            .expect("key set");
        let d = format!("{c:?}");
        assert!(!d.contains(secret), "{d}");
        assert!(d.contains("redacted"), "{d}");
    }

    #[test]
    fn env_overrides() {
        assert!(OpenAiConfig::from_lookup(&no_env).is_none());
        let env = |n: &str| match n {
            ENV_MODEL => Some("qwen3-vl-8b".to_owned()),
            ENV_BASE_URL => Some("http://127.0.0.1:9999/v1".to_owned()),
            ENV_API_KEY => Some("k".to_owned()),
            _ => None,
        };
        let c = OpenAiConfig::from_lookup(&env).expect("model set");
        assert_eq!(c.preset, Preset::Vllm);
        assert_eq!(c.model, "qwen3-vl-8b");
        assert_eq!(c.effective_base_url(), "http://127.0.0.1:9999/v1");
        assert_eq!(c.effective_api_key_env(), ENV_API_KEY);
        let c = OpenAiConfig::from_lookup(&|n| match n {
            ENV_MODEL => Some("gpt-4o".to_owned()),
            _ => None,
        })
        .expect("model set");
        assert_eq!(c.preset, Preset::OpenAi);
        let mut f = OpenAiConfig::new(Preset::Sglang, "file-model");
        f.apply_env_overrides(&env);
        assert_eq!(f.model, "qwen3-vl-8b");
        assert_eq!(f.effective_base_url(), "http://127.0.0.1:9999/v1");
    }

    #[test]
    fn strictness_follows_the_schema() {
        assert!(strict_compatible(&crate::answer::step_answer_schema()));
        assert!(strict_compatible(&crate::answer::checklist_answer_schema()));
        // `candidates` is optional in the proposal (a stop has none): not strict.
        assert!(!strict_compatible(&crate::answer::proposal_schema(3)));
    }

    #[test]
    fn body_has_images_and_format() {
        let c = OpenAiClient::with_env(OpenAiConfig::new(Preset::Vllm, "q"), clock(), &no_env)
            .expect("client");
        let req = ChatRequest {
            robot_id: String::new(),
            purpose: Purpose::Step,
            messages: vec![
                Message::text(Role::System, "sys"),
                Message {
                    role: Role::User,
                    parts: vec![
                        Part::Text("look".into()),
                        Part::Png {
                            label: "bev".into(),
                            bytes: Arc::from(&b"\x89PNG"[..]),
                        },
                    ],
                },
            ],
            schema: Some(ResponseSchema {
                name: "step".into(),
                schema: crate::answer::step_answer_schema(),
            }),
            context: None,
        };
        let b = c.request_body(&req);
        assert_eq!(b["messages"][0]["content"], "sys");
        assert_eq!(
            b["messages"][1]["content"][1]["image_url"]["url"],
            "data:image/png;base64,iVBORw=="
        );
        assert_eq!(b["response_format"]["type"], "json_schema");
        assert_eq!(b["response_format"]["json_schema"]["strict"], true);
    }

    #[test]
    fn backoff_is_seeded_and_bounded() {
        let mk = |seed| {
            let mut cfg = OpenAiConfig::new(Preset::Vllm, "q");
            cfg.backoff.seed = seed;
            OpenAiClient::with_env(cfg, clock(), &no_env).expect("client")
        };
        let (a, b, c) = (mk(1), mk(1), mk(2));
        let da: Vec<_> = (0..8).map(|n| a.backoff(n)).collect();
        let db: Vec<_> = (0..8).map(|n| b.backoff(n)).collect();
        let dc: Vec<_> = (0..8).map(|n| c.backoff(n)).collect();
        assert_eq!(da, db);
        assert_ne!(da, dc);
        for (n, d) in da.iter().enumerate() {
            let base = (0.5 * 2f64.powi(n as i32)).min(20.0);
            let s = d.as_secs_f64();
            assert!(
                s >= 0.5 * base - 1e-9 && s <= base + 1e-9,
                "retry {n}: {s} vs {base}"
            );
        }
        assert_eq!(parse_retry_after(" 2 "), Some(Duration::from_secs(2)));
        assert_eq!(parse_retry_after("Wed, 21 Oct 2015 07:28:00 GMT"), None);
    }
}
