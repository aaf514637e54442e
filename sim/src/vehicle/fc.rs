//! The emulated flight controller: pure logic, stepped by simulation time.
//!
//! Its state estimate is `MuJoCo`'s truth ([`DroneState`]). Each physics step it runs cascaded
//! controllers (position → velocity → attitude → body rate) and a mixer that give the four rotor
//! thrusts. Around them sit what a real autopilot adds: arming checks, takeoff, land with
//! touchdown detection and auto-disarm, a battery model, collision reports, and the mode logic of
//! one of two behaviour dialects ([`Autopilot`]): PX4-like (OFFBOARD needs a setpoint stream;
//! offboard loss after [`OFFBOARD_LOSS_S`] triggers a failsafe) or ArduPilot-like (GUIDED,
//! takeoff by command, position targets only once flying).
//!
//! Frames: the controller works in the world frame (z up). The `MAVLink` layer converts to and
//! from local NED ([`ned_from_world`]): the local origin is the drone's start position, north is
//! world +x, east is world −y, down is world −z; NED yaw = −world yaw.

use nalgebra::{Matrix3, UnitQuaternion, Vector3};

use super::drone::{
    self, Contacts, DroneState, GRAVITY, INERTIA, MASS_KG, MAX_ROTOR_THRUST_N, YAW_TORQUE_PER_N,
};

/// How long setpoints may stop in OFFBOARD (PX4-like) before the failsafe.
pub const OFFBOARD_LOSS_S: f64 = 0.5;
/// Minimum setpoint rate for entering and staying in OFFBOARD.
pub const OFFBOARD_MIN_RATE_HZ: f64 = 2.0;
/// Armed on the ground without taking off for this long: auto-disarm (both autopilots).
pub const PREFLIGHT_DISARM_S: f64 = 10.0;
/// Seconds after boot before the estimator reports a valid position (arming refused before).
pub const ESTIMATOR_READY_S: f64 = 0.5;
/// Takeoff altitude when `MAV_CMD_NAV_TAKEOFF` gives none (PX4's `MIS_TAKEOFF_ALT`).
pub const DEFAULT_TAKEOFF_ALT_M: f64 = 2.5;
/// ArduPilot-like: a velocity-only target is dropped after this long (then hold).
pub const GUIDED_VELOCITY_TIMEOUT_S: f64 = 3.0;
/// Touchdown must hold this long before the drone counts as landed.
pub const TOUCHDOWN_CONFIRM_S: f64 = 0.4;
/// Battery capacity.
pub const BATTERY_CAPACITY_MAH: f64 = 3000.0;
/// Full, empty voltage of the 4S pack, and its internal resistance.
pub const BATTERY_FULL_V: f64 = 16.8;
/// Empty voltage of the 4S pack.
pub const BATTERY_EMPTY_V: f64 = 14.0;
const BATTERY_RESISTANCE_OHM: f64 = 0.02;
/// Current drawn at hover thrust, and by the electronics.
const HOVER_CURRENT_A: f64 = 9.0;
const IDLE_CURRENT_A: f64 = 0.5;

/// Which autopilot's behaviour the flight controller plays.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum Autopilot {
    /// PX4-like: custom main/sub modes, OFFBOARD with a setpoint stream.
    Px4,
    /// ArduPilot-like (copter): GUIDED, LAND, LOITER mode numbers.
    ArduPilot,
}

/// What a PX4-like FC does when offboard setpoints stop (`COM_OBL_ACT`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OffboardLossAction {
    /// Land where it is (`COM_OBL_ACT = 0`, PX4's default without RC).
    Land,
    /// Hold position (`COM_OBL_ACT = 1`).
    Hold,
}

/// The flight modes, shared by both dialects (their numbers are in [`Mode::px4_custom_mode`] and
/// [`Mode::ardupilot_custom_mode`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum Mode {
    /// ArduPilot STABILIZE (the boot mode; not armable here, as there is no RC).
    Stabilize,
    /// PX4 POSCTL: with no RC sticks this holds position.
    Position,
    /// Hold position: PX4 AUTO.LOITER, ArduPilot LOITER (and BRAKE).
    Hold,
    /// PX4 OFFBOARD: follow the setpoint stream.
    Offboard,
    /// ArduPilot GUIDED: follow position targets, take off by command.
    Guided,
    /// PX4 AUTO.TAKEOFF: climb to the takeoff altitude, then Hold.
    Takeoff,
    /// Land where it is, then disarm: PX4 AUTO.LAND, ArduPilot LAND.
    Land,
}

/// PX4 main modes (`px4_custom_mode.h`).
pub mod px4 {
    /// `PX4_CUSTOM_MAIN_MODE_MANUAL`.
    pub const MAIN_MANUAL: u8 = 1;
    /// `PX4_CUSTOM_MAIN_MODE_ALTCTL`.
    pub const MAIN_ALTCTL: u8 = 2;
    /// `PX4_CUSTOM_MAIN_MODE_POSCTL`.
    pub const MAIN_POSCTL: u8 = 3;
    /// `PX4_CUSTOM_MAIN_MODE_AUTO`.
    pub const MAIN_AUTO: u8 = 4;
    /// `PX4_CUSTOM_MAIN_MODE_OFFBOARD`.
    pub const MAIN_OFFBOARD: u8 = 6;
    /// `PX4_CUSTOM_SUB_MODE_AUTO_TAKEOFF`.
    pub const SUB_AUTO_TAKEOFF: u8 = 2;
    /// `PX4_CUSTOM_SUB_MODE_AUTO_LOITER`.
    pub const SUB_AUTO_LOITER: u8 = 3;
    /// `PX4_CUSTOM_SUB_MODE_AUTO_LAND`.
    pub const SUB_AUTO_LAND: u8 = 6;

    /// The `HEARTBEAT`/`SET_MODE` `custom_mode` of a main and sub mode.
    pub const fn custom_mode(main: u8, sub: u8) -> u32 {
        ((main as u32) << 16) | ((sub as u32) << 24)
    }
}

/// ArduPilot copter mode numbers.
pub mod ardupilot {
    /// STABILIZE.
    pub const STABILIZE: u32 = 0;
    /// `ALT_HOLD`.
    pub const ALT_HOLD: u32 = 2;
    /// GUIDED.
    pub const GUIDED: u32 = 4;
    /// LOITER.
    pub const LOITER: u32 = 5;
    /// RTL.
    pub const RTL: u32 = 6;
    /// LAND.
    pub const LAND: u32 = 9;
    /// BRAKE.
    pub const BRAKE: u32 = 17;
}

