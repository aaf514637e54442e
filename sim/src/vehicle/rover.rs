//! The simulated ground robot: a TurtleBot-4-like differential drive in `MuJoCo`, its MJCF, its
//! wheel-speed controller (a commanded twist becomes two wheel velocities) and its camera servo.
//!
//! The rover is a 3.3 kg free body (`rover`) whose origin (`base_link`) lies on the ground at the
//! centre between the wheels; its round base has radius [`RADIUS_M`]. Two thin ellipsoid wheels
//! (`rover:wheel_l`, `rover:wheel_r`, radius [`WHEEL_RADIUS_M`], [`WHEEL_SEPARATION_M`] apart)
//! turn on hinges driven by velocity actuators of the same names (cylinders scrub when turning in
//! place, ellipsoids touch the floor at one point); a frictionless caster front and back
//! (`priority="1"`, `condim="1"`) keeps it level. The camera servo is a yaw hinge
//! `rover:servo` with a position actuator of the same name, its axis [`SERVO_POS`] above the base
//! origin; the `MuJoCo` camera [`CAMERA`] sits [`CAMERA_POS`] in front of the axis on the turning
//! head, looking along the head's +x. The rover's geoms are in group 3, so its own camera (which
//! draws groups 0–2) does not see them, while they still collide.

use std::fmt::Write as _;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use crate::clock::SimClock;
use crate::physics::Physics;

pub use crate::vehicle::drone::StartPose;

/// The rover's base radius (the ground-truth grid inflates obstacles by this plus a margin).
pub const RADIUS_M: f64 = 0.17;
/// The fastest the controller drives forwards or backwards.
pub const MAX_SPEED_MPS: f64 = 0.3;
/// The fastest the controller turns.
pub const MAX_YAW_RATE_RADPS: f64 = 1.9;
/// The controller's linear acceleration limit.
pub const MAX_ACCEL_MPS2: f64 = 1.0;
/// The controller's angular acceleration limit.
pub const MAX_YAW_ACCEL_RADPS2: f64 = 4.0;
/// Wheel radius.
pub const WHEEL_RADIUS_M: f64 = 0.036;
/// Distance between the wheels' contact points.
pub const WHEEL_SEPARATION_M: f64 = 0.233;
/// Total mass (base, wheels, casters, servo head).
pub const MASS_KG: f64 = 3.3;
/// Name of the rover body (its frame is `base_link`).
pub const BODY: &str = "rover";
/// Name of the camera servo's hinge joint and position actuator.
pub const SERVO: &str = "rover:servo";
/// The servo's axis in the base frame (its z axis is the servo axis).
pub const SERVO_POS: [f64; 3] = [0.0, 0.0, 0.3];
/// The servo's range, radians either way.
pub const SERVO_LIMIT_RAD: f64 = 3.1;
/// Name of the camera (a `MuJoCo` camera on the servo head).
pub const CAMERA: &str = "rover_camera";
/// The camera in the servo head's frame.
pub const CAMERA_POS: [f64; 3] = [0.03, 0.0, 0.0];
/// The wheels' velocity limit (rad/s), a little above what the top speed needs.
pub const MAX_WHEEL_RADPS: f64 = 12.0;

