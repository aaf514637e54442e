//! The OpenAI-compatible model client against the loopback test server over real HTTP on
//! 127.0.0.1, one test per fault: 429 with `Retry-After`, 500, a reply slower than the
//! timeout, a body cut short, a hang-up, 401; and replies that arrive but are unusable
//! (truncated JSON, out-of-range or missing fields, prose without JSON), which reach the step
//! parser and come back as the error the model is told. In every case the caller gets either a
//! valid parsed answer or an error: nothing unparsed ever becomes a waypoint.

use std::sync::Arc;
use std::time::Duration;

use base64::Engine as _;
use gta_offboard::answer::{self, Action, AnswerError, ViewRef};
use gta_offboard::brain::openai::{OpenAiClient, OpenAiConfig, Preset};
use gta_offboard::brain::{
    Brain, BrainError, ChatRequest, Message, Part, Purpose, ResponseSchema, Role,
};
use gta_offboard::link::SystemClock;
use gta_offboard::raster::Image;
use gta_proto::clock::duration_between;
use gta_tests::openai_server::{OpenAiServer, Reply};

const TOKEN: &str = "sk-test-loopback-0123";

const GOOD: &str = r#"{"reasoning": "The corridor continues ahead.",
    "checklist": [{"done": true, "item": "Leave the bedroom"}, {"done": false, "item": "Find the stairs"}],
    "action": {"kind": "move", "view": "bev", "u": 512, "v": 300}}"#;

fn config(server: &OpenAiServer, preset: Preset) -> OpenAiConfig {
    let mut c = OpenAiConfig::new(preset, "test-vlm");
    c.base_url = Some(server.base_url());
    c.timeout_s = 5.0;
    c.max_retries = 2;
    c.backoff.initial_s = 0.02;
    c.backoff.max_s = 0.1;
    c.backoff.seed = 5;
    c
}

fn client_with_key(config: OpenAiConfig, key: &str) -> OpenAiClient {
    let var = config.effective_api_key_env().to_owned();
    let key = key.to_owned();
    OpenAiClient::with_env(config, Arc::new(SystemClock::new()), &move |n| {
        (n == var).then(|| key.clone())
    })
    .expect("client")
}

fn client(config: OpenAiConfig) -> OpenAiClient {
    client_with_key(config, TOKEN)
}

fn png(color: [u8; 3]) -> Vec<u8> {
    Image::new(32, 24, color).to_png().expect("png")
}

fn step_request() -> ChatRequest {
    ChatRequest {
        robot_id: "sim-drone".into(),
        purpose: Purpose::Step,
        messages: vec![
            Message::text(Role::System, "You guide a robot. Answer in JSON."),
            Message {
                role: Role::User,
                parts: vec![
                    Part::Text("Image 1 is the BEV, image 2 is view 0.".into()),
                    Part::Png {
                        label: "bev".into(),
                        bytes: png([200, 10, 10]).into(),
                    },
                    Part::Png {
                        label: "view 0".into(),
                        bytes: png([10, 200, 10]).into(),
                    },
                    Part::Text("Instruction: go to the stairs.".into()),
                ],
            },
        ],
        schema: Some(ResponseSchema {
            name: "step_answer".into(),
            schema: answer::step_answer_schema(),
        }),
        context: None,
    }
}

async fn server() -> OpenAiServer {
    OpenAiServer::start(Some(TOKEN)).await.expect("server")
}

fn assert_good(text: &str) {
    let a = answer::parse_step_answer(text).expect("a valid answer");
    let Action::Move(m) = a.action else {
        panic!("expected a move, got {:?}", a.action);
    };
    assert_eq!((m.view, m.u, m.v), (ViewRef::Bev, 512.0, 300.0));
}