impl Mode {
    /// The PX4 `custom_mode` of this mode.
    pub fn px4_custom_mode(self) -> u32 {
        use px4::{
            MAIN_AUTO, MAIN_OFFBOARD, MAIN_POSCTL, SUB_AUTO_LAND, SUB_AUTO_LOITER,
            SUB_AUTO_TAKEOFF, custom_mode,
        };
        match self {
            Self::Position | Self::Stabilize => custom_mode(MAIN_POSCTL, 0),
            Self::Hold | Self::Guided => custom_mode(MAIN_AUTO, SUB_AUTO_LOITER),
            Self::Offboard => custom_mode(MAIN_OFFBOARD, 0),
            Self::Takeoff => custom_mode(MAIN_AUTO, SUB_AUTO_TAKEOFF),
            Self::Land => custom_mode(MAIN_AUTO, SUB_AUTO_LAND),
        }
    }

    /// The PX4 mode of a main and sub mode, if this FC flies it.
    pub fn from_px4(main: u8, sub: u8) -> Option<Self> {
        match (main, sub) {
            (px4::MAIN_POSCTL, _) => Some(Self::Position),
            (px4::MAIN_OFFBOARD, _) => Some(Self::Offboard),
            (px4::MAIN_AUTO, px4::SUB_AUTO_LOITER) => Some(Self::Hold),
            (px4::MAIN_AUTO, px4::SUB_AUTO_TAKEOFF) => Some(Self::Takeoff),
            (px4::MAIN_AUTO, px4::SUB_AUTO_LAND) => Some(Self::Land),
            _ => None,
        }
    }

    /// The ArduPilot copter mode number of this mode.
    pub fn ardupilot_custom_mode(self) -> u32 {
        match self {
            Self::Stabilize | Self::Position => ardupilot::STABILIZE,
            Self::Hold | Self::Takeoff => ardupilot::LOITER,
            Self::Offboard | Self::Guided => ardupilot::GUIDED,
            Self::Land => ardupilot::LAND,
        }
    }

    /// The ArduPilot copter mode of a mode number, if this FC flies it.
    pub fn from_ardupilot(number: u32) -> Option<Self> {
        match number {
            ardupilot::STABILIZE => Some(Self::Stabilize),
            ardupilot::GUIDED => Some(Self::Guided),
            ardupilot::LOITER | ardupilot::BRAKE => Some(Self::Hold),
            ardupilot::LAND => Some(Self::Land),
            _ => None,
        }
    }

    /// The name the autopilot uses for this mode.
    pub fn name(self, autopilot: Autopilot) -> &'static str {
        match (autopilot, self) {
            (Autopilot::Px4, Self::Stabilize | Self::Position) => "POSCTL",
            (Autopilot::Px4, Self::Hold | Self::Guided) => "AUTO.LOITER",
            (Autopilot::Px4, Self::Offboard) => "OFFBOARD",
            (Autopilot::Px4, Self::Takeoff) => "AUTO.TAKEOFF",
            (Autopilot::Px4, Self::Land) => "AUTO.LAND",
            (Autopilot::ArduPilot, Self::Stabilize | Self::Position) => "STABILIZE",
            (Autopilot::ArduPilot, Self::Hold | Self::Takeoff) => "LOITER",
            (Autopilot::ArduPilot, Self::Offboard | Self::Guided) => "GUIDED",
            (Autopilot::ArduPilot, Self::Land) => "LAND",
        }
    }
}

/// The landed state, as `EXTENDED_SYS_STATE` reports it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum LandedState {
    /// On the ground.
    OnGround,
    /// Taking off.
    Takeoff,
    /// Flying.
    InAir,
    /// Landing.
    Landing,
}

/// Severity of a status text (`MAV_SEVERITY` values).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Severity {
    /// `MAV_SEVERITY_CRITICAL`.
    Critical,
    /// `MAV_SEVERITY_WARNING`.
    Warning,
    /// `MAV_SEVERITY_NOTICE`.
    Notice,
    /// `MAV_SEVERITY_INFO`.
    Info,
}

/// Why the FC refused a command.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Refusal {
    /// The command is understood but not allowed now (`MAV_RESULT_DENIED`); the text says why.
    #[error("denied: {0}")]
    Denied(String),
    /// The FC does not do this (`MAV_RESULT_UNSUPPORTED`).
    #[error("unsupported: {0}")]
    Unsupported(String),
}

/// A setpoint in the world frame (z up), what `SET_POSITION_TARGET_LOCAL_NED` becomes once its
/// type mask and frame are applied. `None` fields are ignored.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Setpoint {
    /// Target position (x, y, z), each axis optional.
    pub position: [Option<f64>; 3],
    /// Target or feed-forward velocity, each axis optional.
    pub velocity: [Option<f64>; 3],
    /// Target heading about world z (radians).
    pub yaw_rad: Option<f64>,
    /// Target yaw rate about world z (rad/s), used when `yaw_rad` is `None`.
    pub yaw_rate_radps: Option<f64>,
}

/// Controller gains and limits (conservative defaults).
#[derive(Debug, Clone, Copy)]
pub struct Gains {
    /// Position P gain (1/s), horizontal and vertical.
    pub pos_p: [f64; 2],
    /// Velocity P gain (1/s), horizontal and vertical.
    pub vel_p: [f64; 2],
    /// Velocity I gain (1/s²), horizontal and vertical.
    pub vel_i: [f64; 2],
    /// Attitude P gain (1/s): roll/pitch, yaw.
    pub att_p: [f64; 2],
    /// Body-rate P gain (1/s): roll/pitch, yaw.
    pub rate_p: [f64; 2],
    /// Largest horizontal speed (m/s).
    pub max_speed_xy_mps: f64,
    /// Largest climb rate (m/s).
    pub max_climb_mps: f64,
    /// Largest descent rate (m/s).
    pub max_descent_mps: f64,
    /// Largest tilt (radians).
    pub max_tilt_rad: f64,
    /// Landing descent rate (m/s).
    pub land_speed_mps: f64,
}

impl Default for Gains {
    fn default() -> Self {
        Self {
            pos_p: [1.0, 1.2],
            vel_p: [3.0, 4.0],
            vel_i: [0.6, 1.5],
            att_p: [6.0, 3.0],
            rate_p: [20.0, 10.0],
            max_speed_xy_mps: 2.0,
            max_climb_mps: 1.0,
            max_descent_mps: 0.8,
            max_tilt_rad: 0.45,
            land_speed_mps: 0.5,
        }
    }
}