/// Errors from building or finding the rover in a model.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The MJCF has no `</worldbody>` or `</mujoco>` to insert the rover before.
    #[error("the MJCF has no {0} element to insert the rover into")]
    NoInsertPoint(&'static str),
    /// A part of the rover is missing from the loaded model.
    #[error("the model has no rover {0}")]
    Missing(String),
    /// `MuJoCo` rejected the model.
    #[error(transparent)]
    Physics(#[from] crate::physics::Error),
}

fn f(v: f64) -> String {
    let s = format!("{v:.5}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" || s.is_empty() {
        "0".to_owned()
    } else {
        s.to_owned()
    }
}

/// Standing on the ground at `(x, y)` of height `ground_z`, facing `yaw_rad` (the body origin is
/// on the ground).
pub fn start_on_ground(x: f64, y: f64, ground_z: f64, yaw_rad: f64) -> StartPose {
    StartPose {
        position: [x, y, ground_z],
        yaw_rad,
    }
}

/// The rover's `<body>` element at a start pose.
pub fn body_mjcf(start: &StartPose) -> String {
    let [x, y, z] = start.position;
    let r = WHEEL_RADIUS_M;
    let half = WHEEL_SEPARATION_M / 2.0;
    let caster_r = 0.018;
    let mut out = String::new();
    let _ = writeln!(
        out,
        "    <body name=\"{BODY}\" pos=\"{} {} {}\" quat=\"{} 0 0 {}\">",
        f(x),
        f(y),
        f(z + 0.001),
        f((start.yaw_rad / 2.0).cos()),
        f((start.yaw_rad / 2.0).sin())
    );
    out.push_str("      <freejoint name=\"rover\"/>\n");
    out.push_str(
        "      <inertial pos=\"0 0 0.07\" mass=\"2.8\" diaginertia=\"0.025 0.025 0.04\"/>\n",
    );
    let _ = writeln!(
        out,
        "      <geom name=\"rover:base\" group=\"3\" type=\"cylinder\" pos=\"0 0 0.085\" size=\"{} 0.045\" mass=\"0\" rgba=\"0.2 0.2 0.22 1\"/>",
        f(RADIUS_M)
    );
    let _ = writeln!(
        out,
        "      <geom name=\"rover:mast\" group=\"3\" contype=\"0\" conaffinity=\"0\" type=\"cylinder\" fromto=\"0 0 0.13 0 0 {}\" size=\"0.012\" mass=\"0\" rgba=\"0.3 0.3 0.3 1\"/>",
        f(SERVO_POS[2] - 0.02)
    );
    for (name, side) in [("l", 1.0), ("r", -1.0)] {
        let _ = writeln!(
            out,
            "      <body name=\"rover:wheel_{name}\" pos=\"0 {} {}\">",
            f(side * half),
            f(r)
        );
        let _ = writeln!(
            out,
            "        <joint name=\"rover:wheel_{name}\" type=\"hinge\" axis=\"0 1 0\" damping=\"0.001\"/>"
        );
        let _ = writeln!(
            out,
            "        <geom name=\"rover:wheel_{name}\" group=\"3\" type=\"ellipsoid\" size=\"{} 0.008 {}\" mass=\"0.2\" friction=\"1.2 0.02 0.002\" rgba=\"0.05 0.05 0.05 1\"/>",
            f(r),
            f(r)
        );
        out.push_str("      </body>\n");
    }
    for (name, cx) in [("front", 0.13), ("back", -0.13)] {
        let _ = writeln!(
            out,
            "      <geom name=\"rover:caster_{name}\" group=\"3\" type=\"sphere\" pos=\"{} 0 {}\" size=\"{}\" mass=\"0.02\" priority=\"1\" condim=\"1\" friction=\"0 0 0\" rgba=\"0.5 0.5 0.5 1\"/>",
            f(cx),
            f(caster_r),
            f(caster_r)
        );
    }
    let [sx, sy, sz] = SERVO_POS;
    let _ = writeln!(
        out,
        "      <body name=\"rover:head\" pos=\"{} {} {}\">",
        f(sx),
        f(sy),
        f(sz)
    );
    let _ = writeln!(
        out,
        "        <joint name=\"{SERVO}\" type=\"hinge\" axis=\"0 0 1\" range=\"{} {}\" damping=\"0.02\" armature=\"0.001\"/>",
        f(-SERVO_LIMIT_RAD),
        f(SERVO_LIMIT_RAD)
    );
    out.push_str(
        "        <geom name=\"rover:head\" group=\"3\" contype=\"0\" conaffinity=\"0\" type=\"box\" size=\"0.02 0.045 0.015\" mass=\"0.1\" rgba=\"0.1 0.1 0.12 1\"/>\n",
    );
    let [cx, cy, cz] = CAMERA_POS;
    let _ = writeln!(
        out,
        "        <camera name=\"{CAMERA}\" pos=\"{} {} {}\" xyaxes=\"0 -1 0 0 0 1\" fovy=\"64\"/>",
        f(cx),
        f(cy),
        f(cz)
    );
    out.push_str("      </body>\n");
    out.push_str("    </body>\n");
    out
}

/// The rover's `<actuator>` section: two wheel velocity actuators and the servo.
pub fn actuator_mjcf() -> String {
    let mut out = String::from("  <actuator>\n");
    for name in ["l", "r"] {
        let _ = writeln!(
            out,
            "    <velocity name=\"rover:wheel_{name}\" joint=\"rover:wheel_{name}\" kv=\"0.6\" ctrlrange=\"{} {}\" forcerange=\"-2 2\"/>",
            f(-MAX_WHEEL_RADPS),
            f(MAX_WHEEL_RADPS)
        );
    }
    let _ = writeln!(
        out,
        "    <position name=\"{SERVO}\" joint=\"{SERVO}\" kp=\"0.4\" ctrlrange=\"{} {}\" forcerange=\"-0.5 0.5\"/>",
        f(-SERVO_LIMIT_RAD),
        f(SERVO_LIMIT_RAD)
    );
    out.push_str("  </actuator>\n");
    out
}

/// Inserts the rover at `start` into a scene's MJCF (any MJCF with a `<worldbody>` whose
/// compiler takes angles in radians, as the house MJCF and `angle="radian"` do).
pub fn insert_into_mjcf(mjcf: &str, start: &StartPose) -> Result<String, Error> {
    super::splice_into_mjcf(mjcf, &body_mjcf(start), &actuator_mjcf()).map_err(Error::NoInsertPoint)
}

/// The rover's true state, world frame (z up).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RoverState {
    /// Position of `base_link` (on the ground between the wheels).
    pub position: Vector3<f64>,
    /// `world_from_base_link` rotation.
    pub attitude: UnitQuaternion<f64>,
    /// Linear velocity of `base_link` in the world frame.
    pub velocity: Vector3<f64>,
    /// Angular velocity in the body frame.
    pub angular_velocity: Vector3<f64>,
    /// The servo angle (rad, counter-clockwise seen from above, 0 facing forward).
    pub servo_rad: f64,
    /// The servo's angular velocity.
    pub servo_radps: f64,
}

impl RoverState {
    /// Heading about world z.
    pub fn yaw_rad(&self) -> f64 {
        self.attitude.euler_angles().2
    }

    /// Forward speed (the world velocity along the body x axis).
    pub fn forward_mps(&self) -> f64 {
        let fwd = self.attitude * Vector3::x();
        self.velocity.dot(&fwd)
    }

    /// `world_from_base_link`.
    pub fn pose(&self) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::from(self.position), self.attitude)
    }
}

