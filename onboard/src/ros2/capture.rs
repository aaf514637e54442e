//! The ROS 2 camera: colour + aligned depth + `CameraInfo` topics (best-effort `QoS`, realsense-ros
//! names) paired by header stamp into owned [`CapturedFrame`]s.
//!
//! [`FramePairer`] is the logic (no DDS): it validates every message (encodings, sizes against
//! the latest `CameraInfo`, stamps), pairs colour and depth whose stamps are within a tolerance,
//! drops frames older than a limit when they arrive or older than the last one delivered, and
//! queues the rest in a bounded queue that drops its oldest frame when full. Every drop is
//! counted in [`CaptureStats`]; nothing panics on a bad message. [`Ros2Camera`] feeds it from
//! the three subscriptions; [`spawn`] runs it (or any other [`FrameSource`], such as the
//! native RealSense camera) on a thread that hands frames to a [`FrameReceiver`], a bounded
//! channel that drops its oldest frame when full.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::Duration;

use gta_proto::ros::msgs::{CameraInfo, Image};
use gta_proto::ros::node::{Error as DdsError, sensor_qos, subscription};
use gta_proto::wire::Timestamp;
use nalgebra::Isometry3;
use ros2_client::{Node, Subscription};

use crate::hal::Clock;
use crate::mapping::{CameraIntrinsics, DepthFrame, DepthImage};

/// Depth pixels as they came: `16UC1` millimetres or `32FC1` metres.
#[derive(Debug, Clone, PartialEq)]
pub enum DepthData {
    /// `16UC1`, millimetres; 0 = no measurement.
    Millimetres(Vec<u16>),
    /// `32FC1`, metres; non-finite or non-positive = no measurement.
    Metres(Vec<f32>),
}

/// One colour + depth pair with the intrinsics it was taken with.
#[derive(Debug, Clone, PartialEq)]
pub struct CapturedFrame {
    /// Capture time, from the depth message's header.
    pub stamp: Timestamp,
    /// The optical frame the images are in (`camera_color_optical_frame`).
    pub frame_id: String,
    /// From the latest `CameraInfo` (depth is aligned to colour, so one set for both).
    pub intrinsics: CameraIntrinsics,
    /// Row-major depth, `width · height` values.
    pub depth: DepthData,
    /// Row-major RGB8, `3 · width · height` bytes (`bgr8` is swapped on arrival).
    pub color: Vec<u8>,
}

impl CapturedFrame {
    /// The frame as the TSDF integrator takes it, at camera pose `world_from_camera`.
    pub fn depth_frame(&self, world_from_camera: Isometry3<f64>) -> DepthFrame<'_> {
        DepthFrame {
            intrinsics: self.intrinsics,
            world_from_camera,
            depth: match &self.depth {
                DepthData::Millimetres(d) => DepthImage::U16 {
                    data: d,
                    metres_per_unit: 0.001,
                },
                DepthData::Metres(d) => DepthImage::F32(d),
            },
            color: Some(&self.color),
        }
    }
}

/// Why a message or frame was dropped.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DropReason {
    /// An image before the first valid `CameraInfo`.
    #[error("no CameraInfo yet")]
    NoCameraInfo,
    /// A `CameraInfo` that cannot be used (zero size, non-positive focal length, …).
    #[error("bad CameraInfo: {0}")]
    BadInfo(String),
    /// An image whose encoding, size or step does not fit.
    #[error("bad image: {0}")]
    BadImage(String),
    /// Older than the age limit when it arrived.
    #[error("frame {age_ms} ms old (limit {limit_ms} ms)")]
    TooOld {
        /// Age on arrival, ms.
        age_ms: i64,
        /// The limit, ms.
        limit_ms: i64,
    },
    /// Not newer than the last frame delivered.
    #[error("out of order: stamp {stamp_ns} ns not after {last_ns} ns")]
    OutOfOrder {
        /// The frame's stamp.
        stamp_ns: i64,
        /// The last delivered stamp.
        last_ns: i64,
    },
}

