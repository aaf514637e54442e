//! The drone simulator standing alone: a scene with the drone in it, its flight controller,
//! the simulation clock, and the `MAVLink` 2 link over UDP on 127.0.0.1.
//!
//! In process:
//! ```no_run
//! use std::sync::atomic::AtomicBool;
//! use gta_sim::clock::{Pacer, Pacing};
//! use gta_sim::serve::{DroneSim, MavlinkUdp, SceneSpec, Server};
//! use gta_sim::vehicle::fc::Autopilot;
//!
//! let sim = DroneSim::new(&SceneSpec::Seed(3), Autopilot::Px4)?;
//! let link = MavlinkUdp::bind(
//!     "127.0.0.1:0".parse()?,            // where the FC listens
//!     Some("127.0.0.1:14540".parse()?),  // where it streams to
//!     Autopilot::Px4,
//! )?;
//! let mut server = Server::new(sim, link);
//! let stop = AtomicBool::new(false);
//! server.run(&mut Pacer::new(Pacing::RealTime { speed: 1.0 }), &stop, Some(60.0))?;
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
//! Or on its own thread: [`spawn`] with a [`ServeConfig`] returns a [`RunningServer`] with the
//! bound address; [`RunningServer::stop`] ends it and returns the [`RunReport`] (the truth).
//!
//! [`DroneSim`] alone (no UDP) steps the physics and the FC by hand: [`DroneSim::step`],
//! [`DroneSim::state`], [`DroneSim::fc_mut`] for commands.
//!
//! Like PX4 SITL on its companion port, the FC sends its stream to the configured target and
//! also to every address that has sent it a message (so a client that talks first is answered
//! without configuration).

use std::io;
use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};

use nalgebra::Vector3;

use crate::clock::{Pacer, SimClock};
use crate::control::{self, ControlError, ControlHandle, Controller, Status, Steppable};
use crate::mavlink_fc::{self, MavlinkFc};
use crate::physics::{self, Physics};
use crate::truth::{NavGrid, Vehicle};
use crate::vehicle::drone::{self, Contacts, DroneHandles, DroneState, StartPose};
use crate::vehicle::fc::{Autopilot, FlightController};
use crate::world::{self, generate_house, mjcf};

