//! Keyframe selection: which camera frames go to the server as keyframes (colour JPEG, pose,
//! intrinsics) for the reasoning interface's ego views.
//!
//! A frame becomes a keyframe when the camera moved more than `position_bin_m` or turned more
//! than `heading_bin_rad` since the last keyframe, and always when it was taken at a scan angle
//! (the 4-view scan, paper Sec. III). Heading is the camera's viewing direction projected onto
//! the world x-y plane; a camera looking (nearly) straight up or down has no heading, and only
//! its position counts. The selector remembers only the last keyframe: constant memory.
//!
//! [`encode`] turns a selected frame into the wire `Keyframe` (JPEG colour, optional zstd depth).

pub mod encode;

use std::f64::consts::{PI, TAU};

use nalgebra::{Isometry3, Vector3};

/// Thresholds of the selector.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Params {
    /// Movement since the last keyframe that makes a new one, metres.
    pub position_bin_m: f64,
    /// Turn since the last keyframe that makes a new one, radians.
    pub heading_bin_rad: f64,
}

impl Default for Params {
    fn default() -> Self {
        // δ_s = 0.5 m (DESIGN §5); 30° keeps 12 headings per place, 3 per scan quadrant.
        Self {
            position_bin_m: 0.5,
            heading_bin_rad: 30f64.to_radians(),
        }
    }
}

/// Why a frame was selected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Reason {
    /// The first frame.
    First,
    /// Taken at scan angle `index` (0..4 for 0°, 90°, 180°, 270°).
    ScanAngle(u32),
    /// The camera moved more than the position bin.
    Moved,
    /// The camera turned more than the heading bin.
    Turned,
}

/// A selected frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Selected {
    /// The keyframe's id, from 0, in order of selection.
    pub keyframe_id: u64,
    /// Why.
    pub reason: Reason,
}

