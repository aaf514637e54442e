//! Golden bytes of the canonical message set (DESIGN §8): one `Uplink` per body kind and one
//! `Downlink` per body kind, with fixed field values, stored under `proto/golden/v1/` as
//! `<uplink|downlink>_<kind>.bin`.
//!
//! - The canonical set must encode to exactly the stored bytes, and the stored bytes must decode
//!   to exactly the canonical set: a change to `gta.proto` that moves a byte shows up here.
//! - `GTA_UPDATE_GOLDEN=1 cargo test -p gta-proto --test golden` rewrites the files of the current
//!   protocol version instead (see `proto/CHANGES.md` for when that is allowed).

use std::collections::BTreeSet;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use proptest::prelude::*;
use proptest::sample::Index;

use gta_proto::wire::{
    self, AckReason, ActionStatus, AlertKind, AlertSeverity, Battery, CameraIntrinsics, CommandAck,
    CompressedDepth, ControlMode, DepthEncoding, Downlink, EStop, GoTo, Hello, Hold, Keyframe,
    Land, LinkStats, MapAck, MapDelta, MapParams, PROTOCOL_VERSION, Pose, Quat, RefusalReason,
    Resume, Resync, ResyncReason, Scan, State, Stop, Timestamp, TopoEdge, TopoGraph, TopoNode,
    Uplink, Vec3, VehicleKind, VerticalStatus, Welcome, WireError, downlink, uplink,
};

/// The version whose canonical set this file builds. When the protocol version is bumped, this
/// set is frozen as it is (its files stay and must keep decoding) and a new one is added.
const CANONICAL_VERSION: u32 = 1;

const STAMP_NS: i64 = 1_700_000_000_123_456_789;

fn stamp(offset_ns: i64) -> Timestamp {
    Timestamp::from_ns(STAMP_NS + offset_ns)
}

fn is_golden_file(name: &str) -> bool {
    Path::new(name).extension().is_some_and(|ext| ext == "bin")
}

fn intrinsics() -> CameraIntrinsics {
    CameraIntrinsics {
        width_px: 640,
        height_px: 480,
        fx_px: 385.5,
        fy_px: 385.25,
        cx_px: 320.0,
        cy_px: 240.0,
        depth_scale_m: 0.001,
    }
}

fn pose() -> Pose {
    Pose {
        translation_m: Some(Vec3 {
            x: 1.5,
            y: -2.25,
            z: 0.75,
        }),
        // 90 degrees about world z.
        rotation: Some(Quat {
            x: 0.0,
            y: 0.0,
            z: std::f64::consts::FRAC_1_SQRT_2,
            w: std::f64::consts::FRAC_1_SQRT_2,
        }),
    }
}

fn up(msg_seq: u64, body: uplink::Body) -> Uplink {
    Uplink {
        msg_seq,
        stamp: Some(stamp(msg_seq as i64 * 1_000)),
        body: Some(body),
    }
}

fn down(msg_seq: u64, body: downlink::Body) -> Downlink {
    Downlink {
        msg_seq,
        stamp: Some(stamp(500_000 + msg_seq as i64 * 1_000)),
        body: Some(body),
    }
}

