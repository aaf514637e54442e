//! What differs between the vehicles in the run loop, behind one small trait ([`Vehicle`]): where
//! the pose (and the servo angle) come from, what fills the vehicle's part of the
//! [`VehicleInputs`], how the [`Effects`] reach the vehicle, and how a run ends.
//!
//! - [`Drone`]: the flight controller over MAVLink (poses from its telemetry, setpoints,
//!   takeoff, landing; a flying drone lands before the run ends).
//! - [`Rover`]: Nav2 over ROS 2. Poses from the odometry topic (and the servo's `/servo/state`)
//!   into buffers on a thread of their own, so each frame gets the pose and servo angle of its
//!   capture time; goals and cancels to Nav2's `NavigateToPose`, whose answers go back into the
//!   [`Runtime`]; the servo commanded on `/servo/command`, or driven on sysfs PWM
//!   (`[servo.pwm]`, [`crate::servo::PwmServo`]: then its angle at a capture time is the driver's
//!   rate-limited command, a hobby servo having no feedback). Its autopilot heartbeat for the
//!   supervisor is the odometry (and Nav2's own answers).

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::thread::JoinHandle;
use std::time::Duration;

use gta_proto::ros::msgs::{Float64, Odometry};
use gta_proto::ros::node::{publisher, reliable_qos, topics};
use gta_proto::wire::Timestamp;
use nalgebra::{Isometry3, Vector3};
use ros2_client::{Node, Publisher};

use super::mapping::{AngleLookup, PoseLookup};
use super::{
    AUTOPILOT_DEAD_AFTER, Effects, Level, Phase, Recorder, RunError, Runtime, STARTUP_WAIT,
    VehicleInputs, log, start_err,
};
use crate::config::{Config, RoverPoseSource};
use crate::control;
use crate::hal::Clock;
use crate::mavlink::{LinkParams, MavlinkAutopilot, age_s};
use crate::pose::{AngleBuffer, PoseBuffer};
use crate::ros2::{Nav2Client, Nav2Event, Nav2Params, PoseSource, Ros2Pose};
use crate::runtime::core::NavRequest;
use crate::servo::PwmServo;

/// The vehicle-specific side of the run loop.
pub trait Vehicle {
    /// The body pose at a capture time (for the mapping thread).
    fn pose_lookup(&self) -> PoseLookup;
    /// The camera servo's angle at a capture time (`None`: a fixed camera).
    fn servo_lookup(&self) -> Option<AngleLookup>;
    /// `world_from_body` now.
    fn pose(&self) -> Option<Isometry3<f64>>;
    /// Takes what the vehicle said since the last tick into `rt` (a rover's Nav2 answers).
    fn poll(&mut self, now: Timestamp, rt: &mut Runtime, rec: &Recorder);
    /// The vehicle's part of this tick's inputs (pose, velocity, safety inputs, battery,
    /// armed, landed, mode, servo angle); the caller adds link, mapping and frame counters.
    fn inputs(&self, now: Timestamp, rt: &Runtime) -> VehicleInputs;
    /// Carries out what the tick asked of the vehicle.
    fn apply(&mut self, now: Timestamp, fx: &Effects, rt: &mut Runtime, rec: &Recorder);
    /// The vehicle is gone for good: the run ends with this error.
    fn lost(&self, now: Timestamp, rec: &Recorder) -> Option<RunError>;
    /// Ends a run on the stop flag (a flying drone lands first; a rover stops).
    fn shutdown(&mut self, rt: &Runtime, rec: &Recorder, clock: &Arc<dyn Clock>);
    /// Lockstep, after a tick: takes in what the autopilot sent during it (for [`Self::poll`])
    /// and says whether it is all here: `carried` is the simulator's account of the tick,
    /// `ticked` how many of our requests the tick said we had sent.
    fn lockstep_take_in(
        &mut self,
        _now: Timestamp,
        _carried: &crate::lockstep::Carried,
        _ticked: u64,
    ) -> bool {
        true
    }
}

/// The drone: the flight controller over MAVLink.
pub struct Drone {
    ap: Arc<MavlinkAutopilot>,
}

impl std::fmt::Debug for Drone {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Drone").finish_non_exhaustive()
    }
}

