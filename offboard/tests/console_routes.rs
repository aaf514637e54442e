//! The web console's routes on the operator server, over real HTTP/1.1 on 127.0.0.1 with the
//! link over real TLS and the test's robot stand-in (`common`): `/` serves the page and its
//! assets without a token, and the live stream `/api/robots/{id}/events` needs the operator
//! token (header or `?token=`), answers 404 for an unknown robot, and pushes the robot's state
//! JSON and heartbeats as Server-Sent Events. The past-episodes API: the history of ended
//! episodes (report, trajectory picture, transcript) and the metrics an evaluator attaches.

mod common;

use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use common::{Log, hello, robot_stand_in, server, wait_connected};
use gta_offboard::brain::{Brain, BrainFuture, ChatRequest};
use gta_offboard::config::{EpisodeSection, OracleSection, StepSection};
use gta_offboard::episode::{
    BrainSource, EpisodeManager, EpisodeSettings, EpisodeSpec, MAX_EPISODES_PER_ROBOT, OracleSpec,
};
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

/// One request with `Connection: close`, read to the end: `(status, lower-case head, body)`.
async fn request(
    addr: SocketAddr,
    method: &str,
    path: &str,
    token: Option<&str>,
    body: &str,
) -> (u16, String, Vec<u8>) {
    let mut s = tokio::net::TcpStream::connect(addr).await.expect("connect");
    let mut req = format!(
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\nContent-Length: {}\r\n",
        body.len()
    );
    if !body.is_empty() {
        req += "Content-Type: application/json\r\n";
    }
    if let Some(t) = token {
        req += "Authorization: Bearer ";
        req += t;
        req += "\r\n";
    }
    req += "\r\n";
    req += body;
    s.write_all(req.as_bytes()).await.expect("write");
    let mut out = Vec::new();
    tokio::time::timeout(Duration::from_secs(30), s.read_to_end(&mut out))
        .await
        .expect("answered in 30 s")
        .expect("read");
    let at = out
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .expect("headers end");
    let head = String::from_utf8_lossy(&out[..at]).to_ascii_lowercase();
    (status(&head), head, out[at + 4..].to_vec())
}

/// A JSON request with the token; `(status, body)`.
async fn call(addr: SocketAddr, method: &str, path: &str, body: &str) -> (u16, Value) {
    let (code, head, bytes) = request(addr, method, path, Some(TOKEN), body).await;
    assert!(head.contains("application/json"), "{method} {path}: {head}");
    (code, serde_json::from_slice(&bytes).expect("JSON"))
}

