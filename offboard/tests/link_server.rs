//! The Link server over real TLS on 127.0.0.1, with generated credentials, driven by a robot
//! scripted by hand on tonic's own client (each message chosen by the test): refusals,
//! Welcome + Resync at session start, `MapAck` flow control, a version gap repaired by a
//! snapshot, several robots with their own mirrors, and commands reaching the right robot.

use std::time::Duration;

use gta_offboard::link::{self, ServerConfig, ServerCredentials, TokenStore};
use gta_proto::map::{BlockKey, MapParams, VoxelMap};
use gta_proto::wire::link_client::LinkClient;
use gta_proto::wire::{
    self, CameraIntrinsics, Downlink, GoTo, Hello, MapDelta, ResyncReason, Uplink, Vec3,
    VehicleKind, downlink, uplink,
};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};

const STEP: Duration = Duration::from_secs(10);

fn params() -> MapParams {
    MapParams::new(0.05, 0.15).expect("params")
}

fn hello(robot: &str, token: &str, version: u32) -> Hello {
    Hello {
        robot_id: robot.into(),
        vehicle_kind: VehicleKind::Rover.into(),
        protocol_version: version,
        auth_token: token.into(),
        intrinsics: Some(CameraIntrinsics {
            width_px: 640,
            height_px: 480,
            fx_px: 500.0,
            fy_px: 500.0,
            cx_px: 320.0,
            cy_px: 240.0,
            depth_scale_m: 0.001,
        }),
        map_params: Some(wire::MapParams {
            voxel_size_m: 0.05,
            truncation_m: 0.15,
            block_side_voxels: 8,
        }),
    }
}

/// One edit: `n` blocks along x starting at `x0`, with values from `seed`.
fn grow(map: &mut VoxelMap, x0: i32, n: i32, seed: u32) {
    let mut e = map.edit();
    for i in 0..n {
        let slot = e.allocate(BlockKey::new(x0 + i, 0, 0)).expect("allocate");
        let b = e.block_mut(slot).expect("block");
        for (j, t) in b.tsdf.iter_mut().enumerate() {
            let v = (j as u32).wrapping_mul(2_654_435_761).wrapping_add(seed) % 255;
            *t = (v as f32 / 127.0 - 1.0) * 0.15;
            b.weight[j] = 1.0 + (v % 7) as f32;
            b.color[j] = [v as u8, (v / 2) as u8, 7];
        }
    }
}

fn to_msg(d: &gta_proto::map::Delta, seq: u64) -> MapDelta {
    d.clone().into_wire(seq)
}

struct Robot {
    tx: mpsc::Sender<Uplink>,
    rx: tonic::Streaming<Downlink>,
    seq: u64,
}

impl Robot {
    async fn send(&mut self, body: uplink::Body) {
        self.seq += 1;
        let msg = Uplink {
            msg_seq: self.seq,
            stamp: None,
            body: Some(body),
        };
        self.tx.send(msg).await.expect("uplink open");
    }

    async fn recv(&mut self) -> downlink::Body {
        tokio::time::timeout(STEP, self.rx.message())
            .await
            .expect("a downlink message in time")
            .expect("stream ok")
            .expect("stream open")
            .body
            .expect("body")
    }
}

async fn channel(addr: std::net::SocketAddr, cert_pem: &str) -> Channel {
    let tls = ClientTlsConfig::new()
        .ca_certificate(Certificate::from_pem(cert_pem))
        .domain_name("localhost");
    Endpoint::from_shared(format!("https://{addr}"))
        .expect("uri")
        .tls_config(tls)
        .expect("tls")
        .connect()
        .await
        .expect("TLS connect")
}

