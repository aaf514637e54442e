//! The run loop's logic, without threads or I/O: [`Runtime`] takes the server's commands and,
//! every control tick, the vehicle's latest inputs, and returns what to do ([`Effects`]): the
//! executor's tick for the flight controller and a takeoff (drone), a Nav2 goal or cancel and
//! the camera servo's angle (rover), acks, alerts, the `State` and the topological graph. The
//! wiring in [`super`] feeds it from the real parts (for a rover also Nav2's answers, through
//! [`Runtime::nav_event`] and [`Runtime::nav_error`]) and carries the effects out.
//!
//! What is the same for both kinds: command validation, the safety supervisor, the 4-view scan's
//! stages, the graph and the state. What differs: a drone takes off, follows the executor's
//! setpoints and lands; a rover hands a validated `GoTo` to Nav2 (a hold or a supervisor's hold
//! cancels the goal and sends it again when it clears; a stop or abort cancels it for good, and
//! a rover never lands) and scans by sweeping its camera servo (`scan.mode = "servo"`) or by
//! Nav2 goals that turn the base in place (`"rotate"`).

use std::f64::consts::FRAC_PI_2;

use gta_proto::map::VoxelMap;
use gta_proto::wire::{
    self, AckReason, ActionStatus, Alert, AlertKind, AlertSeverity, CommandAck, ControlMode, State,
    Timestamp, downlink,
};
use nalgebra::{Isometry3, Vector3};

use crate::config::{Config, ScanMode, VehicleKind};
use crate::control::{self, Executor, ExecutorParams, Failure, Outcome, Request};
use crate::geofence::Geofence;
use crate::keyframe::angle_difference;
use crate::mavlink::{Landed, Setpoint};
use crate::ros2::Nav2Event;
use crate::ros2::nav2::{Nav2Failure, Nav2Outcome};
use crate::safety::{self, Decision, Response, Supervisor};
use crate::topo::TopoGraph;
use crate::validate;

/// A scan view is taken once the heading is within this of its angle...
const SCAN_YAW_TOLERANCE_RAD: f64 = 0.06;
/// ...and has stayed there this long, seconds.
const SCAN_SETTLE_S: f64 = 0.5;
/// A scan fails when no frame arrives at an angle within this, seconds.
const SCAN_VIEW_TIMEOUT_S: f64 = 5.0;
/// A scan fails when a view's angle is not reached (and held) within this of turning toward
/// it, seconds: a quarter turn takes a few seconds, so this is a stuck actuator.
const SCAN_TURN_TIMEOUT_S: f64 = 30.0;
/// The drone counts as at the takeoff height within this, metres.
const TAKEOFF_TOLERANCE_M: f64 = 0.15;
/// A rover turning its base for a scan view counts as at the angle within this (Nav2's own
/// `yaw_goal_tolerance` is 0.25 rad), radians.
const ROVER_TURN_TOLERANCE_RAD: f64 = 0.25;

/// Where the drone is in its flight.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// On the ground, disarmed (`landed`: after a landing).
    Ground {
        /// It has landed since start.
        landed: bool,
    },
    /// Climbing to the flight height.
    TakingOff,
    /// Flying.
    Airborne,
    /// Landing.
    Landing,
}

/// The latest of what the vehicle reports, for one tick.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct VehicleInputs {
    /// `world_from_body` now.
    pub pose: Option<Isometry3<f64>>,
    /// World velocity, m/s.
    pub velocity_mps: Option<Vector3<f64>>,
    /// The safety inputs the vehicle fills (heartbeat, pose time and position, battery).
    pub safety: safety::Inputs,
    /// Battery voltage.
    pub battery_voltage_v: Option<f32>,
    /// Motors armed.
    pub armed: bool,
    /// The flight controller's landed state.
    pub landed: Option<Landed>,
    /// The autopilot's name for its mode.
    pub mode_text: String,
    /// A session with the server is open.
    pub link_connected: bool,
    /// The capture time of the last frame the mapping took.
    pub last_frame: Option<Timestamp>,
    /// The map's version.
    pub map_version: u64,
    /// Frames integrated per second.
    pub integration_rate_hz: f32,
    /// Frames not integrated, since start.
    pub frames_dropped: u64,
    /// Frames the camera delivered per second, over the last second.
    pub camera_rate_hz: f32,
    /// Times the camera was reopened.
    pub camera_reconnects: u64,
    /// The camera servo's measured angle now (rover with a servo), radians.
    pub servo_rad: Option<f64>,
}

/// What the rover's Nav2 should do this tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum NavRequest {
    /// Send this `NavigateToPose` goal (world = odometry frame); it replaces any goal Nav2 has.
    Goal {
        /// x, metres.
        x: f64,
        /// y, metres.
        y: f64,
        /// Heading at the goal, radians.
        yaw_rad: f64,
    },
    /// Cancel the goal Nav2 has.
    Cancel,
}

/// What one tick asks the wiring to do.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Effects {
    /// Arm and take off to this height first (blocking for the flight controller's acks).
    pub take_off_m: Option<f64>,
    /// The executor's tick to apply to the flight controller (`None`: leave the stream alone,
    /// the drone is on the ground).
    pub tick: Option<control::Tick>,
    /// Acknowledgements.
    pub acks: Vec<CommandAck>,
    /// Alerts.
    pub alerts: Vec<Alert>,
    /// The state.
    pub state: Option<State>,
    /// The graph, when it changed.
    pub topo: Option<wire::TopoGraph>,
    /// The safety decision of this tick.
    pub decision: Option<Decision>,
    /// Rover: a goal to send to Nav2, or a cancel.
    pub nav: Option<NavRequest>,
    /// Rover with a servo: the angle to command the camera servo to, radians.
    pub servo_rad: Option<f64>,
}

