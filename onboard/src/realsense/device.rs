//! The native RealSense camera (cargo feature `realsense`): librealsense2 through
//! `realsense-rust`.
//!
//! Colour (RGB8) and depth (Z16) streams at the configured size and rate, depth aligned to
//! colour by librealsense's `align` block, the colour stream's intrinsics and the depth scale
//! read from the device. Each aligned frameset goes through [`Intake`] (stamped from the
//! hardware clock; frames old on arrival or out of order dropped and counted) into the capture
//! queue. [`Reconnect`] decides when to open the camera: at the start, and
//! [`RETRY`] after it failed to open, dropped off USB (the pipeline reports an error) or
//! stalled (nothing for [`STALL`]); every reopen is counted in
//! [`CaptureStats::reconnects`](crate::ros2::capture::CaptureStats::reconnects), and reported
//! through the camera's event callback.
//!
//! Everything here lives on the capture thread ([`crate::ros2::capture::spawn`] makes the
//! camera there): librealsense's processing blocks are not `Send`.

use std::collections::VecDeque;
use std::ffi::CString;
use std::task::Poll;
use std::time::Duration;

use gta_proto::wire::Timestamp;
use realsense_rust::config::Config as RsConfig;
use realsense_rust::context::Context;
use realsense_rust::frame::{ColorFrame, CompositeFrame, DepthFrame, FrameEx};
use realsense_rust::kind::{Rs2Format, Rs2StreamKind};
use realsense_rust::pipeline::{ActivePipeline, InactivePipeline};
use realsense_rust::processing_blocks::align::Align;

use super::{ColorFormat, Intake, RawFrameset, Reconnect, RsIntrinsics};
use crate::ros2::capture::{CaptureStats, CapturedFrame, FrameSource};

/// Wait between attempts to open the camera.
pub const RETRY: Duration = Duration::from_secs(1);
/// An open camera that sends nothing for this long is closed and opened again.
pub const STALL: Duration = Duration::from_secs(2);
/// How long the align block may take for one frameset.
const ALIGN_WAIT: Duration = Duration::from_millis(200);

/// What to open.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RealsenseParams {
    /// The device's serial number (`None`: the first one found).
    pub serial: Option<String>,
    /// Stream width, pixels.
    pub width: u32,
    /// Stream height, pixels.
    pub height: u32,
    /// Frames per second.
    pub fps: u32,
    /// Frames older than this on arrival are dropped.
    pub max_frame_age: Duration,
}

impl RealsenseParams {
    /// The `[camera]` section's RealSense settings (640×480 at 15 Hz unless given).
    pub fn from_config(c: &crate::config::Camera) -> Self {
        let [width, height] = c.realsense_resolution.unwrap_or([640, 480]);
        Self {
            serial: c.realsense_serial.clone(),
            width,
            height,
            fps: c.realsense_fps.unwrap_or(15),
            max_frame_age: Duration::try_from_secs_f64(c.max_frame_age_s)
                .unwrap_or(Duration::from_millis(500)),
        }
    }
}

/// Something the camera wants said (opened, lost, reopened, a frame dropped and why), and
/// whether it is trouble (lost, not opened, dropped).
pub type EventSink = Box<dyn FnMut(Timestamp, bool, &str) + Send>;

/// An open pipeline and its align block.
struct Streaming {
    pipeline: ActivePipeline,
    align: Align,
    /// Metres per depth unit, read from the first depth frame.
    depth_scale: Option<f32>,
}

/// The camera, opened (and reopened) as [`Reconnect`] says.
pub struct RealsenseCamera {
    params: RealsenseParams,
    context: Option<Context>,
    streaming: Option<Streaming>,
    intake: Intake,
    reconnect: Reconnect,
    ready: VecDeque<CapturedFrame>,
    events: EventSink,
    /// The last drop reported through `events` (each new reason once).
    reported_drop: Option<String>,
}