#[tokio::test]
async fn rate_limit_429_is_retried_after_retry_after() {
    let s = server().await;
    s.push([Reply::Status(429, Some(1)), Reply::Text(GOOD.into())]);
    let c = client(config(&s, Preset::OpenAi));
    let reply = c
        .complete(&step_request())
        .await
        .expect("answer after retry");
    assert_eq!(reply.attempts, 2);
    assert_good(&reply.text);
    let got = s.received();
    assert_eq!(got.len(), 2);
    let waited = duration_between(got[0].at, got[1].at);
    assert!(
        waited >= Duration::from_secs(1),
        "retried after {waited:?}, before Retry-After: 1"
    );
    let t = c.accounting().snapshot();
    assert_eq!((t.requests, t.attempts, t.failed), (1, 2, 0));
    assert!(
        reply.latency >= Duration::from_secs(1),
        "{:?}",
        reply.latency
    );
}

#[tokio::test]
async fn retry_after_longer_than_allowed_ends_the_retries() {
    let s = server().await;
    s.push([Reply::Status(429, Some(3600)), Reply::Text(GOOD.into())]);
    let c = client(config(&s, Preset::OpenAi));
    let err = c
        .complete(&step_request())
        .await
        .expect_err("no hour-long wait");
    let BrainError::Exhausted { attempts, last } = &err else {
        panic!("expected Exhausted, got {err:?}");
    };
    assert_eq!(*attempts, 1);
    assert!(
        last.contains("429") && last.contains("max_retry_after_s"),
        "{err}"
    );
    assert_eq!(s.received().len(), 1);
}

#[tokio::test]
async fn server_error_500_then_success() {
    let s = server().await;
    s.push([Reply::Status(500, None), Reply::Text(GOOD.into())]);
    let c = client(config(&s, Preset::Vllm));
    let reply = c
        .complete(&step_request())
        .await
        .expect("answer after retry");
    assert_eq!(reply.attempts, 2);
    assert_eq!(reply.model, "test-vlm");
    assert!(reply.usage.prompt_tokens > 0 && reply.usage.completion_tokens > 0);
    assert_good(&reply.text);
    let t = c.accounting().snapshot();
    assert_eq!((t.requests, t.attempts), (1, 2));
    assert_eq!(t.prompt_tokens, reply.usage.prompt_tokens);
}

#[tokio::test]
async fn persistent_503_exhausts_the_retries() {
    let s = server().await;
    s.push([
        Reply::Status(503, None),
        Reply::Status(503, None),
        Reply::Status(503, None),
        Reply::Text(GOOD.into()),
    ]);
    let c = client(config(&s, Preset::Vllm));
    let err = c.complete(&step_request()).await.expect_err("three 503s");
    let BrainError::Exhausted { attempts, last } = &err else {
        panic!("expected Exhausted, got {err:?}");
    };
    assert_eq!(*attempts, 3);
    assert!(
        last.contains("503") && last.contains("scripted 503"),
        "{err}"
    );
    assert_eq!(s.script_left(), 1);
    assert_eq!(c.accounting().snapshot().failed, 1);
}

#[tokio::test]
async fn slow_reply_past_the_timeout_is_a_timeout() {
    let s = server().await;
    let slow = Reply::Slow(Duration::from_secs(3), GOOD.into());
    s.push([slow.clone(), slow]);
    let mut cfg = config(&s, Preset::Vllm);
    cfg.timeout_s = 0.3;
    cfg.max_retries = 1;
    let c = client(cfg);
    let err = c.complete(&step_request()).await.expect_err("too slow");
    let BrainError::Timeout { timeout, attempts } = err else {
        panic!("expected Timeout, got {err:?}");
    };
    assert_eq!((timeout, attempts), (Duration::from_millis(300), 2));
    assert!(err_text(timeout, attempts).contains("did not answer within"));
    assert_eq!(s.received().len(), 2);
}

fn err_text(timeout: Duration, attempts: u32) -> String {
    BrainError::Timeout { timeout, attempts }.to_string()
}