/// What the mapping thread should mark as a scan view: frames captured at or after `since`
/// are taken at scan angle `index`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ScanWant {
    /// The command.
    pub command_id: u64,
    /// 0..4 for 0°, 90°, 180°, 270°.
    pub index: u32,
    /// The first capture time that counts.
    pub since: Timestamp,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum ScanStage {
    Turning,
    Settling(Timestamp),
    Waiting(Timestamp),
}

/// What a scan view turns, toward what, and how fast.
#[derive(Debug, Clone, Copy, PartialEq)]
struct ScanAxis {
    /// The view's angle.
    target: f64,
    /// The measured angle now.
    actual: Option<f64>,
    /// How fast the command moves toward the target (infinite: at once; the actuator limits it).
    rate_radps: f64,
    /// At the angle within this.
    tolerance_rad: f64,
    /// The actuator says it is done (a rover's Nav2 turn); true where there is no such report.
    ready: bool,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct ScanState {
    command_id: u64,
    base_yaw: f64,
    position_m: [f64; 3],
    index: u32,
    commanded_yaw: f64,
    stage: ScanStage,
    /// When turning toward this view began (again, after a hold).
    view_since: Timestamp,
}

/// The goal a rover's Nav2 has (or will have once a hold clears).
#[derive(Debug, Clone, Copy, PartialEq)]
struct NavGoal {
    /// The `GoTo` it carries out (`None`: a scan view's turn in place).
    command_id: Option<u64>,
    target_m: [f64; 3],
    yaw_rad: f64,
    /// Sent to Nav2 (false: waiting to be sent, e.g. during a hold).
    sent: bool,
    /// Nav2's last feedback: path length left, metres.
    remaining_m: Option<f64>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Pending {
    GoTo(control::GoTo),
    Scan(u64),
}

/// The run loop's state (see the module docs).
#[derive(Debug)]
#[allow(
    clippy::struct_excessive_bools,
    reason = "independent latches (operator hold, land request, emergency stop, graph changed)"
)]
pub struct Runtime {
    kind: VehicleKind,
    flight_height_m: f64,
    scan_rate_radps: f64,
    geofence: Option<Geofence>,
    validate: validate::Params,
    supervisor: Supervisor,
    executor: Executor,
    topo: TopoGraph,
    topo_changed: bool,
    phase: Phase,
    pending: Option<Pending>,
    scan: Option<ScanState>,
    scan_taken: Option<(u64, u32)>,
    last_action: Option<(u64, ActionStatus)>,
    operator_hold: bool,
    land_requested: bool,
    estopped: bool,
    supervisor_command: Option<safety::Command>,
    last_link: Option<Timestamp>,
    last_tick: Option<Timestamp>,
    acks: Vec<CommandAck>,
    alerts: Vec<Alert>,
    last_decision: Option<Decision>,
    scan_mode: ScanMode,
    servo_range_rad: [f64; 2],
    nav: Option<NavGoal>,
    nav_request: Option<NavRequest>,
    /// Rover rotate scan: the view whose turn Nav2 reported done.
    turned_for: Option<u32>,
    last_pose: Option<Isometry3<f64>>,
}

fn position_of(pose: &Isometry3<f64>) -> [f64; 3] {
    let t = pose.translation.vector;
    [t.x, t.y, t.z]
}

fn yaw_of(pose: &Isometry3<f64>) -> f64 {
    pose.rotation.euler_angles().2
}

fn ack(command_id: u64, reason: AckReason, text: impl Into<String>) -> CommandAck {
    CommandAck {
        command_id,
        accepted: reason == AckReason::Unspecified,
        reason: reason.into(),
        reason_text: text.into(),
    }
}

fn alert(
    now: Timestamp,
    severity: AlertSeverity,
    kind: AlertKind,
    text: String,
    command_id: Option<u64>,
) -> Alert {
    Alert {
        stamp: Some(now),
        severity: severity.into(),
        kind: kind.into(),
        text,
        command_id,
    }
}

/// The command id of any downlink command (`None` for `MapAck`, `Resync`, `Welcome`).
pub fn command_id(body: &downlink::Body) -> Option<u64> {
    use downlink::Body;
    Some(match body {
        Body::GoTo(c) => c.command_id,
        Body::Scan(c) => c.command_id,
        Body::Hold(c) => c.command_id,
        Body::Resume(c) => c.command_id,
        Body::Stop(c) => c.command_id,
        Body::Land(c) => c.command_id,
        Body::Estop(c) => c.command_id,
        Body::Welcome(_) | Body::MapAck(_) | Body::Resync(_) => return None,
    })
}