/// Counters of what the capture did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CaptureStats {
    /// Frames queued for the consumer.
    pub delivered: u64,
    /// Colour or depth images without a partner (superseded before one came).
    pub unpaired: u64,
    /// Images before a valid `CameraInfo`.
    pub no_info: u64,
    /// Invalid `CameraInfo` messages.
    pub bad_info: u64,
    /// Invalid images.
    pub bad_image: u64,
    /// Frames older than the age limit on arrival.
    pub too_old: u64,
    /// Frames not newer than the last one delivered.
    pub out_of_order: u64,
    /// Frames dropped from the full queue (oldest first).
    pub queue_overflow: u64,
    /// Times the camera was opened again after it dropped off (a native camera; not a drop).
    pub reconnects: u64,
}

impl CaptureStats {
    /// Every frame or message dropped, for whatever reason.
    pub fn dropped(&self) -> u64 {
        self.unpaired
            + self.no_info
            + self.bad_info
            + self.bad_image
            + self.too_old
            + self.out_of_order
            + self.queue_overflow
    }
}

/// Limits of the pairing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CaptureParams {
    /// A frame whose stamp is older than this when it is paired is dropped.
    pub max_age: Duration,
    /// Colour and depth stamps this close are one frame (0: exact).
    pub pair_tolerance: Duration,
    /// Frames held for the consumer; the oldest goes when full.
    pub queue: usize,
}

impl Default for CaptureParams {
    fn default() -> Self {
        Self {
            max_age: Duration::from_millis(500),
            pair_tolerance: Duration::from_millis(5),
            queue: 4,
        }
    }
}

/// A validated image waiting for its partner.
#[derive(Debug)]
struct Pending<T> {
    stamp: i64,
    frame_id: String,
    data: T,
}

/// Pairs, validates and queues (see the module docs).
#[derive(Debug)]
pub struct FramePairer {
    params: CaptureParams,
    intrinsics: Option<CameraIntrinsics>,
    color: VecDeque<Pending<Vec<u8>>>,
    depth: VecDeque<Pending<DepthData>>,
    last_delivered: Option<i64>,
    queue: VecDeque<CapturedFrame>,
    stats: CaptureStats,
    last_drop: Option<DropReason>,
}

/// Images of one stream kept while waiting for a partner.
const PENDING: usize = 4;

fn stamp_ns(img: &Image) -> i64 {
    img.header.stamp.to_ns()
}

fn ms(d: Duration) -> i64 {
    i64::try_from(d.as_millis()).unwrap_or(i64::MAX)
}

fn nanos(d: Duration) -> i64 {
    i64::try_from(d.as_nanos()).unwrap_or(i64::MAX)
}

impl FramePairer {
    /// An empty pairer.
    pub fn new(params: CaptureParams) -> Self {
        Self {
            params,
            intrinsics: None,
            color: VecDeque::new(),
            depth: VecDeque::new(),
            last_delivered: None,
            queue: VecDeque::new(),
            stats: CaptureStats::default(),
            last_drop: None,
        }
    }

    /// The counters so far.
    pub fn stats(&self) -> CaptureStats {
        self.stats
    }

    /// The latest drop's reason (for the log and the health report).
    pub fn last_drop(&self) -> Option<&DropReason> {
        self.last_drop.as_ref()
    }

    /// The intrinsics from the latest valid `CameraInfo`.
    pub fn intrinsics(&self) -> Option<CameraIntrinsics> {
        self.intrinsics
    }

    fn drop_with(&mut self, why: DropReason) {
        match why {
            DropReason::NoCameraInfo => self.stats.no_info += 1,
            DropReason::BadInfo(_) => self.stats.bad_info += 1,
            DropReason::BadImage(_) => self.stats.bad_image += 1,
            DropReason::TooOld { .. } => self.stats.too_old += 1,
            DropReason::OutOfOrder { .. } => self.stats.out_of_order += 1,
        }
        self.last_drop = Some(why);
    }