#[tokio::test]
async fn slow_then_fast_recovers() {
    let s = server().await;
    s.push([
        Reply::Slow(Duration::from_secs(3), GOOD.into()),
        Reply::Text(GOOD.into()),
    ]);
    let mut cfg = config(&s, Preset::Vllm);
    cfg.timeout_s = 0.3;
    let c = client(cfg);
    let reply = c.complete(&step_request()).await.expect("second attempt");
    assert_eq!(reply.attempts, 2);
    assert_good(&reply.text);
}

#[tokio::test]
async fn body_cut_short_and_hangup_are_retried() {
    let s = server().await;
    s.push([Reply::Truncated, Reply::Hangup, Reply::Text(GOOD.into())]);
    let c = client(config(&s, Preset::Vllm));
    let reply = c.complete(&step_request()).await.expect("third attempt");
    assert_eq!(reply.attempts, 3);
    assert_good(&reply.text);

    s.push([Reply::Truncated, Reply::Truncated, Reply::Truncated]);
    let err = c.complete(&step_request()).await.expect_err("always cut");
    let BrainError::Exhausted { attempts: 3, last } = &err else {
        panic!("expected Exhausted after 3, got {err:?}");
    };
    assert!(last.contains("connection error"), "{err}");
}

#[tokio::test]
async fn unauthorized_401_is_refused_without_retry() {
    let s = server().await;
    s.push([Reply::Text(GOOD.into())]);
    let c = client_with_key(config(&s, Preset::OpenAi), "sk-wrong");
    let err = c.complete(&step_request()).await.expect_err("wrong key");
    let BrainError::Refused(msg) = &err else {
        panic!("expected Refused, got {err:?}");
    };
    assert!(
        msg.contains("401") && msg.contains("Incorrect API key"),
        "{err}"
    );
    let got = s.received();
    assert_eq!(got.len(), 1, "401 must not be retried");
    assert_eq!(got[0].authorization.as_deref(), Some("Bearer sk-wrong"));
    assert!(!err.to_string().contains("sk-wrong"));
    let t = c.accounting().snapshot();
    assert_eq!((t.requests, t.failed, t.attempts), (1, 1, 1));
}

#[tokio::test]
async fn bad_request_400_and_non_completion_are_refused() {
    let s = server().await;
    s.push([
        Reply::Raw(
            400,
            r#"{"error": {"message": "Invalid image URL", "type": "invalid_request_error"}}"#
                .into(),
        ),
        Reply::Raw(200, "<html>proxy login</html>".into()),
    ]);
    let c = client(config(&s, Preset::Vllm));
    let err = c.complete(&step_request()).await.expect_err("400");
    assert!(
        matches!(&err, BrainError::Refused(m) if m.contains("400") && m.contains("Invalid image URL")),
        "{err}"
    );
    let err = c
        .complete(&step_request())
        .await
        .expect_err("not a completion");
    assert!(
        matches!(&err, BrainError::Refused(m) if m.contains("not a chat completion") && m.contains("<html>")),
        "{err}"
    );
    assert_eq!(s.received().len(), 2);
}

/// The reply arrives; the parser rejects it and says why, in words the model is sent back.
async fn parsed(reply_text: &str) -> AnswerError {
    let s = server().await;
    s.push([Reply::Text(reply_text.into())]);
    let c = client(config(&s, Preset::Vllm));
    let reply = c.complete(&step_request()).await.expect("the text arrives");
    assert_eq!(reply.text, reply_text);
    answer::parse_step_answer(&reply.text).expect_err("not a usable answer")
}

#[tokio::test]
async fn truncated_json_reaches_the_parser() {
    let cut = &GOOD[..GOOD.len() - 30];
    let e = parsed(cut).await;
    assert!(matches!(e, AnswerError::Truncated { .. }), "{e:?}");
    assert!(e.feedback().contains("truncated"), "{}", e.feedback());
}

#[tokio::test]
async fn out_of_range_field_is_named() {
    let e = parsed(&GOOD.replace("\"u\": 512", "\"u\": 1500")).await;
    let f = e.feedback();
    assert!(f.contains("action.u") && f.contains("1500"), "{f}");
}

