//! The input of integration: one depth (+ optional colour) image with its intrinsics and pose.

use nalgebra::Isometry3;

/// Pinhole intrinsics of a depth image. Pixel `(u, v)` (column, row) has its centre at integer
/// coordinates: a camera point `(x, y, z)` lands on pixel `(round(fx·x/z + cx), round(fy·y/z +
/// cy))`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraIntrinsics {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
}

impl CameraIntrinsics {
    /// Number of pixels, `width · height`.
    pub fn pixel_count(&self) -> usize {
        self.width as usize * self.height as usize
    }
}

/// A depth image, row-major (`index = u + width·v`), holding z-depth (distance along the optical
/// axis, not along the ray).
#[derive(Debug, Clone, Copy)]
pub enum DepthImage<'a> {
    /// Integer depth as cameras deliver it: metres = value · `metres_per_unit`; 0 = no
    /// measurement.
    U16 {
        /// One value per pixel.
        data: &'a [u16],
        /// Metres per unit (0.001 for millimetres).
        metres_per_unit: f32,
    },
    /// Depth in metres; non-finite or non-positive values mean no measurement.
    F32(&'a [f32]),
}

impl DepthImage<'_> {
    /// Number of values in the buffer.
    pub fn len(&self) -> usize {
        match self {
            Self::U16 { data, .. } => data.len(),
            Self::F32(data) => data.len(),
        }
    }

    /// Whether the buffer is empty.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// One RGB-D frame to integrate.
#[derive(Debug, Clone, Copy)]
pub struct DepthFrame<'a> {
    /// Intrinsics of the depth image (and of the colour image, which must be registered to it).
    pub intrinsics: CameraIntrinsics,
    /// Pose of the camera's optical frame (x right, y down, z forward) in the world (z up).
    pub world_from_camera: Isometry3<f64>,
    /// The depth image, `width · height` values.
    pub depth: DepthImage<'a>,
    /// Optional colour image registered to the depth image: RGB8, row-major, `3 · width · height`
    /// bytes.
    pub color: Option<&'a [u8]>,
}
