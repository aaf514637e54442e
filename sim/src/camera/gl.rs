//! The headless OpenGL side of the cameras: an EGL context on the EGL device platform (Mesa's
//! llvmpipe where there is no GPU, DESIGN §7) and `MuJoCo`'s own renderer drawing into its
//! offscreen framebuffer.
//!
//! This is the crate's one module with `unsafe`: glutin's EGL calls and `MuJoCo`'s
//! `mjr_makeContext` need a current GL context, which only this module creates and holds. Each
//! block says why it is sound. Everything here stays on the thread that made it (the types are
//! not `Send`: glutin's contexts and `MuJoCo`'s context hold raw pointers).
#![allow(unsafe_code)]

use std::num::NonZeroU32;

use glutin::api::egl::context::PossiblyCurrentContext;
use glutin::api::egl::device::Device;
use glutin::api::egl::display::Display;
use glutin::api::egl::surface::Surface;
use glutin::config::{ConfigSurfaceTypes, ConfigTemplateBuilder};
use glutin::context::{ContextApi, ContextAttributesBuilder, GlProfile, Version};
use glutin::prelude::{GlDisplay, NotCurrentGlContext, PossiblyCurrentGlContext};
use glutin::surface::{PbufferSurface, SurfaceAttributesBuilder};
use mujoco_rs::prelude::{MjModel, MjrContext, MjrRectangle, MjtDepthMap};

use super::CameraError;

/// The Debian packages that provide headless EGL with Mesa's software rasteriser.
pub const EGL_PACKAGES: &str = "libegl1 libegl-mesa0 libgl1-mesa-dri";

/// A current EGL context and `MuJoCo`'s rendering context made in it, with an offscreen buffer
/// of the camera's size and no multisampling.
pub(super) struct GlContext {
    // Field order is drop order: `MuJoCo`'s context is freed while the GL context still exists
    // (and `Drop` makes it current first).
    mjr: MjrContext,
    surface: Surface<PbufferSurface>,
    context: PossiblyCurrentContext,
    /// How `mjr_readPixels` maps depth (checked when reading, not assumed).
    depth_map: i32,
}

impl std::fmt::Debug for GlContext {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GlContext")
            .field(
                "offscreen",
                &(self.mjr.ffi().offWidth, self.mjr.ffi().offHeight),
            )
            .field("samples", &self.mjr.ffi().offSamples)
            .finish_non_exhaustive()
    }
}

impl GlContext {
    /// Opens an EGL context on the first EGL device that gives one and makes `MuJoCo`'s rendering
    /// context for `model` in it, with a `width × height` offscreen buffer, no multisampling and
    /// no shadow map (whatever the model's `<visual>` says).
    pub(super) fn new(model: &MjModel, width: u32, height: u32) -> Result<Self, CameraError> {
        let (context, surface) = egl_context()?;
        // `MuJoCo` sizes the offscreen buffer, its multisampling and the shadow map from the
        // model's <visual>; a copy with the camera's settings is used only to make the context
        // (same sizes of everything else, so the context fits the real model's scenes).
        let mut settings = model.clone();
        {
            let vis = settings.vis_mut();
            vis.global.offwidth = width as i32;
            vis.global.offheight = height as i32;
            vis.quality.offsamples = 0;
            vis.quality.shadowsize = 0;
        }
        // SAFETY: `egl_context` made `context` current on this thread just above, and `Self`
        // keeps it alive (and current again in `Drop`) for as long as `mjr` exists, on this
        // thread (the type is not `Send`).
        let mut mjr = unsafe { MjrContext::new(&settings) };
        mjr.offscreen();
        // Read the reversed-z buffer as it is (1 at the near plane, 0 at the far one): more
        // precision far away than `1 - z`.
        // SAFETY: a plain integer field that `mjr_readPixels` only reads.
        unsafe { mjr.ffi_mut().readDepthMap = MjtDepthMap::mjDEPTH_ZEROFAR as i32 };
        let depth_map = mjr.ffi().readDepthMap;
        if mjr.ffi().offWidth < width as i32 || mjr.ffi().offHeight < height as i32 {
            return Err(CameraError::Gl(format!(
                "MuJoCo made a {}x{} offscreen buffer for a {width}x{height} camera",
                mjr.ffi().offWidth,
                mjr.ffi().offHeight
            )));
        }
        Ok(Self {
            mjr,
            surface,
            context,
            depth_map,
        })
    }

