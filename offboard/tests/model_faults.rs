//! Model faults through a whole episode on the server: the real OpenAI-compatible client
//! (`brain::openai`) against the loopback test server (`tests/src/openai_server.rs`, test code
//! shared with gta-tests by path, not the product), the episode loop over the real TLS link on
//! 127.0.0.1, and the robot stand-in of `common`. One test per fault: 429 with a `Retry-After`
//! longer than allowed, 500, a reply slower than the timeout, truncated JSON, an out-of-range
//! field, a missing field, prose with no JSON. Each shows the episode ending with the error that
//! names the fault, the robot told to hold, and no `GoTo` ever reaching it.

mod common;
#[path = "../../tests/src/openai_server.rs"]
#[allow(dead_code)] // this binary uses part of it
mod openai_server;

use std::sync::{Arc, Mutex};
use std::time::Duration;

use common::{Log, hello, robot_stand_in, server, wait_connected};
use gta_offboard::brain::openai::{OpenAiClient, OpenAiConfig, Preset};
use gta_offboard::config::{EpisodeSection, StepSection};
use gta_offboard::episode::{
    BrainSource, EpisodeManager, EpisodeReport, EpisodeSettings, EpisodeSpec, EpisodeStatus,
};
use gta_offboard::link::SystemClock;
use gta_offboard::synth::{Room, default_params};
use gta_proto::wire::downlink;
use openai_server::{OpenAiServer, Reply};

const KEY: &str = "sk-test-loopback-faults";

const CHECKLIST: &str = r#"{"checklist": ["Walk past the table", "Stop in the far corner"]}"#;

/// A valid step answer, the faults below are made from.
const GOOD: &str = r#"{"reasoning": "The corner is ahead.", "checklist": [{"done": false, "item": "Walk past the table"}], "action": {"kind": "move", "view": "bev", "u": 512, "v": 300}}"#;

/// What the episode ended with, what the robot received, and what the model server was asked.
struct Outcome {
    report: EpisodeReport,
    commands: Vec<downlink::Body>,
    requests: Vec<openai_server::Received>,
}