impl Drone {
    /// Connects to the flight controller and waits for it.
    pub fn start(
        config: &Config,
        clock: &Arc<dyn Clock>,
        rec: &Recorder,
    ) -> Result<Self, RunError> {
        let me = Self::connect(config, clock, LinkParams::default())?;
        me.ap
            .wait_ready(STARTUP_WAIT)
            .map_err(|e| start_err("the flight controller")(e.to_string()))?;
        log(rec, clock.now(), Level::Info, "flight controller ready");
        Ok(me)
    }

    /// Opens the link to the flight controller without waiting for it (lockstep: the caller
    /// steps the simulator until it is there).
    pub fn connect(
        config: &Config,
        clock: &Arc<dyn Clock>,
        params: LinkParams,
    ) -> Result<Self, RunError> {
        let ap = Arc::new(
            MavlinkAutopilot::connect(&config.autopilot, clock.clone(), params)
                .map_err(|e| start_err("the flight controller link")(e.to_string()))?,
        );
        Ok(Self { ap })
    }

    /// The flight controller.
    pub fn autopilot(&self) -> &Arc<MavlinkAutopilot> {
        &self.ap
    }
}

impl Vehicle for Drone {
    fn pose_lookup(&self) -> PoseLookup {
        let ap = self.ap.clone();
        Box::new(move |t| ap.pose_at(t).map_err(|e| e.to_string()))
    }

    fn servo_lookup(&self) -> Option<AngleLookup> {
        None
    }

    fn pose(&self) -> Option<Isometry3<f64>> {
        self.ap.pose().map(|p| p.world_from_body)
    }

    fn poll(&mut self, _now: Timestamp, _rt: &mut Runtime, _rec: &Recorder) {}

    fn inputs(&self, _now: Timestamp, _rt: &Runtime) -> VehicleInputs {
        let fc_pose = self.ap.pose();
        let t = self.ap.telemetry();
        let mut vin = VehicleInputs {
            pose: fc_pose.map(|p| p.world_from_body),
            velocity_mps: fc_pose.and_then(|p| p.velocity_mps),
            battery_voltage_v: t.battery_voltage_v,
            armed: t.armed(),
            landed: Some(t.landed),
            mode_text: t.mode().map(|m| format!("{m:?}")).unwrap_or_default(),
            ..VehicleInputs::default()
        };
        self.ap.fill_safety_inputs(&mut vin.safety);
        vin
    }

    fn apply(&mut self, now: Timestamp, fx: &Effects, rt: &mut Runtime, rec: &Recorder) {
        let pose = self.pose();
        if let Some(h) = fx.take_off_m {
            log(rec, now, Level::Info, &format!("taking off to {h:.2} m"));
            if let Err(e) = self.ap.take_off(h) {
                rt.autopilot_refused(now, "take off", &e.to_string(), pose.as_ref());
            }
        }
        if let Some(tick) = &fx.tick
            && let Err(e) = control::apply(&self.ap, tick)
        {
            let what = match tick.request {
                Some(control::Request::Land) => "land",
                Some(control::Request::Disarm) => "disarm",
                None => "follow the setpoint",
            };
            rt.autopilot_refused(now, what, &e.to_string(), pose.as_ref());
        }
    }

    fn lost(&self, now: Timestamp, rec: &Recorder) -> Option<RunError> {
        let silent = age_s(now, self.ap.last_heartbeat())?;
        if silent <= AUTOPILOT_DEAD_AFTER.as_secs_f64() {
            return None;
        }
        let landing = match self.ap.land() {
            Ok(()) => "a landing was requested".to_owned(),
            Err(e) => format!("the landing request failed ({e}); its own failsafe must land it"),
        };
        let err = RunError::AutopilotLost {
            silent_s: silent,
            landing,
        };
        log(rec, now, Level::Error, &err.to_string());
        Some(err)
    }

    /// A drone in the air lands, and the run waits for it to touch down.
    fn shutdown(&mut self, rt: &Runtime, rec: &Recorder, clock: &Arc<dyn Clock>) {
        if matches!(rt.phase(), Phase::Ground { .. }) {
            return;
        }
        log(rec, clock.now(), Level::Info, "landing before exit");
        if let Err(e) = self.ap.land() {
            log(rec, clock.now(), Level::Error, &format!("landing: {e}"));
        }
        match self
            .ap
            .wait_for("touch down and disarm", Duration::from_mins(1), |t| {
                t.landed == crate::mavlink::Landed::OnGround && !t.armed()
            }) {
            Ok(_) => log(rec, clock.now(), Level::Info, "landed"),
            Err(e) => log(rec, clock.now(), Level::Error, &format!("landing: {e}")),
        }
    }
}

