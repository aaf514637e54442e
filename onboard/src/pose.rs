//! Poses: a bounded buffer of stamped `world_from_body` poses interpolated (SE(3): linear in
//! translation, spherical in rotation) to each frame's capture time; the conversions from
//! MAVLink's local NED and FRD body frames to our z-up world and FLU body; and the camera's
//! extrinsics composed with the servo angle, `T_bc(θ_s)` in the paper.
//!
//! Frames (DESIGN §4): world right-handed z up. MAVLink's local NED maps to it by north = world
//! x, east = −world y, down = −world z (the world is "north-west-up" when the autopilot's origin
//! is ours). Body frames are FLU (x forward, y left, z up, REP-103); MAVLink's are FRD. The
//! camera's optical frame is x right, y down, z forward.

use std::collections::VecDeque;
use std::time::Duration;

use gta_proto::wire::Timestamp;
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
use thiserror::Error;

use crate::hal::duration_between;

/// Why a pose was not accepted, or a time has no pose.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum Error {
    /// The buffer holds no pose.
    #[error("no pose received yet")]
    Empty,
    /// A pose with a NaN or infinite component.
    #[error("pose at {stamp_ns} ns is not finite")]
    NotFinite {
        /// Its stamp, nanoseconds.
        stamp_ns: i64,
    },
    /// A pose not newer than the newest one held.
    #[error("pose at {stamp_ns} ns is not newer than the newest pose at {newest_ns} ns")]
    OutOfOrder {
        /// Its stamp, nanoseconds.
        stamp_ns: i64,
        /// The newest stamp held, nanoseconds.
        newest_ns: i64,
    },
    /// A time before the oldest pose held.
    #[error("frame at {stamp_ns} ns is older than the oldest pose at {oldest_ns} ns")]
    TooOld {
        /// The requested time, nanoseconds.
        stamp_ns: i64,
        /// The oldest stamp held, nanoseconds.
        oldest_ns: i64,
    },
    /// A time after the newest pose by more than the tolerance.
    #[error("frame at {stamp_ns} ns is {ahead_ms:.1} ms after the newest pose at {newest_ns} ns")]
    InFuture {
        /// The requested time, nanoseconds.
        stamp_ns: i64,
        /// The newest stamp held, nanoseconds.
        newest_ns: i64,
        /// How far after it, milliseconds.
        ahead_ms: f64,
    },
    /// The two poses around the time are further apart than the gap limit.
    #[error(
        "frame at {stamp_ns} ns falls in a {gap_ms:.1} ms gap between poses (limit {limit_ms:.1} ms)"
    )]
    Gap {
        /// The requested time, nanoseconds.
        stamp_ns: i64,
        /// The time between the bracketing poses, milliseconds.
        gap_ms: f64,
        /// The limit, milliseconds.
        limit_ms: f64,
    },
}

/// One pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StampedPose {
    /// When the pose was valid.
    pub stamp: Timestamp,
    /// The body in the world.
    pub world_from_body: Isometry3<f64>,
}

/// Limits of a [`PoseBuffer`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BufferParams {
    /// Poses held (the oldest is dropped when full).
    pub capacity: usize,
    /// Bracketing poses further apart than this give no pose.
    pub max_gap: Duration,
    /// A time after the newest pose by at most this gets the newest pose (no extrapolation).
    pub future_tolerance: Duration,
}

impl Default for BufferParams {
    fn default() -> Self {
        // 4 s at 100 Hz; a frame may wait this long in the capture queue.
        Self {
            capacity: 400,
            max_gap: Duration::from_millis(200),
            future_tolerance: Duration::from_millis(10),
        }
    }
}

/// A bounded ring of stamped poses in time order.
#[derive(Debug, Clone)]
pub struct PoseBuffer {
    params: BufferParams,
    poses: VecDeque<StampedPose>,
}

impl PoseBuffer {
    /// An empty buffer (a capacity of 0 is taken as 2, the least that can interpolate).
    pub fn new(params: BufferParams) -> Self {
        let params = BufferParams {
            capacity: params.capacity.max(2),
            ..params
        };
        Self {
            poses: VecDeque::with_capacity(params.capacity),
            params,
        }
    }

    /// The limits.
    pub fn params(&self) -> &BufferParams {
        &self.params
    }

    /// Poses held.
    pub fn len(&self) -> usize {
        self.poses.len()
    }

    /// Whether no pose is held.
    pub fn is_empty(&self) -> bool {
        self.poses.is_empty()
    }

    /// The newest pose.
    pub fn latest(&self) -> Option<&StampedPose> {
        self.poses.back()
    }

