//! The drone's autopilot backend: a flight controller over `MAVLink` 2 (PX4 or ArduPilot).
//!
//! [`MavlinkAutopilot::connect`] opens the link from the config (`udpin:`, `udpout:`, `tcpout:`,
//! `serial:DEVICE:BAUD`) and starts two threads:
//! - the reader decodes every message and keeps the latest state ([`Telemetry`]): `HEARTBEAT`
//!   (mode, armed, system status, its age), `LOCAL_POSITION_NED` + `ATTITUDE_QUATERNION` or
//!   `ODOMETRY` as a stamped world pose (z-up, FLU body; [`crate::pose`]) pushed into a
//!   [`PoseBuffer`], `EXTENDED_SYS_STATE` (landed state), `SYS_STATUS` (battery), `STATUSTEXT`
//!   (logged to stderr and kept), `COMMAND_ACK`s;
//! - the sender sends our `HEARTBEAT` (`MAV_TYPE_ONBOARD_CONTROLLER`) at 1 Hz, streams the
//!   current position setpoint (`SET_POSITION_TARGET_LOCAL_NED`) at [`SETPOINT_RATE_HZ`] while
//!   one is set, and requests the message intervals it needs (`MAV_CMD_SET_MESSAGE_INTERVAL`)
//!   when the flight controller first appears and again whenever the pose stream stays silent.
//!
//! Received data is stamped with the onboard [`Clock`] when it arrives; the flight controller's
//! `time_boot_ms` is kept alongside. Link errors are counted and show up as a growing heartbeat
//! age (the safety supervisor's input), never as panics.
//!
//! Commands ([`MavlinkAutopilot::command`]) are `COMMAND_LONG`s that wait for their
//! `COMMAND_ACK` (resent up to three times within the timeout); anything but `ACCEPTED` is an
//! [`Error`] naming the command, the result and the flight controller's `STATUSTEXT` reason.
//! The flight actions per firmware flavor are in [`MavlinkAutopilot::take_off`],
//! [`MavlinkAutopilot::land`], [`MavlinkAutopilot::disarm`] and the setpoint stream.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicU8, AtomicU32, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard, PoisonError};
use std::thread::JoinHandle;
use std::time::Duration;

use ::mavlink::dialects::common::{
    ATTITUDE_QUATERNION_DATA, COMMAND_LONG_DATA, EXTENDED_SYS_STATE_DATA, HEARTBEAT_DATA,
    LOCAL_POSITION_NED_DATA, MavAutopilot, MavCmd, MavFrame, MavLandedState, MavMessage,
    MavModeFlag, MavResult, MavSeverity, MavState, MavType, PositionTargetTypemask,
    SET_POSITION_TARGET_LOCAL_NED_DATA, SYS_STATUS_DATA,
};
use ::mavlink::{MavConnection, MavHeader, MessageData as _};
use gta_proto::wire::Timestamp;
use nalgebra::{Isometry3, UnitQuaternion, Vector3};
use thiserror::Error;

use crate::config::{Autopilot, MavlinkFlavor, MavlinkLink};
use crate::hal::Clock;
use crate::pose::{self, PoseBuffer};

/// How often the setpoint stream sends (PX4 wants ≥ 10 Hz before and during OFFBOARD).
pub const SETPOINT_RATE_HZ: f64 = 20.0;
/// `COMPONENT_ARM_DISARM` param2 that forces a disarm in the air (emergency stop).
pub const FORCE_DISARM_MAGIC: f32 = 21196.0;
/// How many status texts are kept.
const TEXTS_KEPT: usize = 64;
/// How many acks are kept.
const ACKS_KEPT: usize = 64;

/// The streams requested, with their rates (Hz).
const STREAMS: [(u32, f64); 4] = [
    (LOCAL_POSITION_NED_DATA::ID, 30.0),
    (ATTITUDE_QUATERNION_DATA::ID, 50.0),
    (EXTENDED_SYS_STATE_DATA::ID, 5.0),
    (SYS_STATUS_DATA::ID, 1.0),
];

/// Errors of the `MAVLink` backend.
#[derive(Debug, Error)]
pub enum Error {
    /// The config's URL is not a link.
    #[error("autopilot.url: {0}")]
    BadUrl(String),
    /// The link could not be opened.
    #[error("cannot open MAVLink link {url}: {source}")]
    Connect {
        /// The link.
        url: String,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// A message could not be sent.
    #[error("cannot send {what} to the flight controller: {message}")]
    Send {
        /// What.
        what: &'static str,
        /// Why.
        message: String,
    },
    /// The flight controller answered a command with something other than `ACCEPTED`.
    #[error("the flight controller refused {command:?}: {result:?}{}", reason.as_ref().map(|r| format!(" ({r})")).unwrap_or_default())]
    Refused {
        /// The command.
        command: MavCmd,
        /// Its result.
        result: MavResult,
        /// The flight controller's explanation (`STATUSTEXT` after the ack), if any.
        reason: Option<String>,
    },
    /// No `COMMAND_ACK` within the timeout.
    #[error("no COMMAND_ACK for {command:?} within {timeout_s:.1} s")]
    Timeout {
        /// The command.
        command: MavCmd,
        /// The timeout.
        timeout_s: f64,
    },
    /// Waiting for a state the flight controller did not reach.
    #[error("the flight controller did not {what} within {timeout_s:.1} s")]
    NotReached {
        /// What was awaited.
        what: &'static str,
        /// The timeout.
        timeout_s: f64,
    },
}

/// The flight modes we use, decoded from the `HEARTBEAT`'s custom mode per flavor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FlightMode {
    /// PX4 OFFBOARD.
    Offboard,
    /// ArduPilot GUIDED.
    Guided,
    /// PX4 AUTO.LOITER, ArduPilot LOITER/BRAKE: hovering in place.
    Hold,
    /// PX4 AUTO.TAKEOFF.
    Takeoff,
    /// PX4 AUTO.LAND, ArduPilot LAND.
    Land,
    /// Anything else (the raw custom mode).
    Other(u32),
}