/// One `Uplink` per body kind, every field set to a value other than its default.
fn canonical_uplinks() -> Vec<Uplink> {
    use uplink::Body;
    vec![
        up(
            1,
            Body::Hello(Hello {
                robot_id: "drone-01".into(),
                vehicle_kind: VehicleKind::Drone.into(),
                protocol_version: CANONICAL_VERSION,
                auth_token: "golden-token".into(),
                intrinsics: Some(intrinsics()),
                map_params: Some(MapParams {
                    voxel_size_m: 0.05,
                    truncation_m: 0.15,
                    block_side_voxels: 8,
                }),
            }),
        ),
        up(
            2,
            Body::MapDelta(MapDelta {
                delta_seq: 7,
                base_version: 41,
                version: 42,
                block_count: 3,
                // The payload is opaque here (its layout belongs to `gta_proto::map`): a zstd
                // frame magic and some bytes.
                payload: vec![0x28, 0xb5, 0x2f, 0xfd, 0x00, 0x01, 0x02, 0x03, 0xfe, 0xff],
                content_hash: (0x10..0x20).collect(),
                full: true,
            }),
        ),
        up(
            3,
            Body::Keyframe(Keyframe {
                keyframe_id: 12,
                stamp: Some(stamp(-33_000_000)),
                world_from_camera: Some(pose()),
                intrinsics: Some(intrinsics()),
                color_jpeg: vec![0xff, 0xd8, 0xff, 0xe0, 0x00, 0x10, 0xff, 0xd9],
                depth: Some(CompressedDepth {
                    encoding: DepthEncoding::ZstdU16.into(),
                    data: vec![0x28, 0xb5, 0x2f, 0xfd, 0x20, 0x02, 0x11, 0x00],
                }),
                scan_angle_index: Some(2),
            }),
        ),
        up(
            4,
            Body::State(State {
                stamp: Some(stamp(-1_000_000)),
                world_from_body: Some(pose()),
                velocity_mps: Some(Vec3 {
                    x: 0.5,
                    y: -0.125,
                    z: 0.0625,
                }),
                battery: Some(Battery {
                    voltage_v: 15.5,
                    percent: 76.5,
                }),
                mode_text: "OFFBOARD".into(),
                mode: ControlMode::Autonomous.into(),
                armed: true,
                action_command_id: Some(9),
                action_status: ActionStatus::Running.into(),
                map_version: 42,
                integration_rate_hz: 14.5,
                frames_dropped: 3,
                camera_rate_hz: 15.25,
                camera_reconnects: 2,
                link: Some(LinkStats {
                    rtt_ns: 25_000_000,
                    uplink_bytes_per_s: 250_000,
                    downlink_bytes_per_s: 1_200,
                    queued_bytes: 74_000,
                    reconnect_count: 1,
                }),
            }),
        ),
        up(
            5,
            Body::TopoGraph(TopoGraph {
                nodes: vec![
                    TopoNode {
                        node_id: 1,
                        x_m: 0.0,
                        y_m: 0.5,
                        visit_count: 2,
                    },
                    TopoNode {
                        node_id: 2,
                        x_m: -1.25,
                        y_m: 3.0,
                        visit_count: 1,
                    },
                ],
                edges: vec![TopoEdge {
                    from_node_id: 1,
                    to_node_id: 2,
                }],
                current_node_id: Some(2),
                vertical_status: VerticalStatus::Upstairs.into(),
            }),
        ),
        up(
            6,
            Body::Alert(wire::Alert {
                stamp: Some(stamp(-2_000)),
                severity: AlertSeverity::Warn.into(),
                kind: AlertKind::LoopDetected.into(),
                text: "back at node 2 for the 3rd time".into(),
                command_id: Some(9),
            }),
        ),
        up(
            7,
            Body::CommandAck(CommandAck {
                command_id: 10,
                accepted: false,
                reason: AckReason::OutsideGeofence.into(),
                reason_text: "target (40, 0, 1) m is 12 m outside the geofence".into(),
            }),
        ),
    ]
}

/// One `Downlink` per body kind, every field set to a value other than its default.
fn canonical_downlinks() -> Vec<Downlink> {
    use downlink::Body;
    vec![
        down(
            1,
            Body::Welcome(Welcome {
                protocol_version: CANONICAL_VERSION,
                accepted: false,
                refusal: RefusalReason::ProtocolVersion.into(),
                refusal_text: "incompatible protocol version: the peer speaks version 2, this side speaks version 1".into(),
            }),
        ),
        down(
            2,
            Body::GoTo(GoTo {
                command_id: 9,
                target_m: Some(Vec3 {
                    x: 4.0,
                    y: -1.5,
                    z: 1.25,
                }),
                yaw_rad: Some(-std::f64::consts::FRAC_PI_2),
                speed_mps: 0.75,
            }),
        ),
        down(3, Body::Scan(Scan { command_id: 11 })),
        down(4, Body::Hold(Hold { command_id: 12 })),
        down(5, Body::Resume(Resume { command_id: 13 })),
        down(6, Body::Stop(Stop { command_id: 14 })),
        down(7, Body::Land(Land { command_id: 15 })),
        down(8, Body::Estop(EStop { command_id: 16 })),
        down(
            9,
            Body::MapAck(MapAck {
                acked_delta_seq: 7,
                version: 42,
                uplink_budget_bytes_per_s: 500_000,
            }),
        ),
        down(
            10,
            Body::Resync(Resync {
                reason: ResyncReason::HashMismatch.into(),
                text: "mirror hash differs at version 42".into(),
            }),
        ),
    ]
}

