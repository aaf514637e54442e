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
        (color, depth, CameraInfo::from_camera(info, ns))
    }

    /// Publishes a frame (a lost sample is not an error: the streams are best effort).
    pub fn publish(&self, frame: &RgbdFrame, info: &camera::CameraInfo) {
        let (color, depth, info) = Self::messages(frame, info);
        let _ = self.color.publish(color);
        let _ = self.depth.publish(depth);
        let _ = self.info.publish(info);
    }
}