/// The rover's pose buffers, filled by the pose thread.
#[derive(Debug)]
struct Feed {
    poses: PoseBuffer,
    angles: AngleBuffer,
    odom: Option<Odometry>,
    /// When (our clock) the last pose arrived.
    received: Option<Timestamp>,
}

/// How often the pose thread takes the odometry and servo messages.
const POSE_POLL: Duration = Duration::from_millis(2);
/// The servo command is sent again this often even when it did not change (nanoseconds).
const SERVO_REPEAT_NS: i64 = 1_000_000_000;

/// Where a rover's pose comes from, by its `[autopilot]` section.
pub fn rover_pose_source(ap: &crate::config::Autopilot) -> PoseSource {
    match ap.pose_source {
        RoverPoseSource::Odometry => PoseSource::Odometry(ap.odom_topic.clone()),
        RoverPoseSource::Tf => PoseSource::Tf {
            parent: ap.map_frame.clone(),
            via: Some(ap.odom_frame.clone()),
            child: ap.base_frame.clone(),
        },
    }
}

/// The camera servo on sysfs PWM, shared with the mapping thread's angle lookup.
#[derive(Debug)]
struct Pwm {
    servo: PwmServo,
    /// When a write first failed, and why: from then on the angle is unknown (frames get no
    /// camera pose, a scan view is never reached) and nothing more is written.
    failed: Option<(Timestamp, String)>,
}

impl Pwm {
    /// The angle at `t`, unless the driver had failed by then.
    fn angle_at(&self, t: Timestamp) -> Result<f64, String> {
        match &self.failed {
            Some((since, e)) if t.ns >= since.ns => Err(format!("the servo PWM failed: {e}")),
            _ => Ok(self.servo.angle_at(t)),
        }
    }
}

fn lock_pwm(pwm: &Mutex<Pwm>) -> std::sync::MutexGuard<'_, Pwm> {
    pwm.lock().unwrap_or_else(PoisonError::into_inner)
}

/// The rover: Nav2 and the odometry over ROS 2, the camera servo on its topics or on PWM.
pub struct Rover {
    feed: Arc<Mutex<Feed>>,
    /// The servo on ROS 2 (`/servo/command`, `/servo/state`).
    servo_enabled: bool,
    /// The servo on sysfs PWM.
    pwm: Option<Arc<Mutex<Pwm>>>,
    nav: Nav2Client,
    /// What Nav2 said that [`Vehicle::poll`] has not handed on yet.
    heard: Vec<Result<Nav2Event, String>>,
    servo: Option<Publisher<Float64>>,
    last_servo: Option<(f64, Timestamp)>,
    servo_sent: u64,
    /// Requests sent over ROS 2 from the start (Nav2's and the servo's), for the lockstep.
    requests: Arc<AtomicU64>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

/// What a lockstep tick reads of the rover from another thread: the stamps of its newest
/// odometry and servo state, and how many requests it has sent.
#[derive(Debug, Clone)]
pub struct RoverSync {
    feed: Arc<Mutex<Feed>>,
    servo_enabled: bool,
    requests: Arc<AtomicU64>,
}

impl RoverSync {
    /// Whether the rover has taken in the odometry and servo state up to these stamps (a servo
    /// it does not use is not waited for).
    pub fn has_state(&self, odom_ns: Option<i64>, servo_ns: Option<i64>) -> bool {
        let f = lock(&self.feed);
        let newer = |have: Option<i64>, want: Option<i64>| {
            want.is_none_or(|w| have.is_some_and(|h| h >= w))
        };
        newer(f.poses.latest().map(|s| s.stamp.ns), odom_ns)
            && (!self.servo_enabled || newer(f.angles.latest().map(|s| s.stamp.ns), servo_ns))
    }

    /// Requests sent over ROS 2 from the start.
    pub fn requests(&self) -> u64 {
        self.requests.load(Ordering::SeqCst)
    }
}

impl std::fmt::Debug for Rover {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Rover")
            .field("servo_enabled", &self.servo_enabled)
            .field("pwm", &self.pwm)
            .field("nav", &self.nav)
            .finish_non_exhaustive()
    }
}