/// File stem of an uplink body kind. Exhaustive: a new kind must get a canonical message.
fn uplink_kind(body: &uplink::Body) -> &'static str {
    use uplink::Body;
    match body {
        Body::Hello(_) => "hello",
        Body::MapDelta(_) => "map_delta",
        Body::Keyframe(_) => "keyframe",
        Body::State(_) => "state",
        Body::TopoGraph(_) => "topo_graph",
        Body::Alert(_) => "alert",
        Body::CommandAck(_) => "command_ack",
    }
}

/// File stem of a downlink body kind. Exhaustive: a new kind must get a canonical message.
fn downlink_kind(body: &downlink::Body) -> &'static str {
    use downlink::Body;
    match body {
        Body::Welcome(_) => "welcome",
        Body::GoTo(_) => "go_to",
        Body::Scan(_) => "scan",
        Body::Hold(_) => "hold",
        Body::Resume(_) => "resume",
        Body::Stop(_) => "stop",
        Body::Land(_) => "land",
        Body::Estop(_) => "estop",
        Body::MapAck(_) => "map_ack",
        Body::Resync(_) => "resync",
    }
}

#[derive(Debug, Clone, PartialEq)]
enum Canonical {
    Up(Uplink),
    Down(Downlink),
}

impl Canonical {
    fn file_name(&self) -> String {
        match self {
            Self::Up(m) => format!("uplink_{}.bin", uplink_kind(m.body.as_ref().expect("body"))),
            Self::Down(m) => format!(
                "downlink_{}.bin",
                downlink_kind(m.body.as_ref().expect("body"))
            ),
        }
    }

    fn encode(&self) -> Vec<u8> {
        match self {
            Self::Up(m) => wire::encode(m),
            Self::Down(m) => wire::encode(m),
        }
        .expect("canonical messages encode")
    }

    fn decode_like(&self, bytes: &[u8]) -> Result<Self, WireError> {
        match self {
            Self::Up(_) => wire::decode::<Uplink>(bytes).map(Self::Up),
            Self::Down(_) => wire::decode::<Downlink>(bytes).map(Self::Down),
        }
    }
}

fn canonical_set() -> Vec<Canonical> {
    let set: Vec<Canonical> = canonical_uplinks()
        .into_iter()
        .map(Canonical::Up)
        .chain(canonical_downlinks().into_iter().map(Canonical::Down))
        .collect();
    let names: BTreeSet<String> = set.iter().map(Canonical::file_name).collect();
    assert_eq!(names.len(), set.len(), "two canonical messages of one kind");
    set
}

fn golden_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("golden/v{CANONICAL_VERSION}"))
}

fn update_requested() -> bool {
    std::env::var("GTA_UPDATE_GOLDEN").is_ok_and(|v| v == "1")
}

/// With `GTA_UPDATE_GOLDEN=1`, rewrites the golden files (once, before any test reads them) and
/// removes files that are no longer in the canonical set.
fn update_if_requested() {
    static DONE: OnceLock<()> = OnceLock::new();
    DONE.get_or_init(|| {
        if !update_requested() {
            return;
        }
        assert_eq!(
            CANONICAL_VERSION, PROTOCOL_VERSION,
            "only the current version's golden files may be rewritten; older ones are frozen"
        );
        let dir = golden_dir();
        fs::create_dir_all(&dir).expect("create the golden directory");
        let set = canonical_set();
        let keep: BTreeSet<String> = set.iter().map(Canonical::file_name).collect();
        for entry in fs::read_dir(&dir).expect("list the golden directory") {
            let path = entry.expect("read a directory entry").path();
            let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
            if is_golden_file(name) && !keep.contains(name) {
                fs::remove_file(&path).expect("remove a stale golden file");
            }
        }
        for msg in &set {
            fs::write(dir.join(msg.file_name()), msg.encode()).expect("write a golden file");
        }
        eprintln!("rewrote {} golden files in {}", set.len(), dir.display());
    });
}

