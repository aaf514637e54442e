//! `gta-onboard run`: the run loop that ties the parts together (DESIGN §2).
//!
//! Threads:
//! - **clock** (with `--sim-time`): follows the simulator's `/clock` into the one [`Clock`]
//!   everything reads (ROS's `use_sim_time`; the camera's stamps are simulation time). With
//!   `--lockstep` there is no clock thread: the control loop steps the simulator itself
//!   ([`crate::lockstep`]), one tick per loop while the robot has something to do, and the clock
//!   is the time of the last tick; the flight controller's sender thread is replaced by a pump
//!   each tick, and the uplink keeps the system clock (a real link);
//! - **capture** ([`crate::ros2::capture::spawn`]): the camera into a bounded frame queue
//!   (the oldest frame is dropped when the mapping is behind, and counted);
//! - **mapping** ([`mapping`]): each frame's camera pose at its capture time (the pose buffer
//!   of the MAVLink telemetry or of the rover's odometry, composed with the servo angle at that
//!   time, `T_bc(θ_s)`), TSDF integration into the shared map, `map_changed` to the uplink,
//!   keyframe selection (scan views always, marked) and encoding. It never waits on the
//!   network;
//! - **pose** (rover): `/odom` and `/servo/state` into the pose and angle buffers (a servo on
//!   sysfs PWM, `[servo.pwm]`, is driven from the control loop instead, and its angle at a
//!   capture time is the driver's rate-limited command);
//! - **uplink** ([`crate::uplink::start`]): the session with the server;
//! - **control** (the caller's thread, 40 Hz): the server's commands and the vehicle's inputs
//!   into [`Runtime`] (validation, safety supervisor, executor, scan, state, graph), whose
//!   [`Effects`] are carried out on the vehicle ([`vehicle`]: the drone's flight controller, or
//!   the rover's Nav2 and camera servo) and sent to the server.
//!
//! Recording: every part that crosses a boundary goes through one [`Recorder`], which forwards
//! to a [`RecordSink`] when one is installed (the MCAP recorder).
//!
//! Shutdown: on the stop flag (Ctrl-C) a flying drone lands first (a rover cancels its Nav2
//! goal); when the flight controller
//! stays silent for [`AUTOPILOT_DEAD_AFTER`] the supervisor has already stopped the setpoints
//! (the flight controller's own failsafe lands it), a landing is tried, and [`run`] returns
//! [`RunError::AutopilotLost`]. With `--sim-time`, no `/clock` message for
//! [`CLOCK_STOPPED_AFTER`] of wall time (the simulator is gone) ends it with
//! [`RunError::ClockStopped`]; a paused simulator keeps republishing its frozen clock, and the
//! runtime waits with it (every timeout is on simulation time).
//!
//! The camera is the ROS 2 one (realsense-ros, or the simulator), or with the `realsense`
//! feature the native RealSense camera ([`crate::realsense::device`], system time only).

pub mod check;
pub mod core;
pub mod mapping;
pub mod mcap_sink;
pub mod vehicle;

#[cfg(test)]
mod tests;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError, RwLock};
use std::time::Duration;

use gta_proto::map::VoxelMap;
use gta_proto::wire::{
    self, Alert, AlertKind, AlertSeverity, CommandAck, Hello, Keyframe, Timestamp, downlink,
};
use nalgebra::Isometry3;
use thiserror::Error;

pub use self::core::{Effects, NavRequest, Phase, Runtime, ScanWant, VehicleInputs};
use self::vehicle::Vehicle;
use crate::config::{AutopilotBackend, CameraBackend, Config, VehicleKind};
use crate::hal::{Clock, SystemClock};
use crate::lockstep::{Carried, Lockstep, LockstepClock};
use crate::ros2;
use crate::ros2::CapturedFrame;
use crate::uplink::{self, UplinkConfig};

/// The flight controller silent this long ends the run.
pub const AUTOPILOT_DEAD_AFTER: Duration = Duration::from_secs(5);
/// The control loop's period (wall time).
const CONTROL_PERIOD: Duration = Duration::from_millis(25);
/// How long startup waits for each part (the clock, the flight controller, the first frame).
const STARTUP_WAIT: Duration = Duration::from_mins(1);
/// Simulation time standing still this long (wall time) ends the run.
pub const CLOCK_STOPPED_AFTER: Duration = Duration::from_secs(5);
/// How often the run logs a status line (clock time).
const STATUS_PERIOD_NS: i64 = 5_000_000_000;

/// Severity of a log line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Level {
    /// For information.
    Info,
    /// Needs attention.
    Warn,
    /// Something failed.
    Error,
}

/// Where the run loop's records go (the MCAP recorder implements it). Every method has a
/// default that drops the record.
pub trait RecordSink: Send {
    /// A camera frame and the camera pose it was integrated at (`None`: no pose).
    fn frame(&mut self, frame: &CapturedFrame, world_from_camera: Option<&Isometry3<f64>>) {
        let _ = (frame, world_from_camera);
    }
    /// The body pose at `stamp`.
    fn pose(&mut self, stamp: Timestamp, world_from_body: &Isometry3<f64>) {
        let _ = (stamp, world_from_body);
    }
    /// The map after an integration (its version and dirty blocks tell what changed).
    fn delta(&mut self, stamp: Timestamp, map: &VoxelMap) {
        let _ = (stamp, map);
    }
    /// A keyframe sent to the server.
    fn keyframe(&mut self, keyframe: &Keyframe) {
        let _ = keyframe;
    }
    /// A command from the server.
    fn command(&mut self, stamp: Timestamp, command: &downlink::Body) {
        let _ = (stamp, command);
    }
    /// An acknowledgement sent.
    fn ack(&mut self, stamp: Timestamp, ack: &CommandAck) {
        let _ = (stamp, ack);
    }
    /// An alert sent.
    fn alert(&mut self, alert: &Alert) {
        let _ = alert;
    }
    /// A log line.
    fn log(&mut self, stamp: Timestamp, level: Level, text: &str) {
        let _ = (stamp, level, text);
    }
    /// The state (as sent to the server).
    fn state(&mut self, stamp: Timestamp, state: &wire::State) {
        let _ = (stamp, state);
    }
    /// The topological graph, when it changed.
    fn graph(&mut self, stamp: Timestamp, graph: &wire::TopoGraph) {
        let _ = (stamp, graph);
    }
    /// Ends the recording with the final map; what was written, or why it failed.
    fn finish(&mut self, stamp: Timestamp, map: &VoxelMap) -> Result<String, String> {
        let _ = (stamp, map);
        Ok(String::new())
    }
}