/// Opens a session with `hello`: the robot, or the server's refusal.
async fn open(
    addr: std::net::SocketAddr,
    cert_pem: &str,
    hello: Hello,
) -> Result<Robot, tonic::Status> {
    let mut client = LinkClient::new(channel(addr, cert_pem).await);
    let (tx, rx) = mpsc::channel(16);
    let robot_seq = 1;
    tx.send(Uplink {
        msg_seq: robot_seq,
        stamp: None,
        body: Some(uplink::Body::Hello(hello)),
    })
    .await
    .expect("send hello");
    let resp = client.session(ReceiverStream::new(rx)).await?;
    Ok(Robot {
        tx,
        rx: resp.into_inner(),
        seq: robot_seq,
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn refuses_a_wrong_token_and_a_wrong_version_with_clear_statuses() {
    let creds = ServerCredentials::generate_localhost().expect("credentials");
    let mut tokens = TokenStore::new();
    let t1 = tokens.issue("r1").expect("token");
    let server = link::serve(
        "127.0.0.1:0".parse().expect("addr"),
        &creds,
        ServerConfig::new(tokens),
    )
    .await
    .expect("serve");
    let addr = server.addr;

    let Err(bad) = open(addr, &creds.cert_pem, hello("r1", "not-the-token", 1)).await else {
        panic!("a wrong token was accepted")
    };
    assert_eq!(bad.code(), tonic::Code::Unauthenticated, "{bad:?}");
    assert!(bad.message().contains("token is not valid"), "{bad:?}");
    assert!(
        !bad.message().contains("not-the-token"),
        "the token leaked: {bad:?}"
    );

    let Err(other) = open(addr, &creds.cert_pem, hello("r9", &t1, 1)).await else {
        panic!("r1's token opened r9")
    };
    assert_eq!(other.code(), tonic::Code::Unauthenticated);

    let Err(ver) = open(addr, &creds.cert_pem, hello("r1", &t1, 2)).await else {
        panic!("protocol version 2 was accepted")
    };
    assert_eq!(ver.code(), tonic::Code::FailedPrecondition, "{ver:?}");
    assert!(
        ver.message().contains('1') && ver.message().contains('2'),
        "names both versions: {ver:?}"
    );
    // Nothing was accepted: no robot is known.
    assert!(server.hub.robots().is_empty());

    // The right token and version get in.
    let mut r = open(addr, &creds.cert_pem, hello("r1", &t1, 1))
        .await
        .expect("accepted");
    let downlink::Body::Welcome(w) = r.recv().await else {
        panic!("Welcome first")
    };
    wire::check_welcome(&w).expect("welcome");
    // A second session of the same robot is refused while the first is open.
    let Err(dup) = open(addr, &creds.cert_pem, hello("r1", &t1, 1)).await else {
        panic!("a duplicate session was accepted")
    };
    assert_eq!(dup.code(), tonic::Code::AlreadyExists, "{dup:?}");
    drop(r);
    server.shutdown().await.expect("shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mirror_follows_deltas_and_a_gap_is_repaired_by_a_snapshot() {
    let creds = ServerCredentials::generate_localhost().expect("credentials");
    let mut tokens = TokenStore::new();
    let t1 = tokens.issue("r1").expect("token");
    let t2 = tokens.issue("r2").expect("token");
    let server = link::serve(
        "127.0.0.1:0".parse().expect("addr"),
        &creds,
        ServerConfig::new(tokens),
    )
    .await
    .expect("serve");
    let hub = server.hub.clone();
    let mut events = hub.subscribe();

    let mut r = open(server.addr, &creds.cert_pem, hello("r1", &t1, 1))
        .await
        .expect("accepted");
    assert!(matches!(r.recv().await, downlink::Body::Welcome(w) if w.accepted));
    let downlink::Body::Resync(rs) = r.recv().await else {
        panic!("Resync after Welcome")
    };
    assert_eq!(rs.reason(), ResyncReason::Reconnect);

    // Snapshot, then two deltas, each acknowledged.
    let mut map = VoxelMap::new(params());
    grow(&mut map, 0, 3, 1);
    r.send(uplink::Body::MapDelta(to_msg(
        &map.snapshot().expect("snap"),
        1,
    )))
    .await;
    let downlink::Body::MapAck(a) = r.recv().await else {
        panic!("MapAck")
    };
    assert_eq!((a.acked_delta_seq, a.version), (1, 1));
    let mut sent = map.version();
    for (seq, x0) in [(2, 3), (3, 10)] {
        grow(&mut map, x0, 4, seq as u32);
        r.send(uplink::Body::MapDelta(to_msg(
            &map.delta_since(sent).expect("delta"),
            seq,
        )))
        .await;
        sent = map.version();
        let downlink::Body::MapAck(a) = r.recv().await else {
            panic!("MapAck")
        };
        assert_eq!((a.acked_delta_seq, a.version), (seq, map.version()));
    }
    let m = hub.mirror_snapshot("r1").expect("mirror");
    assert_eq!(m.map().content_hash(), map.content_hash());
    assert!(m.hash_matches());

    // A lost delta: the next one does not apply, the server asks for a snapshot.
    grow(&mut map, 20, 2, 9);
    let lost = map.version();
    grow(&mut map, 30, 2, 10);
    r.send(uplink::Body::MapDelta(to_msg(
        &map.delta_since(lost).expect("delta"),
        4,
    )))
    .await;
    let downlink::Body::Resync(rs) = r.recv().await else {
        panic!("Resync after a gap")
    };
    assert_eq!(rs.reason(), ResyncReason::VersionGap, "{rs:?}");
    assert!(matches!(r.recv().await, downlink::Body::MapAck(a) if a.acked_delta_seq == 4));
    // Incremental deltas are dropped (and acked) until the snapshot.
    assert!(
        hub.with_mirror("r1", link::Mirror::awaiting_snapshot)
            .expect("r1")
    );
    r.send(uplink::Body::MapDelta(to_msg(
        &map.snapshot().expect("snap"),
        5,
    )))
    .await;
    let downlink::Body::MapAck(a) = r.recv().await else {
        panic!("MapAck")
    };
    assert_eq!((a.acked_delta_seq, a.version), (5, map.version()));
    let m = hub.mirror_snapshot("r1").expect("mirror");
    assert_eq!(m.map().content_hash(), map.content_hash());
    assert_eq!(m.version(), map.version());
    assert!(!m.awaiting_snapshot() && m.hash_matches());

    // A second robot has its own mirror; a GoTo reaches only the robot it is for.
    let mut r2 = open(server.addr, &creds.cert_pem, hello("r2", &t2, 1))
        .await
        .expect("accepted");
    assert!(matches!(r2.recv().await, downlink::Body::Welcome(_)));
    assert!(matches!(r2.recv().await, downlink::Body::Resync(_)));
    let goto = GoTo {
        command_id: 7,
        target_m: Some(Vec3 {
            x: 1.0,
            y: 2.0,
            z: 0.0,
        }),
        yaw_rad: None,
        speed_mps: 0.5,
    };
    hub.send("r2", downlink::Body::GoTo(goto)).expect("queued");
    assert_eq!(r2.recv().await, downlink::Body::GoTo(goto));
    assert!(
        hub.send("r3", downlink::Body::Hold(wire::Hold { command_id: 1 }))
            .is_err()
    );
    let robots = hub.robots();
    assert_eq!(robots.len(), 2);
    assert_eq!(robots[0].map_version, map.version());
    assert_eq!(robots[1].map_version, 0);
    assert!(robots.iter().all(|i| i.connected));

    // Keyframes, alerts and acks land in r1's mirror.
    r.send(uplink::Body::CommandAck(wire::CommandAck {
        command_id: 3,
        accepted: true,
        ..Default::default()
    }))
    .await;
    r.send(uplink::Body::Keyframe(wire::Keyframe {
        keyframe_id: 1,
        world_from_camera: Some(wire::Pose::from_isometry(
            &nalgebra::Isometry3::translation(1.0, 1.0, 0.5),
        )),
        ..Default::default()
    }))
    .await;
    let mut saw = (false, false);
    while saw != (true, true) {
        match tokio::time::timeout(STEP, events.recv())
            .await
            .expect("event in time")
        {
            Ok(link::Event::Keyframe { robot_id, .. }) if robot_id == "r1" => saw.0 = true,
            Ok(link::Event::CommandAck { robot_id, ack }) if robot_id == "r1" => {
                assert_eq!(ack.command_id, 3);
                saw.1 = true;
            }
            _ => {}
        }
    }
    let near = hub
        .with_mirror("r1", |m| m.keyframes_near(1.2, 1.0, 0.5).len())
        .expect("r1");
    assert_eq!(near, 1);

    // Closing the stream disconnects r1; commands to it are refused.
    drop(r);
    tokio::time::timeout(STEP, async {
        while hub.robots()[0].connected {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    })
    .await
    .expect("r1 disconnected");
    assert!(
        hub.send("r1", downlink::Body::Hold(wire::Hold { command_id: 2 }))
            .is_err()
    );
    drop(r2);
    server.shutdown().await.expect("shutdown");
}