    /// Adds a pose newer than all held ones; drops the oldest when full. A non-finite or
    /// out-of-order pose is refused and the buffer is unchanged.
    pub fn push(&mut self, stamp: Timestamp, world_from_body: Isometry3<f64>) -> Result<(), Error> {
        let finite = world_from_body
            .translation
            .vector
            .iter()
            .all(|v| v.is_finite())
            && world_from_body
                .rotation
                .coords
                .iter()
                .all(|v| v.is_finite());
        if !finite {
            return Err(Error::NotFinite { stamp_ns: stamp.ns });
        }
        if let Some(newest) = self.poses.back()
            && stamp.ns <= newest.stamp.ns
        {
            return Err(Error::OutOfOrder {
                stamp_ns: stamp.ns,
                newest_ns: newest.stamp.ns,
            });
        }
        if self.poses.len() == self.params.capacity {
            self.poses.pop_front();
        }
        self.poses.push_back(StampedPose {
            stamp,
            world_from_body,
        });
        Ok(())
    }

    /// The pose at `t`: interpolated between the two poses around it, exact at a pose's own
    /// stamp, the newest pose for a `t` at most `future_tolerance` after it. No pose for a `t`
    /// before the oldest pose, further in the future, or in a gap wider than `max_gap`.
    pub fn at(&self, t: Timestamp) -> Result<Isometry3<f64>, Error> {
        let (Some(oldest), Some(newest)) = (self.poses.front(), self.poses.back()) else {
            return Err(Error::Empty);
        };
        if t.ns < oldest.stamp.ns {
            return Err(Error::TooOld {
                stamp_ns: t.ns,
                oldest_ns: oldest.stamp.ns,
            });
        }
        if t.ns >= newest.stamp.ns {
            let ahead = duration_between(newest.stamp, t);
            if ahead > self.params.future_tolerance {
                return Err(Error::InFuture {
                    stamp_ns: t.ns,
                    newest_ns: newest.stamp.ns,
                    ahead_ms: ahead.as_secs_f64() * 1e3,
                });
            }
            return Ok(newest.world_from_body);
        }
        // The first pose after t; there is one, and one at or before it.
        let after = self.poses.partition_point(|p| p.stamp.ns <= t.ns);
        let (Some(a), Some(b)) = (self.poses.get(after.wrapping_sub(1)), self.poses.get(after))
        else {
            return Err(Error::Empty);
        };
        if a.stamp.ns == t.ns {
            return Ok(a.world_from_body);
        }
        let gap = duration_between(a.stamp, b.stamp);
        if gap > self.params.max_gap {
            return Err(Error::Gap {
                stamp_ns: t.ns,
                gap_ms: gap.as_secs_f64() * 1e3,
                limit_ms: self.params.max_gap.as_secs_f64() * 1e3,
            });
        }
        let s = (t.ns - a.stamp.ns) as f64 / (b.stamp.ns - a.stamp.ns) as f64;
        Ok(interpolate(&a.world_from_body, &b.world_from_body, s))
    }
}

impl Default for PoseBuffer {
    fn default() -> Self {
        Self::new(BufferParams::default())
    }
}

/// SE(3) interpolation: `s = 0` gives `a`, `s = 1` gives `b`; translation linear, rotation along
/// the shortest arc. Rotations exactly half a turn apart (no unique arc) take the nearer
/// endpoint's rotation.
pub fn interpolate(a: &Isometry3<f64>, b: &Isometry3<f64>, s: f64) -> Isometry3<f64> {
    a.try_lerp_slerp(b, s, 1e-9).unwrap_or_else(|| {
        let translation = a.translation.vector.lerp(&b.translation.vector, s);
        let rotation = if s < 0.5 { a.rotation } else { b.rotation };
        Isometry3::from_parts(translation.into(), rotation)
    })
}

// --- MAVLink NED / FRD ↔ world z-up / FLU ---

/// A vector in local NED (position, velocity) as a world vector.
pub fn ned_to_world(ned: Vector3<f64>) -> Vector3<f64> {
    Vector3::new(ned.x, -ned.y, -ned.z)
}

/// A world vector in local NED.
pub fn world_to_ned(world: Vector3<f64>) -> Vector3<f64> {
    // The map is its own inverse.
    ned_to_world(world)
}

/// An attitude from MAVLink (`ned_from_frd`: FRD body to local NED, as in `ATTITUDE_QUATERNION`
/// and `ODOMETRY`) as `world_from_flu`. Both frame changes are a half turn about x, so in
/// components `(w, x, y, z) → (w, x, −y, −z)`.
pub fn ned_frd_to_world_flu(ned_from_frd: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    let q = ned_from_frd.quaternion();
    UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(q.w, q.i, -q.j, -q.k))
}

