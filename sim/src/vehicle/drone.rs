//! The simulated quadrotor: its MJCF, and reading its state from and writing its motor thrusts
//! into [`Physics`].
//!
//! The drone is a 1.0 kg free body (`drone`, inertia diag(0.01, 0.01, 0.02) kg·m²) in an X
//! configuration with arms of [`ARM_M`]: four rotors with thrust actuators `drone:motor0..3` on
//! sites `drone:rotor0..3`, each a force along the body z axis plus a reaction torque about it
//! ([`YAW_TORQUE_PER_N`] N·m per N, alternating sign), so thrust, roll, pitch and yaw are all
//! controllable. Its collision geoms are named `drone:*`; the four feet are `drone:foot0..3`.
//! A forward camera `drone_camera` (`MuJoCo` camera, looking along body +x tilted down by
//! [`CAMERA_PITCH_DOWN_RAD`], image x = body right)
//! sits at the front; the camera module renders from its pose.
//!
//! Rotor layout (body frame, x forward, y left): rotor 0 front-left (+x, +y), 1 back-left
//! (−x, +y), 2 back-right (−x, −y), 3 front-right (+x, −y); rotors 0 and 2 push a positive yaw
//! reaction torque, 1 and 3 a negative one.

use std::fmt::Write as _;

use nalgebra::{UnitQuaternion, Vector3};

use crate::physics::Physics;

/// The drone's mass in kilograms.
pub const MASS_KG: f64 = 1.0;
/// The drone's principal moments of inertia (kg·m²).
pub const INERTIA: [f64; 3] = [0.01, 0.01, 0.02];
/// Distance from the centre to each rotor.
pub const ARM_M: f64 = 0.12;
/// Reaction torque about the body z axis per newton of rotor thrust.
pub const YAW_TORQUE_PER_N: f64 = 0.016;
/// The largest thrust one rotor makes (a thrust-to-weight ratio of 2).
pub const MAX_ROTOR_THRUST_N: f64 = 2.0 * MASS_KG * GRAVITY / 4.0;
/// Height of the body origin above the ground when the drone stands on its feet.
pub const STANDING_HEIGHT_M: f64 = 0.05;
/// The radius of the drone (rotor tips) for clearance.
pub const RADIUS_M: f64 = 0.15;
/// Gravity (the MJCF's `0 0 -9.81`).
pub const GRAVITY: f64 = 9.81;
/// Name of the drone body.
pub const BODY: &str = "drone";
/// Name of the forward camera (a `MuJoCo` camera on the drone body).
pub const CAMERA: &str = "drone_camera";
/// Forward camera position in the body frame.
pub const CAMERA_POS: [f64; 3] = [0.08, 0.0, 0.0];
/// How far the forward camera looks down from the body's x axis, radians (25°). Level, its
/// 64° vertical field of view would first see the floor about 1.9 m ahead at the 1.2 m flight
/// height; tilted, from about 0.8 m, so the floor the robot is asked to move over is mapped.
pub const CAMERA_PITCH_DOWN_RAD: f64 = 0.436_332_312_998_582_4;

/// Rotor positions (x, y) in the body frame, in motor order.
pub fn rotor_positions() -> [[f64; 2]; 4] {
    let d = ARM_M / std::f64::consts::SQRT_2;
    [[d, d], [-d, d], [-d, -d], [d, -d]]
}

/// Sign of each rotor's reaction torque about body z.
pub const ROTOR_SPIN: [f64; 4] = [1.0, -1.0, 1.0, -1.0];

/// Where the drone starts: a point on the floor and a heading.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct StartPose {
    /// The world position of the body origin (x, y on the floor, z = ground + standing height).
    pub position: [f64; 3],
    /// Heading about world z (counter-clockwise from world +x), radians.
    pub yaw_rad: f64,
}

impl StartPose {
    /// Standing on the ground at `(x, y)` of height `ground_z`, facing `yaw_rad`.
    pub fn on_ground(x: f64, y: f64, ground_z: f64, yaw_rad: f64) -> Self {
        Self {
            position: [x, y, ground_z + STANDING_HEIGHT_M],
            yaw_rad,
        }
    }
}