    /// A `CameraInfo`: its `k` gives the intrinsics of the frames that follow.
    pub fn push_info(&mut self, info: &CameraInfo) {
        match intrinsics_from_info(info) {
            Ok(i) => self.intrinsics = Some(i),
            Err(why) => self.drop_with(why),
        }
    }

    /// A colour image (`rgb8` or `bgr8`) that arrived at `now`.
    pub fn push_color(&mut self, img: Image, now: Timestamp) {
        let Some(intr) = self.intrinsics else {
            return self.drop_with(DropReason::NoCameraInfo);
        };
        let stamp = stamp_ns(&img);
        let frame_id = img.header.frame_id.clone();
        match color_pixels(img, &intr) {
            Ok(data) => {
                self.color.push_back(Pending {
                    stamp,
                    frame_id,
                    data,
                });
                if self.color.len() > PENDING {
                    self.color.pop_front();
                    self.stats.unpaired += 1;
                }
                self.pair(now);
            }
            Err(why) => self.drop_with(why),
        }
    }

    /// A depth image (`16UC1` mm or `32FC1` m) that arrived at `now`.
    pub fn push_depth(&mut self, img: &Image, now: Timestamp) {
        let Some(intr) = self.intrinsics else {
            return self.drop_with(DropReason::NoCameraInfo);
        };
        let stamp = stamp_ns(img);
        let frame_id = img.header.frame_id.clone();
        match depth_pixels(img, &intr) {
            Ok(data) => {
                self.depth.push_back(Pending {
                    stamp,
                    frame_id,
                    data,
                });
                if self.depth.len() > PENDING {
                    self.depth.pop_front();
                    self.stats.unpaired += 1;
                }
                self.pair(now);
            }
            Err(why) => self.drop_with(why),
        }
    }

    /// Matches the pending depth images with colour images within the tolerance; images older
    /// than a matched pair lost their chance and are counted unpaired.
    fn pair(&mut self, now: Timestamp) {
        let tol = nanos(self.params.pair_tolerance);
        loop {
            let found = self.depth.iter().enumerate().find_map(|(di, d)| {
                self.color
                    .iter()
                    .position(|c| (c.stamp - d.stamp).abs() <= tol)
                    .map(|ci| (di, ci))
            });
            let Some((di, ci)) = found else { return };
            // Everything before the pair is superseded.
            for _ in 0..di {
                self.depth.pop_front();
                self.stats.unpaired += 1;
            }
            for _ in 0..ci {
                self.color.pop_front();
                self.stats.unpaired += 1;
            }
            let (Some(d), Some(c)) = (self.depth.pop_front(), self.color.pop_front()) else {
                return;
            };
            self.deliver(d, c.data, now);
        }
    }

    fn deliver(&mut self, d: Pending<DepthData>, color: Vec<u8>, now: Timestamp) {
        let Some(intrinsics) = self.intrinsics else {
            return self.drop_with(DropReason::NoCameraInfo);
        };
        let age = now.ns - d.stamp;
        if age > nanos(self.params.max_age) {
            return self.drop_with(DropReason::TooOld {
                age_ms: age / 1_000_000,
                limit_ms: ms(self.params.max_age),
            });
        }
        if let Some(last) = self.last_delivered
            && d.stamp <= last
        {
            return self.drop_with(DropReason::OutOfOrder {
                stamp_ns: d.stamp,
                last_ns: last,
            });
        }
        self.last_delivered = Some(d.stamp);
        self.queue.push_back(CapturedFrame {
            stamp: Timestamp::from_ns(d.stamp),
            frame_id: d.frame_id,
            intrinsics,
            depth: d.data,
            color,
        });
        self.stats.delivered += 1;
        while self.queue.len() > self.params.queue.max(1) {
            self.queue.pop_front();
            self.stats.queue_overflow += 1;
        }
    }

    /// The oldest queued frame.
    pub fn next_frame(&mut self) -> Option<CapturedFrame> {
        self.queue.pop_front()
    }

    /// Frames waiting in the queue.
    pub fn queued(&self) -> usize {
        self.queue.len()
    }
}