impl Drop for Rover {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn lock(feed: &Mutex<Feed>) -> std::sync::MutexGuard<'_, Feed> {
    feed.lock().unwrap_or_else(PoisonError::into_inner)
}

impl Rover {
    /// Subscribes to the odometry (and the servo state), makes the Nav2 client and the servo
    /// publisher on `node` (or opens the servo's PWM channel, turned to 0), and waits for the
    /// first pose.
    pub fn start(
        config: &Config,
        node: &mut Node,
        clock: &Arc<dyn Clock>,
        rec: &Recorder,
    ) -> Result<Self, RunError> {
        let rover = Self::connect(config, node, clock)?;
        if !super::wait_until(STARTUP_WAIT, Duration::from_millis(10), || rover.has_pose()) {
            let ap = &config.autopilot;
            return Err(RunError::Start {
                what: "the rover's pose",
                message: match ap.pose_source {
                    RoverPoseSource::Odometry => format!(
                        "no message on {} within {} s",
                        ap.odom_topic,
                        STARTUP_WAIT.as_secs()
                    ),
                    RoverPoseSource::Tf => format!(
                        "no {} → {} → {} pose on /tf within {} s (is the localizer, e.g. \
                         AMCL, running and localized?)",
                        ap.map_frame,
                        ap.odom_frame,
                        ap.base_frame,
                        STARTUP_WAIT.as_secs()
                    ),
                },
            });
        }
        let ap = &config.autopilot;
        log(
            rec,
            clock.now(),
            Level::Info,
            &match ap.pose_source {
                RoverPoseSource::Odometry => format!("rover pose arriving from {}", ap.odom_topic),
                RoverPoseSource::Tf => format!(
                    "rover pose arriving from /tf ({} → {} → {})",
                    ap.map_frame, ap.odom_frame, ap.base_frame
                ),
            },
        );
        Ok(rover)
    }

    /// Whether a pose has arrived.
    pub fn has_pose(&self) -> bool {
        lock(&self.feed).received.is_some()
    }

    /// What a lockstep tick reads of the rover.
    pub fn sync(&self) -> RoverSync {
        RoverSync {
            feed: self.feed.clone(),
            servo_enabled: self.servo_enabled,
            requests: self.requests.clone(),
        }
    }