/// PX4 `custom_mode` of a main and sub mode.
const fn px4_mode(main: u8, sub: u8) -> u32 {
    ((main as u32) << 16) | ((sub as u32) << 24)
}

impl FlightMode {
    /// The mode of a heartbeat's custom mode.
    pub fn decode(flavor: MavlinkFlavor, custom_mode: u32) -> Self {
        match flavor {
            MavlinkFlavor::Px4 => {
                let main = ((custom_mode >> 16) & 0xff) as u8;
                let sub = ((custom_mode >> 24) & 0xff) as u8;
                match (main, sub) {
                    (6, _) => Self::Offboard,
                    (4, 3) => Self::Hold,
                    (4, 2) => Self::Takeoff,
                    (4, 6) => Self::Land,
                    _ => Self::Other(custom_mode),
                }
            }
            MavlinkFlavor::Ardupilot => match custom_mode {
                4 => Self::Guided,
                5 | 17 => Self::Hold,
                9 => Self::Land,
                n => Self::Other(n),
            },
        }
    }

    /// `MAV_CMD_DO_SET_MODE` params 1–3 for this mode, or `None` where the flavor has no such
    /// mode.
    pub fn set_mode_params(self, flavor: MavlinkFlavor) -> Option<[f32; 3]> {
        let custom = f32::from(MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits());
        match (flavor, self) {
            (MavlinkFlavor::Px4, Self::Offboard) => Some([custom, 6.0, 0.0]),
            (MavlinkFlavor::Px4, Self::Hold) => Some([custom, 4.0, 3.0]),
            (MavlinkFlavor::Px4, Self::Takeoff) => Some([custom, 4.0, 2.0]),
            (MavlinkFlavor::Px4, Self::Land) => Some([custom, 4.0, 6.0]),
            (MavlinkFlavor::Ardupilot, Self::Guided) => Some([custom, 4.0, 0.0]),
            (MavlinkFlavor::Ardupilot, Self::Hold) => Some([custom, 5.0, 0.0]),
            (MavlinkFlavor::Ardupilot, Self::Land) => Some([custom, 9.0, 0.0]),
            _ => None,
        }
    }

    /// The custom mode of a known mode (for tests and logs).
    pub fn px4_custom_mode(self) -> Option<u32> {
        match self {
            Self::Offboard => Some(px4_mode(6, 0)),
            Self::Hold => Some(px4_mode(4, 3)),
            Self::Takeoff => Some(px4_mode(4, 2)),
            Self::Land => Some(px4_mode(4, 6)),
            Self::Guided | Self::Other(_) => None,
        }
    }
}

/// The flight controller's latest heartbeat.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Heartbeat {
    /// When it arrived (onboard clock).
    pub received: Timestamp,
    /// The firmware it announces.
    pub autopilot: MavAutopilot,
    /// The mode.
    pub mode: FlightMode,
    /// The raw custom mode.
    pub custom_mode: u32,
    /// Whether the motors are armed.
    pub armed: bool,
    /// `MAV_STATE_*`.
    pub system_status: MavState,
}

/// Whether the vehicle is on the ground (`EXTENDED_SYS_STATE`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Landed {
    /// Not reported.
    Undefined,
    /// On the ground.
    OnGround,
    /// Flying.
    InAir,
    /// Taking off.
    Takeoff,
    /// Landing.
    Landing,
}

/// A pose from the flight controller.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FcPose {
    /// When it arrived (onboard clock).
    pub received: Timestamp,
    /// The flight controller's `time_boot_ms`.
    pub time_boot_ms: u32,
    /// `world_from_body` (z-up world, FLU body; origin: the local NED origin).
    pub world_from_body: Isometry3<f64>,
    /// Velocity in the world frame, m/s (`None` from ODOMETRY, whose velocity is in the body).
    pub velocity_mps: Option<Vector3<f64>>,
}

/// A `STATUSTEXT`.
#[derive(Debug, Clone, PartialEq)]
pub struct StatusText {
    /// When it arrived.
    pub received: Timestamp,
    /// Its severity.
    pub severity: MavSeverity,
    /// The text.
    pub text: String,
}

/// A `COMMAND_ACK`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ack {
    /// When it arrived.
    pub received: Timestamp,
    /// The command.
    pub command: MavCmd,
    /// The result.
    pub result: MavResult,
}

