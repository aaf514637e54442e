//! The safety supervisor: a pure state machine, `update(now, &inputs) -> decision`, in the manner
//! of PX4's failsafe (STYLE §2.5).
//!
//! Every update evaluates a fixed set of [`Cause`]s from the inputs (sensor and link ages,
//! position, battery, the obstacle distance along the current path, operator commands). Each
//! cause asks for an [`Action`]; the actions are ordered by severity and the decision is the most
//! severe one among the active causes (combined by max). A cause, once raised, stays active until
//! its own *clear condition* holds ([`Clear`]): some clear as soon as the condition is gone (a
//! stale camera that delivers again), some also need an explicit `Resume` (a lost link: the robot
//! does not drive off by itself when the link comes back), and an `EStop` only clears on an
//! explicit reset. So the severity never drops before the clear condition of every cause that
//! asked for it holds.
//!
//! | cause | raised when | action | clears when |
//! |---|---|---|---|
//! | [`Cause::EStop`] | an `EStop` command | [`Action::EStop`] | a `ResetEStop` command |
//! | [`Cause::LinkLost`] | no server message for `link_timeout` | [`Action::Hold`] | link fresh + `Resume` |
//! | [`Cause::LinkLostLong`] | no server message for `link_land_after` | [`Action::Land`] (drone) / [`Action::Stop`] (rover) | link fresh + `Resume` |
//! | [`Cause::AutopilotSilent`] | no flight-controller / Nav2 heartbeat for `autopilot_timeout` | [`Action::Hold`], setpoints off | heartbeat fresh + `Resume` |
//! | [`Cause::CameraStale`] | no camera frame for `camera_timeout` | [`Action::Hold`] | frames again |
//! | [`Cause::PoseStale`] | no pose for `pose_timeout` | [`Action::Hold`] | poses again |
//! | [`Cause::Blocked`] | obstacle along the path closer than `clearance_m` | [`Action::Stop`] | path clear + `Resume` or a new goal |
//! | [`Cause::OutsideGeofence`] | position outside the fence's area | Land / Stop | inside + `Resume` |
//! | [`Cause::AboveCeiling`] | position above the fence's ceiling | Land / Stop | below + `Resume` |
//! | [`Cause::BatteryLow`] | battery below `battery_low_percent` | Land / Stop | above low + hysteresis + `Resume` |
//! | [`Cause::BatteryWarn`] | battery below `battery_warn_percent` | [`Action::Warn`] | above warn + hysteresis |
//!
//! A link or heartbeat that was never seen since start (the robot is booting, nothing moves) is
//! reported the same way but clears as soon as it arrives, without a `Resume`. An input that was
//! never seen counts as stale from the supervisor's first update on.
//!
//! Every change of the set of active causes yields [`Event`]s (one per raised or cleared cause),
//! shaped like the wire `Alert` ([`Event::to_alert`]); the caller logs and sends them.

use std::collections::BTreeMap;
use std::fmt;
use std::time::Duration;

use gta_proto::wire::{Alert, AlertKind, AlertSeverity, Timestamp};

use crate::config::VehicleKind;
use crate::geofence::Geofence;
use crate::hal::duration_between;

/// What the vehicle should do, ordered by severity (the most severe request wins).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Action {
    /// Carry on.
    None,
    /// Carry on, but tell the operator.
    Warn,
    /// Pause in place (hover / stand still), keeping the current goal.
    Hold,
    /// Abort the current action and stay in place; a rover's "stop for good".
    Stop,
    /// Land now (drones only; a rover gets [`Action::Stop`] instead).
    Land,
    /// Emergency stop: disarm (drone) or halt the motors (rover).
    EStop,
}

impl Action {
    /// The land-or-stop action for a vehicle kind: drones land, rovers stop.
    pub fn land_or_stop(kind: VehicleKind) -> Self {
        match kind {
            VehicleKind::Drone => Self::Land,
            VehicleKind::Rover => Self::Stop,
        }
    }