/// Pinhole intrinsics from a `CameraInfo` (`k = [fx 0 cx; 0 fy cy; 0 0 1]`).
pub fn intrinsics_from_info(info: &CameraInfo) -> Result<CameraIntrinsics, DropReason> {
    let [fx, _, cx, _, fy, cy, ..] = info.k;
    if info.width == 0 || info.height == 0 {
        return Err(DropReason::BadInfo(format!(
            "size {}x{}",
            info.width, info.height
        )));
    }
    if !(fx.is_finite() && fy.is_finite() && fx > 0.0 && fy > 0.0) {
        return Err(DropReason::BadInfo(format!(
            "focal length fx {fx}, fy {fy}"
        )));
    }
    if !(cx.is_finite() && cy.is_finite()) {
        return Err(DropReason::BadInfo(format!("principal point ({cx}, {cy})")));
    }
    Ok(CameraIntrinsics {
        width: info.width,
        height: info.height,
        fx,
        fy,
        cx,
        cy,
    })
}

/// Checks the size, step and endianness of an image with `bpp` bytes per pixel.
fn check_layout(img: &Image, intr: &CameraIntrinsics, bpp: usize) -> Result<(), DropReason> {
    if img.width != intr.width || img.height != intr.height {
        return Err(DropReason::BadImage(format!(
            "{} is {}x{}, CameraInfo says {}x{}",
            img.encoding, img.width, img.height, intr.width, intr.height
        )));
    }
    let row = intr.width as usize * bpp;
    if (img.step as usize) < row {
        return Err(DropReason::BadImage(format!(
            "{} step {} < {} bytes per row",
            img.encoding, img.step, row
        )));
    }
    let need = img.step as usize * (intr.height as usize - 1) + row;
    if img.data.0.len() < need {
        return Err(DropReason::BadImage(format!(
            "{} has {} bytes, needs {need}",
            img.encoding,
            img.data.0.len()
        )));
    }
    if bpp > 1 && img.is_bigendian != 0 {
        return Err(DropReason::BadImage(format!(
            "{} is big-endian",
            img.encoding
        )));
    }
    Ok(())
}

/// The rows of an image without their padding.
fn rows(img: &Image, row: usize) -> impl Iterator<Item = &[u8]> {
    img.data
        .0
        .chunks(img.step as usize)
        .take(img.height as usize)
        .map(move |r| &r[..row])
}

/// RGB8 pixels of a colour image.
fn color_pixels(img: Image, intr: &CameraIntrinsics) -> Result<Vec<u8>, DropReason> {
    let bgr = match img.encoding.as_str() {
        "rgb8" => false,
        "bgr8" => true,
        other => return Err(DropReason::BadImage(format!("colour encoding {other:?}"))),
    };
    check_layout(&img, intr, 3)?;
    let row = intr.width as usize * 3;
    let mut out = if img.step as usize == row && !bgr {
        let mut data = img.data.0;
        data.truncate(row * intr.height as usize);
        data
    } else {
        rows(&img, row).flatten().copied().collect()
    };
    if bgr {
        for px in out.chunks_exact_mut(3) {
            px.swap(0, 2);
        }
    }
    Ok(out)
}

/// Depth values of a depth image.
fn depth_pixels(img: &Image, intr: &CameraIntrinsics) -> Result<DepthData, DropReason> {
    match img.encoding.as_str() {
        "16UC1" | "mono16" => {
            check_layout(img, intr, 2)?;
            let row = intr.width as usize * 2;
            Ok(DepthData::Millimetres(
                rows(img, row)
                    .flat_map(|r| r.chunks_exact(2))
                    .map(|b| u16::from_le_bytes([b[0], b[1]]))
                    .collect(),
            ))
        }
        "32FC1" => {
            check_layout(img, intr, 4)?;
            let row = intr.width as usize * 4;
            Ok(DepthData::Metres(
                rows(img, row)
                    .flat_map(|r| r.chunks_exact(4))
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect(),
            ))
        }
        other => Err(DropReason::BadImage(format!("depth encoding {other:?}"))),
    }
}

