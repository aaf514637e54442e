//! The operator HTTP API (plain HTTP/1.1 on 127.0.0.1, JSON), for the web console (issue 7)
//! and `gta-sim run` (issue 6).
//!
//! Every `/api` request needs `Authorization: Bearer TOKEN` (the token from the env variable
//! `[operator] token_env`); a missing or wrong token is `401 {"error": "..."}`. A robot the
//! server has never seen is `404`. Errors are always `{"error": "text"}`.
//!
//! | method and path | answer |
//! |---|---|
//! | `GET /api/robots` | `{"robots": [{"robot_id", "vehicle_kind", "connected", "map_version", "hash_matches", "uplink_bytes", "episode_status"}]}` |
//! | `GET /api/robots/{id}/state` | the live state, below |
//! | `POST /api/robots/{id}/episode` | body `{"instruction": "...", "oracle": {"reference_path": [[x,y,z], ...], "goal": [x,y,z]}, "sim_control": "127.0.0.1:PORT"}` (`oracle` only for the oracle brain, simulation; `sim_control`: evaluation only, the simulator paused while the brain thinks, loopback only, `400` when it does not answer); `200` the new episode (as `GET .../episode`), `400` bad body or missing oracle block, `409` not connected or already running |
//! | `POST /api/robots/{id}/episode/pause`, `/resume`, `/stop` | `200` the episode; `404` none; `409` it has ended |
//! | `POST /api/robots/{id}/hold`, `/land`, `/estop` | sent as downlink commands: `200 {"command_id", "ack": {"accepted", "reason", "reason_text"}}`, `504 {"error", "command_id"}` when no `CommandAck` came in time, `409` not connected. `hold` also pauses the episode, `land` and `estop` stop it |
//! | `GET /api/robots/{id}/episode` | the episode: `{"episode_id", "robot_id", "instruction", "brain", "status", "reason", "step", "checklist", "checklist_exchanges", "steps": [{"step", "position_m", "yaw_rad", "map_version", "exchanges": [{"purpose", "prompt", "images", "reply", "model", "latency_ms", "error"}], "thought", "checklist", "action", "view", "waypoint_m", "command_id", "outcome", "brain_ms", "overhead_ms"}], "trajectory_m": [[x,y,z]...], "usage": {"prompt_tokens", "completion_tokens"}, "cost_usd" (null without a price), "started_ns", "ended_ns"}`; `status` is `starting`, `running`, `paused`, `stopped` (the brain said stop), `failed`, `aborted` or `limit_reached` |
//! | `GET /api/robots/{id}/bev.png` | the last BEV the model saw (`image/png`) |
//! | `POST /api/robots/{id}/episode/trajectory.png` | the episode's trajectory picture for people (`image/png`): the whole map, the path travelled, waypoints, the robot; body `{"reference_path": [[x,y,z], ...], "goal": [x,y,z], "success_radius_m": 3.0}` (each optional; robot frame) adds an evaluation's reference and goal; `404` no episode, `400` bad body |
//! | `GET /api/robots/{id}/episode/steps/{n}/{image}.png` | an image step `n` showed the model, by its label with `_` for spaces (the `images` of its exchanges): `bev`, `view_0`..`view_3`, `imagined_1`..; all steps' images are kept up to 256 MiB per episode, the oldest dropped first (then 404) |
//! | `GET /api/episodes` | the episode history, newest first, every robot: `{"episodes": [{"episode_id", "robot_id", "instruction", "brain", "status", "reason", "steps", "started_ns", "ended_ns", "duration_s", "path_length_m", "usage", "tokens", "cost_usd", "metrics"}], "dropped": n, "kept_per_robot": 32}`; the last 32 episodes per robot are kept (the oldest dropped and counted); `metrics` is `null` until an evaluator attaches them |
//! | `GET /api/episodes/{episode_id}` | a kept episode's full report (as `GET /api/robots/{id}/episode`) with `path_length_m` and `duration_s`; `404` unknown or dropped, `400` not a number |
//! | `GET /api/episodes/{episode_id}/trajectory.png` | its trajectory picture (`image/png`), rendered when it ended on the map as it was then (`x-gta-picture: at-end`); while it runs, or with a `POST` body as for `.../episode/trajectory.png` (reference, goal), rendered now on the robot's current map (`x-gta-picture: live`; `409` when the robot has gone) |
//! | `GET /api/episodes/{episode_id}/transcript` | `{"episode_id", "robot_id", "instruction", "brain", "status", "reason", "checklist": [exchange], "steps": [{"step", "position_m", "yaw_rad", "map_version", "thought", "checklist", "action", "view", "waypoint_m", "command_id", "outcome", "brain_ms", "overhead_ms", "exchanges": [exchange]}]}`, an exchange `{"purpose", "prompt", "images": [{"label", "url"}], "reply", "model", "latency_ms", "error"}`; `url` is `null` once the image was dropped (only a robot's latest episode keeps its images) |
//! | `GET /api/episodes/{episode_id}/steps/{n}/{image}.png` | an image of that episode, as `.../episode/steps/{n}/{image}.png` |
//! | `PUT` or `POST /api/episodes/{episode_id}/metrics` | an evaluator attaches an ended episode's metrics: body a JSON object of at most 64 finite numbers (`{"distance_to_goal": 1.2, "success": 1, "spl": 0.8, "ndtw": 0.7, ...}`, names `A-Z a-z 0-9 _ - .`, at most 64 bytes; 16 KiB at most), replacing any attached before; `200` the episode's history entry; `400` not JSON / not an object / a value not a number (the error names it), `404` unknown episode, `409` not ended yet, `413` too large |
//!
//! The live state:
//! ```json
//! {"robot_id": "r1", "vehicle_kind": "rover",
//!  "link": {"connected": true, "uplink_bytes": 123, "rtt_ms": 1.5, "reconnects": 0},
//!  "pose": {"x_m": 1.0, "y_m": 2.0, "z_m": 0.0, "yaw_rad": 0.3},
//!  "mode": "autonomous", "mode_text": "...", "armed": true,
//!  "battery": {"percent": 80.0, "voltage_v": 15.1},
//!  "action": {"command_id": 17, "status": "running"},
//!  "map": {"version": 40, "robot_version": 40, "blocks": 900, "hash_matches": true,
//!          "awaiting_snapshot": false, "resyncs": 0, "keyframes": 12},
//!  "episode": {"episode_id": 1, "status": "running", "reason": null, "step": 3,
//!              "checklist": ["[ ] ..."], "last_thought": "...", "last_action": "...",
//!              "last_outcome": "reached", "last_waypoint_m": [x, y, z]},
//!  "alerts": [{"severity": "warn", "kind": "action_failed", "text": "..."}]}
//! ```
//! (`pose`, `battery`, `action`, `episode` are `null` when unknown; `alerts` are the last 10.)

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use axum::Router;
use axum::body::Bytes;
use axum::extract::{FromRequestParts, Path, State};
use axum::http::request::Parts;
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use gta_proto::wire::{self, downlink};
use serde_json::{Value, json};