    /// What the control layer does for this action on this kind of vehicle.
    pub fn response(self, kind: VehicleKind) -> Response {
        match (self, kind) {
            (Self::None | Self::Warn, _) => Response::Proceed,
            (Self::Hold, _) => Response::PauseInPlace,
            (Self::Stop, _) | (Self::Land, VehicleKind::Rover) => Response::AbortInPlace,
            (Self::Land, VehicleKind::Drone) => Response::Land,
            (Self::EStop, VehicleKind::Drone) => Response::Disarm,
            (Self::EStop, VehicleKind::Rover) => Response::HaltMotors,
        }
    }

    /// Lower-case name, for alerts and logs.
    pub fn name(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Warn => "warn",
            Self::Hold => "hold",
            Self::Stop => "stop",
            Self::Land => "land",
            Self::EStop => "estop",
        }
    }
}

impl fmt::Display for Action {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// What the control layer does, per vehicle kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Response {
    /// Execute the current goal.
    Proceed,
    /// Hover or stand still; keep the goal for when the hold clears.
    PauseInPlace,
    /// Cancel the goal (`CommandAck` failed), hover or stand still.
    AbortInPlace,
    /// Cancel the goal and land.
    Land,
    /// Drone emergency stop: force disarm.
    Disarm,
    /// Rover emergency stop: cancel navigation, zero velocity, motors off.
    HaltMotors,
}

/// Why the supervisor asks for an action. Ordered for deterministic output.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Cause {
    /// The operator or server pressed emergency stop.
    EStop,
    /// No message from the server for `link_timeout`.
    LinkLost,
    /// No message from the server for `link_land_after`.
    LinkLostLong,
    /// No heartbeat from the flight controller (drone) or Nav2 (rover).
    AutopilotSilent,
    /// No camera frame for `camera_timeout`.
    CameraStale,
    /// No pose for `pose_timeout`.
    PoseStale,
    /// An obstacle along the current path is closer than the clearance.
    Blocked,
    /// Outside the geofence's area.
    OutsideGeofence,
    /// Above the geofence's ceiling.
    AboveCeiling,
    /// Battery below the landing threshold.
    BatteryLow,
    /// Battery below the warning threshold.
    BatteryWarn,
}

/// Every cause, in order.
pub const ALL_CAUSES: [Cause; 11] = [
    Cause::EStop,
    Cause::LinkLost,
    Cause::LinkLostLong,
    Cause::AutopilotSilent,
    Cause::CameraStale,
    Cause::PoseStale,
    Cause::Blocked,
    Cause::OutsideGeofence,
    Cause::AboveCeiling,
    Cause::BatteryLow,
    Cause::BatteryWarn,
];

/// How a raised cause clears.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Clear {
    /// As soon as its condition is gone.
    WhenGone,
    /// When its condition is gone and a `Resume` command arrives.
    OnResume,
    /// When its condition is gone and a `Resume` or a new goal arrives.
    OnResumeOrNewGoal,
    /// Only on a `ResetEStop` command.
    OnReset,
}

impl Cause {
    /// The action this cause asks for on this kind of vehicle.
    pub fn action(self, kind: VehicleKind) -> Action {
        match self {
            Self::EStop => Action::EStop,
            Self::LinkLost | Self::AutopilotSilent | Self::CameraStale | Self::PoseStale => {
                Action::Hold
            }
            Self::Blocked => Action::Stop,
            Self::LinkLostLong | Self::OutsideGeofence | Self::AboveCeiling | Self::BatteryLow => {
                Action::land_or_stop(kind)
            }
            Self::BatteryWarn => Action::Warn,
        }
    }

    /// How this cause clears once raised (after the link or heartbeat was seen at least once;
    /// before that, those clear [`Clear::WhenGone`]).
    pub fn clear(self) -> Clear {
        match self {
            Self::EStop => Clear::OnReset,
            Self::LinkLost
            | Self::LinkLostLong
            | Self::AutopilotSilent
            | Self::OutsideGeofence
            | Self::AboveCeiling
            | Self::BatteryLow => Clear::OnResume,
            Self::Blocked => Clear::OnResumeOrNewGoal,
            Self::CameraStale | Self::PoseStale | Self::BatteryWarn => Clear::WhenGone,
        }
    }