impl std::fmt::Debug for RealsenseCamera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RealsenseCamera")
            .field("params", &self.params)
            .field("open", &self.streaming.is_some())
            .field("stats", &self.intake.stats())
            .finish_non_exhaustive()
    }
}

/// A frame's pixels as a byte slice.
fn bytes<K>(frame: &realsense_rust::frame::ImageFrame<K>) -> &[u8] {
    let len = frame.get_data_size();
    // SAFETY: librealsense owns `len` bytes at the frame's data pointer for as long as the
    // frame is alive, and the slice borrows the frame, so it cannot outlive them; nothing
    // writes to a frame's data once it is delivered.
    #[allow(unsafe_code)]
    unsafe {
        std::slice::from_raw_parts(std::ptr::from_ref(frame.get_data()).cast::<u8>(), len)
    }
}

impl RealsenseCamera {
    /// A camera to be opened at the first [`FrameSource::poll`]; `events` hears what happens
    /// to it.
    pub fn new(params: RealsenseParams, now: Timestamp, events: EventSink) -> Self {
        Self {
            intake: Intake::new(params.max_frame_age),
            params,
            context: None,
            streaming: None,
            reconnect: Reconnect::new(RETRY, STALL, now),
            ready: VecDeque::new(),
            events,
            reported_drop: None,
        }
    }

    fn open(&mut self) -> Result<Streaming, String> {
        if self.context.is_none() {
            self.context = Some(Context::new().map_err(|e| format!("librealsense context: {e}"))?);
        }
        let Some(context) = &self.context else {
            return Err("librealsense context missing".to_owned());
        };
        let pipeline = InactivePipeline::try_from(context).map_err(|e| format!("pipeline: {e}"))?;
        let mut config = RsConfig::new();
        if let Some(serial) = &self.params.serial {
            let c = CString::new(serial.as_str())
                .map_err(|_| format!("serial {serial:?} contains NUL"))?;
            config
                .enable_device_from_serial(&c)
                .map_err(|e| format!("device {serial}: {e}"))?;
        }
        let (w, h, fps) = (
            self.params.width as usize,
            self.params.height as usize,
            self.params.fps as usize,
        );
        config
            .enable_stream(Rs2StreamKind::Depth, None, w, h, Rs2Format::Z16, fps)
            .map_err(|e| format!("depth stream {w}x{h}@{fps}: {e}"))?;
        config
            .enable_stream(Rs2StreamKind::Color, None, w, h, Rs2Format::Rgb8, fps)
            .map_err(|e| format!("colour stream {w}x{h}@{fps}: {e}"))?;
        let pipeline = pipeline
            .start(Some(config))
            .map_err(|e| format!("starting the streams: {e}"))?;
        let align =
            Align::new(Rs2StreamKind::Color, 1).map_err(|e| format!("the align block: {e}"))?;
        Ok(Streaming {
            pipeline,
            align,
            depth_scale: None,
        })
    }

