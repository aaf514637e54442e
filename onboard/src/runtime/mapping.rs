//! The mapping thread of the run loop: frames from the capture queue, the camera pose at each
//! frame's capture time, TSDF integration into the shared map, keyframes for the server.
//!
//! It never waits on the network: the uplink reads the shared map on its own schedule and
//! keyframes go to the uplink's bounded queue. When integration is slower than the camera the
//! capture queue drops its oldest frames (counted there); a frame without a bracketing pose
//! or one the integrator refuses is dropped and counted here.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::thread::JoinHandle;
use std::time::Duration;

use gta_proto::wire::Timestamp;
use nalgebra::Isometry3;

use super::{Level, Recorder, ScanWant, log};
use crate::config::Config;
use crate::keyframe::KeyframeSelector;
use crate::keyframe::encode::{EncodeParams, encode};
use crate::mapping::TsdfIntegrator;
use crate::ros2::CapturedFrame;
use crate::ros2::capture::FrameReceiver;
use crate::uplink::{SharedMap, UplinkHandle};

/// The body pose at a capture time.
/// How long a frame waits for a pose newer than itself (robot clock and wall time).
const POSE_WAIT: Duration = Duration::from_millis(120);

pub type PoseLookup = Box<dyn Fn(Timestamp) -> Result<Isometry3<f64>, String> + Send>;
/// The camera servo's angle at a capture time, radians.
pub type AngleLookup = Box<dyn Fn(Timestamp) -> Result<f64, String> + Send>;

/// What the control loop and the mapping thread share about the scan.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ScanShared {
    /// The view wanted now (set by the control loop).
    pub want: Option<ScanWant>,
    /// The view last taken, `(command_id, index)` (set by the mapping thread, taken by the
    /// control loop).
    pub taken: Option<(u64, u32)>,
}

/// The mapping's counters.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct MappingStats {
    /// Frames integrated.
    pub integrated: u64,
    /// Frames not integrated here (no pose at their time, refused by the integrator).
    pub dropped: u64,
    /// Keyframes sent.
    pub keyframes: u64,
    /// Capture time of the last frame integrated.
    pub last_frame: Option<Timestamp>,
    /// The stamp of the last frame done with (integrated or not).
    pub last_processed: Option<Timestamp>,
    /// The stamp of a frame waiting for a pose newer than itself.
    pub waiting_for_pose: Option<Timestamp>,
    /// Pose (and servo angle) lookups done, each counted once it has ended (with
    /// [`Self::waiting_for_pose`] set by then if it failed): a lockstep tick that has taken in
    /// new poses waits for two more, so that its decision does not depend on whether the
    /// mapping thread had looked again yet.
    pub lookups: u64,
    /// The map version after it.
    pub map_version: u64,
    /// Frames integrated over the last second (of capture time).
    pub rate_hz: f32,
}

/// What the mapping thread needs.
pub struct MappingSetup {
    /// The robot's config (mapping, extrinsics, keyframes).
    pub config: Config,
    /// The capture queue.
    pub frames: FrameReceiver,
    /// A frame already taken from the queue (the one that gave the intrinsics).
    pub first: Option<CapturedFrame>,
    /// The map it writes.
    pub map: SharedMap,
    /// The body pose at a capture time.
    pub pose: PoseLookup,
    /// The camera servo's angle at a capture time (`None`: a fixed camera, angle 0), for
    /// `T_bc(θ)`.
    pub servo: Option<AngleLookup>,
    /// Where keyframes and map changes go.
    pub uplink: Arc<UplinkHandle>,
    /// The scan views to mark.
    pub scan: Arc<Mutex<ScanShared>>,
    /// Where records go.
    pub recorder: Recorder,
    /// The robot's clock: how long a frame waits for its pose.
    pub clock: Arc<dyn gta_proto::clock::Clock>,
}

impl std::fmt::Debug for MappingSetup {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MappingSetup").finish_non_exhaustive()
    }
}