/// The inverse of [`ned_frd_to_world_flu`]: `world_from_flu` as MAVLink's `ned_from_frd`.
pub fn world_flu_to_ned_frd(world_from_flu: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    ned_frd_to_world_flu(world_from_flu)
}

/// A MAVLink quaternion `[w, x, y, z]` (`q[0]` is w), normalised; `None` if it is not finite or
/// has a norm near zero.
pub fn mavlink_quaternion(q: [f32; 4]) -> Option<UnitQuaternion<f64>> {
    let q = nalgebra::Quaternion::new(
        f64::from(q[0]),
        f64::from(q[1]),
        f64::from(q[2]),
        f64::from(q[3]),
    );
    let n = q.norm();
    (n.is_finite() && n > 1e-6).then(|| UnitQuaternion::from_quaternion(q))
}

/// `world_from_body` (FLU) from a MAVLink local position (NED, metres) and attitude
/// (`ned_from_frd`).
pub fn pose_from_ned(
    position_ned_m: Vector3<f64>,
    ned_from_frd: &UnitQuaternion<f64>,
) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::from(ned_to_world(position_ned_m)),
        ned_frd_to_world_flu(ned_from_frd),
    )
}

/// A NED yaw (clockwise from north seen from above, radians) as a world yaw
/// (counter-clockwise from world x), and back: the same map.
pub fn ned_yaw_to_world(yaw_rad: f64) -> f64 {
    -yaw_rad
}

// --- camera extrinsics ---

/// The rotation from the camera's optical frame (x right, y down, z forward) to an FLU frame
/// looking the same way (x forward, y left, z up).
pub fn flu_from_optical() -> UnitQuaternion<f64> {
    // Columns: the optical axes written in FLU.
    let m = Matrix3::new(
        0.0, 0.0, 1.0, //
        -1.0, 0.0, 0.0, //
        0.0, -1.0, 0.0,
    );
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m))
}

/// Where the camera sits on the robot: `T_bc(θ_s) = body_from_servo_base · Rz(θ_s) ·
/// servo_from_camera`, the servo turning about its base's z axis (a camera without a servo has
/// identity `body_from_servo_base` and θ = 0).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Extrinsics {
    /// The servo's base (its axis is z) in the body frame.
    pub body_from_servo_base: Isometry3<f64>,
    /// The camera's optical frame in the servo's turning frame.
    pub servo_from_camera: Isometry3<f64>,
}

impl Extrinsics {
    /// A fixed camera at `body_from_camera`.
    pub fn fixed(body_from_camera: Isometry3<f64>) -> Self {
        Self {
            body_from_servo_base: Isometry3::identity(),
            servo_from_camera: body_from_camera,
        }
    }

    /// `T_bc(θ)`: the camera's optical frame in the body frame at servo angle `servo_angle_rad`.
    pub fn body_from_camera(&self, servo_angle_rad: f64) -> Isometry3<f64> {
        let turn = Isometry3::from_parts(
            Translation3::identity(),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), servo_angle_rad),
        );
        self.body_from_servo_base * turn * self.servo_from_camera
    }

    /// `world_from_camera = world_from_body · T_bc(θ)`.
    pub fn world_from_camera(
        &self,
        world_from_body: &Isometry3<f64>,
        servo_angle_rad: f64,
    ) -> Isometry3<f64> {
        world_from_body * self.body_from_camera(servo_angle_rad)
    }
}

#[cfg(test)]
mod tests {
    use std::f64::consts::{FRAC_PI_2, PI};

    use super::*;
    use nalgebra::{Point3, Vector3};

    fn t(ms: i64) -> Timestamp {
        Timestamp::from_ns(ms * 1_000_000)
    }

