//! The robot's pose and servo angle from ROS 2: `nav_msgs/Odometry` on the odometry topic
//! (`odom` → `base_link`), or `/tf` ([`TfChain`]: `odom` → `base_link` directly, or
//! `map` → `odom` → `base_link` with a localizer such as AMCL publishing `map` → `odom`), into
//! the [`PoseBuffer`]; `sensor_msgs/JointState` of the servo into the [`AngleBuffer`]. Samples
//! carry the messages' stamps. The world frame is the odometry's frame, or the chain's first.

use gta_proto::ros::msgs::{JointState, Odometry, Quaternion, TfMessage};
use gta_proto::ros::node::{Error as DdsError, reliable_qos, subscription, topics};
use gta_proto::wire::Timestamp;
use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use ros2_client::{Node, Subscription};

use crate::pose::{AngleBuffer, PoseBuffer};

/// Counters of the pose source.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct PoseStats {
    /// Poses pushed into the buffer.
    pub poses: u64,
    /// Servo angles pushed.
    pub angles: u64,
    /// Messages refused: undecodable, a non-finite or zero quaternion, a stamp the buffer
    /// refused (out of order), an empty joint state.
    pub rejected: u64,
    /// Odometry transforms with no usable localization (a `/tf` chain through the odometry
    /// frame whose `world → odom` is missing or stale).
    pub not_localized: u64,
}

/// `world_from_body` from a ROS pose's parts; `None` for a zero or non-finite quaternion.
pub fn isometry(p: [f64; 3], q: &Quaternion) -> Option<Isometry3<f64>> {
    let n = (q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w).sqrt();
    if !n.is_finite() || n < 1e-9 || !p.iter().all(|v| v.is_finite()) {
        return None;
    }
    let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q.w, q.x, q.y, q.z));
    Some(Isometry3::from_parts(
        Translation3::new(p[0], p[1], p[2]),
        q,
    ))
}

/// `world_from_body` of an odometry message.
pub fn odom_pose(m: &Odometry) -> Option<Isometry3<f64>> {
    let p = m.pose.pose.position;
    isometry([p.x, p.y, p.z], &m.pose.pose.orientation)
}

/// Where poses come from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum PoseSource {
    /// `nav_msgs/Odometry` on this topic.
    Odometry(String),
    /// The `parent` → `child` transform on `/tf` (`odom` → `base_link`), through `via` when
    /// given (`map` → `odom` → `base_link`).
    Tf {
        /// The world frame.
        parent: String,
        /// The frame between (the odometry's), if any.
        via: Option<String>,
        /// The body frame.
        child: String,
    },
}

/// How long the localizer's `world → via` transform stays usable after it was published (its
/// stamp; AMCL dates it ahead by its transform tolerance and publishes with every scan, so a
/// fresh one comes at least every few seconds while it runs).
pub const LOCALIZATION_MAX_AGE_NS: i64 = 5_000_000_000;

/// Poses of the body in the world frame from `/tf` transforms (pure logic, no DDS).
///
/// Direct (`via` absent): each `world → body` transform is a pose. Through `via`: each
/// `via → body` transform (the odometry, at its high rate) composed with the latest
/// `world → via` (the localizer's correction, at its low rate) is a pose, stamped with the
/// odometry's stamp; a localizer whose last transform is older than
/// [`LOCALIZATION_MAX_AGE_NS`] at that stamp gives no pose (the robot's place in the map is not
/// known), nor does one that has sent nothing yet.
#[derive(Debug, Clone)]
pub struct TfChain {
    world: String,
    via: Option<String>,
    body: String,
    world_from_via: Option<(Timestamp, Isometry3<f64>)>,
}

/// What [`TfChain::push`] made of a transform.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TfOutcome {
    /// Not one of the chain's transforms.
    Ignored,
    /// The localizer's transform, kept.
    Localized,
    /// A pose of the body in the world frame.
    Pose(Timestamp, Isometry3<f64>),
    /// An odometry transform with no usable localization (none yet, or too old).
    NotLocalized,
}

fn frame(name: &str) -> &str {
    name.trim_start_matches('/')
}

impl TfChain {
    /// The chain `world → [via →] body`.
    pub fn new(world: &str, via: Option<&str>, body: &str) -> Self {
        Self {
            world: frame(world).to_owned(),
            via: via
                .map(|v| frame(v).to_owned())
                .filter(|v| v != frame(world)),
            body: frame(body).to_owned(),
            world_from_via: None,
        }
    }

