//! The server's configuration (`gta-offboard serve --config FILE`): TOML with
//! `deny_unknown_fields`; secrets (the operator token, API keys) only from environment
//! variables, named here.
//!
//! ```toml
//! [link]
//! listen = "127.0.0.1:50051"        # the robots' gRPC/TLS Link
//! credentials_dir = "credentials"    # server.crt, server.key, robots/<id>.token (relative: to this file)
//!
//! [operator]
//! listen = "127.0.0.1:8640"          # loopback only
//! token_env = "GTA_OPERATOR_TOKEN"
//!
//! [brain]
//! kind = "oracle"                    # "oracle" | "openai" | "replay"
//! [brain.oracle]
//! stop_radius_m = 1.0
//!
//! [step]
//! history_window = 5
//! retries = 2
//! counterfactual = "off"             # "off" | "text" | "text+images"
//!
//! [episode]
//! max_steps = 60
//! max_time_s = 1800.0
//! ```
//!
//! The credentials folder is made by `gta-offboard init`: `server.crt` + `server.key` (the TLS
//! identity) and one `robots/<robot id>.token` per accepted robot, all mode 0600.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::link::credentials::{CredentialsError, write_secret};
use crate::link::{ServerCredentials, TokenStore};

/// Why a configuration (or its credentials folder) cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// Reading a file.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// What went wrong.
        source: std::io::Error,
    },
    /// Not valid TOML for this schema.
    #[error("{path}: {message}")]
    Parse {
        /// The file.
        path: String,
        /// The parser's message (with line and column).
        message: String,
    },
    /// A value out of range, or a combination that cannot work.
    #[error("{field}: {message}")]
    Invalid {
        /// The setting (`step.retries`).
        field: String,
        /// What is wrong.
        message: String,
    },
    /// An environment variable the config names is not set.
    #[error("the environment variable {var} ({what}) is not set or empty")]
    MissingEnv {
        /// The variable.
        var: String,
        /// What it holds.
        what: &'static str,
    },
    /// The TLS identity or a token file.
    #[error(transparent)]
    Credentials(#[from] CredentialsError),
}

/// The whole configuration.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// `[link]`.
    pub link: LinkSection,
    /// `[operator]`.
    pub operator: OperatorSection,
    /// `[brain]`.
    pub brain: BrainSection,
    /// `[step]`.
    #[serde(default)]
    pub step: StepSection,
    /// `[episode]`.
    #[serde(default)]
    pub episode: EpisodeSection,
}

/// `[link]`: the robots' gRPC/TLS service.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinkSection {
    /// Where to listen (`HOST:PORT`; port 0: any free port, printed at start).
    pub listen: SocketAddr,
    /// The credentials folder (relative paths are relative to the config file).
    pub credentials_dir: PathBuf,
    /// Uplink budget announced to robots, bytes per second (0: no limit).
    #[serde(default = "default_budget")]
    pub uplink_budget_bytes_per_s: u64,
}

fn default_budget() -> u64 {
    250_000
}

/// `[operator]`: the operator HTTP API.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OperatorSection {
    /// Where to listen; loopback only (plain HTTP).
    pub listen: SocketAddr,
    /// The environment variable holding the bearer token.
    #[serde(default = "default_operator_token_env")]
    pub token_env: String,
}

fn default_operator_token_env() -> String {
    "GTA_OPERATOR_TOKEN".to_owned()
}

impl OperatorSection {
    /// Reads the operator token from [`Self::token_env`].
    pub fn token(&self) -> Result<String, ConfigError> {
        match std::env::var(&self.token_env) {
            Ok(t) if !t.trim().is_empty() => Ok(t.trim().to_owned()),
            _ => Err(ConfigError::MissingEnv {
                var: self.token_env.clone(),
                what: "the operator API token",
            }),
        }
    }
}

/// Which brain answers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum BrainKind {
    /// The privileged simulation-only oracle (reads the episode's reference path).
    Oracle,
    /// An OpenAI-compatible Chat Completions endpoint.
    Openai,
    /// Answers replayed from a recording.
    Replay,
}

/// `[brain]`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BrainSection {
    /// Which brain.
    pub kind: BrainKind,
    /// `[brain.oracle]`.
    #[serde(default)]
    pub oracle: OracleSection,
    /// `[brain.openai]`: kept as TOML here and deserialized by the OpenAI client's own config
    /// type.
    pub openai: Option<toml::Value>,
    /// `[brain.replay]`.
    pub replay: Option<ReplaySection>,
    /// Record every model request and answer to this MCAP file (`openai` only; relative: to
    /// this file; replaced at start).
    #[serde(default)]
    pub record: Option<PathBuf>,
}

/// `[brain.oracle]`.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OracleSection {
    /// How far ahead along the reference path it aims, metres (absent: 80 % of `d_max`).
    pub lookahead_m: Option<f64>,
    /// It answers `stop` within this distance of the goal, metres.
    pub stop_radius_m: f64,
}