    /// Like [`Self::start`] without waiting for the first pose (in lockstep the simulator
    /// publishes it only once stepped).
    pub fn connect(
        config: &Config,
        node: &mut Node,
        clock: &Arc<dyn Clock>,
    ) -> Result<Self, RunError> {
        let servo_enabled = config.servo.enabled && config.servo.pwm.is_none();
        let ap = &config.autopilot;
        let mut source = Ros2Pose::new(node, &rover_pose_source(ap), servo_enabled.then_some(""))
            .map_err(|e| start_err("the pose subscription")(e.to_string()))?;
        let nav = Nav2Client::from_config(
            node,
            ap,
            Nav2Params {
                frame_id: ap.world_frame().trim_start_matches('/').to_owned(),
                ..Nav2Params::default()
            },
        )
        .map_err(|e| start_err("the Nav2 client")(e.to_string()))?;
        let servo = if servo_enabled {
            Some(
                publisher(
                    node,
                    topics::SERVO_COMMAND,
                    ("std_msgs", "Float64"),
                    &reliable_qos(10),
                )
                .map_err(|e| start_err("the servo command publisher")(e.to_string()))?,
            )
        } else {
            None
        };
        let pwm = match &config.servo.pwm {
            Some(p) if config.servo.enabled => {
                let servo = PwmServo::open(p, &config.servo, 0.0, clock.now())
                    .map_err(|e| start_err("the servo PWM")(e.to_string()))?;
                Some(Arc::new(Mutex::new(Pwm {
                    servo,
                    failed: None,
                })))
            }
            _ => None,
        };
        let params = config.pose_buffer_params();
        let feed = Arc::new(Mutex::new(Feed {
            poses: PoseBuffer::poses(params),
            angles: AngleBuffer::servo_angles(params),
            odom: None,
            received: None,
        }));
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let (feed, stop, clock) = (feed.clone(), stop.clone(), clock.clone());
            std::thread::Builder::new()
                .name("gta-rover-pose".into())
                .spawn(move || {
                    while !stop.load(Ordering::SeqCst) {
                        {
                            let mut f = lock(&feed);
                            let Feed {
                                poses,
                                angles,
                                odom,
                                received,
                            } = &mut *f;
                            let before = source.stats().poses;
                            let newest = source.poll(poses, Some(angles));
                            let got = newest.is_some();
                            if got {
                                *odom = newest;
                            }
                            if source.stats().poses != before || got {
                                *received = Some(clock.now());
                            }
                        }
                        std::thread::sleep(POSE_POLL);
                    }
                })
                .map_err(|e| start_err("the pose thread")(e.to_string()))?
        };
        Ok(Self {
            feed,
            servo_enabled,
            pwm,
            nav,
            heard: Vec::new(),
            servo,
            last_servo: None,
            servo_sent: 0,
            requests: Arc::new(AtomicU64::new(0)),
            stop,
            thread: Some(thread),
        })
    }

    /// Counts the requests sent so far for the lockstep.
    fn count_requests(&self) {
        self.requests
            .store(self.nav.requests_sent() + self.servo_sent, Ordering::SeqCst);
    }

    /// Writes the PWM servo's pulse for `now` (every control tick; 40 Hz at the default rate
    /// limit moves it under 0.04 rad between writes). A failed write is logged once and ends
    /// the driving.
    fn drive_pwm(&mut self, now: Timestamp, rec: &Recorder) {
        let Some(pwm) = &self.pwm else {
            return;
        };
        let mut p = lock_pwm(pwm);
        if p.failed.is_some() {
            return;
        }
        if let Err(e) = p.servo.update(now) {
            let e = e.to_string();
            log(
                rec,
                now,
                Level::Error,
                &format!("{e}: the servo angle is unknown from now on"),
            );
            p.failed = Some((now, e));
        }
    }

    /// Takes Nav2's answers off DDS into [`Self::heard`].
    fn hear(&mut self, now: Timestamp) {
        match self.nav.poll(now) {
            Ok(events) => self.heard.extend(events.into_iter().map(Ok)),
            Err(e) => self.heard.push(Err(e.to_string())),
        }
        self.count_requests();
    }

    /// Commands the servo (a PWM servo turns at its rate limit; call [`Self::drive_pwm`]).
    fn send_servo(&mut self, now: Timestamp, angle: f64) {
        if let Some(pwm) = &self.pwm {
            let mut p = lock_pwm(pwm);
            if p.failed.is_none() && (p.servo.target() - angle).abs() > 1e-9 {
                p.servo.command(angle, now);
            }
            return;
        }
        let Some(p) = &self.servo else {
            return;
        };
        let due = self
            .last_servo
            .is_none_or(|(a, t)| (a - angle).abs() > 1e-6 || now.ns - t.ns >= SERVO_REPEAT_NS);
        if due {
            if p.publish(Float64 { data: angle }).is_ok() {
                self.servo_sent += 1;
            }
            self.last_servo = Some((angle, now));
        }
        self.count_requests();
    }
}

impl Vehicle for Rover {
    fn pose_lookup(&self) -> PoseLookup {
        let feed = self.feed.clone();
        Box::new(move |t| lock(&feed).poses.at(t).map_err(|e| e.to_string()))
    }

    fn servo_lookup(&self) -> Option<AngleLookup> {
        if let Some(pwm) = &self.pwm {
            let pwm = pwm.clone();
            return Some(Box::new(move |t| lock_pwm(&pwm).angle_at(t)));
        }
        if !self.servo_enabled {
            return None;
        }
        let feed = self.feed.clone();
        Some(Box::new(move |t| {
            lock(&feed).angles.at(t).map_err(|e| e.to_string())
        }))
    }

    fn pose(&self) -> Option<Isometry3<f64>> {
        lock(&self.feed).poses.latest().map(|s| s.value)
    }

    fn poll(&mut self, now: Timestamp, rt: &mut Runtime, rec: &Recorder) {
        self.hear(now);
        for heard in std::mem::take(&mut self.heard) {
            match heard {
                Ok(e) => {
                    if let Nav2Event::Done(o) = &e {
                        log(rec, now, Level::Info, &format!("Nav2 goal ended: {o:?}"));
                    }
                    rt.nav_event(now, &e);
                }
                Err(e) => {
                    log(rec, now, Level::Error, &format!("Nav2: {e}"));
                    rt.nav_error(now, &e);
                }
            }
        }
    }