/// Everything the reader keeps.
#[derive(Debug, Clone)]
pub struct Telemetry {
    /// The latest heartbeat of the flight controller.
    pub heartbeat: Option<Heartbeat>,
    /// The latest pose.
    pub pose: Option<FcPose>,
    /// The landed state.
    pub landed: Landed,
    /// Battery charge, percent (`SYS_STATUS`).
    pub battery_percent: Option<f32>,
    /// Battery voltage, volts.
    pub battery_voltage_v: Option<f32>,
    /// Recent status texts, oldest first.
    pub texts: VecDeque<StatusText>,
    /// Recent acks, oldest first.
    pub acks: VecDeque<Ack>,
    /// The last message of any kind from the flight controller.
    pub last_message: Option<Timestamp>,
    /// Messages received.
    pub messages: u64,
    /// Receive errors (bad frames, I/O errors).
    pub link_errors: u64,
    /// Latest attitude (`ned_from_frd`) with its `time_boot_ms`, waiting for a position.
    attitude: Option<(u32, UnitQuaternion<f64>)>,
    /// The flight controller's system and component ids.
    target: Option<(u8, u8)>,
}

impl Telemetry {
    fn new() -> Self {
        Self {
            heartbeat: None,
            pose: None,
            landed: Landed::Undefined,
            battery_percent: None,
            battery_voltage_v: None,
            texts: VecDeque::new(),
            acks: VecDeque::new(),
            last_message: None,
            messages: 0,
            link_errors: 0,
            attitude: None,
            target: None,
        }
    }

    /// Whether the flight controller reports armed.
    pub fn armed(&self) -> bool {
        self.heartbeat.is_some_and(|h| h.armed)
    }

    /// The flight controller's mode.
    pub fn mode(&self) -> Option<FlightMode> {
        self.heartbeat.map(|h| h.mode)
    }
}

/// A position setpoint in the world frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Setpoint {
    /// Position, world metres.
    pub position_m: [f64; 3],
    /// Heading, world radians (counter-clockwise from x); `None`: keep.
    pub yaw_rad: Option<f64>,
}

/// Timing of the link.
#[derive(Debug, Clone, PartialEq)]
pub struct LinkParams {
    /// How long a command waits for its ack.
    pub ack_timeout: Duration,
    /// Pose silence after which the streams are requested again.
    pub stream_silence: Duration,
    /// Lockstep with a simulator ([`crate::lockstep`]): no sender thread (the caller sends what
    /// is due with [`MavlinkAutopilot::pump`] before each tick), and poses are stamped with the
    /// flight controller's boot time, which in a simulator is the simulation clock the robot
    /// runs on (their arrival time is whenever the reader thread got to them).
    pub lockstep: bool,
}

impl Default for LinkParams {
    fn default() -> Self {
        Self {
            ack_timeout: Duration::from_secs(3),
            stream_silence: Duration::from_secs(1),
            lockstep: false,
        }
    }
}

struct Shared {
    telemetry: Mutex<Telemetry>,
    changed: Condvar,
    poses: Mutex<PoseBuffer>,
    setpoint: Mutex<Option<Setpoint>>,
    stop: AtomicBool,
    sequence: AtomicU8,
    /// Messages sent (headers made), for the lockstep.
    sent: AtomicU64,
    /// The flight controller's last sequence number + 1 (0: nothing yet), for the lockstep.
    fc_sequence: AtomicU32,
    /// Poses go into the buffer at the flight controller's time (lockstep), not on arrival.
    fc_time: bool,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

type Connection = dyn MavConnection<MavMessage> + Send + Sync;

/// A flight controller over `MAVLink`.
pub struct MavlinkAutopilot {
    conn: Arc<Connection>,
    shared: Arc<Shared>,
    clock: Arc<dyn Clock>,
    flavor: MavlinkFlavor,
    system_id: u8,
    component_id: u8,
    params: LinkParams,
    threads: Vec<JoinHandle<()>>,
    /// The sender's schedule, when the caller pumps it (lockstep).
    pumped: Mutex<Sender>,
    /// How a wait on simulated time passes in lockstep (ticks); `None`: sleep.
    sleeper: std::sync::OnceLock<Box<dyn Fn(Duration) + Send + Sync>>,
}

fn ns(d: Duration) -> i64 {
    i64::try_from(d.as_nanos()).unwrap_or(i64::MAX)
}

fn since_s(now: Timestamp, then: Timestamp) -> f64 {
    (now.ns - then.ns) as f64 * 1e-9
}

fn header(shared: &Shared, system_id: u8, component_id: u8) -> MavHeader {
    MavHeader {
        system_id: u32::from(system_id),
        component_id,
        sequence: shared.sequence.fetch_add(1, Ordering::Relaxed),
    }
}

impl MavlinkAutopilot {
    /// Opens the link of `config` and starts the reader and sender threads.
    pub fn connect(
        config: &Autopilot,
        clock: Arc<dyn Clock>,
        params: LinkParams,
    ) -> Result<Self, Error> {
        let link = MavlinkLink::parse(&config.url).map_err(Error::BadUrl)?;
        let url = link.to_mavlink_address();
        let conn = ::mavlink::connect::<MavMessage>(&url)
            .map_err(|source| Error::Connect { url, source })?;
        let conn: Arc<Connection> = Arc::new(conn);
        let shared = Arc::new(Shared {
            telemetry: Mutex::new(Telemetry::new()),
            changed: Condvar::new(),
            poses: Mutex::new(PoseBuffer::default()),
            setpoint: Mutex::new(None),
            stop: AtomicBool::new(false),
            sequence: AtomicU8::new(0),
            sent: AtomicU64::new(0),
            fc_sequence: AtomicU32::new(0),
            fc_time: params.lockstep,
        });
        let start = clock.now();
        let mut me = Self {
            conn,
            shared,
            clock,
            flavor: config.flavor,
            system_id: config.system_id,
            component_id: config.component_id,
            params,
            threads: Vec::new(),
            pumped: Mutex::new(Sender::new(start)),
            sleeper: std::sync::OnceLock::new(),
        };
        let reader = {
            let (conn, shared, clock) = (me.conn.clone(), me.shared.clone(), me.clock.clone());
            let flavor = me.flavor;
            std::thread::Builder::new()
                .name("mavlink-rx".into())
                .spawn(move || read_loop(&*conn, &shared, &*clock, flavor))
        };
        let sender = (!me.params.lockstep).then(|| {
            let (conn, shared, clock) = (me.conn.clone(), me.shared.clone(), me.clock.clone());
            let ids = (me.system_id, me.component_id);
            let silence = me.params.stream_silence;
            std::thread::Builder::new()
                .name("mavlink-tx".into())
                .spawn(move || send_loop(&*conn, &shared, &*clock, ids, silence))
        });
        for t in std::iter::once(reader).chain(sender) {
            me.threads.push(t.map_err(|source| Error::Connect {
                url: config.url.clone(),
                source,
            })?);
        }
        Ok(me)
    }