/// The one place records go: clones share the sink; with none installed every call is a no-op.
#[derive(Clone, Default)]
pub struct Recorder {
    sink: Arc<Mutex<Option<Box<dyn RecordSink>>>>,
}

impl std::fmt::Debug for Recorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recorder")
            .field("installed", &self.lock().is_some())
            .finish()
    }
}

impl Recorder {
    /// Records into `sink`.
    pub fn new(sink: Box<dyn RecordSink>) -> Self {
        Self {
            sink: Arc::new(Mutex::new(Some(sink))),
        }
    }

    fn lock(&self) -> MutexGuard<'_, Option<Box<dyn RecordSink>>> {
        self.sink.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// Runs `f` on the sink, if one is installed.
    pub fn with(&self, f: impl FnOnce(&mut dyn RecordSink)) {
        if let Some(s) = self.lock().as_mut() {
            f(s.as_mut());
        }
    }

    /// Whether a sink is installed.
    pub fn is_recording(&self) -> bool {
        self.lock().is_some()
    }

    /// Removes the sink (dropping it closes it).
    pub fn close(&self) {
        self.lock().take();
    }
}

/// How [`run`] runs.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// Follow the simulator's `/clock` instead of the system clock.
    pub sim_time: bool,
    /// With `sim_time`: step the simulator in lockstep through its control port at this
    /// address ([`crate::lockstep`]) instead of following its `/clock`.
    pub lockstep: Option<std::net::SocketAddr>,
    /// Set (by Ctrl-C) to land or hold and end the run.
    pub stop: Arc<AtomicBool>,
    /// Where records go (a sink installed here is used as it is).
    pub recorder: Recorder,
    /// Without a sink in `recorder`: record to MCAP in `recording.dir` (DESIGN §4).
    pub record: bool,
}

/// Why the run ended with an error.
#[derive(Debug, Error)]
pub enum RunError {
    /// The config cannot run.
    #[error("config: {0}")]
    Config(String),
    /// A part could not be started.
    #[error("starting {what}: {message}")]
    Start {
        /// The part.
        what: &'static str,
        /// Why.
        message: String,
    },
    /// The flight controller stopped answering.
    #[error("the flight controller has been silent for {silent_s:.1} s; {landing}")]
    AutopilotLost {
        /// How long.
        silent_s: f64,
        /// What happened to the landing request.
        landing: String,
    },
    /// The lockstep link to the simulator failed.
    #[error("{0}")]
    Lockstep(#[from] crate::lockstep::LockstepError),
    /// The simulation clock stopped (with `--sim-time`).
    #[error("no simulation clock (/clock) for {wall_s:.1} s of wall time: the simulator is gone")]
    ClockStopped {
        /// How long, wall time.
        wall_s: f64,
    },
}

fn start_err(what: &'static str) -> impl FnOnce(String) -> RunError {
    move |message| RunError::Start { what, message }
}

/// Logs a line to stderr (stamped) and the recorder.
pub fn log(recorder: &Recorder, stamp: Timestamp, level: Level, text: &str) {
    let tag = match level {
        Level::Info => "info",
        Level::Warn => "warn",
        Level::Error => "error",
    };
    eprintln!("gta-onboard [{:.3}] {tag}: {text}", stamp.ns as f64 * 1e-9);
    recorder.with(|s| s.log(stamp, level, text));
}

/// Sleeps in steps of `step` (wall time) until `done` or `limit` passed.
fn wait_until(limit: Duration, step: Duration, mut done: impl FnMut() -> bool) -> bool {
    let mut waited = Duration::ZERO;
    while !done() {
        if waited >= limit {
            return false;
        }
        std::thread::sleep(step);
        waited += step;
    }
    true
}

/// The clock of a run: the system clock, or `/clock` followed on its own thread.
struct RunClock {
    clock: Arc<dyn Clock>,
    /// With `--sim-time`: when the last `/clock` message arrived, wall time.
    last_message: Option<Arc<Mutex<std::time::Instant>>>,
    thread: Option<std::thread::JoinHandle<()>>,
    stop: Arc<AtomicBool>,
}

impl RunClock {
    /// With `--sim-time`: how long no `/clock` message arrived, wall time (`None`: system time).
    fn silent_for(&self) -> Option<Duration> {
        self.last_message
            .as_ref()
            .map(|m| m.lock().unwrap_or_else(PoisonError::into_inner).elapsed())
    }
}

impl Drop for RunClock {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The OS's monotonic clock, for the one question simulation time cannot answer: has the
/// simulator stopped publishing it?
#[expect(
    clippy::disallowed_methods,
    reason = "a silent /clock is measured in wall time by definition"
)]
fn wall_now() -> std::time::Instant {
    std::time::Instant::now()
}

