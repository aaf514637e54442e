//! RGB-D cameras rendered headless with `MuJoCo`'s renderer on EGL (Mesa llvmpipe without a GPU).
//!
//! An [`RgbdCamera`] renders colour (RGB8) and depth (metres) from any `world_from_camera` pose, so
//! any vehicle can carry one: the caller passes the pose of the camera's optical frame (x right,
//! y down, z forward, DESIGN §4) each frame. The GL camera is a `MuJoCo` "user" camera whose
//! frustum is made from the [`Intrinsics`] (any focal lengths and principal point, square or
//! not), with the camera's own near and far clip planes; multisampling, shadows, reflections,
//! skybox and haze are off.
//!
//! **Pixel convention** (ROS `CameraInfo`, `OpenCV`, and gta-onboard's mapping): pixel `(u, v)` is
//! column `u`, row `v`, row 0 at the top; its centre is at the continuous image coordinate
//! `(u, v)`, so the image spans `[-0.5, W - 0.5] × [-0.5, H - 0.5]`. A point `(x, y, z)` in the
//! optical frame lands at `u = fx·x/z + cx`, `v = fy·y/z + cy`. The image centre is
//! `((W - 1) / 2, (H - 1) / 2)`, which is the default principal point.
//!
//! **Depth** is z-depth along the optical axis in metres (not the distance along the ray),
//! recovered exactly from the reversed-z depth buffer with the camera's near/far planes:
//! `d = f·n / (n + z_w·(f - n))` in `f64`. Pixels with no surface within the far plane are 0,
//! as in a RealSense image; the optional [`DepthNoise`] model adds a D435-like error.
//!
//! The GL context is not `Send`: keep a camera on the thread that made it. Several cameras may
//! share a thread (each makes its context current before drawing).

mod gl;
mod noise;

use std::sync::Arc;

use mujoco_rs::prelude::{
    MjData, MjModel, MjrRectangle, MjtObjBase, MjtRndFlag, MjvCamera, MjvGLCamera, MjvOption,
    MjvPerturb, MjvScene,
};
use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

pub use gl::EGL_PACKAGES;
pub use noise::{DepthNoise, depth_edges};

use crate::physics::Physics;

/// Errors from making or using a camera.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    /// No EGL library or device could give an OpenGL context.
    #[error(
        "headless rendering needs EGL with Mesa (on Debian/Ubuntu: `apt-get install {}`): {detail}",
        gl::EGL_PACKAGES
    )]
    EglUnavailable {
        /// What EGL said.
        detail: String,
    },
    /// OpenGL or `MuJoCo`'s renderer failed after the context was made.
    #[error("rendering failed: {0}")]
    Gl(String),
    /// The camera's settings are unusable.
    #[error("bad camera configuration: {0}")]
    Config(String),
    /// The model has no camera of that name.
    #[error("the model has no camera named {0:?}")]
    NoSuchCamera(String),
    /// The physics state belongs to a model with a different layout from the camera's.
    #[error("the camera was made for a different model")]
    WrongModel,
}

/// Pinhole intrinsics without distortion, in the pixel convention of the module docs.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Intrinsics {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels (pixel centres at integer coordinates).
    pub cx: f64,
    /// Principal point y, pixels (pixel centres at integer coordinates).
    pub cy: f64,
}

impl Intrinsics {
    /// A RealSense D435-like colour-aligned depth camera at 640×480: `fx = fy = 385`, principal
    /// point at the image centre (vertical field of view ≈ 63.88°).
    pub fn d435() -> Self {
        Self::d435_at(640, 480)
    }

    /// The D435-like camera at another resolution of the same field of view (e.g. 320×240:
    /// `fx = fy = 192.5`).
    pub fn d435_at(width: u32, height: u32) -> Self {
        let fy = 385.0 * f64::from(height) / 480.0;
        Self::centred(width, height, fy, fy)
    }

    /// Square pixels and the principal point at the image centre, with the vertical field of view
    /// `fovy_rad` edge to edge: what `MuJoCo` renders for a model camera with `fovy`.
    pub fn from_vertical_fov(width: u32, height: u32, fovy_rad: f64) -> Self {
        let f = f64::from(height) / 2.0 / (fovy_rad / 2.0).tan();
        Self::centred(width, height, f, f)
    }