impl Runtime {
    /// A runtime for `config`, on the ground with nothing to do.
    pub fn new(config: &Config) -> Self {
        let kind = config.robot.kind;
        let geofence = config.geofence();
        Self {
            kind,
            flight_height_m: config.motion.flight_height_m,
            scan_rate_radps: config.scan.rotate_rate_radps.max(0.05),
            validate: validate::Params::from_config(config),
            supervisor: Supervisor::new(kind, config.safety_limits(), geofence.clone()),
            geofence,
            executor: Executor::new(ExecutorParams::from_config(config)),
            topo: TopoGraph::new(config.topo_params()),
            topo_changed: false,
            phase: Phase::Ground { landed: false },
            pending: None,
            scan: None,
            scan_taken: None,
            last_action: None,
            operator_hold: false,
            land_requested: false,
            estopped: false,
            supervisor_command: None,
            last_link: None,
            last_tick: None,
            acks: Vec::new(),
            alerts: Vec::new(),
            last_decision: None,
            scan_mode: if config.servo.enabled {
                config.scan_mode()
            } else {
                ScanMode::Rotate
            },
            servo_range_rad: [config.servo.min_angle_rad, config.servo.max_angle_rad],
            nav: None,
            nav_request: None,
            turned_for: None,
            last_pose: None,
        }
    }

    fn held(&self) -> bool {
        self.operator_hold || self.safety_held()
    }

    /// Whether the safety supervisor's last decision holds the robot (not only the operator's
    /// `Hold`).
    pub fn safety_held(&self) -> bool {
        self.last_decision
            .as_ref()
            .is_some_and(|d| d.response != Response::Proceed)
    }

    /// The flight phase.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// The command id and status of the current or last action.
    pub fn action(&self) -> Option<(u64, ActionStatus)> {
        if let Some(id) = self.executor.active_command() {
            return Some((id, self.executor.action_status()));
        }
        if let Some(id) = self.nav.and_then(|g| g.command_id) {
            let status = if self.held() {
                ActionStatus::Held
            } else {
                ActionStatus::Running
            };
            return Some((id, status));
        }
        if let Some(s) = &self.scan {
            let status = if self.held() {
                ActionStatus::Held
            } else {
                ActionStatus::Running
            };
            return Some((s.command_id, status));
        }
        match self.pending {
            Some(Pending::GoTo(g)) => Some((g.command_id, ActionStatus::Running)),
            Some(Pending::Scan(id)) => Some((id, ActionStatus::Running)),
            None => self.last_action,
        }
    }

    /// The scan view the mapping thread should mark, if one is wanted now.
    pub fn scan_want(&self) -> Option<ScanWant> {
        let s = self.scan.as_ref()?;
        match s.stage {
            ScanStage::Waiting(since) => Some(ScanWant {
                command_id: s.command_id,
                index: s.index,
                since,
            }),
            _ => None,
        }
    }

    /// The mapping thread took the view `index` of scan `command_id`.
    pub fn scan_view_taken(&mut self, command_id: u64, index: u32) {
        self.scan_taken = Some((command_id, index));
    }

    fn refuse(&mut self, id: u64, reason: AckReason, text: impl Into<String>) {
        self.acks.push(ack(id, reason, text));
    }

    fn accept(&mut self, id: u64) {
        self.acks.push(ack(id, AckReason::Unspecified, ""));
    }

    fn finish(&mut self, now: Timestamp, outcome: &Outcome, pose: Option<&Isometry3<f64>>) {
        let id = outcome.command_id();
        self.last_action = Some((id, outcome.action_status()));
        match outcome {
            Outcome::Reached { .. } => {
                if let Some(p) = pose {
                    self.visit(now, p);
                }
            }
            Outcome::Failed {
                failure: Failure::Cancelled,
                ..
            } => {}
            Outcome::Failed { .. } => self.alerts.push(alert(
                now,
                AlertSeverity::Error,
                AlertKind::ActionFailed,
                format!("previous action failed: command {id} {}", outcome.text()),
                Some(id),
            )),
        }
    }

    /// Visits the topological graph at `pose` (the floor under a flying drone: its height
    /// minus the flight height).
    fn visit(&mut self, now: Timestamp, pose: &Isometry3<f64>) {
        let mut p = position_of(pose);
        if self.kind == VehicleKind::Drone && matches!(self.phase, Phase::Airborne) {
            p[2] -= self.flight_height_m;
        }
        if let Ok(v) = self.topo.visit(p) {
            self.alerts.extend(v.alerts(now));
            self.topo_changed = true;
        }
    }

    fn cancel_scan(&mut self, now: Timestamp, failure: Failure, text: &str) {
        if let Some(s) = self.scan.take() {
            let outcome = Outcome::Failed {
                command_id: s.command_id,
                failure,
                text: text.to_owned(),
            };
            self.finish(now, &outcome, None);
        }
    }

    fn cancel_pending(&mut self, now: Timestamp, text: &str) {
        if let Some(p) = self.pending.take() {
            let command_id = match p {
                Pending::GoTo(g) => g.command_id,
                Pending::Scan(id) => id,
            };
            let outcome = Outcome::Failed {
                command_id,
                failure: Failure::Cancelled,
                text: text.to_owned(),
            };
            self.finish(now, &outcome, None);
        }
    }

    fn cancel_all(
        &mut self,
        now: Timestamp,
        failure: Failure,
        text: &str,
        pose: Option<&Isometry3<f64>>,
    ) {
        if let Some(o) = self.executor.fail(failure, text, pose) {
            self.finish(now, &o, pose);
        }
        self.cancel_nav(now, failure, text);
        self.cancel_scan(now, failure, text);
        self.cancel_pending(now, text);
    }