/// Errors from building or finding the drone in a model.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The MJCF has no `</worldbody>` or `</mujoco>` to insert the drone before.
    #[error("the MJCF has no {0} element to insert the drone into")]
    NoInsertPoint(&'static str),
    /// A part of the drone is missing from the loaded model.
    #[error("the model has no drone {0}")]
    Missing(String),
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

/// The drone's `<body>` element at a start pose.
pub fn body_mjcf(start: &StartPose) -> String {
    let [x, y, z] = start.position;
    let mut out = String::new();
    let _ = writeln!(
        out,
        "    <body name=\"{BODY}\" pos=\"{} {} {}\" quat=\"{} 0 0 {}\">",
        f(x),
        f(y),
        f(z),
        f((start.yaw_rad / 2.0).cos()),
        f((start.yaw_rad / 2.0).sin())
    );
    out.push_str("      <freejoint name=\"drone\"/>\n");
    let _ = writeln!(
        out,
        "      <inertial pos=\"0 0 0\" mass=\"{}\" diaginertia=\"{} {} {}\"/>",
        f(MASS_KG),
        f(INERTIA[0]),
        f(INERTIA[1]),
        f(INERTIA[2])
    );
    out.push_str(
        "      <geom name=\"drone:frame\" type=\"box\" size=\"0.06 0.04 0.02\" rgba=\"0.15 0.15 0.17 1\"/>\n",
    );
    for (i, [rx, ry]) in rotor_positions().into_iter().enumerate() {
        let _ = writeln!(
            out,
            "      <geom name=\"drone:arm{i}\" contype=\"0\" conaffinity=\"0\" type=\"capsule\" fromto=\"0 0 0.01 {} {} 0.01\" size=\"0.008\" rgba=\"0.2 0.2 0.2 1\"/>",
            f(rx),
            f(ry)
        );
        let _ = writeln!(
            out,
            "      <geom name=\"drone:rotor{i}\" type=\"cylinder\" pos=\"{} {} 0.02\" size=\"0.06 0.005\" rgba=\"0.6 0.6 0.65 0.6\"/>",
            f(rx),
            f(ry)
        );
        let _ = writeln!(
            out,
            "      <site name=\"drone:rotor{i}\" pos=\"{} {} 0.02\" size=\"0.005\"/>",
            f(rx),
            f(ry)
        );
        let (fx, fy) = (rx * 0.6, ry * 0.6);
        let _ = writeln!(
            out,
            "      <geom name=\"drone:foot{i}\" type=\"sphere\" pos=\"{} {} -0.04\" size=\"0.01\" rgba=\"0.1 0.1 0.1 1\"/>",
            f(fx),
            f(fy)
        );
    }
    let [cx, cy, cz] = CAMERA_POS;
    // image x = body right; image up = body z tilted forward by the pitch (the view direction
    // −z_cam = x × y is then body x tilted down)
    let (sp, cp) = CAMERA_PITCH_DOWN_RAD.sin_cos();
    let _ = writeln!(
        out,
        "      <camera name=\"{CAMERA}\" pos=\"{} {} {}\" xyaxes=\"0 -1 0 {} 0 {}\" fovy=\"64\"/>",
        f(cx),
        f(cy),
        f(cz),
        f(sp),
        f(cp)
    );
    let _ = writeln!(
        out,
        "      <site name=\"{CAMERA}\" pos=\"{} {} {}\" size=\"0.005\"/>",
        f(cx),
        f(cy),
        f(cz)
    );
    out.push_str("    </body>\n");
    out
}

/// The drone's `<actuator>` section: one thrust motor per rotor.
pub fn actuator_mjcf() -> String {
    let mut out = String::from("  <actuator>\n");
    for (i, spin) in ROTOR_SPIN.iter().enumerate() {
        let _ = writeln!(
            out,
            "    <motor name=\"drone:motor{i}\" site=\"drone:rotor{i}\" gear=\"0 0 1 0 0 {}\" ctrlrange=\"0 {}\"/>",
            f(spin * YAW_TORQUE_PER_N),
            f(MAX_ROTOR_THRUST_N)
        );
    }
    out.push_str("  </actuator>\n");
    out
}

/// Inserts the drone at `start` into a scene's MJCF (as [`crate::world::mjcf::write_mjcf`]
/// writes it, or any MJCF with a `<worldbody>`). The MJCF must not already hold a drone.
pub fn insert_into_mjcf(mjcf: &str, start: &StartPose) -> Result<String, Error> {
    super::splice_into_mjcf(mjcf, &body_mjcf(start), &actuator_mjcf()).map_err(Error::NoInsertPoint)
}

/// The drone's rigid-body state, world frame (z up), as `MuJoCo` has it after the last step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DroneState {
    /// Position of the body origin (centre of mass).
    pub position: Vector3<f64>,
    /// `world_from_body` rotation (body x forward, y left, z up).
    pub attitude: UnitQuaternion<f64>,
    /// Linear velocity in the world frame.
    pub velocity: Vector3<f64>,
    /// Angular velocity in the body frame.
    pub angular_velocity: Vector3<f64>,
}

