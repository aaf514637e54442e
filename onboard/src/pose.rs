//! Poses: a bounded buffer of stamped `world_from_body` poses interpolated (SE(3): linear in
//! translation, spherical in rotation) to each frame's capture time, and the same for the servo
//! angle (linear); a frame without bracketing samples gets a typed [`enum@Error`] and is not
//! integrated; the conversions from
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

/// Why a sample was not accepted, or a time has none. `what` names the buffer (`"pose"`,
/// `"servo angle"`).
#[derive(Debug, Clone, PartialEq, Error)]
pub enum Error {
    /// The buffer holds nothing.
    #[error("no {what} received yet")]
    Empty {
        /// The buffer's contents.
        what: &'static str,
    },
    /// A sample with a NaN or infinite component.
    #[error("{what} at {stamp_ns} ns is not finite")]
    NotFinite {
        /// The buffer's contents.
        what: &'static str,
        /// Its stamp, nanoseconds.
        stamp_ns: i64,
    },
    /// A sample not newer than the newest one held.
    #[error("{what} at {stamp_ns} ns is not newer than the newest one at {newest_ns} ns")]
    OutOfOrder {
        /// The buffer's contents.
        what: &'static str,
        /// Its stamp, nanoseconds.
        stamp_ns: i64,
        /// The newest stamp held, nanoseconds.
        newest_ns: i64,
    },
    /// A time before the oldest sample held.
    #[error("frame at {stamp_ns} ns is older than the oldest {what} at {oldest_ns} ns")]
    TooOld {
        /// The buffer's contents.
        what: &'static str,
        /// The requested time, nanoseconds.
        stamp_ns: i64,
        /// The oldest stamp held, nanoseconds.
        oldest_ns: i64,
    },
    /// A time after the newest sample by more than the tolerance.
    #[error("frame at {stamp_ns} ns is {ahead_ms:.1} ms after the newest {what} at {newest_ns} ns")]
    InFuture {
        /// The buffer's contents.
        what: &'static str,
        /// The requested time, nanoseconds.
        stamp_ns: i64,
        /// The newest stamp held, nanoseconds.
        newest_ns: i64,
        /// How far after it, milliseconds.
        ahead_ms: f64,
    },
    /// The two samples around the time are further apart than the gap limit.
    #[error(
        "frame at {stamp_ns} ns falls in a {gap_ms:.1} ms gap between {what} samples (limit {limit_ms:.1} ms)"
    )]
    Gap {
        /// The buffer's contents.
        what: &'static str,
        /// The requested time, nanoseconds.
        stamp_ns: i64,
        /// The time between the bracketing samples, milliseconds.
        gap_ms: f64,
        /// The limit, milliseconds.
        limit_ms: f64,
    },
}

/// A value that a [`TimeBuffer`] can hold and interpolate.
pub trait Interpolate: Copy {
    /// The value a fraction `s` (in `[0, 1]`) of the way from `a` to `b`.
    fn interpolate(a: &Self, b: &Self, s: f64) -> Self;
    /// Whether every component is finite.
    fn is_finite(&self) -> bool;
}

impl Interpolate for Isometry3<f64> {
    fn interpolate(a: &Self, b: &Self, s: f64) -> Self {
        interpolate(a, b, s)
    }

    fn is_finite(&self) -> bool {
        self.translation.vector.iter().all(|v| f64::is_finite(*v))
            && self.rotation.coords.iter().all(|v| f64::is_finite(*v))
    }
}

/// A servo angle, radians (linear: a servo does not wrap).
impl Interpolate for f64 {
    fn interpolate(a: &Self, b: &Self, s: f64) -> Self {
        a + (b - a) * s
    }

    fn is_finite(&self) -> bool {
        f64::is_finite(*self)
    }
}

/// One sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stamped<T> {
    /// When the value was valid.
    pub stamp: Timestamp,
    /// The value (for poses: `world_from_body`).
    pub value: T,
}

/// Limits of a [`TimeBuffer`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BufferParams {
    /// Samples held (the oldest is dropped when full).
    pub capacity: usize,
    /// Bracketing samples further apart than this give no value.
    pub max_gap: Duration,
    /// A time after the newest sample by at most this gets the newest value (no
    /// extrapolation).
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

/// A bounded ring of stamped values in time order, interpolated to any time between them.
#[derive(Debug, Clone)]
pub struct TimeBuffer<T> {
    what: &'static str,
    params: BufferParams,
    samples: VecDeque<Stamped<T>>,
}