    /// Focal lengths `fx`, `fy` and the principal point at the image centre.
    pub fn centred(width: u32, height: u32, fx: f64, fy: f64) -> Self {
        Self {
            width,
            height,
            fx,
            fy,
            cx: (f64::from(width) - 1.0) / 2.0,
            cy: (f64::from(height) - 1.0) / 2.0,
        }
    }

    /// The vertical field of view, edge to edge, for a centred principal point.
    pub fn vertical_fov_rad(&self) -> f64 {
        2.0 * (f64::from(self.height) / 2.0 / self.fy).atan()
    }

    /// The number of pixels.
    pub fn pixel_count(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// The continuous pixel coordinates of a point in the optical frame (`None` behind the
    /// camera).
    pub fn project(&self, p: &Point3<f64>) -> Option<[f64; 2]> {
        (p.z > 0.0).then(|| [self.fx * p.x / p.z + self.cx, self.fy * p.y / p.z + self.cy])
    }

    /// The point in the optical frame seen at pixel `(u, v)` with z-depth `depth_m`.
    pub fn back_project(&self, u: f64, v: f64, depth_m: f64) -> Point3<f64> {
        let ray = self.ray(u, v);
        Point3::from(ray * depth_m)
    }

    /// The viewing ray through pixel `(u, v)` in the optical frame, scaled to `z = 1`.
    pub fn ray(&self, u: f64, v: f64) -> Vector3<f64> {
        Vector3::new((u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0)
    }

    /// The intrinsics as a ROS `sensor_msgs/CameraInfo`-shaped value.
    pub fn camera_info(&self, frame_id: &str) -> CameraInfo {
        let (fx, fy, cx, cy) = (self.fx, self.fy, self.cx, self.cy);
        CameraInfo {
            frame_id: frame_id.to_owned(),
            height: self.height,
            width: self.width,
            distortion_model: "plumb_bob".to_owned(),
            d: vec![0.0; 5],
            k: [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
        }
    }

    fn validate(&self) -> Result<(), CameraError> {
        let ok = self.width > 0
            && self.height > 0
            && self.width <= 8192
            && self.height <= 8192
            && [self.fx, self.fy].iter().all(|f| f.is_finite() && *f > 0.0)
            && self.cx.is_finite()
            && self.cy.is_finite();
        if ok {
            Ok(())
        } else {
            Err(CameraError::Config(format!("unusable intrinsics {self:?}")))
        }
    }
}

/// Camera intrinsics laid out as ROS 2 `sensor_msgs/msg/CameraInfo` (without the header stamp,
/// binning and region of interest), ready to serialise: `K` row-major 3×3, `D` the five
/// `plumb_bob` coefficients (all zero: no distortion), `R` identity, `P` row-major 3×4.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CameraInfo {
    /// The optical frame's TF name.
    pub frame_id: String,
    /// Image height in pixels.
    pub height: u32,
    /// Image width in pixels.
    pub width: u32,
    /// Always `"plumb_bob"`.
    pub distortion_model: String,
    /// Distortion coefficients `k1 k2 t1 t2 k3`, all zero.
    pub d: Vec<f64>,
    /// The intrinsic matrix.
    pub k: [f64; 9],
    /// The rectification matrix (identity).
    pub r: [f64; 9],
    /// The projection matrix.
    pub p: [f64; 12],
}

/// How a camera renders.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraConfig {
    /// Resolution and pinhole parameters.
    pub intrinsics: Intrinsics,
    /// Frames per second of simulation time, for [`RgbdCamera::due`].
    pub rate_hz: f64,
    /// The near clip plane, metres: nearer surfaces are not drawn.
    pub near_m: f64,
    /// The far clip plane, metres: depth beyond it is 0.
    pub far_m: f64,
    /// The optical frame's name in [`CameraInfo`].
    pub frame_id: String,
    /// The RealSense-like depth error model; `None` gives ideal depth.
    pub noise: Option<DepthNoise>,
    /// Which geom groups (0–5) the camera sees, `MuJoCo`'s default 0–2: a vehicle can put its
    /// own visuals in group 3 or above to keep them out of its camera's view.
    pub geom_groups: [bool; 6],
}

impl Default for CameraConfig {
    /// The D435-like camera at 640×480, 15 Hz, clip planes 0.05–20 m, ideal depth.
    fn default() -> Self {
        Self {
            intrinsics: Intrinsics::d435(),
            rate_hz: 15.0,
            near_m: 0.05,
            far_m: 20.0,
            frame_id: "camera_color_optical_frame".to_owned(),
            noise: None,
            geom_groups: DEFAULT_GEOM_GROUPS,
        }
    }
}

/// The geom groups a camera sees by default (`MuJoCo`'s visualiser default: 0, 1 and 2).
pub const DEFAULT_GEOM_GROUPS: [bool; 6] = [true, true, true, false, false, false];

/// One rendered RGB-D frame.
#[derive(Debug, Clone)]
pub struct RgbdFrame {
    /// The simulation time of capture, nanoseconds (the caller's clock).
    pub stamp_ns: i64,
    /// This camera's frame counter, from 0 (the noise model's per-frame seed).
    pub sequence: u64,
    /// The optical frame's pose at capture.
    pub world_from_camera: Isometry3<f64>,
    /// The intrinsics the frame was rendered with.
    pub intrinsics: Intrinsics,
    /// Row-major RGB8, row 0 at the top, `3 · width · height` bytes.
    pub rgb: Vec<u8>,
    /// Row-major z-depth in metres, row 0 at the top; 0 where there is no valid depth.
    pub depth_m: Vec<f32>,
}

impl RgbdFrame {
    /// The depth at pixel `(u, v)`, metres (0: none).
    pub fn depth_at(&self, u: u32, v: u32) -> f32 {
        self.depth_m[self.index(u, v)]
    }