    /// Stable snake-case code, for alerts, logs and tests.
    pub fn code(self) -> &'static str {
        match self {
            Self::EStop => "estop",
            Self::LinkLost => "link_lost",
            Self::LinkLostLong => "link_lost_long",
            Self::AutopilotSilent => "autopilot_silent",
            Self::CameraStale => "camera_stale",
            Self::PoseStale => "pose_stale",
            Self::Blocked => "blocked",
            Self::OutsideGeofence => "outside_geofence",
            Self::AboveCeiling => "above_ceiling",
            Self::BatteryLow => "battery_low",
            Self::BatteryWarn => "battery_warn",
        }
    }

    /// The wire alert kind.
    pub fn alert_kind(self) -> AlertKind {
        match self {
            Self::EStop => AlertKind::Unspecified,
            Self::LinkLost | Self::LinkLostLong => AlertKind::Link,
            Self::AutopilotSilent => AlertKind::Autopilot,
            Self::CameraStale | Self::PoseStale => AlertKind::SensorStale,
            Self::Blocked => AlertKind::Blocked,
            Self::OutsideGeofence | Self::AboveCeiling => AlertKind::Geofence,
            Self::BatteryLow | Self::BatteryWarn => AlertKind::Battery,
        }
    }
}

impl fmt::Display for Cause {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.code())
    }
}

/// An operator command that the supervisor reacts to, delivered in the update it arrived in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Command {
    /// `Resume`: clear latched causes whose condition is gone.
    Resume,
    /// A new goal was accepted (clears [`Cause::Blocked`] once the path is clear).
    NewGoal,
    /// `EStop`.
    EStop,
    /// Reset a latched emergency stop (a local operator action; the wire has no such command).
    ResetEStop,
}

impl Command {
    /// The supervisor's command for a server command that it reacts to directly: `Resume` and
    /// `EStop`. (An accepted `GoTo` is [`Command::NewGoal`], given by the caller after
    /// validation; `Hold`, `Stop` and `Land` are operator actions for the control layer.)
    pub fn from_downlink(body: &gta_proto::wire::downlink::Body) -> Option<Self> {
        use gta_proto::wire::downlink::Body;
        match body {
            Body::Resume(_) => Some(Self::Resume),
            Body::Estop(_) => Some(Self::EStop),
            _ => None,
        }
    }
}

/// Timings and thresholds.
#[derive(Debug, Clone, PartialEq)]
pub struct Limits {
    /// Server silence that makes the robot hold (keep it below 1 s minus the update period).
    pub link_timeout: Duration,
    /// Server silence after which a drone lands and a rover stops for good.
    pub link_land_after: Duration,
    /// Flight-controller / Nav2 heartbeat silence that stops setpoints and holds.
    pub autopilot_timeout: Duration,
    /// Camera silence that holds.
    pub camera_timeout: Duration,
    /// Pose silence that holds.
    pub pose_timeout: Duration,
    /// An obstacle along the current path closer than this stops the robot, metres.
    pub clearance_m: f64,
    /// Battery below this warns, percent.
    pub battery_warn_percent: f32,
    /// Battery below this lands (drone) or stops (rover), percent.
    pub battery_low_percent: f32,
    /// A battery alert clears only this far above its threshold, percent.
    pub battery_hysteresis_percent: f32,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            link_timeout: Duration::from_millis(500),
            link_land_after: Duration::from_secs(10),
            autopilot_timeout: Duration::from_secs(1),
            camera_timeout: Duration::from_millis(500),
            pose_timeout: Duration::from_millis(300),
            clearance_m: 0.3,
            battery_warn_percent: 30.0,
            battery_low_percent: 15.0,
            battery_hysteresis_percent: 5.0,
        }
    }
}

/// What the supervisor looks at, each update. Times are when the input last arrived (`None`:
/// never since start).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Inputs {
    /// The last message from the server.
    pub last_server_message: Option<Timestamp>,
    /// The last heartbeat of the flight controller or Nav2.
    pub last_autopilot_heartbeat: Option<Timestamp>,
    /// The capture time of the last camera frame.
    pub last_camera_frame: Option<Timestamp>,
    /// The time of the last pose.
    pub last_pose: Option<Timestamp>,
    /// The current position, world metres (`None`: unknown, no geofence check).
    pub position_m: Option<[f64; 3]>,
    /// Distance to the nearest obstacle along the current path, metres (`None`: no path, or
    /// nothing in the way).
    pub path_obstacle_distance_m: Option<f64>,
    /// Battery charge, percent (`None`: not reported).
    pub battery_percent: Option<f32>,
    /// A command that arrived since the last update.
    pub command: Option<Command>,
}

