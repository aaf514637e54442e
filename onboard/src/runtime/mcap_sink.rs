//! The run loop's records into the MCAP recorder ([`crate::record::Recorder`]).

use gta_proto::map::VoxelMap;
use gta_proto::wire::{self, Alert, CommandAck, Keyframe, State, Timestamp, downlink};
use nalgebra::Isometry3;

use super::{Level, RecordSink};
use crate::pose::Extrinsics;
use crate::record::{LogLevel, Recorder};
use crate::ros2::CapturedFrame;

/// A [`RecordSink`] writing an MCAP recording.
#[derive(Debug)]
pub struct McapSink {
    recorder: Option<Recorder>,
    extrinsics: Extrinsics,
    last_pose_ns: i64,
    error_reported: bool,
}

impl McapSink {
    /// Records into `recorder`; camera poses from `extrinsics` (a fixed camera).
    pub fn new(recorder: Recorder, extrinsics: Extrinsics) -> Self {
        Self {
            recorder: Some(recorder),
            extrinsics,
            last_pose_ns: i64::MIN,
            error_reported: false,
        }
    }

    fn rec(&mut self) -> Option<&mut Recorder> {
        self.recorder.as_mut()
    }

    /// Why recording stopped, once (for an alert).
    pub fn take_error(&mut self) -> Option<String> {
        if self.error_reported {
            return None;
        }
        let e = self.recorder.as_ref()?.error()?;
        self.error_reported = true;
        Some(e)
    }
}

impl RecordSink for McapSink {
    fn frame(&mut self, frame: &CapturedFrame, world_from_camera: Option<&Isometry3<f64>>) {
        if let Some(r) = self.rec() {
            r.record_frame(frame, world_from_camera);
        }
    }

    fn pose(&mut self, stamp: Timestamp, world_from_body: &Isometry3<f64>) {
        if stamp.ns <= self.last_pose_ns {
            return;
        }
        self.last_pose_ns = stamp.ns;
        let camera = self.extrinsics.world_from_camera(world_from_body, 0.0);
        if let Some(r) = self.rec() {
            r.record_pose(stamp, world_from_body, Some(&camera));
        }
    }

    fn delta(&mut self, stamp: Timestamp, map: &VoxelMap) {
        if let Some(r) = self.rec() {
            r.record_map(stamp, map);
        }
    }

    fn keyframe(&mut self, keyframe: &Keyframe) {
        let stamp = keyframe.stamp.unwrap_or_default();
        if let Some(r) = self.rec() {
            r.record_keyframe(stamp, keyframe);
        }
    }

    fn command(&mut self, stamp: Timestamp, command: &downlink::Body) {
        let d = wire::Downlink {
            msg_seq: 0,
            stamp: Some(stamp),
            body: Some(command.clone()),
        };
        if let Some(r) = self.rec() {
            r.record_command(stamp, &d);
        }
    }

    fn ack(&mut self, stamp: Timestamp, ack: &CommandAck) {
        if let Some(r) = self.rec() {
            r.record_ack(stamp, ack);
        }
    }

    fn alert(&mut self, alert: &Alert) {
        let stamp = alert.stamp.unwrap_or_default();
        if let Some(r) = self.rec() {
            r.record_alert(stamp, alert);
        }
    }

    fn state(&mut self, stamp: Timestamp, state: &State) {
        if let Some(r) = self.rec() {
            r.record_state(stamp, state);
        }
    }

    fn graph(&mut self, stamp: Timestamp, graph: &wire::TopoGraph) {
        if let Some(r) = self.rec() {
            r.record_topo_graph(stamp, graph);
        }
    }

    fn log(&mut self, stamp: Timestamp, level: Level, text: &str) {
        let level = match level {
            Level::Info => return,
            Level::Warn => LogLevel::Warn,
            Level::Error => LogLevel::Error,
        };
        if let Some(r) = self.rec() {
            r.record_log(stamp, level, "gta_onboard", text);
        }
    }

    fn finish(&mut self, stamp: Timestamp, map: &VoxelMap) -> Result<String, String> {
        let r = self.recorder.take().ok_or("already finished")?;
        let path = r.path().display().to_string();
        r.finish(stamp, map)
            .map(|f| format!("{path}: {f:?}"))
            .map_err(|e| format!("{path}: {e}"))
    }
}