/// Topic names of the camera.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CameraTopics {
    /// `sensor_msgs/Image`, `rgb8` or `bgr8`.
    pub color: String,
    /// `sensor_msgs/Image`, `16UC1` (mm) or `32FC1` (m), aligned to colour.
    pub depth: String,
    /// `sensor_msgs/CameraInfo` of the colour camera.
    pub info: String,
}

impl CameraTopics {
    /// From the `[camera]` section.
    pub fn from_config(c: &crate::config::Camera) -> Self {
        Self {
            color: c.color_topic.clone(),
            depth: c.depth_topic.clone(),
            info: c.info_topic.clone(),
        }
    }
}

/// The camera over ROS 2: three best-effort subscriptions feeding a [`FramePairer`].
pub struct Ros2Camera {
    color: Subscription<Image>,
    depth: Subscription<Image>,
    info: Subscription<CameraInfo>,
    pairer: FramePairer,
    decode_errors: u64,
}

impl std::fmt::Debug for Ros2Camera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Ros2Camera")
            .field("pairer", &self.pairer)
            .field("decode_errors", &self.decode_errors)
            .finish_non_exhaustive()
    }
}

impl Ros2Camera {
    /// Subscribes on `node`.
    pub fn new(
        node: &mut Node,
        topics: &CameraTopics,
        params: CaptureParams,
    ) -> Result<Self, DdsError> {
        let qos = sensor_qos();
        Ok(Self {
            color: subscription(node, &topics.color, ("sensor_msgs", "Image"), &qos)?,
            depth: subscription(node, &topics.depth, ("sensor_msgs", "Image"), &qos)?,
            info: subscription(node, &topics.info, ("sensor_msgs", "CameraInfo"), &qos)?,
            pairer: FramePairer::new(params),
            decode_errors: 0,
        })
    }

    /// The camera of the `[camera]` section (its topics; frames older than `max_frame_age_s`
    /// are dropped).
    pub fn from_config(node: &mut Node, c: &crate::config::Camera) -> Result<Self, DdsError> {
        let params = CaptureParams {
            max_age: Duration::try_from_secs_f64(c.max_frame_age_s)
                .unwrap_or(CaptureParams::default().max_age),
            ..CaptureParams::default()
        };
        Self::new(node, &CameraTopics::from_config(c), params)
    }

    /// Takes every message that arrived (`now`: the arrival time, on the clock the stamps are
    /// on); returns how many frames are queued.
    pub fn poll(&mut self, now: Timestamp) -> usize {
        loop {
            match self.info.take() {
                Ok(Some((m, _))) => self.pairer.push_info(&m),
                Ok(None) => break,
                Err(_) => self.decode_errors += 1,
            }
        }
        // Depth first, then colour, one of each at a time, so pairs form in stamp order.
        loop {
            let mut any = false;
            match self.depth.take() {
                Ok(Some((m, _))) => {
                    any = true;
                    self.pairer.push_depth(&m, now);
                }
                Ok(None) => {}
                Err(_) => {
                    any = true;
                    self.decode_errors += 1;
                }
            }
            match self.color.take() {
                Ok(Some((m, _))) => {
                    any = true;
                    self.pairer.push_color(m, now);
                }
                Ok(None) => {}
                Err(_) => {
                    any = true;
                    self.decode_errors += 1;
                }
            }
            if !any {
                break;
            }
        }
        self.pairer.queued()
    }

    /// The oldest queued frame.
    pub fn next_frame(&mut self) -> Option<CapturedFrame> {
        self.pairer.next_frame()
    }

    /// The counters (messages that failed to decode are counted as bad images).
    pub fn stats(&self) -> CaptureStats {
        let mut s = self.pairer.stats();
        s.bad_image += self.decode_errors;
        s
    }

    /// The latest drop's reason.
    pub fn last_drop(&self) -> Option<&DropReason> {
        self.pairer.last_drop()
    }

    /// The intrinsics in use.
    pub fn intrinsics(&self) -> Option<CameraIntrinsics> {
        self.pairer.intrinsics()
    }
}

