//! The episode loop: one tokio task per robot that turns an instruction into validated
//! waypoints, one reasoning step at a time (paper Alg. 1, steps 3–4).
//!
//! 1. Wait for the robot's map snapshot and state; without keyframes, send `Scan` and wait for
//!    it to end, so the first step has ego views.
//! 2. The checklist call ([`prompt::checklist_prompt`], [`answer::parse_checklist_answer`]).
//! 3. Each step, when the robot is idle: a consistent copy of the [`Mirror`] →
//!    [`step::prepare_cached`] → the prompt (history window `w`, alerts including "previous
//!    action failed") → the brain → [`answer::parse_step_answer`] → [`step::PreparedStep::decode`].
//!    An unusable answer (unparsable, invalid, undecodable, refused by validation) goes back to
//!    the model with the exact error, up to `retries` times; when they run out the robot is sent
//!    `Hold` and the episode ends `failed`. A valid move becomes a `GoTo` (never an unvalidated
//!    waypoint), and the step waits for its `CommandAck` and then for the robot's `State` to
//!    report the action `SUCCEEDED` (reached) or `FAILED`/`CANCELLED` (failed); a timeout is a
//!    failure (and the robot is held). `stop` ends the episode `stopped`.
//! 4. With counterfactual rollouts on: the model first proposes up to `K` candidates, each is
//!    decoded and rolled out on the mirror ([`counterfactual::evaluate`], imagined views with
//!    `text+images`), and a second turn commits to one move or `stop`.
//!
//! Pause holds the robot after (or during) the current action and resumes it on resume; stop
//! holds it and ends the episode `aborted`. Every request and reply is kept in the
//! [`EpisodeReport`] (prompt text, image labels, reply, parsed action, waypoint, outcome) for
//! the operator API and the transcript.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use gta_proto::clock::{Clock, add_duration, duration_between};
use gta_proto::wire::{self, ActionStatus, VehicleKind, downlink};
use nalgebra::Point3;
use serde::{Deserialize, Serialize};
use tokio::sync::{broadcast, watch};

use crate::answer::{self, Action, ChecklistItem};
use crate::brain::oracle::OracleBrain;
use crate::brain::{
    Brain, ChatReply, ChatRequest, Message, Part, Purpose, ResponseSchema, Role, StepContext, Usage,
};
use crate::columns::ColumnGrid;
use crate::config::{Counterfactual, EpisodeSection, OracleSection, StepSection};
use crate::counterfactual;
use crate::decode::{DecodeConfig, Waypoint};
use crate::link::{Event, Hub, Mirror};
use crate::prompt::{self, HistoryEntry};
use crate::render::{ImaginedConfig, PinholeCamera};
use crate::sim_pause::{Paused, SimPause};
use crate::step::{self, PreparedStep, StepConfig, World};
use crate::views::KeyframeInfo;

/// What an episode is started with (the operator API's `POST /api/robots/{id}/episode` body).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeSpec {
    /// The instruction.
    pub instruction: String,
    /// For the oracle brain only (simulation): the reference path and goal, world metres.
    #[serde(default)]
    pub oracle: Option<OracleSpec>,
    /// Evaluation only: the simulator's control port (`gta-sim serve --control`, loopback
    /// only). The world is paused while the brain thinks (from the step's mirror copy to its
    /// decision, and for the checklist call) and resumed for the robot to act; without it the
    /// robot holds in real time while the brain thinks, as on hardware ([`crate::sim_pause`]).
    #[serde(default)]
    pub sim_control: Option<std::net::SocketAddr>,
}

/// The privileged part of a simulated episode, read by the oracle brain only.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OracleSpec {
    /// The reference path, world metres.
    pub reference_path: Vec<[f64; 3]>,
    /// The goal, world metres.
    pub goal: [f64; 3],
}

/// Where an episode is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EpisodeStatus {
    /// Waiting for the robot's map, state and first scan; the checklist call.
    Starting,
    /// Stepping.
    Running,
    /// Paused by the operator (the robot holds).
    Paused,
    /// The brain answered `stop`.
    Stopped,
    /// Ended by a failure (unusable answers after the retries, the brain unavailable, the
    /// robot gone); the robot was told to hold.
    Failed,
    /// Stopped (or e-stopped) by the operator.
    Aborted,
    /// The step or time budget ran out; the robot was told to hold.
    LimitReached,
}

impl EpisodeStatus {
    /// The episode has ended.
    pub fn is_finished(self) -> bool {
        !matches!(self, Self::Starting | Self::Running | Self::Paused)
    }
}

/// One request to the brain and what came back.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Exchange {
    /// What it was for.
    pub purpose: Purpose,
    /// The text of the server's last message (the prompt, or the feedback of a retry).
    pub prompt: String,
    /// The labels of the images attached to that message, in order.
    pub images: Vec<String>,
    /// The brain's reply text.
    pub reply: Option<String>,
    /// The model that answered.
    pub model: Option<String>,
    /// Latency of the request, milliseconds.
    pub latency_ms: f64,
    /// Why the reply could not be used (parse, decode or validation error), or why the brain
    /// gave none.
    pub error: Option<String>,
}

/// One reasoning step.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StepRecord {
    /// Step number, 1-based.
    pub step: u32,
    /// The robot's position at the start of the step, world metres.
    pub position_m: [f64; 3],
    /// The robot's heading at the start of the step, radians.
    pub yaw_rad: f64,
    /// The version of the mirrored map the step decided on.
    pub map_version: u64,
    /// Requests and replies, in order (retries included).
    pub exchanges: Vec<Exchange>,
    /// The reasoning of the answer that was used.
    pub thought: String,
    /// The checklist the answer returned.
    pub checklist: Vec<String>,
    /// The parsed action (`stop`, `move to (u, v) in view V`), if an answer was usable.
    pub action: Option<String>,
    /// The view the move refers to (`bev`, `0`..`3`).
    pub view: Option<String>,
    /// The validated waypoint sent as `GoTo`, world metres.
    pub waypoint_m: Option<[f64; 3]>,
    /// The `GoTo`'s command id.
    pub command_id: Option<u64>,
    /// How the step ended: `reached`, `failed: …`, `stop`, `no usable answer: …`.
    pub outcome: String,
    /// The brain's own time in this step (its reported latencies), milliseconds.
    pub brain_ms: f64,
    /// Everything else from the step's start to its decision (mirror copy, renders, prompt,
    /// parsing, decoding, rollouts), milliseconds: the decision overhead.
    pub overhead_ms: f64,
}

/// An episode as the operator API and the transcript see it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeReport {
    /// Episode number on this server (1-based).
    pub episode_id: u64,
    /// The robot.
    pub robot_id: String,
    /// The instruction.
    pub instruction: String,
    /// The brain's name.
    pub brain: String,
    /// Where it is.
    pub status: EpisodeStatus,
    /// Why it ended (or what it waits for).
    pub reason: Option<String>,
    /// Steps begun.
    pub step: u32,
    /// The current checklist.
    pub checklist: Vec<String>,
    /// The checklist call(s).
    pub checklist_exchanges: Vec<Exchange>,
    /// Every step.
    pub steps: Vec<StepRecord>,
    /// The robot's positions during the episode (from its states, 5 cm apart at least), world
    /// metres: the trajectory the metrics are computed on.
    pub trajectory_m: Vec<[f64; 3]>,
    /// Tokens used.
    pub usage: Usage,
    /// What those tokens cost, USD, at the model's configured price (`[brain.openai.price]`);
    /// `None` without a price.
    pub cost_usd: Option<f64>,
    /// Server clock at the start, nanoseconds.
    pub started_ns: i64,
    /// Server clock at the end, nanoseconds.
    pub ended_ns: Option<i64>,
    /// What an evaluator attached after the end ([`EpisodeManager::attach_metrics`]: NE, SR,
    /// SPL, nDTW, …, by name); `None` until then. The server has no ground truth of its own.
    pub metrics: Option<BTreeMap<String, f64>>,
}

