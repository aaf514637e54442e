//! The flight controller's `MAVLink` 2 side: commands in, telemetry out, both stamped with the
//! simulation clock. Transport-free: [`MavlinkFc::handle`] takes a decoded message and returns
//! the replies, [`MavlinkFc::telemetry`] returns the stream messages due at a time; the UDP
//! socket is in [`crate::serve`].
//!
//! The vehicle is system 1, component 1 (`MAV_COMP_ID_AUTOPILOT1`), `MAV_TYPE_QUADROTOR`, and
//! announces itself as `MAV_AUTOPILOT_PX4` or `MAV_AUTOPILOT_ARDUPILOTMEGA`.
//!
//! - Streams: `HEARTBEAT` (1 Hz, always), `SYS_STATUS`, `ATTITUDE`, `ATTITUDE_QUATERNION`,
//!   `LOCAL_POSITION_NED`, `ODOMETRY` (PX4-like only), `EXTENDED_SYS_STATE`, `SYSTEM_TIME`. PX4-like
//!   streams them from boot ([`default_rate_hz`]); ArduPilot-like only after rates are requested
//!   with `REQUEST_DATA_STREAM` or `MAV_CMD_SET_MESSAGE_INTERVAL`. `STATUSTEXT` and `COMMAND_ACK` are
//!   always sent.
//! - Commands (`COMMAND_LONG` or `COMMAND_INT`, each answered by a `COMMAND_ACK`): `COMPONENT_ARM_DISARM`
//!   (param2 = 21196 forces a disarm), `NAV_TAKEOFF` (param7 = altitude in metres above the local
//!   origin; NaN: 2.5 m on PX4-like), `NAV_LAND`, `DO_SET_MODE` (param1 base mode with
//!   `CUSTOM_MODE_ENABLED`, param2 custom/main mode, param3 PX4 sub mode), `SET_MESSAGE_INTERVAL`
//!   (param1 message id, param2 interval µs: −1 off, 0 default), `REQUEST_MESSAGE` (param1 id).
//!   Anything else: `MAV_RESULT_UNSUPPORTED`; a refusal's reason follows its ack as a
//!   `STATUSTEXT`.
//! - `SET_MODE` (custom mode), acknowledged like `DO_SET_MODE`.
//! - `SET_POSITION_TARGET_LOCAL_NED` in `MAV_FRAME_LOCAL_NED`, `LOCAL_OFFSET_NED`,
//!   `BODY_OFFSET_NED`, `BODY_FRD` or `BODY_NED` ([`setpoint_from_mavlink`]): position, velocity,
//!   yaw and yaw rate honoured by their ignore bits (accelerations are ignored); other frames
//!   are dropped with a `STATUSTEXT`.
//! - `TIMESYNC` requests (`tc1` = 0) are answered with `tc1` = simulation time in ns.
//! - `SYS_STATUS.errors_count1` counts collisions with the world.
//!
//! Local NED: origin at the drone's start position, north = world +x, east = world −y, down =
//! world −z (see [`crate::vehicle::fc`]).

#![allow(
    deprecated,
    reason = "real peers (pymavlink, ArduPilot GCSs) still send SET_MODE and REQUEST_DATA_STREAM"
)]

use std::collections::BTreeMap;

use mavlink::MavHeader;
use mavlink::MessageData as _;
use mavlink::dialects::common::{
    ATTITUDE_DATA, ATTITUDE_QUATERNION_DATA, COMMAND_ACK_DATA, COMMAND_LONG_DATA,
    EXTENDED_SYS_STATE_DATA, HEARTBEAT_DATA, LOCAL_POSITION_NED_DATA, MavAutopilot, MavCmd,
    MavDataStream, MavFrame, MavLandedState, MavMessage, MavModeFlag, MavResult, MavSeverity,
    MavState, MavSysStatusSensor, MavType, MavVtolState, ODOMETRY_DATA, PositionTargetTypemask,
    SET_MODE_DATA, SET_POSITION_TARGET_LOCAL_NED_DATA, STATUSTEXT_DATA, SYS_STATUS_DATA,
    SYSTEM_TIME_DATA, TIMESYNC_DATA,
};
use nalgebra::Vector3;

use crate::vehicle::drone::DroneState;
use crate::vehicle::fc::{
    self, Autopilot, FlightController, LandedState, Mode, Refusal, Setpoint, Severity,
};

/// Our system id.
pub const SYSTEM_ID: u8 = 1;
/// Our component id (`MAV_COMP_ID_AUTOPILOT1`).
pub const COMPONENT_ID: u8 = 1;
/// `COMPONENT_ARM_DISARM` param2 that forces a disarm in the air.
pub const FORCE_DISARM_MAGIC: f32 = 21196.0;

/// The messages this FC can stream, by id.
pub const STREAMABLE: [u32; 8] = [
    HEARTBEAT_DATA::ID,
    SYS_STATUS_DATA::ID,
    ATTITUDE_DATA::ID,
    ATTITUDE_QUATERNION_DATA::ID,
    LOCAL_POSITION_NED_DATA::ID,
    ODOMETRY_DATA::ID,
    EXTENDED_SYS_STATE_DATA::ID,
    SYSTEM_TIME_DATA::ID,
];