    /// Takes the transform `parent → child` stamped `stamp`.
    pub fn push(
        &mut self,
        parent: &str,
        child: &str,
        stamp: Timestamp,
        pose: Isometry3<f64>,
    ) -> TfOutcome {
        let (parent, child) = (frame(parent), frame(child));
        let Some(via) = &self.via else {
            return if parent == self.world && child == self.body {
                TfOutcome::Pose(stamp, pose)
            } else {
                TfOutcome::Ignored
            };
        };
        if parent == self.world && child == via {
            if self.world_from_via.is_none_or(|(t, _)| stamp.ns >= t.ns) {
                self.world_from_via = Some((stamp, pose));
            }
            return TfOutcome::Localized;
        }
        if parent != via || child != self.body {
            return TfOutcome::Ignored;
        }
        match self.world_from_via {
            Some((t, world_from_via)) if stamp.ns - t.ns <= LOCALIZATION_MAX_AGE_NS => {
                TfOutcome::Pose(stamp, world_from_via * pose)
            }
            _ => TfOutcome::NotLocalized,
        }
    }
}

enum Source {
    Odometry(Subscription<Odometry>),
    Tf {
        sub: Subscription<TfMessage>,
        chain: TfChain,
    },
}

/// Where poses and the servo angle come from.
pub struct Ros2Pose {
    source: Source,
    servo: Option<(Subscription<JointState>, String)>,
    stats: PoseStats,
}

impl std::fmt::Debug for Ros2Pose {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Ros2Pose")
            .field("stats", &self.stats)
            .finish_non_exhaustive()
    }
}

impl Ros2Pose {
    /// Subscribes to the pose `source`; with `servo_joint`, to `/servo/state` for that joint's
    /// angle (an empty name takes the first joint).
    pub fn new(
        node: &mut Node,
        source: &PoseSource,
        servo_joint: Option<&str>,
    ) -> Result<Self, DdsError> {
        let qos = reliable_qos(10);
        let source = match source {
            PoseSource::Odometry(topic) => {
                Source::Odometry(subscription(node, topic, ("nav_msgs", "Odometry"), &qos)?)
            }
            PoseSource::Tf { parent, via, child } => Source::Tf {
                sub: subscription(
                    node,
                    topics::TF,
                    ("tf2_msgs", "TFMessage"),
                    &reliable_qos(100),
                )?,
                chain: TfChain::new(parent, via.as_deref(), child),
            },
        };
        let servo = match servo_joint {
            Some(j) => Some((
                subscription(
                    node,
                    topics::SERVO_STATE,
                    ("sensor_msgs", "JointState"),
                    &qos,
                )?,
                j.to_owned(),
            )),
            None => None,
        };
        Ok(Self {
            source,
            servo,
            stats: PoseStats::default(),
        })
    }

    /// The counters so far.
    pub fn stats(&self) -> PoseStats {
        self.stats
    }

    /// Moves every message that arrived into the buffers; returns the newest odometry message
    /// (for its twist; `None` with a `/tf` source).
    pub fn poll(
        &mut self,
        poses: &mut PoseBuffer,
        mut angles: Option<&mut AngleBuffer>,
    ) -> Option<Odometry> {
        let mut newest = None;
        match &mut self.source {
            Source::Odometry(sub) => loop {
                match sub.take() {
                    Ok(Some((m, _))) => {
                        let stamp = Timestamp::from_ns(m.header.stamp.to_ns());
                        match odom_pose(&m) {
                            Some(pose) if poses.push(stamp, pose).is_ok() => {
                                self.stats.poses += 1;
                            }
                            _ => self.stats.rejected += 1,
                        }
                        newest = Some(m);
                    }
                    Ok(None) => break,
                    Err(_) => self.stats.rejected += 1,
                }
            },
            Source::Tf { sub, chain } => loop {
                match sub.take() {
                    Ok(Some((m, _))) => {
                        for t in &m.transforms {
                            let p = t.transform.translation;
                            let stamp = Timestamp::from_ns(t.header.stamp.to_ns());
                            let Some(pose) = isometry([p.x, p.y, p.z], &t.transform.rotation)
                            else {
                                self.stats.rejected += 1;
                                continue;
                            };
                            match chain.push(&t.header.frame_id, &t.child_frame_id, stamp, pose) {
                                TfOutcome::Pose(stamp, pose) => {
                                    if poses.push(stamp, pose).is_ok() {
                                        self.stats.poses += 1;
                                    } else {
                                        self.stats.rejected += 1;
                                    }
                                }
                                TfOutcome::NotLocalized => self.stats.not_localized += 1,
                                TfOutcome::Ignored | TfOutcome::Localized => {}
                            }
                        }
                    }
                    Ok(None) => break,
                    Err(_) => self.stats.rejected += 1,
                }
            },
        }
        if let Some((servo, joint)) = &self.servo {
            loop {
                match servo.take() {
                    Ok(Some((m, _))) => {
                        let i = if joint.is_empty() {
                            Some(0)
                        } else {
                            m.name.iter().position(|n| n == joint)
                        };
                        let angle = i.and_then(|i| m.position.get(i)).copied();
                        let stamp = Timestamp::from_ns(m.header.stamp.to_ns());
                        let Some(buf) = angles.as_deref_mut() else {
                            continue;
                        };
                        match angle {
                            Some(a) if a.is_finite() && buf.push(stamp, a).is_ok() => {
                                self.stats.angles += 1;
                            }
                            _ => self.stats.rejected += 1,
                        }
                    }
                    Ok(None) => break,
                    Err(_) => self.stats.rejected += 1,
                }
            }
        }
        newest
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn poses_normalise_the_quaternion_and_refuse_a_zero_or_non_finite_one() {
        let q = Quaternion {
            x: 0.0,
            y: 0.0,
            z: 2.0 * (0.25f64).sin(),
            w: 2.0 * (0.25f64).cos(),
        };
        let iso = isometry([1.0, 2.0, 0.0], &q).expect("a pose");
        assert!((iso.rotation.angle() - 0.5).abs() < 1e-12);
        assert_eq!(iso.translation.vector.x, 1.0);
        let zero = Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 0.0,
        };
        assert!(isometry([0.0; 3], &zero).is_none());
        assert!(isometry([f64::NAN, 0.0, 0.0], &Quaternion::default()).is_none());
    }