    /// The colour at pixel `(u, v)`.
    pub fn rgb_at(&self, u: u32, v: u32) -> [u8; 3] {
        let i = 3 * self.index(u, v);
        [self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]]
    }

    /// The depth as a RealSense-style 16UC1 image: millimetres, rounded, 0 where invalid,
    /// saturating at 65535.
    pub fn depth_mm(&self) -> Vec<u16> {
        self.depth_m
            .iter()
            .map(|&d| {
                if d.is_finite() && d > 0.0 {
                    (f64::from(d) * 1000.0).round().min(f64::from(u16::MAX)) as u16
                } else {
                    0
                }
            })
            .collect()
    }

    fn index(&self, u: u32, v: u32) -> usize {
        v as usize * self.intrinsics.width as usize + u as usize
    }
}

/// When frames fall due at a fixed rate of simulation time: the first call is due, then one frame
/// per period on a fixed schedule from it (a late call takes the slot it is in, and slots that
/// passed without a call are skipped, so the rate never drifts).
#[derive(Debug, Clone)]
pub struct FrameSchedule {
    period_ns: i64,
    next_due_ns: Option<i64>,
}

impl FrameSchedule {
    /// A schedule at `rate_hz` frames per second (the period rounded to the nanosecond).
    pub fn new(rate_hz: f64) -> Self {
        Self {
            period_ns: (1e9 / rate_hz).round().max(1.0) as i64,
            next_due_ns: None,
        }
    }

    /// Whether a frame is due at `stamp_ns`; if it is, its slot is taken.
    pub fn due(&mut self, stamp_ns: i64) -> bool {
        match self.next_due_ns {
            None => {
                self.next_due_ns = Some(stamp_ns.saturating_add(self.period_ns));
                true
            }
            Some(next) if stamp_ns >= next => {
                let missed = (stamp_ns - next) / self.period_ns;
                self.next_due_ns =
                    Some(next.saturating_add((missed + 1).saturating_mul(self.period_ns)));
                true
            }
            Some(_) => false,
        }
    }
}

/// An RGB-D camera drawing a `MuJoCo` model headless.
pub struct RgbdCamera {
    config: CameraConfig,
    // Drop order: the scene before the GL context it was drawn in.
    scene: MjvScene,
    gl: gl::GlContext,
    option: MjvOption,
    user_camera: MjvCamera,
    rgb_raw: Vec<u8>,
    z_raw: Vec<f32>,
    sequence: u64,
    schedule: FrameSchedule,
}

impl std::fmt::Debug for RgbdCamera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RgbdCamera")
            .field("config", &self.config)
            .field("gl", &self.gl)
            .field("sequence", &self.sequence)
            .finish_non_exhaustive()
    }
}