/// Runs one episode whose checklist is answered and whose every step request gets `fault`.
async fn episode_with(fault: Reply, timeout_s: f64) -> Outcome {
    let model = OpenAiServer::start(Some(KEY)).await.expect("model server");
    model.push([Reply::Text(CHECKLIST.into())]);
    model.set_handler(move |_| fault.clone());
    let mut config = OpenAiConfig::new(Preset::Vllm, "test-vlm");
    config.base_url = Some(model.base_url());
    config.timeout_s = timeout_s;
    config.max_retries = 1;
    config.backoff.initial_s = 0.02;
    config.backoff.max_s = 0.05;
    config.backoff.seed = 3;
    let var = config.effective_api_key_env().to_owned();
    let client = OpenAiClient::with_env(config, Arc::new(SystemClock::new()), &move |n| {
        (n == var).then(|| KEY.to_owned())
    })
    .expect("client");

    let s = server().await;
    let map = Room::with_table().build(default_params()).expect("room");
    let log = Arc::new(Mutex::new(Log::default()));
    let robot = tokio::spawn(robot_stand_in(
        s.link.addr,
        s.creds.cert_pem.clone(),
        hello("r1", &s.token),
        map,
        [2.5, 1.0, 0.0],
        log.clone(),
    ));
    let hub = s.link.hub.clone();
    wait_connected(&hub).await;
    let settings = EpisodeSettings {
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
    };
    let manager = EpisodeManager::new(
        hub.clone(),
        Arc::new(SystemClock::new()),
        settings,
        BrainSource::Shared(Arc::new(client)),
    );
    manager
        .start(
            "r1",
            &EpisodeSpec {
                instruction: "Walk past the table and stop in the far corner.".into(),
                oracle: None,
                sim_control: None,
            },
        )
        .expect("started");
    let report = manager
        .wait_finished("r1", Duration::from_mins(1))
        .await
        .expect("the episode ends");
    // The Hold is sent as the episode ends; give it the time to arrive.
    let held = async {
        while !log
            .lock()
            .expect("log")
            .commands
            .iter()
            .any(|c| matches!(c, downlink::Body::Hold(_)))
        {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    };
    let _ = tokio::time::timeout(Duration::from_secs(5), held).await;
    let commands = log.lock().expect("log").commands.clone();
    let requests = model.received();
    s.link.shutdown().await.expect("shutdown");
    let _ = tokio::time::timeout(Duration::from_secs(5), robot).await;
    Outcome {
        report,
        commands,
        requests,
    }
}

impl Outcome {
    /// The episode failed, the robot was held, and no `GoTo` reached it.
    fn assert_failed_held_without_goto(&self) {
        assert_eq!(
            self.report.status,
            EpisodeStatus::Failed,
            "{:?}",
            self.report.reason
        );
        assert!(
            self.commands
                .iter()
                .any(|c| matches!(c, downlink::Body::Hold(_))),
            "no Hold reached the robot: {:?}",
            self.commands
        );
        assert!(
            !self
                .commands
                .iter()
                .any(|c| matches!(c, downlink::Body::GoTo(_))),
            "a GoTo reached the robot: {:?}",
            self.commands
        );
        assert!(
            self.report.steps.iter().all(|s| s.waypoint_m.is_none()),
            "a step recorded a waypoint"
        );
    }

    fn reason(&self) -> String {
        self.report.reason.clone().unwrap_or_default()
    }

    /// The errors recorded on the step exchanges.
    fn step_errors(&self) -> Vec<String> {
        self.report
            .steps
            .iter()
            .flat_map(|s| s.exchanges.iter().filter_map(|x| x.error.clone()))
            .collect()
    }

    /// A model server that was never answered usably ends the episode after three steps of an
    /// answer and two retries; each retry told the model the error (`feedback`).
    fn assert_told_the_model(&self, feedback: &str) {
        let reason = self.reason();
        assert!(reason.contains("3 steps in a row"), "{reason}");
        assert_eq!(self.report.steps.len(), 3, "{reason}");
        for step in &self.report.steps {
            assert_eq!(step.exchanges.len(), 3, "an answer and 2 retries");
        }
        // The checklist, then 9 step requests; every retry carries the error back.
        assert_eq!(self.requests.len(), 10);
        for retry in [2, 3, 5, 6, 8, 9] {
            let text = self.requests[retry].text();
            assert!(
                text.contains(feedback),
                "request {retry} lacks {feedback:?}:\n{text}"
            );
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_429_asking_for_longer_than_allowed_ends_the_episode_held() {
    let o = episode_with(Reply::Status(429, Some(3600)), 5.0).await;
    o.assert_failed_held_without_goto();
    let reason = o.reason();
    assert!(
        reason.contains("the brain gave no answer") && reason.contains("429"),
        "{reason}"
    );
    // Only the first step's request: a wait of an hour is not waited.
    assert_eq!(o.requests.len(), 2, "{reason}");
    assert_eq!(o.step_errors().len(), 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_persistent_500_ends_the_episode_held() {
    let o = episode_with(Reply::Status(500, None), 5.0).await;
    o.assert_failed_held_without_goto();
    let reason = o.reason();
    assert!(
        reason.contains("the brain gave no answer") && reason.contains("500"),
        "{reason}"
    );
    // The checklist, then the first step's request and its one retry.
    assert_eq!(o.requests.len(), 3, "{reason}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_reply_slower_than_the_timeout_ends_the_episode_held() {
    let o = episode_with(Reply::Slow(Duration::from_secs(3), GOOD.into()), 0.3).await;
    o.assert_failed_held_without_goto();
    let reason = o.reason();
    assert!(
        reason.contains("the brain gave no answer") && reason.contains("did not answer within"),
        "{reason}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn truncated_json_is_sent_back_then_the_robot_is_held() {
    let o = episode_with(Reply::Text(GOOD[..GOOD.len() - 30].into()), 5.0).await;
    o.assert_failed_held_without_goto();
    o.assert_told_the_model("truncated");
    assert!(o.step_errors().iter().all(|e| e.contains("truncated")));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_out_of_range_field_is_named_to_the_model_then_the_robot_is_held() {
    let o = episode_with(Reply::Text(GOOD.replace("\"u\": 512", "\"u\": 1500")), 5.0).await;
    o.assert_failed_held_without_goto();
    o.assert_told_the_model("action.u");
    assert!(o.step_errors().iter().all(|e| e.contains("1500")));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_missing_field_is_named_to_the_model_then_the_robot_is_held() {
    let o = episode_with(Reply::Text(GOOD.replace(", \"v\": 300", "")), 5.0).await;
    o.assert_failed_held_without_goto();
    o.assert_told_the_model("action.v");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn prose_without_json_is_sent_back_then_the_robot_is_held() {
    let o = episode_with(
        Reply::Text("I would walk past the table towards the corner.".into()),
        5.0,
    )
    .await;
    o.assert_failed_held_without_goto();
    o.assert_told_the_model("no JSON object");
}
