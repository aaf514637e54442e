//! An RGB-D camera's topics with realsense-ros names and types, for any vehicle's node: colour
//! (`sensor_msgs/Image`, `rgb8`), depth aligned to colour (`16UC1`, millimetres, 0 = no depth)
//! and the colour `CameraInfo`, best effort, stamped with the frame's simulation time.

use ros2_client::{Node, Publisher};

use super::msgs::{Bytes, CameraInfo, Header, Image};
use super::node::{Error, publisher, sensor_qos, topics};
use crate::camera::{self, RgbdFrame};

/// The three publishers of one camera.
pub struct CameraTopics {
    color: Publisher<Image>,
    depth: Publisher<Image>,
    info: Publisher<CameraInfo>,
}

impl std::fmt::Debug for CameraTopics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CameraTopics").finish_non_exhaustive()
    }
}

impl CameraTopics {
    /// The realsense-ros topics ([`topics::COLOR`], [`topics::DEPTH`], [`topics::CAMERA_INFO`])
    /// on `node`.
    pub fn new(node: &mut Node) -> Result<Self, Error> {
        Self::with_names(node, topics::COLOR, topics::DEPTH, topics::CAMERA_INFO)
    }

    /// The camera's topics under other names.
    pub fn with_names(
        node: &mut Node,
        color: &str,
        depth: &str,
        info: &str,
    ) -> Result<Self, Error> {
        let qos = sensor_qos();
        Ok(Self {
            color: publisher(node, color, ("sensor_msgs", "Image"), &qos)?,
            depth: publisher(node, depth, ("sensor_msgs", "Image"), &qos)?,
            info: publisher(node, info, ("sensor_msgs", "CameraInfo"), &qos)?,
        })
    }

    /// The three messages of a frame (`info` from [`camera::RgbdCamera::camera_info`]).
    pub fn messages(frame: &RgbdFrame, info: &camera::CameraInfo) -> (Image, Image, CameraInfo) {
        let ns = frame.stamp_ns;
        let (w, h) = (frame.intrinsics.width, frame.intrinsics.height);
        let depth: Vec<u8> = frame
            .depth_mm()
            .into_iter()
            .flat_map(u16::to_le_bytes)
            .collect();
        let color = Image {
            header: Header::new(ns, &info.frame_id),
            height: h,
            width: w,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: 3 * w,
            data: Bytes(frame.rgb.clone()),
        };
        let depth = Image {
            header: Header::new(ns, &info.frame_id),
            height: h,
            width: w,
            encoding: "16UC1".into(),
            is_bigendian: 0,
            step: 2 * w,
            data: Bytes(depth),
        };
        (color, depth, super::msgs::camera_info_from(info, ns))
    }

    /// Publishes a frame (a lost sample is not an error: the streams are best effort).
    pub fn publish(&self, frame: &RgbdFrame, info: &camera::CameraInfo) {
        let (color, depth, info) = Self::messages(frame, info);
        // The info first: a receiver checks the images against it.
        let _ = self.info.publish(info);
        let _ = self.color.publish(color);
        let _ = self.depth.publish(depth);
    }
}

/// A vehicle's minimal ROS 2 presence: a node with `/clock` and the camera topics, for a
/// simulator whose vehicle speaks something else for control (the drone: `MAVLink`).
pub struct SimNode {
    node: Node,
    clock: Publisher<super::msgs::Clock>,
    camera: CameraTopics,
}

impl std::fmt::Debug for SimNode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SimNode")
            .field("node", &self.node.fully_qualified_name())
            .finish_non_exhaustive()
    }
}

impl SimNode {
    /// The node `/name` on `context` (make it with [`super::node::loopback_context`]).
    pub fn new(context: &ros2_client::Context, name: &str) -> Result<Self, Error> {
        let mut node = context
            .new_node(
                ros2_client::NodeName::new("/", name).map_err(|e| Error::Dds(format!("{e:?}")))?,
                ros2_client::NodeOptions::new().enable_rosout(false),
            )
            .map_err(|e| Error::Dds(format!("{e:?}")))?;
        let clock = publisher(
            &mut node,
            topics::CLOCK,
            ("rosgraph_msgs", "Clock"),
            &super::node::reliable_qos(1),
        )?;
        let camera = CameraTopics::new(&mut node)?;
        Ok(Self {
            node,
            clock,
            camera,
        })
    }

    /// The node, for more topics.
    pub fn node_mut(&mut self) -> &mut Node {
        &mut self.node
    }

    /// Publishes `/clock` at simulation time `now_ns`.
    pub fn publish_clock(&self, now_ns: i64) {
        let _ = self.clock.publish(super::msgs::Clock {
            clock: super::msgs::Time::from_ns(now_ns),
        });
    }

    /// Publishes a camera frame.
    pub fn publish_camera(&self, frame: &RgbdFrame, info: &camera::CameraInfo) {
        self.camera.publish(frame, info);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Intrinsics;
    use crate::ros2::msgs::Clock;
    use crate::ros2::node::{loopback_context, reliable_qos, subscription};

    fn frame() -> (RgbdFrame, camera::CameraInfo) {
        let k = Intrinsics::d435_at(4, 2);
        let frame = RgbdFrame {
            stamp_ns: 1_500_000_000,
            sequence: 0,
            world_from_camera: nalgebra::Isometry3::identity(),
            intrinsics: k,
            rgb: (0..24).collect(),
            depth_m: vec![0.0, 1.0, 2.5, 0.0005, 1.0, 1.0, 1.0, 70.0],
        };
        (frame, k.camera_info("camera_color_optical_frame"))
    }

    #[test]
    fn a_frame_becomes_realsense_shaped_messages() {
        let (f, info) = frame();
        let (color, depth, ci) = CameraTopics::messages(&f, &info);
        assert_eq!((color.encoding.as_str(), color.step), ("rgb8", 12));
        assert_eq!(color.data.0, f.rgb);
        assert_eq!((depth.encoding.as_str(), depth.step), ("16UC1", 8));
        let mm: Vec<u16> = depth
            .data
            .0
            .chunks_exact(2)
            .map(|b| u16::from_le_bytes([b[0], b[1]]))
            .collect();
        assert_eq!(mm, [0, 1000, 2500, 1, 1000, 1000, 1000, 65535]);
        assert_eq!(color.header.stamp.to_ns(), 1_500_000_000);
        assert_eq!(ci.header, color.header);
        assert_eq!((ci.width, ci.height), (4, 2));
    }

    #[test]
    fn two_loopback_participants_in_one_process_exchange_clock() {
        let domain = 220 + (std::process::id() % 12) as u16;
        let sim = SimNode::new(&loopback_context(domain).unwrap(), "gta_sim_test").unwrap();
        let ctx = loopback_context(domain).unwrap();
        let mut node = ctx
            .new_node(
                ros2_client::NodeName::new("/", "listener").unwrap(),
                ros2_client::NodeOptions::new().enable_rosout(false),
            )
            .unwrap();
        let sub = subscription::<Clock>(
            &mut node,
            topics::CLOCK,
            ("rosgraph_msgs", "Clock"),
            &reliable_qos(10),
        )
        .unwrap();
        let mut got = None;
        for i in 0..2000 {
            sim.publish_clock(i * 10_000_000);
            if let Ok(Some((m, _))) = sub.take() {
                got = Some(m);
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        let m = got.expect("no /clock within 10 s");
        assert_eq!(m.clock.to_ns() % 10_000_000, 0);
    }
}