/// Where the rover lives in a loaded model.
#[derive(Debug, Clone)]
pub struct RoverHandles {
    body: usize,
    qpos_adr: usize,
    dof_adr: usize,
    servo_qpos: usize,
    servo_dof: usize,
    wheel_l: usize,
    wheel_r: usize,
    servo: usize,
    geoms: std::ops::Range<usize>,
}

impl RoverHandles {
    /// Finds the rover in a model built with [`insert_into_mjcf`].
    pub fn find(physics: &Physics) -> Result<Self, Error> {
        use mujoco_rs::prelude::MjtObjBase;
        let model = physics.model();
        let missing = |what: &str| Error::Missing(what.to_owned());
        let body = model
            .name_to_id(MjtObjBase::mjOBJ_BODY, BODY)
            .ok_or_else(|| missing("body"))?;
        let joint =
            usize::try_from(model.body_jntadr()[body]).map_err(|_| missing("free joint"))?;
        let qpos_adr =
            usize::try_from(model.jnt_qposadr()[joint]).map_err(|_| missing("free joint"))?;
        let dof_adr =
            usize::try_from(model.jnt_dofadr()[joint]).map_err(|_| missing("free joint"))?;
        let servo_joint = model
            .name_to_id(MjtObjBase::mjOBJ_JOINT, SERVO)
            .ok_or_else(|| missing("servo joint"))?;
        let servo_qpos =
            usize::try_from(model.jnt_qposadr()[servo_joint]).map_err(|_| missing("servo"))?;
        let servo_dof =
            usize::try_from(model.jnt_dofadr()[servo_joint]).map_err(|_| missing("servo"))?;
        let actuator = |name: &str| {
            model
                .name_to_id(MjtObjBase::mjOBJ_ACTUATOR, name)
                .ok_or_else(|| missing(name))
        };
        let wheel_l = actuator("rover:wheel_l")?;
        let wheel_r = actuator("rover:wheel_r")?;
        let servo = actuator(SERVO)?;
        // The rover's bodies are contiguous (one subtree inserted last), and so are their geoms.
        let ids: Vec<usize> = (0..physics.geom_count())
            .filter(|&g| {
                physics
                    .geom_name(g)
                    .is_some_and(|n| n.starts_with("rover:"))
            })
            .collect();
        let (Some(&first), Some(&last)) = (ids.first(), ids.last()) else {
            return Err(missing("geoms"));
        };
        Ok(Self {
            body,
            qpos_adr,
            dof_adr,
            servo_qpos,
            servo_dof,
            wheel_l,
            wheel_r,
            servo,
            geoms: first..last + 1,
        })
    }

