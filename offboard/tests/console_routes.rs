//! The web console's routes on the operator server, over real HTTP/1.1 on 127.0.0.1 with the
//! link over real TLS and the test's robot stand-in (`common`): `/` serves the page and its
//! assets without a token, and the live stream `/api/robots/{id}/events` needs the operator
//! token (header or `?token=`), answers 404 for an unknown robot, and pushes the robot's state
//! JSON and heartbeats as Server-Sent Events.

mod common;

use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use common::{Log, hello, robot_stand_in, server, wait_connected};
use gta_offboard::config::{EpisodeSection, OracleSection, StepSection};
use gta_offboard::episode::{BrainSource, EpisodeManager, EpisodeSettings};
use gta_offboard::link::SystemClock;
use gta_offboard::operator;
use gta_offboard::synth::{Room, default_params};
use serde_json::Value;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

const TOKEN: &str = "console-test-token/+=7c";

/// Sends a GET and reads until `done` holds for what came so far (or the server closes);
/// `(status line and headers, body bytes so far)`.
async fn get_until(
    addr: SocketAddr,
    path: &str,
    token: Option<&str>,
    done: impl Fn(&str) -> bool,
) -> (String, String) {
    let mut s = tokio::net::TcpStream::connect(addr).await.expect("connect");
    let mut req = format!("GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n");
    if let Some(t) = token {
        req += "Authorization: Bearer ";
        req += t;
        req += "\r\n";
    }
    req += "\r\n";
    s.write_all(req.as_bytes()).await.expect("write");
    let mut out = Vec::new();
    let mut buf = [0u8; 8192];
    let read = tokio::time::timeout(Duration::from_secs(20), async {
        loop {
            let n = s.read(&mut buf).await.expect("read");
            if n == 0 {
                return;
            }
            out.extend_from_slice(&buf[..n]);
            if done(&String::from_utf8_lossy(&out)) {
                return;
            }
        }
    })
    .await;
    let text = String::from_utf8_lossy(&out).to_string();
    assert!(read.is_ok(), "GET {path}: not done in 20 s; got {text}");
    let (head, body) = text.split_once("\r\n\r\n").expect("headers end");
    (head.to_ascii_lowercase(), body.to_owned())
}

fn closed(_: &str) -> bool {
    false
}

fn status(head: &str) -> u16 {
    head.split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .expect("status")
}

/// The JSON of the first `event: NAME` in an event-stream body (chunk framing included).
fn first_event(body: &str, name: &str) -> Option<Value> {
    let at = body.find(&format!("event: {name}\n"))?;
    let rest = &body[at..];
    let data = rest.lines().find_map(|l| l.strip_prefix("data: "))?;
    serde_json::from_str(data).ok()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_console_is_served_and_its_live_stream_needs_the_token() {
    let s = server().await;
    let hub = s.link.hub.clone();
    let manager = EpisodeManager::new(
        hub.clone(),
        Arc::new(SystemClock::new()),
        EpisodeSettings {
            step: StepSection::default(),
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

    // The page and its assets need no token (the page asks for it).
    let (head, body) = get_until(a, "/", None, closed).await;
    assert_eq!(status(&head), 200, "{head}");
    assert!(head.contains("content-type: text/html"), "{head}");
    assert!(body.contains("id=\"login-form\"") && body.contains("/console.js"));
    let (head, body) = get_until(a, "/console.js", None, closed).await;
    assert_eq!(status(&head), 200, "{head}");
    assert!(head.contains("content-type: text/javascript"), "{head}");
    assert!(body.contains("EventSource"));
    let (head, _) = get_until(a, "/console.css", None, closed).await;
    assert!(head.contains("content-type: text/css"), "{head}");
    // The API itself still wants the token.
    let (head, _) = get_until(a, "/api/robots", None, closed).await;
    assert_eq!(status(&head), 401, "{head}");

    // The stream: no token, a wrong one in the query or the header → 401 JSON, not echoed.
    let (head, body) = get_until(a, "/api/robots/r1/events", None, closed).await;
    assert_eq!(status(&head), 401, "{head}");
    assert!(body.contains("token"), "{body}");
    let (head, body) = get_until(a, "/api/robots/r1/events?token=wrong", None, closed).await;
    assert_eq!(status(&head), 401, "{head}");
    assert!(
        head.contains("application/json") && !body.contains("wrong"),
        "{body}"
    );
    let (head, _) = get_until(a, "/api/robots/r1/events", Some("wrong"), closed).await;
    assert_eq!(status(&head), 401, "{head}");
    // A prefix of the right token is wrong too.
    let (head, _) = get_until(a, "/api/robots/r1/events?token=console", None, closed).await;
    assert_eq!(status(&head), 401, "{head}");
    // The right token (percent-encoded in the query) for a robot never seen: 404.
    let q = "/api/robots/r1/events?token=console-test-token%2F%2B%3D7c";
    let (head, body) = get_until(a, q, None, closed).await;
    assert_eq!(status(&head), 404, "{head} {body}");

    // The robot stand-in connects: the stream sends its state, then heartbeats.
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
    let (head, body) = get_until(a, q, None, |b| {
        first_event(b, "state").is_some() && first_event(b, "heartbeat").is_some()
    })
    .await;
    assert_eq!(status(&head), 200, "{head}");
    assert!(head.contains("content-type: text/event-stream"), "{head}");
    let state = first_event(&body, "state").expect("a state event");
    assert_eq!(state["robot_id"], "r1", "{state}");
    assert_eq!(state["link"]["connected"], true, "{state}");
    assert!(state["map"].is_object(), "{state}");
    assert!(first_event(&body, "heartbeat").expect("heartbeat")["seq"].is_u64());
    // The map arrives: a later state event shows all its blocks.
    let (_, body) = get_until(a, "/api/robots/r1/events", Some(TOKEN), |b| {
        b.contains(&format!("\"blocks\":{blocks}"))
    })
    .await;
    assert!(body.contains("event: state"), "{body}");

    robot.abort();
    op.shutdown().await.expect("shutdown");
}
