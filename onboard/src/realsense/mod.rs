//! The RealSense camera. The frame handling is plain Rust (no librealsense), unit-tested on
//! framesets laid out as librealsense delivers them and on framesets recorded through
//! librealsense (`tests/data/realsense/`, a software device standing in for the camera); the
//! device code ([`device`], cargo feature
//! `realsense`) is the thin part that talks to librealsense2 through `realsense-rust`.
//!
//! - [`convert`]: a depth frame in device units with the device's depth scale and the colour
//!   stream's intrinsics (depth aligned to colour, as `rs2::align` gives it), plus the colour
//!   frame, into a [`CapturedFrame`] (depth in millimetres, RGB8).
//! - [`ClockMapper`]: the camera's hardware timestamps (milliseconds of its own clock) mapped
//!   to our [`Clock`](crate::hal::Clock)'s time: the offset is the smallest `host − hardware`
//!   over a window of recent frames (the one with the least transport delay), so a frame's stamp
//!   is when it was exposed, not when USB delivered it; a hardware clock that jumps back (the
//!   camera was reset or reconnected) starts the estimate over.
//! - [`Intake`]: framesets into frames with the checks the ROS 2 camera makes (frames too old
//!   on arrival, or not newer than the last, are dropped), every drop counted in
//!   [`CaptureStats`].
//! - [`Reconnect`]: when to open the camera again after it dropped off USB (an error from the
//!   pipeline) or stalled (no frame for a while), and how often it was reopened.

use std::collections::VecDeque;
use std::time::Duration;

use gta_proto::wire::Timestamp;
use thiserror::Error;

use crate::mapping::CameraIntrinsics;
use crate::ros2::capture::{CaptureStats, CapturedFrame, DepthData};

#[cfg(feature = "realsense")]
pub mod device;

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

/// Clock-mapping window of [`Intake`]: about 2 s at 15 Hz.
const CLOCK_WINDOW: usize = 30;

/// Framesets into frames for the capture queue (see the module docs).
#[derive(Debug, Clone)]
pub struct Intake {
    clock: ClockMapper,
    max_age: Duration,
    last: Option<Timestamp>,
    stats: CaptureStats,
    last_drop: Option<String>,
}

impl Intake {
    /// Frames older than `max_age` on arrival are dropped.
    pub fn new(max_age: Duration) -> Self {
        Self {
            clock: ClockMapper::new(CLOCK_WINDOW),
            max_age,
            last: None,
            stats: CaptureStats::default(),
            last_drop: None,
        }
    }

    fn drop_with(&mut self, why: String) -> Option<CapturedFrame> {
        self.last_drop = Some(why);
        None
    }

    /// The frame of `raw`, whose colour frame has hardware timestamp `hw_ms` and arrived at
    /// `now`; `None` when it is dropped (counted, [`Self::last_drop`] says why).
    pub fn take(
        &mut self,
        raw: &RawFrameset<'_>,
        hw_ms: f64,
        now: Timestamp,
    ) -> Option<CapturedFrame> {
        let Some(stamp) = self.clock.map(hw_ms, now) else {
            self.stats.bad_image += 1;
            return self.drop_with(format!("hardware timestamp {hw_ms} ms"));
        };
        let age_ns = now.ns.saturating_sub(stamp.ns);
        let limit_ns = i64::try_from(self.max_age.as_nanos()).unwrap_or(i64::MAX);
        if age_ns > limit_ns {
            self.stats.too_old += 1;
            return self.drop_with(format!(
                "frame {} ms old (limit {} ms)",
                age_ns / 1_000_000,
                limit_ns / 1_000_000
            ));
        }
        if let Some(last) = self.last
            && stamp.ns <= last.ns
        {
            self.stats.out_of_order += 1;
            return self.drop_with(format!(
                "out of order: stamp {} ns not after {} ns",
                stamp.ns, last.ns
            ));
        }
        match convert(raw, stamp) {
            Ok(frame) => {
                self.last = Some(stamp);
                self.stats.delivered += 1;
                Some(frame)
            }
            Err(e) => {
                self.stats.bad_image += 1;
                self.drop_with(e.to_string())
            }
        }
    }

    /// A frameset that could not even be laid out (a stream missing, an unexpected format):
    /// dropped as a bad image.
    pub fn bad(&mut self, why: &str) {
        self.stats.bad_image += 1;
        self.last_drop = Some(why.to_owned());
    }

    /// The camera was opened again: its clock's offset is estimated afresh (counted in
    /// [`CaptureStats::reconnects`]).
    pub fn reopened(&mut self) {
        self.clock = ClockMapper::new(CLOCK_WINDOW);
        self.stats.reconnects += 1;
    }

    /// The counters.
    pub fn stats(&self) -> CaptureStats {
        self.stats
    }

    /// Why the last frame was dropped.
    pub fn last_drop(&self) -> Option<&str> {
        self.last_drop.as_deref()
    }
}

/// Whether the camera is open.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Link {
    Closed { next_try: Timestamp },
    Open { last_frame: Timestamp },
}

/// When to open the camera (again): at once at the start, then `retry` after every failure
/// or loss; an open camera with no frame for `stall` counts as lost (a USB link that hangs
/// without an error).
#[derive(Debug, Clone)]
pub struct Reconnect {
    retry: Duration,
    stall: Duration,
    link: Link,
    opened: u64,
}

fn later(t: Timestamp, d: Duration) -> Timestamp {
    gta_proto::clock::add_duration(t, d)
}

impl Reconnect {
    /// Closed, to be opened at `now`.
    pub fn new(retry: Duration, stall: Duration, now: Timestamp) -> Self {
        Self {
            retry,
            stall,
            link: Link::Closed { next_try: now },
            opened: 0,
        }
    }

    /// Whether to try to open the camera now.
    pub fn should_open(&self, now: Timestamp) -> bool {
        matches!(self.link, Link::Closed { next_try } if now.ns >= next_try.ns)
    }

    /// The camera opened at `now`; returns whether it had been open before (a reconnect).
    pub fn opened(&mut self, now: Timestamp) -> bool {
        self.link = Link::Open { last_frame: now };
        self.opened += 1;
        self.opened > 1
    }

    /// Opening failed, or the open camera failed or stalled, at `now`: try again `retry` later.
    pub fn closed(&mut self, now: Timestamp) {
        self.link = Link::Closed {
            next_try: later(now, self.retry),
        };
    }

    /// A frame arrived at `now`.
    pub fn frame(&mut self, now: Timestamp) {
        if let Link::Open { last_frame } = &mut self.link {
            *last_frame = now;
        }
    }

    /// Whether the open camera has sent nothing for longer than `stall`.
    pub fn stalled(&self, now: Timestamp) -> bool {
        matches!(self.link, Link::Open { last_frame } if now.ns > later(last_frame, self.stall).ns)
    }

    /// Whether the camera is open.
    pub fn is_open(&self) -> bool {
        matches!(self.link, Link::Open { .. })
    }
}

#[cfg(test)]
mod tests;