/// The battery: charge drawn by the thrust, voltage sagging with current.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Battery {
    /// Charge used so far (mAh).
    pub consumed_mah: f64,
    /// Current now (A).
    pub current_a: f64,
    /// Terminal voltage now (V).
    pub voltage_v: f64,
}

impl Battery {
    fn full() -> Self {
        Self {
            consumed_mah: 0.0,
            current_a: IDLE_CURRENT_A,
            voltage_v: BATTERY_FULL_V,
        }
    }

    /// The remaining charge in percent (0–100).
    pub fn remaining_percent(&self) -> f64 {
        (100.0 * (1.0 - self.consumed_mah / BATTERY_CAPACITY_MAH)).clamp(0.0, 100.0)
    }

    fn update(&mut self, total_thrust_n: f64, armed: bool, dt_s: f64) {
        let hover = MASS_KG * GRAVITY;
        let load = (total_thrust_n / hover).max(0.0);
        self.current_a = IDLE_CURRENT_A
            + if armed {
                HOVER_CURRENT_A * load.powf(1.5)
            } else {
                0.0
            };
        self.consumed_mah += self.current_a * dt_s / 3.6;
        let soc = self.remaining_percent() / 100.0;
        self.voltage_v = BATTERY_EMPTY_V + (BATTERY_FULL_V - BATTERY_EMPTY_V) * soc
            - self.current_a * BATTERY_RESISTANCE_OHM;
    }
}

/// Local NED (origin at `origin`) from a world position.
pub fn ned_from_world(world: &Vector3<f64>, origin: &Vector3<f64>) -> Vector3<f64> {
    let d = world - origin;
    Vector3::new(d.x, -d.y, -d.z)
}

/// World position from local NED (origin at `origin`).
pub fn world_from_ned(ned: &Vector3<f64>, origin: &Vector3<f64>) -> Vector3<f64> {
    origin + Vector3::new(ned.x, -ned.y, -ned.z)
}

/// A world-frame vector (velocity) in NED axes.
pub fn ned_vector(world: &Vector3<f64>) -> Vector3<f64> {
    Vector3::new(world.x, -world.y, -world.z)
}

/// The NED/FRD attitude of a world/FLU attitude: `q_ned = (w, x, −y, −z)`.
pub fn ned_attitude(world_from_body: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    let q = world_from_body.quaternion();
    UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q.w, q.i, -q.j, -q.k))
}

fn wrap_pi(a: f64) -> f64 {
    let mut a = a % std::f64::consts::TAU;
    if a > std::f64::consts::PI {
        a -= std::f64::consts::TAU;
    } else if a < -std::f64::consts::PI {
        a += std::f64::consts::TAU;
    }
    a
}

/// The yaw (heading about world z) of an attitude.
pub fn yaw_of(q: &UnitQuaternion<f64>) -> f64 {
    let x = q * Vector3::x();
    x.y.atan2(x.x)
}

/// The emulated flight controller.
#[derive(Debug, Clone)]
pub struct FlightController {
    autopilot: Autopilot,
    gains: Gains,
    offboard_loss: OffboardLossAction,
    /// The local origin (the start position), world frame.
    origin: Vector3<f64>,
    now_s: f64,
    armed: bool,
    armed_at_s: f64,
    has_flown_since_arming: bool,
    mode: Mode,
    landed: LandedState,
    /// Position-hold target (world) and velocity feed-forward.
    target_pos: Vector3<f64>,
    target_vel: Vector3<f64>,
    /// Which axes are position-controlled (else velocity-controlled).
    pos_ctrl: [bool; 3],
    target_yaw: f64,
    yaw_rate_sp: Option<f64>,
    takeoff_alt_z: f64,
    /// The last setpoint received (and when), and the times of recent ones.
    last_setpoint: Option<Setpoint>,
    setpoint_times: [f64; 2],
    setpoint_count: u64,
    vel_integral: Vector3<f64>,
    touchdown_since_s: Option<f64>,
    airborne_since_s: Option<f64>,
    battery: Battery,
    battery_warned: u8,
    collisions: u64,
    last_collision_report_s: f64,
    last_thrusts: [f64; 4],
    texts: Vec<(Severity, String)>,
}

impl FlightController {
    /// A disarmed FC on the ground at `start`, in the autopilot's boot mode (PX4: AUTO.LOITER,
    /// ArduPilot: STABILIZE).
    pub fn new(autopilot: Autopilot, start: &DroneState) -> Self {
        let mode = match autopilot {
            Autopilot::Px4 => Mode::Hold,
            Autopilot::ArduPilot => Mode::Stabilize,
        };
        Self {
            autopilot,
            gains: Gains::default(),
            offboard_loss: OffboardLossAction::Land,
            origin: start.position,
            now_s: 0.0,
            armed: false,
            armed_at_s: 0.0,
            has_flown_since_arming: false,
            mode,
            landed: LandedState::OnGround,
            target_pos: start.position,
            target_vel: Vector3::zeros(),
            pos_ctrl: [true; 3],
            target_yaw: yaw_of(&start.attitude),
            yaw_rate_sp: None,
            takeoff_alt_z: start.position.z,
            last_setpoint: None,
            setpoint_times: [f64::NEG_INFINITY; 2],
            setpoint_count: 0,
            vel_integral: Vector3::zeros(),
            touchdown_since_s: None,
            airborne_since_s: None,
            battery: Battery::full(),
            battery_warned: 0,
            collisions: 0,
            last_collision_report_s: f64::NEG_INFINITY,
            last_thrusts: [0.0; 4],
            texts: Vec::new(),
        }
    }

    /// Sets the PX4-like offboard-loss action (default [`OffboardLossAction::Land`]).
    pub fn set_offboard_loss_action(&mut self, action: OffboardLossAction) {
        self.offboard_loss = action;
    }

    /// The behaviour dialect.
    pub fn autopilot(&self) -> Autopilot {
        self.autopilot
    }

    /// The local NED origin (world frame): the start position.
    pub fn origin(&self) -> Vector3<f64> {
        self.origin
    }

    /// Whether the motors are armed.
    pub fn armed(&self) -> bool {
        self.armed
    }

    /// The flight mode.
    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// The landed state.
    pub fn landed_state(&self) -> LandedState {
        self.landed
    }

    /// The battery.
    pub fn battery(&self) -> Battery {
        self.battery
    }

    /// How many collisions with the world were detected (a collision lasting several steps
    /// counts once per second).
    pub fn collisions(&self) -> u64 {
        self.collisions
    }

    /// Whether the estimator has a position (after [`ESTIMATOR_READY_S`]).
    pub fn position_valid(&self) -> bool {
        self.now_s >= ESTIMATOR_READY_S
    }