impl EpisodeReport {
    /// The length of [`Self::trajectory_m`], metres.
    pub fn path_length_m(&self) -> f64 {
        self.trajectory_m
            .windows(2)
            .map(|w| {
                let d = [w[1][0] - w[0][0], w[1][1] - w[0][1], w[1][2] - w[0][2]];
                (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
            })
            .sum()
    }

    /// From the start to the end (or to `now_ns` while it runs), seconds.
    pub fn duration_s(&self, now_ns: i64) -> f64 {
        let end = self.ended_ns.unwrap_or(now_ns);
        end.saturating_sub(self.started_ns) as f64 / 1e9
    }

    /// The list entry of this episode.
    pub fn summary(&self, now_ns: i64) -> EpisodeSummary {
        EpisodeSummary {
            episode_id: self.episode_id,
            robot_id: self.robot_id.clone(),
            instruction: self.instruction.clone(),
            brain: self.brain.clone(),
            status: self.status,
            reason: self.reason.clone(),
            steps: self.step,
            started_ns: self.started_ns,
            ended_ns: self.ended_ns,
            duration_s: self.duration_s(now_ns),
            path_length_m: self.path_length_m(),
            usage: self.usage,
            tokens: self.usage.prompt_tokens + self.usage.completion_tokens,
            cost_usd: self.cost_usd,
            metrics: self.metrics.clone(),
        }
    }
}

/// One entry of the episode history (`GET /api/episodes`): what the server itself knows, and
/// the metrics an evaluator attached.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeSummary {
    /// Episode number on this server.
    pub episode_id: u64,
    /// The robot.
    pub robot_id: String,
    /// The instruction.
    pub instruction: String,
    /// The brain's name.
    pub brain: String,
    /// Where it is (its outcome once ended).
    pub status: EpisodeStatus,
    /// Why it ended.
    pub reason: Option<String>,
    /// Steps begun.
    pub steps: u32,
    /// Server clock at the start, nanoseconds.
    pub started_ns: i64,
    /// Server clock at the end, nanoseconds.
    pub ended_ns: Option<i64>,
    /// From the start to the end (or now, while it runs), seconds.
    pub duration_s: f64,
    /// The length of the path the server recorded, metres.
    pub path_length_m: f64,
    /// Tokens used.
    pub usage: Usage,
    /// Prompt and completion tokens together.
    pub tokens: u64,
    /// What they cost, USD (`None` without a price).
    pub cost_usd: Option<f64>,
    /// The evaluator's metrics, when attached.
    pub metrics: Option<BTreeMap<String, f64>>,
}

/// What the operator asks of a running episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Control {
    /// Keep going.
    Run,
    /// Hold the robot and take no new step until resumed.
    Pause,
    /// Hold the robot and end the episode.
    Stop,
}

/// Command ids for every command this server sends: increasing across episodes and operator
/// commands (robots refuse an id that is not newer), seeded from the clock so that a restarted
/// server keeps increasing too.
#[derive(Debug)]
pub struct CommandIds(AtomicU64);

impl CommandIds {
    /// Ids after the clock's current time in microseconds.
    pub fn seeded(clock: &dyn Clock) -> Self {
        let us = u64::try_from(clock.now().ns / 1000).unwrap_or(0);
        Self(AtomicU64::new(us.max(1)))
    }

    /// The next id.
    pub fn next(&self) -> u64 {
        self.0.fetch_add(1, Ordering::Relaxed) + 1
    }
}

/// Where an episode's answers come from.
#[derive(Debug, Clone)]
pub enum BrainSource {
    /// A new oracle per episode, from its [`OracleSpec`] (simulation only).
    Oracle(OracleSection),
    /// One brain for every episode (a model client, a replay).
    Shared(Arc<dyn Brain>),
}

/// How episodes run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeSettings {
    /// Step settings.
    pub step: StepSection,
    /// Limits.
    pub limits: EpisodeSection,
}

/// Why an episode could not start, or a control not apply.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum EpisodeError {
    /// The robot is not connected.
    #[error("robot {0:?} is not connected")]
    NotConnected(String),
    /// An episode is already running for this robot.
    #[error("robot {0:?} already has a running episode (stop it first)")]
    AlreadyRunning(String),
    /// No episode for this robot.
    #[error("robot {0:?} has no episode")]
    NoEpisode(String),
    /// The episode has ended.
    #[error("robot {0:?}'s episode has ended")]
    Finished(String),
    /// The request cannot be served as given.
    #[error("{0}")]
    BadRequest(String),
    /// No episode with this id is kept.
    #[error(
        "no episode {0} on this server (never started, or dropped: the last \
         {MAX_EPISODES_PER_ROBOT} per robot are kept)"
    )]
    UnknownEpisode(u64),
    /// The episode has not ended yet.
    #[error("episode {0} has not ended yet")]
    NotEnded(u64),
}

/// Images kept for the transcript, all steps together, bytes (the oldest go first).
pub const MAX_IMAGE_BYTES: usize = 256 << 20;

/// Episodes kept per robot (the oldest is dropped first, counted in
/// [`EpisodeManager::dropped_episodes`]). Only a robot's latest episode keeps its step images;
/// older ones keep their report and the trajectory picture rendered when they ended.
pub const MAX_EPISODES_PER_ROBOT: usize = 32;

/// The most metrics one episode takes.
pub const MAX_METRICS: usize = 64;

/// The longest metric name, bytes.
pub const MAX_METRIC_NAME: usize = 64;

/// Checks an evaluator's metrics: a JSON object of at most [`MAX_METRICS`] finite numbers,
/// named with `A-Z a-z 0-9 _ - .` (at most [`MAX_METRIC_NAME`] bytes). The error names what
/// was wrong.
pub fn validate_metrics(value: &serde_json::Value) -> Result<BTreeMap<String, f64>, String> {
    let serde_json::Value::Object(obj) = value else {
        return Err(format!(
            "the metrics must be a JSON object of numbers, e.g. {{\"spl\": 0.8}}, not {}",
            json_kind(value)
        ));
    };
    if obj.is_empty() {
        return Err("the metrics object is empty".into());
    }
    if obj.len() > MAX_METRICS {
        return Err(format!(
            "{} metrics; at most {MAX_METRICS} are taken",
            obj.len()
        ));
    }
    let mut out = BTreeMap::new();
    for (name, v) in obj {
        let name_ok = !name.is_empty()
            && name.len() <= MAX_METRIC_NAME
            && name
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'_' | b'-' | b'.'));
        if !name_ok {
            return Err(format!(
                "metric name {name:?} is not 1 to {MAX_METRIC_NAME} of A-Z a-z 0-9 _ - ."
            ));
        }
        let x = v
            .as_f64()
            .ok_or_else(|| format!("metric {name:?} is {}, not a number", json_kind(v)))?;
        if !x.is_finite() {
            return Err(format!("metric {name:?} is not finite"));
        }
        out.insert(name.clone(), x);
    }
    Ok(out)
}

fn json_kind(v: &serde_json::Value) -> &'static str {
    match v {
        serde_json::Value::Null => "null",
        serde_json::Value::Bool(_) => "a boolean",
        serde_json::Value::Number(_) => "a number",
        serde_json::Value::String(_) => "a string",
        serde_json::Value::Array(_) => "an array",
        serde_json::Value::Object(_) => "an object",
    }
}

struct Shared {
    report: EpisodeReport,
    bev_png: Option<Arc<[u8]>>,
    /// The trajectory picture rendered when the episode ended (no reference or goal).
    final_picture: Option<Arc<[u8]>>,
    /// `(step, label, PNG)` of every image shown to the brain, oldest first.
    images: std::collections::VecDeque<(u32, String, Arc<[u8]>)>,
    image_bytes: usize,
}

impl Shared {
    fn keep_image(&mut self, step: u32, label: &str, png: Arc<[u8]>) {
        self.image_bytes += png.len();
        self.images.push_back((step, label.to_owned(), png));
        while self.image_bytes > MAX_IMAGE_BYTES {
            let Some((_, _, old)) = self.images.pop_front() else {
                break;
            };
            self.image_bytes -= old.len();
        }
    }
}

/// An image label as a file name: `view 0` → `view_0`.
pub fn image_slug(label: &str) -> String {
    label.replace(' ', "_")
}

struct Handle {
    shared: Arc<Mutex<Shared>>,
    control: watch::Sender<Control>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

struct ManagerInner {
    hub: Hub,
    clock: Arc<dyn Clock>,
    ids: CommandIds,
    settings: EpisodeSettings,
    brain: BrainSource,
    episodes: Mutex<HashMap<String, Handle>>,
    history: Mutex<History>,
    next_episode: AtomicU64,
}

/// Every kept episode, oldest first.
#[derive(Default)]
struct History {
    kept: VecDeque<(u64, String, Arc<Mutex<Shared>>)>,
    dropped: u64,
}

/// A trajectory picture and whether it is the one rendered at the episode's end (`true`) or
/// rendered now on the robot's current map (`false`).
#[derive(Debug, Clone)]
pub struct Picture {
    /// The PNG.
    pub png: Arc<[u8]>,
    /// Rendered when the episode ended.
    pub at_end: bool,
}

/// Every robot's episode on one server. Cheap to clone.
#[derive(Clone)]
pub struct EpisodeManager {
    inner: Arc<ManagerInner>,
}

impl std::fmt::Debug for EpisodeManager {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EpisodeManager")
            .field("settings", &self.inner.settings)
            .finish_non_exhaustive()
    }
}

impl EpisodeManager {
    /// A manager over `hub`.
    pub fn new(
        hub: Hub,
        clock: Arc<dyn Clock>,
        settings: EpisodeSettings,
        brain: BrainSource,
    ) -> Self {
        let ids = CommandIds::seeded(clock.as_ref());
        Self {
            inner: Arc::new(ManagerInner {
                hub,
                clock,
                ids,
                settings,
                brain,
                episodes: Mutex::new(HashMap::new()),
                history: Mutex::new(History::default()),
                next_episode: AtomicU64::new(1),
            }),
        }
    }

