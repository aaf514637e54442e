//! The rover simulator behind its ROS 2 interfaces: physics, the emulated Nav2, the camera and
//! the node, stepped together in lockstep with the simulation clock.
//!
//! Frames: `odom` is the rover's start pose (x forward, z up), as on a real robot;
//! `NavigateToPose` goals are taken in `map` or `odom`, which coincide (no localisation drift in
//! simulation). Every message is stamped with simulation time. Rates are in simulation time:
//! `/clock` 100 Hz, `/odom` and `/tf` 50 Hz, the Nav2 controller 20 Hz, servo state 20 Hz,
//! feedback 10 Hz, the camera at its own rate.

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

use nalgebra::{Isometry3, Point3, UnitQuaternion, Vector3};
use ros2_client::action::GoalStatusEnum;
use ros2_client::{Context, ServiceMapping};

use super::msgs::{
    self, Distro, Header, JointState, NavigateToPoseFeedback, NavigateToPoseGoal, Odometry,
    PoseStamped, PoseWithCovariance, TfMessage, Transform, TransformStamped, TwistWithCovariance,
};
use super::nav2::{NavParams, NavStatus, Navigator, Pose2};
use super::node::{self, ActionEvent, RoverNode};
use crate::camera::{self, CameraConfig, RgbdCamera};
use crate::clock::Pacer;
use crate::control::{self, Controller, Steppable};
use crate::truth::{NavGrid, Vehicle};
use crate::vehicle::pwm::{PwmCalibration, PwmChannel};
use crate::vehicle::rover::{self, RoverSim, StartPose, Twist};
use crate::world::{generate_house, mjcf};

/// Errors of the rover simulator.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The scene has no navigable start point.
    #[error("scene {0} has no navigable start point for the rover")]
    NoStart(String),
    /// The start asked for is not navigable for the rover.
    #[error("scene {0}: the start ({1:.3}, {2:.3}) is not navigable for the rover")]
    BlockedStart(String, f64, f64),
    /// Building the rover failed.
    #[error(transparent)]
    Rover(#[from] rover::Error),
    /// DDS failed.
    #[error(transparent)]
    Ros(#[from] node::Error),
    /// The camera failed.
    #[error("rover camera: {0}")]
    Camera(#[from] camera::CameraError),
    /// The servo's PWM folder could not be made.
    #[error("the servo's PWM channel in {}: {source}", dir.display())]
    ServoPwm {
        /// The folder.
        dir: PathBuf,
        /// Why.
        source: std::io::Error,
    },
}

/// The camera's stream.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraOptions {
    /// Image width.
    pub width: u32,
    /// Image height.
    pub height: u32,
    /// Frames per second of simulation time.
    pub rate_hz: f64,
}

/// How the rover simulator runs.
#[derive(Debug, Clone, PartialEq)]
pub struct RoverOptions {
    /// Whose `NavigateToPose` layout the action server speaks.
    pub distro: Distro,
    /// How services map onto DDS (`Enhanced` for Fast DDS peers, `Cyclone` for Cyclone).
    pub service_mapping: ServiceMapping,
    /// The camera stream; `None`: no camera.
    pub camera: Option<CameraOptions>,
    /// The navigator's tuning.
    pub nav: NavParams,
    /// The camera servo on an emulated sysfs PWM channel in this folder (it then follows the
    /// channel's duty cycle, not `/servo/command`); `None`: the ROS 2 servo.
    pub servo_pwm: Option<PathBuf>,
}

impl Default for RoverOptions {
    fn default() -> Self {
        Self {
            distro: Distro::Jazzy,
            service_mapping: ServiceMapping::Enhanced,
            camera: Some(CameraOptions {
                width: 640,
                height: 480,
                rate_hz: 15.0,
            }),
            nav: NavParams::default(),
            servo_pwm: None,
        }
    }
}

/// How a goal ended.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct GoalOutcome {
    /// `succeeded`, `aborted`, `canceled`.
    pub status: String,
    /// Nav2's error code (0: none).
    pub error_code: u16,
    /// Simulation time at the end (s).
    pub t_s: f64,
    /// The goal in world coordinates.
    pub goal_world: [f64; 2],
    /// The rover's true world position at the end.
    pub position_world: [f64; 3],
}