use crate::episode::{
    Control, DEFAULT_SUCCESS_RADIUS_M, EpisodeError, EpisodeManager, EpisodeSpec,
    MAX_EPISODES_PER_ROBOT, image_slug,
};
use crate::link::{Event, SendError};

/// The API's shared state.
#[derive(Clone)]
pub struct ApiState {
    manager: EpisodeManager,
    token: Arc<str>,
    ack_timeout: Duration,
}

impl std::fmt::Debug for ApiState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ApiState")
            .field("token", &"<redacted>")
            .finish_non_exhaustive()
    }
}

/// An error answer: a status and `{"error": text}`.
#[derive(Debug)]
pub struct ApiError(StatusCode, Value);

impl ApiError {
    fn new(status: StatusCode, text: impl Into<String>) -> Self {
        Self(status, json!({ "error": text.into() }))
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        (self.0, axum::Json(self.1)).into_response()
    }
}

/// Proof that a request carried the operator token.
#[derive(Debug)]
pub struct Authorized;

impl FromRequestParts<ApiState> for Authorized {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &ApiState) -> Result<Self, ApiError> {
        let given = parts
            .headers
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "))
            .map(str::trim);
        let Some(given) = given else {
            return Err(ApiError::new(
                StatusCode::UNAUTHORIZED,
                "missing Authorization: Bearer token",
            ));
        };
        let (a, b) = (given.as_bytes(), state.token.as_bytes());
        let equal =
            a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0;
        if equal {
            Ok(Self)
        } else {
            Err(ApiError::new(
                StatusCode::UNAUTHORIZED,
                "the operator token is not valid",
            ))
        }
    }
}