    /// The hub.
    pub fn hub(&self) -> &Hub {
        &self.inner.hub
    }

    /// The server clock now, nanoseconds.
    pub fn now_ns(&self) -> i64 {
        self.inner.clock.now().ns
    }

    /// A fresh command id (for operator commands too).
    pub fn next_command_id(&self) -> u64 {
        self.inner.ids.next()
    }

    /// The name of the brain episodes use.
    pub fn brain_name(&self) -> String {
        match &self.inner.brain {
            BrainSource::Oracle(_) => "oracle (privileged)".to_owned(),
            BrainSource::Shared(b) => b.name(),
        }
    }

    /// Starts an episode for a connected robot (replacing an ended one). Must run inside a
    /// tokio runtime.
    pub fn start(&self, robot_id: &str, spec: &EpisodeSpec) -> Result<EpisodeReport, EpisodeError> {
        if spec.instruction.trim().is_empty() {
            return Err(EpisodeError::BadRequest("the instruction is empty".into()));
        }
        let connected = self
            .inner
            .hub
            .robots()
            .iter()
            .any(|r| r.robot_id == robot_id && r.connected);
        if !connected {
            return Err(EpisodeError::NotConnected(robot_id.to_owned()));
        }
        let vehicle = self
            .inner
            .hub
            .with_mirror(robot_id, |m| m.hello().vehicle_kind())
            .unwrap_or(VehicleKind::Rover);
        let config = step_config(vehicle, &self.inner.settings.step);
        let brain: Arc<dyn Brain> = match &self.inner.brain {
            BrainSource::Shared(b) => b.clone(),
            BrainSource::Oracle(o) => {
                let Some(or) = &spec.oracle else {
                    return Err(EpisodeError::BadRequest(
                        "the server's brain is the oracle (simulation only): the episode needs \
                         an \"oracle\" block with reference_path and goal"
                            .into(),
                    ));
                };
                if or
                    .reference_path
                    .iter()
                    .flatten()
                    .chain(&or.goal)
                    .any(|v| !v.is_finite())
                {
                    return Err(EpisodeError::BadRequest(
                        "oracle.reference_path and oracle.goal must be finite".into(),
                    ));
                }
                let lookahead = o.lookahead_m.unwrap_or(0.8 * config.decode.d_max_m);
                Arc::new(OracleBrain::new(
                    &or.reference_path,
                    or.goal,
                    lookahead,
                    o.stop_radius_m,
                ))
            }
        };
        let sim_pause = match spec.sim_control {
            None => None,
            Some(addr) => Some(Arc::new(
                SimPause::connect(addr).map_err(|e| EpisodeError::BadRequest(e.to_string()))?,
            )),
        };
        let mut episodes = lock(&self.inner.episodes);
        if let Some(h) = episodes.get(robot_id)
            && !lock(&h.shared).report.status.is_finished()
        {
            return Err(EpisodeError::AlreadyRunning(robot_id.to_owned()));
        }
        let report = EpisodeReport {
            episode_id: self.inner.next_episode.fetch_add(1, Ordering::Relaxed),
            robot_id: robot_id.to_owned(),
            instruction: spec.instruction.trim().to_owned(),
            brain: brain.name(),
            status: EpisodeStatus::Starting,
            reason: Some("waiting for the robot's map and state".into()),
            step: 0,
            checklist: Vec::new(),
            checklist_exchanges: Vec::new(),
            steps: Vec::new(),
            trajectory_m: Vec::new(),
            usage: Usage::default(),
            cost_usd: None,
            started_ns: self.inner.clock.now().ns,
            ended_ns: None,
            metrics: None,
        };
        let shared = Arc::new(Mutex::new(Shared {
            report: report.clone(),
            bev_png: None,
            final_picture: None,
            images: std::collections::VecDeque::new(),
            image_bytes: 0,
        }));
        let (control_tx, control_rx) = watch::channel(Control::Run);
        let runner = Runner {
            manager: self.clone(),
            robot_id: robot_id.to_owned(),
            instruction: report.instruction.clone(),
            brain,
            config,
            settings: self.inner.settings,
            shared: shared.clone(),
            control: control_rx,
            events: self.inner.hub.subscribe(),
            pending_alerts: Vec::new(),
            failed_alert: None,
            history: Vec::new(),
            checklist_items: Vec::new(),
            waypoints: Vec::new(),
            start_z: None,
            cache: step::StepCache::default(),
            unusable_streak: 0,
            sim_pause,
        };
        tokio::spawn(runner.run());
        {
            let mut history = lock(&self.inner.history);
            history
                .kept
                .push_back((report.episode_id, robot_id.to_owned(), shared.clone()));
            let mine = history.kept.iter().filter(|e| e.1 == robot_id).count();
            if mine > MAX_EPISODES_PER_ROBOT
                && let Some(at) = history.kept.iter().position(|e| e.1 == robot_id)
            {
                history.kept.remove(at);
                history.dropped += 1;
            }
        }
        let previous = episodes.insert(
            robot_id.to_owned(),
            Handle {
                shared,
                control: control_tx,
            },
        );
        // The previous episode stays in the history; its step images go (memory).
        if let Some(p) = previous {
            let mut sh = lock(&p.shared);
            sh.images.clear();
            sh.image_bytes = 0;
            sh.bev_png = None;
        }
        Ok(report)
    }

    /// The kept episode `episode_id`'s shared part.
    fn kept(&self, episode_id: u64) -> Result<Arc<Mutex<Shared>>, EpisodeError> {
        lock(&self.inner.history)
            .kept
            .iter()
            .find(|e| e.0 == episode_id)
            .map(|e| e.2.clone())
            .ok_or(EpisodeError::UnknownEpisode(episode_id))
    }

    /// Every kept episode of every robot, newest first.
    pub fn episodes(&self) -> Vec<EpisodeSummary> {
        let now = self.inner.clock.now().ns;
        let kept: Vec<_> = lock(&self.inner.history)
            .kept
            .iter()
            .rev()
            .map(|e| e.2.clone())
            .collect();
        kept.iter().map(|sh| lock(sh).report.summary(now)).collect()
    }

    /// Episodes dropped from the history so far (beyond [`MAX_EPISODES_PER_ROBOT`]).
    pub fn dropped_episodes(&self) -> u64 {
        lock(&self.inner.history).dropped
    }

    /// A copy of the kept episode `episode_id`.
    pub fn episode(&self, episode_id: u64) -> Result<EpisodeReport, EpisodeError> {
        let shared = self.kept(episode_id)?;
        let report = lock(&shared).report.clone();
        Ok(report)
    }

    /// An image step `step` of episode `episode_id` showed the brain ([`Self::step_image`]);
    /// only a robot's latest episode keeps them.
    pub fn episode_step_image(&self, episode_id: u64, step: u32, slug: &str) -> Option<Arc<[u8]>> {
        let shared = self.kept(episode_id).ok()?;
        let sh = lock(&shared);
        sh.images
            .iter()
            .find(|(s, l, _)| *s == step && image_slug(l) == slug)
            .map(|(_, _, png)| png.clone())
    }

    /// Whether episode `episode_id` still has the image (`step`, `label`).
    pub fn has_step_image(&self, episode_id: u64, step: u32, label: &str) -> bool {
        self.kept(episode_id).is_ok_and(|shared| {
            lock(&shared)
                .images
                .iter()
                .any(|(s, l, _)| *s == step && l == label)
        })
    }

    /// Attaches an evaluator's metrics ([`validate_metrics`]) to the ended episode
    /// `episode_id`, replacing any attached before; the updated report.
    pub fn attach_metrics(
        &self,
        episode_id: u64,
        metrics: &serde_json::Value,
    ) -> Result<EpisodeReport, EpisodeError> {
        let shared = self.kept(episode_id)?;
        let metrics = validate_metrics(metrics).map_err(EpisodeError::BadRequest)?;
        let mut sh = lock(&shared);
        if !sh.report.status.is_finished() {
            return Err(EpisodeError::NotEnded(episode_id));
        }
        sh.report.metrics = Some(metrics);
        Ok(sh.report.clone())
    }

    /// Episode `episode_id`'s trajectory picture: with no `reference` or `goal`, the one
    /// rendered when it ended; otherwise (or while it runs, or when that render failed)
    /// rendered now on its robot's current map ([`Self::trajectory_png`]).
    pub fn episode_trajectory_png(
        &self,
        episode_id: u64,
        reference: &[[f64; 3]],
        goal: Option<[f64; 3]>,
        success_radius_m: f64,
    ) -> Result<Picture, EpisodeError> {
        let shared = self.kept(episode_id)?;
        let (report, stored) = {
            let sh = lock(&shared);
            (sh.report.clone(), sh.final_picture.clone())
        };
        if let Some(png) = stored
            && reference.is_empty()
            && goal.is_none()
        {
            return Ok(Picture { png, at_end: true });
        }
        let png = self.render_picture(&report, reference, goal, success_radius_m)?;
        Ok(Picture {
            png: Arc::from(png),
            at_end: false,
        })
    }