/// One sample of the rover's true trajectory.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct TruthSample {
    /// Simulation time (s).
    pub t_s: f64,
    /// World position (m).
    pub position: [f64; 3],
    /// World heading (rad).
    pub yaw_rad: f64,
}

/// What a run did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RoverReport {
    /// The scene id.
    pub scene: String,
    /// The start pose (the `odom` origin).
    pub start: StartPose,
    /// Simulation time at the end (s).
    pub sim_s: f64,
    /// Physics steps.
    pub steps: u64,
    /// Bumps.
    pub collisions: u64,
    /// Goals that ended, in order.
    pub goals: Vec<GoalOutcome>,
    /// Camera frames published.
    pub frames: u64,
    /// The true trajectory at 10 Hz.
    pub trajectory: Vec<TruthSample>,
}

const MS: i64 = 1_000_000;

/// The rover simulator with its ROS 2 node.
pub struct RoverServer {
    sim: RoverSim,
    nav: Navigator,
    node: RoverNode,
    camera: Option<RgbdCamera>,
    scene_id: String,
    goal_world: [f64; 2],
    cmd_vel_until_ns: i64,
    goals: Vec<GoalOutcome>,
    frames: u64,
    trajectory: Vec<TruthSample>,
    /// The stamps of the last camera frame, odometry and servo state published (ns).
    last_frame_ns: Option<i64>,
    last_odom_ns: Option<i64>,
    last_servo_ns: Option<i64>,
    /// The servo's emulated PWM channel.
    pwm: Option<PwmChannel>,
}

impl std::fmt::Debug for RoverServer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RoverServer")
            .field("scene", &self.scene_id)
            .field("node", &self.node)
            .finish_non_exhaustive()
    }
}

fn due(now_ns: i64, step_ns: i64, period_ns: i64) -> bool {
    now_ns % period_ns < step_ns
}

impl RoverServer {
    /// The rover in the house of `seed`, starting in the first room that has a navigable point,
    /// its node on `context`.
    pub fn for_seed(seed: u64, context: &Context, options: &RoverOptions) -> Result<Self, Error> {
        Self::for_seed_at(seed, None, context, options)
    }

    /// Like [`RoverServer::for_seed`], starting at `start` (world `[x, y, yaw]` on the floor;
    /// `None`: the first room's navigable point, facing +x). A start the rover's grid calls
    /// blocked is refused.
    pub fn for_seed_at(
        seed: u64,
        start: Option<[f64; 3]>,
        context: &Context,
        options: &RoverOptions,
    ) -> Result<Self, Error> {
        let scene = generate_house(seed);
        let grid = NavGrid::new(&scene, Vehicle::Rover);
        let [x, y, yaw] = if let Some(s) = start {
            if !grid.is_navigable([s[0], s[1]]) {
                return Err(Error::BlockedStart(scene.scene_id.clone(), s[0], s[1]));
            }
            s
        } else {
            let p = scene
                .rooms
                .iter()
                .find_map(|room| grid.navigable_point_in(&room.interior))
                .ok_or_else(|| Error::NoStart(scene.scene_id.clone()))?;
            [p[0], p[1], 0.0]
        };
        let sim = RoverSim::from_mjcf(
            &mjcf::write_mjcf(&scene),
            rover::start_on_ground(x, y, 0.0, yaw),
        )?;
        Self::new(sim, grid, scene.scene_id.clone(), context, options)
    }

    /// A server for a rover simulation, planning on `grid` (world coordinates).
    pub fn new(
        sim: RoverSim,
        grid: NavGrid,
        scene_id: String,
        context: &Context,
        options: &RoverOptions,
    ) -> Result<Self, Error> {
        let node = RoverNode::new(context, options.distro, options.service_mapping)?;
        let camera = options
            .camera
            .map(|c| {
                RgbdCamera::from_model_camera(
                    sim.physics().model(),
                    rover::CAMERA,
                    c.width,
                    c.height,
                    CameraConfig {
                        rate_hz: c.rate_hz,
                        frame_id: "camera_color_optical_frame".to_owned(),
                        ..CameraConfig::default()
                    },
                )
            })
            .transpose()?;
        let pwm = options
            .servo_pwm
            .as_deref()
            .map(|dir| {
                PwmChannel::create(dir, PwmCalibration::default()).map_err(|source| {
                    Error::ServoPwm {
                        dir: dir.to_owned(),
                        source,
                    }
                })
            })
            .transpose()?;
        Ok(Self {
            sim,
            nav: Navigator::new(grid, options.nav),
            node,
            camera,
            scene_id,
            goal_world: [0.0; 2],
            cmd_vel_until_ns: 0,
            goals: Vec::new(),
            frames: 0,
            trajectory: Vec::new(),
            last_frame_ns: None,
            last_odom_ns: None,
            last_servo_ns: None,
            pwm,
        })
    }