#[tokio::test]
async fn missing_field_is_named() {
    let text = r#"{"reasoning": "ahead", "checklist": [], "action": {"kind": "move", "view": 0, "u": 10}}"#;
    let e = parsed(text).await;
    assert!(matches!(e, AnswerError::MissingField { .. }), "{e:?}");
    assert!(e.feedback().contains("action.v"), "{}", e.feedback());
}

#[tokio::test]
async fn prose_without_json_is_named() {
    let e = parsed("I think the robot should go forward towards the stairs.").await;
    assert!(matches!(e, AnswerError::NotJson { .. }), "{e:?}");
    assert!(e.feedback().contains("no JSON object"), "{}", e.feedback());
}

#[tokio::test]
async fn prose_around_json_still_parses() {
    let s = server().await;
    s.push([Reply::Text(format!(
        "Sure! Here is my answer:\n```json\n{GOOD}\n```"
    ))]);
    let c = client(config(&s, Preset::Ollama));
    let reply = c.complete(&step_request()).await.expect("answer");
    assert_good(&reply.text);
}

#[tokio::test]
async fn thinking_block_is_not_taken_for_the_answer() {
    let s = server().await;
    s.push([Reply::Text(format!(
        "<think>Maybe {{\"u\": 2000}}? No, the stairs are ahead.</think>\n\n{GOOD}"
    ))]);
    let c = client(config(&s, Preset::Vllm));
    let reply = c.complete(&step_request()).await.expect("answer");
    assert!(!reply.text.contains("think"), "{}", reply.text);
    assert_good(&reply.text);
}

fn decode_png_url(url: &str) -> Vec<u8> {
    let b64 = url
        .strip_prefix("data:image/png;base64,")
        .unwrap_or_else(|| panic!("not a PNG data URL: {}", &url[..url.len().min(40)]));
    base64::engine::general_purpose::STANDARD
        .decode(b64)
        .expect("base64")
}

#[tokio::test]
async fn multimodal_request_on_the_wire() {
    for (preset, format) in [
        (Preset::OpenAi, "json_schema"),
        (Preset::Gemini, "json_schema"),
        (Preset::Vllm, "json_schema"),
        (Preset::Ollama, "json_object"),
    ] {
        let s = server().await;
        s.push([Reply::Text(GOOD.into())]);
        let mut cfg = config(&s, preset);
        cfg.temperature = Some(0.0);
        cfg.max_tokens = Some(700);
        let c = client(cfg);
        let reply = c.complete(&step_request()).await.expect("answer");
        assert_good(&reply.text);
        let got = s.received();
        assert_eq!(got.len(), 1);
        let r = &got[0];
        assert_eq!(r.path, "/v1/chat/completions");
        assert_eq!(
            r.authorization.as_deref(),
            Some(&*format!("Bearer {TOKEN}"))
        );
        assert_eq!(r.body["model"], "test-vlm");
        assert_eq!(r.body["temperature"], 0.0);
        let max_field = if preset == Preset::OpenAi {
            "max_completion_tokens"
        } else {
            "max_tokens"
        };
        assert_eq!(r.body[max_field], 700, "{preset:?}");
        assert_eq!(r.body["messages"][0]["role"], "system");
        assert_eq!(r.body["messages"][1]["role"], "user");
        let urls = r.image_urls();
        assert_eq!(urls.len(), 2, "{preset:?}");
        assert_eq!(decode_png_url(&urls[0]), png([200, 10, 10]));
        assert_eq!(decode_png_url(&urls[1]), png([10, 200, 10]));
        assert!(r.text().contains("go to the stairs"));
        let rf = &r.body["response_format"];
        assert_eq!(rf["type"], format, "{preset:?}");
        if format == "json_schema" {
            assert_eq!(rf["json_schema"]["name"], "step_answer");
            assert_eq!(rf["json_schema"]["strict"], true);
            assert_eq!(rf["json_schema"]["schema"], answer::step_answer_schema());
        }
    }
}