    /// Pauses, resumes or stops `robot_id`'s episode.
    pub fn control(&self, robot_id: &str, control: Control) -> Result<EpisodeReport, EpisodeError> {
        let episodes = lock(&self.inner.episodes);
        let h = episodes
            .get(robot_id)
            .ok_or_else(|| EpisodeError::NoEpisode(robot_id.to_owned()))?;
        let report = lock(&h.shared).report.clone();
        if report.status.is_finished() {
            return Err(EpisodeError::Finished(robot_id.to_owned()));
        }
        h.control.send_replace(control);
        Ok(report)
    }

    /// A copy of `robot_id`'s latest episode.
    pub fn report(&self, robot_id: &str) -> Option<EpisodeReport> {
        let episodes = lock(&self.inner.episodes);
        let h = episodes.get(robot_id)?;
        Some(lock(&h.shared).report.clone())
    }

    /// An image step `step` of `robot_id`'s latest episode showed the brain, by its label's
    /// slug ([`image_slug`]: `bev`, `view_0`..`view_3`, `imagined_1`..); `None` when there is
    /// none (or it was dropped to stay within [`MAX_IMAGE_BYTES`]).
    pub fn step_image(&self, robot_id: &str, step: u32, slug: &str) -> Option<Arc<[u8]>> {
        let episodes = lock(&self.inner.episodes);
        let h = episodes.get(robot_id)?;
        let sh = lock(&h.shared);
        sh.images
            .iter()
            .find(|(s, l, _)| *s == step && image_slug(l) == slug)
            .map(|(_, _, png)| png.clone())
    }

    /// The last BEV the model saw in `robot_id`'s latest episode (PNG).
    pub fn bev_png(&self, robot_id: &str) -> Option<Arc<[u8]>> {
        let episodes = lock(&self.inner.episodes);
        let h = episodes.get(robot_id)?;
        lock(&h.shared).bev_png.clone()
    }

    /// The trajectory picture of `robot_id`'s latest episode (PNG,
    /// [`crate::render::trajectory`]): the whole mirrored map, the path the episode recorded,
    /// its waypoints and where the robot is now, with an evaluation's `reference` path and
    /// `goal` (robot frame, metres; success ring of `success_radius_m`). For people only.
    pub fn trajectory_png(
        &self,
        robot_id: &str,
        reference: &[[f64; 3]],
        goal: Option<[f64; 3]>,
        success_radius_m: f64,
    ) -> Result<Vec<u8>, EpisodeError> {
        let report = self
            .report(robot_id)
            .ok_or_else(|| EpisodeError::NoEpisode(robot_id.to_owned()))?;
        self.render_picture(&report, reference, goal, success_radius_m)
    }

    /// The trajectory picture of `report` on its robot's current map; refuses a reference,
    /// goal or radius that is not finite (the radius must be ≥ 0).
    fn render_picture(
        &self,
        report: &EpisodeReport,
        reference: &[[f64; 3]],
        goal: Option<[f64; 3]>,
        success_radius_m: f64,
    ) -> Result<Vec<u8>, EpisodeError> {
        let finite = |p: &[f64; 3]| p.iter().all(|v| v.is_finite());
        let valid = reference.iter().all(finite)
            && goal.as_ref().is_none_or(finite)
            && success_radius_m.is_finite()
            && success_radius_m >= 0.0;
        if !valid {
            return Err(EpisodeError::BadRequest(
                "reference_path, goal and success_radius_m must be finite (the radius ≥ 0)".into(),
            ));
        }
        let robot_id = report.robot_id.as_str();
        let mirror = self
            .inner
            .hub
            .mirror_snapshot(robot_id)
            .ok_or_else(|| EpisodeError::NotConnected(robot_id.to_owned()))?;
        let vehicle = mirror.hello().vehicle_kind();
        let config = step_config(vehicle, &self.inner.settings.step);
        let (position, yaw) = mirror
            .state()
            .and_then(pose_of)
            .or_else(|| report.trajectory_m.last().map(|p| (*p, 0.0)))
            .ok_or_else(|| {
                EpisodeError::BadRequest(format!("robot {robot_id:?} has reported no pose"))
            })?;
        let floor_z_m = mirror
            .map()
            .top_surface_height(position[0], position[1], position[2] + 0.2)
            .unwrap_or(position[2] - config.decode.target_height_m);
        let params = crate::columns::ColumnParams {
            step_m: config.nav.step_m,
            ..crate::columns::ColumnParams::for_robot(floor_z_m, config.nav.robot_height_m)
        };
        let columns = ColumnGrid::from_map(mirror.map(), params);
        let xy = |p: &[f64; 3]| [p[0], p[1]];
        let path: Vec<[f64; 2]> = report.trajectory_m.iter().map(xy).collect();
        let waypoints: Vec<[f64; 2]> = report
            .steps
            .iter()
            .filter_map(|s| s.waypoint_m.as_ref().map(xy))
            .collect();
        let reference: Vec<[f64; 2]> = reference.iter().map(xy).collect();
        let pic = crate::render::trajectory::TrajectoryPicture {
            agent: crate::render::Pose2 {
                x_m: position[0],
                y_m: position[1],
                yaw_rad: yaw,
            },
            path: &path,
            waypoints: &waypoints,
            reference: &reference,
            goal: goal.as_ref().map(xy),
            success_radius_m,
        };
        let bev = crate::render::trajectory::render_trajectory(&columns, &pic, &config.bev);
        bev.image
            .to_png()
            .map_err(|e| EpisodeError::BadRequest(format!("encoding the picture: {e}")))
    }

    /// Waits until `robot_id`'s episode has ended (or `timeout` passed); its report.
    pub async fn wait_finished(&self, robot_id: &str, timeout: Duration) -> Option<EpisodeReport> {
        let poll = async {
            loop {
                if let Some(r) = self.report(robot_id)
                    && r.status.is_finished()
                {
                    return r;
                }
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        };
        tokio::time::timeout(timeout, poll).await.ok()
    }
}

/// The step configuration of a vehicle, with the `[step]` settings applied.
pub fn step_config(vehicle: VehicleKind, s: &StepSection) -> StepConfig {
    let mut c = StepConfig::ground();
    if vehicle == VehicleKind::Drone {
        "drone".clone_into(&mut c.robot_kind);
        c.decode = DecodeConfig::drone();
        // its camera, tilted down, first sees the floor about 0.8 m ahead at flight height; the
        // air it has flown through is free
        c.nav.occupied_radius_m = 1.0;
        // the onboard planner's clearance (robot radius 0.25 m + margin 0.15 m of the example
        // drone config): a waypoint closer to an obstacle would be refused there
        c.nav.robot_radius_m = 0.4;
        c.nav.body_radius_m = 0.25;
    } else {
        // the onboard rover's shape (onboard/config/sim-rover.toml `[motion]`), which its `GoTo`
        // validation plans with: clearance = robot radius 0.18 m + margin 0.1 m, body height
        // 0.45 m (the step, 0.1 m, is the default); the floor grid follows that rule
        c.nav.robot_radius_m = 0.28;
        c.nav.body_radius_m = 0.18;
        c.nav.robot_height_m = 0.45;
        // and `blind_radius_m` 0.6: its level camera 0.3 m up (vertical field of view 64°)
        // first sees the floor about 0.5 m from its centre; unobserved floor within that counts
        // as free on both sides
        c.nav.occupied_radius_m = 0.6;
    }
    if let Some(d) = s.d_max_m {
        c.decode.d_max_m = d;
    }
    c.history_window = s.history_window;
    c
}

/// How an action ended.
#[derive(Debug, Clone, PartialEq)]
enum ActionEnd {
    Done,
    Failed(String),
    Aborted,
}

/// An answer that can be acted on.
enum Decision {
    Stop,
    Go(Box<Waypoint>),
}

struct Runner {
    manager: EpisodeManager,
    robot_id: String,
    instruction: String,
    brain: Arc<dyn Brain>,
    config: StepConfig,
    settings: EpisodeSettings,
    shared: Arc<Mutex<Shared>>,
    control: watch::Receiver<Control>,
    events: broadcast::Receiver<Event>,
    /// Robot alerts since the last step.
    pending_alerts: Vec<wire::Alert>,
    /// Why the previous action failed (for the next step's alerts).
    failed_alert: Option<String>,
    history: Vec<HistoryEntry>,
    checklist_items: Vec<ChecklistItem>,
    waypoints: Vec<[f64; 2]>,
    start_z: Option<f64>,
    cache: step::StepCache,
    /// Steps in a row that ended with no usable answer.
    unusable_streak: u32,
    /// Evaluation: the simulator to hold still while thinking.
    sim_pause: Option<Arc<SimPause>>,
}

/// The success ring of a trajectory picture without an evaluation's goal, metres.
pub const DEFAULT_SUCCESS_RADIUS_M: f64 = 3.0;

/// Steps in a row with no usable answer after which the episode fails; before that the robot
/// holds, scans (so the next step sees more of where it is) and the episode goes on.
const MAX_UNUSABLE_STEPS: u32 = 3;

/// How long a step waits for the mirror to catch up with the robot's map (polled every
/// [`MAP_POLL`]); then it decides on what the mirror has.
const MAP_CATCH_UP_POLLS: u32 = 250;
const MAP_POLL: Duration = Duration::from_millis(20);

fn pose_of(state: &wire::State) -> Option<([f64; 3], f64)> {
    let iso = wire::isometry(state.world_from_body.as_ref(), "world_from_body").ok()?;
    let t = iso.translation.vector;
    Some(([t.x, t.y, t.z], iso.rotation.euler_angles().2))
}

fn texts(m: &Message) -> (String, Vec<String>) {
    let mut text = String::new();
    let mut images = Vec::new();
    for p in &m.parts {
        match p {
            Part::Text(t) => text.push_str(t),
            Part::Png { label, .. } => images.push(label.clone()),
        }
    }
    (text, images)
}

fn retry_feedback(error: &str) -> String {
    format!(
        "Your previous answer could not be executed: {error}. Reply again with exactly one JSON \
         object in the required format and nothing else."
    )
}

impl Runner {
    fn hub(&self) -> &Hub {
        &self.manager.inner.hub
    }