    /// Aligns a frameset and hands it to the intake.
    fn take(&mut self, frames: CompositeFrame, now: Timestamp) -> Result<(), String> {
        let Some(st) = &mut self.streaming else {
            return Ok(());
        };
        st.align
            .queue(frames)
            .map_err(|e| format!("aligning: {e}"))?;
        let aligned = st
            .align
            .wait(ALIGN_WAIT)
            .map_err(|e| format!("aligning: {e}"))?;
        let (Some(depth), Some(color)) = (
            aligned.frames_of_type::<DepthFrame>().into_iter().next(),
            aligned.frames_of_type::<ColorFrame>().into_iter().next(),
        ) else {
            self.intake.bad("a frameset without both depth and colour");
            return Ok(());
        };
        let scale = if let Some(s) = st.depth_scale {
            s
        } else {
            let s = depth
                .depth_units()
                .map_err(|e| format!("the depth scale: {e}"))?;
            st.depth_scale = Some(s);
            s
        };
        let color_format = match color.stream_profile().format() {
            Rs2Format::Rgb8 => ColorFormat::Rgb8,
            Rs2Format::Bgr8 => ColorFormat::Bgr8,
            other => {
                self.intake.bad(&format!("colour format {other:?}"));
                return Ok(());
            }
        };
        if depth.stream_profile().format() != Rs2Format::Z16 {
            self.intake.bad("depth not Z16");
            return Ok(());
        }
        let i = match color.stream_profile().intrinsics() {
            Ok(i) => i,
            Err(e) => {
                self.intake.bad(&format!("colour intrinsics: {e}"));
                return Ok(());
            }
        };
        let intrinsics = RsIntrinsics {
            width: u32::try_from(i.width()).unwrap_or(0),
            height: u32::try_from(i.height()).unwrap_or(0),
            ppx: i.ppx(),
            ppy: i.ppy(),
            fx: i.fx(),
            fy: i.fy(),
            coeffs: i.distortion().coeffs,
        };
        let depth_bytes = bytes(&depth);
        let depth_values: Vec<u16> = depth_bytes
            .chunks_exact(2)
            .map(|b| u16::from_ne_bytes([b[0], b[1]]))
            .collect();
        let raw = RawFrameset {
            depth: &depth_values,
            depth_stride_bytes: depth.stride(),
            depth_scale: scale,
            color: bytes(&color),
            color_stride_bytes: color.stride(),
            color_format,
            intrinsics,
        };
        if let Some(frame) = self.intake.take(&raw, color.timestamp(), now) {
            self.ready.push_back(frame);
        }
        Ok(())
    }

    fn lost(&mut self, now: Timestamp, why: &str) {
        self.streaming = None;
        self.reconnect.closed(now);
        (self.events)(
            now,
            true,
            &format!(
                "RealSense camera lost ({why}); opening it again in {} s",
                RETRY.as_secs()
            ),
        );
    }
}

impl FrameSource for RealsenseCamera {
    fn poll(&mut self, now: Timestamp) -> usize {
        if self.reconnect.should_open(now) {
            match self.open() {
                Ok(st) => {
                    self.streaming = Some(st);
                    let again = self.reconnect.opened(now);
                    if again {
                        self.intake.reopened();
                    }
                    let p = &self.params;
                    (self.events)(
                        now,
                        false,
                        &format!(
                            "RealSense camera {} {}x{}@{}{}",
                            if again { "reopened:" } else { "open:" },
                            p.width,
                            p.height,
                            p.fps,
                            p.serial
                                .as_ref()
                                .map(|s| format!(", serial {s}"))
                                .unwrap_or_default()
                        ),
                    );
                }
                Err(e) => {
                    self.reconnect.closed(now);
                    (self.events)(
                        now,
                        true,
                        &format!(
                            "RealSense camera not opened: {e}; trying again in {} s",
                            RETRY.as_secs()
                        ),
                    );
                }
            }
        }
        while let Some(st) = &mut self.streaming {
            match st.pipeline.poll() {
                Ok(Poll::Ready(frames)) => {
                    self.reconnect.frame(now);
                    if let Err(e) = self.take(frames, now) {
                        self.lost(now, &e);
                    }
                }
                Ok(Poll::Pending) => break,
                Err(e) => self.lost(now, &e.to_string()),
            }
        }
        if self.reconnect.stalled(now) {
            self.lost(now, &format!("no frameset for {} s", STALL.as_secs()));
        }
        if let Some(why) = self.intake.last_drop()
            && self.reported_drop.as_deref() != Some(why)
        {
            let why = why.to_owned();
            (self.events)(now, true, &format!("RealSense frame dropped: {why}"));
            self.reported_drop = Some(why);
        }
        self.ready.len()
    }

    fn next_frame(&mut self) -> Option<CapturedFrame> {
        self.ready.pop_front()
    }

    fn stats(&self) -> CaptureStats {
        self.intake.stats()
    }
}