/// Stamped `world_from_body` poses.
pub type PoseBuffer = TimeBuffer<Isometry3<f64>>;
/// Stamped servo angles, radians.
pub type AngleBuffer = TimeBuffer<f64>;

impl PoseBuffer {
    /// An empty pose buffer.
    pub fn poses(params: BufferParams) -> Self {
        Self::new("pose", params)
    }
}

impl AngleBuffer {
    /// An empty servo-angle buffer.
    pub fn servo_angles(params: BufferParams) -> Self {
        Self::new("servo angle", params)
    }
}

impl<T: Interpolate> TimeBuffer<T> {
    /// An empty buffer of `what` (named in errors); a capacity below 2 is taken as 2, the
    /// least that can interpolate.
    pub fn new(what: &'static str, params: BufferParams) -> Self {
        let params = BufferParams {
            capacity: params.capacity.max(2),
            ..params
        };
        Self {
            what,
            samples: VecDeque::with_capacity(params.capacity),
            params,
        }
    }

    /// The limits.
    pub fn params(&self) -> &BufferParams {
        &self.params
    }

    /// Samples held.
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    /// Whether nothing is held.
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// The newest sample.
    pub fn latest(&self) -> Option<&Stamped<T>> {
        self.samples.back()
    }

    /// Adds a sample newer than all held ones; drops the oldest when full. A non-finite or
    /// out-of-order sample is refused and the buffer is unchanged.
    pub fn push(&mut self, stamp: Timestamp, value: T) -> Result<(), Error> {
        let what = self.what;
        if !value.is_finite() {
            return Err(Error::NotFinite {
                what,
                stamp_ns: stamp.ns,
            });
        }
        if let Some(newest) = self.samples.back()
            && stamp.ns <= newest.stamp.ns
        {
            return Err(Error::OutOfOrder {
                what,
                stamp_ns: stamp.ns,
                newest_ns: newest.stamp.ns,
            });
        }
        if self.samples.len() == self.params.capacity {
            self.samples.pop_front();
        }
        self.samples.push_back(Stamped { stamp, value });
        Ok(())
    }

    /// The value at `t`: interpolated between the two samples around it, exact at a sample's
    /// own stamp, the newest value for a `t` at most `future_tolerance` after it. Nothing for a
    /// `t` before the oldest sample, further in the future, or in a gap wider than `max_gap`.
    pub fn at(&self, t: Timestamp) -> Result<T, Error> {
        let what = self.what;
        let (Some(oldest), Some(newest)) = (self.samples.front(), self.samples.back()) else {
            return Err(Error::Empty { what });
        };
        if t.ns < oldest.stamp.ns {
            return Err(Error::TooOld {
                what,
                stamp_ns: t.ns,
                oldest_ns: oldest.stamp.ns,
            });
        }
        if t.ns >= newest.stamp.ns {
            let ahead = duration_between(newest.stamp, t);
            if ahead > self.params.future_tolerance {
                return Err(Error::InFuture {
                    what,
                    stamp_ns: t.ns,
                    newest_ns: newest.stamp.ns,
                    ahead_ms: ahead.as_secs_f64() * 1e3,
                });
            }
            return Ok(newest.value);
        }
        // The first sample after t; there is one, and one at or before it.
        let after = self.samples.partition_point(|p| p.stamp.ns <= t.ns);
        let (Some(a), Some(b)) = (
            self.samples.get(after.wrapping_sub(1)),
            self.samples.get(after),
        ) else {
            return Err(Error::Empty { what });
        };
        if a.stamp.ns == t.ns {
            return Ok(a.value);
        }
        let gap = duration_between(a.stamp, b.stamp);
        if gap > self.params.max_gap {
            return Err(Error::Gap {
                what,
                stamp_ns: t.ns,
                gap_ms: gap.as_secs_f64() * 1e3,
                limit_ms: self.params.max_gap.as_secs_f64() * 1e3,
            });
        }
        let s = (t.ns - a.stamp.ns) as f64 / (b.stamp.ns - a.stamp.ns) as f64;
        Ok(T::interpolate(&a.value, &b.value, s))
    }
}

