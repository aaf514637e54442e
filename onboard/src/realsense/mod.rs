//! RealSense frame conversion, in plain Rust (no librealsense): what the native backend (cargo
//! feature `realsense`, device code not written yet) turns a librealsense frameset into.
//!
//! - [`convert`]: a depth frame in device units with the device's depth scale and the colour
//!   stream's intrinsics (depth aligned to colour, as `rs2::align` gives it), plus the colour
//!   frame, into a [`CapturedFrame`] (depth in millimetres, RGB8).
//! - [`ClockMapper`]: the camera's hardware timestamps (milliseconds of its own clock) mapped
//!   to our [`Clock`](crate::hal::Clock)'s time: the offset is the smallest `host − hardware`
//!   over a window of recent frames (the one with the least transport delay), so a frame's stamp
//!   is when it was exposed, not when USB delivered it; a hardware clock that jumps back (the
//!   camera was reset or reconnected) starts the estimate over.

use std::collections::VecDeque;

use gta_proto::wire::Timestamp;
use thiserror::Error;

use crate::mapping::CameraIntrinsics;
use crate::ros2::capture::{CapturedFrame, DepthData};

/// The optical frame the aligned images are in.
pub const COLOR_OPTICAL_FRAME: &str = "camera_color_optical_frame";

/// `rs2_intrinsics` of the colour stream (depth aligned to it has the same).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RsIntrinsics {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Principal point x, pixels.
    pub ppx: f32,
    /// Principal point y, pixels.
    pub ppy: f32,
    /// Focal length x, pixels.
    pub fx: f32,
    /// Focal length y, pixels.
    pub fy: f32,
    /// Distortion coefficients (the D4xx colour stream's are zero or near it; the integrator
    /// assumes a pinhole and ignores them).
    pub coeffs: [f32; 5],
}

/// Colour pixel layouts librealsense delivers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ColorFormat {
    /// `RS2_FORMAT_RGB8`.
    Rgb8,
    /// `RS2_FORMAT_BGR8`.
    Bgr8,
}

/// One aligned frameset as librealsense hands it over.
#[derive(Debug, Clone, Copy)]
pub struct RawFrameset<'a> {
    /// Depth, `Z16` device units, rows of `depth_stride_bytes`.
    pub depth: &'a [u16],
    /// Bytes per depth row (≥ 2 · width).
    pub depth_stride_bytes: usize,
    /// Metres per depth unit (`rs2_get_depth_scale`; 0.001 on D4xx by default).
    pub depth_scale: f32,
    /// Colour bytes, rows of `color_stride_bytes`.
    pub color: &'a [u8],
    /// Bytes per colour row (≥ 3 · width).
    pub color_stride_bytes: usize,
    /// Colour layout.
    pub color_format: ColorFormat,
    /// The colour stream's intrinsics.
    pub intrinsics: RsIntrinsics,
}

/// Why a frameset cannot be converted.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum ConvertError {
    /// Intrinsics that cannot be used.
    #[error("bad intrinsics: {0}")]
    Intrinsics(String),
    /// A buffer shorter than its size and stride say.
    #[error("bad {what} buffer: {message}")]
    Buffer {
        /// `depth` or `color`.
        what: &'static str,
        /// What is wrong.
        message: String,
    },
    /// A depth scale that is not a positive finite number.
    #[error("bad depth scale {0}")]
    DepthScale(String),
}

fn intrinsics(i: &RsIntrinsics) -> Result<CameraIntrinsics, ConvertError> {
    let ok = |v: f32| v.is_finite() && v > 0.0;
    if i.width == 0 || i.height == 0 || !ok(i.fx) || !ok(i.fy) {
        return Err(ConvertError::Intrinsics(format!(
            "{}x{}, fx {}, fy {}",
            i.width, i.height, i.fx, i.fy
        )));
    }
    if !(i.ppx.is_finite() && i.ppy.is_finite()) {
        return Err(ConvertError::Intrinsics(
            "principal point not finite".into(),
        ));
    }
    Ok(CameraIntrinsics {
        width: i.width,
        height: i.height,
        fx: f64::from(i.fx),
        fy: f64::from(i.fy),
        cx: f64::from(i.ppx),
        cy: f64::from(i.ppy),
    })
}

fn check_buffer(
    what: &'static str,
    len_bytes: usize,
    stride: usize,
    row_bytes: usize,
    rows: usize,
) -> Result<(), ConvertError> {
    if stride < row_bytes {
        return Err(ConvertError::Buffer {
            what,
            message: format!("stride {stride} < row of {row_bytes} bytes"),
        });
    }
    let need = stride * (rows - 1) + row_bytes;
    if len_bytes < need {
        return Err(ConvertError::Buffer {
            what,
            message: format!("{len_bytes} bytes, need {need}"),
        });
    }
    Ok(())
}