impl DroneState {
    /// Standing still at a start pose.
    pub fn at_rest(start: &StartPose) -> Self {
        Self {
            position: Vector3::from(start.position),
            attitude: UnitQuaternion::from_euler_angles(0.0, 0.0, start.yaw_rad),
            velocity: Vector3::zeros(),
            angular_velocity: Vector3::zeros(),
        }
    }
}

/// What the drone touches, from the contacts of the last step.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Contacts {
    /// A foot touches something (the floor or a piece of furniture).
    pub feet_on_something: bool,
    /// The first contact that is a collision: a non-foot drone geom touching anything, or a
    /// foot touching a wall (`drone geom`, `world geom`).
    pub collision: Option<(String, String)>,
}

/// Where the drone lives in a loaded model: body, joint and actuator indices.
#[derive(Debug, Clone)]
pub struct DroneHandles {
    body: usize,
    qpos_adr: usize,
    dof_adr: usize,
    actuators: [usize; 4],
    /// The geom ids of the drone (contiguous, one body).
    geoms: std::ops::Range<usize>,
    feet: Vec<usize>,
}

impl DroneHandles {
    /// Finds the drone in a model built with [`insert_into_mjcf`].
    pub fn find(physics: &Physics) -> Result<Self, Error> {
        use mujoco_rs::prelude::MjtObjBase;
        let model = physics.model();
        let body = model
            .name_to_id(MjtObjBase::mjOBJ_BODY, BODY)
            .ok_or_else(|| Error::Missing("body".into()))?;
        let joint = usize::try_from(model.body_jntadr()[body])
            .map_err(|_| Error::Missing("free joint".into()))?;
        let qpos_adr = usize::try_from(model.jnt_qposadr()[joint])
            .map_err(|_| Error::Missing("joint position".into()))?;
        let dof_adr = usize::try_from(model.jnt_dofadr()[joint])
            .map_err(|_| Error::Missing("joint velocity".into()))?;
        let mut actuators = [0; 4];
        for (i, a) in actuators.iter_mut().enumerate() {
            *a = model
                .name_to_id(MjtObjBase::mjOBJ_ACTUATOR, &format!("drone:motor{i}"))
                .ok_or_else(|| Error::Missing(format!("motor {i}")))?;
        }
        let ids: Vec<usize> = model
            .geom_bodyid()
            .iter()
            .enumerate()
            .filter(|(_, b)| usize::try_from(**b).ok() == Some(body))
            .map(|(g, _)| g)
            .collect();
        let (Some(&first), Some(&last)) = (ids.first(), ids.last()) else {
            return Err(Error::Missing("geoms".into()));
        };
        let feet = (0..4)
            .filter_map(|i| physics.geom_id(&format!("drone:foot{i}")))
            .collect();
        Ok(Self {
            body,
            qpos_adr,
            dof_adr,
            actuators,
            geoms: first..last + 1,
            feet,
        })
    }

    /// The body id of the drone.
    pub fn body(&self) -> usize {
        self.body
    }