    /// The body id of the rover.
    pub fn body(&self) -> usize {
        self.body
    }

    /// The rover's state after the last step.
    pub fn state(&self, physics: &Physics) -> RoverState {
        let data = physics.data();
        let q = data.qpos();
        let v = data.qvel();
        let p = self.qpos_adr;
        let d = self.dof_adr;
        RoverState {
            position: Vector3::new(q[p], q[p + 1], q[p + 2]),
            attitude: UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                q[p + 3],
                q[p + 4],
                q[p + 5],
                q[p + 6],
            )),
            velocity: Vector3::new(v[d], v[d + 1], v[d + 2]),
            angular_velocity: Vector3::new(v[d + 3], v[d + 4], v[d + 5]),
            servo_rad: q[self.servo_qpos],
            servo_radps: v[self.servo_dof],
        }
    }

    /// Sets the wheel velocities (rad/s, clamped to the actuators' range) for the next step.
    pub fn set_wheels(&self, physics: &mut Physics, left_radps: f64, right_radps: f64) {
        let ctrl = physics.data_mut().ctrl_mut();
        ctrl[self.wheel_l] = left_radps.clamp(-MAX_WHEEL_RADPS, MAX_WHEEL_RADPS);
        ctrl[self.wheel_r] = right_radps.clamp(-MAX_WHEEL_RADPS, MAX_WHEEL_RADPS);
    }

    /// Sets the servo's target angle (rad, clamped to its range).
    pub fn set_servo(&self, physics: &mut Physics, angle_rad: f64) {
        physics.data_mut().ctrl_mut()[self.servo] =
            angle_rad.clamp(-SERVO_LIMIT_RAD, SERVO_LIMIT_RAD);
    }

    /// The first contact of a rover geom with something other than the floor (`rover geom`,
    /// `world geom`), from the last step: a bump.
    pub fn collision(&self, physics: &Physics) -> Option<(String, String)> {
        for c in physics.data().contact() {
            let [g1, g2] = c.geom.map(|g| usize::try_from(g).unwrap_or(usize::MAX));
            let (mine, other) = if self.geoms.contains(&g1) {
                (g1, g2)
            } else if self.geoms.contains(&g2) {
                (g2, g1)
            } else {
                continue;
            };
            let other_name = physics.geom_name(other).unwrap_or("");
            if other_name == "floor"
                || other_name.starts_with("floor")
                || self.geoms.contains(&other)
            {
                continue;
            }
            return Some((
                physics.geom_name(mine).unwrap_or("rover").to_owned(),
                if other_name.is_empty() {
                    format!("geom {other}")
                } else {
                    other_name.to_owned()
                },
            ));
        }
        None
    }
}

/// A velocity command in the base frame, as `geometry_msgs/Twist` carries it for a ground robot.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Twist {
    /// Forward speed, m/s.
    pub linear_mps: f64,
    /// Yaw rate, rad/s (counter-clockwise positive).
    pub angular_radps: f64,
}

/// Turns twists into wheel speeds with speed and acceleration limits (the base's motor
/// controller).
#[derive(Debug, Clone, Default)]
pub struct DriveController {
    command: Twist,
    current: Twist,
}

impl DriveController {
    /// Sets the twist to track (clamped to the rover's limits).
    pub fn command(&mut self, twist: Twist) {
        self.command = Twist {
            linear_mps: twist.linear_mps.clamp(-MAX_SPEED_MPS, MAX_SPEED_MPS),
            angular_radps: twist
                .angular_radps
                .clamp(-MAX_YAW_RATE_RADPS, MAX_YAW_RATE_RADPS),
        };
    }

    /// The twist commanded.
    pub fn commanded(&self) -> Twist {
        self.command
    }

    /// The acceleration-limited twist after a step of `dt_s`, as left and right wheel speeds.
    pub fn step(&mut self, dt_s: f64) -> (f64, f64) {
        let ramp = |cur: f64, target: f64, max: f64| cur + (target - cur).clamp(-max, max);
        self.current.linear_mps = ramp(
            self.current.linear_mps,
            self.command.linear_mps,
            MAX_ACCEL_MPS2 * dt_s,
        );
        self.current.angular_radps = ramp(
            self.current.angular_radps,
            self.command.angular_radps,
            MAX_YAW_ACCEL_RADPS2 * dt_s,
        );
        wheel_speeds(self.current)
    }
}