    /// Drops the rover's Nav2 goal (cancelling it at Nav2 if it was sent); a `GoTo`'s fails
    /// with `failure`.
    fn cancel_nav(&mut self, now: Timestamp, failure: Failure, text: &str) {
        let Some(g) = self.nav.take() else {
            return;
        };
        if g.sent {
            self.nav_request = Some(NavRequest::Cancel);
        }
        if let Some(command_id) = g.command_id {
            let outcome = Outcome::Failed {
                command_id,
                failure,
                text: text.to_owned(),
            };
            self.finish(now, &outcome, None);
        }
    }

    /// Rover: what Nav2 said about the goal it was sent (from [`crate::ros2::Nav2Client::poll`]).
    /// Feedback is the goal's progress; the result ends the `GoTo` (reached, or failed with
    /// Nav2's error in the text) or the scan view's turn. A result for a goal cancelled here (a
    /// hold, a replaced goal) is ignored.
    pub fn nav_event(&mut self, now: Timestamp, event: &Nav2Event) {
        let Some(g) = self.nav.as_mut() else {
            return;
        };
        if !g.sent {
            return;
        }
        match event {
            Nav2Event::Accepted => {}
            Nav2Event::Feedback(f) => g.remaining_m = Some(f.distance_remaining),
            Nav2Event::Done(outcome) => {
                let g = *g;
                self.nav = None;
                self.nav_done(now, &g, outcome);
            }
        }
    }

    fn nav_done(&mut self, now: Timestamp, g: &NavGoal, outcome: &Nav2Outcome) {
        let failed = match outcome {
            Nav2Outcome::Reached => None,
            Nav2Outcome::Failed {
                failure,
                error_code,
                reason,
            } => {
                let how = match failure {
                    Nav2Failure::Rejected => "rejected",
                    Nav2Failure::Aborted => "aborted",
                    Nav2Failure::Canceled => "cancelled",
                };
                let failure = match failure {
                    Nav2Failure::Rejected | Nav2Failure::Aborted => Failure::Blocked,
                    Nav2Failure::Canceled => Failure::Aborted,
                };
                Some((
                    failure,
                    format!("Nav2 {how} the goal: {reason} (error code {error_code})"),
                ))
            }
        };
        let pose = self.last_pose;
        match (g.command_id, failed) {
            (Some(command_id), None) => {
                let position_m = pose.as_ref().map_or(g.target_m, position_of);
                let outcome = Outcome::Reached {
                    command_id,
                    position_m,
                };
                self.finish(now, &outcome, pose.as_ref());
            }
            (Some(command_id), Some((failure, text))) => {
                let outcome = Outcome::Failed {
                    command_id,
                    failure,
                    text,
                };
                self.finish(now, &outcome, pose.as_ref());
            }
            (None, None) => self.turned_for = self.scan.map(|s| s.index),
            (None, Some((failure, text))) => {
                self.cancel_scan(now, failure, &format!("turning in place: {text}"));
            }
        }
    }

    /// Rover: Nav2 could not be used (no action server answered, a DDS error): the goal fails
    /// and an alert says why.
    pub fn nav_error(&mut self, now: Timestamp, error: &str) {
        if let Some(g) = self.nav.take() {
            match g.command_id {
                Some(command_id) => {
                    let outcome = Outcome::Failed {
                        command_id,
                        failure: Failure::Refused,
                        text: format!("Nav2: {error}"),
                    };
                    self.finish(now, &outcome, None);
                }
                None => self.cancel_scan(now, Failure::Refused, &format!("Nav2: {error}")),
            }
        }
        self.alerts.push(alert(
            now,
            AlertSeverity::Error,
            AlertKind::Autopilot,
            format!("Nav2: {error}"),
            None,
        ));
    }