    /// The firmware flavor.
    pub fn flavor(&self) -> MavlinkFlavor {
        self.flavor
    }

    /// Lockstep: sends what the sender thread would have sent by now (heartbeat, the setpoint
    /// stream, stream requests), on the caller's thread.
    pub fn pump(&self) {
        let now = self.clock.now();
        lock(&self.pumped).pump(
            &*self.conn,
            &self.shared,
            now,
            (self.system_id, self.component_id),
            self.params.stream_silence,
        );
    }

    /// The sequence number of our last message to the flight controller (`None`: none yet).
    pub fn last_sent_sequence(&self) -> Option<u8> {
        let sent = self.shared.sent.load(Ordering::SeqCst);
        sent.checked_sub(1).map(|s| (s % 256) as u8)
    }

    /// The sequence number of the flight controller's last message read (and handled).
    pub fn last_fc_sequence(&self) -> Option<u8> {
        let s = self.shared.fc_sequence.load(Ordering::SeqCst);
        s.checked_sub(1).map(|s| s as u8)
    }

    /// Lockstep: how a wait on simulated time passes (the caller's ticks), instead of sleeping.
    pub fn set_sleeper(&self, sleeper: Box<dyn Fn(Duration) + Send + Sync>) {
        let _ = self.sleeper.set(sleeper);
    }

    fn sleep(&self, d: Duration) {
        match self.sleeper.get() {
            Some(f) => f(d),
            None => std::thread::sleep(d),
        }
    }

    /// A copy of the latest telemetry.
    pub fn telemetry(&self) -> Telemetry {
        lock(&self.shared.telemetry).clone()
    }

    /// The time of the flight controller's last heartbeat (the safety supervisor's input).
    pub fn last_heartbeat(&self) -> Option<Timestamp> {
        lock(&self.shared.telemetry).heartbeat.map(|h| h.received)
    }

    /// Fills the safety supervisor's flight-controller inputs: the last heartbeat (a dead or
    /// erroring link shows as its age), the last pose and its position, the battery.
    pub fn fill_safety_inputs(&self, inputs: &mut crate::safety::Inputs) {
        let t = lock(&self.shared.telemetry);
        inputs.last_autopilot_heartbeat = t.heartbeat.map(|h| h.received);
        inputs.last_pose = t.pose.map(|p| p.received);
        inputs.position_m = t.pose.map(|p| {
            let v = p.world_from_body.translation.vector;
            [v.x, v.y, v.z]
        });
        inputs.battery_percent = t.battery_percent;
    }

    /// The latest pose.
    pub fn pose(&self) -> Option<FcPose> {
        lock(&self.shared.telemetry).pose
    }

    /// The pose at `t` (onboard clock), interpolated in the pose buffer.
    pub fn pose_at(&self, t: Timestamp) -> Result<Isometry3<f64>, pose::Error> {
        lock(&self.shared.poses).at(t)
    }

    /// Sets the position setpoint streamed at [`SETPOINT_RATE_HZ`] (`None`: stop streaming).
    pub fn set_setpoint(&self, setpoint: Option<Setpoint>) {
        *lock(&self.shared.setpoint) = setpoint;
    }

    /// The setpoint being streamed.
    pub fn setpoint(&self) -> Option<Setpoint> {
        *lock(&self.shared.setpoint)
    }

    /// Waits until `done` holds for the telemetry, up to `timeout` (onboard clock).
    pub fn wait_for(
        &self,
        what: &'static str,
        timeout: Duration,
        mut done: impl FnMut(&Telemetry) -> bool,
    ) -> Result<Telemetry, Error> {
        let deadline = self.clock.now().ns.saturating_add(ns(timeout));
        // A clock that stands still (a paused or lockstep simulator) must not wait for ever.
        let wall_deadline = crate::hal::WallDeadline::after(timeout);
        let mut t = lock(&self.shared.telemetry);
        loop {
            if done(&t) {
                return Ok(t.clone());
            }
            if self.clock.now().ns >= deadline || wall_deadline.passed() {
                return Err(Error::NotReached {
                    what,
                    timeout_s: timeout.as_secs_f64(),
                });
            }
            t = self
                .shared
                .changed
                .wait_timeout(t, Duration::from_millis(20))
                .unwrap_or_else(PoisonError::into_inner)
                .0;
        }
    }