/// The router of the API.
pub fn router(manager: EpisodeManager, token: &str, ack_timeout: Duration) -> Router {
    let state = ApiState {
        manager,
        token: Arc::from(token),
        ack_timeout,
    };
    let api = Router::new()
        .route("/api/robots", get(list_robots))
        .route("/api/robots/{id}/state", get(robot_state))
        .route(
            "/api/robots/{id}/episode",
            get(get_episode).post(start_episode),
        )
        .route("/api/robots/{id}/episode/{control}", post(control_episode))
        .route("/api/robots/{id}/bev.png", get(bev_png))
        .route(
            "/api/robots/{id}/episode/trajectory.png",
            post(trajectory_png),
        )
        .route(
            "/api/robots/{id}/episode/steps/{step}/{image}",
            get(step_image),
        )
        .route("/api/robots/{id}/{command}", post(command))
        .route("/api/episodes", get(list_episodes))
        .route("/api/episodes/{episode}", get(past_episode))
        .route(
            "/api/episodes/{episode}/trajectory.png",
            get(past_trajectory_png).post(past_trajectory_png),
        )
        .route("/api/episodes/{episode}/transcript", get(past_transcript))
        .route(
            "/api/episodes/{episode}/steps/{step}/{image}",
            get(past_step_image),
        )
        .route(
            "/api/episodes/{episode}/metrics",
            axum::routing::put(attach_metrics).post(attach_metrics),
        )
        .with_state(state);
    // The web console (issue 7): the page at `/` and the live stream, see [`crate::console`].
    crate::console::with_console(api, token)
}

/// A running API server.
#[derive(Debug)]
pub struct RunningOperator {
    /// Where it listens.
    pub addr: SocketAddr,
    stop: tokio::sync::watch::Sender<bool>,
    task: tokio::task::JoinHandle<std::io::Result<()>>,
}

impl RunningOperator {
    /// Stops listening and waits for open requests.
    pub async fn shutdown(self) -> std::io::Result<()> {
        self.stop.send_replace(true);
        self.task.await.unwrap_or(Ok(()))
    }
}

/// Serves the API on `addr` (port 0: any free port).
pub async fn serve(
    addr: SocketAddr,
    manager: EpisodeManager,
    token: &str,
    ack_timeout: Duration,
) -> std::io::Result<RunningOperator> {
    let listener = tokio::net::TcpListener::bind(addr).await?;
    let addr = listener.local_addr()?;
    let app = router(manager, token, ack_timeout);
    let (stop, mut rx) = tokio::sync::watch::channel(false);
    let task = tokio::spawn(async move {
        axum::serve(listener, app)
            .with_graceful_shutdown(async move {
                let _ = rx.wait_for(|s| *s).await;
            })
            .await
    });
    Ok(RunningOperator { addr, stop, task })
}

/// `VEHICLE_KIND_ROVER` → `rover`.
fn enum_name(full: &str, prefix: &str) -> String {
    full.strip_prefix(prefix)
        .unwrap_or(full)
        .to_ascii_lowercase()
}

fn known(state: &ApiState, id: &str) -> Result<(), ApiError> {
    if state.manager.hub().with_mirror(id, |_| ()).is_some() {
        Ok(())
    } else {
        Err(ApiError::new(
            StatusCode::NOT_FOUND,
            format!("no robot {id:?} has connected to this server"),
        ))
    }
}

async fn list_robots(_: Authorized, State(state): State<ApiState>) -> axum::Json<Value> {
    let robots: Vec<Value> = state
        .manager
        .hub()
        .robots()
        .into_iter()
        .map(|r| {
            let episode = state.manager.report(&r.robot_id).map(|e| e.status);
            json!({
                "robot_id": r.robot_id,
                "vehicle_kind": enum_name(r.vehicle_kind.as_str_name(), "VEHICLE_KIND_"),
                "connected": r.connected,
                "map_version": r.map_version,
                "hash_matches": r.hash_matches,
                "uplink_bytes": r.uplink_bytes,
                "episode_status": episode,
            })
        })
        .collect();
    axum::Json(json!({ "robots": robots }))
}