    /// Makes this context current on the calling thread (several cameras may share a thread).
    pub(super) fn make_current(&self) -> Result<(), CameraError> {
        self.context.make_current(&self.surface).map_err(|err| {
            CameraError::Gl(format!("could not make the EGL context current: {err}"))
        })
    }

    /// `MuJoCo`'s rendering context.
    pub(super) fn mjr(&self) -> &MjrContext {
        &self.mjr
    }

    /// Reads the `width × height` viewport at the origin: RGB8 and the raw depth buffer, both
    /// bottom row first (OpenGL's order), the depth converted to "1 at near, 0 at far".
    pub(super) fn read(
        &self,
        width: u32,
        height: u32,
        rgb: &mut [u8],
        reversed_z: &mut [f32],
    ) -> Result<(), CameraError> {
        let viewport = MjrRectangle::new(0, 0, width as i32, height as i32);
        self.mjr
            .read_pixels(Some(rgb), Some(reversed_z), &viewport)
            .map_err(|err| CameraError::Gl(format!("mjr_readPixels: {err}")))?;
        if self.depth_map == MjtDepthMap::mjDEPTH_ZERONEAR as i32 {
            for z in reversed_z.iter_mut() {
                *z = 1.0 - *z;
            }
        }
        Ok(())
    }
}

impl Drop for GlContext {
    fn drop(&mut self) {
        // `mjr_freeContext` (run when `mjr` drops, first) needs this context current; if it
        // cannot be made current there is nothing better to do than let the driver clean up.
        let _ = self.context.make_current(&self.surface);
    }
}

/// An EGL context (OpenGL 2.0 compatibility profile, which is what `MuJoCo` draws with) on the
/// first EGL device that opens one, current on this thread with a small pbuffer surface (`MuJoCo`
/// draws into its own framebuffer object, not the surface).
fn egl_context() -> Result<(PossiblyCurrentContext, Surface<PbufferSurface>), CameraError> {
    let unavailable = |detail: String| CameraError::EglUnavailable { detail };
    let devices = Device::query_devices()
        .map_err(|err| unavailable(format!("no EGL library or device list ({err})")))?;
    let mut last = String::from("EGL lists no devices");
    for device in devices {
        match context_on(&device) {
            Ok(pair) => return Ok(pair),
            Err(err) => last = format!("EGL device {device:?} opened no context: {err}"),
        }
    }
    Err(unavailable(last))
}

fn context_on(
    device: &Device,
) -> glutin::error::Result<(PossiblyCurrentContext, Surface<PbufferSurface>)> {
    // SAFETY: `device` comes from `Device::query_devices`; no native display is passed.
    let display = unsafe { Display::with_device(device, None)? };
    let template = ConfigTemplateBuilder::new()
        .with_surface_type(ConfigSurfaceTypes::PBUFFER)
        .with_alpha_size(0)
        .with_depth_size(24)
        .with_stencil_size(8)
        .build();
    // SAFETY: `display` is a live EGL display and the template asks only for standard attributes.
    let config = unsafe { display.find_configs(template)? }.next().ok_or(
        glutin::error::ErrorKind::NotSupported("no EGL config with a pbuffer surface"),
    )?;
    let attributes = ContextAttributesBuilder::new()
        .with_profile(GlProfile::Compatibility)
        .with_context_api(ContextApi::OpenGl(Some(Version::new(2, 0))))
        .build(None);
    // SAFETY: `config` belongs to `display`; the attributes name a profile EGL knows.
    let not_current = unsafe { display.create_context(&config, &attributes)? };
    let size = NonZeroU32::MIN.saturating_add(15);
    let surface_attributes = SurfaceAttributesBuilder::<PbufferSurface>::new().build(size, size);
    // SAFETY: `config` belongs to `display` and the size is non-zero.
    let surface = unsafe { display.create_pbuffer_surface(&config, &surface_attributes)? };
    let context = not_current.make_current(&surface)?;
    Ok((context, surface))
}