    /// The thrusts of the last step.
    pub fn thrusts(&self) -> [f64; 4] {
        self.last_thrusts
    }

    /// The current position target (world frame).
    pub fn target_position(&self) -> Vector3<f64> {
        self.target_pos
    }

    /// Status texts produced since the last call (for `STATUSTEXT`).
    pub fn take_texts(&mut self) -> Vec<(Severity, String)> {
        std::mem::take(&mut self.texts)
    }

    fn say(&mut self, severity: Severity, text: impl Into<String>) {
        self.texts.push((severity, text.into()));
    }

    fn flying(&self) -> bool {
        matches!(self.landed, LandedState::InAir | LandedState::Takeoff)
    }

    fn hold_here(&mut self, state: Option<&DroneState>) {
        if let Some(s) = state {
            self.target_pos = s.position;
            self.target_yaw = yaw_of(&s.attitude);
        }
        self.target_vel = Vector3::zeros();
        self.pos_ctrl = [true; 3];
        self.yaw_rate_sp = None;
    }

    /// `MAV_CMD_COMPONENT_ARM_DISARM` with param1 = 1: the arming checks, then arm.
    pub fn arm(&mut self) -> Result<(), Refusal> {
        if self.armed {
            return Ok(());
        }
        if !self.position_valid() {
            return Err(Refusal::Denied(
                "Arming denied: no position estimate yet".into(),
            ));
        }
        if self.landed != LandedState::OnGround {
            return Err(Refusal::Denied("Arming denied: not landed".into()));
        }
        if self.battery.remaining_percent() < 10.0 {
            return Err(Refusal::Denied("Arming denied: battery too low".into()));
        }
        let armable = match self.autopilot {
            Autopilot::Px4 => match self.mode {
                Mode::Offboard => self.setpoints_streaming(),
                Mode::Land => false,
                _ => true,
            },
            Autopilot::ArduPilot => matches!(self.mode, Mode::Guided | Mode::Hold),
        };
        if !armable {
            let name = self.mode.name(self.autopilot);
            return Err(Refusal::Denied(format!(
                "Arming denied: mode {name} is not armable"
            )));
        }
        self.armed = true;
        self.armed_at_s = self.now_s;
        self.has_flown_since_arming = false;
        self.vel_integral = Vector3::zeros();
        self.touchdown_since_s = None;
        self.say(Severity::Info, "Armed");
        Ok(())
    }

    /// Disarms. Refused in the air unless `force` (param2 = 21196).
    pub fn disarm(&mut self, force: bool) -> Result<(), Refusal> {
        if !self.armed {
            return Ok(());
        }
        if self.flying() && !force {
            return Err(Refusal::Denied("Disarming denied: not landed".into()));
        }
        self.do_disarm("Disarmed");
        Ok(())
    }

    fn do_disarm(&mut self, why: &str) {
        self.armed = false;
        self.vel_integral = Vector3::zeros();
        self.say(Severity::Info, why.to_owned());
        if self.autopilot == Autopilot::Px4 && self.mode == Mode::Land {
            self.mode = Mode::Hold;
        }
    }

    /// `MAV_CMD_NAV_TAKEOFF`: climb to `altitude_m` above the local origin (`None` or NaN: the
    /// default). PX4-like switches to AUTO.TAKEOFF; ArduPilot-like needs GUIDED and stays in it.
    pub fn takeoff(&mut self, altitude_m: Option<f64>, state: &DroneState) -> Result<(), Refusal> {
        if !self.armed {
            return Err(Refusal::Denied("Takeoff denied: not armed".into()));
        }
        if self.flying() {
            return Err(Refusal::Denied("Takeoff denied: already flying".into()));
        }
        let alt = match (self.autopilot, altitude_m.filter(|a| a.is_finite())) {
            (_, Some(a)) if a > 0.0 => a,
            (Autopilot::Px4, _) => DEFAULT_TAKEOFF_ALT_M,
            (Autopilot::ArduPilot, _) => {
                return Err(Refusal::Denied("Takeoff denied: no altitude".into()));
            }
        };
        if self.autopilot == Autopilot::ArduPilot && self.mode != Mode::Guided {
            return Err(Refusal::Denied(
                "Takeoff denied: mode must be GUIDED".into(),
            ));
        }
        self.hold_here(Some(state));
        self.takeoff_alt_z = self.origin.z + alt;
        self.target_pos.z = self.takeoff_alt_z;
        if self.autopilot == Autopilot::Px4 {
            self.mode = Mode::Takeoff;
        }
        self.landed = LandedState::Takeoff;
        self.say(Severity::Info, format!("Takeoff to {alt:.2} m"));
        Ok(())
    }

    /// `MAV_CMD_NAV_LAND` (or a switch to the land mode): descend where it is, then disarm.
    pub fn land(&mut self, state: &DroneState) -> Result<(), Refusal> {
        if !self.armed {
            return Err(Refusal::Denied("Land denied: not armed".into()));
        }
        self.enter_land(state);
        Ok(())
    }

    fn enter_land(&mut self, state: &DroneState) {
        self.hold_here(Some(state));
        self.mode = Mode::Land;
        self.touchdown_since_s = None;
        if self.flying() {
            self.landed = LandedState::Landing;
        }
        self.say(Severity::Info, "Landing");
    }

    /// A mode change (`SET_MODE` or `MAV_CMD_DO_SET_MODE`).
    pub fn set_mode(&mut self, mode: Mode, state: &DroneState) -> Result<(), Refusal> {
        if mode == self.mode {
            return Ok(());
        }
        match (self.autopilot, mode) {
            (Autopilot::Px4, Mode::Offboard) => {
                if !self.setpoints_streaming() {
                    return Err(Refusal::Denied(format!(
                        "OFFBOARD denied: no setpoint stream (>= {OFFBOARD_MIN_RATE_HZ} Hz)"
                    )));
                }
                self.mode = Mode::Offboard;
                if let Some(sp) = self.last_setpoint {
                    self.apply_setpoint(&sp, state);
                }
            }
            (Autopilot::Px4, Mode::Takeoff) => return self.takeoff(None, state),
            (Autopilot::Px4, Mode::Hold | Mode::Position)
            | (Autopilot::ArduPilot, Mode::Hold | Mode::Guided) => {
                self.hold_here(Some(state));
                if self.landed == LandedState::Landing {
                    self.landed = LandedState::InAir;
                }
                self.mode = mode;
            }
            (_, Mode::Land) => {
                if self.armed {
                    self.enter_land(state);
                } else {
                    self.mode = Mode::Land;
                }
            }
            (Autopilot::ArduPilot, Mode::Stabilize) => {
                if self.armed {
                    return Err(Refusal::Denied(
                        "Mode change denied: STABILIZE needs RC, which this vehicle has none of"
                            .into(),
                    ));
                }
                self.mode = mode;
            }
            (a, m) => {
                return Err(Refusal::Unsupported(format!(
                    "mode {} is not flown by this vehicle",
                    m.name(a)
                )));
            }
        }
        let name = self.mode.name(self.autopilot);
        self.say(Severity::Info, format!("Mode {name}"));
        Ok(())
    }