async fn robot_state(
    _: Authorized,
    State(state): State<ApiState>,
    Path(id): Path<String>,
) -> Result<axum::Json<Value>, ApiError> {
    known(&state, &id)?;
    let info = state
        .manager
        .hub()
        .robots()
        .into_iter()
        .find(|r| r.robot_id == id);
    let mirror = state
        .manager
        .hub()
        .with_mirror(&id, |m| {
            let s = m.state();
            let pose = s.and_then(|s| wire::isometry(s.world_from_body.as_ref(), "pose").ok());
            let skip = m.alerts().len().saturating_sub(10);
            let alerts: Vec<Value> = m
                .alerts()
                .skip(skip)
                .map(|a| {
                    json!({
                        "severity": enum_name(a.severity().as_str_name(), "ALERT_SEVERITY_"),
                        "kind": enum_name(a.kind().as_str_name(), "ALERT_KIND_"),
                        "text": a.text,
                        "command_id": a.command_id,
                    })
                })
                .collect();
            json!({
                "vehicle_kind": enum_name(m.hello().vehicle_kind().as_str_name(), "VEHICLE_KIND_"),
                "link": s.and_then(|s| s.link.as_ref()).map(|l| json!({
                    "rtt_ms": l.rtt_ns as f64 / 1e6,
                    "reconnects": l.reconnect_count,
                    "queued_bytes": l.queued_bytes,
                })),
                "pose": pose.map(|p| json!({
                    "x_m": p.translation.x,
                    "y_m": p.translation.y,
                    "z_m": p.translation.z,
                    "yaw_rad": p.rotation.euler_angles().2,
                })),
                "mode": s.map(|s| enum_name(s.mode().as_str_name(), "CONTROL_MODE_")),
                "mode_text": s.map(|s| s.mode_text.clone()),
                "armed": s.map(|s| s.armed),
                "battery": s.and_then(|s| s.battery.as_ref()).map(|b| json!({
                    "percent": b.percent,
                    "voltage_v": b.voltage_v,
                })),
                "action": s.and_then(|s| s.action_command_id.map(|id| json!({
                    "command_id": id,
                    "status": enum_name(s.action_status().as_str_name(), "ACTION_STATUS_"),
                }))),
                "map": {
                    "version": m.version(),
                    "robot_version": s.map(|s| s.map_version),
                    "blocks": m.map().block_count(),
                    "hash_matches": m.hash_matches(),
                    "awaiting_snapshot": m.awaiting_snapshot(),
                    "resyncs": m.resyncs(),
                    "keyframes": m.keyframes().len(),
                },
                "alerts": alerts,
            })
        })
        .ok_or_else(|| ApiError::new(StatusCode::NOT_FOUND, format!("no robot {id:?}")))?;
    let mut out = mirror;
    let connected = info.as_ref().is_some_and(|i| i.connected);
    let uplink_bytes = info.as_ref().map_or(0, |i| i.uplink_bytes);
    if let Some(obj) = out.as_object_mut() {
        let mut link = json!({ "connected": connected, "uplink_bytes": uplink_bytes });
        if let (Some(l), Some(extra)) = (
            link.as_object_mut(),
            obj.get("link").and_then(Value::as_object),
        ) {
            for (k, v) in extra {
                l.insert(k.clone(), v.clone());
            }
        }
        obj.insert("link".into(), link);
        obj.insert("robot_id".into(), json!(id));
        let episode = state.manager.report(&id).map(|e| {
            let last = e.steps.last();
            json!({
                "episode_id": e.episode_id,
                "status": e.status,
                "reason": e.reason,
                "step": e.step,
                "checklist": e.checklist,
                "last_thought": last.map(|l| l.thought.clone()),
                "last_action": last.and_then(|l| l.action.clone()),
                "last_outcome": last.map(|l| l.outcome.clone()),
                "last_waypoint_m": last.and_then(|l| l.waypoint_m),
            })
        });
        obj.insert("episode".into(), episode.unwrap_or(Value::Null));
    }
    Ok(axum::Json(out))
}

fn episode_error(e: &EpisodeError) -> ApiError {
    let status = match e {
        EpisodeError::NotConnected(_)
        | EpisodeError::AlreadyRunning(_)
        | EpisodeError::Finished(_)
        | EpisodeError::NotEnded(_) => StatusCode::CONFLICT,
        EpisodeError::NoEpisode(_) | EpisodeError::UnknownEpisode(_) => StatusCode::NOT_FOUND,
        EpisodeError::BadRequest(_) => StatusCode::BAD_REQUEST,
    };
    ApiError::new(status, e.to_string())
}

