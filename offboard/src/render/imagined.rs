//! Imagined views: the map rendered by ray casting from a hypothetical camera, for
//! counterfactual rollouts ("what would I see from there?").
//!
//! One ray per pixel centre through the pinhole model, cast with empty blocks skipped
//! ([`SkipCaster`]); a hit is drawn in the surface's voxel
//! colour with headlight shading (brighter where the surface faces the camera); a ray that meets
//! no known surface within range shows the unknown hatch of the BEV, so both images use the same
//! visual language. Rows are rendered in parallel, each pixel independently, so the result does
//! not depend on the thread count.

use gta_proto::map::VoxelMap;
use gta_proto::wire;
use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rayon::prelude::*;

use crate::raster::Image;
use crate::render::bev::palette;
use crate::render::skip::SkipCaster;

/// Pinhole intrinsics (pixel `i`'s centre at `i`, as OpenCV / ROS and `gta.proto` have it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PinholeCamera {
    /// Width, pixels.
    pub width_px: u32,
    /// Height, pixels.
    pub height_px: u32,
    /// Focal length x, pixels.
    pub fx_px: f64,
    /// Focal length y, pixels.
    pub fy_px: f64,
    /// Principal point x, pixels.
    pub cx_px: f64,
    /// Principal point y, pixels.
    pub cy_px: f64,
}

impl PinholeCamera {
    /// A RealSense D435-like camera scaled to `width × height` (90° horizontal field of view at
    /// 640 × 480 would be fx = 320; the D435's colour camera is about fx = 385 at 640).
    pub fn d435_scaled(width_px: u32, height_px: u32) -> Self {
        let k = f64::from(width_px) / 640.0;
        Self {
            width_px,
            height_px,
            fx_px: 385.0 * k,
            fy_px: 385.0 * k,
            cx_px: (f64::from(width_px) - 1.0) / 2.0,
            cy_px: (f64::from(height_px) - 1.0) / 2.0,
        }
    }

    /// From the wire's intrinsics.
    pub fn from_wire(k: &wire::CameraIntrinsics) -> Self {
        Self {
            width_px: k.width_px,
            height_px: k.height_px,
            fx_px: k.fx_px,
            fy_px: k.fy_px,
            cx_px: k.cx_px,
            cy_px: k.cy_px,
        }
    }

    /// Direction (camera optical frame, not normalised, z = 1) through continuous pixel
    /// position `(px, py)`.
    pub fn ray(&self, px: f64, py: f64) -> Vector3<f64> {
        Vector3::new(
            (px - self.cx_px) / self.fx_px,
            (py - self.cy_px) / self.fy_px,
            1.0,
        )
    }
}

/// A camera at `eye` looking horizontally along `yaw_rad` (about world z from world x), tilted
/// down by `pitch_down_rad`: its `world_from_camera` (optical frame x right, y down, z forward).
pub fn camera_looking_along(eye: Point3<f64>, yaw_rad: f64, pitch_down_rad: f64) -> Isometry3<f64> {
    let (sy, cy) = yaw_rad.sin_cos();
    let (sp, cp) = pitch_down_rad.sin_cos();
    let forward = Vector3::new(cy * cp, sy * cp, -sp);
    let right = Vector3::new(sy, -cy, 0.0);
    let down = forward.cross(&right);
    let rot = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[right, down, forward]));
    Isometry3::from_parts(
        Translation3::from(eye.coords),
        UnitQuaternion::from_rotation_matrix(&rot),
    )
}

/// How imagined views are drawn.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImaginedConfig {
    /// Rays stop after this distance, metres.
    pub max_range_m: f64,
    /// Brightness of a surface seen edge-on (1 for one facing the camera).
    pub ambient: f64,
}

impl Default for ImaginedConfig {
    fn default() -> Self {
        Self {
            max_range_m: 8.0,
            ambient: 0.45,
        }
    }
}

/// A rendered imagined view.
#[derive(Debug, Clone)]
pub struct ImaginedView {
    /// The image.
    pub image: Image,
    /// Fraction of pixels whose ray met no known surface (0..=1).
    pub unknown_fraction: f64,
}