/// Left and right wheel speeds (rad/s) for a twist.
pub fn wheel_speeds(twist: Twist) -> (f64, f64) {
    let half = WHEEL_SEPARATION_M / 2.0;
    (
        (twist.linear_mps - twist.angular_radps * half) / WHEEL_RADIUS_M,
        (twist.linear_mps + twist.angular_radps * half) / WHEEL_RADIUS_M,
    )
}

/// The rover in its world: physics, drive controller, servo and clock, stepped together.
#[derive(Debug)]
pub struct RoverSim {
    physics: Physics,
    rover: RoverHandles,
    drive: DriveController,
    servo_target_rad: f64,
    clock: SimClock,
    start: StartPose,
    collisions: u64,
    touching: bool,
}

impl RoverSim {
    /// The rover inserted at `start` into any MJCF world.
    pub fn from_mjcf(mjcf: &str, start: StartPose) -> Result<Self, Error> {
        let xml = insert_into_mjcf(mjcf, &start)?;
        let physics = Physics::from_mjcf(&xml)?;
        let rover = RoverHandles::find(&physics)?;
        let clock = SimClock::new(physics.timestep_s());
        Ok(Self {
            physics,
            rover,
            drive: DriveController::default(),
            servo_target_rad: 0.0,
            clock,
            start,
            collisions: 0,
            touching: false,
        })
    }

    /// Sets the twist the base tracks.
    pub fn command(&mut self, twist: Twist) {
        self.drive.command(twist);
    }

    /// The twist commanded.
    pub fn commanded(&self) -> Twist {
        self.drive.commanded()
    }

    /// Sets the servo's target angle (clamped to ±[`SERVO_LIMIT_RAD`]).
    pub fn set_servo(&mut self, angle_rad: f64) {
        self.servo_target_rad = angle_rad.clamp(-SERVO_LIMIT_RAD, SERVO_LIMIT_RAD);
    }

    /// The servo's target angle.
    pub fn servo_target_rad(&self) -> f64 {
        self.servo_target_rad
    }

    /// One physics step.
    pub fn step(&mut self) {
        let (l, r) = self.drive.step(self.clock.step_s());
        self.rover.set_wheels(&mut self.physics, l, r);
        self.rover
            .set_servo(&mut self.physics, self.servo_target_rad);
        self.physics.step();
        self.clock.advance();
        let touching = self.rover.collision(&self.physics).is_some();
        if touching && !self.touching {
            self.collisions += 1;
        }
        self.touching = touching;
    }

    /// The rover's true state.
    pub fn state(&self) -> RoverState {
        self.rover.state(&self.physics)
    }

    /// How many times the rover bumped into something (contact onsets).
    pub fn collisions(&self) -> u64 {
        self.collisions
    }

    /// What the rover touches after the last step (`rover geom`, `world geom`), if anything
    /// but the floor.
    pub fn touching(&self) -> Option<(String, String)> {
        self.rover.collision(&self.physics)
    }

    /// The simulation clock.
    pub fn clock(&self) -> &SimClock {
        &self.clock
    }

    /// Where the rover started (the `odom` frame's origin).
    pub fn start(&self) -> &StartPose {
        &self.start
    }