fn run_clock(
    ctx: &ros2_client::Context,
    sim_time: bool,
    lockstep: Option<&Arc<Lockstep>>,
) -> Result<RunClock, RunError> {
    let stop = Arc::new(AtomicBool::new(false));
    if let Some(ls) = lockstep {
        return Ok(RunClock {
            clock: Arc::new(LockstepClock(ls.clone())),
            last_message: None,
            thread: None,
            stop,
        });
    }
    if !sim_time {
        return Ok(RunClock {
            clock: Arc::new(SystemClock::new()),
            last_message: None,
            thread: None,
            stop,
        });
    }
    let mut node = ros2::node(ctx, "gta_onboard_clock").map_err(|e| RunError::Start {
        what: "the /clock node",
        message: e.to_string(),
    })?;
    let mut sim = ros2::SimClock::new(&mut node).map_err(|e| RunError::Start {
        what: "the /clock subscription",
        message: e.to_string(),
    })?;
    let clock = sim.clock();
    let received = Arc::new(AtomicBool::new(false));
    let last_message = Arc::new(Mutex::new(wall_now()));
    let (flag, got, last) = (stop.clone(), received.clone(), last_message.clone());
    let thread = std::thread::Builder::new()
        .name("gta-sim-clock".into())
        .spawn(move || {
            let _node = node;
            while !flag.load(Ordering::SeqCst) {
                if sim.poll_count() > 0 {
                    got.store(true, Ordering::SeqCst);
                    *last.lock().unwrap_or_else(PoisonError::into_inner) = wall_now();
                }
                std::thread::sleep(Duration::from_millis(1));
            }
        })
        .map_err(|e| RunError::Start {
            what: "the clock thread",
            message: e.to_string(),
        })?;
    let rc = RunClock {
        clock: Arc::new(clock),
        last_message: Some(last_message),
        thread: Some(thread),
        stop,
    };
    if !wait_until(STARTUP_WAIT, Duration::from_millis(10), || {
        received.load(Ordering::SeqCst)
    }) {
        return Err(RunError::Start {
            what: "the simulation clock",
            message: format!("no /clock message within {} s", STARTUP_WAIT.as_secs()),
        });
    }
    Ok(rc)
}

fn hello(config: &Config, intrinsics: &crate::mapping::CameraIntrinsics) -> Hello {
    Hello {
        robot_id: config.robot.id.clone(),
        vehicle_kind: match config.robot.kind {
            VehicleKind::Drone => wire::VehicleKind::Drone,
            VehicleKind::Rover => wire::VehicleKind::Rover,
        }
        .into(),
        protocol_version: wire::PROTOCOL_VERSION,
        auth_token: String::new(),
        intrinsics: Some(crate::keyframe::encode::wire_intrinsics(intrinsics)),
        map_params: Some(wire::MapParams {
            voxel_size_m: config.mapping.voxel_size_m,
            truncation_m: config.mapping.truncation_m,
            block_side_voxels: gta_proto::map::BLOCK_SIDE as u32,
        }),
    }
}

/// A counter's rate per second, over windows of a second.
#[derive(Debug, Clone, Copy)]
struct RateMeter {
    since: Timestamp,
    count: Option<u64>,
    rate: f32,
}

impl RateMeter {
    fn new(now: Timestamp) -> Self {
        Self {
            since: now,
            count: None,
            rate: 0.0,
        }
    }

    /// Takes the counter's value at `now`; returns the rate of the last full second.
    fn update(&mut self, now: Timestamp, count: u64) -> f32 {
        let Some(start) = self.count else {
            self.count = Some(count);
            self.since = now;
            return self.rate;
        };
        let secs = gta_proto::clock::duration_between(self.since, now).as_secs_f64();
        if secs >= 1.0 {
            #[allow(clippy::cast_precision_loss, clippy::cast_possible_truncation)]
            let rate = (count.saturating_sub(start) as f64 / secs) as f32;
            self.rate = rate;
            self.count = Some(count);
            self.since = now;
        }
        self.rate
    }
}

/// The native RealSense camera on the capture thread; what happens to it is logged.
#[cfg(feature = "realsense")]
fn realsense_capture(
    config: &Config,
    clock: &Arc<dyn Clock>,
    rec: &Recorder,
    period: Duration,
) -> Result<(ros2::capture::FrameReceiver, ros2::capture::CaptureThread), RunError> {
    use crate::realsense::device::{RealsenseCamera, RealsenseParams};
    let params = RealsenseParams::from_config(&config.camera);
    let (rec, now) = (rec.clone(), clock.now());
    ros2::capture::spawn(
        move || {
            RealsenseCamera::new(
                params,
                now,
                Box::new(move |t, trouble, text| {
                    log(
                        &rec,
                        t,
                        if trouble { Level::Warn } else { Level::Info },
                        text,
                    );
                }),
            )
        },
        clock.clone(),
        2,
        period,
    )
    .map_err(|e| start_err("the capture thread")(e.to_string()))
}

/// A build without the `realsense` feature has no RealSense camera (config validation says so
/// first).
#[cfg(not(feature = "realsense"))]
fn realsense_capture(
    _config: &Config,
    _clock: &Arc<dyn Clock>,
    _rec: &Recorder,
    _period: Duration,
) -> Result<(ros2::capture::FrameReceiver, ros2::capture::CaptureThread), RunError> {
    Err(RunError::Config(
        "camera.backend = \"realsense\" needs a gta-onboard built with the cargo feature \
         `realsense`"
            .into(),
    ))
}