impl Default for OracleSection {
    fn default() -> Self {
        Self {
            lookahead_m: None,
            stop_radius_m: 1.0,
        }
    }
}

/// `[brain.replay]`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReplaySection {
    /// The recording (relative: to the config file).
    pub file: PathBuf,
}

/// The counterfactual mode of a step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, serde::Serialize)]
pub enum Counterfactual {
    /// One turn: the model answers a move or stop.
    #[serde(rename = "off")]
    Off,
    /// Two turns: candidates, rollouts described in text, then the move.
    #[serde(rename = "text")]
    Text,
    /// Two turns, with an imagined view at the end of each reachable candidate.
    #[serde(rename = "text+images")]
    TextImages,
}

/// `[step]`: how a reasoning step runs.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StepSection {
    /// History window `w` (DESIGN §5: 5).
    pub history_window: usize,
    /// Retries of an unusable answer, with the error sent back, before the robot is held.
    pub retries: u32,
    /// Counterfactual rollouts.
    pub counterfactual: Counterfactual,
    /// Candidates `K` of a counterfactual step.
    pub k: usize,
    /// Maximum move distance, metres (absent: 3 m ground, 5 m drone).
    pub d_max_m: Option<f64>,
    /// Cruise speed of a `GoTo`, metres per second.
    pub speed_mps: f64,
    /// How long a command may wait for its `CommandAck`, seconds.
    pub ack_timeout_s: f64,
    /// How long a `GoTo` may take to end, seconds.
    pub goto_timeout_s: f64,
    /// How long the first `Scan` may take, seconds.
    pub scan_timeout_s: f64,
    /// Start every episode with the 4-view scan (paper Alg. 1: the agent first looks around);
    /// off, an episode scans only when the robot has sent no keyframe yet.
    pub initial_scan: bool,
    /// How long an episode waits for a robot whose link dropped to reconnect and resync,
    /// seconds (then it fails).
    pub reconnect_timeout_s: f64,
}

impl Default for StepSection {
    fn default() -> Self {
        Self {
            history_window: crate::prompt::DEFAULT_HISTORY_WINDOW,
            retries: 2,
            counterfactual: Counterfactual::Off,
            k: 3,
            d_max_m: None,
            speed_mps: 0.5,
            ack_timeout_s: 5.0,
            goto_timeout_s: 120.0,
            scan_timeout_s: 60.0,
            initial_scan: true,
            reconnect_timeout_s: 30.0,
        }
    }
}

/// `[episode]`: limits of one episode.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EpisodeSection {
    /// Reasoning steps at most.
    pub max_steps: u32,
    /// Wall time at most (the server's clock), seconds.
    pub max_time_s: f64,
}

impl Default for EpisodeSection {
    fn default() -> Self {
        Self {
            max_steps: 60,
            max_time_s: 1800.0,
        }
    }
}

fn invalid(field: &str, message: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        field: field.to_owned(),
        message: message.into(),
    }
}

impl Config {
    /// Parses a configuration; relative paths are resolved against `base_dir`.
    pub fn parse(text: &str, origin: &str, base_dir: &Path) -> Result<Self, ConfigError> {
        let mut c: Self = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: origin.to_owned(),
            message: e.to_string(),
        })?;
        if c.link.credentials_dir.is_relative() {
            c.link.credentials_dir = base_dir.join(&c.link.credentials_dir);
        }
        if let Some(r) = &mut c.brain.replay
            && r.file.is_relative()
        {
            r.file = base_dir.join(&r.file);
        }
        if let Some(r) = &mut c.brain.record
            && r.is_relative()
        {
            *r = base_dir.join(&*r);
        }
        c.validate()?;
        Ok(c)
    }

    /// Reads and parses `path`.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.display().to_string(),
            source,
        })?;
        let base = path.parent().unwrap_or_else(|| Path::new("."));
        Self::parse(&text, &path.display().to_string(), base)
    }

    /// Checks ranges and combinations.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !self.operator.listen.ip().is_loopback() {
            return Err(invalid(
                "operator.listen",
                format!(
                    "{} is not a loopback address; the operator API is plain HTTP and listens on \
                     127.0.0.1 only",
                    self.operator.listen
                ),
            ));
        }
        if self.operator.token_env.trim().is_empty() {
            return Err(invalid("operator.token_env", "must name a variable"));
        }
        let s = &self.step;
        if s.history_window == 0 {
            return Err(invalid("step.history_window", "must be at least 1"));
        }
        if s.retries > 10 {
            return Err(invalid("step.retries", "at most 10"));
        }
        if s.counterfactual != Counterfactual::Off && !(1..=8).contains(&s.k) {
            return Err(invalid("step.k", "must be 1..=8"));
        }
        if let Some(d) = s.d_max_m
            && !(d.is_finite() && d > 0.0)
        {
            return Err(invalid("step.d_max_m", "must be positive"));
        }
        for (field, v) in [
            ("step.speed_mps", s.speed_mps),
            ("step.ack_timeout_s", s.ack_timeout_s),
            ("step.goto_timeout_s", s.goto_timeout_s),
            ("step.scan_timeout_s", s.scan_timeout_s),
            ("step.reconnect_timeout_s", s.reconnect_timeout_s),
            ("episode.max_time_s", self.episode.max_time_s),
            (
                "brain.oracle.stop_radius_m",
                self.brain.oracle.stop_radius_m,
            ),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(invalid(field, format!("must be positive, not {v}")));
            }
        }
        if let Some(l) = self.brain.oracle.lookahead_m
            && !(l.is_finite() && l > 0.0)
        {
            return Err(invalid("brain.oracle.lookahead_m", "must be positive"));
        }
        if self.episode.max_steps == 0 {
            return Err(invalid("episode.max_steps", "must be at least 1"));
        }
        match self.brain.kind {
            BrainKind::Openai if self.brain.openai.is_none() => Err(invalid(
                "brain.openai",
                "kind = \"openai\" needs a [brain.openai] table",
            )),
            BrainKind::Replay if self.brain.replay.is_none() => Err(invalid(
                "brain.replay",
                "kind = \"replay\" needs a [brain.replay] table with `file`",
            )),
            _ => Ok(()),
        }
    }
}

