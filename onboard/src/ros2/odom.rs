//! The robot's pose and servo angle from ROS 2: `nav_msgs/Odometry` on the odometry topic
//! (`odom` → `base_link`), or one transform of `/tf`, into the [`PoseBuffer`];
//! `sensor_msgs/JointState` of the servo into the [`AngleBuffer`]. Samples carry the messages'
//! stamps. The world frame is the odometry (or the transform's parent) frame.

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
    /// The `parent` → `child` transform on `/tf` (`odom` → `base_link`).
    Tf {
        /// The world frame.
        parent: String,
        /// The body frame.
        child: String,
    },
}

enum Source {
    Odometry(Subscription<Odometry>),
    Tf {
        sub: Subscription<TfMessage>,
        parent: String,
        child: String,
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
            PoseSource::Tf { parent, child } => Source::Tf {
                sub: subscription(
                    node,
                    topics::TF,
                    ("tf2_msgs", "TFMessage"),
                    &reliable_qos(100),
                )?,
                parent: parent.clone(),
                child: child.clone(),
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
        match &self.source {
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
            Source::Tf { sub, parent, child } => loop {
                match sub.take() {
                    Ok(Some((m, _))) => {
                        for t in m.transforms.iter().filter(|t| {
                            t.header.frame_id.trim_start_matches('/') == parent
                                && t.child_frame_id.trim_start_matches('/') == child
                        }) {
                            let p = t.transform.translation;
                            let stamp = Timestamp::from_ns(t.header.stamp.to_ns());
                            match isometry([p.x, p.y, p.z], &t.transform.rotation) {
                                Some(pose) if poses.push(stamp, pose).is_ok() => {
                                    self.stats.poses += 1;
                                }
                                _ => self.stats.rejected += 1,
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
}