/// One change of the supervisor's state, shaped like a wire `Alert`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Event {
    /// The cause raised or cleared.
    pub cause: Cause,
    /// `true` when raised, `false` when cleared.
    pub raised: bool,
    /// Severity: by the action the cause asks for when raised, info when cleared.
    pub severity: AlertSeverity,
    /// The wire alert kind.
    pub kind: AlertKind,
    /// Stable code (`link_lost`, `blocked`, ...), the same for raise and clear.
    pub code: &'static str,
    /// Human-readable text, with the numbers that raised it and the resulting action.
    pub text: String,
}

impl Event {
    /// The wire alert for this event.
    pub fn to_alert(&self, stamp: Timestamp) -> Alert {
        Alert {
            stamp: Some(stamp),
            severity: self.severity.into(),
            kind: self.kind.into(),
            text: self.text.clone(),
            command_id: None,
        }
    }
}

/// The supervisor's answer to one update.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    /// The update's time.
    pub stamp: Timestamp,
    /// The most severe action any active cause asks for.
    pub action: Action,
    /// What the control layer does for it on this vehicle.
    pub response: Response,
    /// The active causes, in order.
    pub causes: Vec<Cause>,
    /// Whether setpoints / navigation goals may be sent to the autopilot (not while it is
    /// silent, not after an emergency stop).
    pub send_setpoints: bool,
    /// What changed in this update (empty: the same decision as before).
    pub events: Vec<Event>,
}