/// Errors from setting up or running the drone simulator.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The scene name is not one this simulator knows.
    #[error(
        "unknown scene {0:?}: use a seed (3, gta:seed:3), a two-storey house (3:2f, gta:seed:3:2f), \"empty\", an MJCF file.xml or a mesh scene file.obj"
    )]
    UnknownScene(String),
    /// The scene file could not be read.
    #[error("reading the scene file {0}: {1}")]
    SceneFile(std::path::PathBuf, #[source] io::Error),
    /// The scene has no place to start the drone.
    #[error("scene {0} has no navigable start point for the drone")]
    NoStart(String),
    /// A mesh scene (OBJ) could not be loaded; the message names the file and line.
    #[error("mesh scene: {0}")]
    Mesh(#[from] world::mesh_scene::Error),
    /// The scene has no ground truth for a vehicle that needs it (the rover plans on its grid).
    #[error("scene {0} has no ground-truth grid (the rover needs a seeded house or a mesh scene)")]
    NoGrid(String),
    /// Building the drone into the scene failed.
    #[error(transparent)]
    Drone(#[from] drone::Error),
    /// `MuJoCo` rejected the model.
    #[error(transparent)]
    Physics(#[from] physics::Error),
    /// The UDP socket failed.
    #[error("MAVLink UDP: {0}")]
    Io(#[from] io::Error),
    /// The ROS 2 side could not start.
    #[error("ROS 2: {0}")]
    Ros(#[source] crate::ros2::drone::Error),
}

/// Which world the drone flies in.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SceneSpec {
    /// A flat floor, 40 m × 40 m, nothing on it; the drone starts at the origin facing +x.
    Empty,
    /// The procedural house of a seed; the drone starts in the first room (the hallway).
    Seed(u64),
    /// The seed's house with a second storey (`gta:seed:N:2f`, see [`world::storey`]); the
    /// drone starts on the ground floor in the first room. `None` from the generator (no room
    /// for a stair) is [`Error::NoStart`].
    TwoStorey(u64),
    /// An MJCF file (any `MuJoCo` world with a `<worldbody>`); the drone starts at the origin.
    File(std::path::PathBuf),
    /// A mesh scene: an OBJ file with its `.mtl` and `FILE.gta.json` sidecar
    /// ([`world::mesh_scene`]); the vehicle starts at the navigable point nearest the middle of
    /// the first annotated room (without rooms: of the whole mesh).
    Mesh(std::path::PathBuf),
}

impl std::str::FromStr for SceneSpec {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s == "empty" {
            return Ok(Self::Empty);
        }
        if std::path::Path::new(s)
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("xml"))
        {
            return Ok(Self::File(s.into()));
        }
        if world::mesh_scene::is_mesh_scene_id(s) {
            return Ok(Self::Mesh(s.into()));
        }
        let digits = s.strip_prefix(world::SEED_SCENE_PREFIX).unwrap_or(s);
        if let Some(seed) = digits.strip_suffix(":2f") {
            return seed
                .parse()
                .map(Self::TwoStorey)
                .map_err(|_| Error::UnknownScene(s.to_owned()));
        }
        digits
            .parse()
            .map(Self::Seed)
            .map_err(|_| Error::UnknownScene(s.to_owned()))
    }
}

impl SceneSpec {
    /// The scene id (`empty`, `gta:seed:N`).
    pub fn id(&self) -> String {
        match self {
            Self::Empty => "empty".into(),
            Self::Seed(n) => format!("{}{n}", world::SEED_SCENE_PREFIX),
            Self::TwoStorey(n) => world::storey::scene_id(*n),
            Self::File(path) => format!("file:{}", path.display()),
            Self::Mesh(path) => path.display().to_string(),
        }
    }

    /// The scene's MJCF (without a vehicle), `vehicle`'s ground-floor navigability grid (`None`
    /// for `empty` and MJCF files, which have no ground truth) and the default start `[x, y]`
    /// on the floor at z 0. In a two-storey house the rover's grid is its ground floor's, where
    /// the stair's steps are obstacles (it cannot climb them).
    pub fn world(&self, vehicle: Vehicle) -> Result<SceneWorld, Error> {
        match self {
            Self::Empty => Ok(SceneWorld {
                mjcf: EMPTY_MJCF.to_owned(),
                grid: None,
                start: [0.0, 0.0],
            }),
            Self::Seed(seed) => {
                let scene = generate_house(*seed);
                let grid = NavGrid::new(&scene, vehicle);
                let start = scene
                    .rooms
                    .iter()
                    .find_map(|room| grid.navigable_point_in(&room.interior))
                    .ok_or_else(|| Error::NoStart(scene.scene_id.clone()))?;
                Ok(SceneWorld {
                    mjcf: mjcf::write_mjcf(&scene),
                    grid: Some(grid),
                    start,
                })
            }
            Self::TwoStorey(seed) => {
                let house = world::storey::generate_two_storey_house(*seed)
                    .ok_or_else(|| Error::NoStart(world::storey::scene_id(*seed)))?;
                let truth = world::storey::StoreyTruth::new(&house);
                let grid = truth.grid(vehicle, 0).clone();
                let start = house
                    .scene
                    .rooms
                    .iter()
                    .filter(|r| r.level == 0)
                    .find_map(|room| grid.navigable_point_in(&room.interior))
                    .ok_or_else(|| Error::NoStart(house.scene.scene_id.clone()))?;
                Ok(SceneWorld {
                    mjcf: mjcf::write_mjcf(&house.scene),
                    grid: Some(grid),
                    start,
                })
            }
            Self::File(path) => Ok(SceneWorld {
                mjcf: std::fs::read_to_string(path)
                    .map_err(|e| Error::SceneFile(path.clone(), e))?,
                grid: None,
                start: [0.0, 0.0],
            }),
            Self::Mesh(path) => {
                let scene = world::mesh_scene::load(path)?;
                let grid = world::mesh_scene::nav_grid(&scene, vehicle, crate::truth::CELL_M);
                let start = scene
                    .start_point(&grid)
                    .ok_or_else(|| Error::NoStart(scene.scene_id.clone()))?;
                Ok(SceneWorld {
                    mjcf: world::mesh_scene::write_mjcf(&scene, ""),
                    grid: Some(grid),
                    start,
                })
            }
        }
    }

    /// The scene's MJCF (without the drone) and where the drone starts.
    pub fn build(&self) -> Result<(String, StartPose), Error> {
        let w = self.world(Vehicle::Drone)?;
        Ok((
            w.mjcf,
            StartPose::on_ground(w.start[0], w.start[1], 0.0, 0.0),
        ))
    }
}

/// A scene ready for a vehicle: see [`SceneSpec::world`].
#[derive(Debug, Clone)]
pub struct SceneWorld {
    /// The scene's MJCF, without a vehicle.
    pub mjcf: String,
    /// The vehicle's navigability grid on the ground floor, when the scene has ground truth.
    pub grid: Option<NavGrid>,
    /// The default start `[x, y]` (on the floor, z 0).
    pub start: [f64; 2],
}

/// The empty scene: a floor plane and a light.
const EMPTY_MJCF: &str = r#"<mujoco model="empty">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" gravity="0 0 -9.81" integrator="implicitfast"/>
  <visual>
    <global offwidth="640" offheight="480"/>
    <quality shadowsize="0" offsamples="0"/>
    <map znear="0.01" zfar="60"/>
  </visual>
  <worldbody>
    <light name="sun" pos="0 0 10" dir="0 0 -1" directional="true" castshadow="false"/>
    <geom name="floor" type="plane" size="20 20 0.1" rgba="0.5 0.5 0.5 1"/>
  </worldbody>
</mujoco>
"#;

/// The drone in its world: physics, flight controller and clock, stepped together.
#[derive(Debug)]
pub struct DroneSim {
    physics: Physics,
    drone: DroneHandles,
    fc: FlightController,
    clock: SimClock,
    start: StartPose,
    scene_id: String,
}

impl DroneSim {
    /// The drone in a scene, on the ground at the scene's start pose, disarmed.
    pub fn new(scene: &SceneSpec, autopilot: Autopilot) -> Result<Self, Error> {
        Self::with_start(scene, autopilot, None)
    }

    /// Like [`DroneSim::new`], with the start pose overridden (`None`: the scene's own).
    pub fn with_start(
        scene: &SceneSpec,
        autopilot: Autopilot,
        start: Option<StartPose>,
    ) -> Result<Self, Error> {
        let (xml, scene_start) = scene.build()?;
        Self::from_mjcf(&xml, start.unwrap_or(scene_start), autopilot, scene.id())
    }

    /// The drone inserted at `start` into any MJCF world.
    pub fn from_mjcf(
        mjcf: &str,
        start: StartPose,
        autopilot: Autopilot,
        scene_id: String,
    ) -> Result<Self, Error> {
        let xml = drone::insert_into_mjcf(mjcf, &start)?;
        let physics = Physics::from_mjcf(&xml)?;
        let drone = DroneHandles::find(&physics)?;
        let clock = SimClock::new(physics.timestep_s());
        let fc = FlightController::new(autopilot, &DroneState::at_rest(&start));
        Ok(Self {
            physics,
            drone,
            fc,
            clock,
            start,
            scene_id,
        })
    }

    /// One physics step: the FC computes thrusts from the current state, physics advances, the
    /// clock advances.
    pub fn step(&mut self) {
        let state = self.state();
        let contacts = self.contacts();
        let thrusts = self.fc.step(self.clock.now_s(), &state, &contacts);
        self.drone.set_thrusts(&mut self.physics, thrusts);
        self.physics.step();
        self.clock.advance();
    }

    /// The drone's true state.
    pub fn state(&self) -> DroneState {
        self.drone.state(&self.physics)
    }

    /// What the drone touches.
    pub fn contacts(&self) -> Contacts {
        self.drone.contacts(&self.physics)
    }

    /// The flight controller.
    pub fn fc(&self) -> &FlightController {
        &self.fc
    }

    /// The flight controller, for commands.
    pub fn fc_mut(&mut self) -> &mut FlightController {
        &mut self.fc
    }

    /// The flight controller and the drone's state together (for command handlers).
    pub fn fc_and_state(&mut self) -> (&mut FlightController, DroneState) {
        let state = self.drone.state(&self.physics);
        (&mut self.fc, state)
    }

    /// The simulation clock.
    pub fn clock(&self) -> &SimClock {
        &self.clock
    }

    /// Where the drone started (the local NED origin).
    pub fn start(&self) -> &StartPose {
        &self.start
    }

    /// The scene id.
    pub fn scene_id(&self) -> &str {
        &self.scene_id
    }

    /// The physics (cameras render from it; the drone camera is [`drone::CAMERA`]).
    pub fn physics(&self) -> &Physics {
        &self.physics
    }

    /// The physics, mutably (renderers need it).
    pub fn physics_mut(&mut self) -> &mut Physics {
        &mut self.physics
    }
}

/// The `MAVLink` 2 link over UDP.
#[derive(Debug)]
pub struct MavlinkUdp {
    socket: UdpSocket,
    target: Option<SocketAddr>,
    peers: Vec<SocketAddr>,
    mav: MavlinkFc,
    buf: Vec<u8>,
    received: u64,
    sent: u64,
    /// The sequence number of the last message received.
    last_peer_sequence: Option<u8>,
}

impl MavlinkUdp {
    /// Binds the FC's socket at `listen` (port 0: any free port) and streams to `target`.
    pub fn bind(
        listen: SocketAddr,
        target: Option<SocketAddr>,
        autopilot: Autopilot,
    ) -> io::Result<Self> {
        let socket = UdpSocket::bind(listen)?;
        socket.set_nonblocking(true)?;
        Ok(Self {
            socket,
            target,
            peers: Vec::new(),
            mav: MavlinkFc::new(autopilot),
            buf: vec![0; 65_536],
            received: 0,
            last_peer_sequence: None,
            sent: 0,
        })
    }

    /// Where the FC listens.
    pub fn local_addr(&self) -> io::Result<SocketAddr> {
        self.socket.local_addr()
    }

    /// Where the FC streams to: the target and every peer that has talked to it.
    pub fn destinations(&self) -> Vec<SocketAddr> {
        let mut out: Vec<SocketAddr> = self.target.into_iter().collect();
        for p in &self.peers {
            if !out.contains(p) {
                out.push(*p);
            }
        }
        out
    }

    /// Messages received and sent so far.
    pub fn counts(&self) -> (u64, u64) {
        (self.received, self.sent)
    }

    /// The protocol side (stream intervals).
    pub fn mavlink(&self) -> &MavlinkFc {
        &self.mav
    }

    fn send(&mut self, msgs: &[mavlink::dialects::common::MavMessage]) -> io::Result<()> {
        if msgs.is_empty() {
            return Ok(());
        }
        let dests = self.destinations();
        for msg in msgs {
            let frame = mavlink_fc::encode(self.mav.next_header(), msg);
            for d in &dests {
                match self.socket.send_to(&frame, d) {
                    Ok(_) => {}
                    // Nobody listening (yet), or the kernel's buffer is full: drop, like UDP.
                    Err(e)
                        if matches!(
                            e.kind(),
                            io::ErrorKind::ConnectionRefused | io::ErrorKind::WouldBlock
                        ) => {}
                    Err(e) => return Err(e),
                }
            }
            self.sent += 1;
        }
        Ok(())
    }

    /// Reads every datagram waiting, handles its messages and sends the replies.
    pub fn poll(&mut self, sim: &mut DroneSim) -> io::Result<()> {
        loop {
            let (n, from) = match self.socket.recv_from(&mut self.buf) {
                Ok(x) => x,
                Err(e)
                    if matches!(
                        e.kind(),
                        io::ErrorKind::WouldBlock | io::ErrorKind::ConnectionRefused
                    ) =>
                {
                    return Ok(());
                }
                Err(e) => return Err(e),
            };
            if !self.peers.contains(&from) {
                self.peers.push(from);
            }
            let now_ns = sim.clock().now_ns();
            let mut replies = Vec::new();
            for (h, msg) in mavlink_fc::decode_all(&self.buf[..n]) {
                self.received += 1;
                self.last_peer_sequence = Some(h.sequence);
                let (fc, state) = sim.fc_and_state();
                replies.extend(self.mav.handle(&msg, fc, &state, now_ns));
            }
            self.send(&replies)?;
        }
    }

    /// Sends the telemetry due now.
    pub fn publish(&mut self, sim: &mut DroneSim) -> io::Result<()> {
        let now_ns = sim.clock().now_ns();
        let (fc, state) = sim.fc_and_state();
        let msgs = self.mav.telemetry(fc, &state, now_ns);
        self.send(&msgs)
    }
}

/// One sample of the drone's true trajectory.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct TruthSample {
    /// Simulation time (s).
    pub t_s: f64,
    /// World position (m, z up).
    pub position: [f64; 3],
    /// Local NED position (m), as `LOCAL_POSITION_NED` reports it.
    pub ned: [f64; 3],
    /// Heading about world z (radians, counter-clockwise from +x; NED yaw is its negative).
    pub yaw_rad: f64,
    /// Whether the motors were armed.
    pub armed: bool,
}

/// What a run did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RunReport {
    /// The scene id.
    pub scene: String,
    /// The start pose (the local NED origin).
    pub start: StartPose,
    /// Simulation time at the end (s).
    pub sim_s: f64,
    /// Physics steps taken.
    pub steps: u64,
    /// `MAVLink` messages received and sent.
    pub messages_received: u64,
    /// `MAVLink` messages sent (each to every destination).
    pub messages_sent: u64,
    /// Collisions the FC detected.
    pub collisions: u64,
    /// Camera frames published over ROS 2 (0 without [`Server::with_ros`]).
    pub camera_frames: u64,
    /// The true trajectory at 10 Hz.
    pub trajectory: Vec<TruthSample>,
}