/// The running mapping thread.
#[derive(Debug)]
pub struct Mapper {
    stats: Arc<Mutex<MappingStats>>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl Mapper {
    /// The counters so far.
    /// The counters themselves, for a reader on another thread (the lockstep).
    pub fn stats_handle(&self) -> Arc<Mutex<MappingStats>> {
        self.stats.clone()
    }

    pub fn stats(&self) -> MappingStats {
        *self.stats.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// Stops the thread and waits for it.
    pub fn stop(mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for Mapper {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
    }
}

/// Starts the mapping thread.
pub fn spawn(setup: MappingSetup) -> std::io::Result<Mapper> {
    let stats = Arc::new(Mutex::new(MappingStats::default()));
    let stop = Arc::new(AtomicBool::new(false));
    let (st, flag) = (stats.clone(), stop.clone());
    let integrator = TsdfIntegrator::new(setup.config.mapping.integrator_config())
        .map_err(|e| std::io::Error::other(e.to_string()))?;
    let thread = std::thread::Builder::new()
        .name("gta-mapping".into())
        .spawn(move || mapping_loop(setup, integrator, &st, &flag))?;
    Ok(Mapper {
        stats,
        stop,
        thread: Some(thread),
    })
}

fn mapping_loop(
    mut setup: MappingSetup,
    mut integrator: TsdfIntegrator,
    stats: &Mutex<MappingStats>,
    stop: &AtomicBool,
) {
    let extrinsics = setup.config.extrinsics.extrinsics();
    let mut selector = KeyframeSelector::new(setup.config.keyframe_params());
    let encode_params = EncodeParams::default();
    let mut recent: VecDeque<Timestamp> = VecDeque::new();
    let mut last_error_logged: Option<String> = None;
    let mut last_marked: Option<(u64, u32)> = None;
    while !stop.load(Ordering::SeqCst) {
        let frame = match setup.first.take() {
            Some(f) => f,
            None => match setup.frames.recv_timeout(Duration::from_millis(100)) {
                Some(f) => f,
                None => continue,
            },
        };
        // A frame can come a little before the pose (and the servo angle) of its time: wait for
        // them briefly (the servo's state comes at 20 Hz).
        let lookup = |t: Timestamp| -> Result<(Isometry3<f64>, f64), String> {
            let body = (setup.pose)(t)?;
            let angle = match &setup.servo {
                Some(servo) => servo(t).map_err(|e| format!("servo angle: {e}"))?,
                None => 0.0,
            };
            Ok((body, angle))
        };
        // The pose after the frame may still be on its way: wait for it until the robot's clock
        // is POSE_WAIT past the frame, and at least POSE_WAIT of wall time (a clock that stands
        // still, a paused or lockstep simulator, waits with it).
        let mut looked = lookup(frame.stamp);
        let wall_bound = crate::hal::WallDeadline::after(POSE_WAIT);
        loop {
            {
                let mut s = stats.lock().unwrap_or_else(PoisonError::into_inner);
                s.waiting_for_pose = looked.is_err().then_some(frame.stamp);
                s.lookups += 1;
            }
            if looked.is_ok() || stop.load(Ordering::SeqCst) {
                break;
            }
            let late = setup.clock.now().ns - frame.stamp.ns > POSE_WAIT.as_nanos() as i64;
            if late && wall_bound.passed() {
                break;
            }
            std::thread::sleep(Duration::from_millis(1));
            looked = lookup(frame.stamp);
        }
        stats
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .waiting_for_pose = None;
        let (body, servo_rad) = match looked {
            Ok(p) => p,
            Err(e) => {
                setup.recorder.with(|s| s.frame(&frame, None));
                let mut s = stats.lock().unwrap_or_else(PoisonError::into_inner);
                s.dropped += 1;
                s.last_processed = Some(frame.stamp);
                drop(s);
                if last_error_logged.as_deref() != Some(e.as_str()) {
                    log(
                        &setup.recorder,
                        frame.stamp,
                        Level::Warn,
                        &format!("frame not integrated: {e}"),
                    );
                    last_error_logged = Some(e);
                }
                continue;
            }
        };
        let world_from_camera = extrinsics.world_from_camera(&body, servo_rad);
        let result = {
            let mut m = setup.map.write().unwrap_or_else(PoisonError::into_inner);
            integrator.integrate(&mut m, &frame.depth_frame(world_from_camera))
        };
        // The frame first, then the map it changed (the order replay needs).
        let integrated = result.is_ok().then_some(&world_from_camera);
        setup.recorder.with(|s| s.frame(&frame, integrated));
        if result.is_ok() && setup.recorder.is_recording() {
            let m = setup.map.read().unwrap_or_else(PoisonError::into_inner);
            setup.recorder.with(|s| s.delta(frame.stamp, &m));
        }
        let version = match result {
            Ok(r) => r.map_version,
            Err(e) => {
                {
                    let mut s = stats.lock().unwrap_or_else(PoisonError::into_inner);
                    s.dropped += 1;
                    s.last_processed = Some(frame.stamp);
                }
                log(
                    &setup.recorder,
                    frame.stamp,
                    Level::Warn,
                    &format!("integration: {e}"),
                );
                continue;
            }
        };
        setup.uplink.map_changed();

        // Keyframes: scan views always (marked), otherwise when the view changed enough.
        let scan_index = {
            let s = setup.scan.lock().unwrap_or_else(PoisonError::into_inner);
            s.want.filter(|w| {
                frame.stamp.ns >= w.since.ns && last_marked != Some((w.command_id, w.index))
            })
        };
        let mut sent = false;
        if let Some(selected) = selector.offer(&world_from_camera, scan_index.map(|w| w.index)) {
            match encode(&frame, &world_from_camera, selected, &encode_params) {
                Ok(kf) => {
                    setup.recorder.with(|s| s.keyframe(&kf));
                    setup.uplink.push_keyframe(kf);
                    sent = true;
                    if let Some(w) = scan_index {
                        // Each view once: the control loop may not have moved on yet.
                        last_marked = Some((w.command_id, w.index));
                        setup
                            .scan
                            .lock()
                            .unwrap_or_else(PoisonError::into_inner)
                            .taken = last_marked;
                    }
                }
                Err(e) => log(
                    &setup.recorder,
                    frame.stamp,
                    Level::Warn,
                    &format!("keyframe: {e}"),
                ),
            }
        }

        recent.push_back(frame.stamp);
        while recent
            .front()
            .is_some_and(|t| frame.stamp.ns - t.ns > 1_000_000_000)
        {
            recent.pop_front();
        }
        let mut s = stats.lock().unwrap_or_else(PoisonError::into_inner);
        s.integrated += 1;
        s.keyframes += u64::from(sent);
        s.last_frame = Some(frame.stamp);
        s.last_processed = Some(frame.stamp);
        s.map_version = version;
        s.rate_hz = recent.len() as f32;
    }
}