    /// The simulation.
    pub fn sim(&self) -> &RoverSim {
        &self.sim
    }

    /// The scene id.
    pub fn scene_id(&self) -> &str {
        &self.scene_id
    }

    fn pose2(&self) -> Pose2 {
        let s = self.sim.state();
        Pose2 {
            x: s.position.x,
            y: s.position.y,
            yaw: s.yaw_rad(),
        }
    }

    /// `odom_from_base_link`.
    fn odom_pose(&self) -> Isometry3<f64> {
        self.sim.world_from_odom().inverse() * self.sim.state().pose()
    }

    fn end_goal(&mut self, status: GoalStatusEnum, code: u16, msg: &str) {
        self.node.finish(status, code, msg);
        let s = self.sim.state();
        self.goals.push(GoalOutcome {
            status: match status {
                GoalStatusEnum::Succeeded => "succeeded",
                GoalStatusEnum::Canceled => "canceled",
                _ => "aborted",
            }
            .to_owned(),
            error_code: code,
            t_s: self.sim.clock().now_s(),
            goal_world: self.goal_world,
            position_world: s.position.into(),
        });
    }

    fn start_goal(&mut self, goal: &NavigateToPoseGoal) {
        let now_s = self.sim.clock().now_s();
        let frame = goal.pose.header.frame_id.trim_start_matches('/');
        if !matches!(frame, "" | "map" | "odom") {
            self.nav.cancel();
            self.end_goal(
                GoalStatusEnum::Aborted,
                9002,
                &format!("unknown frame {frame:?} (map and odom are the rover's start pose)"),
            );
            return;
        }
        let p = goal.pose.pose.position;
        let world = self.sim.world_from_odom() * Point3::new(p.x, p.y, 0.0);
        let yaw = goal
            .pose
            .pose
            .orientation
            .yaw()
            .map(|y| y + self.sim.start().yaw_rad);
        self.goal_world = [world.x, world.y];
        let pose = self.pose2();
        if let Err(e) = self.nav.start(self.goal_world, yaw, &pose, now_s) {
            self.end_goal(GoalStatusEnum::Aborted, e.error_code(), &e.to_string());
        }
    }

    fn publish_state(&mut self, now_ns: i64) {
        let s = self.sim.state();
        let odom_pose = self.odom_pose();
        let t = odom_pose.translation.vector;
        let q = msgs::Quaternion::from_unit(&odom_pose.rotation);
        let point = msgs::Point {
            x: t.x,
            y: t.y,
            z: t.z,
        };
        let mut pose_cov = PoseWithCovariance::default();
        pose_cov.pose.position = point;
        pose_cov.pose.orientation = q;
        let mut twist_cov = TwistWithCovariance::default();
        twist_cov.twist.linear.x = s.forward_mps();
        twist_cov.twist.angular.z = s.angular_velocity.z;
        self.last_odom_ns = Some(now_ns);
        self.node.publish_odom(Odometry {
            header: Header::new(now_ns, "odom"),
            child_frame_id: "base_link".into(),
            pose: pose_cov,
            twist: twist_cov,
        });
        let mut transforms = vec![TransformStamped {
            header: Header::new(now_ns, "odom"),
            child_frame_id: "base_link".into(),
            transform: Transform {
                translation: point,
                rotation: q,
            },
        }];
        if let Ok(optical) = camera::model_camera_pose(self.sim.physics().data(), rover::CAMERA) {
            let base_from_optical = s.pose().inverse() * optical;
            let v = base_from_optical.translation.vector;
            transforms.push(TransformStamped {
                header: Header::new(now_ns, "base_link"),
                child_frame_id: "camera_color_optical_frame".into(),
                transform: Transform {
                    translation: msgs::Point {
                        x: v.x,
                        y: v.y,
                        z: v.z,
                    },
                    rotation: msgs::Quaternion::from_unit(&base_from_optical.rotation),
                },
            });
        }
        if now_ns % (100 * MS) < 20 * MS {
            // The emulated localization at 10 Hz (as AMCL with a 10 Hz scan): Nav2's map frame
            // is the odometry frame here.
            transforms.push(TransformStamped {
                header: Header::new(now_ns, "map"),
                child_frame_id: "odom".into(),
                transform: Transform {
                    translation: msgs::Point::default(),
                    rotation: msgs::Quaternion::from_unit(&UnitQuaternion::identity()),
                },
            });
        }
        self.node.publish_tf(TfMessage { transforms });
    }