/// Runs the robot until `options.stop` is set (then a flying drone lands first, a rover
/// cancels its goal) or the flight controller is lost (then the result is
/// [`RunError::AutopilotLost`]).
pub fn run(config: &Config, options: &RunOptions) -> Result<(), RunError> {
    match (config.robot.kind, config.autopilot.backend) {
        (VehicleKind::Drone, AutopilotBackend::Mavlink)
        | (VehicleKind::Rover, AutopilotBackend::Nav2) => {}
        (kind, backend) => {
            return Err(RunError::Config(format!(
                "`run` drives a drone over MAVLink or a rover through Nav2, not a {kind:?} with \
                 autopilot.backend = {backend:?}"
            )));
        }
    }
    if options.lockstep.is_some() && !options.sim_time {
        return Err(RunError::Config(
            "lockstep steps the simulator on simulation time: it needs --sim-time".into(),
        ));
    }
    match config.camera.backend {
        CameraBackend::Ros2 => {}
        CameraBackend::Realsense => {
            if options.sim_time {
                return Err(RunError::Config(
                    "the RealSense camera stamps frames on system time: --sim-time needs the \
                     simulator's camera (camera.backend = \"ros2\")"
                        .into(),
                ));
            }
        }
        CameraBackend::Replay => {
            return Err(RunError::Config(
                "`run` needs a live camera (camera.backend = \"ros2\" or \"realsense\"); a \
                 recording is re-run with `gta-onboard replay`"
                    .into(),
            ));
        }
    }
    let rec = &options.recorder;
    let ctx = ros2::context_from_config(&config.ros2)
        .map_err(|e| start_err("the ROS 2 participant")(e.to_string()))?;
    let lockstep = options
        .lockstep
        .map(|addr| Lockstep::connect(addr, CONTROL_PERIOD).map(Arc::new))
        .transpose()?;
    let run_clock = run_clock(&ctx, options.sim_time, lockstep.as_ref())?;
    let clock = run_clock.clock.clone();
    log(
        rec,
        clock.now(),
        Level::Info,
        &format!(
            "starting {} ({:?}), {} time",
            config.robot.id,
            config.robot.kind,
            match (&lockstep, options.sim_time) {
                (Some(_), _) => "simulation time in lockstep",
                (None, true) => "simulation",
                (None, false) => "system",
            }
        ),
    );

    // The recording.
    let rec = &if options.record && !options.recorder.is_recording() {
        match config
            .to_toml()
            .map_err(|e| e.to_string())
            .and_then(|toml| {
                crate::record::Recorder::create(
                    &config.recording,
                    &config.robot.id,
                    &toml,
                    clock.now(),
                )
                .map_err(|e| e.to_string())
            }) {
            Ok(r) => {
                log(
                    rec,
                    clock.now(),
                    Level::Info,
                    &format!("recording to {}", r.path().display()),
                );
                Recorder::new(Box::new(mcap_sink::McapSink::new(
                    r,
                    config.extrinsics.extrinsics(),
                )))
            }
            Err(e) => {
                log(
                    rec,
                    clock.now(),
                    Level::Warn,
                    &format!("not recording: {e}"),
                );
                rec.clone()
            }
        }
    } else {
        rec.clone()
    };

    // The camera.
    let mut node =
        ros2::node(&ctx, "gta_onboard").map_err(|e| start_err("the ROS 2 node")(e.to_string()))?;
    let capture_period = Duration::from_millis(if lockstep.is_some() { 1 } else { 5 });
    let (frames, capture) = if config.camera.backend == CameraBackend::Realsense {
        realsense_capture(config, &clock, rec, capture_period)?
    } else {
        let camera = ros2::Ros2Camera::from_config(&mut node, &config.camera)
            .map_err(|e| start_err("the camera")(e.to_string()))?;
        ros2::capture::spawn(move || camera, clock.clone(), 2, capture_period)
            .map_err(|e| start_err("the capture thread")(e.to_string()))?
    };
    if lockstep.is_some() {
        // Frames the simulator renders before DDS has matched our camera subscription are lost,
        // and which those are depends on timing. A paused simulator republishes its /clock
        // every half second: once one arrives (and a margin for the camera's topics, announced
        // with it), the first step's frame will reach us.
        drop(self::run_clock(&ctx, true, None)?);
        if config.camera.backend == CameraBackend::Ros2 {
            let cam = &config.camera;
            wait_for_discovery(
                &ctx,
                &[&cam.color_topic, &cam.depth_topic, &cam.info_topic],
                &[],
            )?;
        }
        std::thread::sleep(DISCOVERY_MARGIN);
    }
    let stepper = lockstep.map(|ls| {
        let first = ls.first_carried();
        Arc::new(Stepper {
            lockstep: ls,
            autopilot: std::sync::OnceLock::new(),
            rover: std::sync::OnceLock::new(),
            ticked: std::sync::atomic::AtomicU64::new(0),
            frames: frames.clone(),
            mapping: std::sync::OnceLock::new(),
            recorder: rec.clone(),
            last_frame: Mutex::new(first.last_frame_ns),
            last_sequence: Mutex::new(first.last_sequence),
            last_odom: Mutex::new(first.last_odom_ns),
            last_servo: Mutex::new(first.last_servo_ns),
            timing: Mutex::new(TickTiming::default()),
        })
    });

    // The flight controller, or Nav2 and the odometry.
    let mut vehicle: Box<dyn Vehicle> = match (config.robot.kind, &stepper) {
        (VehicleKind::Drone, Some(st)) => {
            let params = crate::mavlink::LinkParams {
                lockstep: true,
                ..crate::mavlink::LinkParams::default()
            };
            let drone = vehicle::Drone::connect(config, &clock, params)?;
            let ap = drone.autopilot().clone();
            let _ = st.autopilot.set(ap.clone());
            let weak = Arc::downgrade(st);
            let sleep_clock = clock.clone();
            ap.set_sleeper(Box::new(move |d| {
                let until = sleep_clock.now().ns + i64::try_from(d.as_nanos()).unwrap_or(0);
                while let Some(st) = weak.upgrade()
                    && sleep_clock.now().ns < until
                {
                    if st.tick().is_err() {
                        break;
                    }
                }
            }));
            st.tick_until(
                STARTUP_WAIT,
                "the flight controller's heartbeat and pose",
                || {
                    let t = ap.telemetry();
                    t.heartbeat.is_some() && t.pose.is_some()
                },
            )?;
            log(
                rec,
                clock.now(),
                Level::Info,
                "flight controller ready (lockstep)",
            );
            Box::new(drone)
        }
        (VehicleKind::Drone, None) => Box::new(vehicle::Drone::start(config, &clock, rec)?),
        (VehicleKind::Rover, Some(st)) => {
            let rover = vehicle::Rover::connect(config, &mut node, &clock)?;
            let _ = st.rover.set(rover.sync());
            // Before the first tick: the odometry published by a step before DDS has matched
            // our subscription would be lost, and how many steps that takes depends on timing.
            let pose_topic = match config.autopilot.pose_source {
                crate::config::RoverPoseSource::Odometry => config.autopilot.odom_topic.as_str(),
                crate::config::RoverPoseSource::Tf => gta_proto::ros::node::topics::TF,
            };
            let goal_requests = format!(
                "rq/{}/_action/send_goalRequest",
                config.autopilot.action_name.trim_matches('/')
            );
            wait_for_discovery(&ctx, &[pose_topic], &[goal_requests])?;
            std::thread::sleep(DISCOVERY_MARGIN);
            st.tick_until(STARTUP_WAIT, "odometry", || rover.has_pose())?;
            log(
                rec,
                clock.now(),
                Level::Info,
                "odometry arriving (lockstep)",
            );
            Box::new(rover)
        }
        (VehicleKind::Rover, None) => {
            Box::new(vehicle::Rover::start(config, &mut node, &clock, rec)?)
        }
    };

    // The first frame gives the intrinsics for the Hello.
    let mut first = None;
    if let Some(st) = &stepper {
        st.tick_until(STARTUP_WAIT, "a camera frame", || {
            first = frames.try_recv();
            first.is_some() || options.stop.load(Ordering::SeqCst)
        })?;
    } else {
        wait_until(STARTUP_WAIT, Duration::ZERO, || {
            first = frames.recv_timeout(Duration::from_millis(100));
            first.is_some() || options.stop.load(Ordering::SeqCst)
        });
    }
    let Some(first) = first else {
        return Err(RunError::Start {
            what: "the camera",
            message: format!(
                "no frame {} within {} s",
                if config.camera.backend == CameraBackend::Realsense {
                    "from the RealSense camera".to_owned()
                } else {
                    format!("on {}", config.camera.depth_topic)
                },
                STARTUP_WAIT.as_secs()
            ),
        });
    };
    log(
        rec,
        clock.now(),
        Level::Info,
        &format!(
            "camera {}x{} ready",
            first.intrinsics.width, first.intrinsics.height
        ),
    );

    // The map and the uplink.
    let params = config
        .mapping
        .map_params()
        .map_err(|e| RunError::Config(e.to_string()))?;
    let map: uplink::SharedMap = Arc::new(RwLock::new(VoxelMap::new(params)));
    let up_config =
        UplinkConfig::from_server_config(&config.server, hello(config, &first.intrinsics))
            .map_err(|e| RunError::Config(e.to_string()))?;
    // In lockstep the link to the server keeps the system clock: it is a real link, and the
    // simulation stands still while the robot waits for the server (its byte budget and state
    // period would stand still with it).
    let link_clock: Arc<dyn Clock> = if stepper.is_some() {
        Arc::new(SystemClock::new())
    } else {
        clock.clone()
    };
    let (up, mut commands) = uplink::start(up_config, map.clone(), link_clock)
        .map_err(|e| start_err("the uplink")(e.to_string()))?;
    let up = Arc::new(up);

    // Mapping.
    let scan = Arc::new(Mutex::new(mapping::ScanShared::default()));
    let mapper = mapping::spawn(mapping::MappingSetup {
        config: config.clone(),
        frames: frames.clone(),
        first: Some(first),
        map: map.clone(),
        pose: vehicle.pose_lookup(),
        servo: vehicle.servo_lookup(),
        uplink: up.clone(),
        scan: scan.clone(),
        recorder: rec.clone(),
        clock: clock.clone(),
    })
    .map_err(|e| start_err("the mapping thread")(e.to_string()))?;
    if let Some(st) = &stepper {
        let _ = st.mapping.set(mapper.stats_handle());
        // Until a frame is in the map (the pose after it comes with a later step, and the first
        // frames can be older than the first pose), so that the robot connects with a map as it
        // would on hardware.
        st.tick_until(STARTUP_WAIT, "frame integrated into the map", || {
            mapper.stats().integrated > 0
        })?;
    }

    // Control.
    let mut rt = Runtime::new(config);
    let mut refusal_logged = false;
    let mut last_status = clock.now();
    let mut camera_rate = RateMeter::new(clock.now());
    // systemd (Type=notify, WatchdogSec=): ready once the loop runs, alive once a second
    let notifier = crate::notify::Notifier::from_env();
    let _ = notifier.ready();
    let mut last_watchdog = clock.now();
    let mut last_watchdog_wall = wall_now();
    let mut last_status_wall = wall_now();
    // Lockstep: whether the last tick left the robot with nothing to do (then nothing moves,
    // and the loop waits for a command without ticking).
    let mut idle = false;
    let result = loop {
        let now = clock.now();
        let watchdog_due = if stepper.is_some() {
            last_watchdog_wall.elapsed() >= Duration::from_secs(1)
        } else {
            gta_proto::clock::duration_between(last_watchdog, now) >= Duration::from_secs(1)
        };
        if watchdog_due {
            let _ = notifier.watchdog();
            last_watchdog = now;
            last_watchdog_wall = wall_now();
        }
        vehicle.poll(now, &mut rt, rec);
        let pose = vehicle.pose();
        let mut commanded = false;
        while let Ok(cmd) = commands.try_recv() {
            rec.with(|s| s.command(now, &cmd));
            let m = map.read().unwrap_or_else(PoisonError::into_inner);
            rt.command(now, &cmd, pose.as_ref(), &m);
            commanded = true;
        }
        if idle && !commanded && !options.stop.load(Ordering::SeqCst) {
            std::thread::sleep(CONTROL_PERIOD);
            continue;
        }
        let stats = mapper.stats();
        let camera = frames.stats();
        let vin = VehicleInputs {
            link_connected: up.stats().connected,
            last_frame: stats.last_frame,
            map_version: stats.map_version,
            integration_rate_hz: stats.rate_hz,
            frames_dropped: stats.dropped + camera.dropped(),
            camera_rate_hz: camera_rate.update(now, camera.delivered),
            camera_reconnects: camera.reconnects,
            ..vehicle.inputs(now, &rt)
        };
        if let (Some(p), Some(received)) = (vin.pose.as_ref(), vin.safety.last_pose) {
            rec.with(|s| s.pose(received, p));
        }
        let fx = {
            let m = map.read().unwrap_or_else(PoisonError::into_inner);
            rt.tick(now, &vin, &m)
        };
        vehicle.apply(now, &fx, &mut rt, rec);
        publish(&up, rec, now, fx, &mut rt);
        {
            let mut s = scan.lock().unwrap_or_else(PoisonError::into_inner);
            if let Some((id, index)) = s.taken.take() {
                rt.scan_view_taken(id, index);
            }
            s.want = rt.scan_want();
        }
        if now.ns - last_status.ns >= STATUS_PERIOD_NS {
            last_status = now;
            let u = up.stats();
            log(
                rec,
                now,
                Level::Info,
                &format!(
                    "status: {:?}, camera {:.0} Hz ({} reopened), {} frames integrated ({:.0} Hz), {} dropped, map v{}, {} keyframes; uplink {} sessions, {} deltas, {} B, {} keyframes dropped",
                    rt.phase(),
                    vin.camera_rate_hz,
                    vin.camera_reconnects,
                    stats.integrated,
                    stats.rate_hz,
                    vin.frames_dropped,
                    stats.map_version,
                    stats.keyframes,
                    u.sessions,
                    u.deltas_sent,
                    u.bytes_sent,
                    u.keyframes_dropped
                ),
            );
            if let Some(st) = &stepper {
                let t =
                    std::mem::take(&mut *st.timing.lock().unwrap_or_else(PoisonError::into_inner));
                log(
                    rec,
                    now,
                    Level::Info,
                    &format!(
                        "lockstep: {t}; {:.1} s of wall time since the last status",
                        last_status_wall.elapsed().as_secs_f64()
                    ),
                );
            }
            last_status_wall = wall_now();
        }
        if up.is_finished() && !refusal_logged {
            refusal_logged = true;
            log(
                rec,
                now,
                Level::Error,
                &format!(
                    "the uplink ended: {}",
                    up.stats().last_error.unwrap_or_default()
                ),
            );
        }

        if options.stop.load(Ordering::SeqCst) {
            log(rec, now, Level::Info, "stopping");
            release_lockstep(stepper.as_deref(), rec, &clock);
            vehicle.shutdown(&rt, rec, &clock);
            break Ok(());
        }
        if let Some(err) = vehicle.lost(now, rec) {
            break Err(err);
        }
        // No `/clock` any more: the simulator is gone (its flight controller with it, and every
        // wait on the clock would never end). A paused one republishes its frozen time.
        if let Some(silent) = run_clock.silent_for()
            && silent >= CLOCK_STOPPED_AFTER
        {
            let err = RunError::ClockStopped {
                wall_s: silent.as_secs_f64(),
            };
            log(rec, now, Level::Error, &err.to_string());
            break Err(err);
        }
        match &stepper {
            Some(st) if lockstep_busy(&rt) => {
                idle = false;
                match st.tick() {
                    Ok(carried) => st.vehicle_take_in(vehicle.as_mut(), &carried),
                    Err(e) => {
                        log(rec, now, Level::Error, &e.to_string());
                        break Err(e.into());
                    }
                }
            }
            Some(_) => {
                if !idle {
                    log(
                        rec,
                        now,
                        Level::Info,
                        &format!(
                            "lockstep: nothing to do ({:?}, action {:?}); the world waits",
                            rt.phase(),
                            rt.action()
                        ),
                    );
                }
                idle = true;
                std::thread::sleep(CONTROL_PERIOD);
            }
            None => std::thread::sleep(CONTROL_PERIOD),
        }
    };
    let alerts = rt.take_alerts();
    for a in &alerts {
        up.push_alert(a.clone());
    }
    // Give the uplink a moment to send the last alerts and state.
    std::thread::sleep(Duration::from_millis(300));
    mapper.stop();
    drop(capture);
    {
        let m = map.read().unwrap_or_else(PoisonError::into_inner);
        let mut finished = None;
        rec.with(|r| finished = Some(r.finish(clock.now(), &m)));
        match finished {
            Some(Ok(text)) if !text.is_empty() => {
                log(
                    rec,
                    clock.now(),
                    Level::Info,
                    &format!("recording finished: {text}"),
                );
            }
            Some(Err(e)) => log(rec, clock.now(), Level::Error, &format!("recording: {e}")),
            _ => {}
        }
    }
    rec.close();
    if let Ok(up) = Arc::try_unwrap(up) {
        let _ = up.stop();
    }
    drop(vehicle);
    drop(node);
    drop(run_clock);
    result
}