    /// Takes one server command at `now`, with the robot at `pose` and the current map.
    pub fn command(
        &mut self,
        now: Timestamp,
        body: &downlink::Body,
        pose: Option<&Isometry3<f64>>,
        map: &VoxelMap,
    ) {
        use downlink::Body;
        let Some(id) = command_id(body) else {
            return;
        };
        if let Some(c) = safety::Command::from_downlink(body) {
            self.supervisor_command = Some(c);
        }
        let drone = self.kind == VehicleKind::Drone;
        if self.estopped && !matches!(body, Body::Estop(_)) {
            self.refuse(
                id,
                AckReason::Estopped,
                "emergency stopped: a local reset is needed",
            );
            return;
        }
        match body {
            Body::GoTo(g) => {
                let Some(pose) = pose else {
                    self.refuse(id, AckReason::Unsafe, "no pose yet");
                    return;
                };
                if matches!(self.phase, Phase::Landing) {
                    self.refuse(id, AckReason::Unsafe, "landing");
                    return;
                }
                let target = g.target_m.unwrap_or_default();
                let goto = control::GoTo {
                    command_id: id,
                    target_m: [target.x, target.y, target.z],
                    yaw_rad: g.yaw_rad,
                    speed_mps: (g.speed_mps > 0.0).then_some(g.speed_mps),
                };
                let validated = match validate::validate_goto(
                    map,
                    self.geofence.as_ref(),
                    &self.validate,
                    position_of(pose),
                    goto.target_m,
                ) {
                    Ok(v) => v,
                    Err(r) => {
                        self.acks.push(r.to_ack(id));
                        return;
                    }
                };
                let replaced = format!("replaced by command {id}");
                self.cancel_scan(now, Failure::Cancelled, &replaced);
                self.cancel_pending(now, &replaced);
                self.supervisor_command = Some(safety::Command::NewGoal);
                // A new goal is the instruction to go on: it replaces what a `Hold` held.
                self.operator_hold = false;
                self.accept(id);
                if !drone {
                    self.cancel_nav(now, Failure::Cancelled, &replaced);
                    let [x, y, _] = validated.goal_m;
                    let here = position_of(pose);
                    let yaw_rad = g
                        .yaw_rad
                        .filter(|y| y.is_finite())
                        .unwrap_or_else(|| (y - here[1]).atan2(x - here[0]));
                    self.nav = Some(NavGoal {
                        command_id: Some(id),
                        target_m: validated.goal_m,
                        yaw_rad,
                        sent: false,
                        remaining_m: None,
                    });
                    return;
                }
                match self.phase {
                    Phase::Airborne => self.start_goto(now, goto, pose, map),
                    Phase::TakingOff | Phase::Ground { .. } => {
                        self.pending = Some(Pending::GoTo(goto));
                    }
                    Phase::Landing => {}
                }
            }
            Body::Scan(_) => {
                if matches!(self.phase, Phase::Landing) {
                    self.refuse(id, AckReason::Unsafe, "landing");
                    return;
                }
                let Some(pose) = pose else {
                    self.refuse(id, AckReason::Unsafe, "no pose yet");
                    return;
                };
                let text = format!("replaced by command {id}");
                if let Some(o) = self
                    .executor
                    .fail(Failure::Cancelled, text.clone(), Some(pose))
                {
                    self.finish(now, &o, Some(pose));
                }
                self.cancel_nav(now, Failure::Cancelled, &text);
                self.cancel_scan(now, Failure::Cancelled, &text);
                self.cancel_pending(now, &text);
                // Like a new goal, a scan replaces what a `Hold` held.
                self.operator_hold = false;
                self.accept(id);
                if !drone || self.phase == Phase::Airborne {
                    self.start_scan(now, id, pose);
                } else {
                    self.pending = Some(Pending::Scan(id));
                }
            }
            Body::Hold(_) => {
                self.operator_hold = true;
                self.accept(id);
            }
            Body::Resume(_) => {
                self.operator_hold = false;
                self.accept(id);
            }
            Body::Stop(_) => {
                self.operator_hold = false;
                self.cancel_all(
                    now,
                    Failure::Cancelled,
                    &format!("stopped by command {id}"),
                    pose,
                );
                self.accept(id);
            }
            Body::Land(_) => {
                if !drone {
                    self.refuse(id, AckReason::NotSupported, "a rover cannot land");
                    return;
                }
                self.cancel_all(
                    now,
                    Failure::Cancelled,
                    &format!("landing for command {id}"),
                    pose,
                );
                self.accept(id);
                if matches!(self.phase, Phase::Airborne | Phase::TakingOff) {
                    self.land_requested = true;
                }
            }
            Body::Estop(_) => {
                self.estopped = true;
                self.accept(id);
            }
            Body::Welcome(_) | Body::MapAck(_) | Body::Resync(_) => {}
        }
    }

    fn start_goto(
        &mut self,
        now: Timestamp,
        goto: control::GoTo,
        pose: &Isometry3<f64>,
        map: &VoxelMap,
    ) {
        match self
            .executor
            .start(now, goto, map, self.geofence.as_ref(), pose)
        {
            Ok(previous) => {
                if let Some(o) = previous {
                    self.finish(now, &o, Some(pose));
                }
            }
            Err(r) => {
                let outcome = Outcome::Failed {
                    command_id: goto.command_id,
                    failure: Failure::Blocked,
                    text: format!("planning after takeoff: {r}"),
                };
                self.finish(now, &outcome, Some(pose));
            }
        }
    }

    fn start_scan(&mut self, now: Timestamp, command_id: u64, pose: &Isometry3<f64>) {
        let yaw = yaw_of(pose);
        let mut position_m = position_of(pose);
        if self.kind == VehicleKind::Drone {
            position_m[2] = self.flight_height_m;
        }
        self.scan_taken = None;
        self.turned_for = None;
        let servo = self.kind == VehicleKind::Rover && self.scan_mode == ScanMode::Servo;
        self.scan = Some(ScanState {
            command_id,
            base_yaw: yaw,
            position_m,
            index: 0,
            commanded_yaw: if servo { 0.0 } else { yaw },
            stage: ScanStage::Turning,
            view_since: now,
        });
    }

    /// The servo angle of scan view `index` (0°, 90°, 180°, 270° of the heading, as an angle in
    /// (−π, π] clamped to the servo's range; the config check makes sure each is reachable).
    pub fn servo_scan_angle(&self, index: u32) -> f64 {
        let a = angle_difference(f64::from(index) * FRAC_PI_2, 0.0);
        let a = if a <= -std::f64::consts::PI + 1e-9 {
            std::f64::consts::PI
        } else {
            a
        };
        a.clamp(self.servo_range_rad[0], self.servo_range_rad[1])
    }

