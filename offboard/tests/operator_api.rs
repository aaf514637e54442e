//! The operator HTTP API on 127.0.0.1, over real HTTP/1.1 (a plain TCP client in the test),
//! with the link over real TLS and the test's robot stand-in (`common`): the bearer token is
//! required (401 JSON errors), an unknown robot is 404, the live state JSON, an oracle episode
//! started, read and finished through the API, the BEV PNG, and hold / e-stop answered with the
//! robot's `CommandAck`.

mod common;

use std::sync::{Arc, Mutex};
use std::time::Duration;

use common::{Log, hello, robot_stand_in, server, wait_connected};
use gta_offboard::config::{EpisodeSection, OracleSection, StepSection};
use gta_offboard::episode::{BrainSource, EpisodeManager, EpisodeSettings};
use gta_offboard::link::SystemClock;
use gta_offboard::operator;
use gta_offboard::synth::{Room, default_params};
use gta_proto::wire::downlink;
use serde_json::{Value, json};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

const TOKEN: &str = "operator-test-token-3f9a";

/// One HTTP/1.1 request; `(status, content type, body)`.
async fn http(
    addr: std::net::SocketAddr,
    method: &str,
    path: &str,
    token: Option<&str>,
    body: Option<&Value>,
) -> (u16, String, Vec<u8>) {
    let mut s = tokio::net::TcpStream::connect(addr).await.expect("connect");
    let body = body.map(Value::to_string).unwrap_or_default();
    let mut req = format!(
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\nContent-Length: {}\r\n",
        body.len()
    );
    if let Some(t) = token {
        req += "Authorization: Bearer ";
        req += t;
        req += "\r\n";
    }
    if !body.is_empty() {
        req.push_str("Content-Type: application/json\r\n");
    }
    req.push_str("\r\n");
    req.push_str(&body);
    s.write_all(req.as_bytes()).await.expect("write");
    let mut out = Vec::new();
    tokio::time::timeout(Duration::from_secs(20), s.read_to_end(&mut out))
        .await
        .expect("response in time")
        .expect("read");
    let split = out
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .expect("headers end");
    let head = String::from_utf8_lossy(&out[..split]).to_string();
    let status: u16 = head
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .expect("status");
    let ctype = head
        .lines()
        .find_map(|l| {
            l.to_ascii_lowercase()
                .strip_prefix("content-type:")
                .map(|v| v.trim().to_owned())
        })
        .unwrap_or_default();
    let mut body = out[split + 4..].to_vec();
    if head
        .to_ascii_lowercase()
        .contains("transfer-encoding: chunked")
    {
        body = dechunk(&body);
    }
    (status, ctype, body)
}

fn dechunk(mut b: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    loop {
        let Some(eol) = b.windows(2).position(|w| w == b"\r\n") else {
            return out;
        };
        let n = usize::from_str_radix(std::str::from_utf8(&b[..eol]).expect("size").trim(), 16)
            .expect("hex size");
        if n == 0 {
            return out;
        }
        out.extend_from_slice(&b[eol + 2..eol + 2 + n]);
        b = &b[eol + 2 + n + 2..];
    }
}