fn publish(
    up: &uplink::UplinkHandle,
    rec: &Recorder,
    now: Timestamp,
    fx: Effects,
    rt: &mut Runtime,
) {
    let _ = rt;
    for a in fx.acks {
        let text = if a.accepted {
            format!("command {} accepted", a.command_id)
        } else {
            format!("command {} refused: {}", a.command_id, a.reason_text)
        };
        log(rec, now, Level::Info, &text);
        rec.with(|s| s.ack(now, &a));
        up.push_ack(a);
    }
    for a in fx.alerts {
        let level = if a.severity >= i32::from(AlertSeverity::Error) {
            Level::Error
        } else if a.severity >= i32::from(AlertSeverity::Warn) {
            Level::Warn
        } else {
            Level::Info
        };
        let kind = AlertKind::try_from(a.kind).unwrap_or(AlertKind::Unspecified);
        log(rec, now, level, &format!("alert {kind:?}: {}", a.text));
        rec.with(|s| s.alert(&a));
        up.push_alert(a);
    }
    if let Some(s) = fx.state {
        rec.with(|r| r.state(now, &s));
        up.set_state(s);
    }
    if let Some(g) = fx.topo {
        rec.with(|r| r.graph(now, &g));
        up.set_topo(g);
    }
}

/// Lockstep: whether the robot has something to do that takes simulated time (an action
/// running, or held by the safety supervisor; a takeoff or a landing). Otherwise the world
/// waits for its next command. An action the supervisor holds ticks: what holds it (a lost
/// link, a stale sensor, an obstacle) clears or escalates on simulated time, and would never do
/// either in a world that stood still. One the server holds waits for the server, as the world
/// does while it thinks.
fn lockstep_busy(rt: &Runtime) -> bool {
    matches!(rt.phase(), Phase::TakingOff | Phase::Landing)
        || match rt.action() {
            Some((_, wire::ActionStatus::Running)) => true,
            Some((_, wire::ActionStatus::Held)) => rt.safety_held(),
            _ => false,
        }
}