    fn publish_camera(&mut self, now_ns: i64) -> Result<(), Error> {
        let Some(cam) = self.camera.as_mut() else {
            return Ok(());
        };
        if !cam.due(now_ns) {
            return Ok(());
        }
        let pose = camera::model_camera_pose(self.sim.physics().data(), rover::CAMERA)?;
        let frame = cam.render(self.sim.physics_mut(), &pose, now_ns)?;
        self.node.publish_camera(&frame, &cam.camera_info());
        self.frames += 1;
        self.last_frame_ns = Some(now_ns);
        Ok(())
    }

    /// One physics step with everything due at it: requests in, control, physics, topics out.
    pub fn step(&mut self) -> Result<(), Error> {
        let now_ns = self.sim.clock().now_ns();
        let step_ns = self.sim.clock().step_ns();
        // The camera sees the state at `now_ns`, before this step (frames fall on the rate's grid
        // from t = 0).
        self.publish_camera(now_ns)?;
        if due(now_ns, step_ns, 10 * MS) {
            for event in self.node.poll_action(now_ns) {
                match event {
                    ActionEvent::Goal(goal) => self.start_goal(&goal),
                    ActionEvent::Cancel => {
                        self.nav.cancel();
                        self.sim.command(Twist::default());
                        self.end_goal(GoalStatusEnum::Canceled, 0, "canceled");
                    }
                }
            }
            let commanded = self.node.take_servo_command();
            match &self.pwm {
                Some(pwm) => {
                    if let Some(angle) = pwm.angle_rad() {
                        self.sim.set_servo(angle);
                    }
                }
                None => {
                    if let Some(angle) = commanded {
                        self.sim.set_servo(angle);
                    }
                }
            }
            if let Some(t) = self.node.take_cmd_vel()
                && !self.nav.is_active()
            {
                self.sim.command(Twist {
                    linear_mps: t.linear.x,
                    angular_radps: t.angular.z,
                });
                self.cmd_vel_until_ns = now_ns + 500 * MS;
            }
        }
        if due(now_ns, step_ns, 50 * MS) {
            if self.nav.is_active() {
                let pose = self.pose2();
                let (twist, status) = self.nav.step(&pose, self.sim.clock().now_s());
                self.sim.command(twist);
                match status {
                    NavStatus::Running | NavStatus::Canceled => {}
                    NavStatus::Succeeded => self.end_goal(GoalStatusEnum::Succeeded, 0, ""),
                    NavStatus::Aborted(e) => {
                        self.end_goal(GoalStatusEnum::Aborted, e.error_code(), &e.to_string());
                    }
                }
            } else if now_ns >= self.cmd_vel_until_ns {
                self.sim.command(Twist::default());
            }
        }
        self.sim.step();
        let now_ns = self.sim.clock().now_ns();
        if due(now_ns, step_ns, 10 * MS) {
            self.node.publish_clock(now_ns);
        }
        if due(now_ns, step_ns, 20 * MS) {
            self.publish_state(now_ns);
        }
        if due(now_ns, step_ns, 50 * MS) {
            let s = self.sim.state();
            self.last_servo_ns = Some(now_ns);
            self.node.publish_servo_state(JointState {
                header: Header::new(now_ns, "base_link"),
                name: vec![rover::SERVO.to_owned()],
                position: vec![s.servo_rad],
                velocity: vec![s.servo_radps],
                effort: vec![],
            });
        }
        if due(now_ns, step_ns, 100 * MS) {
            let s = self.sim.state();
            self.trajectory.push(TruthSample {
                t_s: self.sim.clock().now_s(),
                position: s.position.into(),
                yaw_rad: s.yaw_rad(),
            });
            let pose = self.pose2();
            if let Some(p) = self.nav.progress(&pose, self.sim.clock().now_s()) {
                let odom = self.odom_pose();
                let t = odom.translation.vector;
                self.node.feedback(&NavigateToPoseFeedback {
                    current_pose: PoseStamped {
                        header: Header::new(now_ns, "map"),
                        pose: msgs::Pose {
                            position: msgs::Point {
                                x: t.x,
                                y: t.y,
                                z: t.z,
                            },
                            orientation: msgs::Quaternion::from_unit(&odom.rotation),
                        },
                    },
                    navigation_time: msgs::Duration::from_s(p.navigation_time_s),
                    estimated_time_remaining: msgs::Duration::from_s(p.estimated_time_remaining_s),
                    number_of_recoveries: i16::try_from(p.number_of_recoveries).unwrap_or(i16::MAX),
                    distance_remaining: p.distance_remaining_m as f32,
                });
            }
        }
        Ok(())
    }