impl RgbdCamera {
    /// A camera for `model` (usually [`Physics::model`]). Fails with
    /// [`CameraError::EglUnavailable`], naming the packages to install, where there is no EGL.
    pub fn new(model: &MjModel, config: CameraConfig) -> Result<Self, CameraError> {
        config.intrinsics.validate()?;
        let planes_ok = config.near_m.is_finite()
            && config.far_m.is_finite()
            && config.near_m > 0.0
            && config.far_m > config.near_m;
        if !planes_ok {
            return Err(CameraError::Config(format!(
                "clip planes must satisfy 0 < near < far (near {} m, far {} m)",
                config.near_m, config.far_m
            )));
        }
        if !(config.rate_hz.is_finite() && config.rate_hz > 0.0) {
            return Err(CameraError::Config(format!(
                "rate must be positive ({} Hz)",
                config.rate_hz
            )));
        }
        if let Some(noise) = &config.noise {
            noise.validate().map_err(CameraError::Config)?;
        }
        let Intrinsics { width, height, .. } = config.intrinsics;
        let gl = gl::GlContext::new(model, width, height)?;
        let mut scene = MjvScene::new(model, model.ngeom() as usize + 100);
        {
            let flags = scene.flags_mut();
            for flag in [
                MjtRndFlag::mjRND_SHADOW,
                MjtRndFlag::mjRND_REFLECTION,
                MjtRndFlag::mjRND_SKYBOX,
                MjtRndFlag::mjRND_FOG,
                MjtRndFlag::mjRND_HAZE,
                MjtRndFlag::mjRND_SEGMENT,
                MjtRndFlag::mjRND_IDCOLOR,
            ] {
                flags[flag as usize] = 0;
            }
        }
        let pixels = config.intrinsics.pixel_count();
        let schedule = FrameSchedule::new(config.rate_hz);
        let option = MjvOption {
            geomgroup: config.geom_groups.map(u8::from),
            ..MjvOption::default()
        };
        Ok(Self {
            config,
            scene,
            gl,
            option,
            user_camera: MjvCamera::new_user(),
            rgb_raw: vec![0; 3 * pixels],
            z_raw: vec![0.0; pixels],
            sequence: 0,
            schedule,
        })
    }

    /// A camera with the resolution given and the field of view of the model camera `name`
    /// (its `fovy`); render it from [`model_camera_pose`] to follow that camera.
    pub fn from_model_camera(
        model: &MjModel,
        name: &str,
        width: u32,
        height: u32,
        mut config: CameraConfig,
    ) -> Result<Self, CameraError> {
        let id = model
            .name_to_id(MjtObjBase::mjOBJ_CAMERA, name)
            .ok_or_else(|| CameraError::NoSuchCamera(name.to_owned()))?;
        let fovy_deg = model.cam_fovy()[id];
        config.intrinsics = Intrinsics::from_vertical_fov(width, height, fovy_deg.to_radians());
        Self::new(model, config)
    }

    /// The camera's configuration.
    pub fn config(&self) -> &CameraConfig {
        &self.config
    }

    /// The camera's intrinsics.
    pub fn intrinsics(&self) -> &Intrinsics {
        &self.config.intrinsics
    }

    /// The camera's intrinsics as a `CameraInfo`.
    pub fn camera_info(&self) -> CameraInfo {
        self.config.intrinsics.camera_info(&self.config.frame_id)
    }

    /// Whether a frame is due at simulation time `stamp_ns` by the camera's rate (see
    /// [`FrameSchedule`]); if it is, the slot is taken.
    pub fn due(&mut self, stamp_ns: i64) -> bool {
        self.schedule.due(stamp_ns)
    }

    /// Ray-cast ground truth for this camera's view from `world_from_camera`: its intrinsics, the
    /// geom groups it draws, rays up to its far plane (see [`ray_cast_depth`]).
    pub fn ray_cast(
        &self,
        physics: &mut Physics,
        world_from_camera: &Isometry3<f64>,
    ) -> RayCastImage {
        let k = &self.config.intrinsics;
        let (w, h) = (f64::from(k.width) - 0.5, f64::from(k.height) - 0.5);
        let longest_ray = [(-0.5, -0.5), (w, -0.5), (-0.5, h), (w, h)]
            .iter()
            .map(|&(u, v)| k.ray(u, v).norm())
            .fold(1.0, f64::max);
        let far = self.config.far_m;
        let mut image = ray_cast_depth(
            physics,
            k,
            world_from_camera,
            self.config.geom_groups,
            far * longest_ray,
        );
        // as rendered: nothing at or beyond the far plane
        for d in &mut image.depth_m {
            if f64::from(*d) >= far {
                *d = 0.0;
            }
        }
        image
    }