/// A robot id usable as a file name and in URLs: 1–64 of `[A-Za-z0-9_-]`.
pub fn check_robot_id(id: &str) -> Result<(), ConfigError> {
    if id.is_empty()
        || id.len() > 64
        || !id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
    {
        return Err(invalid(
            "robot id",
            format!("{id:?} must be 1 to 64 characters of A-Z a-z 0-9 _ -"),
        ));
    }
    Ok(())
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> ConfigError + '_ {
    move |source| ConfigError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// The robots of a credentials folder (`robots/<id>.token`), sorted.
pub fn robot_ids(dir: &Path) -> Result<Vec<String>, ConfigError> {
    let robots = dir.join("robots");
    if !robots.exists() {
        return Ok(Vec::new());
    }
    let mut ids = Vec::new();
    for entry in std::fs::read_dir(&robots).map_err(io(&robots))? {
        let entry = entry.map_err(io(&robots))?;
        let name = entry.file_name();
        let Some(name) = name.to_str() else { continue };
        if let Some(id) = name.strip_suffix(".token")
            && check_robot_id(id).is_ok()
        {
            ids.push(id.to_owned());
        }
    }
    ids.sort();
    Ok(ids)
}

/// The tokens of every robot in a credentials folder.
pub fn load_tokens(dir: &Path) -> Result<TokenStore, ConfigError> {
    let mut store = TokenStore::new();
    for id in robot_ids(dir)? {
        let path = dir.join("robots").join(format!("{id}.token"));
        let token = std::fs::read_to_string(&path).map_err(io(&path))?;
        let token = token.trim();
        if token.is_empty() {
            return Err(invalid(
                "robot token",
                format!("{} is empty", path.display()),
            ));
        }
        store.insert(id, token);
    }
    Ok(store)
}

/// Issues a fresh token for `robot_id` into the credentials folder (mode 0600) and returns it.
pub fn add_robot(dir: &Path, robot_id: &str) -> Result<String, ConfigError> {
    check_robot_id(robot_id)?;
    let robots = dir.join("robots");
    std::fs::create_dir_all(&robots).map_err(io(&robots))?;
    let token = crate::link::credentials::generate_token()?;
    write_secret(
        &robots.join(format!("{robot_id}.token")),
        format!("{token}\n").as_bytes(),
    )?;
    Ok(token)
}

/// Removes `robot_id`'s token; `false` when it had none.
pub fn remove_robot(dir: &Path, robot_id: &str) -> Result<bool, ConfigError> {
    check_robot_id(robot_id)?;
    let path = dir.join("robots").join(format!("{robot_id}.token"));
    if !path.exists() {
        return Ok(false);
    }
    std::fs::remove_file(&path).map_err(io(&path))?;
    Ok(true)
}

/// Makes a credentials folder: a fresh TLS identity (unless one is there) and a token per
/// robot. Returns the identity.
pub fn init_credentials(dir: &Path) -> Result<ServerCredentials, ConfigError> {
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt as _;
        std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o700)).map_err(io(dir))?;
    }
    if dir.join("server.crt").exists() && dir.join("server.key").exists() {
        return Ok(ServerCredentials::read_from(dir)?);
    }
    let creds = ServerCredentials::generate_localhost()?;
    creds.write_to(dir)?;
    Ok(creds)
}
