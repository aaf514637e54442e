//! The test's robot stand-in and server setup, shared by the server's integration tests.
//!
//! The **robot stand-in** is a task on tonic's own client over the real TLS link: it sends a
//! Hello, a snapshot of a synthetic map (`offboard::synth`) after the server's Resync, four
//! keyframes when asked to scan, and "executes" each `GoTo` by moving its reported pose to the
//! target and reporting the action succeeded; every command is acknowledged. (The real robot
//! closes this loop in issue 6.)

#![allow(dead_code)] // each test binary uses part of it

use std::sync::{Arc, Mutex};
use std::time::Duration;

use gta_offboard::link::{self, ServerConfig, ServerCredentials, TokenStore};
use gta_offboard::render::camera_looking_along;
use gta_proto::map::VoxelMap;
use gta_proto::wire::link_client::LinkClient;
use gta_proto::wire::{
    self, ActionStatus, CameraIntrinsics, CommandAck, Hello, Keyframe, Pose, State, Uplink,
    VehicleKind, downlink, uplink,
};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::{Certificate, ClientTlsConfig, Endpoint};

const JPEG: &[u8] = include_bytes!("../fixtures/split_32x16.jpg");

pub fn intrinsics() -> CameraIntrinsics {
    CameraIntrinsics {
        width_px: 32,
        height_px: 16,
        fx_px: 20.0,
        fy_px: 20.0,
        cx_px: 15.5,
        cy_px: 7.5,
        depth_scale_m: 0.001,
    }
}

pub fn hello(robot: &str, token: &str) -> Hello {
    Hello {
        robot_id: robot.into(),
        vehicle_kind: VehicleKind::Rover.into(),
        protocol_version: 1,
        auth_token: token.into(),
        intrinsics: Some(intrinsics()),
        map_params: Some(wire::MapParams {
            voxel_size_m: 0.05,
            truncation_m: 0.15,
            block_side_voxels: 8,
        }),
    }
}

/// What the robot stand-in received.
#[derive(Debug, Default)]
pub struct Log {
    pub commands: Vec<downlink::Body>,
}

/// The test's robot stand-in: answers the server's commands on a real session.
pub async fn robot_stand_in(
    addr: std::net::SocketAddr,
    cert_pem: String,
    hello: Hello,
    map: VoxelMap,
    start: [f64; 3],
    log: Arc<Mutex<Log>>,
) {
    robot_stand_in_scripted(addr, cert_pem, hello, map, start, log, Script::default()).await;
}

/// What a scripted [`robot_stand_in_scripted`] does besides answering.
#[derive(Default)]
pub struct Script {
    /// Its link drops on its `n`-th `GoTo` (1-based): it acks the command, closes the session
    /// without executing it (a robot holds when its link drops), waits 300 ms and dials in
    /// again with a new session, reporting the action `HELD`; a `Resume` then carries the held
    /// move out (as the real robot does).
    pub cut_at_goto: Option<usize>,
    /// After its first `GoTo` it reports this map's version at once but sends the map itself
    /// (as a full delta) only after the delay: an uplink behind its map.
    pub late_map: Option<(VoxelMap, Duration)>,
}

