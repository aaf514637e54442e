//! The four ego views of a reasoning step (paper Sec. IV-B, "Orthogonal View Selection") and
//! the grid overlay drawn on them.
//!
//! For each target angle `α ∈ {0°, 90°, 180°, 270°}` the view is the keyframe, among those
//! within `δ_s` of the current position, whose camera heading is closest to the current heading
//! plus `α`. Ties go to the nearer keyframe, then to the newer one. When no keyframe lies within
//! `δ_s`, the candidates are the keyframes within `δ_s` of the nearest keyframe instead, and the
//! selection says so ([`EgoSelection::fallback_distance_m`]).
//!
//! The overlay maps the normalised grid onto the whole image: `u = 1000 · px / width`,
//! `v = 1000 · py / height` (continuous pixel positions, pixel `i` covering `[i, i + 1)`).

use gta_proto::wire;
use nalgebra::{Isometry3, Vector3};

use crate::raster::{Image, text_size};
use crate::render::PinholeCamera;
use crate::render::bev::palette;

/// Default spatial proximity threshold `δ_s`, metres (DESIGN §5).
pub const DEFAULT_DELTA_S_M: f64 = 0.5;

/// Headings of the four views relative to the current heading, radians.
pub const VIEW_OFFSETS_RAD: [f64; 4] = [
    0.0,
    std::f64::consts::FRAC_PI_2,
    std::f64::consts::PI,
    3.0 * std::f64::consts::FRAC_PI_2,
];

/// What view selection needs of a keyframe.
#[derive(Debug, Clone, PartialEq)]
pub struct KeyframeInfo {
    /// The keyframe's id.
    pub keyframe_id: u64,
    /// Camera pose at capture time (optical frame to world).
    pub world_from_camera: Isometry3<f64>,
    /// Its intrinsics.
    pub camera: PinholeCamera,
}

impl KeyframeInfo {
    /// From a wire keyframe.
    pub fn from_wire(k: &wire::Keyframe) -> Result<Self, wire::WireError> {
        let world_from_camera =
            wire::isometry(k.world_from_camera.as_ref(), "keyframe.world_from_camera")?;
        let intrinsics = wire::require(k.intrinsics.as_ref(), "keyframe.intrinsics")?;
        Ok(Self {
            keyframe_id: k.keyframe_id,
            world_from_camera,
            camera: PinholeCamera::from_wire(intrinsics),
        })
    }

    /// Camera position, metres.
    pub fn position(&self) -> Vector3<f64> {
        self.world_from_camera.translation.vector
    }

    /// Heading of the optical axis projected on the ground plane, radians about world z from
    /// world x (`None` for a camera looking straight up or down).
    pub fn heading_rad(&self) -> Option<f64> {
        let f = self.world_from_camera.rotation * Vector3::z();
        (f.x.hypot(f.y) > 1e-6).then(|| f.y.atan2(f.x))
    }
}

/// One selected view.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EgoView {
    /// The view id the model refers to (0..=3, for 0°, 90°, 180°, 270°).
    pub view_id: u8,
    /// Index of the keyframe in the slice given to [`select_ego_views`].
    pub index: usize,
    /// The keyframe's id.
    pub keyframe_id: u64,
    /// Absolute difference between the keyframe's heading and the target heading, radians.
    pub heading_error_rad: f64,
    /// Distance from the current position, metres.
    pub distance_m: f64,
}

/// The views of one step.
#[derive(Debug, Clone, PartialEq)]
pub struct EgoSelection {
    /// Views 0..=3 in order.
    pub views: [EgoView; 4],
    /// `Some(d)` when no keyframe lay within `δ_s` and the candidates were taken around the
    /// nearest keyframe, `d` metres away.
    pub fallback_distance_m: Option<f64>,
}

/// Why no views could be selected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Error {
    /// There is no keyframe with a usable heading.
    #[error("no keyframe to select views from (none received, or all look straight up or down)")]
    NoKeyframes,
    /// The current position or heading is not finite.
    #[error("current pose is not finite")]
    NonFinitePose,
}