    fn setpoints_streaming(&self) -> bool {
        let window = 2.0 / OFFBOARD_MIN_RATE_HZ;
        let [older, newer] = self.setpoint_times;
        self.now_s - newer <= OFFBOARD_LOSS_S && self.now_s - older <= window
    }

    /// A position target (`SET_POSITION_TARGET_LOCAL_NED`, already in world coordinates). It is
    /// recorded for the OFFBOARD stream check and followed in OFFBOARD (PX4-like) or in GUIDED
    /// once flying (ArduPilot-like). Returns whether it is being followed.
    pub fn position_target(&mut self, sp: Setpoint, state: &DroneState) -> bool {
        self.setpoint_times = [self.setpoint_times[1], self.now_s];
        self.setpoint_count += 1;
        self.last_setpoint = Some(sp);
        let follow = match self.autopilot {
            Autopilot::Px4 => self.mode == Mode::Offboard,
            Autopilot::ArduPilot => self.mode == Mode::Guided && self.armed && self.flying(),
        };
        if follow {
            self.apply_setpoint(&sp, state);
            if self.landed == LandedState::Takeoff && self.autopilot == Autopilot::ArduPilot {
                self.landed = LandedState::InAir;
            }
        }
        follow
    }

    /// How many position targets have arrived.
    pub fn setpoint_count(&self) -> u64 {
        self.setpoint_count
    }

    fn apply_setpoint(&mut self, sp: &Setpoint, state: &DroneState) {
        for axis in 0..3 {
            match (sp.position[axis], sp.velocity[axis]) {
                (Some(p), v) => {
                    self.target_pos[axis] = p;
                    self.target_vel[axis] = v.unwrap_or(0.0);
                    self.pos_ctrl[axis] = true;
                }
                (None, Some(v)) => {
                    self.target_pos[axis] = state.position[axis];
                    self.target_vel[axis] = v;
                    self.pos_ctrl[axis] = false;
                }
                (None, None) => {
                    // Keep the axis where it is.
                    if !self.pos_ctrl[axis] {
                        self.target_pos[axis] = state.position[axis];
                    }
                    self.target_vel[axis] = 0.0;
                    self.pos_ctrl[axis] = true;
                }
            }
        }
        match (sp.yaw_rad, sp.yaw_rate_radps) {
            (Some(y), _) => {
                self.target_yaw = y;
                self.yaw_rate_sp = None;
            }
            (None, Some(r)) => self.yaw_rate_sp = Some(r),
            (None, None) => self.yaw_rate_sp = None,
        }
    }

    /// One control step at simulation time `now_s` (seconds since boot) with the drone's state
    /// and contacts after the previous step; returns the four rotor thrusts (N) for the next.
    pub fn step(&mut self, now_s: f64, state: &DroneState, contacts: &Contacts) -> [f64; 4] {
        let dt = (now_s - self.now_s).clamp(0.0, 0.05);
        self.now_s = now_s;
        self.report_collision(contacts);
        self.update_landed(state, contacts);
        self.supervise(state);
        let thrusts = if self.armed {
            self.control(state, contacts, dt)
        } else {
            [0.0; 4]
        };
        let total: f64 = thrusts.iter().sum();
        self.battery.update(total, self.armed, dt);
        self.battery_warnings();
        self.last_thrusts = thrusts;
        thrusts
    }

    fn report_collision(&mut self, contacts: &Contacts) {
        if let Some((mine, other)) = &contacts.collision
            && self.now_s - self.last_collision_report_s >= 1.0
        {
            self.collisions += 1;
            self.last_collision_report_s = self.now_s;
            let text = format!("Collision: {mine} hit {other}");
            self.say(Severity::Critical, text);
        }
    }

    fn battery_warnings(&mut self) {
        let pct = self.battery.remaining_percent();
        if pct < 15.0 && self.battery_warned < 2 {
            self.battery_warned = 2;
            self.say(Severity::Critical, "Battery critical: 15% remaining");
        } else if pct < 30.0 && self.battery_warned < 1 {
            self.battery_warned = 1;
            self.say(Severity::Warning, "Battery low: 30% remaining");
        }
    }

    fn update_landed(&mut self, state: &DroneState, contacts: &Contacts) {
        let grounded = contacts.feet_on_something && state.velocity.norm() < 0.3;
        if contacts.feet_on_something {
            self.airborne_since_s = None;
        } else {
            self.airborne_since_s.get_or_insert(self.now_s);
        }
        let airborne_for = self.airborne_since_s.map_or(0.0, |t| self.now_s - t);
        match self.landed {
            LandedState::OnGround => {
                if airborne_for > 0.2 {
                    self.landed = LandedState::InAir;
                }
            }
            LandedState::Takeoff => {
                if airborne_for > 0.2 {
                    self.has_flown_since_arming = true;
                }
                if state.position.z >= self.takeoff_alt_z - 0.1 {
                    self.landed = LandedState::InAir;
                    self.say(Severity::Info, "Takeoff complete");
                    if self.autopilot == Autopilot::Px4 && self.mode == Mode::Takeoff {
                        self.mode = Mode::Hold;
                        self.target_pos.z = self.takeoff_alt_z;
                    }
                }
            }
            LandedState::InAir | LandedState::Landing => {
                if airborne_for > 0.2 {
                    self.has_flown_since_arming = true;
                }
                let descending_or_idle = self.mode == Mode::Land
                    || self.target_pos.z <= state.position.z + 0.05
                    || !self.armed;
                if grounded && descending_or_idle {
                    let since = *self.touchdown_since_s.get_or_insert(self.now_s);
                    if self.now_s - since >= TOUCHDOWN_CONFIRM_S {
                        self.landed = LandedState::OnGround;
                        self.touchdown_since_s = None;
                        self.say(Severity::Info, "Landing detected");
                        if self.armed && (self.mode == Mode::Land || self.has_flown_since_arming) {
                            self.do_disarm("Disarmed by landing");
                        }
                        self.hold_here(Some(state));
                    }
                } else {
                    self.touchdown_since_s = None;
                }
            }
        }
    }