    /// Waits for the flight controller's heartbeat and a pose.
    pub fn wait_ready(&self, timeout: Duration) -> Result<Telemetry, Error> {
        self.wait_for("send a heartbeat and a pose", timeout, |t| {
            t.heartbeat.is_some() && t.pose.is_some()
        })
    }

    fn send(&self, what: &'static str, msg: &MavMessage) -> Result<(), Error> {
        let h = header(&self.shared, self.system_id, self.component_id);
        send_counted(&*self.conn, &self.shared, h, msg)
            .map(|_| ())
            .map_err(|e| Error::Send {
                what,
                message: e.to_string(),
            })
    }

    /// Sends a `COMMAND_LONG` and waits for its `COMMAND_ACK` (resending up to three times
    /// within the ack timeout). `ACCEPTED` is `Ok`; anything else, or no ack, is an error naming
    /// the command.
    pub fn command(&self, command: MavCmd, p: [f32; 7]) -> Result<(), Error> {
        let (ts, tc) = lock(&self.shared.telemetry).target.unwrap_or((1, 1));
        let sent_at = self.clock.now();
        let timeout = self.params.ack_timeout;
        let attempt_ns = ns(timeout) / 3;
        for confirmation in 0..3u8 {
            let msg = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
                param1: p[0],
                param2: p[1],
                param3: p[2],
                param4: p[3],
                param5: p[4],
                param6: p[5],
                param7: p[6],
                command,
                target_system: ts,
                target_component: tc,
                confirmation,
            });
            self.send("COMMAND_LONG", &msg)?;
            let until = self.clock.now().ns.saturating_add(attempt_ns);
            let wall_until = crate::hal::WallDeadline::after(timeout / 3);
            let mut t = lock(&self.shared.telemetry);
            loop {
                let ack = t
                    .acks
                    .iter()
                    .rev()
                    .find(|a| a.command == command && a.received.ns >= sent_at.ns)
                    .copied();
                if let Some(ack) = ack
                    && ack.result != MavResult::MAV_RESULT_IN_PROGRESS
                {
                    drop(t);
                    return self.ack_outcome(command, ack);
                }
                if self.clock.now().ns >= until || wall_until.passed() {
                    break;
                }
                t = self
                    .shared
                    .changed
                    .wait_timeout(t, Duration::from_millis(10))
                    .unwrap_or_else(PoisonError::into_inner)
                    .0;
            }
        }
        Err(Error::Timeout {
            command,
            timeout_s: timeout.as_secs_f64(),
        })
    }

    fn ack_outcome(&self, command: MavCmd, ack: Ack) -> Result<(), Error> {
        if ack.result == MavResult::MAV_RESULT_ACCEPTED {
            return Ok(());
        }
        // The reason follows the ack as a STATUSTEXT; give it a moment.
        let reason = self
            .wait_for("explain", Duration::from_millis(200), |t| {
                t.texts.iter().any(|s| s.received.ns >= ack.received.ns)
            })
            .ok()
            .and_then(|t| {
                t.texts
                    .iter()
                    .find(|s| s.received.ns >= ack.received.ns)
                    .map(|s| s.text.clone())
            });
        Err(Error::Refused {
            command,
            result: ack.result,
            reason,
        })
    }

    /// Switches the flight mode (`MAV_CMD_DO_SET_MODE`).
    pub fn set_mode(&self, mode: FlightMode) -> Result<(), Error> {
        let Some([p1, p2, p3]) = mode.set_mode_params(self.flavor) else {
            return Err(Error::Refused {
                command: MavCmd::MAV_CMD_DO_SET_MODE,
                result: MavResult::MAV_RESULT_UNSUPPORTED,
                reason: Some(format!("{mode:?} is not a {:?} mode", self.flavor)),
            });
        };
        self.command(
            MavCmd::MAV_CMD_DO_SET_MODE,
            [p1, p2, p3, 0.0, 0.0, 0.0, 0.0],
        )
    }

    /// Arms the motors.
    pub fn arm(&self) -> Result<(), Error> {
        self.command(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        )
    }

    /// Disarms; `force` also in the air (emergency stop).
    pub fn disarm(&self, force: bool) -> Result<(), Error> {
        let p2 = if force { FORCE_DISARM_MAGIC } else { 0.0 };
        self.command(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [0.0, p2, 0.0, 0.0, 0.0, 0.0, 0.0],
        )
    }

    /// `MAV_CMD_NAV_TAKEOFF` to `height_m` above the local origin.
    pub fn takeoff_command(&self, height_m: f64) -> Result<(), Error> {
        self.command(
            MavCmd::MAV_CMD_NAV_TAKEOFF,
            [0.0, 0.0, 0.0, f32::NAN, 0.0, 0.0, height_m as f32],
        )
    }

    /// Arms and takes off to `height_m` above the local origin, returning once the commands
    /// are accepted (the climb goes on; follow it in the telemetry). PX4: streams a setpoint
    /// above the current position, switches to OFFBOARD, arms. ArduPilot: GUIDED, arm,
    /// `MAV_CMD_NAV_TAKEOFF`, then streams the same setpoint. On a refusal the setpoint stream
    /// is stopped (the vehicle stays where it is) and the error returned.
    pub fn take_off(&self, height_m: f64) -> Result<(), Error> {
        let here = self.pose().map_or([0.0; 3], |p| {
            let t = p.world_from_body.translation.vector;
            [t.x, t.y, t.z]
        });
        let yaw = self
            .pose()
            .map(|p| p.world_from_body.rotation.euler_angles().2);
        let sp = Setpoint {
            position_m: [here[0], here[1], height_m],
            yaw_rad: yaw,
        };
        let result = match self.flavor {
            MavlinkFlavor::Px4 => {
                self.set_setpoint(Some(sp));
                // OFFBOARD is granted only to a running stream.
                self.sleep(Duration::from_secs_f64(6.0 / SETPOINT_RATE_HZ));
                self.set_mode(FlightMode::Offboard)
                    .and_then(|()| self.arm())
            }
            MavlinkFlavor::Ardupilot => self
                .set_mode(FlightMode::Guided)
                .and_then(|()| self.arm())
                .and_then(|()| self.takeoff_command(height_m))
                .map(|()| self.set_setpoint(Some(sp))),
        };
        if result.is_err() {
            self.set_setpoint(None);
        }
        result
    }

    /// Lands where it is: PX4 `MAV_CMD_NAV_LAND`, ArduPilot LAND mode; the setpoint stream
    /// stops once the flight controller accepts.
    pub fn land(&self) -> Result<(), Error> {
        let r = match self.flavor {
            MavlinkFlavor::Px4 => self.command(MavCmd::MAV_CMD_NAV_LAND, [0.0; 7]),
            MavlinkFlavor::Ardupilot => self.set_mode(FlightMode::Land),
        };
        if r.is_ok() {
            self.set_setpoint(None);
        }
        r
    }

    /// Stops the threads (also on drop).
    pub fn close(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

impl Drop for MavlinkAutopilot {
    fn drop(&mut self) {
        self.close();
    }
}

impl std::fmt::Debug for MavlinkAutopilot {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MavlinkAutopilot")
            .field("flavor", &self.flavor)
            .field("system_id", &self.system_id)
            .field("component_id", &self.component_id)
            .finish_non_exhaustive()
    }
}