fn oracle_episode(instruction: &str, path: &[[f64; 3]]) -> String {
    serde_json::json!({
        "instruction": instruction,
        "oracle": {"reference_path": path, "goal": path[path.len() - 1]},
    })
    .to_string()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn past_episodes_keep_their_report_picture_transcript_and_attached_metrics() {
    let s = server().await;
    let hub = s.link.hub.clone();
    let map = Room::with_table().build(default_params()).expect("room");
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
    let manager = EpisodeManager::new(
        hub.clone(),
        Arc::new(SystemClock::new()),
        EpisodeSettings {
            step: StepSection {
                retries: 2,
                ack_timeout_s: 5.0,
                goto_timeout_s: 10.0,
                scan_timeout_s: 10.0,
                ..StepSection::default()
            },
            limits: EpisodeSection {
                max_steps: 12,
                max_time_s: 60.0,
            },
        },
        BrainSource::Oracle(OracleSection::default()),
    );
    let op = operator::serve(
        "127.0.0.1:0".parse().expect("addr"),
        manager.clone(),
        TOKEN,
        Duration::from_secs(5),
    )
    .await
    .expect("operator API");
    let a = op.addr;

    // Two episodes in a row: out to the far corner, then back.
    let out = [
        [1.0, 1.0, 0.0],
        [3.0, 1.0, 0.0],
        [3.0, 3.2, 0.0],
        [4.8, 3.2, 0.0],
    ];
    let back: Vec<[f64; 3]> = out.iter().rev().copied().collect();
    let mut ids = Vec::new();
    for (instruction, path) in [
        ("Walk past the table to the far corner.", &out[..]),
        ("Come back to where you started.", &back[..]),
    ] {
        let (code, started) = call(
            a,
            "POST",
            "/api/robots/r1/episode",
            &oracle_episode(instruction, path),
        )
        .await;
        assert_eq!(code, 200, "{started}");
        let report = manager
            .wait_finished("r1", Duration::from_mins(1))
            .await
            .expect("the episode ends");
        assert_eq!(
            report.episode_id,
            started["episode_id"].as_u64().expect("id")
        );
        assert!(!report.steps.is_empty(), "{report:?}");
        ids.push(report.episode_id);
    }
    let (first, second) = (ids[0], ids[1]);
    assert_ne!(first, second);

    // Both are listed, newest first, with what the server knows of them.
    let (code, list) = call(a, "GET", "/api/episodes", "").await;
    assert_eq!(code, 200, "{list}");
    let eps = list["episodes"].as_array().expect("episodes");
    assert_eq!(eps.len(), 2, "{list}");
    assert_eq!(eps[0]["episode_id"].as_u64(), Some(second), "{list}");
    assert_eq!(eps[1]["episode_id"].as_u64(), Some(first), "{list}");
    assert_eq!(list["dropped"], 0);
    for ep in eps {
        assert_eq!(ep["robot_id"], "r1", "{ep}");
        assert_eq!(ep["status"], "stopped", "{ep}");
        assert!(ep["steps"].as_u64().is_some_and(|n| n >= 1), "{ep}");
        assert!(
            ep["path_length_m"].as_f64().is_some_and(|l| l > 1.0),
            "{ep}"
        );
        assert!(ep["duration_s"].as_f64().is_some_and(|d| d > 0.0), "{ep}");
        assert!(ep["ended_ns"].as_i64() >= ep["started_ns"].as_i64(), "{ep}");
        assert!(ep["tokens"].is_u64() && ep["cost_usd"].is_null(), "{ep}");
        assert!(ep["metrics"].is_null(), "{ep}");
    }
    assert_eq!(
        eps[1]["instruction"],
        "Walk past the table to the far corner."
    );

    // The older one's report is still served, whole.
    let (code, old) = call(a, "GET", &format!("/api/episodes/{first}"), "").await;
    assert_eq!(code, 200, "{old}");
    assert_eq!(old["instruction"], "Walk past the table to the far corner.");
    assert!(old["steps"].as_array().is_some_and(|s| !s.is_empty()));
    assert_eq!(old["path_length_m"], eps[1]["path_length_m"]);
    // The robot's own route shows the latest.
    let (_, latest) = call(a, "GET", "/api/robots/r1/episode", "").await;
    assert_eq!(latest["episode_id"].as_u64(), Some(second));

    // Its trajectory picture, the one rendered when it ended.
    let (code, head, png) = request(
        a,
        "GET",
        &format!("/api/episodes/{first}/trajectory.png"),
        Some(TOKEN),
        "",
    )
    .await;
    assert_eq!(code, 200, "{head}");
    assert!(head.contains("content-type: image/png"), "{head}");
    assert!(head.contains("x-gta-picture: at-end"), "{head}");
    assert!(png.starts_with(b"\x89PNG"));
    let (code, _, _) = request(
        a,
        "GET",
        &format!("/api/episodes/{first}/trajectory.png"),
        None,
        "",
    )
    .await;
    assert_eq!(code, 401);

    // Its transcript: the prompts, the answers, the actions and outcomes; its images went
    // when the next episode began, the latest one's are still linked and served.
    let (code, t) = call(a, "GET", &format!("/api/episodes/{first}/transcript"), "").await;
    assert_eq!(code, 200, "{t}");
    assert_eq!(t["checklist"].as_array().map(Vec::len), Some(1), "{t}");
    assert!(
        t["checklist"][0]["prompt"]
            .as_str()
            .is_some_and(|p| !p.is_empty())
    );
    let steps = t["steps"].as_array().expect("steps");
    assert_eq!(steps.len(), old["steps"].as_array().map_or(0, Vec::len));
    let step1 = &steps[0];
    assert_eq!(step1["outcome"], "reached", "{step1}");
    assert!(
        step1["action"]
            .as_str()
            .is_some_and(|a| a.starts_with("move")),
        "{step1}"
    );
    let x = &step1["exchanges"][0];
    assert!(
        x["prompt"]
            .as_str()
            .is_some_and(|p| p.contains("Walk past the table")),
        "{x}"
    );
    assert!(x["reply"].as_str().is_some_and(|r| !r.is_empty()), "{x}");
    assert_eq!(x["images"][0]["label"], "bev", "{x}");
    assert!(x["images"][0]["url"].is_null(), "{x}");
    assert_eq!(steps.last().expect("a step")["outcome"], "stop");
    let (_, t2) = call(a, "GET", &format!("/api/episodes/{second}/transcript"), "").await;
    let url = t2["steps"][0]["exchanges"][0]["images"][0]["url"]
        .as_str()
        .expect("the latest episode's images are linked")
        .to_owned();
    let (code, head, png) = request(a, "GET", &url, Some(TOKEN), "").await;
    assert_eq!(code, 200, "{url}: {head}");
    assert!(png.starts_with(b"\x89PNG"));
    let (code, _, _) = request(
        a,
        "GET",
        &url.replace(&second.to_string(), &first.to_string()),
        Some(TOKEN),
        "",
    )
    .await;
    assert_eq!(code, 404);

    // An evaluator attaches the older one's metrics: in the list and the report.
    let metrics = r#"{"distance_to_goal": 0.42, "success": 1, "oracle_success": 1,
        "spl": 0.91, "ndtw": 0.8, "path_length": 5.6, "steps_taken": 23}"#;
    let path = format!("/api/episodes/{first}/metrics");
    let (code, entry) = call(a, "PUT", &path, metrics).await;
    assert_eq!(code, 200, "{entry}");
    assert_eq!(entry["episode_id"].as_u64(), Some(first));
    assert_eq!(entry["metrics"]["spl"], 0.91, "{entry}");
    let (_, list) = call(a, "GET", "/api/episodes", "").await;
    assert_eq!(list["episodes"][1]["metrics"]["success"], 1.0, "{list}");
    assert_eq!(
        list["episodes"][1]["metrics"]["steps_taken"], 23.0,
        "{list}"
    );
    assert!(list["episodes"][0]["metrics"].is_null(), "{list}");
    let (_, old) = call(a, "GET", &format!("/api/episodes/{first}"), "").await;
    assert_eq!(old["metrics"]["distance_to_goal"], 0.42, "{old}");

    // Bad metrics are refused, saying what was wrong, and change nothing.
    for (body, code, says) in [
        (r#"{"spl": NaN}"#, 400, "not JSON"),
        (r#"{"spl": Infinity}"#, 400, "NaN and Infinity"),
        (
            r#"{"spl": "high"}"#,
            400,
            r#""spl" is a string, not a number"#,
        ),
        (r#"{"spl": null}"#, 400, r#""spl" is null"#),
        (r#"{"spl": [1]}"#, 400, "an array"),
        ("[0.9]", 400, "must be a JSON object"),
        ("{}", 400, "empty"),
        (r#"{"bad name": 1}"#, 400, "\"bad name\""),
    ] {
        let (got, err) = call(a, "POST", &path, body).await;
        assert_eq!(got, code, "{body}: {err}");
        let text = err["error"].as_str().expect("an error text");
        assert!(text.contains(says), "{body}: {text}");
    }
    let big = format!("{{\"spl\": 0.5, \"pad\": \"{}\"}}", "x".repeat(20_000));
    let (got, err) = call(a, "PUT", &path, &big).await;
    assert_eq!(got, 413, "{err}");
    let (got, err) = call(a, "PUT", "/api/episodes/999/metrics", metrics).await;
    assert_eq!(got, 404, "{err}");
    assert!(
        err["error"].as_str().is_some_and(|e| e.contains("999")),
        "{err}"
    );
    let (got, err) = call(a, "PUT", "/api/episodes/first/metrics", metrics).await;
    assert_eq!(got, 400, "{err}");
    assert!(
        err["error"]
            .as_str()
            .is_some_and(|e| e.contains("\"first\"")),
        "{err}"
    );
    let (got, _, _) = request(a, "PUT", &path, None, metrics).await;
    assert_eq!(got, 401);
    let (got, _, _) = request(a, "PUT", &path, Some("wrong"), r#"{"spl": 0.1}"#).await;
    assert_eq!(got, 401);
    let (_, old) = call(a, "GET", &format!("/api/episodes/{first}"), "").await;
    assert_eq!(old["metrics"]["spl"], 0.91, "{old}");

    // The page has the places the past-episodes view fills.
    let (_, _, page) = request(a, "GET", "/", None, "").await;
    let page = String::from_utf8_lossy(&page);
    for id in [
        "episode-list",
        "episode-metrics",
        "episode-facts",
        "trajectory-picture",
        "transcript",
    ] {
        assert!(
            page.contains(&format!("id=\"{id}\"")),
            "the page has no #{id}"
        );
    }

    robot.abort();
    op.shutdown().await.expect("shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_history_keeps_the_last_episodes_per_robot_and_counts_the_dropped() {
    let s = server().await;
    let hub = s.link.hub.clone();
    let map = Room::with_table().build(default_params()).expect("room");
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
        manager.clone(),
        TOKEN,
        Duration::from_secs(5),
    )
    .await
    .expect("operator API");
    let a = op.addr;
    // Episodes that stop at once (the robot is at the goal), two more than are kept.
    let here = [1.0, 1.0, 0.0];
    let spec = EpisodeSpec {
        instruction: "Stay where you are.".into(),
        oracle: Some(OracleSpec {
            reference_path: vec![here, here],
            goal: here,
        }),
        sim_control: None,
    };
    let mut ids = Vec::new();
    for _ in 0..MAX_EPISODES_PER_ROBOT + 2 {
        ids.push(manager.start("r1", &spec).expect("started").episode_id);
        let r = manager
            .wait_finished("r1", Duration::from_secs(30))
            .await
            .expect("ends");
        assert!(r.status.is_finished(), "{r:?}");
    }
    let (code, list) = call(a, "GET", "/api/episodes", "").await;
    assert_eq!(code, 200, "{list}");
    let listed: Vec<u64> = list["episodes"]
        .as_array()
        .expect("episodes")
        .iter()
        .filter_map(|e| e["episode_id"].as_u64())
        .collect();
    let kept: Vec<u64> = ids[2..].iter().rev().copied().collect();
    assert_eq!(
        listed, kept,
        "the newest {MAX_EPISODES_PER_ROBOT}, newest first"
    );
    assert_eq!(list["dropped"], 2, "{list}");
    assert_eq!(list["kept_per_robot"], MAX_EPISODES_PER_ROBOT);
    let (code, err) = call(a, "GET", &format!("/api/episodes/{}", ids[0]), "").await;
    assert_eq!(code, 404, "{err}");
    assert!(
        err["error"].as_str().is_some_and(|e| e.contains("dropped")),
        "{err}"
    );
    let (code, _) = call(a, "GET", &format!("/api/episodes/{}", ids[2]), "").await;
    assert_eq!(code, 200);

    robot.abort();
    op.shutdown().await.expect("shutdown");
}

/// A brain that never answers: its episode stays on the checklist call.
#[derive(Debug)]
struct SilentBrain;

impl Brain for SilentBrain {
    fn name(&self) -> String {
        "silent (test)".into()
    }

    fn complete<'a>(&'a self, _: &'a ChatRequest) -> BrainFuture<'a> {
        Box::pin(std::future::pending())
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_are_refused_for_an_episode_that_has_not_ended() {
    let s = server().await;
    let hub = s.link.hub.clone();
    let map = Room::with_table().build(default_params()).expect("room");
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
    let manager = EpisodeManager::new(
        hub.clone(),
        Arc::new(SystemClock::new()),
        EpisodeSettings {
            step: StepSection::default(),
            limits: EpisodeSection::default(),
        },
        BrainSource::Shared(Arc::new(SilentBrain)),
    );
    let op = operator::serve(
        "127.0.0.1:0".parse().expect("addr"),
        manager.clone(),
        TOKEN,
        Duration::from_secs(5),
    )
    .await
    .expect("operator API");
    let a = op.addr;
    let (code, ep) = call(
        a,
        "POST",
        "/api/robots/r1/episode",
        r#"{"instruction": "Go to the table."}"#,
    )
    .await;
    assert_eq!(code, 200, "{ep}");
    let id = ep["episode_id"].as_u64().expect("id");
    let (code, err) = call(
        a,
        "PUT",
        &format!("/api/episodes/{id}/metrics"),
        r#"{"spl": 0.5}"#,
    )
    .await;
    assert_eq!(code, 409, "{err}");
    assert!(
        err["error"]
            .as_str()
            .is_some_and(|e| e.contains("not ended")),
        "{err}"
    );
    // While it runs, the list shows it without metrics and its picture is rendered live.
    let (_, list) = call(a, "GET", "/api/episodes", "").await;
    assert_eq!(
        list["episodes"][0]["episode_id"].as_u64(),
        Some(id),
        "{list}"
    );
    assert!(list["episodes"][0]["ended_ns"].is_null(), "{list}");
    assert!(list["episodes"][0]["metrics"].is_null(), "{list}");
    // (once the robot has reported its pose)
    let mut answer = None;
    for _ in 0..100 {
        let got = request(
            a,
            "GET",
            &format!("/api/episodes/{id}/trajectory.png"),
            Some(TOKEN),
            "",
        )
        .await;
        let ok = got.0 == 200;
        answer = Some(got);
        if ok {
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let (code, head, png) = answer.expect("asked");
    assert_eq!(code, 200, "{head} {}", String::from_utf8_lossy(&png));
    assert!(head.contains("x-gta-picture: live"), "{head}");
    assert!(png.starts_with(b"\x89PNG"));

    robot.abort();
    op.shutdown().await.expect("shutdown");
}