    fn at(x: f64, y: f64, yaw: f64) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(x, y, 0.0),
            UnitQuaternion::from_axis_angle(&nalgebra::Vector3::z_axis(), yaw),
        )
    }

    fn s(secs: f64) -> Timestamp {
        Timestamp::from_ns((secs * 1e9) as i64)
    }

    #[test]
    fn a_direct_chain_takes_its_one_transform_and_ignores_the_rest() {
        let mut c = TfChain::new("odom", None, "base_link");
        assert_eq!(
            c.push("/odom", "base_link", s(1.0), at(1.0, 0.0, 0.0)),
            TfOutcome::Pose(s(1.0), at(1.0, 0.0, 0.0))
        );
        assert_eq!(
            c.push("base_link", "camera", s(1.0), at(0.1, 0.0, 0.0)),
            TfOutcome::Ignored
        );
        // `via` equal to the world frame is no hop.
        let mut c = TfChain::new("odom", Some("odom"), "base_link");
        assert!(matches!(
            c.push("odom", "base_link", s(1.0), at(1.0, 0.0, 0.0)),
            TfOutcome::Pose(..)
        ));
    }

    #[test]
    fn through_odom_the_pose_is_the_localizers_correction_times_the_odometry() {
        let mut c = TfChain::new("map", Some("odom"), "base_link");
        // No localization yet: no pose.
        assert_eq!(
            c.push("odom", "base_link", s(1.0), at(1.0, 0.0, 0.0)),
            TfOutcome::NotLocalized
        );
        // AMCL: the odom frame sits at (2, 1) in the map, turned 90°.
        let map_from_odom = at(2.0, 1.0, std::f64::consts::FRAC_PI_2);
        assert_eq!(
            c.push("map", "odom", s(1.2), map_from_odom),
            TfOutcome::Localized
        );
        let TfOutcome::Pose(t, p) = c.push("odom", "base_link", s(1.1), at(1.0, 0.0, 0.0)) else {
            panic!("a pose")
        };
        assert_eq!(t, s(1.1), "stamped with the odometry");
        assert!((p.translation.vector - nalgebra::Vector3::new(2.0, 2.0, 0.0)).norm() < 1e-12);
        assert!((p.rotation.angle() - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        // An older localization arriving late does not replace the newer one.
        c.push("map", "odom", s(0.5), at(0.0, 0.0, 0.0));
        let TfOutcome::Pose(_, p) = c.push("odom", "base_link", s(2.0), at(0.0, 0.0, 0.0)) else {
            panic!("a pose")
        };
        assert!((p.translation.vector.x - 2.0).abs() < 1e-12);
        // The localizer silent for more than 5 s: not localized any more.
        assert_eq!(
            c.push("odom", "base_link", s(6.3), at(0.0, 0.0, 0.0)),
            TfOutcome::NotLocalized
        );
        assert!(matches!(
            c.push("odom", "base_link", s(6.2), at(0.0, 0.0, 0.0)),
            TfOutcome::Pose(..)
        ));
    }
}