fn read_loop(conn: &Connection, shared: &Shared, clock: &dyn Clock, flavor: MavlinkFlavor) {
    while !shared.stop.load(Ordering::Relaxed) {
        match conn.try_recv() {
            Ok((h, msg)) => {
                let now = clock.now();
                handle(shared, flavor, now, h, &msg);
                shared
                    .fc_sequence
                    .store(u32::from(h.sequence) + 1, Ordering::SeqCst);
                shared.changed.notify_all();
            }
            // Nothing there yet (UDP/TCP non-blocking reads; serial reads time out).
            Err(::mavlink::error::MessageReadError::Io(e))
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                std::thread::sleep(Duration::from_millis(1));
            }
            Err(_) => {
                lock(&shared.telemetry).link_errors += 1;
                std::thread::sleep(Duration::from_millis(1));
            }
        }
    }
}

fn push_bounded<T>(q: &mut VecDeque<T>, v: T, keep: usize) {
    if q.len() >= keep {
        q.pop_front();
    }
    q.push_back(v);
}

/// Decodes one message into the shared state.
fn handle(shared: &Shared, flavor: MavlinkFlavor, now: Timestamp, h: MavHeader, msg: &MavMessage) {
    let mut t = lock(&shared.telemetry);
    // Only the flight controller: once its heartbeat names it, messages of others are ignored.
    let from = (u8::try_from(h.system_id).unwrap_or(u8::MAX), h.component_id);
    if let Some(target) = t.target
        && target != from
    {
        return;
    }
    t.messages += 1;
    t.last_message = Some(now);
    match msg {
        MavMessage::HEARTBEAT(hb) => {
            if hb.autopilot == MavAutopilot::MAV_AUTOPILOT_INVALID {
                return;
            }
            t.target = Some(from);
            t.heartbeat = Some(Heartbeat {
                received: now,
                autopilot: hb.autopilot,
                mode: FlightMode::decode(flavor, hb.custom_mode),
                custom_mode: hb.custom_mode,
                armed: hb
                    .base_mode
                    .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED),
                system_status: hb.system_status,
            });
        }
        MavMessage::ATTITUDE_QUATERNION(a) => {
            if let Some(q) = pose::mavlink_quaternion([a.q1, a.q2, a.q3, a.q4]) {
                t.attitude = Some((a.time_boot_ms, q));
            }
        }
        MavMessage::LOCAL_POSITION_NED(p) => {
            if let Some((_, q)) = t.attitude {
                let ned = Vector3::new(f64::from(p.x), f64::from(p.y), f64::from(p.z));
                let v = Vector3::new(f64::from(p.vx), f64::from(p.vy), f64::from(p.vz));
                let fc_pose = FcPose {
                    received: now,
                    time_boot_ms: p.time_boot_ms,
                    world_from_body: pose::pose_from_ned(ned, &q),
                    velocity_mps: Some(pose::ned_to_world(v)),
                };
                new_pose(shared, &mut t, fc_pose);
            }
        }
        MavMessage::ODOMETRY(o)
            if o.frame_id == MavFrame::MAV_FRAME_LOCAL_NED
                && o.child_frame_id == MavFrame::MAV_FRAME_BODY_FRD =>
        {
            if let Some(q) = pose::mavlink_quaternion(o.q) {
                let ned = Vector3::new(f64::from(o.x), f64::from(o.y), f64::from(o.z));
                let fc_pose = FcPose {
                    received: now,
                    time_boot_ms: u32::try_from(o.time_usec / 1000).unwrap_or(u32::MAX),
                    world_from_body: pose::pose_from_ned(ned, &q),
                    velocity_mps: None,
                };
                new_pose(shared, &mut t, fc_pose);
            }
        }
        MavMessage::EXTENDED_SYS_STATE(s) => {
            t.landed = match s.landed_state {
                MavLandedState::MAV_LANDED_STATE_ON_GROUND => Landed::OnGround,
                MavLandedState::MAV_LANDED_STATE_IN_AIR => Landed::InAir,
                MavLandedState::MAV_LANDED_STATE_TAKEOFF => Landed::Takeoff,
                MavLandedState::MAV_LANDED_STATE_LANDING => Landed::Landing,
                MavLandedState::MAV_LANDED_STATE_UNDEFINED => Landed::Undefined,
            };
        }
        MavMessage::SYS_STATUS(s) => {
            t.battery_percent = (s.battery_remaining >= 0).then(|| f32::from(s.battery_remaining));
            t.battery_voltage_v =
                (s.voltage_battery != u16::MAX).then(|| f32::from(s.voltage_battery) * 1e-3);
        }
        MavMessage::STATUSTEXT(s) => {
            let text = s.text.to_str().unwrap_or("<not UTF-8>").to_owned();
            eprintln!("flight controller [{:?}]: {text}", s.severity);
            push_bounded(
                &mut t.texts,
                StatusText {
                    received: now,
                    severity: s.severity,
                    text,
                },
                TEXTS_KEPT,
            );
        }
        MavMessage::COMMAND_ACK(a) => {
            push_bounded(
                &mut t.acks,
                Ack {
                    received: now,
                    command: a.command,
                    result: a.result,
                },
                ACKS_KEPT,
            );
        }
        _ => {}
    }
}