/// Lockstep at shutdown: the simulator runs free again, so that a landing goes on.
fn release_lockstep(stepper: Option<&Stepper>, rec: &Recorder, clock: &Arc<dyn Clock>) {
    if let Some(st) = stepper
        && let Err(e) = st.lockstep.release()
    {
        log(rec, clock.now(), Level::Warn, &format!("lockstep: {e}"));
    }
}

/// `new` when it differs from what `last` holds (which then holds it).
fn changed<T: Copy + PartialEq>(last: &Mutex<Option<T>>, new: Option<T>) -> Option<T> {
    let mut last = last.lock().unwrap_or_else(PoisonError::into_inner);
    let new = new.filter(|v| *last != Some(*v))?;
    *last = Some(new);
    Some(new)
}

/// Lockstep: how long after the simulator's writers of a topic are discovered our readers are
/// taken to be matched to them too (wall time).
const DISCOVERY_MARGIN: Duration = Duration::from_millis(1500);

/// Lockstep: waits (wall time, up to [`STARTUP_WAIT`]) until DDS has discovered a writer of each
/// of the ROS 2 topics `topics` and a reader of each of the DDS topics `readers` (a service's
/// `rq/…Request`), so that what the first steps publish, and our first requests, reach the
/// other side whatever the load.
fn wait_for_discovery(
    ctx: &ros2_client::Context,
    topics: &[&str],
    readers: &[String],
) -> Result<(), RunError> {
    let dp = ctx.domain_participant();
    let writers: Vec<String> = topics
        .iter()
        .map(|t| format!("rt/{}", t.trim_start_matches('/')))
        .collect();
    let missing = || -> Vec<String> {
        let found_w: Vec<String> = dp
            .discovered_writers()
            .iter()
            .map(|w| w.publication_topic_data.topic_name.clone())
            .collect();
        let found_r: Vec<String> = dp
            .discovered_readers()
            .iter()
            .map(|r| r.subscription_topic_data.topic_name.clone())
            .collect();
        writers
            .iter()
            .filter(|w| !found_w.contains(w))
            .chain(readers.iter().filter(|r| !found_r.contains(r)))
            .cloned()
            .collect()
    };
    if wait_until(STARTUP_WAIT, Duration::from_millis(10), || {
        missing().is_empty()
    }) {
        Ok(())
    } else {
        Err(RunError::Start {
            what: "DDS discovery",
            message: format!(
                "nothing discovered on {:?} within {} s",
                missing(),
                STARTUP_WAIT.as_secs()
            ),
        })
    }
}