impl Decision {
    /// Whether this update changed the decision.
    pub fn changed(&self) -> bool {
        !self.events.is_empty()
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Active {
    since: Timestamp,
    /// `false` for a link or heartbeat never seen: clears as soon as it arrives.
    latched: bool,
}

/// The safety supervisor of one vehicle.
#[derive(Debug, Clone)]
pub struct Supervisor {
    kind: VehicleKind,
    limits: Limits,
    geofence: Option<Geofence>,
    started: Option<Timestamp>,
    active: BTreeMap<Cause, Active>,
}

impl Supervisor {
    /// A supervisor with nothing active; the first update starts its clock.
    pub fn new(kind: VehicleKind, limits: Limits, geofence: Option<Geofence>) -> Self {
        Self {
            kind,
            limits,
            geofence,
            started: None,
            active: BTreeMap::new(),
        }
    }

    /// The vehicle kind.
    pub fn kind(&self) -> VehicleKind {
        self.kind
    }

    /// The limits.
    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    /// The active causes, in order.
    pub fn active_causes(&self) -> Vec<Cause> {
        self.active.keys().copied().collect()
    }

    /// The current action (the most severe of the active causes).
    pub fn action(&self) -> Action {
        self.active
            .keys()
            .map(|c| c.action(self.kind))
            .max()
            .unwrap_or(Action::None)
    }

    /// Evaluates the inputs at `now` and returns the decision. Never fails: missing inputs are
    /// stale inputs.
    pub fn update(&mut self, now: Timestamp, inputs: &Inputs) -> Decision {
        let started = *self.started.get_or_insert(now);
        let checks = Checks::evaluate(&self.limits, self.geofence.as_ref(), started, now, inputs);
        let mut events = Vec::new();

        // Clear what may clear.
        let cleared: Vec<Cause> = self
            .active
            .iter()
            .filter(|&(&cause, active)| checks.may_clear(cause, active.latched, inputs.command))
            .map(|(&cause, _)| cause)
            .collect();
        for cause in cleared {
            self.active.remove(&cause);
            events.push((cause, false));
        }

        // Raise what holds.
        for cause in ALL_CAUSES {
            if checks.raised(cause, inputs.command) && !self.active.contains_key(&cause) {
                let latched = match cause {
                    Cause::LinkLost | Cause::LinkLostLong => inputs.last_server_message.is_some(),
                    Cause::AutopilotSilent => inputs.last_autopilot_heartbeat.is_some(),
                    _ => true,
                };
                self.active.insert(
                    cause,
                    Active {
                        since: now,
                        latched,
                    },
                );
                events.push((cause, true));
            }
        }

        let action = self.action();
        let events = events
            .into_iter()
            .map(|(cause, raised)| self.event(cause, raised, action, &checks))
            .collect();
        Decision {
            stamp: now,
            action,
            response: action.response(self.kind),
            causes: self.active_causes(),
            send_setpoints: !self.active.contains_key(&Cause::AutopilotSilent)
                && !self.active.contains_key(&Cause::EStop),
            events,
        }
    }

    /// When `cause` became active, if it is.
    pub fn active_since(&self, cause: Cause) -> Option<Timestamp> {
        self.active.get(&cause).map(|a| a.since)
    }

    fn event(&self, cause: Cause, raised: bool, action: Action, checks: &Checks) -> Event {
        let (severity, text) = if raised {
            let severity = match cause.action(self.kind) {
                Action::None => AlertSeverity::Info,
                Action::Warn => AlertSeverity::Warn,
                Action::Hold | Action::Stop => AlertSeverity::Error,
                Action::Land | Action::EStop => AlertSeverity::Critical,
            };
            let detail = checks.describe(cause, &self.limits);
            (severity, format!("safety: {detail}; action {action}"))
        } else {
            (
                AlertSeverity::Info,
                format!("safety: {} cleared; action {action}", cause.code()),
            )
        };
        Event {
            cause,
            raised,
            severity,
            kind: cause.alert_kind(),
            code: cause.code(),
            text,
        }
    }
}

/// The conditions of one update, computed once.
#[allow(
    clippy::struct_excessive_bools,
    reason = "one flag per condition, computed once per update"
)]
#[derive(Debug, Clone, Copy)]
struct Checks {
    link_age: Duration,
    link_hold: bool,
    link_land: bool,
    autopilot_age: Duration,
    autopilot_silent: bool,
    camera_age: Duration,
    camera_stale: bool,
    pose_age: Duration,
    pose_stale: bool,
    obstacle_m: Option<f64>,
    blocked: bool,
    outside: bool,
    above_ceiling: bool,
    battery: Option<f32>,
    battery_low: bool,
    battery_low_recovered: bool,
    battery_warn: bool,
    battery_warn_recovered: bool,
}

impl Checks {
    fn evaluate(
        limits: &Limits,
        geofence: Option<&Geofence>,
        started: Timestamp,
        now: Timestamp,
        inputs: &Inputs,
    ) -> Self {
        let age = |last: Option<Timestamp>| duration_between(last.unwrap_or(started), now);
        let link_age = age(inputs.last_server_message);
        let autopilot_age = age(inputs.last_autopilot_heartbeat);
        let camera_age = age(inputs.last_camera_frame);
        let pose_age = age(inputs.last_pose);
        // A NaN distance is treated as an obstacle right here.
        let obstacle_m = inputs.path_obstacle_distance_m;
        let blocked = obstacle_m.is_some_and(|d| d.is_nan() || d < limits.clearance_m);
        let (outside, above_ceiling) = match (geofence, inputs.position_m) {
            (Some(fence), Some(p)) => (!fence.contains_xy(p[0], p[1]), fence.above_ceiling(p[2])),
            _ => (false, false),
        };
        // A NaN battery reading is no reading.
        let battery = inputs.battery_percent.filter(|b| !b.is_nan());
        let below = |threshold: f32| battery.is_some_and(|b| b < threshold);
        let above = |threshold: f32| battery.is_none_or(|b| b >= threshold);
        let hyst = limits.battery_hysteresis_percent.max(0.0);
        Self {
            link_age,
            link_hold: link_age >= limits.link_timeout,
            link_land: link_age >= limits.link_land_after,
            autopilot_age,
            autopilot_silent: autopilot_age >= limits.autopilot_timeout,
            camera_age,
            camera_stale: camera_age >= limits.camera_timeout,
            pose_age,
            pose_stale: pose_age >= limits.pose_timeout,
            obstacle_m,
            blocked,
            outside,
            above_ceiling,
            battery,
            battery_low: below(limits.battery_low_percent),
            battery_low_recovered: above(limits.battery_low_percent + hyst),
            battery_warn: below(limits.battery_warn_percent),
            battery_warn_recovered: above(limits.battery_warn_percent + hyst),
        }
    }

