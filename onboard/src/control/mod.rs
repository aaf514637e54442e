//! The drone's local planner and executor: a validated `GoTo` becomes a smoothed,
//! speed-limited path on the local TSDF, streamed as position setpoints, with progress reported
//! as an [`Outcome`] (reached, or failed with a reason).
//!
//! Planning: [`crate::validate::validate_goto`]'s A* path at flight height (clearance ≥ radius +
//! margin), shortcut on the map (a straight segment replaces a run of cells wherever the whole
//! disk of the clearance along it is observed free in the flight band), then followed by a
//! carrot whose speed along the path is limited by the speed limit, the acceleration limit and
//! the corners ahead (a turn of θ slows to `cos θ` of the limit, a right angle or more to a
//! stop). Heading turns toward the goal's yaw at the yaw-rate limit.
//!
//! [`Executor::tick`] is pure: it takes the time, the pose, the map and the safety
//! supervisor's [`Decision`] and returns a [`Tick`]: the setpoint to stream (or none, which
//! stops the stream), a request to land or disarm, and the outcome when the goal finishes. The
//! supervisor's response is obeyed on every tick: `Proceed` follows the path, `PauseInPlace`
//! holds where the drone was when the hold began (the goal resumes afterwards), `AbortInPlace`
//! fails the goal and holds, `Land` fails it and asks to land, `Disarm` (emergency stop) fails
//! it and asks to disarm; `send_setpoints = false` stops the stream whatever the response.
//! [`apply`] carries a tick out on a [`MavlinkAutopilot`].

use gta_proto::map::{Occupancy, VoxelMap};
use gta_proto::wire::{AckReason, ActionStatus, Timestamp};
use nalgebra::Isometry3;

use crate::config::Config;
use crate::geofence::Geofence;
use crate::mavlink::{self, MavlinkAutopilot, Setpoint};
use crate::safety::{Decision, Response};
use crate::validate::{self, Rejection};

#[cfg(test)]
mod tests;

/// The executor's limits.
#[derive(Debug, Clone, PartialEq)]
pub struct ExecutorParams {
    /// Speed limit along the path, m/s.
    pub max_speed_mps: f64,
    /// Acceleration limit along the path, m/s².
    pub max_accel_mps2: f64,
    /// Yaw-rate limit, rad/s.
    pub max_yaw_rate_radps: f64,
    /// The goal is reached within this distance (3D), metres...
    pub tolerance_m: f64,
    /// ...held for this long, seconds.
    pub settle_s: f64,
    /// A goal fails with a timeout after `factor × path length / speed + slack` (time held
    /// not counted).
    pub timeout_factor: f64,
    /// See `timeout_factor`, seconds.
    pub timeout_slack_s: f64,
    /// Validation and planning (clearance, flight height, `d_max`).
    pub validate: validate::Params,
}

impl ExecutorParams {
    /// The limits of a config.
    pub fn from_config(config: &Config) -> Self {
        Self {
            max_speed_mps: config.motion.max_speed_mps,
            max_accel_mps2: 0.5,
            max_yaw_rate_radps: config.motion.max_yaw_rate_radps,
            tolerance_m: 0.15,
            settle_s: 0.5,
            timeout_factor: 3.0,
            timeout_slack_s: 10.0,
            validate: validate::Params::from_config(config),
        }
    }
}

/// A `GoTo` to execute.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GoTo {
    /// The command it answers.
    pub command_id: u64,
    /// The target, world metres (a drone flies to its x, y at flight height).
    pub target_m: [f64; 3],
    /// Heading at the goal, world radians (`None`: keep the current heading).
    pub yaw_rad: Option<f64>,
    /// Speed, m/s (`None` or above the limit: the limit).
    pub speed_mps: Option<f64>,
}