    /// How the current scan view is turned to: the drone yaws (rate-limited setpoints), a rover
    /// sweeps its servo or turns its base with Nav2 (both turn at their own rate).
    fn scan_axis(&self, v: &VehicleInputs) -> Option<ScanAxis> {
        let s = self.scan.as_ref()?;
        let heading = s.base_yaw + f64::from(s.index) * FRAC_PI_2;
        let yaw = v.pose.as_ref().map(yaw_of);
        Some(match (self.kind, self.scan_mode) {
            (VehicleKind::Drone, _) => ScanAxis {
                target: heading,
                actual: yaw,
                rate_radps: self.scan_rate_radps,
                tolerance_rad: SCAN_YAW_TOLERANCE_RAD,
                ready: true,
            },
            (VehicleKind::Rover, ScanMode::Servo) => ScanAxis {
                target: self.servo_scan_angle(s.index),
                actual: v.servo_rad,
                rate_radps: f64::INFINITY,
                tolerance_rad: SCAN_YAW_TOLERANCE_RAD,
                ready: true,
            },
            (VehicleKind::Rover, ScanMode::Rotate) => ScanAxis {
                target: heading,
                actual: yaw,
                rate_radps: f64::INFINITY,
                tolerance_rad: ROVER_TURN_TOLERANCE_RAD,
                ready: self.turned_for == Some(s.index),
            },
        })
    }

    /// One scan step; returns the commanded angle (drone: yaw; rover: servo angle or heading).
    fn step_scan(
        &mut self,
        now: Timestamp,
        dt: f64,
        axis: &ScanAxis,
        proceed: bool,
    ) -> Option<f64> {
        let taken = self.scan_taken;
        let s = self.scan.as_mut()?;
        let target = axis.target;
        if proceed {
            let err = angle_difference(target, s.commanded_yaw);
            let step = axis.rate_radps * dt;
            s.commanded_yaw = if axis.rate_radps.is_infinite() || err.abs() <= step {
                target
            } else {
                s.commanded_yaw + step.copysign(err)
            };
        }
        let at_angle = axis.ready
            && s.commanded_yaw == target
            && axis
                .actual
                .is_some_and(|y| angle_difference(target, y).abs() < axis.tolerance_rad);
        let commanded = s.commanded_yaw;
        if !proceed {
            // A hold interrupts the view: settle again (and the timeouts start again) after it.
            s.stage = ScanStage::Turning;
            s.view_since = now;
            return Some(commanded);
        }
        let secs = |a: Timestamp| (now.ns - a.ns) as f64 * 1e-9;
        match s.stage {
            ScanStage::Turning | ScanStage::Settling(_)
                if secs(s.view_since) > SCAN_TURN_TIMEOUT_S =>
            {
                let actual = axis.actual.map_or_else(
                    || "unknown".to_owned(),
                    |a| format!("{:.0}°", a.to_degrees()),
                );
                let text = format!(
                    "scan angle {}° not reached within {SCAN_TURN_TIMEOUT_S:.0} s (wanted {:.0}°, at {actual})",
                    s.index * 90,
                    target.to_degrees()
                );
                self.cancel_scan(now, Failure::Timeout, &text);
            }
            ScanStage::Turning => {
                if at_angle {
                    s.stage = ScanStage::Settling(now);
                }
            }
            ScanStage::Settling(since) => {
                if !at_angle {
                    s.stage = ScanStage::Turning;
                } else if secs(since) >= SCAN_SETTLE_S {
                    s.stage = ScanStage::Waiting(now);
                }
            }
            ScanStage::Waiting(since) => {
                if taken == Some((s.command_id, s.index)) {
                    s.index += 1;
                    s.stage = ScanStage::Turning;
                    s.view_since = now;
                    if s.index == 4 {
                        let outcome = Outcome::Reached {
                            command_id: s.command_id,
                            position_m: s.position_m,
                        };
                        self.scan = None;
                        // Turning in place is no arrival: the graph's visit counts (and its
                        // loop alert) are for places the robot comes back to.
                        self.finish(now, &outcome, None);
                    }
                } else if secs(since) > SCAN_VIEW_TIMEOUT_S {
                    let text = format!("no camera frame at scan angle {}°", s.index * 90);
                    self.cancel_scan(now, Failure::Timeout, &text);
                }
            }
        }
        Some(commanded)
    }

    /// The link's last sign of life: now while a session is open, else when it last was.
    fn link_seen(&mut self, now: Timestamp, connected: bool) -> Option<Timestamp> {
        if connected {
            self.last_link = Some(now);
        }
        self.last_link
    }

    /// One control tick at `now` (≥ 10 Hz): safety, control, state.
    pub fn tick(&mut self, now: Timestamp, v: &VehicleInputs, map: &VoxelMap) -> Effects {
        let dt = self
            .last_tick
            .map_or(0.0, |t| ((now.ns - t.ns) as f64 * 1e-9).clamp(0.0, 0.5));
        self.last_tick = Some(now);
        let mut fx = Effects::default();
        let pose = v.pose.as_ref();

        // Safety.
        let mut inputs = v.safety.clone();
        inputs.last_server_message = self.link_seen(now, v.link_connected);
        inputs.last_camera_frame = v.last_frame;
        inputs.path_obstacle_distance_m =
            pose.and_then(|p| self.executor.obstacle_distance(map, p));
        inputs.command = self.supervisor_command.take();
        if self.kind == VehicleKind::Drone
            && !matches!(self.phase, Phase::Airborne | Phase::TakingOff)
        {
            // On the ground the fence's ceiling and the path do not apply; the position still
            // counts for the area.
            inputs.path_obstacle_distance_m = None;
        }
        let decision = self.supervisor.update(now, &inputs);
        for e in &decision.events {
            self.alerts.push(e.to_alert(now));
        }
        if decision.action == safety::Action::EStop {
            self.estopped = true;
        }

        // The first pose starts the graph.
        if self.topo.nodes().is_empty()
            && let Some(p) = pose
        {
            self.visit(now, p);
        }

        // Flight phases, or the rover's goal.
        if pose.is_some() {
            self.last_pose = v.pose;
        }
        match self.kind {
            VehicleKind::Drone => self.drone_phase(now, dt, v, map, &decision, &mut fx),
            VehicleKind::Rover => self.rover_control(now, dt, v, &decision, &mut fx),
        }

        fx.acks = std::mem::take(&mut self.acks);
        fx.alerts = std::mem::take(&mut self.alerts);
        fx.state = Some(self.state(now, v, &decision));
        if std::mem::take(&mut self.topo_changed) {
            fx.topo = Some(self.topo.to_wire());
        }
        self.last_decision = Some(decision.clone());
        fx.decision = Some(decision);
        fx
    }