    /// Whether the raise condition of `cause` holds.
    fn raised(&self, cause: Cause, command: Option<Command>) -> bool {
        match cause {
            Cause::EStop => command == Some(Command::EStop),
            Cause::LinkLost => self.link_hold,
            Cause::LinkLostLong => self.link_land,
            Cause::AutopilotSilent => self.autopilot_silent,
            Cause::CameraStale => self.camera_stale,
            Cause::PoseStale => self.pose_stale,
            Cause::Blocked => self.blocked,
            Cause::OutsideGeofence => self.outside,
            Cause::AboveCeiling => self.above_ceiling,
            Cause::BatteryLow => self.battery_low,
            Cause::BatteryWarn => self.battery_warn,
        }
    }

    /// Whether the condition of `cause` is gone (with hysteresis where it has one).
    fn gone(&self, cause: Cause) -> bool {
        match cause {
            Cause::EStop => true,
            Cause::BatteryLow => self.battery_low_recovered,
            Cause::BatteryWarn => self.battery_warn_recovered,
            other => !self.raised(other, None),
        }
    }

    fn may_clear(&self, cause: Cause, latched: bool, command: Option<Command>) -> bool {
        if !self.gone(cause) {
            return false;
        }
        let policy = if latched {
            cause.clear()
        } else {
            Clear::WhenGone
        };
        match policy {
            Clear::WhenGone => true,
            Clear::OnResume => command == Some(Command::Resume),
            Clear::OnResumeOrNewGoal => {
                matches!(command, Some(Command::Resume | Command::NewGoal))
            }
            Clear::OnReset => command == Some(Command::ResetEStop),
        }
    }

    fn describe(&self, cause: Cause, limits: &Limits) -> String {
        let secs = |d: Duration| d.as_secs_f64();
        match cause {
            Cause::EStop => "emergency stop commanded".to_owned(),
            Cause::LinkLost => format!(
                "server link lost: no message for {:.2} s (limit {:.2} s)",
                secs(self.link_age),
                secs(limits.link_timeout)
            ),
            Cause::LinkLostLong => format!(
                "server link lost for {:.2} s (limit {:.2} s)",
                secs(self.link_age),
                secs(limits.link_land_after)
            ),
            Cause::AutopilotSilent => format!(
                "autopilot silent: no heartbeat for {:.2} s (limit {:.2} s); setpoints stopped",
                secs(self.autopilot_age),
                secs(limits.autopilot_timeout)
            ),
            Cause::CameraStale => format!(
                "camera stale: no frame for {:.2} s (limit {:.2} s)",
                secs(self.camera_age),
                secs(limits.camera_timeout)
            ),
            Cause::PoseStale => format!(
                "pose stale: no pose for {:.2} s (limit {:.2} s)",
                secs(self.pose_age),
                secs(limits.pose_timeout)
            ),
            Cause::Blocked => format!(
                "blocked: obstacle {:.2} m along the path (clearance {:.2} m)",
                self.obstacle_m.unwrap_or(f64::NAN),
                limits.clearance_m
            ),
            Cause::OutsideGeofence => "outside the geofence".to_owned(),
            Cause::AboveCeiling => "above the geofence ceiling".to_owned(),
            Cause::BatteryLow => format!(
                "battery low: {:.1} % (limit {:.1} %)",
                self.battery.unwrap_or(f32::NAN),
                limits.battery_low_percent
            ),
            Cause::BatteryWarn => format!(
                "battery at {:.1} % (warning below {:.1} %)",
                self.battery.unwrap_or(f32::NAN),
                limits.battery_warn_percent
            ),
        }
    }
}

#[cfg(test)]
mod tests;