/// The drone simulator with its `MAVLink` link (and, optionally, its ROS 2 side).
#[derive(Debug)]
pub struct Server {
    sim: DroneSim,
    link: MavlinkUdp,
    ros: Option<crate::ros2::drone::DroneRos>,
    trajectory: Vec<TruthSample>,
}

/// Truth is sampled every this many seconds of simulation time.
const TRUTH_PERIOD_NS: i64 = 100_000_000;

impl Server {
    /// A server for a simulator and a link.
    pub fn new(sim: DroneSim, link: MavlinkUdp) -> Self {
        Self {
            sim,
            link,
            ros: None,
            trajectory: Vec::new(),
        }
    }

    /// Also publishes `/clock`, `/tf` and the camera over ROS 2 (see [`crate::ros2::drone`]),
    /// stepped with the physics.
    #[must_use]
    pub fn with_ros(mut self, ros: crate::ros2::drone::DroneRos) -> Self {
        self.ros = Some(ros);
        self
    }

    /// The simulator.
    pub fn sim(&self) -> &DroneSim {
        &self.sim
    }

    /// The link.
    pub fn link(&self) -> &MavlinkUdp {
        &self.link
    }

    /// One step: messages in, the camera frame due (with ROS 2), physics and FC, telemetry and
    /// `/clock` out, truth sampled.
    pub fn step(&mut self) -> io::Result<()> {
        self.link.poll(&mut self.sim)?;
        if let Some(ros) = self.ros.as_mut() {
            ros.before_step(&mut self.sim).map_err(io::Error::other)?;
        }
        self.sim.step();
        self.link.publish(&mut self.sim)?;
        if let Some(ros) = self.ros.as_mut() {
            ros.after_step(&self.sim);
        }
        let now = self.sim.clock().now_ns();
        if now % TRUTH_PERIOD_NS < self.sim.clock().step_ns() {
            let s = self.sim.state();
            let origin = Vector3::from(self.sim.start().position);
            let ned = crate::vehicle::fc::ned_from_world(&s.position, &origin);
            self.trajectory.push(TruthSample {
                t_s: self.sim.clock().now_s(),
                position: s.position.into(),
                ned: ned.into(),
                yaw_rad: crate::vehicle::fc::yaw_of(&s.attitude),
                armed: self.sim.fc().armed(),
            });
        }
        Ok(())
    }