async fn json_of(
    addr: std::net::SocketAddr,
    method: &str,
    path: &str,
    token: Option<&str>,
    body: Option<&Value>,
) -> (u16, Value) {
    let (status, ctype, body) = http(addr, method, path, token, body).await;
    assert!(
        ctype.starts_with("application/json"),
        "{method} {path}: {ctype}"
    );
    (status, serde_json::from_slice(&body).expect("JSON body"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_operator_api_guards_reports_and_drives_an_episode() {
    let s = server().await;
    let hub = s.link.hub.clone();
    let manager = EpisodeManager::new(
        hub.clone(),
        Arc::new(SystemClock::new()),
        EpisodeSettings {
            step: StepSection {
                goto_timeout_s: 10.0,
                scan_timeout_s: 10.0,
                ..StepSection::default()
            },
            limits: EpisodeSection::default(),
        },
        BrainSource::Oracle(OracleSection::default()),
    );
    let op = operator::serve(
        "127.0.0.1:0".parse().expect("addr"),
        manager,
        TOKEN,
        Duration::from_secs(5),
    )
    .await
    .expect("operator API");
    let a = op.addr;

    // No token, a wrong token: 401 with a JSON error that does not echo the token.
    let (st, v) = json_of(a, "GET", "/api/robots", None, None).await;
    assert_eq!(st, 401, "{v}");
    assert!(
        v["error"].as_str().is_some_and(|e| e.contains("token")),
        "{v}"
    );
    let (st, v) = json_of(a, "GET", "/api/robots", Some("wrong"), None).await;
    assert_eq!(st, 401, "{v}");
    assert!(!v.to_string().contains("wrong"), "{v}");
    let (st, v) = json_of(a, "GET", "/api/robots/r1/state", Some("x"), None).await;
    assert_eq!(
        st, 401,
        "a wrong token is refused before the robot is looked up: {v}"
    );
    // No robots yet; an unknown robot is 404.
    let (st, v) = json_of(a, "GET", "/api/robots", Some(TOKEN), None).await;
    assert_eq!((st, v.clone()), (200, json!({"robots": []})), "{v}");
    let (st, v) = json_of(a, "GET", "/api/robots/nobody/state", Some(TOKEN), None).await;
    assert_eq!(st, 404, "{v}");
    assert!(
        v["error"].as_str().is_some_and(|e| e.contains("nobody")),
        "{v}"
    );

    // The robot stand-in connects and sends its map and pose.
    let map = Room::with_table().build(default_params()).expect("room");
    let blocks = map.block_count();
    let log = Arc::new(Mutex::new(Log::default()));
    let robot = tokio::spawn(robot_stand_in(
        s.link.addr,
        s.creds.cert_pem.clone(),
        hello("r1", &s.token),
        map,
        [1.0, 1.0, 0.0],
        log.clone(),
    ));
    wait_connected(&hub).await;
    let state = tokio::time::timeout(Duration::from_secs(10), async {
        loop {
            let (st, v) = json_of(a, "GET", "/api/robots/r1/state", Some(TOKEN), None).await;
            assert_eq!(st, 200, "{v}");
            if v["map"]["hash_matches"] == json!(true) && !v["pose"].is_null() {
                return v;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    })
    .await
    .expect("the state shows the robot's map and pose");
    assert_eq!(state["robot_id"], "r1");
    assert_eq!(state["vehicle_kind"], "rover");
    assert_eq!(state["link"]["connected"], true);
    assert_eq!(state["map"]["blocks"], json!(blocks));
    assert!((state["pose"]["x_m"].as_f64().expect("x") - 1.0).abs() < 1e-9);
    assert!(state["episode"].is_null());
    let (st, v) = json_of(a, "GET", "/api/robots", Some(TOKEN), None).await;
    assert_eq!(st, 200);
    assert_eq!(v["robots"][0]["robot_id"], "r1");
    assert_eq!(v["robots"][0]["connected"], true);
    let (st, v) = json_of(a, "GET", "/api/robots/r1/episode", Some(TOKEN), None).await;
    assert_eq!(st, 404, "no episode yet: {v}");

    // The oracle brain needs the privileged block; a bad body is 400.
    let (st, v) = json_of(
        a,
        "POST",
        "/api/robots/r1/episode",
        Some(TOKEN),
        Some(&json!({"instruction": "go"})),
    )
    .await;
    assert_eq!(st, 400, "{v}");
    assert!(
        v["error"].as_str().is_some_and(|e| e.contains("oracle")),
        "{v}"
    );
    let (st, _) = json_of(
        a,
        "POST",
        "/api/robots/r1/episode",
        Some(TOKEN),
        Some(&json!({"instructions": "typo"})),
    )
    .await;
    assert_eq!(st, 400);
    let goal = [4.8, 1.0, 0.0];
    let (st, v) = json_of(
        a,
        "POST",
        "/api/robots/r1/episode",
        Some(TOKEN),
        Some(&json!({
            "instruction": "Go along the wall to the far end.",
            "oracle": {"reference_path": [[1.0, 1.0, 0.0], goal], "goal": goal},
        })),
    )
    .await;
    assert_eq!(st, 200, "{v}");
    assert_eq!(v["status"], "starting");
    assert_eq!(v["brain"], "oracle (privileged)");
    let done = tokio::time::timeout(Duration::from_mins(1), async {
        loop {
            let (st, v) = json_of(a, "GET", "/api/robots/r1/episode", Some(TOKEN), None).await;
            assert_eq!(st, 200, "{v}");
            if v["status"] != "starting" && v["status"] != "running" {
                return v;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    })
    .await
    .expect("the episode ends");
    assert_eq!(done["status"], "stopped", "{}", done["reason"]);
    let steps = done["steps"].as_array().expect("steps");
    assert!(steps.len() >= 2, "{steps:?}");
    assert_eq!(steps[0]["outcome"], "reached");
    assert!(
        steps[0]["exchanges"][0]["prompt"]
            .as_str()
            .is_some_and(|p| p.contains("Go along the wall"))
    );
    assert!(
        done["trajectory_m"]
            .as_array()
            .is_some_and(|t| t.len() >= 2)
    );
    // Controls on an ended episode are refused.
    let (st, _) = json_of(a, "POST", "/api/robots/r1/episode/pause", Some(TOKEN), None).await;
    assert_eq!(st, 409);
    let (st, v) = json_of(a, "GET", "/api/robots/r1/state", Some(TOKEN), None).await;
    assert_eq!(st, 200);
    assert_eq!(v["episode"]["status"], "stopped");
    assert_eq!(v["episode"]["last_outcome"], "stop");

    let (st, ctype, png) = http(a, "GET", "/api/robots/r1/bev.png", Some(TOKEN), None).await;
    assert_eq!(st, 200);
    assert_eq!(ctype, "image/png");
    assert!(png.starts_with(b"\x89PNG"));

    // Every step's images stay available for the transcript, by their labels.
    let labels: Vec<String> = steps[0]["exchanges"][0]["images"]
        .as_array()
        .expect("labels")
        .iter()
        .map(|l| l.as_str().expect("label").replace(' ', "_"))
        .collect();
    assert_eq!(labels, ["bev", "view_0", "view_1", "view_2", "view_3"]);
    for l in &labels {
        let (st, ctype, png) = http(
            a,
            "GET",
            &format!("/api/robots/r1/episode/steps/1/{l}.png"),
            Some(TOKEN),
            None,
        )
        .await;
        assert_eq!((st, ctype.as_str()), (200, "image/png"), "{l}");
        assert!(png.starts_with(b"\x89PNG"));
    }
    let (st, _) = json_of(
        a,
        "GET",
        "/api/robots/r1/episode/steps/99/bev.png",
        Some(TOKEN),
        None,
    )
    .await;
    assert_eq!(st, 404);

    // Hold and e-stop go down as commands and come back with the robot's ack.
    let (st, v) = json_of(a, "POST", "/api/robots/r1/hold", Some(TOKEN), None).await;
    assert_eq!(st, 200, "{v}");
    assert_eq!(v["ack"]["accepted"], true);
    let (st, v) = json_of(a, "POST", "/api/robots/r1/estop", Some(TOKEN), None).await;
    assert_eq!(st, 200, "{v}");
    let estop_id = v["command_id"].as_u64().expect("id");
    assert!(
        log.lock()
            .expect("log")
            .commands
            .iter()
            .any(|c| matches!(c, downlink::Body::Estop(e) if e.command_id == estop_id))
    );
    let (st, _) = json_of(a, "POST", "/api/robots/r1/fly", Some(TOKEN), None).await;
    assert_eq!(st, 404);

    op.shutdown().await.expect("operator shutdown");
    s.link.shutdown().await.expect("shutdown");
    let _ = tokio::time::timeout(Duration::from_secs(5), robot).await;
}