    fn clock(&self) -> &dyn Clock {
        self.manager.inner.clock.as_ref()
    }

    fn update(&self, f: impl FnOnce(&mut Shared)) {
        f(&mut lock(&self.shared));
    }

    fn finish(&self, status: EpisodeStatus, reason: impl Into<String>) {
        let now = self.clock().now().ns;
        let reason = reason.into();
        self.update(|s| {
            s.report.status = status;
            s.report.reason = Some(reason);
            s.report.ended_ns = Some(now);
        });
    }

    fn send(&self, body: downlink::Body) -> Result<(), String> {
        self.hub()
            .send(&self.robot_id, body)
            .map_err(|e| e.to_string())
    }

    fn hold(&self) {
        let id = self.manager.next_command_id();
        // A robot that is gone holds by itself (DESIGN §2).
        let _ = self.send(downlink::Body::Hold(wire::Hold { command_id: id }));
    }

    fn record_pose(&self) {
        let Some(pose) = self
            .hub()
            .with_mirror(&self.robot_id, |m| m.state().and_then(pose_of))
            .flatten()
        else {
            return;
        };
        self.update(|s| {
            let t = &mut s.report.trajectory_m;
            let far = t.last().is_none_or(|p| {
                let d = [p[0] - pose.0[0], p[1] - pose.0[1], p[2] - pose.0[2]];
                (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt() >= 0.05
            });
            if far {
                t.push(pose.0);
            }
        });
    }

    /// Handles events that arrived; `Err` when the robot disconnected.
    fn drain_events(&mut self) -> Result<(), String> {
        loop {
            match self.events.try_recv() {
                Ok(e) => self.on_event(&e)?,
                Err(broadcast::error::TryRecvError::Lagged(_)) => {}
                Err(_) => return Ok(()),
            }
        }
    }

    fn on_event(&mut self, e: &Event) -> Result<(), String> {
        match e {
            Event::Alert { robot_id, alert } if *robot_id == self.robot_id => {
                self.pending_alerts.push(alert.clone());
            }
            Event::State { robot_id } if *robot_id == self.robot_id => self.record_pose(),
            Event::Disconnected { robot_id, reason } if *robot_id == self.robot_id => {
                return Err(format!("the robot disconnected ({reason})"));
            }
            _ => {}
        }
        Ok(())
    }

    async fn run(mut self) {
        let started = self.clock().now();
        let end = match self.run_inner(started).await {
            Ok(()) => return,
            Err(end) => end,
        };
        let (status, reason) = end;
        if status != EpisodeStatus::Stopped {
            self.hold();
        }
        self.finish(status, reason);
        // The picture for the history, on the map as it is at the end (the robot may be gone
        // later). Without a map or pose there is none; the history then renders on request.
        let report = lock(&self.shared).report.clone();
        let manager = self.manager.clone();
        let png = tokio::task::spawn_blocking(move || {
            manager.render_picture(&report, &[], None, DEFAULT_SUCCESS_RADIUS_M)
        })
        .await;
        if let Ok(Ok(png)) = png {
            self.update(|sh| sh.final_picture = Some(Arc::from(png)));
        }
    }

    /// The episode; `Err((status, reason))` ends it (a stop too).
    async fn run_inner(&mut self, started: wire::Timestamp) -> Result<(), (EpisodeStatus, String)> {
        let s = self.settings.step;
        let fail = |r: String| (EpisodeStatus::Failed, r);
        self.wait_ready(Duration::from_secs_f64(s.scan_timeout_s))
            .await?;
        // A scan first (always, unless the config says otherwise; and whenever there are no
        // keyframes), so the first step sees all around and has ego views.
        let keyframes = self
            .hub()
            .with_mirror(&self.robot_id, |m| m.keyframes().len())
            .unwrap_or(0);
        if keyframes == 0 || s.initial_scan {
            self.update(|sh| sh.report.reason = Some("scanning".into()));
            let id = self.manager.next_command_id();
            self.send(downlink::Body::Scan(wire::Scan { command_id: id }))
                .map_err(fail)?;
            match self
                .await_action(id, Duration::from_secs_f64(s.scan_timeout_s))
                .await
            {
                ActionEnd::Done => {}
                ActionEnd::Aborted => {
                    return Err((EpisodeStatus::Aborted, "stopped by the operator".into()));
                }
                ActionEnd::Failed(why) => {
                    return Err(fail(format!("the first scan failed: {why}")));
                }
            }
        }
        self.checklist().await?;
        self.update(|sh| {
            sh.report.status = EpisodeStatus::Running;
            sh.report.reason = None;
        });
        loop {
            if let Err(why) = self.drain_events() {
                self.wait_reconnect(&why).await?;
            }
            self.check_control().await?;
            let step_no = lock(&self.shared).report.step + 1;
            if step_no > self.settings.limits.max_steps {
                return Err((
                    EpisodeStatus::LimitReached,
                    format!(
                        "the step budget ({}) ran out",
                        self.settings.limits.max_steps
                    ),
                ));
            }
            let elapsed = duration_between(started, self.clock().now());
            if elapsed.as_secs_f64() > self.settings.limits.max_time_s {
                return Err((
                    EpisodeStatus::LimitReached,
                    format!(
                        "the time budget ({} s) ran out",
                        self.settings.limits.max_time_s
                    ),
                ));
            }
            self.update(|sh| sh.report.step = step_no);
            self.step(step_no).await?;
        }
    }

    /// Waits (up to [`MAP_CATCH_UP_POLLS`] × [`MAP_POLL`]) until the mirror holds the map the
    /// robot reports having now. After a move or a scan the robot's map can be ahead of its
    /// mirror by what the uplink's byte budget has not sent yet, and a step decided on the older
    /// map finds unknown space where the robot has already looked (a scan's views would be in
    /// the prompt, its map not).
    async fn await_map(&mut self) {
        let mirror_at = |m: &crate::link::Mirror| {
            (
                m.state().map(|s| s.map_version),
                m.version(),
                m.awaiting_snapshot(),
            )
        };
        let Some((Some(target), _, _)) = self.hub().with_mirror(&self.robot_id, mirror_at) else {
            return;
        };
        for _ in 0..MAP_CATCH_UP_POLLS {
            match self.hub().with_mirror(&self.robot_id, mirror_at) {
                Some((_, version, false)) if version >= target => return,
                None => return,
                Some(_) => {}
            }
            tokio::time::sleep(MAP_POLL).await;
        }
    }

    /// Waits for the robot's snapshot and a state.
    async fn wait_ready(&mut self, timeout: Duration) -> Result<(), (EpisodeStatus, String)> {
        let deadline = add_duration(self.clock().now(), timeout);
        loop {
            // A drop here is waited out like the rest: the mirror awaits the new snapshot.
            let _ = self.drain_events();
            let ready = self.connected_and_synced();
            if ready {
                return Ok(());
            }
            if *self.control.borrow() == Control::Stop {
                return Err((EpisodeStatus::Aborted, "stopped by the operator".into()));
            }
            if self.clock().now().ns >= deadline.ns {
                return Err((
                    EpisodeStatus::Failed,
                    format!(
                        "no map snapshot and pose from the robot within {:.0} s",
                        timeout.as_secs_f64()
                    ),
                ));
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    /// The robot is connected, its mirror has the current snapshot, and it sent a pose.
    fn connected_and_synced(&self) -> bool {
        let connected = self
            .hub()
            .robots()
            .iter()
            .any(|r| r.robot_id == self.robot_id && r.connected);
        connected
            && self
                .hub()
                .with_mirror(&self.robot_id, |m| {
                    !m.awaiting_snapshot() && m.state().and_then(pose_of).is_some()
                })
                .unwrap_or(false)
    }

    /// After the robot's link dropped (`why`): waits for it to reconnect and resync (the
    /// robot holds meanwhile, DESIGN §2), or fails the episode after `reconnect_timeout_s`.
    async fn wait_reconnect(&mut self, why: &str) -> Result<(), (EpisodeStatus, String)> {
        let timeout = Duration::from_secs_f64(self.settings.step.reconnect_timeout_s);
        let note = format!("link lost ({why}); waiting for the robot to reconnect");
        self.update(|sh| sh.report.reason = Some(note));
        let deadline = add_duration(self.clock().now(), timeout);
        loop {
            let _ = self.drain_events();
            if self.connected_and_synced() {
                self.update(|sh| sh.report.reason = None);
                // The robot held when its link dropped and stays held until told to go on
                // (it never drives off by itself, DESIGN §2); the episode goes on, so tell it.
                let id = self.manager.next_command_id();
                let _ = self.send(downlink::Body::Resume(wire::Resume { command_id: id }));
                return Ok(());
            }
            if *self.control.borrow() == Control::Stop {
                return Err((EpisodeStatus::Aborted, "stopped by the operator".into()));
            }
            if self.clock().now().ns >= deadline.ns {
                return Err((
                    EpisodeStatus::Failed,
                    format!(
                        "the robot's link dropped ({why}) and it did not reconnect and resync \
                         within {:.0} s",
                        timeout.as_secs_f64()
                    ),
                ));
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    /// Pause: hold until resumed. Stop: end.
    async fn check_control(&mut self) -> Result<(), (EpisodeStatus, String)> {
        let c = *self.control.borrow_and_update();
        match c {
            Control::Run => Ok(()),
            Control::Stop => Err((EpisodeStatus::Aborted, "stopped by the operator".into())),
            Control::Pause => {
                self.hold();
                self.update(|sh| sh.report.status = EpisodeStatus::Paused);
                loop {
                    if self.control.changed().await.is_err() {
                        return Err((EpisodeStatus::Aborted, "the server is shutting down".into()));
                    }
                    let c = *self.control.borrow_and_update();
                    match c {
                        Control::Pause => {}
                        Control::Stop => {
                            return Err((EpisodeStatus::Aborted, "stopped by the operator".into()));
                        }
                        Control::Run => break,
                    }
                }
                let id = self.manager.next_command_id();
                let _ = self.send(downlink::Body::Resume(wire::Resume { command_id: id }));
                self.update(|sh| sh.report.status = EpisodeStatus::Running);
                Ok(())
            }
        }
    }

    /// Sends nothing; waits for command `id`'s ack and its end as the robot's state reports it.
    async fn await_action(&mut self, id: u64, timeout: Duration) -> ActionEnd {
        let ack_timeout = Duration::from_secs_f64(self.settings.step.ack_timeout_s);
        let now = self.clock().now();
        let mut ack_deadline = Some(add_duration(now, ack_timeout));
        let mut deadline = add_duration(now, timeout);
        loop {
            let event = tokio::select! {
                e = tokio::time::timeout(Duration::from_millis(100), self.events.recv()) => e,
                changed = self.control.changed() => {
                    if changed.is_err() {
                        return ActionEnd::Aborted;
                    }
                    let c = *self.control.borrow_and_update();
                    match c {
                        Control::Stop => return ActionEnd::Aborted,
                        Control::Pause => {
                            let paused_at = self.clock().now();
                            if let Err((EpisodeStatus::Aborted, _)) = self.check_control_paused().await {
                                return ActionEnd::Aborted;
                            }
                            // Time paused does not count against the action.
                            let paused = duration_between(paused_at, self.clock().now());
                            deadline = add_duration(deadline, paused);
                        }
                        Control::Run => {}
                    }
                    continue;
                }
            };
            match event {
                Ok(Ok(e)) => {
                    if let Err(why) = self.on_event(&e) {
                        // The robot holds its goal while the link is down and goes on with it
                        // once resumed: wait for it as before, the outage not counted.
                        let lost_at = self.clock().now();
                        if self.wait_reconnect(&why).await.is_err() {
                            return ActionEnd::Failed(format!("the link was lost ({why})"));
                        }
                        let now = self.clock().now();
                        deadline = add_duration(deadline, duration_between(lost_at, now));
                        // an ack lost with the link: the command may never have arrived
                        if ack_deadline.is_some() {
                            ack_deadline = Some(add_duration(now, ack_timeout));
                        }
                    }
                    if let Event::CommandAck { robot_id, ack } = &e
                        && *robot_id == self.robot_id
                        && ack.command_id == id
                    {
                        if !ack.accepted {
                            let text = if ack.reason_text.is_empty() {
                                format!("{:?}", ack.reason())
                            } else {
                                ack.reason_text.clone()
                            };
                            return ActionEnd::Failed(format!("the robot refused it: {text}"));
                        }
                        ack_deadline = None;
                    }
                }
                Ok(Err(broadcast::error::RecvError::Lagged(_))) | Err(_) => {}
                Ok(Err(broadcast::error::RecvError::Closed)) => {
                    return ActionEnd::Failed("the server is shutting down".into());
                }
            }
            match self.action_status(id) {
                Some(ActionStatus::Succeeded) => return ActionEnd::Done,
                Some(ActionStatus::Failed) => {
                    let why = self
                        .pending_alerts
                        .iter()
                        .rev()
                        .find(|a| {
                            a.command_id == Some(id) || a.kind() == wire::AlertKind::ActionFailed
                        })
                        .map_or_else(
                            || "the robot reported it failed".to_owned(),
                            |a| a.text.clone(),
                        );
                    return ActionEnd::Failed(why);
                }
                Some(ActionStatus::Cancelled) => {
                    return ActionEnd::Failed("the robot cancelled it".into());
                }
                _ => {}
            }
            let now = self.clock().now();
            if ack_deadline.is_some_and(|d| now.ns >= d.ns) {
                return ActionEnd::Failed(format!(
                    "no CommandAck within {:.1} s",
                    ack_timeout.as_secs_f64()
                ));
            }
            if now.ns >= deadline.ns {
                return ActionEnd::Failed(format!(
                    "it did not end within {:.0} s",
                    timeout.as_secs_f64()
                ));
            }
        }
    }

    /// The robot's reported status of command `id`, if its latest state is about it.
    fn action_status(&self, id: u64) -> Option<ActionStatus> {
        self.hub()
            .with_mirror(&self.robot_id, |m| {
                m.state()
                    .filter(|s| s.action_command_id == Some(id))
                    .map(wire::State::action_status)
            })
            .flatten()
    }

    /// Pause in the middle of an action: hold, wait for resume (or stop), resume the robot.
    async fn check_control_paused(&mut self) -> Result<(), (EpisodeStatus, String)> {
        // `check_control` reads the current value, which is `Pause`.
        self.control.mark_changed();
        self.check_control().await
    }

    async fn ask(
        &mut self,
        request: &ChatRequest,
        exchanges: &mut Vec<Exchange>,
    ) -> Result<ChatReply, (EpisodeStatus, String)> {
        let (prompt, images) = request.messages.last().map(texts).unwrap_or_default();
        let reply = self.brain.complete(request).await;
        match reply {
            Ok(r) => {
                exchanges.push(Exchange {
                    purpose: request.purpose,
                    prompt,
                    images,
                    reply: Some(r.text.clone()),
                    model: Some(r.model.clone()),
                    latency_ms: r.latency.as_secs_f64() * 1e3,
                    error: None,
                });
                let cost = |u| self.brain.cost_usd(u);
                self.update(|sh| {
                    sh.report.usage += r.usage;
                    sh.report.cost_usd = cost(sh.report.usage);
                });
                Ok(r)
            }
            Err(e) => {
                exchanges.push(Exchange {
                    purpose: request.purpose,
                    prompt,
                    images,
                    reply: None,
                    model: None,
                    latency_ms: 0.0,
                    error: Some(e.to_string()),
                });
                Err((
                    EpisodeStatus::Failed,
                    format!("the brain gave no answer: {e}"),
                ))
            }
        }
    }

    /// Evaluation: stops the simulated world until the guard is dropped or resumed.
    fn hold_world(&self) -> Result<Option<Paused>, (EpisodeStatus, String)> {
        self.sim_pause
            .as_ref()
            .map(SimPause::hold)
            .transpose()
            .map_err(|e| (EpisodeStatus::Failed, format!("pausing the simulator: {e}")))
    }

    /// Lets the world go on after [`Self::hold_world`].
    fn release_world(held: Option<Paused>) -> Result<(), (EpisodeStatus, String)> {
        match held {
            Some(p) => p.resume().map(drop).map_err(|e| {
                (
                    EpisodeStatus::Failed,
                    format!("resuming the simulator: {e}"),
                )
            }),
            None => Ok(()),
        }
    }

    async fn checklist(&mut self) -> Result<(), (EpisodeStatus, String)> {
        let held = self.hold_world()?;
        let r = self.checklist_inner().await;
        Self::release_world(held)?;
        r
    }

    async fn checklist_inner(&mut self) -> Result<(), (EpisodeStatus, String)> {
        self.update(|sh| sh.report.reason = Some("decomposing the instruction".into()));
        let text = prompt::checklist_prompt(&self.instruction)
            .map_err(|e| (EpisodeStatus::Failed, format!("checklist prompt: {e}")))?;
        let mut request = ChatRequest {
            robot_id: self.robot_id.clone(),
            purpose: Purpose::Checklist,
            messages: vec![Message::text(Role::User, text)],
            schema: Some(ResponseSchema {
                name: "checklist".into(),
                schema: answer::checklist_answer_schema(),
            }),
            context: None,
        };
        let mut exchanges = Vec::new();
        let mut result = Err(String::new());
        for _ in 0..=self.settings.step.retries {
            let r = self.ask(&request, &mut exchanges).await;
            let r = match r {
                Ok(r) => r,
                Err(e) => {
                    self.update(|sh| sh.report.checklist_exchanges.clone_from(&exchanges));
                    return Err(e);
                }
            };
            match answer::parse_checklist_answer(&r.text) {
                Ok(items) => {
                    result = Ok(items);
                    break;
                }
                Err(e) => {
                    if let Some(x) = exchanges.last_mut() {
                        x.error = Some(e.to_string());
                    }
                    request
                        .messages
                        .push(Message::text(Role::Assistant, r.text));
                    request
                        .messages
                        .push(Message::text(Role::User, e.feedback()));
                    result = Err(e.to_string());
                }
            }
        }
        let items: Vec<ChecklistItem> = match result {
            Ok(items) => items,
            Err(e) => {
                self.update(|sh| sh.report.checklist_exchanges.clone_from(&exchanges));
                return Err((
                    EpisodeStatus::Failed,
                    format!("no usable checklist after the retries: {e}"),
                ));
            }
        };
        self.update(|sh| {
            sh.report.checklist_exchanges = exchanges;
            sh.report.checklist = items.iter().map(ToString::to_string).collect();
        });
        self.history.clear();
        self.checklist_items = items;
        Ok(())
    }

    fn push_record(&self, record: &StepRecord) {
        let r = record.clone();
        self.update(|sh| {
            if sh.report.steps.last().is_some_and(|l| l.step == r.step) {
                sh.report.steps.pop();
            }
            sh.report.steps.push(r);
        });
    }

    fn push_history(&mut self, record: &StepRecord) {
        self.history.push(HistoryEntry {
            step: record.step,
            thought: record.thought.clone(),
            view: None,
            action: record
                .action
                .clone()
                .unwrap_or_else(|| "no usable answer".to_owned()),
            outcome: record.outcome.clone(),
        });
        if let (Some(h), Some(v)) = (self.history.last_mut(), &record.view) {
            h.view = Some(if v == "bev" {
                answer::ViewRef::Bev
            } else {
                answer::ViewRef::Ego(v.parse().unwrap_or(0))
            });
        }
    }

    /// One reasoning step: prepare, ask, decode, act.
    async fn step(&mut self, step_no: u32) -> Result<(), (EpisodeStatus, String)> {
        let fail = |r: String| (EpisodeStatus::Failed, r);
        self.await_map().await;
        let mirror = self
            .hub()
            .mirror_snapshot(&self.robot_id)
            .ok_or_else(|| fail("the robot's mirror is gone".into()))?;
        let (position, yaw) = mirror
            .state()
            .and_then(pose_of)
            .ok_or_else(|| fail("the robot's state has no pose".into()))?;
        let map_version = mirror.version();
        let start_z = *self.start_z.get_or_insert(position[2]);
        let mut alerts = std::mem::take(&mut self.pending_alerts);
        alerts.retain(|a| a.kind() != wire::AlertKind::ActionFailed);
        if let Some(why) = self.failed_alert.take() {
            alerts.push(wire::Alert {
                severity: wire::AlertSeverity::Warn.into(),
                kind: wire::AlertKind::ActionFailed.into(),
                text: why,
                ..Default::default()
            });
        }
        let trajectory: Vec<[f64; 2]> = lock(&self.shared)
            .report
            .trajectory_m
            .iter()
            .map(|p| [p[0], p[1]])
            .collect();
        let waypoints = self.waypoints.clone();
        let config = self.config.clone();
        let cache = std::mem::take(&mut self.cache);
        // From the mirror copy to the decision the world stands still in an evaluation (the
        // guard resumes it on every early return).
        let held = self.hold_world()?;
        let step_start = self.clock().now();
        let joined = tokio::task::spawn_blocking(move || {
            let mut cache = cache;
            let prepared = {
                let kfs: Vec<(KeyframeInfo, &[u8])> = mirror
                    .keyframes()
                    .filter_map(|k| {
                        let info = KeyframeInfo::from_wire(&k.keyframe).ok()?;
                        Some((info, k.keyframe.color_jpeg.as_slice()))
                    })
                    .collect();
                let stored: Vec<step::StoredKeyframe<'_>> = kfs
                    .iter()
                    .map(|(info, jpeg)| step::StoredKeyframe { info, jpeg })
                    .collect();
                let p = Point3::new(position[0], position[1], position[2]);
                let floor_z_m = mirror
                    .map()
                    .top_surface_height(p.x, p.y, p.z + 0.2)
                    .unwrap_or(p.z - config.decode.target_height_m);
                let world = World {
                    map: mirror.map(),
                    keyframes: &stored,
                    position: p,
                    yaw_rad: yaw,
                    floor_z_m,
                    height_change_m: p.z - start_z,
                    trajectory: &trajectory,
                    waypoints: &waypoints,
                    graph: mirror.topo(),
                    alerts: &alerts,
                };
                step::prepare_cached(&world, &config, &mut cache)
            };
            (prepared, cache, mirror)
        })
        .await;
        let (prepared, cache, mirror) =
            joined.map_err(|e| fail(format!("preparing step {step_no} panicked: {e}")))?;
        self.cache = cache;
        let prepared = prepared.map_err(|e| fail(format!("preparing step {step_no}: {e}")))?;
        let bev_png: Arc<[u8]> = Arc::from(prepared.bev_png.as_slice());
        self.update(|sh| {
            sh.bev_png = Some(bev_png.clone());
            sh.keep_image(step_no, "bev", bev_png.clone());
            for (png, cam) in prepared.ego_pngs.iter().zip(&prepared.ego_cameras) {
                sh.keep_image(
                    step_no,
                    &format!("view {}", cam.view_id),
                    Arc::from(png.as_slice()),
                );
            }
        });
        let context = StepContext {
            position,
            yaw_rad: yaw,
            bev: prepared.bev.transform,
        };
        let mut record = StepRecord {
            step: step_no,
            position_m: position,
            yaw_rad: yaw,
            map_version,
            exchanges: Vec::new(),
            thought: String::new(),
            checklist: Vec::new(),
            action: None,
            view: None,
            waypoint_m: None,
            command_id: None,
            outcome: "thinking".into(),
            brain_ms: 0.0,
            overhead_ms: 0.0,
        };
        self.push_record(&record);
        let robot = Point3::new(position[0], position[1], position[2]);
        let decided = self
            .decide(&prepared, &mirror, robot, context, bev_png, &mut record)
            .await;
        Self::release_world(held)?;
        let total_ms = duration_between(step_start, self.clock().now()).as_secs_f64() * 1e3;
        record.brain_ms = record.exchanges.iter().map(|x| x.latency_ms).sum();
        record.overhead_ms = (total_ms - record.brain_ms).max(0.0);
        let decision = match decided {
            Err(e) => {
                record.outcome = format!("failed: {}", e.1);
                self.push_record(&record);
                return Err(e);
            }
            Ok(Err(last)) => {
                let retries = self.settings.step.retries;
                record.outcome =
                    format!("no usable answer after {retries} retries: {last}; robot held");
                self.push_record(&record);
                self.push_history(&record);
                self.unusable_streak += 1;
                if self.unusable_streak >= MAX_UNUSABLE_STEPS {
                    return Err((
                        EpisodeStatus::Failed,
                        format!(
                            "step {step_no}: no usable answer after {retries} retries \
                             ({MAX_UNUSABLE_STEPS} steps in a row): {last}"
                        ),
                    ));
                }
                // Look around where the robot is now, then go on with the next step.
                self.failed_alert = Some(format!("no usable move was found: {last}"));
                let id = self.manager.next_command_id();
                let s = self.settings.step;
                self.send(downlink::Body::Scan(wire::Scan { command_id: id }))
                    .map_err(|r| (EpisodeStatus::Failed, r))?;
                return match self
                    .await_action(id, Duration::from_secs_f64(s.scan_timeout_s))
                    .await
                {
                    ActionEnd::Done | ActionEnd::Failed(_) => Ok(()),
                    ActionEnd::Aborted => {
                        Err((EpisodeStatus::Aborted, "stopped by the operator".into()))
                    }
                };
            }
            Ok(Ok(d)) => {
                self.unusable_streak = 0;
                d
            }
        };
        let waypoint = match decision {
            Decision::Stop => {
                record.outcome = "stop".into();
                self.push_record(&record);
                self.push_history(&record);
                return Err((EpisodeStatus::Stopped, "the brain answered stop".into()));
            }
            Decision::Go(w) => w,
        };
        let id = self.manager.next_command_id();
        let goto = waypoint.to_goto(id, self.settings.step.speed_mps);
        record.waypoint_m = Some(waypoint.target_m);
        record.command_id = Some(id);
        record.outcome = "running".into();
        self.push_record(&record);
        // Events from before this command are of no interest; keep their alerts. A link that
        // dropped since the step began: the move is not sent, the next step starts afresh.
        let sent = match self.drain_events() {
            Ok(()) => self.send(downlink::Body::GoTo(goto)),
            Err(why) => Err(why),
        };
        if let Err(why) = sent {
            record.outcome = format!("not sent: {why}");
            record.command_id = None;
            self.push_record(&record);
            self.push_history(&record);
            self.failed_alert = Some(format!("the move was not sent ({why})"));
            return self.wait_reconnect(&why).await;
        }
        self.waypoints
            .push([waypoint.target_m[0], waypoint.target_m[1]]);
        let end = self
            .await_action(
                id,
                Duration::from_secs_f64(self.settings.step.goto_timeout_s),
            )
            .await;
        record.outcome = match &end {
            ActionEnd::Done => "reached".to_owned(),
            ActionEnd::Failed(why) => format!("failed: {why}"),
            ActionEnd::Aborted => "stopped by the operator".to_owned(),
        };
        self.push_record(&record);
        self.push_history(&record);
        self.record_pose();
        match end {
            ActionEnd::Done => Ok(()),
            ActionEnd::Failed(why) => {
                // The robot may still be moving towards it: hold, and tell the model.
                self.hold();
                self.failed_alert = Some(why);
                Ok(())
            }
            ActionEnd::Aborted => Err((EpisodeStatus::Aborted, "stopped by the operator".into())),
        }
    }

    /// The images of a step as message parts: the BEV, then the ego views in order.
    fn image_parts(prepared: &PreparedStep, bev_png: Arc<[u8]>) -> Vec<Part> {
        let mut parts = vec![Part::Png {
            label: "bev".into(),
            bytes: bev_png,
        }];
        for (png, cam) in prepared.ego_pngs.iter().zip(&prepared.ego_cameras) {
            parts.push(Part::Png {
                label: format!("view {}", cam.view_id),
                bytes: Arc::from(png.as_slice()),
            });
        }
        parts
    }

    /// Asks until an answer is usable: `Ok(Err(last error))` when the retries ran out.
    async fn decide(
        &mut self,
        prepared: &PreparedStep,
        mirror: &Mirror,
        robot: Point3<f64>,
        context: StepContext,
        bev_png: Arc<[u8]>,
        record: &mut StepRecord,
    ) -> Result<Result<Decision, String>, (EpisodeStatus, String)> {
        let fail = |e: prompt::Error| (EpisodeStatus::Failed, format!("building the prompt: {e}"));
        let mode = self.settings.step.counterfactual;
        let k = self.settings.step.k;
        let text = {
            let inputs = prepared.inputs(
                &self.config,
                &self.instruction,
                &self.checklist_items,
                &self.history,
            );
            if mode == Counterfactual::Off {
                prompt::step_prompt(&inputs).map_err(fail)?
            } else {
                prompt::propose_prompt(&inputs, k).map_err(fail)?
            }
        };
        let mut parts = vec![Part::Text(text)];
        parts.extend(Self::image_parts(prepared, bev_png));
        let mut request = ChatRequest {
            robot_id: self.robot_id.clone(),
            purpose: Purpose::Step,
            messages: vec![Message {
                role: Role::User,
                parts,
            }],
            schema: Some(ResponseSchema {
                name: "step_answer".into(),
                schema: answer::step_answer_schema(),
            }),
            context: Some(context),
        };
        if mode != Counterfactual::Off {
            request.purpose = Purpose::Propose;
            request.schema = Some(ResponseSchema {
                name: "proposal".into(),
                schema: answer::proposal_schema(k),
            });
            let mut last = String::new();
            let mut proposal = None;
            for _ in 0..=self.settings.step.retries {
                let reply = self.ask(&request, &mut record.exchanges).await?;
                match answer::parse_proposal(&reply.text, k) {
                    Ok(p) => {
                        request
                            .messages
                            .push(Message::text(Role::Assistant, reply.text));
                        proposal = Some(p);
                        break;
                    }
                    Err(e) => {
                        if let Some(x) = record.exchanges.last_mut() {
                            x.error = Some(e.to_string());
                        }
                        request
                            .messages
                            .push(Message::text(Role::Assistant, reply.text));
                        request
                            .messages
                            .push(Message::text(Role::User, e.feedback()));
                        last = e.to_string();
                    }
                }
            }
            let Some(p) = proposal else {
                return Ok(Err(last));
            };
            record.thought.clone_from(&p.reasoning);
            record.checklist = p.checklist.iter().map(ToString::to_string).collect();
            if !p.checklist.is_empty() {
                self.checklist_items.clone_from(&p.checklist);
            }
            if p.stop {
                record.action = Some("stop".into());
                return Ok(Ok(Decision::Stop));
            }
            let outcomes = counterfactual::evaluate(
                &prepared.decode_inputs(mirror.map(), robot),
                &p.candidates,
                &self.config.decode,
                mirror.topo(),
            );
            let mut imagined_parts = Vec::new();
            let mut imagined = Vec::new();
            if mode == Counterfactual::TextImages {
                let views = counterfactual::imagined_views(
                    mirror.map(),
                    &outcomes,
                    &PinholeCamera::d435_scaled(320, 240),
                    self.config.decode.target_height_m.max(0.5),
                    &ImaginedConfig::default(),
                );
                let first = 2 + prepared.ego_pngs.len();
                for (n, (cand, view)) in views.into_iter().enumerate() {
                    let Ok(png) = view.image.to_png() else {
                        continue;
                    };
                    imagined.push((first + n, cand + 1));
                    let label = format!("imagined {}", cand + 1);
                    let bytes: Arc<[u8]> = Arc::from(png.as_slice());
                    let (step, b) = (record.step, bytes.clone());
                    self.update(|sh| sh.keep_image(step, &label, b));
                    imagined_parts.push(Part::Png { label, bytes });
                }
            }
            let text = prompt::rollouts_prompt(&outcomes, &imagined, self.config.decode.d_max_m)
                .map_err(fail)?;
            let mut parts = vec![Part::Text(text)];
            parts.extend(imagined_parts);
            request.messages.push(Message {
                role: Role::User,
                parts,
            });
            request.purpose = Purpose::Rollouts;
            request.schema = Some(ResponseSchema {
                name: "step_answer".into(),
                schema: answer::step_answer_schema(),
            });
        }
        self.answer_loop(request, prepared, mirror, robot, record)
            .await
    }

    /// Parses and decodes answers to `request`, sending errors back, until one is usable.
    async fn answer_loop(
        &mut self,
        mut request: ChatRequest,
        prepared: &PreparedStep,
        mirror: &Mirror,
        robot: Point3<f64>,
        record: &mut StepRecord,
    ) -> Result<Result<Decision, String>, (EpisodeStatus, String)> {
        let mut last = String::new();
        for _ in 0..=self.settings.step.retries {
            let reply = self.ask(&request, &mut record.exchanges).await?;
            let error = match answer::parse_step_answer(&reply.text) {
                Err(e) => (e.to_string(), e.feedback()),
                Ok(a) => {
                    record.thought.clone_from(&a.reasoning);
                    record.checklist = a.checklist.iter().map(ToString::to_string).collect();
                    record.action = Some(a.action.to_string());
                    if !a.checklist.is_empty() {
                        self.checklist_items.clone_from(&a.checklist);
                        let list = record.checklist.clone();
                        self.update(|sh| sh.report.checklist = list);
                    }
                    match a.action {
                        Action::Stop => {
                            record.view = None;
                            return Ok(Ok(Decision::Stop));
                        }
                        Action::Move(mv) => {
                            record.view = Some(mv.view.to_string());
                            match prepared.decode(mirror.map(), robot, &mv, &self.config) {
                                Ok(w) => return Ok(Ok(Decision::Go(Box::new(w)))),
                                Err(e) => (e.to_string(), retry_feedback(&e.to_string())),
                            }
                        }
                    }
                }
            };
            if let Some(x) = record.exchanges.last_mut() {
                x.error = Some(error.0.clone());
            }
            self.push_record(record);
            request
                .messages
                .push(Message::text(Role::Assistant, reply.text));
            request.messages.push(Message::text(Role::User, error.1));
            last = error.0;
        }
        Ok(Err(last))
    }
}