    /// Runs until `stop` is set or `until_s` of simulation time, paced by `pacer`.
    pub fn run(
        &mut self,
        pacer: &mut Pacer,
        stop: &AtomicBool,
        until_s: Option<f64>,
    ) -> io::Result<RunReport> {
        let (mut controller, _handle) = Controller::new(pacer.pacing());
        self.run_controlled(&mut controller, stop, until_s)
    }

    /// Runs until `stop` is set or `until_s` of simulation time, paused, stepped and paced as
    /// `controller` says (see [`crate::control`]).
    pub fn run_controlled(
        &mut self,
        controller: &mut Controller,
        stop: &AtomicBool,
        until_s: Option<f64>,
    ) -> io::Result<RunReport> {
        control::run(self, controller, stop, until_s.map(|s| (s * 1e9) as i64))?;
        Ok(self.report())
    }

    /// The report of the run so far.
    pub fn report(&self) -> RunReport {
        let (messages_received, messages_sent) = self.link.counts();
        RunReport {
            scene: self.sim.scene_id().to_owned(),
            start: *self.sim.start(),
            sim_s: self.sim.clock().now_s(),
            steps: self.sim.clock().steps(),
            messages_received,
            messages_sent,
            collisions: self.sim.fc().collisions(),
            camera_frames: self
                .ros
                .as_ref()
                .map_or(0, crate::ros2::drone::DroneRos::frames),
            trajectory: self.trajectory.clone(),
        }
    }
}

