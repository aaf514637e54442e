//! Episodes end to end on the server over the real TLS link on 127.0.0.1: the server's episode
//! loop (checklist, scan, steps, retries, `GoTo`/`Hold`) against the test's **robot stand-in**,
//! a task on tonic's own client that sends a Hello, a snapshot of a synthetic room
//! (`offboard::synth`), keyframes when asked to scan, and "executes" each `GoTo` by moving its
//! reported pose to the target and reporting the action succeeded. (The real robot closes this
//! loop in issue 6.)

mod common;

use std::sync::{Arc, Mutex};
use std::time::Duration;

use common::{Log, Script, hello, robot_stand_in, server, wait_connected};
use gta_offboard::brain::{Brain, BrainFuture, ChatReply, ChatRequest, Part, Purpose, Usage};
use gta_offboard::config::{Counterfactual, EpisodeSection, OracleSection, StepSection};
use gta_offboard::episode::{
    BrainSource, Control, EpisodeManager, EpisodeSettings, EpisodeSpec, EpisodeStatus, OracleSpec,
};
use gta_offboard::link::SystemClock;
use gta_offboard::synth::{Room, closet, default_params};
use gta_proto::wire::downlink;

fn settings(retries: u32) -> EpisodeSettings {
    EpisodeSettings {
        step: StepSection {
            retries,
            ack_timeout_s: 5.0,
            goto_timeout_s: 10.0,
            scan_timeout_s: 10.0,
            ..StepSection::default()
        },
        limits: EpisodeSection {
            max_steps: 12,
            max_time_s: 60.0,
        },
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_oracle_episode_reaches_the_goal_and_stops() {
    let s = server().await;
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
    let hub = s.link.hub.clone();
    wait_connected(&hub).await;
    let manager = EpisodeManager::new(
        hub.clone(),
        Arc::new(SystemClock::new()),
        settings(2),
        BrainSource::Oracle(OracleSection::default()),
    );
    let goal = [4.8, 3.2, 0.0];
    let spec = EpisodeSpec {
        instruction: "Walk past the table and stop in the far corner.".into(),
        oracle: Some(OracleSpec {
            reference_path: vec![[1.0, 1.0, 0.0], [3.0, 1.0, 0.0], [3.0, 3.2, 0.0], goal],
            goal,
        }),
        sim_control: None,
    };
    manager.start("r1", &spec).expect("started");
    // A second start while it runs is refused.
    assert!(manager.start("r1", &spec).is_err());
    let report = manager
        .wait_finished("r1", Duration::from_mins(1))
        .await
        .expect("the episode ends");
    assert_eq!(report.status, EpisodeStatus::Stopped, "{:?}", report.reason);
    assert_eq!(report.brain, "oracle (privileged)");
    assert_eq!(report.cost_usd, None, "the oracle has no price");
    let overhead: Vec<f64> = report.steps.iter().map(|s| s.overhead_ms).collect();
    eprintln!("decision overhead per step (ms, debug-profile test build): {overhead:.1?}");
    assert_eq!(report.checklist_exchanges.len(), 1);
    let last = report.steps.last().expect("steps");
    assert_eq!(last.outcome, "stop");
    assert!(report.steps.len() >= 3, "{} steps", report.steps.len());
    // Every move was validated and reached; the robot ended within 1 m of the goal.
    for st in &report.steps[..report.steps.len() - 1] {
        assert_eq!(st.outcome, "reached", "step {}: {st:?}", st.step);
        assert!(st.waypoint_m.is_some() && st.command_id.is_some());
        assert!(st.exchanges[0].images.first().is_some_and(|l| l == "bev"));
        assert_eq!(st.exchanges[0].images.len(), 5, "bev + 4 ego views");
        assert!(st.overhead_ms > 0.0 && st.brain_ms == 0.0, "{st:?}");
    }
    let end = report.trajectory_m.last().expect("trajectory");
    assert!(
        (end[0] - goal[0]).hypot(end[1] - goal[1]) <= 1.0,
        "ended at {end:?}"
    );
    assert!(
        manager
            .bev_png("r1")
            .is_some_and(|p| p.starts_with(b"\x89PNG"))
    );
    let commands = log.lock().expect("log").commands.clone();
    assert!(
        matches!(commands[0], downlink::Body::Scan(_)),
        "{commands:?}"
    );
    let gotos: Vec<u64> = commands
        .iter()
        .filter_map(|c| match c {
            downlink::Body::GoTo(g) => Some(g.command_id),
            _ => None,
        })
        .collect();
    assert_eq!(gotos.len(), report.steps.len() - 1);
    assert!(gotos.windows(2).all(|w| w[0] < w[1]), "ids increase");
    s.link.shutdown().await.expect("shutdown");
    let _ = tokio::time::timeout(Duration::from_secs(5), robot).await;
}

/// A brain that answers from a script (the test's own, to drive an answer the oracle never
/// gives) and keeps every request it got.
#[derive(Debug, Default)]
struct ScriptedBrain {
    step_answer: String,
    requests: Mutex<Vec<ChatRequest>>,
}

impl Brain for ScriptedBrain {
    fn name(&self) -> String {
        "scripted (test)".into()
    }

    fn complete<'a>(&'a self, request: &'a ChatRequest) -> BrainFuture<'a> {
        Box::pin(async move {
            self.requests
                .lock()
                .expect("requests")
                .push(request.clone());
            let text = if request.purpose == Purpose::Checklist {
                r#"{"checklist": ["Enter the closet"]}"#.to_owned()
            } else {
                let ctx = request.context.expect("a step has its context");
                let [u, v] = ctx.bev.world_to_uv(1.0, 1.0);
                self.step_answer
                    .replace("{u}", &format!("{u:.0}"))
                    .replace("{v}", &format!("{v:.0}"))
            };
            Ok(ChatReply {
                text,
                model: "scripted".into(),
                usage: Usage {
                    prompt_tokens: 1000,
                    completion_tokens: 100,
                },
                latency: Duration::ZERO,
                attempts: 1,
            })
        })
    }

    /// $1 per million prompt tokens, $10 per million completion tokens.
    fn cost_usd(&self, usage: Usage) -> Option<f64> {
        Some((usage.prompt_tokens as f64 + 10.0 * usage.completion_tokens as f64) / 1e6)
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_unreachable_answer_is_retried_with_the_error_then_the_robot_is_held() {
    let s = server().await;
    // A closed closet: its floor is mapped but no path leads in.
    let mut room = Room::with_table();
    room.boxes.extend(closet(0.4, 1.6, 0.1));
    let map = room.build(default_params()).expect("room");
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
    let brain = Arc::new(ScriptedBrain {
        step_answer: r#"{"reasoning": "into the closet", "checklist": [],
            "action": {"kind": "move", "view": "bev", "u": {u}, "v": {v}}}"#
            .into(),
        ..ScriptedBrain::default()
    });
    let manager = EpisodeManager::new(
        hub.clone(),
        Arc::new(SystemClock::new()),
        settings(2),
        BrainSource::Shared(brain.clone()),
    );
    manager
        .start(
            "r1",
            &EpisodeSpec {
                instruction: "Go into the closet.".into(),
                oracle: None,
                sim_control: None,
            },
        )
        .expect("started");
    let report = manager
        .wait_finished("r1", Duration::from_mins(1))
        .await
        .expect("the episode ends");
    assert_eq!(report.status, EpisodeStatus::Failed, "{:?}", report.reason);
    let reason = report.reason.clone().unwrap_or_default();
    assert!(reason.contains("cannot be reached"), "{reason}");
    // Three steps in a row with no usable answer end it; after each of the first two the robot
    // scanned again and the episode went on.
    assert!(reason.contains("3 steps in a row"), "{reason}");
    assert_eq!(report.steps.len(), 3);
    let step = &report.steps[0];
    assert_eq!(step.exchanges.len(), 3, "the first answer and 2 retries");
    assert!(step.waypoint_m.is_none());
    // The retries carried the exact error back to the model.
    let requests = brain.requests.lock().expect("requests").clone();
    let steps: Vec<&ChatRequest> = requests
        .iter()
        .filter(|r| r.purpose == Purpose::Step)
        .collect();
    assert_eq!(steps.len(), 9, "3 steps of an answer and 2 retries");
    // The tokens of every call (checklist + 9) and their cost at the brain's price.
    assert_eq!(report.usage.prompt_tokens, 10 * 1000);
    assert_eq!(report.usage.completion_tokens, 10 * 100);
    let cost = report.cost_usd.expect("a priced brain has a cost");
    assert!((cost - 0.02).abs() < 1e-12, "{cost}");
    let last = steps[2];
    assert_eq!(last.messages.len(), 5, "prompt, (answer, error) x 2");
    let Part::Text(feedback) = &last.messages[4].parts[0] else {
        panic!("feedback text")
    };
    assert!(feedback.contains("cannot be reached"), "{feedback}");
    // No GoTo was ever sent; the robot was held after the retries.
    let wait_hold = async {
        loop {
            let held = log
                .lock()
                .expect("log")
                .commands
                .iter()
                .any(|c| matches!(c, downlink::Body::Hold(_)));
            if held {
                break;
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    };
    tokio::time::timeout(Duration::from_secs(5), wait_hold)
        .await
        .expect("a Hold reached the robot");
    let commands = log.lock().expect("log").commands.clone();
    let scans = commands
        .iter()
        .filter(|c| matches!(c, downlink::Body::Scan(_)))
        .count();
    assert_eq!(
        scans, 3,
        "the first scan and one after each of the first two failed steps"
    );
    assert!(
        !commands
            .iter()
            .any(|c| matches!(c, downlink::Body::GoTo(_))),
        "{commands:?}"
    );
    s.link.shutdown().await.expect("shutdown");
    let _ = tokio::time::timeout(Duration::from_secs(5), robot).await;
}

fn oracle_spec(goal: [f64; 3]) -> EpisodeSpec {
    EpisodeSpec {
        instruction: "Walk past the table and stop in the far corner.".into(),
        oracle: Some(OracleSpec {
            reference_path: vec![[1.0, 1.0, 0.0], [3.0, 1.0, 0.0], [3.0, 3.2, 0.0], goal],
            goal,
        }),
        sim_control: None,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_counterfactual_oracle_episode_proposes_rolls_out_and_reaches_the_goal() {
    let s = server().await;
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
    let hub = s.link.hub.clone();
    wait_connected(&hub).await;
    let mut settings = settings(2);
    settings.step.counterfactual = Counterfactual::TextImages;
    settings.step.k = 3;
    let manager = EpisodeManager::new(
        hub.clone(),
        Arc::new(SystemClock::new()),
        settings,
        BrainSource::Oracle(OracleSection::default()),
    );
    manager
        .start("r1", &oracle_spec([4.8, 3.2, 0.0]))
        .expect("started");
    let report = manager
        .wait_finished("r1", Duration::from_mins(1))
        .await
        .expect("the episode ends");
    assert_eq!(report.status, EpisodeStatus::Stopped, "{:?}", report.reason);
    let moves = &report.steps[..report.steps.len() - 1];
    assert!(!moves.is_empty());
    for st in moves {
        assert_eq!(st.outcome, "reached", "{st:?}");
        let purposes: Vec<Purpose> = st.exchanges.iter().map(|x| x.purpose).collect();
        assert_eq!(
            purposes,
            [Purpose::Propose, Purpose::Rollouts],
            "step {}",
            st.step
        );
        // The second turn reports the rollout and shows the imagined view at its end.
        let second = &st.exchanges[1];
        assert!(second.prompt.contains("Candidate 1"), "{}", second.prompt);
        assert_eq!(second.images, ["imagined 1"]);
    }
    s.link.shutdown().await.expect("shutdown");
    let _ = tokio::time::timeout(Duration::from_secs(5), robot).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pause_holds_resume_continues_and_stop_aborts() {
    let s = server().await;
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
    let hub = s.link.hub.clone();
    wait_connected(&hub).await;
    let manager = EpisodeManager::new(
        hub.clone(),
        Arc::new(SystemClock::new()),
        settings(2),
        BrainSource::Oracle(OracleSection::default()),
    );
    let count = |pred: fn(&downlink::Body) -> bool| {
        log.lock()
            .expect("log")
            .commands
            .iter()
            .filter(|c| pred(c))
            .count()
    };
    manager
        .start("r1", &oracle_spec([4.8, 3.2, 0.0]))
        .expect("started");
    manager.control("r1", Control::Pause).expect("pause");
    tokio::time::timeout(Duration::from_secs(10), async {
        while manager.report("r1").expect("report").status != EpisodeStatus::Paused {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    })
    .await
    .expect("paused");
    let steps = manager.report("r1").expect("report").step;
    tokio::time::sleep(Duration::from_millis(300)).await;
    let paused = manager.report("r1").expect("report");
    assert_eq!(paused.status, EpisodeStatus::Paused);
    assert_eq!(paused.step, steps, "no step while paused");
    assert!(count(|c| matches!(c, downlink::Body::Hold(_))) >= 1);
    manager.control("r1", Control::Run).expect("resume");
    let report = manager
        .wait_finished("r1", Duration::from_mins(1))
        .await
        .expect("the episode ends");
    assert_eq!(report.status, EpisodeStatus::Stopped, "{:?}", report.reason);
    assert_eq!(count(|c| matches!(c, downlink::Body::Resume(_))), 1);
    assert!(
        manager.control("r1", Control::Pause).is_err(),
        "it has ended"
    );

    // A new episode (the robot is at the goal; aim elsewhere), stopped at once.
    let holds = count(|c| matches!(c, downlink::Body::Hold(_)));
    manager
        .start("r1", &oracle_spec([1.0, 1.0, 0.0]))
        .expect("a second episode");
    manager.control("r1", Control::Stop).expect("stop");
    let report = manager
        .wait_finished("r1", Duration::from_secs(10))
        .await
        .expect("the episode ends");
    assert_eq!(report.status, EpisodeStatus::Aborted, "{:?}", report.reason);
    assert_eq!(report.episode_id, 2);
    tokio::time::timeout(Duration::from_secs(5), async {
        while count(|c| matches!(c, downlink::Body::Hold(_))) <= holds {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    })
    .await
    .expect("the stop held the robot");
    s.link.shutdown().await.expect("shutdown");
    let _ = tokio::time::timeout(Duration::from_secs(5), robot).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_link_cut_mid_move_is_waited_out_and_the_episode_still_succeeds() {
    let s = server().await;
    let map = Room::with_table().build(default_params()).expect("room");
    let log = Arc::new(Mutex::new(Log::default()));
    let robot = tokio::spawn(common::robot_stand_in_scripted(
        s.link.addr,
        s.creds.cert_pem.clone(),
        hello("r1", &s.token),
        map,
        [1.0, 1.0, 0.0],
        log.clone(),
        Script {
            cut_at_goto: Some(2),
            ..Script::default()
        },
    ));
    let hub = s.link.hub.clone();
    wait_connected(&hub).await;
    let manager = EpisodeManager::new(
        hub.clone(),
        Arc::new(SystemClock::new()),
        settings(2),
        BrainSource::Oracle(OracleSection::default()),
    );
    manager
        .start("r1", &oracle_spec([4.8, 3.2, 0.0]))
        .expect("started");
    let report = manager
        .wait_finished("r1", Duration::from_mins(1))
        .await
        .expect("the episode ends");
    assert_eq!(report.status, EpisodeStatus::Stopped, "{:?}", report.reason);
    // The second move was cut: the robot held it, the server resumed it after the robot was
    // back and synced, and it was reached; no step was lost to the outage.
    let cut = &report.steps[1];
    assert_eq!(cut.outcome, "reached", "{cut:?}");
    let commands = log.lock().expect("log").commands.clone();
    let cut_goto = commands
        .iter()
        .enumerate()
        .filter(|(_, c)| matches!(c, downlink::Body::GoTo(_)))
        .nth(1)
        .map(|(i, _)| i)
        .expect("a second GoTo");
    let after = commands.get(cut_goto + 1);
    assert!(
        matches!(after, Some(downlink::Body::Resume(_))),
        "the command after the cut move: {after:?}"
    );
    if let Some(next) = report.steps.get(2) {
        assert!(
            !next.exchanges[0].prompt.contains("previous action failed"),
            "{}",
            next.exchanges[0].prompt
        );
    }
    let m = hub.mirror_snapshot("r1").expect("mirror");
    assert!(
        m.hash_matches() && m.resyncs() == 0,
        "resynced by the new session's snapshot"
    );
    s.link.shutdown().await.expect("shutdown");
    let _ = tokio::time::timeout(Duration::from_secs(5), robot).await;
}

/// The robot's map after a move is ahead of its mirror (the uplink has not sent it yet): the
/// next step waits for the map the robot reports before it decides.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_step_decides_on_the_map_the_robot_has_not_on_an_older_mirror() {
    let s = server().await;
    let map = Room::with_table().build(default_params()).expect("room");
    let mut late = Room {
        unobserved_xy: None,
        ..Room::with_table()
    }
    .build(default_params())
    .expect("room");
    while late.version() <= map.version() {
        let _ = late.edit();
    }
    let (first_version, late_version) = (map.version(), late.version());
    let log = Arc::new(Mutex::new(Log::default()));
    let robot = tokio::spawn(common::robot_stand_in_scripted(
        s.link.addr,
        s.creds.cert_pem.clone(),
        hello("r1", &s.token),
        map,
        [1.0, 1.0, 0.0],
        log.clone(),
        Script {
            late_map: Some((late, Duration::from_millis(1500))),
            ..Script::default()
        },
    ));
    let hub = s.link.hub.clone();
    wait_connected(&hub).await;
    let manager = EpisodeManager::new(
        hub.clone(),
        Arc::new(SystemClock::new()),
        settings(2),
        BrainSource::Oracle(OracleSection::default()),
    );
    manager
        .start("r1", &oracle_spec([4.8, 3.2, 0.0]))
        .expect("started");
    let report = manager
        .wait_finished("r1", Duration::from_mins(1))
        .await
        .expect("the episode ends");
    assert_eq!(report.status, EpisodeStatus::Stopped, "{:?}", report.reason);
    assert_eq!(report.steps[0].map_version, first_version);
    assert_eq!(
        report.steps[1].map_version, late_version,
        "step 2 decided on map v{} while the robot had v{late_version}",
        report.steps[1].map_version
    );
    s.link.shutdown().await.expect("shutdown");
    let _ = tokio::time::timeout(Duration::from_secs(5), robot).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_robots_run_their_own_episodes_at_once() {
    let (s, tokens) = common::server_with(&["r2"]).await;
    let map = Room::with_table().build(default_params()).expect("room");
    let logs = [
        Arc::new(Mutex::new(Log::default())),
        Arc::new(Mutex::new(Log::default())),
    ];
    let r1 = tokio::spawn(robot_stand_in(
        s.link.addr,
        s.creds.cert_pem.clone(),
        hello("r1", &s.token),
        map.clone(),
        [1.0, 1.0, 0.0],
        logs[0].clone(),
    ));
    let r2 = tokio::spawn(robot_stand_in(
        s.link.addr,
        s.creds.cert_pem.clone(),
        hello("r2", &tokens[0]),
        map,
        [1.0, 3.2, 0.0],
        logs[1].clone(),
    ));
    let hub = s.link.hub.clone();
    tokio::time::timeout(Duration::from_secs(10), async {
        while hub.robots().iter().filter(|r| r.connected).count() < 2 {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    })
    .await
    .expect("both connected");
    let manager = EpisodeManager::new(
        hub.clone(),
        Arc::new(SystemClock::new()),
        settings(2),
        BrainSource::Oracle(OracleSection::default()),
    );
    let goals = [[4.8, 1.0, 0.0], [4.8, 3.2, 0.0]];
    for (robot, (start, goal)) in ["r1", "r2"]
        .iter()
        .zip([[1.0, 1.0, 0.0], [1.0, 3.2, 0.0]].iter().zip(goals))
    {
        manager
            .start(
                robot,
                &EpisodeSpec {
                    instruction: "Go to the far end of the room.".into(),
                    oracle: Some(OracleSpec {
                        reference_path: vec![*start, goal],
                        goal,
                    }),
                    sim_control: None,
                },
            )
            .expect("started");
    }
    for (i, robot) in ["r1", "r2"].iter().enumerate() {
        let report = manager
            .wait_finished(robot, Duration::from_mins(1))
            .await
            .expect("the episode ends");
        assert_eq!(
            report.status,
            EpisodeStatus::Stopped,
            "{robot}: {:?}",
            report.reason
        );
        assert_eq!(report.robot_id, *robot);
        // Every GoTo this robot got kept it on its own side of the table.
        let commands = logs[i].lock().expect("log").commands.clone();
        let ys: Vec<f64> = commands
            .iter()
            .filter_map(|c| match c {
                downlink::Body::GoTo(g) => g.target_m.map(|t| t.y),
                _ => None,
            })
            .collect();
        assert!(!ys.is_empty());
        assert!(
            ys.iter().all(|y| (y - goals[i][1]).abs() < 0.6),
            "{robot}: {ys:?}"
        );
        let end = report.trajectory_m.last().expect("trajectory");
        assert!(
            (end[0] - goals[i][0]).hypot(end[1] - goals[i][1]) <= 1.0,
            "{robot}: {end:?}"
        );
    }
    s.link.shutdown().await.expect("shutdown");
    let _ = tokio::time::timeout(Duration::from_secs(5), r1).await;
    let _ = tokio::time::timeout(Duration::from_secs(5), r2).await;
}

/// One oracle per robot behind one brain (what a shared model is to several robots).
#[derive(Debug)]
struct PerRobotOracle(std::collections::HashMap<String, gta_offboard::brain::oracle::OracleBrain>);

impl Brain for PerRobotOracle {
    fn name(&self) -> String {
        "per-robot oracle".into()
    }

    fn complete<'a>(&'a self, request: &'a ChatRequest) -> BrainFuture<'a> {
        match self.0.get(&request.robot_id) {
            Some(b) => b.complete(request),
            None => Box::pin(async move {
                Err(gta_offboard::brain::BrainError::Unavailable(format!(
                    "no oracle for {:?}",
                    request.robot_id
                )))
            }),
        }
    }
}

/// Two robots at once on `brain`; robot `first` starts first, and with `one_after_the_other`
/// the second starts only once the first has finished. Every `GoTo` target each robot got.
async fn two_robot_run(
    brain: Arc<dyn Brain>,
    first: usize,
    one_after_the_other: bool,
) -> [Vec<[f64; 2]>; 2] {
    let (s, tokens) = common::server_with(&["r2"]).await;
    let map = Room::with_table().build(default_params()).expect("room");
    let logs = [
        Arc::new(Mutex::new(Log::default())),
        Arc::new(Mutex::new(Log::default())),
    ];
    let starts = [[1.0, 1.0, 0.0], [1.0, 3.2, 0.0]];
    let goals = [[4.8, 1.0, 0.0], [4.8, 3.2, 0.0]];
    let robots = ["r1", "r2"];
    let mut stand_ins = Vec::new();
    for (i, token) in [s.token.clone(), tokens[0].clone()].iter().enumerate() {
        stand_ins.push(tokio::spawn(robot_stand_in(
            s.link.addr,
            s.creds.cert_pem.clone(),
            hello(robots[i], token),
            map.clone(),
            starts[i],
            logs[i].clone(),
        )));
    }
    let hub = s.link.hub.clone();
    tokio::time::timeout(Duration::from_secs(10), async {
        while hub.robots().iter().filter(|r| r.connected).count() < 2 {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    })
    .await
    .expect("both connected");
    let manager = EpisodeManager::new(
        hub.clone(),
        Arc::new(SystemClock::new()),
        settings(2),
        BrainSource::Shared(brain),
    );
    let spec = EpisodeSpec {
        instruction: "Go to the far end of the room.".into(),
        oracle: None,
        sim_control: None,
    };
    let order = [first, 1 - first];
    for (n, &i) in order.iter().enumerate() {
        if n == 1 && one_after_the_other {
            manager
                .wait_finished(robots[order[0]], Duration::from_mins(1))
                .await
                .expect("the first episode ends");
        }
        manager.start(robots[i], &spec).expect("started");
    }
    for (i, robot) in robots.iter().enumerate() {
        let report = manager
            .wait_finished(robot, Duration::from_mins(1))
            .await
            .expect("the episode ends");
        assert_eq!(
            report.status,
            EpisodeStatus::Stopped,
            "{robot}: {:?}",
            report.reason
        );
        let end = report.trajectory_m.last().expect("trajectory");
        assert!(
            (end[0] - goals[i][0]).hypot(end[1] - goals[i][1]) <= 1.0,
            "{robot}: {end:?}"
        );
    }
    s.link.shutdown().await.expect("shutdown");
    for t in stand_ins {
        let _ = tokio::time::timeout(Duration::from_secs(5), t).await;
    }
    logs.map(|l| {
        l.lock()
            .expect("log")
            .commands
            .iter()
            .filter_map(|c| match c {
                downlink::Body::GoTo(g) => g.target_m.map(|t| [t.x, t.y]),
                _ => None,
            })
            .collect()
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_robots_recorded_together_replay_the_same_moves_in_another_order() {
    use gta_offboard::brain::oracle::OracleBrain;
    use gta_offboard::brain::record::RecordingBrain;
    use gta_offboard::brain::replay::ReplayBrain;

    let dir = std::env::temp_dir().join(format!("gta-two-robot-replay-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let path = dir.join("model.mcap");
    let oracles = [
        ("r1", [[1.0, 1.0, 0.0], [4.8, 1.0, 0.0]]),
        ("r2", [[1.0, 3.2, 0.0], [4.8, 3.2, 0.0]]),
    ]
    .into_iter()
    .map(|(r, path)| (r.to_owned(), OracleBrain::new(&path, path[1], 2.4, 0.5)))
    .collect();
    let recording = Arc::new(
        RecordingBrain::create(PerRobotOracle(oracles), &path, Arc::new(SystemClock::new()))
            .expect("recording"),
    );
    // Recorded with both robots at once, r1 started first.
    let live = two_robot_run(recording.clone(), 0, false).await;
    recording.finish().expect("finish");
    assert!(live.iter().all(|m| !m.is_empty()), "{live:?}");

    // Replayed with r2 first and r1 only after it: each robot gets its own answers.
    let replay = Arc::new(ReplayBrain::open(&path).expect("replay"));
    let recorded = replay.exchanges().len();
    let replayed = two_robot_run(replay.clone(), 1, true).await;
    assert_eq!(replay.remaining(), 0, "all {recorded} exchanges used");
    for (i, (a, b)) in live.iter().zip(&replayed).enumerate() {
        assert_eq!(a.len(), b.len(), "robot {i}: {a:?} vs {b:?}");
        for (p, q) in a.iter().zip(b) {
            assert!(
                (p[0] - q[0]).abs() < 1e-9 && (p[1] - q[1]).abs() < 1e-9,
                "robot {i}: {a:?} vs {b:?}"
            );
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A simulator's control port stand-in on 127.0.0.1 speaking `gta_sim::control`'s line
/// protocol: it logs each request and whether the world is paused.
fn control_port() -> (std::net::SocketAddr, Arc<Mutex<Vec<String>>>) {
    use std::io::{BufRead as _, BufReader, Write as _};
    let l = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
    let addr = l.local_addr().expect("addr");
    let log = Arc::new(Mutex::new(Vec::new()));
    let log2 = log.clone();
    std::thread::spawn(move || {
        let mut paused = false;
        for s in l.incoming() {
            let Ok(s) = s else { return };
            let mut r = BufReader::new(s.try_clone().expect("clone"));
            let mut w = s;
            let mut line = String::new();
            while r.read_line(&mut line).unwrap_or(0) > 0 {
                let req = line.trim().to_owned();
                line.clear();
                match req.as_str() {
                    "pause" => paused = true,
                    "resume" => paused = false,
                    _ => {}
                }
                log2.lock().expect("log").push(req);
                let _ = writeln!(w, "{{\"ok\":true,\"sim_time_s\":2.0,\"paused\":{paused}}}");
            }
        }
    });
    (addr, log)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_evaluation_episode_holds_the_simulator_still_while_the_brain_thinks() {
    let s = server().await;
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
    let hub = s.link.hub.clone();
    wait_connected(&hub).await;
    let manager = EpisodeManager::new(
        hub.clone(),
        Arc::new(SystemClock::new()),
        settings(2),
        BrainSource::Oracle(OracleSection::default()),
    );
    // A control port that is not there: the start is refused, naming it.
    let gone = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
        l.local_addr().expect("addr")
    };
    let mut spec = oracle_spec([4.8, 3.2, 0.0]);
    spec.sim_control = Some(gone);
    let e = manager.start("r1", &spec).expect_err("no simulator there");
    assert!(e.to_string().contains(&gone.to_string()), "{e}");
    // A simulator that answers: paused for the checklist call and for each step's thinking,
    // resumed for the robot to act, and left running at the end.
    let (addr, control) = control_port();
    spec.sim_control = Some(addr);
    manager.start("r1", &spec).expect("started");
    let report = manager
        .wait_finished("r1", Duration::from_mins(1))
        .await
        .expect("the episode ends");
    assert_eq!(report.status, EpisodeStatus::Stopped, "{:?}", report.reason);
    let lines = control.lock().expect("log").clone();
    assert_eq!(
        lines.first().map(String::as_str),
        Some("status"),
        "{lines:?}"
    );
    let thinking: Vec<&[String]> = lines[1..].chunks(2).collect();
    assert_eq!(
        thinking.len(),
        1 + report.steps.len(),
        "checklist + one pause per step: {lines:?}"
    );
    assert!(
        thinking.iter().all(|c| c == &["pause", "resume"]),
        "{lines:?}"
    );
    // The trajectory picture with the reference and the goal.
    let goal = [4.8, 3.2, 0.0];
    let png = manager
        .trajectory_png(
            "r1",
            &[[1.0, 1.0, 0.0], [3.0, 1.0, 0.0], goal],
            Some(goal),
            3.0,
        )
        .expect("picture");
    let img = gta_offboard::raster::Image::from_png(&png).expect("png");
    let green = img
        .data()
        .chunks(3)
        .filter(|p| *p == gta_offboard::render::trajectory::GOAL)
        .count();
    assert!(green > 50, "{green} reference/goal pixels");
    assert!(
        manager
            .trajectory_png("r1", &[[f64::NAN, 0.0, 0.0]], None, 3.0)
            .is_err()
    );
    assert!(manager.trajectory_png("nobody", &[], None, 3.0).is_err());
    s.link.shutdown().await.expect("shutdown");
    let _ = tokio::time::timeout(Duration::from_secs(5), robot).await;
}