    fn drone_phase(
        &mut self,
        now: Timestamp,
        dt: f64,
        v: &VehicleInputs,
        map: &VoxelMap,
        decision: &Decision,
        fx: &mut Effects,
    ) {
        let pose = v.pose.as_ref();
        let mut decision = decision.clone();
        if self.land_requested
            && !matches!(decision.response, Response::Disarm | Response::HaltMotors)
        {
            decision.response = Response::Land;
        }
        if self.operator_hold && decision.response == Response::Proceed {
            decision.response = Response::PauseInPlace;
        }
        let proceed = decision.response == Response::Proceed;
        match self.phase {
            Phase::Ground { .. } => {
                if decision.response != Response::Proceed {
                    // Nothing to land or hold; a goal waits for the hold to clear, a stop or
                    // landing cancels it.
                    if matches!(
                        decision.response,
                        Response::AbortInPlace
                            | Response::Land
                            | Response::Disarm
                            | Response::HaltMotors
                    ) {
                        self.land_requested = false;
                        self.cancel_pending(now, "refused by the safety supervisor on the ground");
                    }
                    return;
                }
                if self.pending.is_some()
                    && let Some(p) = pose
                {
                    let [x, y, _] = position_of(p);
                    self.executor.set_hold(Setpoint {
                        position_m: [x, y, self.flight_height_m],
                        yaw_rad: Some(yaw_of(p)),
                    });
                    fx.take_off_m = Some(self.flight_height_m);
                    self.phase = Phase::TakingOff;
                }
                return;
            }
            Phase::TakingOff => {
                if let Some(p) = pose {
                    let z = p.translation.vector.z;
                    let slow = v.velocity_mps.is_none_or(|v| v.norm() < 0.3);
                    if (z - self.flight_height_m).abs() < TAKEOFF_TOLERANCE_M && slow {
                        self.phase = Phase::Airborne;
                        match self.pending.take() {
                            Some(Pending::GoTo(g)) if proceed => self.start_goto(now, g, p, map),
                            Some(Pending::Scan(id)) if proceed => self.start_scan(now, id, p),
                            other => self.pending = other,
                        }
                    }
                }
            }
            Phase::Airborne => {
                if proceed && self.scan.is_none() && !self.executor.is_active() {
                    match self.pending.take() {
                        Some(Pending::GoTo(g)) => {
                            if let Some(p) = pose {
                                self.start_goto(now, g, p, map);
                            }
                        }
                        Some(Pending::Scan(id)) => {
                            if let Some(p) = pose {
                                self.start_scan(now, id, p);
                            }
                        }
                        None => {}
                    }
                }
            }
            Phase::Landing => {
                if v.landed == Some(Landed::OnGround) && !v.armed {
                    self.phase = Phase::Ground { landed: true };
                    self.land_requested = false;
                    self.operator_hold = false;
                    fx.tick = Some(control::Tick::default());
                    return;
                }
            }
        }
        // Scan: the executor holds the scan's setpoint.
        if matches!(
            decision.response,
            Response::AbortInPlace | Response::Land | Response::Disarm | Response::HaltMotors
        ) {
            self.cancel_scan(
                now,
                Failure::Aborted,
                &format!("{} {:?}", decision.action, decision.causes),
            );
            self.cancel_pending(now, "aborted by the safety supervisor");
        }
        if let Some(axis) = self.scan_axis(v)
            && let Some(yaw) = self.step_scan(now, dt, &axis, proceed)
            && let Some(s) = &self.scan
        {
            self.executor.set_hold(Setpoint {
                position_m: s.position_m,
                yaw_rad: Some(yaw),
            });
        }
        let tick = self.executor.tick(now, pose, map, &decision);
        if let Some(o) = &tick.outcome {
            let o = o.clone();
            self.finish(now, &o, pose);
        }
        if matches!(tick.request, Some(Request::Land | Request::Disarm)) {
            self.phase = Phase::Landing;
        }
        fx.tick = Some(tick);
    }