#[tokio::test]
async fn no_schema_means_no_response_format() {
    let s = server().await;
    s.push([Reply::Text("{}".into())]);
    let c = client(config(&s, Preset::OpenAi));
    let mut req = step_request();
    req.schema = None;
    c.complete(&req).await.expect("answer");
    let got = s.received();
    assert!(got[0].body.get("response_format").is_none());
}

#[tokio::test]
async fn concurrency_limit_holds() {
    for limit in [1usize, 3] {
        let s = server().await;
        s.set_handler(|_| Reply::Slow(Duration::from_millis(200), GOOD.into()));
        let mut cfg = config(&s, Preset::Vllm);
        cfg.max_concurrency = limit;
        let c = Arc::new(client(cfg));
        let req = Arc::new(step_request());
        let tasks: Vec<_> = (0..4)
            .map(|_| {
                let (c, req) = (Arc::clone(&c), Arc::clone(&req));
                tokio::spawn(async move { c.complete(&req).await.map(|r| r.attempts) })
            })
            .collect();
        for t in tasks {
            assert_eq!(t.await.expect("task").expect("answer"), 1);
        }
        assert_eq!(s.received().len(), 4);
        assert!(
            s.max_in_flight() <= limit,
            "limit {limit}: {} in flight",
            s.max_in_flight()
        );
        if limit > 1 {
            assert!(s.max_in_flight() > 1, "requests never overlapped");
        }
        let t = c.accounting().take();
        assert_eq!((t.requests, t.attempts), (4, 4));
        assert_eq!(c.accounting().snapshot().requests, 0, "take resets");
    }
}

#[tokio::test]
async fn handler_answers_after_the_script() {
    let s = server().await;
    s.push([Reply::Status(500, None)]);
    s.set_handler(|r| {
        // An oracle-like handler: answers from what it was asked.
        let n = r.image_urls().len();
        Reply::Text(format!(
            r#"{{"reasoning": "saw {n} images", "checklist": [], "action": {{"kind": "stop"}}}}"#
        ))
    });
    let c = client(config(&s, Preset::Vllm));
    let reply = c.complete(&step_request()).await.expect("answer");
    let a = answer::parse_step_answer(&reply.text).expect("valid");
    assert_eq!(a.action, Action::Stop);
    assert_eq!(a.reasoning, "saw 2 images");
}

#[tokio::test]
async fn connection_refused_is_exhausted() {
    let s = server().await;
    let mut cfg = config(&s, Preset::Vllm);
    // A port nothing listens on: bound, read and closed again.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("free port")
        .port();
    cfg.base_url = Some(format!("http://127.0.0.1:{port}/v1"));
    cfg.max_retries = 1;
    let c = client(cfg);
    let err = c
        .complete(&step_request())
        .await
        .expect_err("nobody listens");
    let BrainError::Exhausted { attempts: 2, last } = &err else {
        panic!("expected Exhausted after 2, got {err:?}");
    };
    assert!(last.contains("connection error"), "{err}");
    assert!(s.received().is_empty());
}