    fn supervise(&mut self, state: &DroneState) {
        if !self.armed {
            return;
        }
        // Auto-disarm when armed on the ground and never taking off.
        if self.landed == LandedState::OnGround
            && self.now_s - self.armed_at_s > PREFLIGHT_DISARM_S
            && !self.wants_to_climb(state)
        {
            self.do_disarm("Disarmed: no takeoff within 10 s of arming");
            return;
        }
        match (self.autopilot, self.mode) {
            (Autopilot::Px4, Mode::Offboard)
                if self.now_s - self.setpoint_times[1] > OFFBOARD_LOSS_S =>
            {
                match self.offboard_loss {
                    OffboardLossAction::Land => {
                        self.say(
                            Severity::Critical,
                            "Failsafe: offboard setpoints lost for 0.5 s, landing",
                        );
                        self.enter_land(state);
                    }
                    OffboardLossAction::Hold => {
                        self.say(
                            Severity::Critical,
                            "Failsafe: offboard setpoints lost for 0.5 s, holding",
                        );
                        self.hold_here(Some(state));
                        self.mode = Mode::Hold;
                    }
                }
            }
            (Autopilot::ArduPilot, Mode::Guided)
                if self.pos_ctrl.iter().any(|p| !p)
                    && self.now_s - self.setpoint_times[1] > GUIDED_VELOCITY_TIMEOUT_S =>
            {
                self.hold_here(Some(state));
            }
            _ => {}
        }
    }

    fn wants_to_climb(&self, state: &DroneState) -> bool {
        let following = match self.autopilot {
            Autopilot::Px4 => matches!(self.mode, Mode::Offboard | Mode::Takeoff),
            Autopilot::ArduPilot => self.landed == LandedState::Takeoff,
        };
        following
            && (self.target_pos.z > state.position.z + 0.1
                || (!self.pos_ctrl[2] && self.target_vel.z > 0.05))
    }

    fn control(&mut self, state: &DroneState, contacts: &Contacts, dt: f64) -> [f64; 4] {
        let g = self.gains;
        // On the ground with nothing to climb to: idle the motors and keep the integrators clear.
        let on_ground = self.landed == LandedState::OnGround
            || (self.mode == Mode::Land && contacts.feet_on_something);
        if on_ground && !self.wants_to_climb(state) {
            self.vel_integral = Vector3::zeros();
            if self.landed == LandedState::OnGround {
                self.target_pos = state.position;
                self.target_yaw = yaw_of(&state.attitude);
            }
            return [0.05 * MASS_KG * GRAVITY / 4.0; 4];
        }
        if let Some(rate) = self.yaw_rate_sp {
            self.target_yaw = wrap_pi(self.target_yaw + rate * dt);
        }
        // Position → velocity.
        let mut vel_sp = Vector3::zeros();
        for axis in 0..3 {
            let gp = if axis < 2 { g.pos_p[0] } else { g.pos_p[1] };
            vel_sp[axis] = self.target_vel[axis]
                + if self.pos_ctrl[axis] {
                    gp * (self.target_pos[axis] - state.position[axis])
                } else {
                    0.0
                };
        }
        match self.mode {
            Mode::Land => {
                let above = state.position.z - self.origin.z;
                vel_sp.z = -if above > 1.5 {
                    g.max_descent_mps
                } else {
                    g.land_speed_mps
                };
            }
            Mode::Takeoff => vel_sp.z = vel_sp.z.min(g.max_climb_mps),
            _ => {}
        }
        let xy = vel_sp.xy().norm();
        if xy > g.max_speed_xy_mps {
            let s = g.max_speed_xy_mps / xy;
            vel_sp.x *= s;
            vel_sp.y *= s;
        }
        vel_sp.z = vel_sp.z.clamp(-g.max_descent_mps, g.max_climb_mps);
        // Velocity → acceleration (PI).
        let err = vel_sp - state.velocity;
        let mut acc = Vector3::zeros();
        for axis in 0..3 {
            let (kp, ki) = if axis < 2 {
                (g.vel_p[0], g.vel_i[0])
            } else {
                (g.vel_p[1], g.vel_i[1])
            };
            self.vel_integral[axis] = (self.vel_integral[axis] + err[axis] * dt).clamp(-2.0, 2.0);
            acc[axis] = kp * err[axis] + ki * self.vel_integral[axis];
        }
        // Acceleration → thrust vector, with the tilt limited.
        let mut force = MASS_KG * (acc + Vector3::new(0.0, 0.0, GRAVITY));
        force.z = force.z.max(0.2 * MASS_KG * GRAVITY);
        let max_xy = force.z * g.max_tilt_rad.tan();
        let fxy = force.xy().norm();
        if fxy > max_xy {
            let s = max_xy / fxy;
            force.x *= s;
            force.y *= s;
        }
        let rot = state.attitude.to_rotation_matrix();
        let body_z = rot * Vector3::z();
        let thrust = force.dot(&body_z).max(0.0);
        // Desired attitude from the thrust direction and the yaw target.
        let b3 = force.normalize();
        let heading = Vector3::new(self.target_yaw.cos(), self.target_yaw.sin(), 0.0);
        let b2 = b3.cross(&heading).normalize();
        let b1 = b2.cross(&b3);
        let rd = Matrix3::from_columns(&[b1, b2, b3]);
        let r = rot.matrix();
        // Attitude error (geometric): e_R = ½ vee(R_dᵀR − RᵀR_d).
        let e = 0.5 * (rd.transpose() * r - r.transpose() * rd);
        let e_r = Vector3::new(e[(2, 1)], e[(0, 2)], e[(1, 0)]);
        let mut rate_sp = Vector3::new(
            -g.att_p[0] * e_r.x,
            -g.att_p[0] * e_r.y,
            -g.att_p[1] * e_r.z,
        );
        rate_sp.x = rate_sp.x.clamp(-3.0, 3.0);
        rate_sp.y = rate_sp.y.clamp(-3.0, 3.0);
        rate_sp.z = rate_sp.z.clamp(-1.5, 1.5);
        // Body rates → torque.
        let w = state.angular_velocity;
        let j = Vector3::from(INERTIA);
        let rate_err = rate_sp - w;
        let jw = j.component_mul(&w);
        let torque = Vector3::new(
            j.x * g.rate_p[0] * rate_err.x,
            j.y * g.rate_p[0] * rate_err.y,
            j.z * g.rate_p[1] * rate_err.z,
        ) + w.cross(&jw);
        mix(thrust, &torque)
    }
}

