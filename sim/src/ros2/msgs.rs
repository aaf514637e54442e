//! The ROS 2 messages the simulator speaks: the shared definitions in [`gta_proto::ros::msgs`]
//! (hand-written serde structs in `.msg` field order, golden CDR tests there), plus the
//! conversion from the simulated camera's intrinsics.

pub use gta_proto::ros::msgs::*;

/// A `sensor_msgs/CameraInfo` from the camera module's intrinsics at simulation time `ns`.
pub fn camera_info_from(info: &crate::camera::CameraInfo, ns: i64) -> CameraInfo {
    CameraInfo {
        header: Header::new(ns, &info.frame_id),
        height: info.height,
        width: info.width,
        distortion_model: info.distortion_model.clone(),
        d: info.d.clone(),
        k: info.k,
        r: info.r,
        p: info.p,
        binning_x: 0,
        binning_y: 0,
        roi: RegionOfInterest::default(),
    }
}