/// The rate a message streams at by default (PX4-like from boot; ArduPilot-like after a
/// request with interval 0, "default rate"), or `None` where it is not streamed.
pub fn default_rate_hz(autopilot: Autopilot, id: u32) -> Option<f64> {
    match id {
        HEARTBEAT_DATA::ID | SYS_STATUS_DATA::ID | SYSTEM_TIME_DATA::ID => Some(1.0),
        ATTITUDE_DATA::ID | ATTITUDE_QUATERNION_DATA::ID => Some(50.0),
        LOCAL_POSITION_NED_DATA::ID => Some(30.0),
        ODOMETRY_DATA::ID => (autopilot == Autopilot::Px4).then_some(30.0),
        EXTENDED_SYS_STATE_DATA::ID => Some(5.0),
        _ => None,
    }
}

/// One stream: its interval and when it is next due.
#[derive(Debug, Clone, Copy)]
struct Stream {
    interval_ns: i64,
    next_ns: i64,
}

/// The `MAVLink` side of the flight controller.
#[derive(Debug)]
pub struct MavlinkFc {
    autopilot: Autopilot,
    streams: BTreeMap<u32, Stream>,
    sequence: u8,
    /// Messages asked for once (`REQUEST_MESSAGE`), sent with the next telemetry.
    requested: Vec<u32>,
    /// Reasons of refused commands, sent as STATUSTEXT after their acks.
    refusals: Vec<String>,
    warned_frame: bool,
}

fn severity(s: Severity) -> MavSeverity {
    match s {
        Severity::Critical => MavSeverity::MAV_SEVERITY_CRITICAL,
        Severity::Warning => MavSeverity::MAV_SEVERITY_WARNING,
        Severity::Notice => MavSeverity::MAV_SEVERITY_NOTICE,
        Severity::Info => MavSeverity::MAV_SEVERITY_INFO,
    }
}

/// A STATUSTEXT (truncated to 50 bytes at a character boundary).
pub fn statustext(sev: MavSeverity, text: &str) -> MavMessage {
    let mut end = text.len().min(50);
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    MavMessage::STATUSTEXT(STATUSTEXT_DATA {
        severity: sev,
        text: text[..end].into(),
    })
}

fn ack(command: MavCmd, result: MavResult) -> MavMessage {
    MavMessage::COMMAND_ACK(COMMAND_ACK_DATA { command, result })
}

fn refusal_result(r: &Refusal) -> MavResult {
    match r {
        Refusal::Denied(_) => MavResult::MAV_RESULT_DENIED,
        Refusal::Unsupported(_) => MavResult::MAV_RESULT_UNSUPPORTED,
    }
}

/// A `SET_POSITION_TARGET_LOCAL_NED` as a world-frame [`Setpoint`] (`origin`: the local NED
/// origin; `state`: the drone now). Frames: `MAV_FRAME_LOCAL_NED`; `MAV_FRAME_LOCAL_OFFSET_NED`
/// (positions are offsets from the current position); `MAV_FRAME_BODY_OFFSET_NED`,
/// `MAV_FRAME_BODY_FRD` and `MAV_FRAME_BODY_NED` (offsets and velocities along the heading:
/// x forward, y right, z down). Yaw is always the absolute NED heading. Other frames: `None`.
pub fn setpoint_from_mavlink(
    m: &SET_POSITION_TARGET_LOCAL_NED_DATA,
    origin: &Vector3<f64>,
    state: &DroneState,
) -> Option<Setpoint> {
    // (positions are offsets from the current position, axes turned by the current heading)
    let (offset, body) = match m.coordinate_frame {
        MavFrame::MAV_FRAME_LOCAL_NED => (false, false),
        MavFrame::MAV_FRAME_LOCAL_OFFSET_NED => (true, false),
        MavFrame::MAV_FRAME_BODY_NED
        | MavFrame::MAV_FRAME_BODY_OFFSET_NED
        | MavFrame::MAV_FRAME_BODY_FRD => (true, true),
        _ => return None,
    };
    let mask = m.type_mask;
    let use_if = |ignore: PositionTargetTypemask, v: f32| {
        (!mask.contains(ignore) && v.is_finite()).then_some(f64::from(v))
    };
    let n = use_if(
        PositionTargetTypemask::POSITION_TARGET_TYPEMASK_X_IGNORE,
        m.x,
    );
    let e = use_if(
        PositionTargetTypemask::POSITION_TARGET_TYPEMASK_Y_IGNORE,
        m.y,
    );
    let d = use_if(
        PositionTargetTypemask::POSITION_TARGET_TYPEMASK_Z_IGNORE,
        m.z,
    );
    let vn = use_if(
        PositionTargetTypemask::POSITION_TARGET_TYPEMASK_VX_IGNORE,
        m.vx,
    );
    let ve = use_if(
        PositionTargetTypemask::POSITION_TARGET_TYPEMASK_VY_IGNORE,
        m.vy,
    );
    let vd = use_if(
        PositionTargetTypemask::POSITION_TARGET_TYPEMASK_VZ_IGNORE,
        m.vz,
    );
    let yaw = use_if(
        PositionTargetTypemask::POSITION_TARGET_TYPEMASK_YAW_IGNORE,
        m.yaw,
    );
    let yaw_rate = use_if(
        PositionTargetTypemask::POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE,
        m.yaw_rate,
    );
    let (mut n, mut e, mut vn, mut ve) = (n, e, vn, ve);
    let here = fc::ned_from_world(&state.position, origin);
    if body {
        // Body axes → NED: turn (forward, right) by the NED heading.
        let psi = -fc::yaw_of(&state.attitude);
        let (c, s) = (psi.cos(), psi.sin());
        let turn = |a: Option<f64>, b: Option<f64>| {
            (a.is_some() || b.is_some()).then(|| {
                let (x, y) = (a.unwrap_or(0.0), b.unwrap_or(0.0));
                (c * x - s * y, s * x + c * y)
            })
        };
        if let Some((x, y)) = turn(n, e) {
            (n, e) = (Some(x), Some(y));
        }
        if let Some((x, y)) = turn(vn, ve) {
            (vn, ve) = (Some(x), Some(y));
        }
    }
    let d = if offset { d.map(|d| here.z + d) } else { d };
    if offset {
        n = n.map(|n| here.x + n);
        e = e.map(|e| here.y + e);
    }
    Some(Setpoint {
        position: [
            n.map(|n| origin.x + n),
            e.map(|e| origin.y - e),
            d.map(|d| origin.z - d),
        ],
        velocity: [vn, ve.map(|v| -v), vd.map(|v| -v)],
        yaw_rad: yaw.map(|y| -y),
        yaw_rate_radps: yaw_rate.map(|r| -r),
    })
}