    fn lockstep_take_in(
        &mut self,
        now: Timestamp,
        carried: &crate::lockstep::Carried,
        ticked: u64,
    ) -> bool {
        self.hear(now);
        !self.nav.lockstep_pending(ticked, carried.nav.as_ref())
    }

    fn inputs(&self, now: Timestamp, rt: &Runtime) -> VehicleInputs {
        let f = lock(&self.feed);
        let pose = f.poses.latest().map(|s| s.value);
        // The odometry's twist is in the body frame.
        let velocity_mps = match (&pose, &f.odom) {
            (Some(p), Some(o)) => {
                let l = o.twist.twist.linear;
                Some(p.rotation * Vector3::new(l.x, l.y, l.z))
            }
            _ => None,
        };
        let heard = match (f.received, self.nav.last_heard()) {
            (Some(a), Some(b)) => Some(if a.ns >= b.ns { a } else { b }),
            (a, b) => a.or(b),
        };
        let mut vin = VehicleInputs {
            pose,
            velocity_mps,
            armed: true,
            landed: None,
            mode_text: match rt.nav_remaining_m() {
                Some(m) => format!("Nav2: {m:.2} m left"),
                None if self.nav.is_active() => "Nav2: goal sent".to_owned(),
                None => "Nav2: idle".to_owned(),
            },
            servo_rad: match &self.pwm {
                Some(pwm) => lock_pwm(pwm).angle_at(now).ok(),
                None => self
                    .servo_enabled
                    .then(|| f.angles.latest().map(|s| s.value))
                    .flatten(),
            },
            ..VehicleInputs::default()
        };
        vin.safety.last_autopilot_heartbeat = heard;
        vin.safety.last_pose = f.received;
        vin.safety.position_m = pose.map(|p| {
            let v = p.translation.vector;
            [v.x, v.y, v.z]
        });
        vin
    }

    fn apply(&mut self, now: Timestamp, fx: &Effects, rt: &mut Runtime, rec: &Recorder) {
        match fx.nav {
            Some(NavRequest::Goal { x, y, yaw_rad }) => {
                log(
                    rec,
                    now,
                    Level::Info,
                    &format!("Nav2 goal ({x:.2}, {y:.2}), heading {yaw_rad:.2} rad"),
                );
                if let Err(e) = self.nav.send_goal(x, y, yaw_rad, now) {
                    rt.nav_error(now, &e.to_string());
                }
            }
            Some(NavRequest::Cancel) => {
                log(rec, now, Level::Info, "Nav2 goal cancelled");
                if let Err(e) = self.nav.cancel() {
                    log(
                        rec,
                        now,
                        Level::Error,
                        &format!("cancelling the Nav2 goal: {e}"),
                    );
                }
            }
            None => {}
        }
        if let Some(a) = fx.servo_rad {
            self.send_servo(now, a);
        }
        self.drive_pwm(now, rec);
        self.count_requests();
    }

    fn lost(&self, _now: Timestamp, _rec: &Recorder) -> Option<RunError> {
        // Nav2 or the odometry silent: the supervisor holds (and alerts); there is nothing to
        // land, and with simulation time a simulator that is gone stops the clock.
        None
    }

    /// A rover stops: its Nav2 goal is cancelled and the camera looks ahead.
    fn shutdown(&mut self, _rt: &Runtime, rec: &Recorder, clock: &Arc<dyn Clock>) {
        if self.nav.is_active() {
            log(
                rec,
                clock.now(),
                Level::Info,
                "cancelling the Nav2 goal before exit",
            );
            if let Err(e) = self.nav.cancel() {
                log(
                    rec,
                    clock.now(),
                    Level::Error,
                    &format!("cancelling the Nav2 goal: {e}"),
                );
            }
        }
        self.last_servo = None;
        let now = clock.now();
        self.send_servo(now, 0.0);
        // A PWM servo: the last pulse at once (nothing maps any more; it turns at its own speed).
        let end = self.pwm.as_ref().map(|p| lock_pwm(p).servo.arrives_at());
        if let Some(end) = end {
            self.drive_pwm(if end.ns > now.ns { end } else { now }, rec);
        }
    }
}