/// [`robot_stand_in`] following `script`.
pub async fn robot_stand_in_scripted(
    addr: std::net::SocketAddr,
    cert_pem: String,
    hello: Hello,
    map: VoxelMap,
    start: [f64; 3],
    log: Arc<Mutex<Log>>,
    script: Script,
) {
    let Script {
        cut_at_goto,
        mut late_map,
    } = script;
    let mut map = map;
    let mut map_version = map.snapshot().expect("snapshot").version;
    let mut delta_seq = 1u64;
    let mut pose = start;
    let mut yaw = 0.0f64;
    let mut action: Option<(u64, ActionStatus)> = None;
    let mut keyframe_id = 0u64;
    let mut gotos = 0usize;
    let mut held: Option<wire::GoTo> = None;
    let state =
        |pose: [f64; 3], yaw: f64, action: Option<(u64, ActionStatus)>, map_version: u64| {
            let iso = Isometry3::from_parts(
                Translation3::new(pose[0], pose[1], pose[2]),
                UnitQuaternion::from_euler_angles(0.0, 0.0, yaw),
            );
            uplink::Body::State(State {
                world_from_body: Some(Pose::from_isometry(&iso)),
                action_command_id: action.map(|a| a.0),
                action_status: action.map_or(ActionStatus::None, |a| a.1).into(),
                map_version,
                ..Default::default()
            })
        };
    'sessions: loop {
        let tls = ClientTlsConfig::new()
            .ca_certificate(Certificate::from_pem(&cert_pem))
            .domain_name("localhost");
        let channel = Endpoint::from_shared(format!("https://{addr}"))
            .expect("uri")
            .tls_config(tls)
            .expect("tls")
            .connect()
            .await
            .expect("TLS connect");
        let mut client = LinkClient::new(channel);
        let (tx, rx) = mpsc::channel::<Uplink>(64);
        let mut seq = 0u64;
        let mut send = {
            let tx = tx.clone();
            move |body: uplink::Body| {
                seq += 1;
                let tx = tx.clone();
                async move {
                    let _ = tx
                        .send(Uplink {
                            msg_seq: seq,
                            stamp: None,
                            body: Some(body),
                        })
                        .await;
                }
            }
        };
        send(uplink::Body::Hello(hello.clone())).await;
        let mut down = client
            .session(ReceiverStream::new(rx))
            .await
            .expect("session accepted")
            .into_inner();
        while let Ok(Some(msg)) = down.message().await {
            let Some(body) = msg.body else { continue };
            if !matches!(
                body,
                downlink::Body::MapAck(_) | downlink::Body::Welcome(_) | downlink::Body::Resync(_)
            ) {
                log.lock().expect("log").commands.push(body.clone());
            }
            match &body {
                downlink::Body::Resync(_) => {
                    let d = map.snapshot().expect("snapshot");
                    send(uplink::Body::MapDelta(d.into_wire(delta_seq))).await;
                    send(state(pose, yaw, action, map_version)).await;
                }
                downlink::Body::Scan(s) => {
                    send(uplink::Body::CommandAck(CommandAck {
                        command_id: s.command_id,
                        accepted: true,
                        ..Default::default()
                    }))
                    .await;
                    for k in 0..4u32 {
                        keyframe_id += 1;
                        let heading = yaw + f64::from(k) * std::f64::consts::FRAC_PI_2;
                        let cam =
                            camera_looking_along(Point3::new(pose[0], pose[1], 0.5), heading, 0.3);
                        send(uplink::Body::Keyframe(Keyframe {
                            keyframe_id,
                            world_from_camera: Some(Pose::from_isometry(&cam)),
                            intrinsics: Some(intrinsics()),
                            color_jpeg: JPEG.to_vec(),
                            scan_angle_index: Some(k),
                            ..Default::default()
                        }))
                        .await;
                    }
                    action = Some((s.command_id, ActionStatus::Succeeded));
                    send(state(pose, yaw, action, map_version)).await;
                }
                downlink::Body::GoTo(g) => {
                    send(uplink::Body::CommandAck(CommandAck {
                        command_id: g.command_id,
                        accepted: true,
                        ..Default::default()
                    }))
                    .await;
                    gotos += 1;
                    if cut_at_goto == Some(gotos) {
                        action = Some((g.command_id, ActionStatus::Held));
                        held = Some(*g);
                        drop(down);
                        drop(send);
                        drop(tx);
                        tokio::time::sleep(Duration::from_millis(300)).await;
                        continue 'sessions;
                    }
                    let t = g.target_m.expect("GoTo has a target");
                    // "Executes" it: there at once, facing along the move.
                    yaw = (t.y - pose[1]).atan2(t.x - pose[0]);
                    pose = [t.x, t.y, t.z];
                    action = Some((g.command_id, ActionStatus::Succeeded));
                    if let Some((late, delay)) = late_map.take() {
                        let d = late.snapshot().expect("snapshot");
                        map_version = d.version;
                        send(state(pose, yaw, action, map_version)).await;
                        tokio::time::sleep(delay).await;
                        delta_seq += 1;
                        send(uplink::Body::MapDelta(d.into_wire(delta_seq))).await;
                        map = late;
                        continue;
                    }
                    send(state(pose, yaw, action, map_version)).await;
                }
                downlink::Body::Resume(wire::Resume { command_id }) => {
                    send(uplink::Body::CommandAck(CommandAck {
                        command_id: *command_id,
                        accepted: true,
                        ..Default::default()
                    }))
                    .await;
                    if let Some(g) = held.take() {
                        let t = g.target_m.expect("GoTo has a target");
                        yaw = (t.y - pose[1]).atan2(t.x - pose[0]);
                        pose = [t.x, t.y, t.z];
                        action = Some((g.command_id, ActionStatus::Succeeded));
                        send(state(pose, yaw, action, map_version)).await;
                    }
                }
                downlink::Body::Hold(wire::Hold { command_id })
                | downlink::Body::Land(wire::Land { command_id })
                | downlink::Body::Estop(wire::EStop { command_id })
                | downlink::Body::Stop(wire::Stop { command_id }) => {
                    send(uplink::Body::CommandAck(CommandAck {
                        command_id: *command_id,
                        accepted: true,
                        ..Default::default()
                    }))
                    .await;
                }
                _ => {}
            }
        }
        break 'sessions;
    }
}

pub struct Server {
    pub link: link::RunningServer,
    pub creds: ServerCredentials,
    pub token: String,
}

pub async fn server() -> Server {
    server_with(&[]).await.0
}

/// A server accepting `r1` and the robots of `more`; their tokens in order.
pub async fn server_with(more: &[&str]) -> (Server, Vec<String>) {
    let creds = ServerCredentials::generate_localhost().expect("credentials");
    let mut tokens = TokenStore::new();
    let token = tokens.issue("r1").expect("token");
    let others: Vec<String> = more
        .iter()
        .map(|r| tokens.issue(r).expect("token"))
        .collect();
    let server = link::serve(
        "127.0.0.1:0".parse().expect("addr"),
        &creds,
        ServerConfig::new(tokens),
    )
    .await
    .expect("serve");
    (
        Server {
            link: server,
            creds,
            token,
        },
        others,
    )
}

pub async fn wait_connected(hub: &link::Hub) {
    tokio::time::timeout(Duration::from_secs(10), async {
        while !hub.robots().iter().any(|r| r.connected) {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    })
    .await
    .expect("the robot stand-in connected");
}