/// Wraps an angle to `(-π, π]`.
pub fn wrap_angle(a: f64) -> f64 {
    let tau = std::f64::consts::TAU;
    let r = a.rem_euclid(tau);
    if r > std::f64::consts::PI { r - tau } else { r }
}

/// Selects the four views for the current `position` and `heading_rad` (see the module docs).
pub fn select_ego_views(
    keyframes: &[KeyframeInfo],
    position: Vector3<f64>,
    heading_rad: f64,
    delta_s_m: f64,
) -> Result<EgoSelection, Error> {
    if !(position.iter().all(|v| v.is_finite()) && heading_rad.is_finite()) {
        return Err(Error::NonFinitePose);
    }
    let usable: Vec<(usize, f64, f64)> = keyframes
        .iter()
        .enumerate()
        .filter_map(|(i, k)| {
            let h = k.heading_rad()?;
            Some((i, h, (k.position() - position).norm()))
        })
        .filter(|(_, _, d)| d.is_finite())
        .collect();
    let nearest = usable
        .iter()
        .min_by(|a, b| a.2.total_cmp(&b.2))
        .ok_or(Error::NoKeyframes)?;
    let (centre, fallback) = if nearest.2 < delta_s_m {
        (position, None)
    } else {
        (keyframes[nearest.0].position(), Some(nearest.2))
    };
    let candidates: Vec<(usize, f64, f64)> = usable
        .iter()
        .filter(|&&(i, _, _)| (keyframes[i].position() - centre).norm() < delta_s_m.max(1e-9))
        .copied()
        .collect();
    let pick = |view_id: u8| -> EgoView {
        let target = heading_rad + VIEW_OFFSETS_RAD[view_id as usize];
        let mut best: Option<EgoView> = None;
        for &(i, h, d) in &candidates {
            let err = wrap_angle(h - target).abs();
            let cand = EgoView {
                view_id,
                index: i,
                keyframe_id: keyframes[i].keyframe_id,
                heading_error_rad: err,
                distance_m: d,
            };
            let better = best.is_none_or(|b| {
                (err, d, std::cmp::Reverse(cand.keyframe_id))
                    .partial_cmp(&(
                        b.heading_error_rad,
                        b.distance_m,
                        std::cmp::Reverse(b.keyframe_id),
                    ))
                    .is_some_and(std::cmp::Ordering::is_lt)
            });
            if better {
                best = Some(cand);
            }
        }
        // `candidates` always holds the nearest keyframe.
        best.unwrap_or(EgoView {
            view_id,
            index: nearest.0,
            keyframe_id: keyframes[nearest.0].keyframe_id,
            heading_error_rad: wrap_angle(nearest.1 - target).abs(),
            distance_m: nearest.2,
        })
    };
    Ok(EgoSelection {
        views: [pick(0), pick(1), pick(2), pick(3)],
        fallback_distance_m: fallback,
    })
}

/// Draws the normalised grid (lines every 100, labels every 200 along the top and left edges)
/// and the view id (top right) on an ego image.
pub fn overlay_ego_grid(image: &mut Image, view_id: u8) {
    let (w, h) = (i64::from(image.width()), i64::from(image.height()));
    let scale = if w >= 480 { 2 } else { 1 };
    for k in 0..=10i64 {
        let x = (k * w / 10).min(w - 1);
        let y = (k * h / 10).min(h - 1);
        let alpha = if k % 5 == 0 { 170 } else { 110 };
        for i in 0..h {
            image.blend(x, i, palette::GRID, alpha);
        }
        for i in 0..w {
            image.blend(i, y, palette::GRID, alpha);
        }
        if k % 2 == 0 && k > 0 && k < 10 {
            let text = format!("{}", k * 100);
            let (tw, th) = text_size(&text, scale);
            image.label(x - tw / 2, scale + 1, &text, scale, [0; 3], [255; 3]);
            image.label(scale + 1, y - th / 2, &text, scale, [0; 3], [255; 3]);
        }
    }
    let id = format!("V{view_id}");
    let s = scale * 2;
    let (tw, _) = text_size(&id, s);
    image.label(w - tw - 2 * s, 2 * s, &id, s, [255; 3], palette::AGENT);
}