impl Steppable for Server {
    type Error = io::Error;

    fn step(&mut self) -> io::Result<()> {
        Server::step(self)
    }

    /// Paused: keep answering the link, do not advance time.
    fn idle(&mut self) -> io::Result<()> {
        self.link.poll(&mut self.sim)
    }

    fn keepalive(&mut self) -> io::Result<()> {
        if let Some(ros) = self.ros.as_ref() {
            ros.publish_clock(self.sim.clock().now_ns());
        }
        Ok(())
    }

    fn now_ns(&self) -> i64 {
        self.sim.clock().now_ns()
    }

    fn steps(&self) -> u64 {
        self.sim.clock().steps()
    }

    fn pose(&self) -> ([f64; 3], f64) {
        let s = self.sim.state();
        (s.position.into(), crate::vehicle::fc::yaw_of(&s.attitude))
    }

    fn lockstep_info(&self) -> Option<control::LockstepInfo> {
        let (received, sent) = self.link.counts();
        Some(control::LockstepInfo {
            messages_received: received,
            last_robot_sequence: self.link.last_peer_sequence,
            last_sequence: (sent > 0).then(|| self.link.mav.next_sequence().wrapping_sub(1)),
            last_frame_ns: self
                .ros
                .as_ref()
                .and_then(crate::ros2::drone::DroneRos::last_frame_ns),
            ..control::LockstepInfo::default()
        })
    }
}

/// Everything [`spawn`] needs to run the drone simulator on its own thread.
#[derive(Debug, Clone)]
pub struct ServeConfig {
    /// The world.
    pub scene: SceneSpec,
    /// The flight controller's behaviour.
    pub autopilot: Autopilot,
    /// The start pose (`None`: the scene's).
    pub start: Option<StartPose>,
    /// Where the FC listens (port 0: any free port).
    pub listen: SocketAddr,
    /// Where the FC streams to (it also answers whoever talks to it).
    pub target: Option<SocketAddr>,
    /// Real time × speed, as fast as possible, or paused.
    pub pacing: crate::clock::Pacing,
    /// The PX4-like offboard-loss action.
    pub offboard_loss: crate::vehicle::fc::OffboardLossAction,
    /// Stop after this much simulation time (`None`: until [`RunningServer::stop`]).
    pub until_s: Option<f64>,
    /// Also serve the control line protocol ([`crate::control`]) on this loopback TCP address
    /// (port 0: any free port; [`RunningServer::control_addr`]). The in-process handle works
    /// without it.
    pub control: Option<SocketAddr>,
    /// Also speak ROS 2 as `gta-sim serve --ros-domain` does (`None`: `MAVLink` only).
    pub ros: Option<RosConfig>,
}

/// The drone's ROS 2 side in [`spawn`]: the same as `gta-sim serve --ros-domain N --camera …`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RosConfig {
    /// The DDS domain id (the participant stays on 127.0.0.1).
    pub domain: u16,
    /// The camera stream (`None`: `/clock` and `/tf` only).
    pub camera: Option<crate::ros2::server::CameraOptions>,
}

impl ServeConfig {
    /// The defaults of `gta-sim serve`: real time, listening on any free loopback port, no
    /// target (answers whoever talks first), offboard loss → land.
    pub fn new(scene: SceneSpec, autopilot: Autopilot) -> Self {
        Self {
            scene,
            autopilot,
            start: None,
            listen: SocketAddr::from(([127, 0, 0, 1], 0)),
            target: None,
            pacing: crate::clock::Pacing::RealTime { speed: 1.0 },
            offboard_loss: crate::vehicle::fc::OffboardLossAction::Land,
            until_s: None,
            control: None,
            ros: None,
        }
    }
}