/// A camera the capture thread polls: frames become ready in it, the thread takes them. It
/// lives on that thread (librealsense's processing blocks may not move between threads), so it
/// need not be `Send`.
pub trait FrameSource {
    /// Takes in what arrived (`now`: the arrival time, on the clock the stamps are on); returns
    /// how many frames are ready. Must not block for long (the thread polls it in a loop).
    fn poll(&mut self, now: Timestamp) -> usize;
    /// The oldest ready frame.
    fn next_frame(&mut self) -> Option<CapturedFrame>;
    /// The counters.
    fn stats(&self) -> CaptureStats;
}

impl FrameSource for Ros2Camera {
    fn poll(&mut self, now: Timestamp) -> usize {
        Ros2Camera::poll(self, now)
    }

    fn next_frame(&mut self) -> Option<CapturedFrame> {
        Ros2Camera::next_frame(self)
    }

    fn stats(&self) -> CaptureStats {
        Ros2Camera::stats(self)
    }
}

impl<S: FrameSource + ?Sized> FrameSource for Box<S> {
    fn poll(&mut self, now: Timestamp) -> usize {
        (**self).poll(now)
    }

    fn next_frame(&mut self) -> Option<CapturedFrame> {
        (**self).next_frame()
    }

    fn stats(&self) -> CaptureStats {
        (**self).stats()
    }
}

/// What the capture thread and the consumer share.
#[derive(Debug, Default)]
struct Shared {
    frames: VecDeque<CapturedFrame>,
    capacity: usize,
    overflow: u64,
    stats: CaptureStats,
    closed: bool,
    /// The stamp of the last frame queued.
    last_queued: Option<Timestamp>,
}

type SharedQueue = Arc<(Mutex<Shared>, Condvar)>;

fn lock(q: &SharedQueue) -> MutexGuard<'_, Shared> {
    // A poisoned lock means the capture thread panicked; its data is still consistent (every
    // update is a single push or counter copy), so keep going.
    q.0.lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// The consumer's end of the capture: a bounded queue that drops its oldest frame when full
/// (counted in [`CaptureStats::queue_overflow`]).
#[derive(Debug, Clone)]
pub struct FrameReceiver {
    shared: SharedQueue,
}

impl FrameReceiver {
    /// The oldest frame, waiting up to `timeout` for one; `None` on timeout or once the capture
    /// thread stopped and the queue is empty.
    pub fn recv_timeout(&self, timeout: Duration) -> Option<CapturedFrame> {
        let guard = lock(&self.shared);
        let (mut guard, _) = self
            .shared
            .1
            .wait_timeout_while(guard, timeout, |s| s.frames.is_empty() && !s.closed)
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        guard.frames.pop_front()
    }

    /// The oldest frame, if one is waiting.
    pub fn try_recv(&self) -> Option<CapturedFrame> {
        lock(&self.shared).frames.pop_front()
    }

    /// The stamp of the last frame queued (taken or not).
    pub fn last_queued(&self) -> Option<Timestamp> {
        lock(&self.shared).last_queued
    }

    /// The capture's counters, the channel's overflow included.
    pub fn stats(&self) -> CaptureStats {
        let s = lock(&self.shared);
        let mut stats = s.stats;
        stats.queue_overflow += s.overflow;
        stats
    }
}

/// The capture thread; dropping it stops the thread.
#[derive(Debug)]
pub struct CaptureThread {
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<()>>,
}

impl CaptureThread {
    /// Stops the thread (the camera is closed with it); returns whether it ended cleanly (did
    /// not panic).
    pub fn stop(mut self) -> bool {
        self.stop.store(true, Ordering::SeqCst);
        self.handle.take().is_some_and(|h| h.join().is_ok())
    }
}