fn report_json(r: &crate::episode::EpisodeReport) -> Result<axum::Json<Value>, ApiError> {
    serde_json::to_value(r)
        .map(axum::Json)
        .map_err(|e| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))
}

async fn start_episode(
    _: Authorized,
    State(state): State<ApiState>,
    Path(id): Path<String>,
    body: Bytes,
) -> Result<axum::Json<Value>, ApiError> {
    known(&state, &id)?;
    let spec: EpisodeSpec = serde_json::from_slice(&body).map_err(|e| {
        ApiError::new(
            StatusCode::BAD_REQUEST,
            format!("the body is not an episode ({{\"instruction\", \"oracle\"?}}): {e}"),
        )
    })?;
    let report = state
        .manager
        .start(&id, &spec)
        .map_err(|e| episode_error(&e))?;
    report_json(&report)
}

async fn get_episode(
    _: Authorized,
    State(state): State<ApiState>,
    Path(id): Path<String>,
) -> Result<axum::Json<Value>, ApiError> {
    known(&state, &id)?;
    let r = state
        .manager
        .report(&id)
        .ok_or_else(|| episode_error(&EpisodeError::NoEpisode(id.clone())))?;
    report_json(&r)
}

async fn control_episode(
    _: Authorized,
    State(state): State<ApiState>,
    Path((id, control)): Path<(String, String)>,
) -> Result<axum::Json<Value>, ApiError> {
    known(&state, &id)?;
    let c = match control.as_str() {
        "pause" => Control::Pause,
        "resume" => Control::Run,
        "stop" => Control::Stop,
        other => {
            return Err(ApiError::new(
                StatusCode::NOT_FOUND,
                format!("no episode control {other:?} (pause, resume, stop)"),
            ));
        }
    };
    let r = state
        .manager
        .control(&id, c)
        .map_err(|e| episode_error(&e))?;
    report_json(&r)
}

async fn bev_png(
    _: Authorized,
    State(state): State<ApiState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    known(&state, &id)?;
    let png = state.manager.bev_png(&id).ok_or_else(|| {
        ApiError::new(
            StatusCode::NOT_FOUND,
            format!("robot {id:?} has no BEV yet (no episode step)"),
        )
    })?;
    Ok(([(header::CONTENT_TYPE, "image/png")], png.to_vec()).into_response())
}

/// The body of `POST .../episode/trajectory.png`.
#[derive(Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct TrajectoryRequest {
    #[serde(default)]
    reference_path: Vec<[f64; 3]>,
    #[serde(default)]
    goal: Option<[f64; 3]>,
    #[serde(default = "default_success_radius")]
    success_radius_m: f64,
}

fn default_success_radius() -> f64 {
    DEFAULT_SUCCESS_RADIUS_M
}

/// A trajectory request body; empty means none.
fn trajectory_request(body: &[u8]) -> Result<TrajectoryRequest, ApiError> {
    if body.iter().all(u8::is_ascii_whitespace) {
        return Ok(TrajectoryRequest {
            reference_path: Vec::new(),
            goal: None,
            success_radius_m: default_success_radius(),
        });
    }
    serde_json::from_slice(body).map_err(|e| {
        ApiError::new(
            StatusCode::BAD_REQUEST,
            format!(
                "the body is not {{\"reference_path\"?, \"goal\"?, \"success_radius_m\"?}}: {e}"
            ),
        )
    })
}