impl MavlinkFc {
    /// The `MAVLink` side for a dialect, with its boot-time streams.
    pub fn new(autopilot: Autopilot) -> Self {
        let mut streams = BTreeMap::new();
        for id in STREAMABLE {
            let boot_rate = match autopilot {
                Autopilot::Px4 => default_rate_hz(autopilot, id),
                Autopilot::ArduPilot => (id == HEARTBEAT_DATA::ID).then_some(1.0),
            };
            if let Some(hz) = boot_rate {
                streams.insert(
                    id,
                    Stream {
                        interval_ns: (1e9 / hz) as i64,
                        next_ns: 0,
                    },
                );
            }
        }
        Self {
            autopilot,
            streams,
            sequence: 0,
            requested: Vec::new(),
            refusals: Vec::new(),
            warned_frame: false,
        }
    }

    /// The result code of a refusal; its reason goes out as a STATUSTEXT after the ack.
    fn refused(&mut self, r: &Refusal) -> MavResult {
        let text = match r {
            Refusal::Denied(t) | Refusal::Unsupported(t) => t.clone(),
        };
        self.refusals.push(text);
        refusal_result(r)
    }

    /// The sequence number the next message will carry.
    pub fn next_sequence(&self) -> u8 {
        self.sequence
    }

    /// The header of our next message.
    pub fn next_header(&mut self) -> MavHeader {
        let h = MavHeader {
            system_id: u32::from(SYSTEM_ID),
            component_id: COMPONENT_ID,
            sequence: self.sequence,
        };
        self.sequence = self.sequence.wrapping_add(1);
        h
    }

    /// The interval a message streams at, if it streams.
    pub fn interval_s(&self, id: u32) -> Option<f64> {
        self.streams.get(&id).map(|s| s.interval_ns as f64 * 1e-9)
    }

    /// Sets a message's stream interval: `None` stops it. Returns false for messages this FC does
    /// not stream.
    pub fn set_interval(&mut self, id: u32, interval_s: Option<f64>, now_ns: i64) -> bool {
        if default_rate_hz(self.autopilot, id).is_none() {
            return false;
        }
        match interval_s {
            Some(s) if s > 0.0 => {
                self.streams.insert(
                    id,
                    Stream {
                        interval_ns: ((s * 1e9).round() as i64).max(1_000_000),
                        next_ns: now_ns,
                    },
                );
            }
            _ => {
                self.streams.remove(&id);
            }
        }
        true
    }

    fn set_message_interval(&mut self, id: u32, interval_us: f32, now_ns: i64) -> MavResult {
        let interval = if interval_us < -0.5 {
            None
        } else if interval_us < 0.5 {
            default_rate_hz(self.autopilot, id).map(|hz| 1.0 / hz)
        } else {
            Some(f64::from(interval_us) * 1e-6)
        };
        if self.set_interval(id, interval, now_ns) {
            MavResult::MAV_RESULT_ACCEPTED
        } else {
            MavResult::MAV_RESULT_UNSUPPORTED
        }
    }