/// Converts one aligned frameset into our frame, stamped `stamp` (from [`ClockMapper::map`]):
/// depth to millimetres (exact for the default 1 mm scale; other scales are rounded, and depths
/// beyond 65.535 m become "no measurement"), strides removed, BGR swapped to RGB.
pub fn convert(raw: &RawFrameset<'_>, stamp: Timestamp) -> Result<CapturedFrame, ConvertError> {
    let intr = intrinsics(&raw.intrinsics)?;
    if !(raw.depth_scale.is_finite() && raw.depth_scale > 0.0) {
        return Err(ConvertError::DepthScale(raw.depth_scale.to_string()));
    }
    let (w, h) = (intr.width as usize, intr.height as usize);
    check_buffer(
        "depth",
        raw.depth.len() * 2,
        raw.depth_stride_bytes,
        2 * w,
        h,
    )?;
    if !raw.depth_stride_bytes.is_multiple_of(2) {
        return Err(ConvertError::Buffer {
            what: "depth",
            message: format!("odd stride {}", raw.depth_stride_bytes),
        });
    }
    check_buffer("color", raw.color.len(), raw.color_stride_bytes, 3 * w, h)?;

    let depth_stride = raw.depth_stride_bytes / 2;
    let to_mm = f64::from(raw.depth_scale) * 1000.0;
    let exact = (to_mm - 1.0).abs() < 1e-9;
    let mut depth = Vec::with_capacity(w * h);
    for row in raw.depth.chunks(depth_stride).take(h) {
        let row = &row[..w];
        if exact {
            depth.extend_from_slice(row);
        } else {
            depth.extend(row.iter().map(|&v| {
                let mm = (f64::from(v) * to_mm).round();
                if mm <= f64::from(u16::MAX) {
                    // in range by the check above
                    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
                    let mm = mm as u16;
                    mm
                } else {
                    0
                }
            }));
        }
    }
    let mut color = Vec::with_capacity(3 * w * h);
    for row in raw.color.chunks(raw.color_stride_bytes).take(h) {
        let row = &row[..3 * w];
        match raw.color_format {
            ColorFormat::Rgb8 => color.extend_from_slice(row),
            ColorFormat::Bgr8 => {
                for px in row.chunks_exact(3) {
                    color.extend_from_slice(&[px[2], px[1], px[0]]);
                }
            }
        }
    }
    Ok(CapturedFrame {
        stamp,
        frame_id: COLOR_OPTICAL_FRAME.to_owned(),
        intrinsics: intr,
        depth: DepthData::Millimetres(depth),
        color,
    })
}

/// Maps the camera's hardware timestamps to our clock (see the module docs).
#[derive(Debug, Clone)]
pub struct ClockMapper {
    window: usize,
    /// `(hardware ns, host − hardware ns)` of recent frames.
    samples: VecDeque<(i64, i64)>,
    resets: u64,
}

impl ClockMapper {
    /// A mapper estimating over the last `window` frames (at least 1; 30 ≈ 2 s at 15 Hz).
    pub fn new(window: usize) -> Self {
        Self {
            window: window.max(1),
            samples: VecDeque::new(),
            resets: 0,
        }
    }

    /// The stamp of a frame with hardware timestamp `hw_ms` (librealsense's milliseconds of the
    /// device clock) that arrived at `host` (our clock). `None` for a non-finite timestamp.
    pub fn map(&mut self, hw_ms: f64, host: Timestamp) -> Option<Timestamp> {
        if !hw_ms.is_finite() {
            return None;
        }
        #[allow(clippy::cast_possible_truncation)]
        let hw = (hw_ms * 1e6).round() as i64;
        if self.samples.back().is_some_and(|&(last, _)| hw < last) {
            // the device clock went back: a reset or a reconnect
            self.samples.clear();
            self.resets += 1;
        }
        self.samples.push_back((hw, host.ns.saturating_sub(hw)));
        while self.samples.len() > self.window {
            self.samples.pop_front();
        }
        let offset = self.samples.iter().map(|&(_, o)| o).min()?;
        // never later than the frame's arrival
        Some(Timestamp::from_ns(hw.saturating_add(offset).min(host.ns)))
    }

    /// Times the hardware clock went back and the estimate started over.
    pub fn resets(&self) -> u64 {
        self.resets
    }
}

#[cfg(test)]
mod tests;
