//! The drone's ROS 2 side beside its `MAVLink` link: `/clock`, the camera with realsense-ros names
//! and types (see [`super::camera`]) and `/tf` `base_link` → `camera_color_optical_frame`, all
//! stamped with simulation time, on a loopback-only participant
//! ([`super::node::loopback_context`]).
//!
//! Rates are in simulation time, on the grid from t = 0: `/clock` 100 Hz, `/tf` 10 Hz, the camera
//! at its own rate. The camera sees the state before a step, stamped with that step's start
//! time (as the rover's). [`DroneRos`] holds the renderer, which is not `Send`: make it on the
//! thread that steps the physics.

use nalgebra::Isometry3;
use ros2_client::{Context, Publisher};

use super::camera::SimNode;
use super::msgs::{self, Header, TfMessage, Transform, TransformStamped};
use super::node::{self, publisher, reliable_qos, topics};
use super::server::CameraOptions;
use crate::camera::{self, CameraConfig, RgbdCamera};
use crate::serve::DroneSim;
use crate::vehicle::drone;

/// The ROS 2 node's name.
pub const NODE_NAME: &str = "gta_sim_drone";

/// The camera's optical frame (the `frame_id` of its images and of `/tf`'s child).
pub const OPTICAL_FRAME: &str = "camera_color_optical_frame";

/// Errors of the drone's ROS 2 side.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// DDS failed.
    #[error(transparent)]
    Ros(#[from] node::Error),
    /// The camera failed.
    #[error("drone camera: {0}")]
    Camera(#[from] camera::CameraError),
}

const MS: i64 = 1_000_000;

/// The drone's node, its camera and the rates they publish at.
pub struct DroneRos {
    node: SimNode,
    tf: Publisher<TfMessage>,
    camera: Option<RgbdCamera>,
    frames: u64,
    last_frame_ns: Option<i64>,
}

impl std::fmt::Debug for DroneRos {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DroneRos")
            .field("node", &self.node)
            .field("camera", &self.camera.is_some())
            .field("frames", &self.frames)
            .finish_non_exhaustive()
    }
}

fn due(now_ns: i64, step_ns: i64, period_ns: i64) -> bool {
    now_ns % period_ns < step_ns
}

impl DroneRos {
    /// The node [`NODE_NAME`] on `context`, with the drone's camera [`drone::CAMERA`] of `sim`
    /// streaming at `camera` (`None`: `/clock` and `/tf` only).
    pub fn new(
        context: &Context,
        sim: &DroneSim,
        camera: Option<CameraOptions>,
    ) -> Result<Self, Error> {
        let mut node = SimNode::new(context, NODE_NAME)?;
        let tf = publisher(
            node.node_mut(),
            topics::TF,
            ("tf2_msgs", "TFMessage"),
            &reliable_qos(100),
        )?;
        let camera = camera
            .map(|c| {
                RgbdCamera::from_model_camera(
                    sim.physics().model(),
                    drone::CAMERA,
                    c.width,
                    c.height,
                    CameraConfig {
                        rate_hz: c.rate_hz,
                        frame_id: OPTICAL_FRAME.to_owned(),
                        ..CameraConfig::default()
                    },
                )
            })
            .transpose()?;
        Ok(Self {
            node,
            tf,
            camera,
            frames: 0,
            last_frame_ns: None,
        })
    }

    /// Camera frames published so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// The stamp of the last camera frame published (ns of simulation time).
    pub fn last_frame_ns(&self) -> Option<i64> {
        self.last_frame_ns
    }

    /// Before a physics step: the camera frame due at the current time, if any.
    pub fn before_step(&mut self, sim: &mut DroneSim) -> Result<(), Error> {
        let Some(cam) = self.camera.as_mut() else {
            return Ok(());
        };
        let now_ns = sim.clock().now_ns();
        if !cam.due(now_ns) {
            return Ok(());
        }
        let pose = camera::model_camera_pose(sim.physics().data(), drone::CAMERA)?;
        let frame = cam.render(sim.physics_mut(), &pose, now_ns)?;
        self.node.publish_camera(&frame, &cam.camera_info());
        self.frames += 1;
        self.last_frame_ns = Some(now_ns);
        Ok(())
    }

    /// Publishes `/clock` at `now_ns` (while paused: the frozen time, to say it is alive).
    pub fn publish_clock(&self, now_ns: i64) {
        self.node.publish_clock(now_ns);
    }

    /// After a physics step: `/clock` and `/tf` when due at the new time.
    pub fn after_step(&mut self, sim: &DroneSim) {
        let now_ns = sim.clock().now_ns();
        let step_ns = sim.clock().step_ns();
        if due(now_ns, step_ns, 10 * MS) {
            self.node.publish_clock(now_ns);
        }
        if due(now_ns, step_ns, 100 * MS)
            && let Ok(optical) = camera::model_camera_pose(sim.physics().data(), drone::CAMERA)
        {
            let s = sim.state();
            let base = Isometry3::from_parts(s.position.into(), s.attitude);
            let base_from_optical = base.inverse() * optical;
            let v = base_from_optical.translation.vector;
            let _ = self.tf.publish(TfMessage {
                transforms: vec![TransformStamped {
                    header: Header::new(now_ns, "base_link"),
                    child_frame_id: OPTICAL_FRAME.into(),
                    transform: Transform {
                        translation: msgs::Point {
                            x: v.x,
                            y: v.y,
                            z: v.z,
                        },
                        rotation: msgs::Quaternion::from_unit(&base_from_optical.rotation),
                    },
                }],
            });
        }
    }
}