/// Why a goal failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Failure {
    /// Not reached in time.
    Timeout,
    /// An obstacle appeared on the path.
    Blocked,
    /// The flight controller refused a command.
    Refused,
    /// The safety supervisor aborted it (stop, land, emergency stop).
    Aborted,
    /// A new goal replaced it.
    Cancelled,
}

/// How a goal ended.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    /// The goal was reached.
    Reached {
        /// The command.
        command_id: u64,
        /// Where the drone settled.
        position_m: [f64; 3],
    },
    /// The goal was not reached.
    Failed {
        /// The command.
        command_id: u64,
        /// Why.
        failure: Failure,
        /// The explanation (for the alert).
        text: String,
    },
}

impl Outcome {
    /// The command it ends.
    pub fn command_id(&self) -> u64 {
        match self {
            Self::Reached { command_id, .. } | Self::Failed { command_id, .. } => *command_id,
        }
    }

    /// The action status for `State`.
    pub fn action_status(&self) -> ActionStatus {
        match self {
            Self::Reached { .. } => ActionStatus::Succeeded,
            Self::Failed {
                failure: Failure::Cancelled,
                ..
            } => ActionStatus::Cancelled,
            Self::Failed { .. } => ActionStatus::Failed,
        }
    }

    /// The wire reason of a failure (`Unspecified` when reached).
    pub fn ack_reason(&self) -> AckReason {
        match self {
            Self::Reached { .. } => AckReason::Unspecified,
            Self::Failed { failure, .. } => match failure {
                Failure::Timeout | Failure::Blocked => AckReason::Unreachable,
                Failure::Refused | Failure::Aborted | Failure::Cancelled => AckReason::Unsafe,
            },
        }
    }

    /// A one-line description: "reached (x, y, z)" or "failed (blocked): text".
    pub fn text(&self) -> String {
        match self {
            Self::Reached { position_m: p, .. } => {
                format!("reached ({:.2}, {:.2}, {:.2})", p[0], p[1], p[2])
            }
            Self::Failed { failure, text, .. } => format!("failed ({failure:?}): {text}"),
        }
    }
}

/// A request to the flight controller beyond the setpoint.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Request {
    /// Land where it is.
    Land,
    /// Emergency stop: force disarm.
    Disarm,
}

/// What one tick asks for.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Tick {
    /// The setpoint to stream (`None`: stop streaming).
    pub setpoint: Option<Setpoint>,
    /// A request, on the tick it first arises.
    pub request: Option<Request>,
    /// The outcome, on the tick the goal ends.
    pub outcome: Option<Outcome>,
}

#[derive(Debug, Clone)]
struct Active {
    goto: GoTo,
    path: Vec<[f64; 3]>,
    /// Path length up to each vertex.
    cum: Vec<f64>,
    /// Speed allowed at each vertex.
    vertex_speed: Vec<f64>,
    speed: f64,
    s: f64,
    v: f64,
    yaw: Option<f64>,
    deadline_ns: i64,
    within_since: Option<Timestamp>,
    held_at: Option<[f64; 3]>,
    held_since: Option<Timestamp>,
}

/// The drone's goal executor (pure logic; see the module docs).
#[derive(Debug, Clone)]
pub struct Executor {
    params: ExecutorParams,
    active: Option<Active>,
    /// Where to hover while no goal runs (the last setpoint).
    hold: Option<Setpoint>,
    last_tick: Option<Timestamp>,
    last_request: Option<Request>,
}

fn position_of(pose: &Isometry3<f64>) -> [f64; 3] {
    let t = pose.translation.vector;
    [t.x, t.y, t.z]
}

