//! One robot's mirror on the server: its map (from deltas), keyframes, state, topological graph,
//! alerts and command acknowledgements (DESIGN §8). Pure data: the session feeds it, the rest of
//! the server reads it through [`super::Hub`].

use std::collections::VecDeque;

use gta_proto::map::{DeltaError, MapParams, VoxelMap};
use gta_proto::wire::{
    Alert, CommandAck, Hello, Keyframe, MapDelta, ResyncReason, State, TopoGraph,
};

/// How much a mirror keeps of what comes in streams.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MirrorLimits {
    /// Keyframes kept (the oldest go first).
    pub keyframes: usize,
    /// Poses kept in the history.
    pub poses: usize,
    /// Alerts kept.
    pub alerts: usize,
    /// Command acknowledgements kept.
    pub acks: usize,
}

impl Default for MirrorLimits {
    fn default() -> Self {
        Self {
            keyframes: 512,
            poses: 4096,
            alerts: 256,
            acks: 256,
        }
    }
}

/// A stored keyframe with its camera position, for lookups by place.
#[derive(Debug, Clone, PartialEq)]
pub struct StoredKeyframe {
    /// Camera position in the world, metres.
    pub position_m: [f64; 3],
    /// The keyframe as received.
    pub keyframe: Keyframe,
}

/// What the mirror did with a delta.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DeltaOutcome {
    /// Applied (or already applied); `hash_matches` compares the mirror's content hash with the
    /// robot's.
    Applied {
        /// The mirror's version now.
        version: u64,
        /// The mirror's hash equals the delta's.
        hash_matches: bool,
    },
    /// Dropped while a snapshot is awaited (after a resync request).
    AwaitingSnapshot,
    /// The mirror cannot apply it: the robot must send a snapshot.
    Resync {
        /// Why.
        reason: ResyncReason,
        /// A human-readable explanation.
        text: String,
    },
}

/// One robot's mirror.
#[derive(Debug, Clone)]
pub struct Mirror {
    hello: Hello,
    map: VoxelMap,
    awaiting_snapshot: bool,
    robot_hash: Option<[u8; 16]>,
    hash_matches: bool,
    last_delta_seq: u64,
    deltas_applied: u64,
    resyncs: u64,
    limits: MirrorLimits,
    keyframes: VecDeque<StoredKeyframe>,
    poses: VecDeque<State>,
    topo: Option<TopoGraph>,
    alerts: VecDeque<Alert>,
    acks: VecDeque<CommandAck>,
}

/// A `Hello` the mirror cannot be built from.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("invalid Hello: {0}")]
pub struct InvalidHello(pub String);

fn push_bounded<T>(q: &mut VecDeque<T>, cap: usize, item: T) {
    if cap == 0 {
        return;
    }
    while q.len() >= cap {
        q.pop_front();
    }
    q.push_back(item);
}

impl Mirror {
    /// A mirror for the robot of `hello` (its map parameters), waiting for a first snapshot.
    pub fn new(hello: &Hello, limits: MirrorLimits) -> Result<Self, InvalidHello> {
        let p = hello
            .map_params
            .as_ref()
            .ok_or_else(|| InvalidHello("map_params is missing".into()))?;
        if p.block_side_voxels != 8 {
            return Err(InvalidHello(format!(
                "map_params.block_side_voxels is {}, protocol version 1 uses 8",
                p.block_side_voxels
            )));
        }
        let params = MapParams::new(p.voxel_size_m, p.truncation_m)
            .map_err(|e| InvalidHello(format!("map_params: {e}")))?;
        Ok(Self {
            hello: hello.clone(),
            map: VoxelMap::new(params),
            awaiting_snapshot: true,
            robot_hash: None,
            hash_matches: false,
            last_delta_seq: 0,
            deltas_applied: 0,
            resyncs: 0,
            limits,
            keyframes: VecDeque::new(),
            poses: VecDeque::new(),
            topo: None,
            alerts: VecDeque::new(),
            acks: VecDeque::new(),
        })
    }

    /// The robot's latest `Hello` (token redacted by its `Debug`).
    pub fn hello(&self) -> &Hello {
        &self.hello
    }

    /// A new session of the same robot: the map is kept but a snapshot is awaited.
    pub fn reconnected(&mut self, hello: &Hello) {
        self.hello = hello.clone();
        self.awaiting_snapshot = true;
        self.last_delta_seq = 0;
    }

    /// The mirrored map.
    pub fn map(&self) -> &VoxelMap {
        &self.map
    }

    /// The map's version.
    pub fn version(&self) -> u64 {
        self.map.version()
    }

    /// The robot's content hash with the latest applied delta.
    pub fn robot_hash(&self) -> Option<[u8; 16]> {
        self.robot_hash
    }