    /// ArduPilot's stream groups (`REQUEST_DATA_STREAM`).
    fn stream_group(stream: MavDataStream) -> &'static [u32] {
        match stream {
            MavDataStream::MAV_DATA_STREAM_ALL => &[
                SYS_STATUS_DATA::ID,
                EXTENDED_SYS_STATE_DATA::ID,
                LOCAL_POSITION_NED_DATA::ID,
                ATTITUDE_DATA::ID,
                ATTITUDE_QUATERNION_DATA::ID,
                SYSTEM_TIME_DATA::ID,
            ],
            MavDataStream::MAV_DATA_STREAM_EXTENDED_STATUS => {
                &[SYS_STATUS_DATA::ID, EXTENDED_SYS_STATE_DATA::ID]
            }
            MavDataStream::MAV_DATA_STREAM_POSITION => &[LOCAL_POSITION_NED_DATA::ID],
            MavDataStream::MAV_DATA_STREAM_EXTRA1 => {
                &[ATTITUDE_DATA::ID, ATTITUDE_QUATERNION_DATA::ID]
            }
            MavDataStream::MAV_DATA_STREAM_EXTRA3 => &[SYSTEM_TIME_DATA::ID],
            _ => &[],
        }
    }

    /// Handles one message from a peer and returns the replies (acks, status texts).
    pub fn handle(
        &mut self,
        msg: &MavMessage,
        fc: &mut FlightController,
        state: &DroneState,
        now_ns: i64,
    ) -> Vec<MavMessage> {
        let mut out = Vec::new();
        let ours = |target: u8| target == SYSTEM_ID || target == 0;
        match msg {
            MavMessage::COMMAND_LONG(c) if ours(c.target_system) => {
                out.push(self.command(c, fc, state, now_ns));
            }
            MavMessage::COMMAND_INT(c) if ours(c.target_system) => {
                // The same commands; x, y (scaled integers) and z land in param5–7.
                let long = COMMAND_LONG_DATA {
                    param1: c.param1,
                    param2: c.param2,
                    param3: c.param3,
                    param4: c.param4,
                    param5: c.x as f32,
                    param6: c.y as f32,
                    param7: c.z,
                    command: c.command,
                    target_system: c.target_system,
                    target_component: c.target_component,
                    confirmation: 0,
                };
                out.push(self.command(&long, fc, state, now_ns));
            }
            MavMessage::SET_MODE(m) if ours(m.target_system) => {
                let result = self.set_mode_message(m, fc, state);
                out.push(ack(MavCmd::MAV_CMD_DO_SET_MODE, result));
            }
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(m) if ours(m.target_system) => {
                if let Some(sp) = setpoint_from_mavlink(m, &fc.origin(), state) {
                    fc.position_target(sp, state);
                } else if !self.warned_frame {
                    self.warned_frame = true;
                    out.push(statustext(
                        MavSeverity::MAV_SEVERITY_WARNING,
                        "Setpoint ignored: unsupported MAV_FRAME",
                    ));
                }
            }
            MavMessage::TIMESYNC(t) if t.tc1 == 0 => {
                // A request: answer with our (simulation) time, echoing theirs.
                out.push(MavMessage::TIMESYNC(TIMESYNC_DATA {
                    tc1: now_ns.max(1),
                    ts1: t.ts1,
                }));
            }
            MavMessage::REQUEST_DATA_STREAM(r) if ours(r.target_system) => {
                let on = r.start_stop != 0 && r.req_message_rate > 0;
                let interval = on.then(|| 1.0 / f64::from(r.req_message_rate));
                for id in Self::stream_group(r.req_stream_id) {
                    self.set_interval(*id, interval, now_ns);
                }
            }
            _ => {}
        }
        for text in std::mem::take(&mut self.refusals) {
            out.push(statustext(MavSeverity::MAV_SEVERITY_WARNING, &text));
        }
        out
    }

    fn decode_mode(&self, base_mode: u8, custom: u32, px4_sub: Option<u8>) -> Option<Mode> {
        if base_mode & MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits() == 0 {
            return None;
        }
        match self.autopilot {
            Autopilot::Px4 => {
                let (main, sub) = match px4_sub {
                    Some(sub) => (custom as u8, sub),
                    None => (((custom >> 16) & 0xff) as u8, ((custom >> 24) & 0xff) as u8),
                };
                Mode::from_px4(main, sub)
            }
            Autopilot::ArduPilot => Mode::from_ardupilot(custom),
        }
    }

    fn apply_mode(
        &mut self,
        mode: Option<Mode>,
        fc: &mut FlightController,
        state: &DroneState,
    ) -> MavResult {
        let Some(mode) = mode else {
            return MavResult::MAV_RESULT_UNSUPPORTED;
        };
        match fc.set_mode(mode, state) {
            Ok(()) => MavResult::MAV_RESULT_ACCEPTED,
            Err(r) => self.refused(&r),
        }
    }

    fn set_mode_message(
        &mut self,
        m: &SET_MODE_DATA,
        fc: &mut FlightController,
        state: &DroneState,
    ) -> MavResult {
        let mode = self.decode_mode(m.base_mode.bits(), m.custom_mode, None);
        self.apply_mode(mode, fc, state)
    }

    fn command(
        &mut self,
        c: &COMMAND_LONG_DATA,
        fc: &mut FlightController,
        state: &DroneState,
        now_ns: i64,
    ) -> MavMessage {
        let result = match c.command {
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => {
                let r = if c.param1 > 0.5 {
                    fc.arm()
                } else {
                    fc.disarm((c.param2 - FORCE_DISARM_MAGIC).abs() < 0.5)
                };
                r.map_or_else(|e| self.refused(&e), |()| MavResult::MAV_RESULT_ACCEPTED)
            }
            MavCmd::MAV_CMD_NAV_TAKEOFF => fc
                .takeoff(Some(f64::from(c.param7)), state)
                .map_or_else(|e| self.refused(&e), |()| MavResult::MAV_RESULT_ACCEPTED),
            MavCmd::MAV_CMD_NAV_LAND => fc
                .land(state)
                .map_or_else(|e| self.refused(&e), |()| MavResult::MAV_RESULT_ACCEPTED),
            MavCmd::MAV_CMD_DO_SET_MODE => {
                let sub = (self.autopilot == Autopilot::Px4).then_some(c.param3 as u8);
                let mode = self.decode_mode(c.param1 as u8, c.param2 as u32, sub);
                self.apply_mode(mode, fc, state)
            }
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => {
                self.set_message_interval(c.param1 as u32, c.param2, now_ns)
            }
            MavCmd::MAV_CMD_REQUEST_MESSAGE => {
                let id = c.param1 as u32;
                if default_rate_hz(self.autopilot, id).is_some() {
                    self.requested.push(id);
                    MavResult::MAV_RESULT_ACCEPTED
                } else {
                    MavResult::MAV_RESULT_UNSUPPORTED
                }
            }
            _ => MavResult::MAV_RESULT_UNSUPPORTED,
        };
        ack(c.command, result)
    }

    /// The messages due at `now_ns` (streams and one-off requests), then the FC's status texts.
    pub fn telemetry(
        &mut self,
        fc: &mut FlightController,
        state: &DroneState,
        now_ns: i64,
    ) -> Vec<MavMessage> {
        let mut due: Vec<u32> = std::mem::take(&mut self.requested);
        for (id, s) in &mut self.streams {
            if now_ns >= s.next_ns {
                due.push(*id);
                // Stay on the grid of the interval; skip missed slots.
                s.next_ns += s.interval_ns * (1 + (now_ns - s.next_ns) / s.interval_ns);
            }
        }
        let mut out: Vec<MavMessage> = due
            .into_iter()
            .filter_map(|id| self.message(id, fc, state, now_ns))
            .collect();
        for (sev, text) in fc.take_texts() {
            out.push(statustext(severity(sev), &text));
        }
        out
    }

    fn heartbeat(&self, fc: &FlightController) -> HEARTBEAT_DATA {
        let mode = fc.mode();
        let mut base = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            | MavModeFlag::MAV_MODE_FLAG_STABILIZE_ENABLED;
        if fc.armed() {
            base |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
        }
        match mode {
            Mode::Offboard | Mode::Guided => base |= MavModeFlag::MAV_MODE_FLAG_GUIDED_ENABLED,
            Mode::Hold | Mode::Takeoff | Mode::Land => {
                base |= MavModeFlag::MAV_MODE_FLAG_AUTO_ENABLED;
            }
            Mode::Stabilize | Mode::Position => {}
        }
        let (autopilot, custom_mode) = match self.autopilot {
            Autopilot::Px4 => (MavAutopilot::MAV_AUTOPILOT_PX4, mode.px4_custom_mode()),
            Autopilot::ArduPilot => (
                MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
                mode.ardupilot_custom_mode(),
            ),
        };
        HEARTBEAT_DATA {
            custom_mode,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot,
            base_mode: base,
            system_status: if fc.armed() {
                MavState::MAV_STATE_ACTIVE
            } else {
                MavState::MAV_STATE_STANDBY
            },
            mavlink_version: 3,
        }
    }

    fn message(
        &self,
        id: u32,
        fc: &FlightController,
        state: &DroneState,
        now_ns: i64,
    ) -> Option<MavMessage> {
        let boot_ms = (now_ns / 1_000_000) as u32;
        let ned_q = fc::ned_attitude(&state.attitude);
        let (roll, pitch, yaw) = ned_q.euler_angles();
        let w = state.angular_velocity;
        let (p, q, r) = (w.x as f32, -w.y as f32, -w.z as f32);
        let pos = fc::ned_from_world(&state.position, &fc.origin());
        let vel = fc::ned_vector(&state.velocity);
        Some(match id {
            HEARTBEAT_DATA::ID => MavMessage::HEARTBEAT(self.heartbeat(fc)),
            SYS_STATUS_DATA::ID => {
                let sensors = MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_GYRO
                    | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_ACCEL
                    | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_MAG
                    | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                    | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
                    | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
                    | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
                    | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
                    | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
                    | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_BATTERY;
                let b = fc.battery();
                MavMessage::SYS_STATUS(SYS_STATUS_DATA {
                    onboard_control_sensors_present: sensors,
                    onboard_control_sensors_enabled: sensors,
                    onboard_control_sensors_health: sensors,
                    voltage_battery: (b.voltage_v * 1000.0) as u16,
                    current_battery: (b.current_a * 100.0) as i16,
                    battery_remaining: b.remaining_percent().round() as i8,
                    errors_count1: fc.collisions().min(u64::from(u16::MAX)) as u16,
                    ..SYS_STATUS_DATA::DEFAULT
                })
            }
            ATTITUDE_DATA::ID => MavMessage::ATTITUDE(ATTITUDE_DATA {
                time_boot_ms: boot_ms,
                roll: roll as f32,
                pitch: pitch as f32,
                yaw: yaw as f32,
                rollspeed: p,
                pitchspeed: q,
                yawspeed: r,
            }),
            ATTITUDE_QUATERNION_DATA::ID => {
                let qq = ned_q.quaternion();
                MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
                    time_boot_ms: boot_ms,
                    q1: qq.w as f32,
                    q2: qq.i as f32,
                    q3: qq.j as f32,
                    q4: qq.k as f32,
                    rollspeed: p,
                    pitchspeed: q,
                    yawspeed: r,
                })
            }
            LOCAL_POSITION_NED_DATA::ID => {
                MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
                    time_boot_ms: boot_ms,
                    x: pos.x as f32,
                    y: pos.y as f32,
                    z: pos.z as f32,
                    vx: vel.x as f32,
                    vy: vel.y as f32,
                    vz: vel.z as f32,
                })
            }
            ODOMETRY_DATA::ID => {
                if self.autopilot != Autopilot::Px4 {
                    return None;
                }
                let qq = ned_q.quaternion();
                // Velocity in the child frame (body FRD), as PX4 sends it.
                let body_vel = ned_q.inverse() * vel;
                MavMessage::ODOMETRY(ODOMETRY_DATA {
                    time_usec: (now_ns / 1000).max(0) as u64,
                    x: pos.x as f32,
                    y: pos.y as f32,
                    z: pos.z as f32,
                    q: [qq.w as f32, qq.i as f32, qq.j as f32, qq.k as f32],
                    vx: body_vel.x as f32,
                    vy: body_vel.y as f32,
                    vz: body_vel.z as f32,
                    rollspeed: p,
                    pitchspeed: q,
                    yawspeed: r,
                    pose_covariance: [f32::NAN; 21],
                    velocity_covariance: [f32::NAN; 21],
                    frame_id: MavFrame::MAV_FRAME_LOCAL_NED,
                    child_frame_id: MavFrame::MAV_FRAME_BODY_FRD,
                })
            }
            EXTENDED_SYS_STATE_DATA::ID => {
                MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
                    vtol_state: MavVtolState::MAV_VTOL_STATE_MC,
                    landed_state: match fc.landed_state() {
                        LandedState::OnGround => MavLandedState::MAV_LANDED_STATE_ON_GROUND,
                        LandedState::Takeoff => MavLandedState::MAV_LANDED_STATE_TAKEOFF,
                        LandedState::InAir => MavLandedState::MAV_LANDED_STATE_IN_AIR,
                        LandedState::Landing => MavLandedState::MAV_LANDED_STATE_LANDING,
                    },
                })
            }
            SYSTEM_TIME_DATA::ID => MavMessage::SYSTEM_TIME(SYSTEM_TIME_DATA {
                // The simulator has no calendar date: 0 means "unknown" in MAVLink.
                time_unix_usec: 0,
                time_boot_ms: boot_ms,
            }),
            _ => return None,
        })
    }
}