/// A drone simulator running on its own thread (see [`spawn`]).
#[derive(Debug)]
pub struct RunningServer {
    /// Where the FC listens.
    pub mavlink_addr: SocketAddr,
    /// Where the drone started (the local NED origin).
    pub start: StartPose,
    /// Where the control line protocol listens (with [`ServeConfig::control`]).
    pub control_addr: Option<SocketAddr>,
    control: ControlHandle,
    stop: std::sync::Arc<AtomicBool>,
    thread: std::thread::JoinHandle<Result<RunReport, Error>>,
    control_thread: Option<std::thread::JoinHandle<()>>,
}

impl RunningServer {
    /// Whether the simulator has stopped by itself (`until_s` reached, or an error).
    pub fn is_finished(&self) -> bool {
        self.thread.is_finished()
    }

    /// The handle that pauses, steps and paces the simulator (see [`crate::control`]).
    pub fn control(&self) -> &ControlHandle {
        &self.control
    }

    /// Stops advancing simulation time; returns the frozen status.
    pub fn pause(&self) -> Result<Status, ControlError> {
        self.control.pause()
    }

    /// Advances again at the set speed.
    pub fn resume(&self) -> Result<Status, ControlError> {
        self.control.resume()
    }

    /// While paused: exactly `n` physics steps; returns the status after them.
    pub fn step(&self, n: u64) -> Result<Status, ControlError> {
        self.control.step(n)
    }

    /// Simulation time, pause state, speed and the drone's pose.
    pub fn status(&self) -> Result<Status, ControlError> {
        self.control.status()
    }

    /// Real time × `speed` (`f64::INFINITY`: as fast as possible).
    pub fn set_speed(&self, speed: f64) -> Result<Status, ControlError> {
        self.control.set_speed(speed)
    }

    /// Stops the simulator and returns its run report.
    pub fn stop(self) -> Result<RunReport, Error> {
        self.stop.store(true, Ordering::Relaxed);
        let report = self
            .thread
            .join()
            .unwrap_or_else(|_| Err(Error::Io(io::Error::other("the simulator thread panicked"))));
        if let Some(t) = self.control_thread {
            let _ = t.join();
        }
        report
    }
}