    /// `world_from_odom`: the start pose.
    pub fn world_from_odom(&self) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::from(Vector3::from(self.start.position)),
            UnitQuaternion::from_euler_angles(0.0, 0.0, self.start.yaw_rad),
        )
    }

    /// The physics (cameras render from it; the camera is [`CAMERA`]).
    pub fn physics(&self) -> &Physics {
        &self.physics
    }

    /// The physics, mutably (renderers need it).
    pub fn physics_mut(&mut self) -> &mut Physics {
        &mut self.physics
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const FLOOR: &str = r#"<mujoco>
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" gravity="0 0 -9.81" integrator="implicitfast"/>
  <worldbody>
    <geom name="floor" type="plane" size="10 10 0.1"/>
    <geom name="wall:test:n:0" type="box" pos="0 3 0.5" size="5 0.05 0.5"/>
  </worldbody>
</mujoco>"#;

    fn sim(x: f64, y: f64, yaw: f64) -> RoverSim {
        RoverSim::from_mjcf(FLOOR, start_on_ground(x, y, 0.0, yaw)).unwrap()
    }

    fn run(sim: &mut RoverSim, seconds: f64) {
        let n = (seconds / sim.clock().step_s()).round() as usize;
        for _ in 0..n {
            sim.step();
        }
    }

    #[test]
    fn the_rover_settles_level_on_its_wheels_and_casters() {
        let mut s = sim(0.5, -0.5, 0.4);
        run(&mut s, 1.0);
        let st = s.state();
        assert!((st.position.x - 0.5).abs() < 2e-3, "{st:?}");
        assert!((st.position.y + 0.5).abs() < 2e-3, "{st:?}");
        assert!(st.position.z.abs() < 3e-3, "{st:?}");
        let (roll, pitch, yaw) = st.attitude.euler_angles();
        assert!(roll.abs() < 0.01 && pitch.abs() < 0.01, "{roll} {pitch}");
        assert!((yaw - 0.4).abs() < 2e-3, "{yaw}");
        assert_eq!(s.collisions(), 0);
    }

    #[test]
    fn a_forward_twist_drives_straight_at_the_commanded_speed() {
        let mut s = sim(0.0, 0.0, 0.0);
        run(&mut s, 0.5);
        s.command(Twist {
            linear_mps: 0.25,
            angular_radps: 0.0,
        });
        run(&mut s, 4.0);
        let st = s.state();
        // ramp of 0.25 s at 1 m/s² then 0.25 m/s: ≈ 0.25·4 − 0.03 m
        assert!((st.position.x - 0.97).abs() < 0.05, "{st:?}");
        assert!(st.position.y.abs() < 0.02, "{st:?}");
        assert!(st.yaw_rad().abs() < 0.02, "{st:?}");
        assert!((st.forward_mps() - 0.25).abs() < 0.01, "{st:?}");
        // Faster than the limit is clamped.
        s.command(Twist {
            linear_mps: 5.0,
            angular_radps: 0.0,
        });
        run(&mut s, 1.0);
        assert!((s.state().forward_mps() - MAX_SPEED_MPS).abs() < 0.015);
    }

    #[test]
    fn a_yaw_twist_turns_in_place() {
        let mut s = sim(1.0, 1.0, 0.0);
        run(&mut s, 0.5);
        s.command(Twist {
            linear_mps: 0.0,
            angular_radps: 1.0,
        });
        run(&mut s, 1.5);
        let st = s.state();
        // ramp of 0.25 s at 4 rad/s² then 1 rad/s: ≈ 1.5 − 0.125 rad (the ellipsoid wheels
        // touch the floor a little inside their nominal track: ≈ 7 % fast, like an
        // uncalibrated base)
        assert!((st.yaw_rad() - 1.375).abs() < 0.14, "{}", st.yaw_rad());
        assert!((st.angular_velocity.z - 1.0).abs() < 0.1, "{st:?}");
        let moved = (st.position.xy() - nalgebra::Vector2::new(1.0, 1.0)).norm();
        assert!(moved < 0.02, "drifted {moved} m while turning in place");
    }

    #[test]
    fn the_servo_turns_the_camera_and_a_wall_is_a_collision() {
        let mut s = sim(0.0, 2.0, std::f64::consts::FRAC_PI_2);
        s.set_servo(1.0);
        run(&mut s, 1.5);
        let st = s.state();
        assert!((st.servo_rad - 1.0).abs() < 0.02, "{st:?}");
        let pose = crate::camera::model_camera_pose(s.physics().data(), CAMERA).unwrap();
        // The optical z axis points along the head's x: the rover faces +y, the head is turned
        // 1 rad further counter-clockwise.
        let z = pose.rotation * Vector3::z();
        let heading = z.y.atan2(z.x);
        assert!(
            (heading - (std::f64::consts::FRAC_PI_2 + 1.0)).abs() < 0.03,
            "{heading}"
        );
        assert!((pose.translation.z - SERVO_POS[2]).abs() < 0.01);
        assert_eq!(s.collisions(), 0);
        s.command(Twist {
            linear_mps: 0.3,
            angular_radps: 0.0,
        });
        run(&mut s, 5.0);
        assert!(s.collisions() >= 1);
        assert!(s.state().position.y < 3.0 - 0.05 - RADIUS_M + 0.02);
    }

    #[test]
    fn wheel_speeds_follow_the_differential_drive_model() {
        let (l, r) = wheel_speeds(Twist {
            linear_mps: 0.2,
            angular_radps: 0.0,
        });
        assert!((l - 0.2 / WHEEL_RADIUS_M).abs() < 1e-12 && l == r);
        let (l, r) = wheel_speeds(Twist {
            linear_mps: 0.0,
            angular_radps: 1.0,
        });
        assert!((r - WHEEL_SEPARATION_M / 2.0 / WHEEL_RADIUS_M).abs() < 1e-12 && l == -r);
    }
}