    /// Renders a frame of `physics`'s current state from `world_from_camera` (the optical frame),
    /// stamped `stamp_ns`.
    pub fn render(
        &mut self,
        physics: &mut Physics,
        world_from_camera: &Isometry3<f64>,
        stamp_ns: i64,
    ) -> Result<RgbdFrame, CameraError> {
        self.render_data(physics.data_mut(), world_from_camera, stamp_ns)
    }

    /// [`RgbdCamera::render`] on a bare `MjData`.
    pub fn render_data(
        &mut self,
        data: &mut MjData<Arc<MjModel>>,
        world_from_camera: &Isometry3<f64>,
        stamp_ns: i64,
    ) -> Result<RgbdFrame, CameraError> {
        if !self.scene.is_compatible_with_model(data.model()) {
            return Err(CameraError::WrongModel);
        }
        let Intrinsics { width, height, .. } = self.config.intrinsics;
        self.gl.make_current()?;
        // The scene cameras first: the scene update places the headlight from them.
        let camera = self.gl_camera(world_from_camera);
        *self.scene.camera_mut() = [camera.clone(), camera];
        self.scene.update(
            data,
            &self.option,
            &MjvPerturb::default(),
            &mut self.user_camera,
        );
        let viewport = MjrRectangle::new(0, 0, width as i32, height as i32);
        self.scene.render(&viewport, self.gl.mjr());
        self.gl
            .read(width, height, &mut self.rgb_raw, &mut self.z_raw)?;

        let (w, h) = (width as usize, height as usize);
        let mut rgb = vec![0u8; 3 * w * h];
        let mut depth_m = vec![0f32; w * h];
        let (n, f) = (self.config.near_m, self.config.far_m);
        for row in 0..h {
            let src = (h - 1 - row) * w;
            let dst = row * w;
            rgb[3 * dst..3 * (dst + w)].copy_from_slice(&self.rgb_raw[3 * src..3 * (src + w)]);
            for (out, &z) in depth_m[dst..dst + w]
                .iter_mut()
                .zip(&self.z_raw[src..src + w])
            {
                *out = linear_depth(z, n, f);
            }
        }
        if let Some(noise) = &self.config.noise {
            noise.apply(&mut depth_m, w, h, self.sequence);
        }
        let frame = RgbdFrame {
            stamp_ns,
            sequence: self.sequence,
            world_from_camera: *world_from_camera,
            intrinsics: self.config.intrinsics,
            rgb,
            depth_m,
        };
        self.sequence += 1;
        Ok(frame)
    }

    /// The GL camera for an optical-frame pose: eye at the origin, looking along +z with -y up,
    /// the frustum at the near plane spanning the image's pixel edges.
    fn gl_camera(&self, world_from_camera: &Isometry3<f64>) -> MjvGLCamera {
        let k = &self.config.intrinsics;
        let n = self.config.near_m;
        let (w, h) = (f64::from(k.width), f64::from(k.height));
        let left = n * (-0.5 - k.cx) / k.fx;
        let right = n * (w - 0.5 - k.cx) / k.fx;
        let top = n * (k.cy + 0.5) / k.fy;
        let bottom = -n * (h - 0.5 - k.cy) / k.fy;
        let rotation = world_from_camera.rotation;
        let pos = world_from_camera.translation.vector;
        let forward = rotation * Vector3::z();
        let up = rotation * -Vector3::y();
        let v = |v: Vector3<f64>| [v.x as f32, v.y as f32, v.z as f32];
        MjvGLCamera {
            pos: v(pos),
            forward: v(forward),
            up: v(up),
            frustum_center: f64::midpoint(left, right) as f32,
            frustum_width: ((right - left) / 2.0) as f32,
            frustum_bottom: bottom as f32,
            frustum_top: top as f32,
            frustum_near: n as f32,
            frustum_far: self.config.far_m as f32,
            orthographic: 0,
        }
    }
}