impl std::ops::Drop for CaptureThread {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// Runs the camera `make` makes on its own thread (made there), polling it every `period`
/// with arrival times from `clock`, and hands frames to the returned receiver through a queue
/// of `capacity` frames (the oldest dropped when full). The node a ROS 2 camera was made on
/// must outlive the thread.
pub fn spawn<S, F>(
    make: F,
    clock: Arc<dyn Clock>,
    capacity: usize,
    period: Duration,
) -> std::io::Result<(FrameReceiver, CaptureThread)>
where
    S: FrameSource,
    F: FnOnce() -> S + Send + 'static,
{
    let shared: SharedQueue = Arc::new((
        Mutex::new(Shared {
            capacity: capacity.max(1),
            ..Shared::default()
        }),
        Condvar::new(),
    ));
    let stop = Arc::new(AtomicBool::new(false));
    let (q, flag) = (shared.clone(), stop.clone());
    let handle = std::thread::Builder::new()
        .name("capture".into())
        .spawn(move || {
            let mut camera = make();
            while !flag.load(Ordering::SeqCst) {
                camera.poll(clock.now());
                let mut any = false;
                {
                    let mut s = lock(&q);
                    while let Some(f) = camera.next_frame() {
                        s.last_queued = Some(f.stamp);
                        s.frames.push_back(f);
                        any = true;
                        while s.frames.len() > s.capacity {
                            s.frames.pop_front();
                            s.overflow += 1;
                        }
                    }
                    s.stats = camera.stats();
                }
                if any {
                    q.1.notify_all();
                }
                std::thread::sleep(period);
            }
            lock(&q).closed = true;
            q.1.notify_all();
        })?;
    Ok((
        FrameReceiver { shared },
        CaptureThread {
            stop,
            handle: Some(handle),
        },
    ))
}

#[cfg(test)]
mod tests {
    use gta_proto::ros::msgs::{Bytes, Header};

    use super::*;

    const W: u32 = 4;
    const H: u32 = 3;

    fn info() -> CameraInfo {
        CameraInfo {
            header: Header::new(0, "cam"),
            height: H,
            width: W,
            k: [2.0, 0.0, 1.5, 0.0, 2.0, 1.0, 0.0, 0.0, 1.0],
            ..CameraInfo::default()
        }
    }

    fn color(ms: i64) -> Image {
        Image {
            header: Header::new(ms * 1_000_000, "cam"),
            height: H,
            width: W,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: W * 3,
            data: Bytes((0..W * H * 3).map(|i| i as u8).collect()),
        }
    }

    fn depth(ms: i64) -> Image {
        Image {
            header: Header::new(ms * 1_000_000, "cam"),
            height: H,
            width: W,
            encoding: "16UC1".into(),
            is_bigendian: 0,
            step: W * 2,
            data: Bytes(
                (0..W * H)
                    .flat_map(|i| (1000 + i as u16).to_le_bytes())
                    .collect(),
            ),
        }
    }

    fn at(ms: i64) -> Timestamp {
        Timestamp::from_ns(ms * 1_000_000)
    }

    fn pairer() -> FramePairer {
        let mut p = FramePairer::new(CaptureParams::default());
        p.push_info(&info());
        p
    }

    #[test]
    fn colour_and_depth_with_the_same_stamp_make_one_frame_for_the_integrator() {
        let mut p = pairer();
        p.push_color(color(100), at(110));
        assert_eq!(p.queued(), 0);
        p.push_depth(&depth(100), at(110));
        let f = p.next_frame().expect("a frame");
        assert_eq!(f.stamp, at(100));
        assert_eq!(f.intrinsics.fx, 2.0);
        assert_eq!(f.intrinsics.cx, 1.5);
        let DepthData::Millimetres(d) = &f.depth else {
            panic!("16UC1 stays millimetres")
        };
        assert_eq!(d.len(), (W * H) as usize);
        assert_eq!(d[5], 1005);
        let df = f.depth_frame(Isometry3::identity());
        assert_eq!(df.depth.len(), df.intrinsics.pixel_count());
        assert_eq!(df.color.map(<[u8]>::len), Some((W * H * 3) as usize));
        assert_eq!(p.stats().delivered, 1);
        assert_eq!(p.stats().dropped(), 0);
    }

