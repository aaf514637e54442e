//! The robot's uplink (gta-onboard) against the Link server (gta-offboard) over real TLS on
//! 127.0.0.1 with generated credentials: the map streamed in deltas ends with equal content
//! hashes; keyframes, alerts, acks, graph and state reach the mirror; a `GoTo` reaches the
//! robot's command channel; a wrong token or protocol version is refused; a wrong pinned
//! fingerprint makes the robot refuse the server; the byte budget bounds the uplink; and a
//! server restart is followed by a reconnect and a resync.

use std::sync::{Arc, RwLock};
use std::time::Duration;

use gta_offboard::link::{self, ServerConfig, ServerCredentials, TokenStore};
use gta_onboard::hal::SystemClock;
use gta_onboard::uplink::{self, Budget, SharedMap, UplinkConfig, UplinkError, parse_fingerprint};
use gta_proto::map::{BlockKey, MapParams, VoxelMap};
use gta_proto::wire::{self, CameraIntrinsics, GoTo, Hello, Vec3, VehicleKind, downlink};

const WAIT: Duration = Duration::from_secs(20);

fn hello(robot: &str) -> Hello {
    Hello {
        robot_id: robot.into(),
        vehicle_kind: VehicleKind::Drone.into(),
        protocol_version: wire::PROTOCOL_VERSION,
        auth_token: String::new(),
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

fn shared_map() -> SharedMap {
    Arc::new(RwLock::new(VoxelMap::new(
        MapParams::new(0.05, 0.15).expect("params"),
    )))
}

/// One edit of `n` blocks in row `row`, values from a seeded hash (poorly compressible).
fn grow(map: &SharedMap, row: i32, n: i32, seed: u32) {
    let mut m = map.write().expect("map lock");
    let mut e = m.edit();
    for i in 0..n {
        let slot = e.allocate(BlockKey::new(i, row, 0)).expect("allocate");
        let b = e.block_mut(slot).expect("block");
        for j in 0..b.tsdf.len() {
            let v = (j as u32 ^ seed.wrapping_mul(7919) ^ (i as u32) << 9)
                .wrapping_mul(2_654_435_761)
                >> 24;
            b.tsdf[j] = (v as f32 / 127.5 - 1.0) * 0.15;
            b.weight[j] = 1.0 + (v % 13) as f32;
            b.color[j] = [v as u8, (v * 3) as u8, (v * 7) as u8];
        }
    }
}

fn st_version(m: &link::Mirror) -> u64 {
    m.state().map_or(0, |st| st.map_version)
}

struct Setup {
    creds: ServerCredentials,
    tokens: TokenStore,
    token: String,
}

fn setup() -> Setup {
    let creds = ServerCredentials::generate_localhost().expect("credentials");
    let mut tokens = TokenStore::new();
    let token = tokens.issue("drone1").expect("token");
    Setup {
        creds,
        tokens,
        token,
    }
}

fn config(s: &Setup, addr: std::net::SocketAddr) -> UplinkConfig {
    let mut c = UplinkConfig::new(
        &addr.to_string(),
        parse_fingerprint(&s.creds.fingerprint).expect("fingerprint"),
        s.token.clone(),
        hello("drone1"),
    );
    c.budget = Budget {
        bytes_per_s: 0,
        burst_bytes: 0,
    };
    c.backoff_min = Duration::from_millis(50);
    c.backoff_max = Duration::from_millis(400);
    c
}

/// The Link server on a free loopback port with `s`'s credentials and tokens.
async fn serve(s: &Setup) -> link::RunningServer {
    link::serve(
        "127.0.0.1:0".parse().expect("addr"),
        &s.creds,
        ServerConfig::new(s.tokens.clone()),
    )
    .await
    .expect("serve")
}

/// Waits until the mirror of drone1 has the map's version and hash.
async fn synced(hub: &link::Hub, map: &SharedMap) {
    let (version, hash) = {
        let m = map.read().expect("map lock");
        (m.version(), m.content_hash())
    };
    tokio::time::timeout(WAIT, async {
        loop {
            let got = hub.with_mirror("drone1", |m| (m.version(), m.map().content_hash()));
            if got == Some((version, hash)) {
                return;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    })
    .await
    .unwrap_or_else(|_| panic!("mirror never reached version {version}: {:?}", hub.robots()));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn map_streams_in_deltas_and_a_goto_reaches_the_robot() {
    let s = setup();
    let server = serve(&s).await;
    let map = shared_map();
    let (up, mut commands) = uplink::start(
        config(&s, server.addr),
        map.clone(),
        Arc::new(SystemClock::new()),
    )
    .expect("uplink");
    for k in 0..6 {
        grow(&map, k, 5, k as u32);
        up.map_changed();
        tokio::time::sleep(Duration::from_millis(30)).await;
    }
    synced(&server.hub, &map).await;
    let m = server.hub.mirror_snapshot("drone1").expect("mirror");
    assert!(m.hash_matches());
    assert_eq!(m.map().block_count(), 30);
    let stats = up.stats();
    assert!(stats.deltas_sent >= 2, "{stats:?}");
    assert_eq!(stats.snapshots_sent, 1, "{stats:?}");

    // Keyframes, alerts, acks and the graph reach the mirror.
    up.push_keyframe(wire::Keyframe {
        keyframe_id: 4,
        world_from_camera: Some(wire::Pose::from_isometry(
            &nalgebra::Isometry3::translation(0.5, 0.5, 1.0),
        )),
        color_jpeg: vec![0xff, 0xd8, 0xff, 0xd9],
        ..Default::default()
    });
    up.push_alert(wire::Alert {
        text: "battery low".into(),
        kind: wire::AlertKind::Battery.into(),
        ..Default::default()
    });
    up.push_ack(wire::CommandAck {
        command_id: 9,
        accepted: true,
        ..Default::default()
    });
    up.set_topo(wire::TopoGraph {
        nodes: vec![wire::TopoNode {
            node_id: 1,
            x_m: 0.5,
            y_m: 0.5,
            visit_count: 1,
        }],
        current_node_id: Some(1),
        ..Default::default()
    });
    tokio::time::timeout(WAIT, async {
        loop {
            let all = server.hub.with_mirror("drone1", |m| {
                m.keyframes_near(0.5, 0.5, 0.1).len() == 1
                    && m.alerts().any(|a| a.text == "battery low")
                    && m.acks().any(|a| a.command_id == 9)
                    && m.topo().is_some_and(|g| g.nodes.len() == 1)
            });
            if all == Some(true) {
                return;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    })
    .await
    .expect("keyframe, alert, ack and graph arrive");

    // A State goes up with the link's health filled in by the uplink.
    up.set_state(wire::State {
        map_version: 6,
        ..Default::default()
    });
    let link = tokio::time::timeout(WAIT, async {
        loop {
            let got = server.hub.with_mirror("drone1", |m| {
                m.state().and_then(|st| st.link).map(|l| (st_version(m), l))
            });
            if let Some(Some(x)) = got {
                return x;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    })
    .await
    .expect("the state arrives");
    assert_eq!(link.0, 6);
    assert_eq!(link.1.reconnect_count, 0);
    assert!(
        link.1.uplink_bytes_per_s > 0 || link.1.rtt_ns > 0,
        "{link:?}"
    );

    let goto = GoTo {
        command_id: 1,
        target_m: Some(Vec3 {
            x: 2.0,
            y: -1.0,
            z: 1.2,
        }),
        yaw_rad: Some(0.5),
        speed_mps: 0.8,
    };
    server
        .hub
        .send("drone1", downlink::Body::GoTo(goto))
        .expect("queued");
    let got = tokio::time::timeout(WAIT, async {
        loop {
            if let Ok(c) = commands.try_recv() {
                return c;
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    })
    .await
    .expect("the GoTo arrives");
    assert_eq!(got, downlink::Body::GoTo(goto));

    up.stop().expect("uplink ended cleanly");
    server.shutdown().await.expect("shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_wrong_token_or_version_is_refused_and_a_wrong_fingerprint_refuses_the_server() {
    let s = setup();
    let server = serve(&s).await;

    let mut bad_token = config(&s, server.addr);
    bad_token.token = "0".repeat(64);
    let (up, _c) =
        uplink::start(bad_token, shared_map(), Arc::new(SystemClock::new())).expect("uplink");
    tokio::time::timeout(WAIT, async {
        while !up.is_finished() {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    })
    .await
    .expect("the uplink gives up on a refusal");
    match up.stop() {
        Err(UplinkError::Refused { code, message }) => {
            assert_eq!(code, "Unauthenticated");
            assert!(message.contains("token is not valid"), "{message}");
        }
        other => panic!("expected a refusal, got {other:?}"),
    }

    // Another protocol version: refused, naming both.
    let mut old = config(&s, server.addr);
    old.hello.protocol_version = wire::PROTOCOL_VERSION + 1;
    let (up, _c) = uplink::start(old, shared_map(), Arc::new(SystemClock::new())).expect("uplink");
    tokio::time::timeout(WAIT, async {
        while !up.is_finished() {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    })
    .await
    .expect("the uplink gives up on a refusal");
    match up.stop() {
        Err(UplinkError::Refused { code, message }) => {
            assert_eq!(code, "FailedPrecondition");
            assert!(message.contains("version"), "{message}");
        }
        other => panic!("expected a refusal, got {other:?}"),
    }

    // Pinned to another server's certificate: the robot never opens a session.
    let other = ServerCredentials::generate_localhost().expect("credentials");
    let mut wrong_pin = config(&s, server.addr);
    wrong_pin.fingerprint = parse_fingerprint(&other.fingerprint).expect("fingerprint");
    let (up, _c) =
        uplink::start(wrong_pin, shared_map(), Arc::new(SystemClock::new())).expect("uplink");
    let err = tokio::time::timeout(WAIT, async {
        loop {
            if let Some(e) = up.stats().last_error {
                return e;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    })
    .await
    .expect("a dial error");
    tokio::time::sleep(Duration::from_millis(300)).await;
    let stats = up.stats();
    assert_eq!(stats.sessions, 0, "{stats:?}");
    assert!(server.hub.robots().is_empty());
    assert!(
        err.contains("fingerprint") || err.contains("certificate"),
        "the error names the certificate: {err}"
    );
    up.stop().expect("stopped");
    server.shutdown().await.expect("shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_byte_budget_bounds_the_uplink_and_the_flush_matches() {
    #![allow(
        clippy::disallowed_methods,
        reason = "the test measures the uplink against wall time"
    )]
    const RATE: u64 = 100_000;
    const BURST: u64 = 10_000;
    let s = setup();
    let server = serve(&s).await;
    let map = shared_map();
    let mut c = config(&s, server.addr);
    c.budget = Budget {
        bytes_per_s: RATE,
        burst_bytes: BURST,
    };
    let t0 = std::time::Instant::now();
    let (up, _c) = uplink::start(c, map.clone(), Arc::new(SystemClock::new())).expect("uplink");
    // Grow much faster than the budget: ~40 new blocks (≈ 80 kB of poorly compressible
    // payload) every 100 ms for 1.5 s.
    // Keyframes queued meanwhile (every third a scan view) take turns with the deltas rather
    // than wait for the map to stop changing.
    let keyframe = |id: u64| wire::Keyframe {
        keyframe_id: id,
        world_from_camera: Some(wire::Pose::from_isometry(
            &nalgebra::Isometry3::translation(0.5, 0.5, 1.0),
        )),
        color_jpeg: (0..3000u32)
            .map(|i| (i.wrapping_mul(2_654_435_761) >> 24) as u8)
            .collect(),
        scan_angle_index: id.is_multiple_of(3).then_some((id / 3 % 4) as u32),
        ..Default::default()
    };
    let mut worst = 0.0f64;
    for k in 0..15 {
        if k < 5 {
            up.push_keyframe(keyframe(k as u64 + 1));
        }
        grow(&map, k, 40, 100 + k as u32);
        tokio::time::sleep(Duration::from_millis(100)).await;
        let received = server.hub.robots().first().map_or(0, |r| r.uplink_bytes) as f64;
        let t = t0.elapsed().as_secs_f64();
        let allowed = RATE as f64 * t + BURST as f64 + up.stats().largest_delta_bytes as f64;
        worst = worst.max(received / allowed);
        assert!(
            received <= allowed,
            "{received} bytes after {t:.2} s, budget allows {allowed}"
        );
    }
    let during = up.stats();
    assert!(
        during.deltas_sent < 15,
        "coalesced into fewer deltas than edits: {during:?}"
    );
    let arrived: Vec<(u64, Option<u32>)> = server
        .hub
        .with_mirror("drone1", |m| {
            m.keyframes()
                .map(|k| (k.keyframe.keyframe_id, k.keyframe.scan_angle_index))
                .collect()
        })
        .expect("mirror");
    assert!(
        arrived.iter().any(|&(id, _)| id == 3) && arrived.len() as u64 + 1 >= during.deltas_sent,
        "keyframes while the map outran the budget: {arrived:?}, {during:?}"
    );
    synced(&server.hub, &map).await;
    let stats = up.stats();
    let t = t0.elapsed().as_secs_f64();
    assert!(
        (stats.bytes_sent as f64) <= RATE as f64 * t + (BURST + stats.largest_delta_bytes) as f64,
        "{stats:?} in {t:.2} s"
    );
    assert!(
        server
            .hub
            .mirror_snapshot("drone1")
            .expect("mirror")
            .hash_matches()
    );
    println!(
        "budget {RATE} B/s: {} bytes in {t:.2} s ({:.0} B/s), {} deltas, largest {} B, peak use {:.2} of the bound",
        stats.bytes_sent,
        stats.bytes_sent as f64 / t,
        stats.deltas_sent,
        stats.largest_delta_bytes,
        worst
    );
    up.stop().expect("stopped");
    server.shutdown().await.expect("shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_server_restart_is_followed_by_reconnect_and_resync() {
    let s = setup();
    let server = serve(&s).await;
    let addr = server.addr;
    let map = shared_map();
    let (up, _c) =
        uplink::start(config(&s, addr), map.clone(), Arc::new(SystemClock::new())).expect("uplink");
    grow(&map, 0, 8, 1);
    synced(&server.hub, &map).await;
    tokio::time::timeout(WAIT, server.shutdown())
        .await
        .expect("the server stops with a robot connected")
        .expect("shutdown");

    // The map changes while the server is away.
    grow(&map, 1, 8, 2);
    grow(&map, 2, 8, 3);
    let server = link::serve(addr, &s.creds, ServerConfig::new(s.tokens.clone()))
        .await
        .expect("serve again on the same port");
    synced(&server.hub, &map).await;
    let stats = up.stats();
    assert_eq!(stats.sessions, 2, "{stats:?}");
    assert!(stats.snapshots_sent >= 2, "{stats:?}");
    assert!(
        server
            .hub
            .mirror_snapshot("drone1")
            .expect("mirror")
            .hash_matches()
    );
    up.stop().expect("stopped");
    server.shutdown().await.expect("shutdown");
}

/// A state goes up at most every `state_period` of the robot's clock, but at once when its
/// action's progress changed: the server takes a finished move from the state, and a clock that
/// stands still (a simulator in lockstep while the robot waits for the server) must not hold it
/// back for ever.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_finished_action_goes_up_at_once_even_on_a_clock_that_stands_still() {
    let s = setup();
    let server = serve(&s).await;
    let map = shared_map();
    let frozen = Arc::new(gta_onboard::hal::ManualClock::new(
        wire::Timestamp::from_ns(1_000_000_000),
    ));
    let (up, _commands) =
        uplink::start(config(&s, server.addr), map.clone(), frozen).expect("uplink");
    let state = |version: u64, status: wire::ActionStatus| wire::State {
        map_version: version,
        action_command_id: Some(7),
        action_status: status.into(),
        ..Default::default()
    };
    let mirrored = || {
        server
            .hub
            .with_mirror("drone1", |m| {
                m.state().map(|st| (st.map_version, st.action_status))
            })
            .flatten()
    };
    let until = |want: (u64, wire::ActionStatus)| async move {
        tokio::time::timeout(WAIT, async {
            while mirrored() != Some((want.0, want.1.into())) {
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        })
        .await
        .is_ok()
    };
    up.set_state(state(1, wire::ActionStatus::Running));
    assert!(
        until((1, wire::ActionStatus::Running)).await,
        "the first state is due"
    );
    // The same progress within the period (the clock has not moved): not sent.
    up.set_state(state(2, wire::ActionStatus::Running));
    tokio::time::sleep(Duration::from_millis(600)).await;
    assert_eq!(mirrored(), Some((1, wire::ActionStatus::Running.into())));
    // The action finished: sent at once, the clock still standing.
    up.set_state(state(3, wire::ActionStatus::Succeeded));
    assert!(
        until((3, wire::ActionStatus::Succeeded)).await,
        "the finished action goes up: {:?}",
        mirrored()
    );
    up.stop().expect("uplink ended cleanly");
    server.shutdown().await.expect("shutdown");
}