async fn trajectory_png(
    _: Authorized,
    State(state): State<ApiState>,
    Path(id): Path<String>,
    body: Bytes,
) -> Result<Response, ApiError> {
    known(&state, &id)?;
    let req = trajectory_request(&body)?;
    let manager = state.manager.clone();
    let png = tokio::task::spawn_blocking(move || {
        manager.trajectory_png(&id, &req.reference_path, req.goal, req.success_radius_m)
    })
    .await
    .map_err(|e| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?
    .map_err(|e| episode_error(&e))?;
    Ok(([(header::CONTENT_TYPE, "image/png")], png).into_response())
}

async fn step_image(
    _: Authorized,
    State(state): State<ApiState>,
    Path((id, step, image)): Path<(String, u32, String)>,
) -> Result<Response, ApiError> {
    known(&state, &id)?;
    let slug = image.strip_suffix(".png").unwrap_or(&image);
    let png = state.manager.step_image(&id, step, slug).ok_or_else(|| {
        ApiError::new(
            StatusCode::NOT_FOUND,
            format!("robot {id:?}'s episode has no image {image:?} at step {step}"),
        )
    })?;
    Ok(([(header::CONTENT_TYPE, "image/png")], png.to_vec()).into_response())
}

async fn command(
    _: Authorized,
    State(state): State<ApiState>,
    Path((id, command)): Path<(String, String)>,
) -> Result<axum::Json<Value>, ApiError> {
    known(&state, &id)?;
    let command_id = state.manager.next_command_id();
    let (body, control) = match command.as_str() {
        "hold" => (
            downlink::Body::Hold(wire::Hold { command_id }),
            Control::Pause,
        ),
        "land" => (
            downlink::Body::Land(wire::Land { command_id }),
            Control::Stop,
        ),
        "estop" => (
            downlink::Body::Estop(wire::EStop { command_id }),
            Control::Stop,
        ),
        other => {
            return Err(ApiError::new(
                StatusCode::NOT_FOUND,
                format!("no command {other:?} (hold, land, estop)"),
            ));
        }
    };
    let mut events = state.manager.hub().subscribe();
    state.manager.hub().send(&id, body).map_err(|e| match e {
        SendError::NotConnected(_) => ApiError::new(StatusCode::CONFLICT, e.to_string()),
        _ => ApiError::new(StatusCode::SERVICE_UNAVAILABLE, e.to_string()),
    })?;
    // The episode must not send another GoTo after this.
    let _ = state.manager.control(&id, control);
    let wait = async {
        loop {
            match events.recv().await {
                Ok(Event::CommandAck { robot_id, ack })
                    if robot_id == id && ack.command_id == command_id =>
                {
                    return Some(ack);
                }
                Ok(_) | Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => {}
                Err(tokio::sync::broadcast::error::RecvError::Closed) => return None,
            }
        }
    };
    match tokio::time::timeout(state.ack_timeout, wait).await {
        Ok(Some(ack)) => Ok(axum::Json(json!({
            "command_id": command_id,
            "ack": {
                "accepted": ack.accepted,
                "reason": enum_name(ack.reason().as_str_name(), "ACK_REASON_"),
                "reason_text": ack.reason_text,
            },
        }))),
        _ => Err(ApiError(
            StatusCode::GATEWAY_TIMEOUT,
            json!({
                "error": format!(
                    "no CommandAck for {command} (command {command_id}) within {:.1} s",
                    state.ack_timeout.as_secs_f64()
                ),
                "command_id": command_id,
            }),
        )),
    }
}

/// The largest metrics body, bytes.
pub const MAX_METRICS_BODY: usize = 16 << 10;

/// `{episode}` as an episode id.
fn episode_id(text: &str) -> Result<u64, ApiError> {
    text.parse().map_err(|_| {
        ApiError::new(
            StatusCode::BAD_REQUEST,
            format!("{text:?} is not an episode id (a positive integer)"),
        )
    })
}

async fn list_episodes(_: Authorized, State(state): State<ApiState>) -> axum::Json<Value> {
    axum::Json(json!({
        "episodes": state.manager.episodes(),
        "dropped": state.manager.dropped_episodes(),
        "kept_per_robot": MAX_EPISODES_PER_ROBOT,
    }))
}

async fn past_episode(
    _: Authorized,
    State(state): State<ApiState>,
    Path(episode): Path<String>,
) -> Result<axum::Json<Value>, ApiError> {
    let r = state
        .manager
        .episode(episode_id(&episode)?)
        .map_err(|e| episode_error(&e))?;
    let now = state.manager.now_ns();
    let mut out = report_json(&r)?;
    if let Some(obj) = out.0.as_object_mut() {
        obj.insert("path_length_m".into(), json!(r.path_length_m()));
        obj.insert("duration_s".into(), json!(r.duration_s(now)));
    }
    Ok(out)
}

async fn past_trajectory_png(
    _: Authorized,
    State(state): State<ApiState>,
    Path(episode): Path<String>,
    body: Bytes,
) -> Result<Response, ApiError> {
    let id = episode_id(&episode)?;
    let req = trajectory_request(&body)?;
    let manager = state.manager.clone();
    let pic = tokio::task::spawn_blocking(move || {
        manager.episode_trajectory_png(id, &req.reference_path, req.goal, req.success_radius_m)
    })
    .await
    .map_err(|e| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?
    .map_err(|e| match e {
        EpisodeError::NotConnected(_) => ApiError::new(
            StatusCode::CONFLICT,
            format!("episode {id} has no picture from its end and its robot has gone: {e}"),
        ),
        e => episode_error(&e),
    })?;
    let origin = if pic.at_end { "at-end" } else { "live" };
    Ok((
        [
            (header::CONTENT_TYPE, "image/png"),
            (header::HeaderName::from_static("x-gta-picture"), origin),
        ],
        pic.png.to_vec(),
    )
        .into_response())
}

async fn past_transcript(
    _: Authorized,
    State(state): State<ApiState>,
    Path(episode): Path<String>,
) -> Result<axum::Json<Value>, ApiError> {
    let id = episode_id(&episode)?;
    let r = state.manager.episode(id).map_err(|e| episode_error(&e))?;
    let exchange = |step: u32, x: &crate::episode::Exchange| {
        let images: Vec<Value> =
            x.images
                .iter()
                .map(|label| {
                    let url = state.manager.has_step_image(id, step, label).then(|| {
                        format!("/api/episodes/{id}/steps/{step}/{}.png", image_slug(label))
                    });
                    json!({ "label": label, "url": url })
                })
                .collect();
        json!({
            "purpose": x.purpose,
            "prompt": x.prompt,
            "images": images,
            "reply": x.reply,
            "model": x.model,
            "latency_ms": x.latency_ms,
            "error": x.error,
        })
    };
    let checklist: Vec<Value> = r
        .checklist_exchanges
        .iter()
        .map(|x| exchange(0, x))
        .collect();
    let steps: Vec<Value> = r
        .steps
        .iter()
        .map(|s| {
            json!({
                "step": s.step,
                "position_m": s.position_m,
                "yaw_rad": s.yaw_rad,
                "map_version": s.map_version,
                "thought": s.thought,
                "checklist": s.checklist,
                "action": s.action,
                "view": s.view,
                "waypoint_m": s.waypoint_m,
                "command_id": s.command_id,
                "outcome": s.outcome,
                "brain_ms": s.brain_ms,
                "overhead_ms": s.overhead_ms,
                "exchanges": s.exchanges.iter().map(|x| exchange(s.step, x)).collect::<Vec<_>>(),
            })
        })
        .collect();
    Ok(axum::Json(json!({
        "episode_id": r.episode_id,
        "robot_id": r.robot_id,
        "instruction": r.instruction,
        "brain": r.brain,
        "status": r.status,
        "reason": r.reason,
        "checklist": checklist,
        "steps": steps,
    })))
}

async fn past_step_image(
    _: Authorized,
    State(state): State<ApiState>,
    Path((episode, step, image)): Path<(String, u32, String)>,
) -> Result<Response, ApiError> {
    let id = episode_id(&episode)?;
    let slug = image.strip_suffix(".png").unwrap_or(&image);
    let png = state
        .manager
        .episode_step_image(id, step, slug)
        .ok_or_else(|| {
            ApiError::new(
                StatusCode::NOT_FOUND,
                format!(
                    "episode {id} has no image {image:?} at step {step} (only a robot's latest \
                     episode keeps its images)"
                ),
            )
        })?;
    Ok(([(header::CONTENT_TYPE, "image/png")], png.to_vec()).into_response())
}

async fn attach_metrics(
    _: Authorized,
    State(state): State<ApiState>,
    Path(episode): Path<String>,
    body: Bytes,
) -> Result<axum::Json<Value>, ApiError> {
    let id = episode_id(&episode)?;
    if body.len() > MAX_METRICS_BODY {
        return Err(ApiError::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            format!(
                "the metrics body is {} bytes; at most {MAX_METRICS_BODY} are taken",
                body.len()
            ),
        ));
    }
    let value: Value = serde_json::from_slice(&body).map_err(|e| {
        ApiError::new(
            StatusCode::BAD_REQUEST,
            format!(
                "the metrics body is not JSON ({e}); send an object of finite numbers, e.g. \
                 {{\"spl\": 0.8}} (NaN and Infinity are not JSON numbers)"
            ),
        )
    })?;
    let r = state
        .manager
        .attach_metrics(id, &value)
        .map_err(|e| episode_error(&e))?;
    let now = state.manager.now_ns();
    serde_json::to_value(r.summary(now))
        .map(axum::Json)
        .map_err(|e| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))
}