fn yaw_of(pose: &Isometry3<f64>) -> f64 {
    pose.rotation.euler_angles().2
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

fn wrap(a: f64) -> f64 {
    let two_pi = std::f64::consts::TAU;
    (a + std::f64::consts::PI).rem_euclid(two_pi) - std::f64::consts::PI
}

/// Whether the straight segment `a`–`b` (at `a`'s height) keeps `clearance_m` from everything
/// not observed free: the disk of the clearance around samples every half voxel, at the flight
/// height and `±clearance` from it.
pub fn segment_clear(map: &VoxelMap, clearance_m: f64, a: [f64; 3], b: [f64; 3]) -> bool {
    let voxel = f64::from(map.params().voxel_size_m);
    let len = (b[0] - a[0]).hypot(b[1] - a[1]);
    let n = (len / (0.5 * voxel)).ceil().max(1.0) as usize;
    let r = (clearance_m / voxel).ceil() as i32;
    let z = a[2];
    for k in 0..=n {
        let s = k as f64 / n as f64;
        let (x, y) = (a[0] + (b[0] - a[0]) * s, a[1] + (b[1] - a[1]) * s);
        for dj in -r..=r {
            for di in -r..=r {
                let (dx, dy) = (f64::from(di) * voxel, f64::from(dj) * voxel);
                if dx.hypot(dy) > clearance_m {
                    continue;
                }
                for dz in [-clearance_m, 0.0, clearance_m] {
                    if map.occupancy_at([x + dx, y + dy, z + dz]) != Occupancy::Free {
                        return false;
                    }
                }
            }
        }
    }
    true
}

/// Shortcuts a path on the map: from each kept vertex, the farthest later vertex that a clear
/// segment ([`segment_clear`]) reaches. Consecutive vertices of a validated path are kept as
/// they are (they are clear cells).
pub fn shortcut(map: &VoxelMap, clearance_m: f64, path: &[[f64; 3]]) -> Vec<[f64; 3]> {
    let Some(&first) = path.first() else {
        return Vec::new();
    };
    let mut out = vec![first];
    let mut i = 0;
    while i + 1 < path.len() {
        let mut j = path.len() - 1;
        while j > i + 1 && !segment_clear(map, clearance_m, path[i], path[j]) {
            j -= 1;
        }
        out.push(path[j]);
        i = j;
    }
    out
}

impl Executor {
    /// An idle executor.
    pub fn new(params: ExecutorParams) -> Self {
        Self {
            params,
            active: None,
            hold: None,
            last_tick: None,
            last_request: None,
        }
    }

    /// The limits.
    pub fn params(&self) -> &ExecutorParams {
        &self.params
    }

    /// Whether a goal is running.
    pub fn is_active(&self) -> bool {
        self.active.is_some()
    }

    /// The command id of the running goal.
    pub fn active_command(&self) -> Option<u64> {
        self.active.as_ref().map(|a| a.goto.command_id)
    }

    /// The action status for `State` while a goal runs (`Running`, `Held` during a pause) or
    /// none does (`None`; the finished goal's status is its [`Outcome::action_status`]).
    pub fn action_status(&self) -> ActionStatus {
        match &self.active {
            None => ActionStatus::None,
            Some(a) if a.held_since.is_some() => ActionStatus::Held,
            Some(_) => ActionStatus::Running,
        }
    }

    /// The planned (smoothed) path of the running goal.
    pub fn path(&self) -> Option<&[[f64; 3]]> {
        self.active.as_ref().map(|a| a.path.as_slice())
    }

    /// Sets where to hover while idle (e.g. the takeoff point).
    pub fn set_hold(&mut self, setpoint: Setpoint) {
        self.hold = Some(setpoint);
    }

    /// Validates and plans a goal from `pose`, replacing any running one (whose outcome,
    /// `Cancelled`, is returned). A refusal leaves the running goal as it is.
    pub fn start(
        &mut self,
        now: Timestamp,
        goto: GoTo,
        map: &VoxelMap,
        geofence: Option<&Geofence>,
        pose: &Isometry3<f64>,
    ) -> Result<Option<Outcome>, Rejection> {
        let here = position_of(pose);
        let v = validate::validate_goto(map, geofence, &self.params.validate, here, goto.target_m)?;
        let clearance = self.params.validate.clearance_m;
        let mut path = shortcut(map, clearance, &v.path_m);
        // Start from where the drone really is (its height may differ from the flight height).
        if let Some(first) = path.first_mut() {
            *first = here;
        }
        if path.len() == 1 {
            path.push(v.goal_m);
        }
        let mut cum = vec![0.0];
        for w in path.windows(2) {
            let last = cum.last().copied().unwrap_or(0.0);
            cum.push(last + dist(w[0], w[1]));
        }
        let speed = goto
            .speed_mps
            .filter(|s| s.is_finite() && *s > 0.0)
            .map_or(self.params.max_speed_mps, |s| {
                s.min(self.params.max_speed_mps)
            });
        let mut vertex_speed = vec![speed; path.len()];
        for k in 1..path.len().saturating_sub(1) {
            let (a, b, c) = (path[k - 1], path[k], path[k + 1]);
            let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
            let w = [c[0] - b[0], c[1] - b[1], c[2] - b[2]];
            let nu = dist(a, b);
            let nw = dist(b, c);
            let cos = if nu > 1e-9 && nw > 1e-9 {
                (u[0] * w[0] + u[1] * w[1] + u[2] * w[2]) / (nu * nw)
            } else {
                1.0
            };
            vertex_speed[k] = speed * cos.max(0.0);
        }
        if let Some(last) = vertex_speed.last_mut() {
            *last = 0.0;
        }
        let total = cum.last().copied().unwrap_or(0.0);
        let budget_s =
            self.params.timeout_factor * total / speed.max(1e-3) + self.params.timeout_slack_s;
        let previous = self.active.take().map(|a| Outcome::Failed {
            command_id: a.goto.command_id,
            failure: Failure::Cancelled,
            text: format!("replaced by command {}", goto.command_id),
        });
        self.active = Some(Active {
            goto,
            path,
            cum,
            vertex_speed,
            speed,
            s: 0.0,
            v: 0.0,
            yaw: Some(yaw_of(pose)),
            deadline_ns: now.ns.saturating_add((budget_s * 1e9) as i64),
            within_since: None,
            held_at: None,
            held_since: None,
        });
        self.last_request = None;
        Ok(previous)
    }

    /// Ends the running goal as failed (e.g. the flight controller refused a command) and holds
    /// at `pose`; returns its outcome.
    pub fn fail(
        &mut self,
        failure: Failure,
        text: impl Into<String>,
        pose: Option<&Isometry3<f64>>,
    ) -> Option<Outcome> {
        let a = self.active.take()?;
        if let Some(p) = pose {
            self.hold = Some(Setpoint {
                position_m: position_of(p),
                yaw_rad: Some(yaw_of(p)),
            });
        }
        Some(Outcome::Failed {
            command_id: a.goto.command_id,
            failure,
            text: text.into(),
        })
    }

    /// Distance to the nearest obstacle along the rest of the path (the safety supervisor's
    /// input), if a goal runs and something is in the way.
    pub fn obstacle_distance(&self, map: &VoxelMap, pose: &Isometry3<f64>) -> Option<f64> {
        let a = self.active.as_ref()?;
        validate::path_obstacle_distance(map, &self.params.validate, position_of(pose), &a.path)
    }

    fn request(&mut self, r: Request) -> Option<Request> {
        if self.last_request == Some(r) {
            None
        } else {
            self.last_request = Some(r);
            Some(r)
        }
    }

    /// One control step (see the module docs).
    pub fn tick(
        &mut self,
        now: Timestamp,
        pose: Option<&Isometry3<f64>>,
        map: &VoxelMap,
        decision: &Decision,
    ) -> Tick {
        let dt = self
            .last_tick
            .map_or(0.0, |t| ((now.ns - t.ns) as f64 * 1e-9).clamp(0.0, 0.5));
        self.last_tick = Some(now);
        let causes = || format!("{:?}", decision.causes);
        let mut tick = Tick::default();
        match decision.response {
            Response::Disarm | Response::HaltMotors => {
                tick.outcome = self.fail(
                    Failure::Aborted,
                    format!("emergency stop {}", causes()),
                    pose,
                );
                tick.request = self.request(Request::Disarm);
                self.hold = None;
                return tick;
            }
            Response::Land => {
                tick.outcome = self.fail(Failure::Aborted, format!("landing {}", causes()), pose);
                tick.request = self.request(Request::Land);
                self.hold = None;
                return tick;
            }
            Response::AbortInPlace => {
                tick.outcome = self.fail(Failure::Aborted, format!("stopped {}", causes()), pose);
            }
            Response::PauseInPlace | Response::Proceed => {}
        }
        if decision.response != Response::Land && decision.response != Response::Disarm {
            self.last_request = None;
        }
        let paused = decision.response == Response::PauseInPlace;
        let setpoint = match (self.active.is_some(), pose) {
            (true, Some(pose)) => {
                let (sp, outcome) = self.step(now, dt, pose, map, paused);
                tick.outcome = tick.outcome.or(outcome);
                sp
            }
            // No pose: hold the last setpoint (the supervisor holds on a stale pose too).
            _ => self.hold,
        };
        tick.setpoint = if decision.send_setpoints {
            setpoint
        } else {
            None
        };
        tick
    }

    fn step(
        &mut self,
        now: Timestamp,
        dt: f64,
        pose: &Isometry3<f64>,
        map: &VoxelMap,
        paused: bool,
    ) -> (Option<Setpoint>, Option<Outcome>) {
        let here = position_of(pose);
        let p = self.params.clone();
        let Some(a) = self.active.as_mut() else {
            return (self.hold, None);
        };
        if paused {
            let at = *a.held_at.get_or_insert(here);
            a.held_since.get_or_insert(now);
            a.v = 0.0;
            a.within_since = None;
            let sp = Setpoint {
                position_m: at,
                yaw_rad: a.yaw,
            };
            return (Some(sp), None);
        }
        if let Some(since) = a.held_since.take() {
            // Held time does not count against the goal.
            a.deadline_ns = a.deadline_ns.saturating_add(now.ns - since.ns);
            a.held_at = None;
        }
        // Something new on the rest of the path: give up here.
        let rest_from = a.cum.iter().rposition(|&c| c <= a.s).unwrap_or(0);
        let rest = &a.path[rest_from..];
        if validate::path_obstacle_distance(map, &p.validate, here, rest).is_some() {
            let text = "an obstacle appeared on the path".to_owned();
            return (
                Some(Setpoint {
                    position_m: here,
                    yaw_rad: a.yaw,
                }),
                self.fail(Failure::Blocked, text, Some(pose)),
            );
        }
        if now.ns > a.deadline_ns {
            let text = format!(
                "not within {:.2} m of the goal in time ({:.2} m away)",
                p.tolerance_m,
                dist(here, a.path.last().copied().unwrap_or(here))
            );
            return (
                Some(Setpoint {
                    position_m: here,
                    yaw_rad: a.yaw,
                }),
                self.fail(Failure::Timeout, text, Some(pose)),
            );
        }
        // Advance the carrot: accelerate, keep to the limit and to what lets it slow down for
        // the corners ahead.
        let total = a.cum.last().copied().unwrap_or(0.0);
        let mut allowed = a.speed;
        // Braking in steps of dt at the limit: the speed from which it stops (or slows to the
        // corner's speed) within the distance left.
        let h = 0.5 * p.max_accel_mps2 * dt;
        for (k, &c) in a.cum.iter().enumerate() {
            if c > a.s {
                let vk = a.vertex_speed[k];
                let d = c - a.s;
                allowed = allowed.min((vk * vk + 2.0 * p.max_accel_mps2 * d + h * h).sqrt() - h);
            }
        }
        a.v = (a.v + p.max_accel_mps2 * dt)
            .min(allowed)
            .max(a.v - p.max_accel_mps2 * dt);
        a.s = (a.s + a.v * dt).min(total);
        let k = a.cum.iter().rposition(|&c| c <= a.s).unwrap_or(0);
        let carrot = if k + 1 < a.path.len() {
            let seg = a.cum[k + 1] - a.cum[k];
            let f = if seg > 1e-9 {
                (a.s - a.cum[k]) / seg
            } else {
                1.0
            };
            let (u, w) = (a.path[k], a.path[k + 1]);
            [
                u[0] + (w[0] - u[0]) * f,
                u[1] + (w[1] - u[1]) * f,
                u[2] + (w[2] - u[2]) * f,
            ]
        } else {
            a.path[a.path.len() - 1]
        };
        if let (Some(y), Some(goal)) = (a.yaw, a.goto.yaw_rad) {
            let step = p.max_yaw_rate_radps * dt;
            let e = wrap(goal - y);
            a.yaw = Some(wrap(y + e.clamp(-step, step)));
        }
        let sp = Setpoint {
            position_m: carrot,
            yaw_rad: a.yaw,
        };
        self.hold = Some(sp);
        let goal = a.path[a.path.len() - 1];
        let yaw_done = match (a.yaw, a.goto.yaw_rad) {
            (Some(y), Some(g)) => wrap(g - y).abs() < 1e-3,
            _ => true,
        };
        if a.s >= total && yaw_done && dist(here, goal) <= p.tolerance_m {
            let since = *a.within_since.get_or_insert(now);
            if (now.ns - since.ns) as f64 * 1e-9 >= p.settle_s {
                let command_id = a.goto.command_id;
                self.active = None;
                return (
                    Some(sp),
                    Some(Outcome::Reached {
                        command_id,
                        position_m: here,
                    }),
                );
            }
        } else {
            a.within_since = None;
        }
        (Some(sp), None)
    }
}

/// Carries a tick out on the flight controller: the setpoint stream (or its stop) and a land or
/// disarm request. A refused request is returned (the caller fails the goal and holds).
pub fn apply(autopilot: &MavlinkAutopilot, tick: &Tick) -> Result<(), mavlink::Error> {
    autopilot.set_setpoint(tick.setpoint);
    match tick.request {
        Some(Request::Land) => autopilot.land(),
        Some(Request::Disarm) => autopilot.disarm(true),
        None => Ok(()),
    }
}

/// One control step of the run loop on a [`MavlinkAutopilot`]: ticks the executor with the
/// latest pose and carries the tick out ([`apply`]). When the flight controller refuses (or
/// does not answer) a request, the running goal fails with [`Failure::Refused`], the drone
/// holds where it is (while setpoints are allowed), and the error is returned alongside for
/// the alert. Blocks for a command's ack (at most the ack timeout) on ticks that make a
/// request.
pub fn drive(
    autopilot: &MavlinkAutopilot,
    executor: &mut Executor,
    now: Timestamp,
    map: &VoxelMap,
    decision: &Decision,
) -> (Tick, Option<mavlink::Error>) {
    let pose = autopilot.pose().map(|p| p.world_from_body);
    let mut tick = executor.tick(now, pose.as_ref(), map, decision);
    let Err(e) = apply(autopilot, &tick) else {
        return (tick, None);
    };
    let failed = executor.fail(Failure::Refused, e.to_string(), pose.as_ref());
    tick.outcome = tick.outcome.or(failed);
    if let Some(p) = pose {
        let hold = Setpoint {
            position_m: position_of(&p),
            yaw_rad: Some(yaw_of(&p)),
        };
        executor.set_hold(hold);
        if decision.send_setpoints {
            autopilot.set_setpoint(Some(hold));
            tick.setpoint = Some(hold);
        }
    }
    (tick, Some(e))
}