fn read_golden(name: &str) -> Vec<u8> {
    let path = golden_dir().join(name);
    fs::read(&path).unwrap_or_else(|err| {
        panic!(
            "cannot read {} ({err}); GTA_UPDATE_GOLDEN=1 writes it",
            path.display()
        )
    })
}

#[test]
fn canonical_set_encodes_to_the_golden_bytes() {
    update_if_requested();
    for msg in canonical_set() {
        let name = msg.file_name();
        let expected = read_golden(&name);
        let actual = msg.encode();
        if actual != expected {
            let first = actual
                .iter()
                .zip(&expected)
                .position(|(a, e)| a != e)
                .unwrap_or(actual.len().min(expected.len()));
            panic!(
                "{name}: encoding changed ({} bytes now, {} golden; first difference at byte \
                 {first}). A wire change: record it in proto/CHANGES.md, bump PROTOCOL_VERSION if \
                 an old peer would misread it, then GTA_UPDATE_GOLDEN=1",
                actual.len(),
                expected.len()
            );
        }
    }
}

#[test]
fn golden_bytes_decode_to_the_canonical_set() {
    update_if_requested();
    let set = canonical_set();
    let mut on_disk: BTreeSet<String> = BTreeSet::new();
    for entry in fs::read_dir(golden_dir()).expect("list the golden directory") {
        let name = entry.expect("read a directory entry").file_name();
        let name = name
            .to_str()
            .expect("golden file names are UTF-8")
            .to_owned();
        if is_golden_file(&name) {
            on_disk.insert(name);
        }
    }
    let expected: BTreeSet<String> = set.iter().map(Canonical::file_name).collect();
    assert_eq!(
        on_disk, expected,
        "golden files and the canonical set differ"
    );

    for msg in set {
        let name = msg.file_name();
        let decoded = msg
            .decode_like(&read_golden(&name))
            .unwrap_or_else(|err| panic!("{name} does not decode: {err}"));
        assert_eq!(decoded, msg, "{name} decodes to another message");
    }
}

#[test]
fn every_truncation_of_a_canonical_message_is_refused() {
    // The body is the last field of an envelope, so a cut anywhere either drops it or cuts a
    // length-delimited field short: never a silently shorter message.
    for msg in canonical_set() {
        let bytes = msg.encode();
        for cut in 0..bytes.len() {
            let result = msg.decode_like(&bytes[..cut]);
            assert!(
                matches!(
                    result,
                    Err(WireError::Malformed { .. } | WireError::MissingBody { .. })
                ),
                "{} cut at {cut} of {}: {result:?}",
                msg.file_name(),
                bytes.len()
            );
        }
    }
}

#[test]
fn canonical_poses_and_hello_pass_validation() {
    for msg in canonical_uplinks() {
        match msg.body.expect("body") {
            uplink::Body::Hello(hello) => {
                assert_eq!(wire::check_hello(&hello), Ok(()));
                assert!(!format!("{hello:?}").contains("golden-token"));
            }
            uplink::Body::Keyframe(kf) => {
                wire::isometry(kf.world_from_camera.as_ref(), "keyframe.world_from_camera")
                    .expect("valid pose");
            }
            uplink::Body::State(state) => {
                wire::isometry(state.world_from_body.as_ref(), "state.world_from_body")
                    .expect("valid pose");
            }
            uplink::Body::MapDelta(delta) => {
                delta.content_hash_array().expect("16-byte hash");
            }
            _ => {}
        }
    }
}

proptest! {
    #[test]
    fn corrupted_canonical_bytes_never_panic_when_decoded(
        which in any::<Index>(),
        edits in proptest::collection::vec((any::<Index>(), any::<u8>()), 1..4),
    ) {
        let set = canonical_set();
        let msg = which.get(&set);
        let mut bytes = msg.encode();
        for (at, byte) in edits {
            let i = at.index(bytes.len());
            bytes[i] = byte;
        }
        // Any outcome but a panic; a decoded message always has a body.
        let has_body = match msg.decode_like(&bytes) {
            Ok(Canonical::Up(m)) => m.body.is_some(),
            Ok(Canonical::Down(m)) => m.body.is_some(),
            Err(_) => true,
        };
        prop_assert!(has_body);
        let _ = wire::decode::<Uplink>(&bytes);
        let _ = wire::decode::<Downlink>(&bytes);
    }
}