    /// The drone's state after the last step.
    pub fn state(&self, physics: &Physics) -> DroneState {
        let data = physics.data();
        let q = data.qpos();
        let v = data.qvel();
        let p = self.qpos_adr;
        let d = self.dof_adr;
        let attitude = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            q[p + 3],
            q[p + 4],
            q[p + 5],
            q[p + 6],
        ));
        DroneState {
            position: Vector3::new(q[p], q[p + 1], q[p + 2]),
            attitude,
            velocity: Vector3::new(v[d], v[d + 1], v[d + 2]),
            angular_velocity: Vector3::new(v[d + 3], v[d + 4], v[d + 5]),
        }
    }

    /// Sets the four rotor thrusts (newtons, clamped to the actuators' range) for the next step.
    pub fn set_thrusts(&self, physics: &mut Physics, thrusts: [f64; 4]) {
        let ctrl = physics.data_mut().ctrl_mut();
        for (a, t) in self.actuators.iter().zip(thrusts) {
            ctrl[*a] = t.clamp(0.0, MAX_ROTOR_THRUST_N);
        }
    }

    /// What the drone touches, from the last step's contacts.
    pub fn contacts(&self, physics: &Physics) -> Contacts {
        let mut out = Contacts::default();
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
            let foot = self.feet.contains(&mine);
            if foot {
                out.feet_on_something = true;
            }
            if (!foot || other_name.starts_with("wall:")) && out.collision.is_none() {
                out.collision = Some((
                    physics.geom_name(mine).unwrap_or("drone").to_owned(),
                    if other_name.is_empty() {
                        format!("geom {other}")
                    } else {
                        other_name.to_owned()
                    },
                ));
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const FLOOR: &str = r#"<mujoco>
  <option timestep="0.002" gravity="0 0 -9.81" integrator="implicitfast"/>
  <default><default class="visual"><geom contype="0" conaffinity="0"/></default></default>
  <worldbody>
    <geom name="floor" type="plane" size="5 5 0.1"/>
    <geom name="wall:test:n:0" type="box" pos="0 2 1" size="3 0.05 1"/>
  </worldbody>
</mujoco>"#;

    #[test]
    fn the_drone_loads_stands_on_its_feet_and_hovers_with_a_quarter_weight_each() {
        let start = StartPose::on_ground(0.5, -0.25, 0.0, 0.3);
        let xml = insert_into_mjcf(FLOOR, &start).unwrap();
        let mut physics = Physics::from_mjcf(&xml).unwrap();
        let drone = DroneHandles::find(&physics).unwrap();
        for _ in 0..500 {
            physics.step();
        }
        let s = drone.state(&physics);
        assert!((s.position.x - 0.5).abs() < 1e-3, "{s:?}");
        assert!((s.position.z - STANDING_HEIGHT_M).abs() < 0.005, "{s:?}");
        assert!((s.attitude.euler_angles().2 - 0.3).abs() < 1e-3);
        let c = drone.contacts(&physics);
        assert!(c.feet_on_something && c.collision.is_none(), "{c:?}");
        // Hover thrust cancels gravity: the drone neither climbs nor sinks much in 0.5 s.
        for _ in 0..250 {
            drone.set_thrusts(&mut physics, [MASS_KG * GRAVITY / 4.0 + 0.001; 4]);
            physics.step();
        }
        let s = drone.state(&physics);
        assert!(s.velocity.norm() < 0.05, "{s:?}");
        // More thrust lifts it off, straight up, without spinning.
        for _ in 0..250 {
            drone.set_thrusts(&mut physics, [MASS_KG * GRAVITY / 4.0 * 1.2; 4]);
            physics.step();
        }
        let s = drone.state(&physics);
        assert!(s.position.z > STANDING_HEIGHT_M + 0.1, "{s:?}");
        assert!(s.angular_velocity.norm() < 1e-3, "{s:?}");
        assert!(!drone.contacts(&physics).feet_on_something);
    }

    #[test]
    fn differential_thrust_yaws_and_a_wall_hit_is_a_collision() {
        let start = StartPose::on_ground(0.0, 1.7, 0.0, 0.0);
        let xml = insert_into_mjcf(FLOOR, &start).unwrap();
        let mut physics = Physics::from_mjcf(&xml).unwrap();
        let drone = DroneHandles::find(&physics).unwrap();
        let h = MASS_KG * GRAVITY / 4.0;
        for _ in 0..200 {
            // Rotors 0 and 2 push positive yaw torque.
            drone.set_thrusts(&mut physics, [h * 1.3, h * 1.1, h * 1.3, h * 1.1]);
            physics.step();
        }
        let s = drone.state(&physics);
        assert!(s.angular_velocity.z > 0.1, "{s:?}");
        // Push it sideways (+y) into the wall at y = 1.95.
        let mut hit = None;
        for _ in 0..2000 {
            drone.set_thrusts(&mut physics, [h; 4]);
            physics.data_mut().qvel_mut()[1] = 1.0;
            physics.step();
            if let Some(c) = drone.contacts(&physics).collision {
                hit = Some(c);
                break;
            }
        }
        let (mine, other) = hit.expect("the drone never touched the wall");
        assert!(mine.starts_with("drone:"), "{mine}");
        assert_eq!(other, "wall:test:n:0");
    }

    #[test]
    fn insertion_needs_a_worldbody() {
        assert!(insert_into_mjcf("<mujoco/>", &StartPose::on_ground(0.0, 0.0, 0.0, 0.0)).is_err());
    }
}