fn new_pose(shared: &Shared, t: &mut Telemetry, p: FcPose) {
    // LOCAL_POSITION_NED and ODOMETRY both carry poses: keep one per flight-controller instant.
    if t.pose.is_some_and(|old| old.time_boot_ms >= p.time_boot_ms) {
        return;
    }
    t.pose = Some(p);
    let stamp = if shared.fc_time {
        Timestamp {
            ns: i64::from(p.time_boot_ms) * 1_000_000,
        }
    } else {
        p.received
    };
    // An out-of-order or non-finite pose is refused by the buffer; the latest stays valid.
    let _ = lock(&shared.poses).push(stamp, p.world_from_body);
}

/// The `SET_POSITION_TARGET_LOCAL_NED` of a world setpoint.
pub fn setpoint_message(sp: &Setpoint, target: (u8, u8), time_boot_ms: u32) -> MavMessage {
    let ned = pose::world_to_ned(Vector3::from(sp.position_m));
    let mut mask = PositionTargetTypemask::POSITION_TARGET_TYPEMASK_VX_IGNORE
        | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_VY_IGNORE
        | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_VZ_IGNORE
        | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_AX_IGNORE
        | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_AY_IGNORE
        | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_AZ_IGNORE
        | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE;
    if sp.yaw_rad.is_none() {
        mask |= PositionTargetTypemask::POSITION_TARGET_TYPEMASK_YAW_IGNORE;
    }
    MavMessage::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
        time_boot_ms,
        x: ned.x as f32,
        y: ned.y as f32,
        z: ned.z as f32,
        yaw: sp.yaw_rad.map_or(0.0, |y| pose::ned_yaw_to_world(y) as f32),
        type_mask: mask,
        target_system: target.0,
        target_component: target.1,
        coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
        ..SET_POSITION_TARGET_LOCAL_NED_DATA::DEFAULT
    })
}

/// Sends `msg`, counting it when the connection numbered it: the `mavlink` crate puts its own
/// sequence numbers on the wire, counting only messages it had a destination for (a `udpin`
/// link has none until the flight controller spoke first), so the count names the last
/// message's number (the lockstep waits for it).
fn send_counted(
    conn: &Connection,
    shared: &Shared,
    header: MavHeader,
    msg: &MavMessage,
) -> Result<usize, ::mavlink::error::MessageWriteError> {
    let result = conn.send(&header, msg);
    if !matches!(result, Ok(0)) {
        shared.sent.fetch_add(1, Ordering::SeqCst);
    }
    result
}

/// The sender's schedule: heartbeat at 1 Hz, the setpoint stream at [`SETPOINT_RATE_HZ`], the
/// stream requests when the flight controller appears and while the pose stays silent.
#[derive(Debug)]
struct Sender {
    start: Timestamp,
    next_heartbeat: i64,
    next_setpoint: i64,
    last_request: Option<i64>,
}

impl Sender {
    fn new(start: Timestamp) -> Self {
        Self {
            start,
            next_heartbeat: start.ns,
            next_setpoint: start.ns,
            last_request: None,
        }
    }