#[tokio::test]
async fn record_then_replay_gives_the_same_replies() {
    use gta_offboard::brain::record::RecordingBrain;
    use gta_offboard::brain::replay::ReplayBrain;

    let s = server().await;
    let checklist = r#"{"checklist": ["Leave the bedroom", "Find the stairs"]}"#;
    s.push([
        Reply::Text(checklist.into()),
        Reply::Status(500, None),
        Reply::Text(GOOD.into()),
        Reply::Raw(
            400,
            r#"{"error": {"message": "context length exceeded"}}"#.into(),
        ),
    ]);
    let dir = std::env::temp_dir().join(format!("gta-mllm-record-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let path = dir.join("brain.mcap");
    let rec = RecordingBrain::create(
        client(config(&s, Preset::OpenAi)),
        &path,
        Arc::new(SystemClock::new()),
    )
    .expect("recording");
    let mut first = step_request();
    first.purpose = Purpose::Checklist;
    first.schema = Some(ResponseSchema {
        name: "checklist".into(),
        schema: answer::checklist_answer_schema(),
    });
    let requests = [first, step_request(), step_request()];
    let mut live = Vec::new();
    for r in &requests {
        live.push(rec.complete(r).await);
    }
    assert!(live[0].is_ok() && live[1].is_ok());
    assert!(matches!(live[2], Err(BrainError::Refused(_))));
    assert_eq!(rec.inner().accounting().snapshot().attempts, 4);
    rec.finish().expect("finished");
    drop(rec);

    let bytes = std::fs::read(&path).expect("read");
    assert!(
        !bytes.windows(TOKEN.len()).any(|w| w == TOKEN.as_bytes()),
        "the API key must not be recorded"
    );

    let replay = ReplayBrain::open(&path).expect("open").strict(true);
    assert_eq!(replay.exchanges().len(), 3);
    // Two distinct PNGs, each stored once although three requests carried them.
    assert_eq!(replay.images().len(), 2);
    assert_eq!(replay.images()[0].png, png([200, 10, 10]));
    assert_eq!(replay.exchanges()[1].raw["schema_name"], "step_answer");
    for (r, l) in requests.iter().zip(&live) {
        let got = replay.complete(r).await;
        match (l, &got) {
            (Ok(a), Ok(b)) => assert_eq!(a, b),
            (Err(a), Err(b)) => assert_eq!(a.to_string(), b.to_string()),
            _ => panic!("live {l:?}, replayed {got:?}"),
        }
    }
    assert_eq!(
        answer::parse_checklist_answer(&live[0].as_ref().expect("ok").text)
            .expect("checklist")
            .len(),
        2
    );
    assert_eq!(s.received().len(), 4, "the replay never touched the server");
    std::fs::remove_dir_all(&dir).expect("cleanup");
}

#[tokio::test]
async fn https_with_a_private_ca() {
    let (s, ca_pem) = OpenAiServer::start_tls(Some(TOKEN))
        .await
        .expect("tls server");
    assert!(s.base_url().starts_with("https://127.0.0.1:"));
    s.push([Reply::Status(503, None), Reply::Text(GOOD.into())]);
    let dir = std::env::temp_dir().join(format!("gta-mllm-tls-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let ca = dir.join("ca.pem");
    std::fs::write(&ca, &ca_pem).expect("write ca");

    // Without the CA the certificate is refused at once: retrying cannot fix it.
    let c = client(config(&s, Preset::Vllm));
    let err = c
        .complete(&step_request())
        .await
        .expect_err("unknown issuer");
    let BrainError::Refused(msg) = &err else {
        panic!("expected Refused, got {err:?}");
    };
    assert!(msg.contains("TLS") && msg.contains("certificate"), "{err}");
    assert!(s.received().is_empty());

    let mut cfg = config(&s, Preset::Vllm);
    cfg.ca_file = Some(ca.clone());
    let c = client(cfg);
    let reply = c.complete(&step_request()).await.expect("answer over TLS");
    assert_eq!(reply.attempts, 2);
    assert_good(&reply.text);
    let got = s.received();
    assert_eq!(got.len(), 2);
    assert_eq!(got[1].image_urls().len(), 2);
    assert_eq!(
        got[1].authorization.as_deref(),
        Some(&*format!("Bearer {TOKEN}"))
    );

    let mut cfg = config(&s, Preset::Vllm);
    cfg.ca_file = Some(dir.join("missing.pem"));
    let e = OpenAiClient::with_env(cfg, Arc::new(SystemClock::new()), &|_| None)
        .expect_err("no such file");
    assert!(e.to_string().contains("missing.pem"), "{e}");
    std::fs::remove_dir_all(&dir).expect("cleanup");
}