/// The z-depth of a reversed-z depth-buffer value (1 at the near plane, 0 at the far one) for a
/// perspective projection with clip planes `n`, `f`; 0 for no surface before the far plane.
fn linear_depth(z_reversed: f32, n: f64, f: f64) -> f32 {
    let z = f64::from(z_reversed);
    if z <= 0.0 {
        return 0.0;
    }
    let d = f * n / (n + z * (f - n));
    if d >= f * (1.0 - 1e-6) { 0.0 } else { d as f32 }
}

/// The optical-frame pose of the model camera `name` in `data`'s current state (a `MuJoCo`
/// camera looks along its -z with +y up; the optical frame is that turned half a turn about x).
pub fn model_camera_pose(
    data: &MjData<Arc<MjModel>>,
    name: &str,
) -> Result<Isometry3<f64>, CameraError> {
    let id = data
        .model()
        .name_to_id(MjtObjBase::mjOBJ_CAMERA, name)
        .ok_or_else(|| CameraError::NoSuchCamera(name.to_owned()))?;
    let p = data.cam_xpos()[id];
    let m = data.cam_xmat()[id];
    let world_from_mujoco = Rotation3::from_matrix_unchecked(Matrix3::from_row_slice(&m));
    let mujoco_from_optical = Rotation3::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
    Ok(Isometry3::from_parts(
        Translation3::new(p[0], p[1], p[2]),
        UnitQuaternion::from_rotation_matrix(&(world_from_mujoco * mujoco_from_optical)),
    ))
}

/// The optical-frame pose (x right, y down, z forward) of a camera whose body frame is
/// `world_from_body` in REP-103 axes (x forward, y left, z up), as vehicles mount cameras.
pub fn world_from_optical(world_from_body: &Isometry3<f64>) -> Isometry3<f64> {
    #[rustfmt::skip]
    let body_from_optical = Rotation3::from_matrix_unchecked(Matrix3::new(
        0.0, 0.0, 1.0,
        -1.0, 0.0, 0.0,
        0.0, -1.0, 0.0,
    ));
    world_from_body * UnitQuaternion::from_rotation_matrix(&body_from_optical)
}

/// Depth and geom ids by `MuJoCo` ray casting (`mj_multiRay`) through every pixel centre: the
/// ground truth the rendered depth is checked against, and a per-pixel geom id for labels.
#[derive(Debug, Clone)]
pub struct RayCastImage {
    /// Row-major z-depth in metres, 0 where a ray hits nothing within the range.
    pub depth_m: Vec<f32>,
    /// Row-major id of the geom each ray hits.
    pub geom: Vec<Option<usize>>,
}