    /// The mirror's map hash equals the robot's (as of the last applied delta).
    pub fn hash_matches(&self) -> bool {
        self.hash_matches
    }

    /// A snapshot is awaited (after a resync request or a new session).
    pub fn awaiting_snapshot(&self) -> bool {
        self.awaiting_snapshot
    }

    /// Deltas applied since the mirror was made (snapshots included).
    pub fn deltas_applied(&self) -> u64 {
        self.deltas_applied
    }

    /// Resyncs requested since the mirror was made.
    pub fn resyncs(&self) -> u64 {
        self.resyncs
    }

    /// The highest delta sequence number seen in this session.
    pub fn last_delta_seq(&self) -> u64 {
        self.last_delta_seq
    }

    /// Applies a delta, in order; a gap, a decode error or a hash mismatch asks for a snapshot
    /// and drops incremental deltas until it comes.
    pub fn on_delta(&mut self, d: &MapDelta) -> DeltaOutcome {
        self.last_delta_seq = self.last_delta_seq.max(d.delta_seq);
        if self.awaiting_snapshot && !d.full {
            return DeltaOutcome::AwaitingSnapshot;
        }
        let resync = |this: &mut Self, reason: ResyncReason, text: String| {
            this.awaiting_snapshot = true;
            this.resyncs += 1;
            DeltaOutcome::Resync { reason, text }
        };
        let hash = match d.content_hash_array() {
            Ok(h) => h,
            Err(e) => return resync(self, ResyncReason::DecodeError, e.to_string()),
        };
        let delta = match gta_proto::map::Delta::from_bytes(d.payload.clone()) {
            Ok(x) => x,
            Err(e) => return resync(self, ResyncReason::DecodeError, e.to_string()),
        };
        if delta.version != d.version || delta.full != d.full || delta.content_hash != hash {
            return resync(
                self,
                ResyncReason::DecodeError,
                "the MapDelta's fields disagree with its payload".into(),
            );
        }
        match self.map.apply(&delta) {
            Ok(_) => {}
            Err(e @ (DeltaError::Gap { .. } | DeltaError::BaseBehind { .. })) => {
                return resync(self, ResyncReason::VersionGap, e.to_string());
            }
            Err(e) => return resync(self, ResyncReason::DecodeError, e.to_string()),
        }
        self.deltas_applied += 1;
        self.robot_hash = Some(hash);
        self.hash_matches = self.map.content_hash() == hash;
        if d.full {
            self.awaiting_snapshot = false;
        }
        if !self.hash_matches {
            return resync(
                self,
                ResyncReason::HashMismatch,
                format!(
                    "the mirror's content hash at version {} differs from the robot's",
                    self.map.version()
                ),
            );
        }
        DeltaOutcome::Applied {
            version: self.map.version(),
            hash_matches: true,
        }
    }

    /// Stores a keyframe (the oldest goes when full).
    pub fn on_keyframe(&mut self, kf: Keyframe) {
        let position_m = kf
            .world_from_camera
            .as_ref()
            .and_then(|p| p.translation_m.as_ref())
            .map_or([f64::NAN; 3], |t| [t.x, t.y, t.z]);
        push_bounded(
            &mut self.keyframes,
            self.limits.keyframes,
            StoredKeyframe {
                position_m,
                keyframe: kf,
            },
        );
    }

    /// Stores the latest state in the pose history.
    pub fn on_state(&mut self, s: State) {
        push_bounded(&mut self.poses, self.limits.poses, s);
    }

    /// Replaces the topological graph.
    pub fn on_topo(&mut self, g: TopoGraph) {
        self.topo = Some(g);
    }

    /// Stores an alert.
    pub fn on_alert(&mut self, a: Alert) {
        push_bounded(&mut self.alerts, self.limits.alerts, a);
    }

    /// Stores a command acknowledgement.
    pub fn on_ack(&mut self, a: CommandAck) {
        push_bounded(&mut self.acks, self.limits.acks, a);
    }

    /// The keyframes kept, oldest first.
    pub fn keyframes(&self) -> impl ExactSizeIterator<Item = &StoredKeyframe> {
        self.keyframes.iter()
    }

    /// Keyframes whose camera lies within `radius_m` of `(x, y)` in the horizontal plane,
    /// nearest first.
    pub fn keyframes_near(&self, x: f64, y: f64, radius_m: f64) -> Vec<&StoredKeyframe> {
        let mut near: Vec<(f64, &StoredKeyframe)> = self
            .keyframes
            .iter()
            .map(|k| ((k.position_m[0] - x).hypot(k.position_m[1] - y), k))
            .filter(|(d, _)| *d <= radius_m)
            .collect();
        near.sort_by(|a, b| a.0.total_cmp(&b.0));
        near.into_iter().map(|(_, k)| k).collect()
    }