    /// The rover's tick: the supervisor's and the operator's holds cancel the Nav2 goal (sent
    /// again when they clear), a stop or abort drops it for good; the scan's servo or turn.
    fn rover_control(
        &mut self,
        now: Timestamp,
        dt: f64,
        v: &VehicleInputs,
        decision: &Decision,
        fx: &mut Effects,
    ) {
        let mut response = decision.response;
        if self.operator_hold && response == Response::Proceed {
            response = Response::PauseInPlace;
        }
        let proceed = response == Response::Proceed;
        if matches!(
            response,
            Response::AbortInPlace | Response::Land | Response::Disarm | Response::HaltMotors
        ) {
            let text = format!("{} {:?}", decision.action, decision.causes);
            self.cancel_nav(now, Failure::Aborted, &text);
            self.cancel_scan(now, Failure::Aborted, &text);
            self.cancel_pending(now, "aborted by the safety supervisor");
        }
        let servo = self.scan_mode == ScanMode::Servo;
        if let Some(axis) = self.scan_axis(v) {
            let index = self.scan.map(|s| s.index);
            let commanded = self.step_scan(now, dt, &axis, proceed);
            if servo {
                fx.servo_rad = commanded;
            } else if let (Some(s), Some(yaw)) = (self.scan, commanded)
                && index == Some(s.index)
                && self.turned_for != Some(s.index)
                && self.nav.is_none()
            {
                // This view's turn in place, at the scan's position.
                self.nav = Some(NavGoal {
                    command_id: None,
                    target_m: s.position_m,
                    yaw_rad: yaw,
                    sent: false,
                    remaining_m: None,
                });
            }
        }
        if servo && self.scan.is_none() {
            // Between scans the camera looks ahead.
            fx.servo_rad = Some(0.0);
        }
        if let Some(g) = self.nav.as_mut() {
            if proceed && !g.sent {
                g.sent = true;
                self.nav_request = Some(NavRequest::Goal {
                    x: g.target_m[0],
                    y: g.target_m[1],
                    yaw_rad: g.yaw_rad,
                });
            } else if !proceed && g.sent {
                g.sent = false;
                g.remaining_m = None;
                self.nav_request = Some(NavRequest::Cancel);
            }
        }
        fx.nav = self.nav_request.take();
    }

    /// Rover: path length Nav2 reported left for the current goal, metres.
    pub fn nav_remaining_m(&self) -> Option<f64> {
        self.nav.and_then(|g| g.remaining_m)
    }

    /// The flight controller refused what a tick asked (a land, a disarm, a takeoff): the
    /// goal fails, the drone holds where it is, and an alert says why.
    pub fn autopilot_refused(
        &mut self,
        now: Timestamp,
        what: &str,
        error: &str,
        pose: Option<&Isometry3<f64>>,
    ) {
        if let Some(o) = self.executor.fail(Failure::Refused, error, pose) {
            self.finish(now, &o, pose);
        }
        self.cancel_scan(now, Failure::Refused, error);
        self.cancel_pending(now, error);
        if let Some(p) = pose {
            self.executor.set_hold(Setpoint {
                position_m: position_of(p),
                yaw_rad: Some(yaw_of(p)),
            });
        }
        if what == "take off" {
            self.phase = Phase::Ground {
                landed: matches!(self.phase, Phase::Ground { landed: true }),
            };
        }
        self.alerts.push(alert(
            now,
            AlertSeverity::Error,
            AlertKind::Autopilot,
            format!("the flight controller refused to {what}: {error}"),
            None,
        ));
    }

    /// The alerts queued since the last tick (for a final flush).
    pub fn take_alerts(&mut self) -> Vec<Alert> {
        std::mem::take(&mut self.alerts)
    }

    fn mode(&self, decision: &Decision) -> ControlMode {
        if self.estopped {
            return ControlMode::Estopped;
        }
        if self.kind == VehicleKind::Rover {
            return if self.operator_hold || decision.response != Response::Proceed {
                ControlMode::Holding
            } else if self.nav.is_some() || self.scan.is_some() {
                ControlMode::Autonomous
            } else {
                ControlMode::Idle
            };
        }
        match self.phase {
            Phase::Ground { landed: true } => ControlMode::Landed,
            Phase::Ground { landed: false } => ControlMode::Idle,
            Phase::TakingOff => ControlMode::TakingOff,
            Phase::Landing => ControlMode::Landing,
            Phase::Airborne => {
                if self.operator_hold || decision.response != Response::Proceed {
                    ControlMode::Holding
                } else if self.executor.is_active() || self.scan.is_some() {
                    ControlMode::Autonomous
                } else {
                    ControlMode::Idle
                }
            }
        }
    }

    fn state(&self, now: Timestamp, v: &VehicleInputs, decision: &Decision) -> State {
        let action = self.action();
        State {
            stamp: Some(now),
            world_from_body: v.pose.as_ref().map(wire::Pose::from),
            velocity_mps: v.velocity_mps.map(wire::Vec3::from),
            battery: (v.safety.battery_percent.is_some() || v.battery_voltage_v.is_some()).then(
                || wire::Battery {
                    voltage_v: v.battery_voltage_v.unwrap_or(0.0),
                    percent: v.safety.battery_percent.unwrap_or(0.0),
                },
            ),
            mode_text: v.mode_text.clone(),
            mode: self.mode(decision).into(),
            armed: v.armed,
            action_command_id: action.map(|a| a.0),
            action_status: action.map_or(ActionStatus::None, |a| a.1).into(),
            map_version: v.map_version,
            integration_rate_hz: v.integration_rate_hz,
            frames_dropped: v.frames_dropped,
            link: None,
            camera_rate_hz: v.camera_rate_hz,
            camera_reconnects: u32::try_from(v.camera_reconnects).unwrap_or(u32::MAX),
        }
    }
}