/// Casts one ray through each pixel centre of `intrinsics` from `world_from_camera` against the
/// geoms in `geom_groups` (a camera's [`CameraConfig::geom_groups`] for what it draws), up to
/// `max_range_m` along the ray.
pub fn ray_cast_depth(
    physics: &mut Physics,
    intrinsics: &Intrinsics,
    world_from_camera: &Isometry3<f64>,
    geom_groups: [bool; 6],
    max_range_m: f64,
) -> RayCastImage {
    let groups = geom_groups.map(u8::from);
    let (w, h) = (intrinsics.width, intrinsics.height);
    let mut directions = Vec::with_capacity(intrinsics.pixel_count());
    let mut scale = Vec::with_capacity(intrinsics.pixel_count());
    for v in 0..h {
        for u in 0..w {
            let ray = intrinsics.ray(f64::from(u), f64::from(v));
            let norm = ray.norm();
            let d = world_from_camera.rotation * (ray / norm);
            directions.push([d.x, d.y, d.z]);
            scale.push(norm);
        }
    }
    let origin = world_from_camera.translation.vector;
    let (geom, distance) = physics.data_mut().multi_ray(
        &[origin.x, origin.y, origin.z],
        &directions,
        Some(&groups),
        true,
        None,
        max_range_m,
        None,
    );
    let depth_m = distance
        .iter()
        .zip(&scale)
        .map(|(&x, &s)| {
            if x >= 0.0 && x <= max_range_m {
                (x / s) as f32
            } else {
                0.0
            }
        })
        .collect();
    RayCastImage { depth_m, geom }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn d435_intrinsics_are_centred_with_square_pixels() {
        let k = Intrinsics::d435();
        assert_eq!(
            (k.width, k.height, k.fx, k.fy, k.cx, k.cy),
            (640, 480, 385.0, 385.0, 319.5, 239.5)
        );
        assert!((k.vertical_fov_rad().to_degrees() - 63.877).abs() < 0.001);
        let half = Intrinsics::d435_at(320, 240);
        assert_eq!((half.fx, half.cx, half.cy), (192.5, 159.5, 119.5));
        assert!((half.vertical_fov_rad() - k.vertical_fov_rad()).abs() < 1e-12);
        let fov = Intrinsics::from_vertical_fov(640, 480, k.vertical_fov_rad());
        assert!((fov.fy - 385.0).abs() < 1e-9 && fov.fx == fov.fy);
    }

    #[test]
    fn projection_and_back_projection_are_inverse() {
        let k = Intrinsics {
            width: 320,
            height: 240,
            fx: 200.0,
            fy: 210.0,
            cx: 150.0,
            cy: 130.0,
        };
        let p = Point3::new(0.3, -0.2, 2.5);
        let [u, v] = k.project(&p).unwrap();
        assert!((u - (200.0 * 0.3 / 2.5 + 150.0)).abs() < 1e-12);
        let q = k.back_project(u, v, 2.5);
        assert!((p - q).norm() < 1e-12);
        assert!(k.project(&Point3::new(0.0, 0.0, -1.0)).is_none());
    }

    #[test]
    fn camera_info_has_ros_layout() {
        let info = Intrinsics::d435().camera_info("cam");
        assert_eq!(info.distortion_model, "plumb_bob");
        assert_eq!(info.d, vec![0.0; 5]);
        assert_eq!(
            info.k,
            [385.0, 0.0, 319.5, 0.0, 385.0, 239.5, 0.0, 0.0, 1.0]
        );
        assert_eq!(info.p[..4], [385.0, 0.0, 319.5, 0.0]);
        assert_eq!(
            (info.width, info.height, info.frame_id.as_str()),
            (640, 480, "cam")
        );
        let json = serde_json::to_value(&info).unwrap();
        assert_eq!(json["k"][2], 319.5);
    }

    #[test]
    fn depth_is_linearised_from_the_reversed_z_buffer() {
        let (n, f) = (0.05, 20.0);
        assert!((f64::from(linear_depth(1.0, n, f)) - n).abs() < 1e-9);
        assert_eq!(linear_depth(0.0, n, f), 0.0, "cleared buffer: no surface");
        for d in [0.1, 0.5, 1.0, 3.7, 10.0, 19.0] {
            // what the reversed-z projection writes for depth d
            let z = (n * (f - d) / (d * (f - n))) as f32;
            let got = f64::from(linear_depth(z, n, f));
            assert!((got - d).abs() < 1e-5 * d * d, "{d}: {got}");
        }
    }

    #[test]
    fn frames_fall_due_at_the_rate_on_a_fixed_schedule() {
        let mut schedule = FrameSchedule::new(15.0);
        let period = 66_666_667; // 15 Hz, rounded to the nanosecond
        let ms = 1_000_000;
        let fired: Vec<i64> = (0..=400)
            .map(|i| i * 2 * ms)
            .filter(|&t| schedule.due(t))
            .collect();
        // physics steps every 2 ms: frame k falls on the first step at or after k periods
        let expected: Vec<i64> = (0..12i64)
            .map(|k: i64| (k * period).unsigned_abs().div_ceil(2 * ms as u64) as i64 * 2 * ms)
            .collect();
        assert_eq!(fired, expected);
        // a jump over several periods gives one frame, then the schedule goes on
        let mut schedule = FrameSchedule::new(10.0);
        assert!(schedule.due(0));
        assert!(schedule.due(350 * ms));
        assert!(!schedule.due(399 * ms));
        assert!(schedule.due(400 * ms));
        assert!(!schedule.due(400 * ms), "one frame per slot");
    }

    #[test]
    fn the_optical_frame_looks_along_the_body_x_axis() {
        let body = Isometry3::from_parts(
            Translation3::new(1.0, 2.0, 3.0),
            UnitQuaternion::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_2),
        );
        let optical = world_from_optical(&body);
        // body yawed 90°: forward is world +y, right is world +x, down is world -z
        assert!((optical.rotation * Vector3::z() - Vector3::y()).norm() < 1e-12);
        assert!((optical.rotation * Vector3::x() - Vector3::x()).norm() < 1e-12);
        assert!((optical.rotation * Vector3::y() + Vector3::z()).norm() < 1e-12);
        assert_eq!(optical.translation, body.translation);
    }
}