    /// The latest state.
    pub fn state(&self) -> Option<&State> {
        self.poses.back()
    }

    /// The pose history (states), oldest first.
    pub fn states(&self) -> impl ExactSizeIterator<Item = &State> {
        self.poses.iter()
    }

    /// The latest topological graph.
    pub fn topo(&self) -> Option<&TopoGraph> {
        self.topo.as_ref()
    }

    /// Alerts kept, oldest first.
    pub fn alerts(&self) -> impl ExactSizeIterator<Item = &Alert> {
        self.alerts.iter()
    }

    /// Command acknowledgements kept, oldest first.
    pub fn acks(&self) -> impl ExactSizeIterator<Item = &CommandAck> {
        self.acks.iter()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gta_proto::map::BlockKey;
    use gta_proto::wire;

    fn hello() -> Hello {
        Hello {
            robot_id: "r".into(),
            map_params: Some(wire::MapParams {
                voxel_size_m: 0.05,
                truncation_m: 0.15,
                block_side_voxels: 8,
            }),
            ..Default::default()
        }
    }

    fn msg(d: &gta_proto::map::Delta, seq: u64) -> MapDelta {
        d.clone().into_wire(seq)
    }

    fn robot_map() -> VoxelMap {
        let mut map = VoxelMap::new(MapParams::new(0.05, 0.15).expect("params"));
        let mut e = map.edit();
        let slot = e.allocate(BlockKey::new(1, 2, 3)).expect("alloc");
        e.block_mut(slot).expect("block").weight[0] = 2.0;
        map
    }

    #[test]
    fn waits_for_a_snapshot_then_refuses_corrupt_fields_and_payloads() {
        let map = robot_map();
        let mut m = Mirror::new(&hello(), MirrorLimits::default()).expect("mirror");
        assert_eq!(
            m.on_delta(&msg(&map.delta_since(0).expect("delta"), 1)),
            DeltaOutcome::AwaitingSnapshot
        );
        let mut bad = msg(&map.snapshot().expect("snap"), 2);
        bad.content_hash[0] ^= 1;
        assert!(matches!(
            m.on_delta(&bad),
            DeltaOutcome::Resync {
                reason: ResyncReason::DecodeError,
                ..
            }
        ));
        let mut bad = msg(&map.snapshot().expect("snap"), 3);
        bad.payload.truncate(bad.payload.len() / 2);
        assert!(matches!(
            m.on_delta(&bad),
            DeltaOutcome::Resync {
                reason: ResyncReason::DecodeError,
                ..
            }
        ));
        assert_eq!(m.resyncs(), 2);
        assert_eq!(
            m.on_delta(&msg(&map.snapshot().expect("snap"), 4)),
            DeltaOutcome::Applied {
                version: 1,
                hash_matches: true
            }
        );
        assert_eq!(m.map().content_hash(), map.content_hash());
    }

    #[test]
    fn a_hello_without_usable_map_params_is_refused() {
        let mut h = hello();
        h.map_params = None;
        assert!(Mirror::new(&h, MirrorLimits::default()).is_err());
        let mut h = hello();
        if let Some(p) = h.map_params.as_mut() {
            p.block_side_voxels = 16;
        }
        let err = Mirror::new(&h, MirrorLimits::default()).unwrap_err();
        assert!(err.to_string().contains("block_side_voxels"), "{err}");
    }

    #[test]
    fn stores_are_bounded_and_keyframes_found_by_place() {
        let limits = MirrorLimits {
            keyframes: 2,
            poses: 2,
            alerts: 1,
            acks: 1,
        };
        let mut m = Mirror::new(&hello(), limits).expect("mirror");
        for (id, x) in [(1, 0.0), (2, 5.0), (3, 10.0)] {
            m.on_keyframe(Keyframe {
                keyframe_id: id,
                world_from_camera: Some(wire::Pose::from_isometry(
                    &nalgebra::Isometry3::translation(x, 0.0, 1.0),
                )),
                ..Default::default()
            });
            m.on_alert(Alert::default());
            m.on_state(State::default());
        }
        let ids: Vec<u64> = m.keyframes().map(|k| k.keyframe.keyframe_id).collect();
        assert_eq!(ids, [2, 3]);
        assert_eq!(m.alerts().len(), 1);
        assert_eq!(m.states().len(), 2);
        let near: Vec<u64> = m
            .keyframes_near(9.0, 0.0, 4.5)
            .iter()
            .map(|k| k.keyframe.keyframe_id)
            .collect();
        assert_eq!(near, [3, 2]);
    }
}