    /// Runs until `stop` is set or `until_s` of simulation time, paced by `pacer`.
    pub fn run(
        &mut self,
        pacer: &mut Pacer,
        stop: &AtomicBool,
        until_s: Option<f64>,
    ) -> Result<RoverReport, Error> {
        let (mut controller, _handle) = Controller::new(pacer.pacing());
        self.run_controlled(&mut controller, stop, until_s)
    }

    /// Runs until `stop` is set or `until_s` of simulation time, paused, stepped and paced as
    /// `controller` says (see [`crate::control`]). While paused nothing is published and
    /// requests (goals, cancels, `/cmd_vel`) wait for the next step.
    pub fn run_controlled(
        &mut self,
        controller: &mut Controller,
        stop: &AtomicBool,
        until_s: Option<f64>,
    ) -> Result<RoverReport, Error> {
        control::run(self, controller, stop, until_s.map(|s| (s * 1e9) as i64))?;
        Ok(self.report())
    }

    /// The report of the run so far.
    pub fn report(&self) -> RoverReport {
        RoverReport {
            scene: self.scene_id.clone(),
            start: *self.sim.start(),
            sim_s: self.sim.clock().now_s(),
            steps: self.sim.clock().steps(),
            collisions: self.sim.collisions(),
            goals: self.goals.clone(),
            frames: self.frames,
            trajectory: self.trajectory.clone(),
        }
    }
}

impl Steppable for RoverServer {
    type Error = Error;

    fn step(&mut self) -> Result<(), Error> {
        RoverServer::step(self)
    }

    /// Paused: take the robot's requests in (they are handled at the next step).
    fn idle(&mut self) -> Result<(), Error> {
        self.node.take_in();
        Ok(())
    }

    fn keepalive(&mut self) -> Result<(), Error> {
        self.node.publish_clock(self.sim.clock().now_ns());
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
        (s.position.into(), s.yaw_rad())
    }

    fn servo_rad(&self) -> Option<f64> {
        Some(self.sim.state().servo_rad)
    }

    fn lockstep_info(&self) -> Option<control::LockstepInfo> {
        Some(control::LockstepInfo {
            messages_received: self.node.requests_taken(),
            last_frame_ns: self.last_frame_ns,
            last_odom_ns: self.last_odom_ns,
            last_servo_ns: self.last_servo_ns,
            nav: self.node.nav_sent(),
            ..control::LockstepInfo::default()
        })
    }
}

/// `odom` coordinates of a world point for a rover that started at `start`.
pub fn odom_from_world(start: &StartPose, world: [f64; 2]) -> [f64; 2] {
    let iso = Isometry3::from_parts(
        Vector3::from(start.position).into(),
        UnitQuaternion::from_euler_angles(0.0, 0.0, start.yaw_rad),
    );
    let p = iso.inverse() * Point3::new(world[0], world[1], start.position[2]);
    [p.x, p.y]
}