/// Builds the drone simulator and runs it on a new thread (`MuJoCo`'s state stays on it); returns
/// once the socket is bound, with its address.
pub fn spawn(config: ServeConfig) -> Result<RunningServer, Error> {
    let stop = std::sync::Arc::new(AtomicBool::new(false));
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let thread_stop = std::sync::Arc::clone(&stop);
    let (mut controller, control_handle) = Controller::new(config.pacing);
    let (control_addr, control_thread) = match config.control {
        Some(addr) => {
            let listener = control::bind(addr)?;
            let local = listener.local_addr()?;
            let thread = control::serve_tcp(
                listener,
                control_handle.clone(),
                std::sync::Arc::clone(&stop),
            )?;
            (Some(local), Some(thread))
        }
        None => (None, None),
    };
    let thread = std::thread::Builder::new()
        .name("gta-sim-drone".into())
        .spawn(move || {
            let setup = (|| {
                let mut sim = DroneSim::with_start(&config.scene, config.autopilot, config.start)?;
                sim.fc_mut().set_offboard_loss_action(config.offboard_loss);
                let link = MavlinkUdp::bind(config.listen, config.target, config.autopilot)?;
                Ok::<_, Error>((sim, link))
            })();
            let (sim, link) = match setup {
                Ok(x) => x,
                Err(e) => {
                    let text = e.to_string();
                    let _ = ready_tx.send(Err(e));
                    return Err(Error::Io(io::Error::other(text)));
                }
            };
            let mut server = Server::new(sim, link);
            if let Some(ros) = config.ros {
                // The renderer is not `Send`: the ROS 2 side is made here, on the physics thread.
                let made = crate::ros2::node::loopback_context(ros.domain)
                    .map_err(crate::ros2::drone::Error::from)
                    .and_then(|context| {
                        crate::ros2::drone::DroneRos::new(&context, server.sim(), ros.camera)
                    });
                match made {
                    Ok(r) => server = server.with_ros(r),
                    Err(e) => {
                        let text = e.to_string();
                        let _ = ready_tx.send(Err(Error::Ros(e)));
                        return Err(Error::Io(io::Error::other(text)));
                    }
                }
            }
            let addr = server.link().local_addr()?;
            let _ = ready_tx.send(Ok((addr, *server.sim().start())));
            Ok(server.run_controlled(&mut controller, &thread_stop, config.until_s)?)
        })?;
    let fail = |e: Error| {
        stop.store(true, Ordering::Relaxed);
        if let Some(t) = &control_thread {
            while !t.is_finished() {
                std::thread::sleep(std::time::Duration::from_millis(10));
            }
        }
        Err(e)
    };
    match ready_rx.recv() {
        Ok(Ok((mavlink_addr, start))) => Ok(RunningServer {
            mavlink_addr,
            start,
            control_addr,
            control: control_handle,
            stop,
            thread,
            control_thread,
        }),
        Ok(Err(e)) => {
            let _ = thread.join();
            fail(e)
        }
        Err(_) => fail(Error::Io(io::Error::other(
            "the simulator thread ended before binding its socket",
        ))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vehicle::fc::{LandedState, Mode};

    #[test]
    fn the_same_commands_at_the_same_steps_give_the_same_flight() {
        let fly = || {
            let mut sim = DroneSim::new(&SceneSpec::Seed(5), Autopilot::Px4).unwrap();
            let mut out = Vec::new();
            for k in 0..4000 {
                if k == 300 {
                    let (fc, s) = sim.fc_and_state();
                    fc.arm().unwrap();
                    fc.takeoff(Some(1.0), &s).unwrap();
                }
                sim.step();
                if k % 100 == 0 {
                    let s = sim.state();
                    out.push((s.position, s.attitude.coords, sim.fc().thrusts()));
                }
            }
            out
        };
        let a = fly();
        assert_eq!(a, fly());
        assert!(a.last().unwrap().0.z > 0.8, "{:?}", a.last());
    }

    #[test]
    fn a_spawned_simulator_answers_over_udp_and_stops_with_a_report() {
        use mavlink::dialects::common::{COMMAND_LONG_DATA, MavCmd, MavMessage, MavResult};
        let mut config = ServeConfig::new(SceneSpec::Empty, Autopilot::Px4);
        config.pacing = crate::clock::Pacing::RealTime { speed: 5.0 };
        let running = spawn(config).unwrap();
        let socket = UdpSocket::bind("127.0.0.1:0").unwrap();
        socket
            .set_read_timeout(Some(std::time::Duration::from_millis(100)))
            .unwrap();
        let arm = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: 1.0,
            command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            target_system: 1,
            target_component: 1,
            ..COMMAND_LONG_DATA::DEFAULT
        });
        let header = mavlink::MavHeader {
            system_id: 255,
            component_id: 190,
            sequence: 0,
        };
        let mut ack = None;
        let mut buf = [0u8; 2048];
        // Arming is refused before the estimator is ready (0.5 s), then accepted: keep asking,
        // reading until each attempt's ack.
        for _ in 0..100 {
            socket
                .send_to(&mavlink_fc::encode(header, &arm), running.mavlink_addr)
                .unwrap();
            ack = None;
            while ack.is_none() {
                let (n, _) = socket.recv_from(&mut buf).expect("an ack within 100 ms");
                for (_, msg) in mavlink_fc::decode_all(&buf[..n]) {
                    if let MavMessage::COMMAND_ACK(a) = msg {
                        ack = Some(a.result);
                    }
                }
            }
            if ack == Some(MavResult::MAV_RESULT_ACCEPTED) {
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        assert_eq!(ack, Some(MavResult::MAV_RESULT_ACCEPTED));
        let report = running.stop().unwrap();
        assert!(
            report.messages_received >= 1 && report.sim_s > 0.5,
            "{report:?}"
        );
        assert_eq!(report.start.position, [0.0, 0.0, drone::STANDING_HEIGHT_M]);
    }

    /// Sends `msg` to the FC until it is accepted (arming is refused for the first 0.5 s).
    fn until_accepted(
        socket: &UdpSocket,
        to: SocketAddr,
        msg: &mavlink::dialects::common::MavMessage,
    ) {
        use mavlink::dialects::common::{MavMessage, MavResult};
        let header = mavlink::MavHeader {
            system_id: 255,
            component_id: 190,
            sequence: 0,
        };
        let mut buf = [0u8; 2048];
        for _ in 0..200 {
            socket
                .send_to(&mavlink_fc::encode(header, msg), to)
                .unwrap();
            let mut ack = None;
            while ack.is_none() {
                let (n, _) = socket.recv_from(&mut buf).expect("an ack within 100 ms");
                for (_, m) in mavlink_fc::decode_all(&buf[..n]) {
                    if let MavMessage::COMMAND_ACK(a) = m {
                        ack = Some(a.result);
                    }
                }
            }
            if ack == Some(MavResult::MAV_RESULT_ACCEPTED) {
                return;
            }
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        panic!("{msg:?} never accepted");
    }

    #[test]
    #[expect(
        clippy::disallowed_methods,
        reason = "the test listens for 0.5 s of wall time to a simulator on another thread"
    )]
    fn a_paused_simulator_stands_still_and_steps_exactly_when_told() {
        use mavlink::dialects::common::{COMMAND_LONG_DATA, MavCmd, MavMessage};
        use std::time::Duration;
        let mut config = ServeConfig::new(SceneSpec::Empty, Autopilot::Px4);
        config.pacing = crate::clock::Pacing::RealTime { speed: 4.0 };
        let running = spawn(config).unwrap();
        let socket = UdpSocket::bind("127.0.0.1:0").unwrap();
        socket
            .set_read_timeout(Some(Duration::from_millis(100)))
            .unwrap();
        let command = |command, param7| {
            MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
                param1: 1.0,
                param7,
                command,
                target_system: 1,
                target_component: 1,
                ..COMMAND_LONG_DATA::DEFAULT
            })
        };
        until_accepted(
            &socket,
            running.mavlink_addr,
            &command(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 0.0),
        );
        until_accepted(
            &socket,
            running.mavlink_addr,
            &command(MavCmd::MAV_CMD_NAV_TAKEOFF, 2.0),
        );
        // Climbing: pause on the way up, so a moving drone must stand still.
        let mut s = running.status().unwrap();
        for _ in 0..400 {
            if s.position[2] > 0.5 {
                break;
            }
            std::thread::sleep(Duration::from_millis(10));
            s = running.status().unwrap();
        }
        assert!(s.position[2] > 0.5 && !s.paused, "{s:?}");
        let frozen = running.pause().unwrap();
        assert!(frozen.paused);
        // Drain what was sent before the pause, then listen for 0.5 s of wall time.
        let mut buf = [0u8; 2048];
        while socket.recv_from(&mut buf).is_ok() {}
        let t0 = std::time::Instant::now();
        let mut latest_boot_ms = 0;
        while t0.elapsed() < Duration::from_millis(500) {
            if let Ok((n, _)) = socket.recv_from(&mut buf) {
                for (_, m) in mavlink_fc::decode_all(&buf[..n]) {
                    if let MavMessage::LOCAL_POSITION_NED(p) = m {
                        latest_boot_ms = latest_boot_ms.max(p.time_boot_ms);
                    }
                }
            }
        }
        let later = running.status().unwrap();
        assert_eq!(later.sim_time_ns, frozen.sim_time_ns);
        assert_eq!(later.steps, frozen.steps);
        assert_eq!(later.position, frozen.position);
        assert!(
            i64::from(latest_boot_ms) * 1_000_000 <= frozen.sim_time_ns,
            "telemetry stamped {latest_boot_ms} ms after a pause at {frozen:?}"
        );
        assert_eq!(
            running.resume().ok().map(|_| ()),
            Some(()),
            "resume answers"
        );
        assert!(running.pause().unwrap().paused);
        let before = running.status().unwrap();
        let stepped = running.step(500).unwrap();
        assert_eq!(stepped.sim_time_ns, before.sim_time_ns + 500 * 2_000_000);
        assert_eq!(stepped.steps, before.steps + 500);
        assert!(stepped.paused);
        assert!(
            stepped.position[2] > before.position[2] + 0.05,
            "1 s of climbing: {before:?} → {stepped:?}"
        );
        assert_eq!(running.status().unwrap().sim_time_ns, stepped.sim_time_ns);
        running.resume().unwrap();
        std::thread::sleep(Duration::from_millis(300));
        let resumed = running.status().unwrap();
        assert!(!resumed.paused);
        assert!(
            resumed.sim_time_ns > stepped.sim_time_ns + 200_000_000,
            "{resumed:?}"
        );
        assert_eq!(
            running.step(1),
            Err(crate::control::ControlError::NotPaused)
        );
        let report = running.stop().unwrap();
        assert_eq!(report.collisions, 0);
    }

    #[test]
    fn scene_names_parse() {
        assert_eq!("empty".parse::<SceneSpec>().unwrap(), SceneSpec::Empty);
        assert_eq!("7".parse::<SceneSpec>().unwrap(), SceneSpec::Seed(7));
        assert_eq!(
            "gta:seed:12".parse::<SceneSpec>().unwrap(),
            SceneSpec::Seed(12)
        );
        assert_eq!(
            "scans/kitchen.OBJ".parse::<SceneSpec>().unwrap(),
            SceneSpec::Mesh("scans/kitchen.OBJ".into())
        );
        assert!(matches!(
            DroneSim::new(
                &SceneSpec::Mesh("/nonexistent/k.obj".into()),
                Autopilot::Px4
            ),
            Err(Error::Mesh(..))
        ));
        assert_eq!(
            "gta:seed:4:2f".parse::<SceneSpec>().unwrap(),
            SceneSpec::TwoStorey(4)
        );
        assert_eq!(SceneSpec::TwoStorey(4).id(), "gta:seed:4:2f");
        assert!("4:3f".parse::<SceneSpec>().is_err());
        assert_eq!(
            "scan.xml".parse::<SceneSpec>().unwrap(),
            SceneSpec::File("scan.xml".into())
        );
        assert!(matches!(
            DroneSim::new(
                &SceneSpec::File("/nonexistent/x.xml".into()),
                Autopilot::Px4
            ),
            Err(Error::SceneFile(..))
        ));
    }

    #[test]
    fn the_drone_takes_off_and_lands_in_a_seeded_house() {
        let mut sim = DroneSim::new(&SceneSpec::Seed(3), Autopilot::ArduPilot).unwrap();
        let start = Vector3::from(sim.start().position);
        for _ in 0..500 {
            sim.step();
        }
        assert!((sim.state().position - start).norm() < 0.01);
        let (fc, s) = sim.fc_and_state();
        fc.set_mode(Mode::Guided, &s).unwrap();
        fc.arm().unwrap();
        fc.takeoff(Some(1.5), &s).unwrap();
        for _ in 0..2500 {
            sim.step();
        }
        let s = sim.state();
        assert!((s.position.z - start.z - 1.5).abs() < 0.1, "{s:?}");
        assert_eq!(sim.fc().landed_state(), LandedState::InAir);
        let (fc, s) = sim.fc_and_state();
        fc.land(&s).unwrap();
        for _ in 0..3000 {
            sim.step();
        }
        assert!(!sim.fc().armed());
        assert!((sim.state().position - start).norm() < 0.1);
        assert_eq!(sim.fc().collisions(), 0);
        assert!((sim.clock().now_s() - 12.0).abs() < 1e-9);
    }
}