/// Why an ego image could not be made.
#[derive(Debug, thiserror::Error)]
pub enum EgoImageError {
    /// The keyframe's JPEG does not decode.
    #[error("keyframe image: {0}")]
    Decode(#[from] crate::raster::Error),
    /// The JPEG's size is not the one its intrinsics describe (so `(u, v)` would decode to the
    /// wrong ray).
    #[error("keyframe image is {width}×{height} but its intrinsics say {iw}×{ih}")]
    SizeMismatch {
        /// JPEG width.
        width: u32,
        /// JPEG height.
        height: u32,
        /// Intrinsics width.
        iw: u32,
        /// Intrinsics height.
        ih: u32,
    },
}

/// Largest keyframe image side accepted, pixels.
pub const MAX_KEYFRAME_SIDE_PX: usize = 4096;

/// The ego image of a view: the keyframe's JPEG decoded, checked against its intrinsics, with
/// the grid and the view id drawn on it.
pub fn ego_image(jpeg: &[u8], camera: &PinholeCamera, view_id: u8) -> Result<Image, EgoImageError> {
    let mut image = Image::from_jpeg(jpeg, MAX_KEYFRAME_SIDE_PX)?;
    if (image.width(), image.height()) != (camera.width_px, camera.height_px) {
        return Err(EgoImageError::SizeMismatch {
            width: image.width(),
            height: image.height(),
            iw: camera.width_px,
            ih: camera.height_px,
        });
    }
    overlay_ego_grid(&mut image, view_id);
    Ok(image)
}

/// Normalised `(u, v)` to a continuous pixel position of an image of `width × height`, in the
/// convention of the wire's intrinsics (OpenCV / ROS: pixel `i`'s centre is at `i`, so the
/// image spans `[-0.5, width - 0.5]`; `(u, v) = (0, 0)` is the image's top-left corner).
pub fn uv_to_pixel(u: f64, v: f64, width_px: u32, height_px: u32) -> [f64; 2] {
    [
        u / 1000.0 * f64::from(width_px) - 0.5,
        v / 1000.0 * f64::from(height_px) - 0.5,
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::render::camera_looking_along;
    use nalgebra::Point3;

    fn kf(id: u64, x: f64, y: f64, yaw_deg: f64) -> KeyframeInfo {
        KeyframeInfo {
            keyframe_id: id,
            world_from_camera: camera_looking_along(
                Point3::new(x, y, 1.0),
                yaw_deg.to_radians(),
                0.0,
            ),
            camera: PinholeCamera::d435_scaled(64, 48),
        }
    }

    #[test]
    fn heading_of_a_keyframe_is_its_optical_axis() {
        let k = kf(1, 0.0, 0.0, 135.0);
        assert!((k.heading_rad().unwrap() - 135f64.to_radians()).abs() < 1e-9);
    }

    #[test]
    fn picks_the_closest_heading_per_view_among_nearby_keyframes() {
        let kfs = [
            kf(1, 0.1, 0.0, 5.0),
            kf(2, 0.0, 0.1, 95.0),
            kf(3, 0.0, 0.0, 170.0),
            kf(4, 0.2, 0.0, 265.0),
            // Far away, perfectly aligned: must not be taken.
            kf(5, 3.0, 0.0, 0.0),
            kf(6, 3.0, 0.0, 180.0),
            // Nearby, 80° off view 0.
            kf(7, 0.0, 0.0, 80.0),
        ];
        let sel = select_ego_views(&kfs, Vector3::new(0.0, 0.0, 1.0), 0.0, 0.5).unwrap();
        let ids: Vec<u64> = sel.views.iter().map(|v| v.keyframe_id).collect();
        assert_eq!(ids, [1, 2, 3, 4]);
        assert_eq!(sel.fallback_distance_m, None);
        assert!((sel.views[2].heading_error_rad - 10f64.to_radians()).abs() < 1e-9);
        // Turned by 90°: view 0 is now the 95° keyframe, and wrap-around works.
        let sel =
            select_ego_views(&kfs, Vector3::new(0.0, 0.0, 1.0), 90f64.to_radians(), 0.5).unwrap();
        let ids: Vec<u64> = sel.views.iter().map(|v| v.keyframe_id).collect();
        assert_eq!(ids, [2, 3, 4, 1]);
    }

    #[test]
    fn ties_go_to_the_nearer_then_the_newer_keyframe() {
        let kfs = [
            kf(1, 0.3, 0.0, 0.0),
            kf(2, 0.1, 0.0, 0.0),
            kf(3, 0.1, 0.0, 0.0),
        ];
        let sel = select_ego_views(&kfs, Vector3::new(0.0, 0.0, 1.0), 0.0, 0.5).unwrap();
        assert_eq!(sel.views[0].keyframe_id, 3);
    }

    #[test]
    fn falls_back_to_keyframes_around_the_nearest_one_and_says_so() {
        let kfs = [
            kf(1, 2.0, 0.0, 0.0),
            kf(2, 2.2, 0.0, 180.0),
            kf(3, 9.0, 0.0, 90.0),
        ];
        let sel = select_ego_views(&kfs, Vector3::new(0.0, 0.0, 1.0), 0.0, 0.5).unwrap();
        let d = sel.fallback_distance_m.unwrap();
        assert!((d - 2.0).abs() < 1e-9, "{d}");
        let ids: Vec<u64> = sel.views.iter().map(|v| v.keyframe_id).collect();
        // Keyframe 3 is not near keyframe 1, so it is never chosen even for 90°.
        assert!(!ids.contains(&3), "{ids:?}");
        assert_eq!((ids[0], ids[2]), (1, 2));
        assert_eq!(
            select_ego_views(&[], Vector3::zeros(), 0.0, 0.5),
            Err(Error::NoKeyframes)
        );
        assert_eq!(
            select_ego_views(&kfs, Vector3::new(f64::NAN, 0.0, 0.0), 0.0, 0.5),
            Err(Error::NonFinitePose)
        );
    }

    #[test]
    fn ego_image_decodes_the_keyframe_and_checks_its_size() {
        let jpeg = include_bytes!("../tests/fixtures/split_32x16.jpg");
        let cam = PinholeCamera::d435_scaled(32, 16);
        let img = ego_image(jpeg, &cam, 1).unwrap();
        assert_eq!((img.width(), img.height()), (32, 16));
        let wrong = PinholeCamera::d435_scaled(64, 48);
        assert!(matches!(
            ego_image(jpeg, &wrong, 1),
            Err(EgoImageError::SizeMismatch { width: 32, .. })
        ));
        assert!(matches!(
            ego_image(b"x", &cam, 1),
            Err(EgoImageError::Decode(_))
        ));
    }

    #[test]
    fn grid_overlay_marks_lines_and_the_view_id() {
        let mut img = Image::new(200, 100, [0; 3]);
        overlay_ego_grid(&mut img, 2);
        // The u = 500 line (x = 100) is light, a cell interior stays dark.
        let line = img.get(100, 55).unwrap();
        assert!(line[0] > 100, "{line:?}");
        assert_eq!(img.get(55, 55), Some([0; 3]));
        // The view label box (red) at the top right.
        let red = (150..200)
            .flat_map(|x| (0..20).map(move |y| (x, y)))
            .filter(|&(x, y)| img.get(x, y) == Some(palette::AGENT))
            .count();
        assert!(red > 20, "{red}");
        assert_eq!(uv_to_pixel(500.0, 250.0, 200, 100), [99.5, 24.5]);
    }
}