impl Default for PoseBuffer {
    fn default() -> Self {
        Self::poses(BufferParams::default())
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

/// `world_from_camera` at capture time `t`: the body pose and (with a servo) the servo angle
/// interpolated to `t`, composed with the extrinsics. Either buffer's error means the frame has
/// no pose and is not integrated.
pub fn camera_pose_at(
    poses: &PoseBuffer,
    servo_angles: Option<&AngleBuffer>,
    extrinsics: &Extrinsics,
    t: Timestamp,
) -> Result<Isometry3<f64>, Error> {
    let world_from_body = poses.at(t)?;
    let angle = servo_angles.map_or(Ok(0.0), |a| a.at(t))?;
    Ok(extrinsics.world_from_camera(&world_from_body, angle))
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
        assert_eq!(buf.at(t(0)), Err(Error::Empty { what: "pose" }));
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
        let mut buf = PoseBuffer::poses(BufferParams {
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
    fn servo_angles_interpolate_linearly_with_the_same_limits() {
        let mut buf = AngleBuffer::servo_angles(BufferParams::default());
        assert!(
            buf.at(t(0))
                .unwrap_err()
                .to_string()
                .contains("no servo angle")
        );
        buf.push(t(0), 0.0).unwrap();
        buf.push(t(100), FRAC_PI_2).unwrap();
        assert!((buf.at(t(50)).unwrap() - FRAC_PI_2 / 2.0).abs() < 1e-12);
        let err = buf.at(t(200)).unwrap_err();
        assert!(
            err.to_string().contains("after the newest servo angle"),
            "{err}"
        );
        assert!(matches!(
            buf.push(t(150), f64::NAN),
            Err(Error::NotFinite {
                what: "servo angle",
                ..
            })
        ));
    }

    #[test]
    fn camera_pose_at_capture_time_uses_both_buffers() {
        let ext = Extrinsics {
            body_from_servo_base: Isometry3::translation(0.0, 0.0, 0.3),
            servo_from_camera: Isometry3::from_parts(Translation3::identity(), flu_from_optical()),
        };
        let mut poses = PoseBuffer::default();
        poses.push(t(0), pose(0.0, 0.0)).unwrap();
        poses.push(t(100), pose(1.0, 0.0)).unwrap();
        let mut angles = AngleBuffer::servo_angles(BufferParams::default());
        angles.push(t(0), 0.0).unwrap();
        angles.push(t(100), PI).unwrap();
        // Halfway: body at x = 0.5, servo at 90°: the camera looks along world +y.
        let wc = camera_pose_at(&poses, Some(&angles), &ext, t(50)).unwrap();
        assert!((wc.translation.vector - Vector3::new(0.5, 0.0, 0.3)).norm() < 1e-12);
        assert!((wc.rotation * Vector3::z() - Vector3::y()).norm() < 1e-9);
        // Without a servo the camera looks forward.
        let wc = camera_pose_at(&poses, None, &ext, t(50)).unwrap();
        assert!((wc.rotation * Vector3::z() - Vector3::x()).norm() < 1e-12);
        // A servo angle missing at that time: no pose.
        let mut late = AngleBuffer::servo_angles(BufferParams::default());
        late.push(t(80), 0.0).unwrap();
        assert!(matches!(
            camera_pose_at(&poses, Some(&late), &ext, t(50)),
            Err(Error::TooOld {
                what: "servo angle",
                ..
            })
        ));
    }

    proptest::proptest! {
        #[test]
        fn interpolation_moves_a_fraction_s_along_the_shortest_arc(
            ta in proptest::array::uniform3(-5.0f64..5.0),
            tb in proptest::array::uniform3(-5.0f64..5.0),
            ra in proptest::array::uniform3(-3.0f64..3.0),
            rb in proptest::array::uniform3(-3.0f64..3.0),
            s in 0.0f64..1.0,
        ) {
            let a = Isometry3::new(Vector3::from(ta), Vector3::from(ra));
            let b = Isometry3::new(Vector3::from(tb), Vector3::from(rb));
            let full = a.rotation.angle_to(&b.rotation);
            proptest::prop_assume!(full < PI - 1e-3);
            let m = interpolate(&a, &b, s);
            let want = a.translation.vector + (b.translation.vector - a.translation.vector) * s;
            proptest::prop_assert!((m.translation.vector - want).norm() < 1e-9);
            proptest::prop_assert!((a.rotation.angle_to(&m.rotation) - s * full).abs() < 1e-6);
            proptest::prop_assert!((m.rotation.angle_to(&b.rotation) - (1.0 - s) * full).abs() < 1e-6);
        }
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