/// Encodes one message as a `MAVLink` 2 frame.
pub fn encode(header: MavHeader, msg: &MavMessage) -> Vec<u8> {
    let mut buf = Vec::with_capacity(mavlink::consts::MAX_FRAME_SIZE);
    // Writing into a Vec cannot fail.
    let _ = mavlink::write_v2_msg(&mut buf, header, msg);
    buf
}

/// Decodes every message in one datagram (`MAVLink` 1 or 2), skipping frames that fail to
/// parse (unknown ids, bad CRC).
pub fn decode_all(datagram: &[u8]) -> Vec<(MavHeader, MavMessage)> {
    let mut reader = mavlink::MavlinkReader::new(datagram);
    let mut out = Vec::new();
    for _ in 0..64 {
        match reader.read_any_message::<MavMessage>() {
            Ok(m) => out.push(m),
            Err(mavlink::error::MessageReadError::Io(_)) => break,
            Err(_) => {}
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use mavlink::Message as _;

    use super::*;
    use crate::vehicle::drone::StartPose;

    fn fc(autopilot: Autopilot) -> (FlightController, DroneState) {
        let s = DroneState::at_rest(&StartPose::on_ground(1.0, 2.0, 0.0, 0.0));
        (FlightController::new(autopilot, &s), s)
    }

    fn cmd(command: MavCmd, p: [f32; 7]) -> MavMessage {
        MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: p[0],
            param2: p[1],
            param3: p[2],
            param4: p[3],
            param5: p[4],
            param6: p[5],
            param7: p[6],
            command,
            target_system: 1,
            target_component: 1,
            confirmation: 0,
        })
    }

    fn ids(msgs: &[MavMessage]) -> Vec<u32> {
        msgs.iter().map(mavlink::Message::message_id).collect()
    }

    #[test]
    fn px4_streams_from_boot_and_ardupilot_only_after_a_request() {
        let (mut f, s) = fc(Autopilot::Px4);
        let mut m = MavlinkFc::new(Autopilot::Px4);
        let first = ids(&m.telemetry(&mut f, &s, 0));
        for id in STREAMABLE {
            assert!(first.contains(&id), "{id} missing from {first:?}");
        }
        // 1 s of 500 Hz steps: 1 heartbeat, ~50 attitudes.
        let mut n = BTreeMap::<u32, usize>::new();
        for k in 1..=500 {
            for id in ids(&m.telemetry(&mut f, &s, k * 2_000_000)) {
                *n.entry(id).or_default() += 1;
            }
        }
        assert_eq!(n[&HEARTBEAT_DATA::ID], 1);
        assert_eq!(n[&ATTITUDE_DATA::ID], 50);
        assert_eq!(n[&ODOMETRY_DATA::ID], 30);

        let (mut f, s) = fc(Autopilot::ArduPilot);
        let mut m = MavlinkFc::new(Autopilot::ArduPilot);
        assert_eq!(ids(&m.telemetry(&mut f, &s, 0)), vec![HEARTBEAT_DATA::ID]);
        let req =
            MavMessage::REQUEST_DATA_STREAM(mavlink::dialects::common::REQUEST_DATA_STREAM_DATA {
                req_message_rate: 10,
                target_system: 1,
                target_component: 1,
                req_stream_id: MavDataStream::MAV_DATA_STREAM_POSITION,
                start_stop: 1,
            });
        assert!(m.handle(&req, &mut f, &s, 0).is_empty());
        let replies = m.handle(
            &cmd(
                MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
                [ODOMETRY_DATA::ID as f32, 1e5, 0.0, 0.0, 0.0, 0.0, 0.0],
            ),
            &mut f,
            &s,
            0,
        );
        assert!(
            matches!(&replies[0], MavMessage::COMMAND_ACK(a) if a.result == MavResult::MAV_RESULT_UNSUPPORTED)
        );
        let replies = m.handle(
            &cmd(
                MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
                [ATTITUDE_DATA::ID as f32, 2e5, 0.0, 0.0, 0.0, 0.0, 0.0],
            ),
            &mut f,
            &s,
            0,
        );
        assert!(
            matches!(&replies[0], MavMessage::COMMAND_ACK(a) if a.result == MavResult::MAV_RESULT_ACCEPTED)
        );
        assert_eq!(m.interval_s(ATTITUDE_DATA::ID), Some(0.2));
        let got = ids(&m.telemetry(&mut f, &s, 1_000_000_000));
        assert!(got.contains(&LOCAL_POSITION_NED_DATA::ID) && got.contains(&ATTITUDE_DATA::ID));
        assert!(!got.contains(&ODOMETRY_DATA::ID));
    }

    #[test]
    fn commands_are_acknowledged_honestly() {
        let (mut f, s) = fc(Autopilot::Px4);
        let mut m = MavlinkFc::new(Autopilot::Px4);
        let result = |r: &[MavMessage]| match &r[0] {
            MavMessage::COMMAND_ACK(a) => a.result,
            other => panic!("{other:?}"),
        };
        // Before the estimator is ready: denied, with a reason in a status text.
        let r = m.handle(
            &cmd(
                MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            ),
            &mut f,
            &s,
            0,
        );
        assert_eq!(result(&r), MavResult::MAV_RESULT_DENIED);
        let r = m.handle(
            &MavMessage::COMMAND_INT(mavlink::dialects::common::COMMAND_INT_DATA {
                command: MavCmd::MAV_CMD_DO_REPOSITION,
                target_system: 1,
                ..mavlink::dialects::common::COMMAND_INT_DATA::DEFAULT
            }),
            &mut f,
            &s,
            0,
        );
        assert_eq!(result(&r), MavResult::MAV_RESULT_UNSUPPORTED);
        let r = m.handle(&cmd(MavCmd::MAV_CMD_DO_REPOSITION, [0.0; 7]), &mut f, &s, 0);
        assert_eq!(result(&r), MavResult::MAV_RESULT_UNSUPPORTED);
        // OFFBOARD without a stream: denied (PX4 DO_SET_MODE: param2 main mode 6).
        let r = m.handle(
            &cmd(
                MavCmd::MAV_CMD_DO_SET_MODE,
                [1.0, 6.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            ),
            &mut f,
            &s,
            0,
        );
        assert_eq!(result(&r), MavResult::MAV_RESULT_DENIED);
        // MANUAL needs sticks: unsupported.
        let r = m.handle(
            &cmd(
                MavCmd::MAV_CMD_DO_SET_MODE,
                [1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            ),
            &mut f,
            &s,
            0,
        );
        assert_eq!(result(&r), MavResult::MAV_RESULT_UNSUPPORTED);
        // Land mode by SET_MODE (AUTO.LAND) while disarmed is accepted and shows in HEARTBEAT.
        let r = m.handle(
            &MavMessage::SET_MODE(SET_MODE_DATA {
                custom_mode: fc::px4::custom_mode(fc::px4::MAIN_AUTO, fc::px4::SUB_AUTO_LAND),
                target_system: 1,
                base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            }),
            &mut f,
            &s,
            0,
        );
        assert_eq!(result(&r), MavResult::MAV_RESULT_ACCEPTED);
        assert_eq!(m.heartbeat(&f).custom_mode, (4 << 16) | (6 << 24));
        // TIMESYNC: simulation time back, the requester's time echoed.
        let r = m.handle(
            &MavMessage::TIMESYNC(TIMESYNC_DATA { tc1: 0, ts1: 42 }),
            &mut f,
            &s,
            7_000_000,
        );
        assert_eq!(
            r,
            vec![MavMessage::TIMESYNC(TIMESYNC_DATA {
                tc1: 7_000_000,
                ts1: 42
            })]
        );
    }

    #[test]
    fn setpoints_follow_the_type_mask_and_the_ned_frame() {
        let origin = Vector3::new(1.0, 2.0, 0.05);
        let mut m = SET_POSITION_TARGET_LOCAL_NED_DATA {
            x: 3.0,
            y: 1.0,
            z: -1.5,
            vx: 0.5,
            yaw: 0.5,
            type_mask: PositionTargetTypemask::POSITION_TARGET_TYPEMASK_VY_IGNORE
                | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_VZ_IGNORE
                | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_AX_IGNORE
                | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_AY_IGNORE
                | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_AZ_IGNORE
                | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE,
            coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
            ..SET_POSITION_TARGET_LOCAL_NED_DATA::DEFAULT
        };
        // Hovering 1 m above the origin, facing east (NED yaw +90°, world yaw −90°).
        let state = DroneState {
            position: origin + Vector3::new(0.0, 0.0, 1.0),
            attitude: nalgebra::UnitQuaternion::from_euler_angles(
                0.0,
                0.0,
                -std::f64::consts::FRAC_PI_2,
            ),
            velocity: Vector3::zeros(),
            angular_velocity: Vector3::zeros(),
        };
        let sp = setpoint_from_mavlink(&m, &origin, &state).unwrap();
        assert_eq!(sp.position, [Some(4.0), Some(1.0), Some(1.55)]);
        assert_eq!(sp.velocity, [Some(0.5), None, None]);
        assert_eq!(sp.yaw_rad, Some(-0.5));
        assert_eq!(sp.yaw_rate_radps, None);
        m.type_mask = PositionTargetTypemask::from_bits_truncate(0b0000_1101_1111_1000);
        let sp = setpoint_from_mavlink(&m, &origin, &state).unwrap();
        assert_eq!(sp.velocity, [None; 3]);
        let close = |a: [Option<f64>; 3], b: [f64; 3]| {
            a.iter()
                .zip(b)
                .all(|(a, b)| a.is_some_and(|a| (a - b).abs() < 1e-9))
        };
        // Offsets from here, NED axes: 3 m north, 1 m east, 1.5 m up of (1, 2, 1.05).
        m.coordinate_frame = MavFrame::MAV_FRAME_LOCAL_OFFSET_NED;
        let sp = setpoint_from_mavlink(&m, &origin, &state).unwrap();
        assert!(close(sp.position, [4.0, 1.0, 2.55]), "{sp:?}");
        // Body axes, facing east: 3 m forward is east (world −y), 1 m right is south (−x).
        m.coordinate_frame = MavFrame::MAV_FRAME_BODY_OFFSET_NED;
        m.type_mask = PositionTargetTypemask::from_bits_truncate(0b0000_1101_1100_0111);
        m.vx = 1.0;
        m.vy = 0.0;
        m.vz = 0.0;
        let sp = setpoint_from_mavlink(&m, &origin, &state).unwrap();
        assert_eq!(sp.position, [None; 3]);
        assert!(close(sp.velocity, [0.0, -1.0, 0.0]), "{sp:?}");
        m.type_mask = PositionTargetTypemask::from_bits_truncate(0b0000_1101_1111_1000);
        let sp = setpoint_from_mavlink(&m, &origin, &state).unwrap();
        assert!(close(sp.position, [0.0, -1.0, 2.55]), "{sp:?}");
        m.coordinate_frame = MavFrame::MAV_FRAME_GLOBAL;
        assert!(setpoint_from_mavlink(&m, &origin, &state).is_none());
    }

    #[test]
    fn frames_round_trip_through_the_wire_format() {
        let mut m = MavlinkFc::new(Autopilot::Px4);
        let (mut f, s) = fc(Autopilot::Px4);
        let msgs = m.telemetry(&mut f, &s, 0);
        let mut datagram = Vec::new();
        for msg in &msgs {
            let h = m.next_header();
            datagram.extend(encode(h, msg));
        }
        let back = decode_all(&datagram);
        assert_eq!(back.len(), msgs.len());
        assert_eq!(back[0].0.system_id, 1);
        assert_eq!(
            back.iter().map(|(_, m)| m.message_id()).collect::<Vec<_>>(),
            ids(&msgs)
        );
        assert_eq!(back[0].1, msgs[0]);
        assert!(decode_all(&[0xfd, 1, 2, 3]).is_empty());
    }
}