    /// Sends what is due at `now`.
    fn pump(
        &mut self,
        conn: &Connection,
        shared: &Shared,
        now: Timestamp,
        (system_id, component_id): (u8, u8),
        silence: Duration,
    ) {
        let setpoint_ns = (1e9 / SETPOINT_RATE_HZ) as i64;
        let send = |msg: &MavMessage| {
            // A send error shows up as silence (heartbeat age) on the other side; nothing to do.
            let _ = send_counted(conn, shared, header(shared, system_id, component_id), msg);
        };
        if now.ns >= self.next_heartbeat {
            self.next_heartbeat = now.ns + 1_000_000_000;
            send(&MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode: 0,
                mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
                autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
                base_mode: MavModeFlag::empty(),
                system_status: MavState::MAV_STATE_ACTIVE,
                mavlink_version: 3,
            }));
        }
        let (target, pose_age, have_fc) = {
            let t = lock(&shared.telemetry);
            let age = t.pose.map(|p| now.ns - p.received.ns);
            (t.target.unwrap_or((1, 1)), age, t.heartbeat.is_some())
        };
        if now.ns >= self.next_setpoint {
            self.next_setpoint += setpoint_ns * (1 + (now.ns - self.next_setpoint) / setpoint_ns);
            if let Some(sp) = *lock(&shared.setpoint) {
                let boot_ms = u32::try_from((now.ns - self.start.ns) / 1_000_000).unwrap_or(0);
                send(&setpoint_message(&sp, target, boot_ms));
            }
        }
        // Ask for the streams when the FC appears, and again while the pose stays silent.
        let silent = pose_age.is_none_or(|a| a > ns(silence));
        if have_fc && silent && self.last_request.is_none_or(|t| now.ns - t > ns(silence)) {
            self.last_request = Some(now.ns);
            for (id, hz) in STREAMS {
                send(&MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
                    param1: id as f32,
                    param2: (1e6 / hz) as f32,
                    command: MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
                    target_system: target.0,
                    target_component: target.1,
                    ..COMMAND_LONG_DATA::DEFAULT
                }));
            }
        }
    }
}

fn send_loop(
    conn: &Connection,
    shared: &Shared,
    clock: &dyn Clock,
    ids: (u8, u8),
    silence: Duration,
) {
    let mut sender = Sender::new(clock.now());
    while !shared.stop.load(Ordering::Relaxed) {
        sender.pump(conn, shared, clock.now(), ids, silence);
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Seconds since a stamp (for reports).
pub fn age_s(now: Timestamp, then: Option<Timestamp>) -> Option<f64> {
    then.map(|t| since_s(now, t))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flight_modes_round_trip_through_the_heartbeat_custom_mode() {
        for mode in [
            FlightMode::Offboard,
            FlightMode::Hold,
            FlightMode::Takeoff,
            FlightMode::Land,
        ] {
            let custom = mode.px4_custom_mode().expect("a PX4 mode");
            assert_eq!(FlightMode::decode(MavlinkFlavor::Px4, custom), mode);
            let [base, main, sub] = mode.set_mode_params(MavlinkFlavor::Px4).expect("settable");
            assert_eq!(base, 1.0, "CUSTOM_MODE_ENABLED");
            assert_eq!(px4_mode(main as u8, sub as u8), custom);
        }
        for (mode, number) in [
            (FlightMode::Guided, 4),
            (FlightMode::Hold, 5),
            (FlightMode::Land, 9),
        ] {
            assert_eq!(FlightMode::decode(MavlinkFlavor::Ardupilot, number), mode);
            let p = mode
                .set_mode_params(MavlinkFlavor::Ardupilot)
                .expect("settable");
            assert_eq!(p[1], number as f32);
        }
        assert_eq!(
            FlightMode::decode(MavlinkFlavor::Ardupilot, 0),
            FlightMode::Other(0)
        );
        assert!(
            FlightMode::Offboard
                .set_mode_params(MavlinkFlavor::Ardupilot)
                .is_none()
        );
        assert!(
            FlightMode::Guided
                .set_mode_params(MavlinkFlavor::Px4)
                .is_none()
        );
    }

    #[test]
    fn setpoints_go_out_in_local_ned_with_the_yaw_mirrored() {
        let sp = Setpoint {
            position_m: [1.0, 2.0, 1.5],
            yaw_rad: Some(0.5),
        };
        let MavMessage::SET_POSITION_TARGET_LOCAL_NED(m) = setpoint_message(&sp, (1, 1), 7) else {
            panic!("not a position target");
        };
        assert_eq!((m.x, m.y, m.z), (1.0, -2.0, -1.5));
        assert!((m.yaw + 0.5).abs() < 1e-6);
        assert_eq!(m.coordinate_frame, MavFrame::MAV_FRAME_LOCAL_NED);
        assert!(
            !m.type_mask
                .contains(PositionTargetTypemask::POSITION_TARGET_TYPEMASK_X_IGNORE)
        );
        assert!(
            !m.type_mask
                .contains(PositionTargetTypemask::POSITION_TARGET_TYPEMASK_YAW_IGNORE)
        );
        assert!(
            m.type_mask
                .contains(PositionTargetTypemask::POSITION_TARGET_TYPEMASK_VX_IGNORE)
        );
        let keep = Setpoint {
            yaw_rad: None,
            ..sp
        };
        let MavMessage::SET_POSITION_TARGET_LOCAL_NED(m) = setpoint_message(&keep, (1, 1), 7)
        else {
            panic!("not a position target");
        };
        assert!(
            m.type_mask
                .contains(PositionTargetTypemask::POSITION_TARGET_TYPEMASK_YAW_IGNORE)
        );
    }
}