    #[test]
    fn padded_rows_bgr_and_32fc1_are_unpacked() {
        let mut p = pairer();
        let mut c = color(50);
        c.encoding = "bgr8".into();
        c.step = W * 3 + 4;
        c.data = Bytes(
            (0..H)
                .flat_map(|_| {
                    (0..W)
                        .flat_map(|_| [1u8, 2, 3])
                        .chain([9, 9, 9, 9])
                        .collect::<Vec<_>>()
                })
                .collect(),
        );
        let mut d = depth(50);
        d.encoding = "32FC1".into();
        d.step = W * 4;
        d.data = Bytes((0..W * H).flat_map(|_| 1.25f32.to_le_bytes()).collect());
        p.push_depth(&d, at(60));
        p.push_color(c, at(60));
        let f = p.next_frame().expect("a frame");
        assert_eq!(&f.color[..6], &[3, 2, 1, 3, 2, 1]);
        assert_eq!(f.color.len(), (W * H * 3) as usize);
        assert_eq!(f.depth, DepthData::Metres(vec![1.25; (W * H) as usize]));
    }

    #[test]
    fn bad_messages_are_counted_drops_not_panics() {
        let mut p = FramePairer::new(CaptureParams::default());
        p.push_depth(&depth(10), at(10));
        assert_eq!(p.stats().no_info, 1);
        let mut bad = info();
        bad.k[0] = 0.0;
        p.push_info(&bad);
        assert_eq!(p.stats().bad_info, 1);
        p.push_info(&info());
        let mut wrong_size = depth(20);
        wrong_size.width = W + 1;
        p.push_depth(&wrong_size, at(20));
        let mut short = color(20);
        short.data.0.truncate(5);
        p.push_color(short, at(20));
        let mut enc = depth(20);
        enc.encoding = "8UC1".into();
        p.push_depth(&enc, at(20));
        let mut be = depth(20);
        be.is_bigendian = 1;
        p.push_depth(&be, at(20));
        assert_eq!(p.stats().bad_image, 4);
        assert!(matches!(p.last_drop(), Some(DropReason::BadImage(_))));
        assert_eq!(p.queued(), 0);
    }

    #[test]
    fn old_and_out_of_order_frames_are_dropped_and_counted() {
        let mut p = pairer();
        // 600 ms old on arrival (limit 500 ms).
        p.push_depth(&depth(100), at(700));
        p.push_color(color(100), at(700));
        assert_eq!(p.stats().too_old, 1);
        p.push_depth(&depth(800), at(810));
        p.push_color(color(800), at(810));
        assert_eq!(p.stats().delivered, 1);
        // An older stamp after a delivered one.
        p.push_depth(&depth(750), at(820));
        p.push_color(color(750), at(820));
        assert_eq!(p.stats().out_of_order, 1);
        assert_eq!(p.queued(), 1);
    }

    #[test]
    fn pairs_within_the_tolerance_and_drops_the_unpaired() {
        let mut p = pairer();
        p.push_color(color(100), at(100));
        // 33 ms apart: no pair.
        p.push_depth(&depth(133), at(133));
        assert_eq!(p.queued(), 0);
        // 3 ms apart (tolerance 5 ms): a pair; the older colour is superseded.
        p.push_color(color(136), at(136));
        assert_eq!(p.queued(), 1);
        assert_eq!(p.stats().unpaired, 1);
        assert_eq!(p.next_frame().map(|f| f.stamp), Some(at(133)));
    }

    #[test]
    fn a_full_queue_drops_its_oldest_frame() {
        let mut p = FramePairer::new(CaptureParams {
            queue: 2,
            ..CaptureParams::default()
        });
        p.push_info(&info());
        for ms in [10, 20, 30] {
            p.push_depth(&depth(ms), at(ms));
            p.push_color(color(ms), at(ms));
        }
        assert_eq!(p.stats().queue_overflow, 1);
        assert_eq!(p.next_frame().map(|f| f.stamp), Some(at(20)));
        assert_eq!(p.next_frame().map(|f| f.stamp), Some(at(30)));
        assert!(p.next_frame().is_none());
    }
}