/// At most this long (wall time) a lockstep tick waits to take in what the simulator sent.
const TAKE_IN_WAIT: Duration = Duration::from_secs(2);

/// The robot's side of the lockstep ([`crate::lockstep`]): each tick sends what is due to the
/// flight controller, steps the simulator, and waits until the robot has taken in what the steps
/// produced: the flight controller's messages read (a rover: its odometry and servo state, and
/// after the tick, in the control loop, Nav2's answers), and every camera frame that has its
/// pose integrated into the map.
struct Stepper {
    lockstep: Arc<Lockstep>,
    autopilot: std::sync::OnceLock<Arc<crate::mavlink::MavlinkAutopilot>>,
    rover: std::sync::OnceLock<vehicle::RoverSync>,
    /// The rover's ROS 2 requests the last tick said it had sent.
    ticked: std::sync::atomic::AtomicU64,
    frames: ros2::capture::FrameReceiver,
    mapping: std::sync::OnceLock<Arc<Mutex<mapping::MappingStats>>>,
    recorder: Recorder,
    /// The stamp of the last frame a tick rendered.
    last_frame: Mutex<Option<i64>>,
    /// The flight controller's last sequence number a tick reported.
    last_sequence: Mutex<Option<u8>>,
    /// The stamps of the rover's last odometry and servo state a tick reported.
    last_odom: Mutex<Option<i64>>,
    last_servo: Mutex<Option<i64>>,
    /// Where the wall time of the ticks went.
    timing: Mutex<TickTiming>,
}

/// Where the wall time of the lockstep ticks went (for the status line).
#[derive(Debug, Default, Clone, Copy)]
struct TickTiming {
    ticks: u64,
    /// Asking the simulator and its steps.
    stepping: Duration,
    /// Waiting for the flight controller's messages (a rover's odometry), the camera frame, the
    /// mapping, Nav2's answers.
    waits: [Duration; 4],
}

impl std::fmt::Display for TickTiming {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let n = self.ticks.max(1) as f64;
        let ms = |d: Duration| d.as_secs_f64() * 1e3 / n;
        write!(
            f,
            "{} ticks, per tick {:.1} ms stepping, {:.1} ms for the autopilot's state, {:.1} ms for the frame, {:.1} ms for the mapping, {:.1} ms for Nav2",
            self.ticks,
            ms(self.stepping),
            ms(self.waits[0]),
            ms(self.waits[1]),
            ms(self.waits[2]),
            ms(self.waits[3])
        )
    }
}