/// The mixer: rotor thrusts for a collective thrust and a body torque (see
/// [`drone::rotor_positions`] and [`drone::ROTOR_SPIN`]), clamped to the motors' range.
pub fn mix(thrust: f64, torque: &Vector3<f64>) -> [f64; 4] {
    let d = drone::ARM_M / std::f64::consts::SQRT_2;
    let k = YAW_TORQUE_PER_N;
    let (t, x, y, z) = (
        thrust / 4.0,
        torque.x / (4.0 * d),
        torque.y / (4.0 * d),
        torque.z / (4.0 * k),
    );
    [t + x - y + z, t + x + y - z, t - x + y + z, t - x - y - z]
        .map(|f| f.clamp(0.0, MAX_ROTOR_THRUST_N))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::physics::Physics;
    use crate::vehicle::drone::{DroneHandles, StartPose, insert_into_mjcf};

    const ROOM: &str = r#"<mujoco>
  <option timestep="0.002" gravity="0 0 -9.81" integrator="implicitfast"/>
  <worldbody>
    <geom name="floor" type="plane" size="10 10 0.1"/>
    <geom name="wall:room:e:0" type="box" pos="0 -3 1.25" size="5 0.05 1.25"/>
  </worldbody>
</mujoco>"#;

    /// The FC flying the real `MuJoCo` drone, time stepped by hand.
    struct Rig {
        physics: Physics,
        drone: DroneHandles,
        fc: FlightController,
        t_s: f64,
    }

    impl Rig {
        fn new(autopilot: Autopilot) -> Self {
            let start = StartPose::on_ground(0.0, 0.0, 0.0, 0.0);
            let physics = Physics::from_mjcf(&insert_into_mjcf(ROOM, &start).unwrap()).unwrap();
            let drone = DroneHandles::find(&physics).unwrap();
            let fc = FlightController::new(autopilot, &DroneState::at_rest(&start));
            let mut rig = Self {
                physics,
                drone,
                fc,
                t_s: 0.0,
            };
            rig.run(1.0);
            rig
        }

        fn state(&self) -> DroneState {
            self.drone.state(&self.physics)
        }

        fn step(&mut self) {
            let state = self.state();
            let contacts = self.drone.contacts(&self.physics);
            let thrusts = self.fc.step(self.t_s, &state, &contacts);
            self.drone.set_thrusts(&mut self.physics, thrusts);
            self.physics.step();
            self.t_s += self.physics.timestep_s();
        }

        fn run(&mut self, seconds: f64) {
            let n = (seconds / self.physics.timestep_s()).round() as usize;
            for _ in 0..n {
                self.step();
            }
        }

        /// Runs while streaming a position setpoint at 20 Hz.
        fn stream(&mut self, seconds: f64, sp: Setpoint) {
            let steps_per_sp = (0.05 / self.physics.timestep_s()).round() as usize;
            let n = (seconds / self.physics.timestep_s()).round() as usize;
            for k in 0..n {
                if k % steps_per_sp == 0 {
                    let state = self.state();
                    self.fc.position_target(sp, &state);
                }
                self.step();
            }
        }
    }

    fn at(x: f64, y: f64, z: f64) -> Setpoint {
        Setpoint {
            position: [Some(x), Some(y), Some(z)],
            yaw_rad: Some(0.0),
            ..Setpoint::default()
        }
    }

    #[test]
    fn the_battery_drains_with_thrust_sags_under_load_and_warns() {
        let start = StartPose::on_ground(0.0, 0.0, 0.0, 0.0);
        let mut fc = FlightController::new(Autopilot::Px4, &DroneState::at_rest(&start));
        let hover = MASS_KG * GRAVITY;
        // Disarmed: only the electronics draw.
        fc.battery.update(0.0, false, 60.0);
        let idle = fc.battery;
        assert!((idle.current_a - IDLE_CURRENT_A).abs() < 1e-9);
        // Hovering: about 9.5 A; twice the thrust draws more than twice the current.
        let mut b = fc.battery;
        b.update(hover, true, 1.0);
        let mut b2 = fc.battery;
        b2.update(2.0 * hover, true, 1.0);
        assert!((b.current_a - 9.5).abs() < 1e-9);
        assert!(b2.current_a > 2.0 * b.current_a - IDLE_CURRENT_A);
        assert!(b2.voltage_v < b.voltage_v, "voltage sags under load");
        // 14 minutes of hover take it below 30 %: a warning, once.
        for _ in 0..(14 * 60) {
            fc.battery.update(hover, true, 1.0);
            fc.battery_warnings();
        }
        let pct = fc.battery().remaining_percent();
        assert!(pct < 35.0 && pct > 20.0, "{pct}");
        let texts = fc.take_texts();
        assert_eq!(
            texts
                .iter()
                .filter(|(_, t)| t.contains("Battery low"))
                .count(),
            usize::from(pct < 30.0)
        );
        assert!(fc.battery().voltage_v < idle.voltage_v);
    }

    #[test]
    fn the_mixer_inverts_thrust_and_torques() {
        let f = mix(9.81, &Vector3::new(0.01, -0.02, 0.003));
        let p = drone::rotor_positions();
        let total: f64 = f.iter().sum();
        let tx: f64 = (0..4).map(|i| p[i][1] * f[i]).sum();
        let ty: f64 = (0..4).map(|i| -p[i][0] * f[i]).sum();
        let tz: f64 = (0..4)
            .map(|i| drone::ROTOR_SPIN[i] * YAW_TORQUE_PER_N * f[i])
            .sum();
        assert!((total - 9.81).abs() < 1e-9);
        assert!((tx - 0.01).abs() < 1e-9 && (ty + 0.02).abs() < 1e-9 && (tz - 0.003).abs() < 1e-9);
    }

    #[test]
    fn ned_conversions_round_trip_and_flip_the_right_axes() {
        let origin = Vector3::new(1.0, 2.0, 0.05);
        let w = Vector3::new(4.0, 1.0, 1.55);
        let ned = ned_from_world(&w, &origin);
        assert_eq!(ned, Vector3::new(3.0, 1.0, -1.5));
        assert!((world_from_ned(&ned, &origin) - w).norm() < 1e-12);
        // Facing world +y (yaw +90°, left) is facing west: NED yaw −90°.
        let q = ned_attitude(&UnitQuaternion::from_euler_angles(0.0, 0.0, 1.0));
        assert!((q.euler_angles().2 + 1.0).abs() < 1e-12);
        let q = ned_attitude(&UnitQuaternion::from_euler_angles(0.2, 0.1, 0.0));
        let (r, p, _) = q.euler_angles();
        assert!((r - 0.2).abs() < 1e-12 && (p + 0.1).abs() < 1e-12);
    }

    #[test]
    fn px4_offboard_hover_holds_within_5_cm_for_5_s() {
        let mut rig = Rig::new(Autopilot::Px4);
        let sp = at(0.0, 0.0, 1.55);
        rig.stream(0.5, sp);
        let s = rig.state();
        assert!(rig.fc.set_mode(Mode::Offboard, &s).is_ok());
        rig.fc.arm().unwrap();
        rig.stream(6.0, sp);
        assert_eq!(rig.fc.landed_state(), LandedState::InAir);
        let mut worst: f64 = 0.0;
        let n = (5.0 / rig.physics.timestep_s()) as usize;
        for k in 0..n {
            if k % 25 == 0 {
                let state = rig.state();
                rig.fc.position_target(sp, &state);
            }
            rig.step();
            let e = (rig.state().position - Vector3::new(0.0, 0.0, 1.55)).norm();
            worst = worst.max(e);
        }
        assert!(worst < 0.05, "hover error up to {worst} m");
        assert!(rig.fc.battery().consumed_mah > 0.0);
        assert!(rig.fc.battery().voltage_v < BATTERY_FULL_V);
    }

    #[test]
    fn px4_refuses_offboard_without_a_stream_and_fails_safe_when_it_stops() {
        let mut rig = Rig::new(Autopilot::Px4);
        let s = rig.state();
        assert!(matches!(
            rig.fc.set_mode(Mode::Offboard, &s),
            Err(Refusal::Denied(_))
        ));
        rig.fc.arm().unwrap();
        rig.fc.takeoff(Some(1.5), &s).unwrap();
        assert_eq!(rig.fc.mode(), Mode::Takeoff);
        rig.run(5.0);
        assert_eq!(rig.fc.mode(), Mode::Hold);
        assert!((rig.state().position.z - 1.55).abs() < 0.1);
        rig.stream(0.5, at(1.0, 0.0, 1.55));
        let s = rig.state();
        rig.fc.set_mode(Mode::Offboard, &s).unwrap();
        rig.stream(4.0, at(1.0, 0.0, 1.55));
        assert!((rig.state().position - Vector3::new(1.0, 0.0, 1.55)).norm() < 0.1);
        // Silence: 0.5 s after the last setpoint (sent ≤ 0.05 s before the stream ended) the
        // FC lands by itself, then disarms on the ground.
        rig.run(0.4);
        assert_eq!(rig.fc.mode(), Mode::Offboard);
        rig.run(0.15);
        assert_eq!(rig.fc.mode(), Mode::Land);
        let texts = rig.fc.take_texts();
        assert!(
            texts.iter().any(|(_, t)| t.contains("Failsafe")),
            "{texts:?}"
        );
        rig.run(6.0);
        assert!(!rig.fc.armed());
        assert_eq!(rig.fc.landed_state(), LandedState::OnGround);
        assert!(rig.state().position.z < 0.1);
    }

    #[test]
    fn ardupilot_guided_takeoff_fly_and_land() {
        let mut rig = Rig::new(Autopilot::ArduPilot);
        let s = rig.state();
        assert!(rig.fc.arm().is_err(), "STABILIZE is not armable without RC");
        rig.fc.set_mode(Mode::Guided, &s).unwrap();
        rig.fc.arm().unwrap();
        // Position targets are ignored on the ground.
        assert!(!rig.fc.position_target(at(3.0, 0.0, 1.55), &s));
        assert!(rig.fc.takeoff(None, &s).is_err());
        rig.fc.takeoff(Some(1.5), &s).unwrap();
        rig.run(5.0);
        assert_eq!(rig.fc.landed_state(), LandedState::InAir);
        assert_eq!(rig.fc.mode(), Mode::Guided);
        assert!((rig.state().position.z - 1.55).abs() < 0.1);
        // One target is enough in GUIDED (no stream needed).
        let s = rig.state();
        assert!(rig.fc.position_target(at(3.0, 0.0, 1.55), &s));
        rig.run(6.0);
        assert!((rig.state().position - Vector3::new(3.0, 0.0, 1.55)).norm() < 0.1);
        let s = rig.state();
        rig.fc.set_mode(Mode::Land, &s).unwrap();
        rig.run(6.0);
        assert!(!rig.fc.armed());
        assert!((rig.state().position.x - 3.0).abs() < 0.15);
        assert_eq!(rig.fc.collisions(), 0);
    }

    #[test]
    fn arming_is_refused_before_the_estimator_and_in_the_air() {
        let start = StartPose::on_ground(0.0, 0.0, 0.0, 0.0);
        let mut fc = FlightController::new(Autopilot::Px4, &DroneState::at_rest(&start));
        assert!(matches!(fc.arm(), Err(Refusal::Denied(t)) if t.contains("position")));
        let mut rig = Rig::new(Autopilot::Px4);
        rig.fc.arm().unwrap();
        let s = rig.state();
        rig.fc.takeoff(Some(1.0), &s).unwrap();
        rig.run(4.0);
        assert!(rig.fc.disarm(false).is_err());
        assert!(rig.fc.armed());
        // Armed on the ground without taking off: auto-disarm after 10 s.
        let mut rig = Rig::new(Autopilot::Px4);
        rig.fc.arm().unwrap();
        rig.run(PREFLIGHT_DISARM_S + 0.5);
        assert!(!rig.fc.armed());
    }

    #[test]
    fn velocity_and_yaw_rate_setpoints_are_followed_and_a_wall_is_a_collision() {
        let mut rig = Rig::new(Autopilot::Px4);
        let s = rig.state();
        rig.fc.arm().unwrap();
        rig.fc.takeoff(Some(1.2), &s).unwrap();
        rig.run(4.0);
        let sp = Setpoint {
            position: [None, None, Some(1.25)],
            velocity: [Some(0.0), Some(-0.8), None],
            yaw_rad: None,
            yaw_rate_radps: Some(0.3),
        };
        rig.stream(0.3, sp);
        let s = rig.state();
        rig.fc.set_mode(Mode::Offboard, &s).unwrap();
        let yaw0 = yaw_of(&rig.state().attitude);
        rig.stream(2.0, sp);
        let s = rig.state();
        assert!((s.velocity.y + 0.8).abs() < 0.15, "{s:?}");
        assert!(wrap_pi(yaw_of(&s.attitude) - yaw0) > 0.3, "{s:?}");
        // Keep flying at the wall at y = −3.
        rig.stream(4.0, sp);
        assert!(rig.fc.collisions() >= 1);
        let texts = rig.fc.take_texts();
        assert!(
            texts.iter().any(|(_, t)| t.contains("Collision")),
            "{texts:?}"
        );
    }
}