    fn yaw(rad: f64) -> UnitQuaternion<f64> {
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), rad)
    }

    fn pose(x: f64, yaw_rad: f64) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::new(x, 0.0, 0.0), yaw(yaw_rad))
    }

    fn close(a: &Isometry3<f64>, b: &Isometry3<f64>) -> bool {
        (a.translation.vector - b.translation.vector).norm() < 1e-9
            && a.rotation.angle_to(&b.rotation) < 1e-9
    }

    #[test]
    fn interpolates_translation_linearly_and_rotation_along_the_shortest_arc() {
        let mut buf = PoseBuffer::default();
        buf.push(t(0), pose(0.0, 0.0)).unwrap();
        buf.push(t(100), pose(1.0, FRAC_PI_2)).unwrap();
        let mid = buf.at(t(25)).unwrap();
        assert!(close(&mid, &pose(0.25, FRAC_PI_2 / 4.0)), "{mid:?}");
        assert!(close(&buf.at(t(0)).unwrap(), &pose(0.0, 0.0)));
        assert!(close(&buf.at(t(100)).unwrap(), &pose(1.0, FRAC_PI_2)));
        // 170° → −170° goes through 180°, not through 0°.
        let mut buf = PoseBuffer::default();
        buf.push(t(0), pose(0.0, 170f64.to_radians())).unwrap();
        // The same rotation written with the other quaternion sign.
        let far = Isometry3::from_parts(
            Translation3::new(0.0, 0.0, 0.0),
            UnitQuaternion::new_unchecked(-*yaw(-170f64.to_radians()).quaternion()),
        );
        buf.push(t(10), far).unwrap();
        let mid = buf.at(t(5)).unwrap();
        assert!(
            mid.rotation.angle_to(&yaw(PI)) < 1e-9,
            "{:?}",
            mid.rotation.euler_angles()
        );
    }

    #[test]
    fn frames_without_bracketing_poses_get_typed_errors() {
        let mut buf = PoseBuffer::default();
        assert_eq!(buf.at(t(0)), Err(Error::Empty));
        buf.push(t(1_000), pose(0.0, 0.0)).unwrap();
        buf.push(t(1_100), pose(1.0, 0.0)).unwrap();
        buf.push(t(1_500), pose(2.0, 0.0)).unwrap();
        assert!(
            matches!(buf.at(t(999)), Err(Error::TooOld { oldest_ns, .. }) if oldest_ns == t(1_000).ns)
        );
        // Within the 10 ms future tolerance: the newest pose.
        assert!(close(&buf.at(t(1_510)).unwrap(), &pose(2.0, 0.0)));
        assert!(matches!(buf.at(t(1_511)), Err(Error::InFuture { .. })));
        // 1100 → 1500 is a 400 ms gap, over the 200 ms limit.
        let err = buf.at(t(1_200)).unwrap_err();
        assert!(matches!(err, Error::Gap { .. }), "{err}");
        assert!(err.to_string().contains("400.0 ms gap"), "{err}");
        // But the poses at the ends of the gap are exact.
        assert!(close(&buf.at(t(1_100)).unwrap(), &pose(1.0, 0.0)));
    }

    #[test]
    fn push_refuses_out_of_order_and_non_finite_poses_and_drops_the_oldest_when_full() {
        let mut buf = PoseBuffer::new(BufferParams {
            capacity: 3,
            ..BufferParams::default()
        });
        for ms in [0, 10, 20, 30] {
            buf.push(t(ms), pose(ms as f64, 0.0)).unwrap();
        }
        assert_eq!(buf.len(), 3);
        assert!(
            matches!(buf.at(t(5)), Err(Error::TooOld { .. })),
            "oldest dropped"
        );
        assert!(matches!(
            buf.push(t(30), pose(0.0, 0.0)),
            Err(Error::OutOfOrder { .. })
        ));
        assert!(matches!(
            buf.push(t(40), pose(f64::NAN, 0.0)),
            Err(Error::NotFinite { .. })
        ));
        assert_eq!(buf.len(), 3);
        assert_eq!(buf.latest().unwrap().stamp, t(30));
    }

    #[test]
    fn ned_positions_and_velocities_map_to_the_z_up_world() {
        // 1 m north, 2 m east, 3 m down.
        let w = ned_to_world(Vector3::new(1.0, 2.0, 3.0));
        assert_eq!(w, Vector3::new(1.0, -2.0, -3.0));
        assert_eq!(world_to_ned(w), Vector3::new(1.0, 2.0, 3.0));
    }

    #[test]
    fn frd_ned_attitudes_map_to_flu_world_attitudes() {
        // Level, nose north: identity both ways.
        let q = ned_frd_to_world_flu(&UnitQuaternion::identity());
        assert!(q.angle() < 1e-12);
        // Yaw 90° in NED = nose east = world −y: the body's forward axis points to world −y.
        let ned = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), FRAC_PI_2);
        let q = ned_frd_to_world_flu(&ned);
        let forward = q * Vector3::x();
        assert!(
            (forward - Vector3::new(0.0, -1.0, 0.0)).norm() < 1e-12,
            "{forward}"
        );
        assert!((ned_yaw_to_world(FRAC_PI_2) + FRAC_PI_2).abs() < 1e-12);
        // Pitch up 30° in FRD (positive pitch about FRD y = right wing): nose goes up, in the
        // world the forward axis gains +z.
        let pitch = 30f64.to_radians();
        let ned = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), pitch);
        let forward = ned_frd_to_world_flu(&ned) * Vector3::x();
        assert!(
            (forward - Vector3::new(pitch.cos(), 0.0, pitch.sin())).norm() < 1e-12,
            "{forward}"
        );
        // Roll right 20° in FRD (right wing down): the FLU left axis (y) goes up in the world.
        let roll = 20f64.to_radians();
        let ned = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), roll);
        let left = ned_frd_to_world_flu(&ned) * Vector3::y();
        assert!(
            (left - Vector3::new(0.0, roll.cos(), roll.sin())).norm() < 1e-12,
            "{left}"
        );
        // Round trip.
        let any = UnitQuaternion::from_euler_angles(0.3, -0.2, 1.1);
        assert!(world_flu_to_ned_frd(&ned_frd_to_world_flu(&any)).angle_to(&any) < 1e-12);
    }

    #[test]
    fn mavlink_pose_and_quaternion_parsing() {
        // MAVLink order is w, x, y, z; yaw 90° about down.
        let h = std::f32::consts::FRAC_1_SQRT_2;
        let q = mavlink_quaternion([h, 0.0, 0.0, h]).unwrap();
        let p = pose_from_ned(Vector3::new(1.0, 2.0, -1.5), &q);
        assert!((p.translation.vector - Vector3::new(1.0, -2.0, 1.5)).norm() < 1e-12);
        let nose = p * Point3::new(1.0, 0.0, 0.0);
        assert!((nose - Point3::new(1.0, -3.0, 1.5)).norm() < 1e-6, "{nose}");
        assert!(mavlink_quaternion([0.0; 4]).is_none());
        assert!(mavlink_quaternion([f32::NAN, 0.0, 0.0, 1.0]).is_none());
        // Not normalised on the wire: normalised here.
        let q = mavlink_quaternion([2.0, 0.0, 0.0, 0.0]).unwrap();
        assert!((q.quaternion().norm() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn optical_frame_looks_along_body_forward() {
        let r = flu_from_optical();
        assert!(
            (r * Vector3::z() - Vector3::x()).norm() < 1e-12,
            "optical z = forward"
        );
        assert!(
            (r * Vector3::x() + Vector3::y()).norm() < 1e-12,
            "optical x = right"
        );
        assert!(
            (r * Vector3::y() + Vector3::z()).norm() < 1e-12,
            "optical y = down"
        );
    }

    #[test]
    fn extrinsics_compose_body_servo_and_camera() {
        // Servo base 0.1 m forward and 0.3 m up on the body; camera 0.05 m forward of the servo
        // axis, looking forward.
        let ext = Extrinsics {
            body_from_servo_base: Isometry3::translation(0.1, 0.0, 0.3),
            servo_from_camera: Isometry3::from_parts(
                Translation3::new(0.05, 0.0, 0.0),
                flu_from_optical(),
            ),
        };
        // At θ = 90° the camera sits to the body's left and looks left.
        let bc = ext.body_from_camera(FRAC_PI_2);
        assert!((bc.translation.vector - Vector3::new(0.1, 0.05, 0.3)).norm() < 1e-12);
        assert!((bc.rotation * Vector3::z() - Vector3::y()).norm() < 1e-12);
        // Body at (2, 1, 0) yawed 90°: the camera at θ = 90° looks along world −x.
        let world_from_body =
            Isometry3::from_parts(Translation3::new(2.0, 1.0, 0.0), yaw(FRAC_PI_2));
        let wc = ext.world_from_camera(&world_from_body, FRAC_PI_2);
        assert!((wc.translation.vector - Vector3::new(2.0 - 0.05, 1.0 + 0.1, 0.3)).norm() < 1e-12);
        assert!((wc.rotation * Vector3::z() + Vector3::x()).norm() < 1e-12);
        // A point 2 m in front of the camera.
        let p = wc * Point3::new(0.0, 0.0, 2.0);
        assert!(
            (p - Point3::new(2.0 - 2.05, 1.1, 0.3)).norm() < 1e-12,
            "{p}"
        );
        // A fixed camera ignores nothing and has no servo offset.
        let fixed = Extrinsics::fixed(Isometry3::translation(0.2, 0.0, 0.1));
        assert_eq!(
            fixed.body_from_camera(0.0),
            Isometry3::translation(0.2, 0.0, 0.1)
        );
    }
}