impl Selected {
    /// The scan angle index for the wire `Keyframe`, if it was taken at one.
    pub fn scan_angle_index(&self) -> Option<u32> {
        match self.reason {
            Reason::ScanAngle(i) => Some(i),
            _ => None,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Last {
    position: Vector3<f64>,
    heading_rad: Option<f64>,
}

/// Picks keyframes from the stream of frames.
#[derive(Debug, Clone, PartialEq)]
pub struct KeyframeSelector {
    params: Params,
    last: Option<Last>,
    next_id: u64,
}

/// The camera's heading (world yaw of its optical z axis), if it is not looking straight up or
/// down (within about 6° of vertical).
pub fn camera_heading_rad(world_from_camera: &Isometry3<f64>) -> Option<f64> {
    let look = world_from_camera.rotation * Vector3::z();
    let horizontal = look.x.hypot(look.y);
    (horizontal > 0.1).then(|| look.y.atan2(look.x))
}

/// `a − b` wrapped into `[−π, π)`.
pub fn angle_difference(a: f64, b: f64) -> f64 {
    (a - b + PI).rem_euclid(TAU) - PI
}

impl KeyframeSelector {
    /// A selector that has seen nothing.
    pub fn new(params: Params) -> Self {
        Self {
            params,
            last: None,
            next_id: 0,
        }
    }

    /// The thresholds.
    pub fn params(&self) -> &Params {
        &self.params
    }

    /// Offers a frame taken from `world_from_camera`, `scan_angle` set when it was taken at a
    /// scan angle. Returns the selection if it becomes a keyframe (and remembers it), `None`
    /// otherwise. A non-finite pose is never selected.
    pub fn offer(
        &mut self,
        world_from_camera: &Isometry3<f64>,
        scan_angle: Option<u32>,
    ) -> Option<Selected> {
        let position = world_from_camera.translation.vector;
        if !(position.iter().all(|v| v.is_finite())
            && world_from_camera
                .rotation
                .coords
                .iter()
                .all(|v| v.is_finite()))
        {
            return None;
        }
        let heading_rad = camera_heading_rad(world_from_camera);
        let reason = if let Some(i) = scan_angle {
            Reason::ScanAngle(i)
        } else if let Some(last) = self.last {
            if (position - last.position).norm() > self.params.position_bin_m {
                Reason::Moved
            } else {
                match (heading_rad, last.heading_rad) {
                    (Some(h), Some(l))
                        if angle_difference(h, l).abs() > self.params.heading_bin_rad =>
                    {
                        Reason::Turned
                    }
                    // Turning from vertical to horizontal (or back) is a new view.
                    (Some(_), None) | (None, Some(_)) => Reason::Turned,
                    _ => return None,
                }
            }
        } else {
            Reason::First
        };
        self.last = Some(Last {
            position,
            heading_rad,
        });
        let keyframe_id = self.next_id;
        self.next_id += 1;
        Some(Selected {
            keyframe_id,
            reason,
        })
    }
}

impl Default for KeyframeSelector {
    fn default() -> Self {
        Self::new(Params::default())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pose::flu_from_optical;
    use nalgebra::{Translation3, UnitQuaternion};

    /// A camera at `(x, y, 1)` looking horizontally along world yaw `yaw_deg`.
    fn cam(x: f64, y: f64, yaw_deg: f64) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(x, y, 1.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_deg.to_radians())
                * flu_from_optical(),
        )
    }

    #[test]
    fn first_frame_then_only_when_moved_or_turned_past_a_bin() {
        let mut sel = KeyframeSelector::default();
        let first = sel.offer(&cam(0.0, 0.0, 0.0), None).unwrap();
        assert_eq!((first.keyframe_id, first.reason), (0, Reason::First));
        assert_eq!(sel.offer(&cam(0.3, 0.3, 20.0), None), None, "0.42 m, 20°");
        let moved = sel.offer(&cam(0.4, 0.4, 0.0), None).unwrap();
        assert_eq!((moved.keyframe_id, moved.reason), (1, Reason::Moved));
        assert_eq!(sel.offer(&cam(0.4, 0.4, 29.0), None), None);
        let turned = sel.offer(&cam(0.4, 0.4, 31.0), None).unwrap();
        assert_eq!((turned.keyframe_id, turned.reason), (2, Reason::Turned));
        assert_eq!(turned.scan_angle_index(), None);
        // Compared with the last keyframe (31°), not the first: 50° is 19° away.
        assert_eq!(sel.offer(&cam(0.4, 0.4, 50.0), None), None);
    }

    #[test]
    fn heading_wraps_around() {
        let mut sel = KeyframeSelector::default();
        sel.offer(&cam(0.0, 0.0, 170.0), None).unwrap();
        assert_eq!(
            sel.offer(&cam(0.0, 0.0, -170.0), None),
            None,
            "20° across ±180°"
        );
        assert_eq!(
            sel.offer(&cam(0.0, 0.0, -130.0), None).map(|s| s.reason),
            Some(Reason::Turned)
        );
        assert!(
            (angle_difference(-170f64.to_radians(), 170f64.to_radians()) - 20f64.to_radians())
                .abs()
                < 1e-12
        );
    }

    #[test]
    fn scan_angles_are_always_keyframes() {
        let mut sel = KeyframeSelector::default();
        sel.offer(&cam(0.0, 0.0, 0.0), None).unwrap();
        for i in 0..4 {
            let s = sel.offer(&cam(0.0, 0.0, 0.0), Some(i)).unwrap();
            assert_eq!(s.reason, Reason::ScanAngle(i));
            assert_eq!(s.scan_angle_index(), Some(i));
        }
    }

    #[test]
    fn a_camera_looking_down_has_no_heading_and_counts_by_position() {
        let down = Isometry3::from_parts(
            Translation3::new(0.0, 0.0, 1.0),
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), PI),
        );
        assert_eq!(camera_heading_rad(&down), None);
        let mut sel = KeyframeSelector::default();
        sel.offer(&down, None).unwrap();
        let spun = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 1.0) * down.rotation;
        let spun = Isometry3::from_parts(down.translation, spun);
        assert_eq!(sel.offer(&spun, None), None, "no heading to compare");
        assert_eq!(
            sel.offer(&cam(0.0, 0.0, 0.0), None).map(|s| s.reason),
            Some(Reason::Turned),
            "from looking down to looking ahead"
        );
    }

    #[test]
    fn non_finite_poses_are_never_selected() {
        let mut sel = KeyframeSelector::default();
        assert_eq!(sel.offer(&cam(f64::NAN, 0.0, 0.0), None), None);
        assert_eq!(
            sel.offer(&cam(0.0, 0.0, 0.0), None).map(|s| s.keyframe_id),
            Some(0)
        );
    }
}