impl Stepper {
    /// One tick of simulated time; returns the simulator's account of it.
    fn tick(&self) -> Result<Carried, crate::lockstep::LockstepError> {
        let ap = self.autopilot.get();
        if let Some(ap) = ap {
            ap.pump();
        }
        let requests = self.rover.get().map(vehicle::RoverSync::requests);
        if let Some(r) = requests {
            self.ticked.store(r, std::sync::atomic::Ordering::SeqCst);
        }
        let t0 = wall_now();
        let carried = self
            .lockstep
            .tick(ap.and_then(|a| a.last_sent_sequence()), requests)?;
        let stepped = t0.elapsed();
        let deadline = wall_now() + TAKE_IN_WAIT;
        let mut missing = None;
        let mut waited = [Duration::ZERO; 4];
        let mut wait = |i: usize, what: &'static str, done: &mut dyn FnMut() -> bool| {
            let start = wall_now();
            while !done() {
                if wall_now() >= deadline {
                    missing.get_or_insert(what);
                    break;
                }
                std::thread::sleep(Duration::from_micros(200));
            }
            waited[i] += start.elapsed();
        };
        // The flight controller's messages are waited for when it sent any in this tick (what it
        // sent before we listened is lost for good).
        if let (Some(ap), Some(seq)) = (ap, changed(&self.last_sequence, carried.last_sequence)) {
            wait(0, "the flight controller's messages", &mut || {
                ap.last_fc_sequence() == Some(seq)
            });
        }
        if let Some(rover) = self.rover.get() {
            let odom = changed(&self.last_odom, carried.last_odom_ns);
            let servo = changed(&self.last_servo, carried.last_servo_ns);
            wait(0, "the odometry and servo state", &mut || {
                rover.has_state(odom, servo)
            });
        }
        // A frame is waited for once: the tick that rendered it.
        if let Some(frame_ns) = changed(&self.last_frame, carried.last_frame_ns) {
            wait(1, "the camera frame", &mut || {
                self.frames.last_queued().is_some_and(|t| t.ns >= frame_ns)
            });
        }
        // The mapping, every tick (not only one that rendered a frame): a frame waiting for the
        // pose or servo angle after it is integrated once this tick's states bring them, and
        // what the control loop decides next (a scan view taken, the map a decision sees) must
        // not depend on whether the mapping thread got there first.
        let frame_ns = *self
            .last_frame
            .lock()
            .unwrap_or_else(PoisonError::into_inner);
        if let Some(frame_ns) = frame_ns {
            let since = self.mapping_lookups();
            wait(2, "the mapping", &mut || {
                self.mapping_caught_up(frame_ns, since)
            });
        }
        {
            let mut t = self.timing.lock().unwrap_or_else(PoisonError::into_inner);
            t.ticks += 1;
            t.stepping += stepped;
            for (total, w) in t.waits.iter_mut().zip(waited) {
                *total += w;
            }
        }
        if let Some(what) = missing {
            self.warn_missing(what);
        }
        Ok(carried)
    }

    fn warn_missing(&self, what: &str) {
        log(
            &self.recorder,
            self.lockstep.now(),
            Level::Warn,
            &format!(
                "lockstep: {what} did not arrive within {} s of wall time; going on without",
                TAKE_IN_WAIT.as_secs()
            ),
        );
    }

    /// After a tick, in the control loop: waits (wall time, at most [`TAKE_IN_WAIT`]) until
    /// `vehicle` has taken in what its autopilot sent during the tick (a rover's Nav2 answers).
    fn vehicle_take_in(&self, vehicle: &mut dyn Vehicle, carried: &Carried) {
        let ticked = self.ticked.load(std::sync::atomic::Ordering::SeqCst);
        let start = wall_now();
        let deadline = start + TAKE_IN_WAIT;
        let mut complete = vehicle.lockstep_take_in(self.lockstep.now(), carried, ticked);
        while !complete && wall_now() < deadline {
            std::thread::sleep(Duration::from_micros(200));
            complete = vehicle.lockstep_take_in(self.lockstep.now(), carried, ticked);
        }
        self.timing
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .waits[3] += start.elapsed();
        if !complete {
            self.warn_missing("Nav2's answer");
        }
    }

    /// The mapping thread's pose lookups so far ([`mapping::MappingStats::lookups`]).
    fn mapping_lookups(&self) -> u64 {
        self.mapping.get().map_or(0, |stats| {
            stats.lock().unwrap_or_else(PoisonError::into_inner).lookups
        })
    }

    /// Whether the mapping is done with every frame up to `frame_ns` that it can integrate: all
    /// of them, but for one still waiting for a pose (a rover: or a servo angle) newer than
    /// itself that the simulator has not sent yet (it comes with the next tick), known once two
    /// lookups have ended since `since` (the count taken after the tick's poses were taken in:
    /// the second of them began after that). True before the mapping runs.
    fn mapping_caught_up(&self, frame_ns: i64, since: u64) -> bool {
        let Some(stats) = self.mapping.get() else {
            return true;
        };
        let s = *stats.lock().unwrap_or_else(PoisonError::into_inner);
        s.last_processed.is_some_and(|t| t.ns >= frame_ns)
            || (s.waiting_for_pose.is_some() && s.lookups >= since + 2)
    }

    /// Waits (wall time, at most [`TAKE_IN_WAIT`]) until the mapping has caught up with the
    /// frames the robot has: what a decision looks at must not depend on thread timing.
    fn settle(&self) {
        let Some(frame_ns) = *self
            .last_frame
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
        else {
            return;
        };
        let until = wall_now() + TAKE_IN_WAIT;
        let since = self.mapping_lookups();
        while !self.mapping_caught_up(frame_ns, since) && wall_now() < until {
            std::thread::sleep(Duration::from_micros(200));
        }
    }

    /// Ticks until `done`, at most `limit` of wall time.
    fn tick_until(
        &self,
        limit: Duration,
        what: &'static str,
        mut done: impl FnMut() -> bool,
    ) -> Result<(), RunError> {
        let until = wall_now() + limit;
        loop {
            self.settle();
            if done() {
                return Ok(());
            }
            if wall_now() >= until {
                return Err(RunError::Start {
                    what: "the lockstep",
                    message: format!("no {what} within {} s", limit.as_secs()),
                });
            }
            self.tick()?;
        }
    }
}