/// Renders `map` from `world_from_camera` with `camera`.
pub fn render_imagined(
    map: &VoxelMap,
    world_from_camera: &Isometry3<f64>,
    camera: &PinholeCamera,
    config: &ImaginedConfig,
) -> ImaginedView {
    render_imagined_with(&SkipCaster::new(map), world_from_camera, camera, config)
}

/// [`render_imagined`] with the empty blocks already marked (several views of one map).
pub fn render_imagined_with(
    caster: &SkipCaster<'_>,
    world_from_camera: &Isometry3<f64>,
    camera: &PinholeCamera,
    config: &ImaginedConfig,
) -> ImaginedView {
    let w = camera.width_px as usize;
    let origin = world_from_camera.translation.vector;
    let rot = world_from_camera.rotation;
    let rows: Vec<(Vec<u8>, usize)> = (0..camera.height_px as usize)
        .into_par_iter()
        .map(|py| {
            let mut row = Vec::with_capacity(w * 3);
            let mut misses = 0;
            for px in 0..w {
                let d = rot * camera.ray(px as f64, py as f64).normalize();
                let hit = caster.cast(
                    [origin.x, origin.y, origin.z],
                    [d.x, d.y, d.z],
                    config.max_range_m,
                );
                let color = if let Some(hit) = hit {
                    let n = Vector3::from(hit.normal);
                    let facing = (-n.dot(&d)).clamp(0.0, 1.0);
                    let k = config.ambient + (1.0 - config.ambient) * facing;
                    hit.color
                        .map(|c| (f64::from(c) * k).round().clamp(0.0, 255.0) as u8)
                } else {
                    misses += 1;
                    if (px + py) % 8 == 0 {
                        palette::UNKNOWN_HATCH
                    } else {
                        palette::UNKNOWN
                    }
                };
                row.extend_from_slice(&color);
            }
            (row, misses)
        })
        .collect();
    let total = (w * camera.height_px as usize).max(1);
    let misses: usize = rows.iter().map(|r| r.1).sum();
    let data: Vec<u8> = rows.into_iter().flat_map(|r| r.0).collect();
    let image = Image::from_rgb8(camera.width_px, camera.height_px, data)
        .unwrap_or_else(|_| Image::new(camera.width_px, camera.height_px, palette::UNKNOWN));
    ImaginedView {
        image,
        unknown_fraction: misses as f64 / total as f64,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::{Room, TABLE_COLOR, default_params};

    #[test]
    fn camera_axes_follow_the_optical_convention() {
        let iso =
            camera_looking_along(Point3::new(1.0, 2.0, 1.0), std::f64::consts::FRAC_PI_2, 0.0);
        let fwd = iso.rotation * Vector3::z();
        let right = iso.rotation * Vector3::x();
        let down = iso.rotation * Vector3::y();
        assert!((fwd - Vector3::y()).norm() < 1e-12, "{fwd}");
        assert!((right - Vector3::x()).norm() < 1e-12, "{right}");
        assert!((down + Vector3::z()).norm() < 1e-12, "{down}");
    }

    #[test]
    fn looking_at_the_table_shows_it_in_the_centre_and_unknown_in_the_unobserved_corner() {
        let map = Room::with_table().build(default_params()).unwrap();
        let cam = PinholeCamera::d435_scaled(80, 60);
        // From (1, 2, 1) toward +x, tilted down 20°: the table straight ahead.
        let pose = camera_looking_along(Point3::new(1.0, 2.0, 1.0), 0.0, 0.35);
        let view = render_imagined(&map, &pose, &cam, &ImaginedConfig::default());
        let c = view.image.get(40, 30).unwrap();
        let table_like = (0..3).all(|k| c[k] <= TABLE_COLOR[k]) && c[2] > c[0];
        assert!(table_like, "centre pixel {c:?}");
        assert!(view.unknown_fraction < 0.15, "{}", view.unknown_fraction);
        // Toward the unobserved corner (5.2..6, 2.8..4) from inside the room.
        let pose = camera_looking_along(Point3::new(4.4, 2.6, 1.2), 0.785, 0.2);
        let view = render_imagined(&map, &pose, &cam, &ImaginedConfig::default());
        assert!(view.unknown_fraction > 0.3, "{}", view.unknown_fraction);
    }
}
