//! The drone's `MAVLink` backend and executor against the real peer: `gta-sim serve`'s emulated
//! flight controller (PX4-like and ArduPilot-like) as a child process over UDP loopback.
//! Positions are checked against what the flight controller reports and against the
//! simulator's truth (its run report). `gta-sim` is built with cargo first (same target
//! directory); the tests fail with a clear message if it cannot be built or found.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    reason = "test code: a failed unwrap is a failed test"
)]

use std::net::UdpSocket;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, OnceLock};
use std::time::Duration;

use gta_onboard::config::{Autopilot, MavlinkFlavor, VehicleKind};
use gta_onboard::control::{self, Executor, ExecutorParams, Failure, GoTo, Outcome};
use gta_onboard::hal::{Clock, SystemClock};
use gta_onboard::mavlink::{Error, FlightMode, Landed, LinkParams, MavlinkAutopilot, Telemetry};
use gta_onboard::safety::{Action, Cause, Decision, Inputs, Limits, Response, Supervisor};
use gta_onboard::validate;
use gta_proto::map::{BLOCK_VOXELS, Block, BlockKey, MapParams, VoxelMap};
use gta_proto::wire::Timestamp;
use mavlink::dialects::common::{MavAutopilot, MavCmd, MavResult};

/// Simulation speed: fast, with room for a loaded machine.
const SPEED: &str = "2";
const HEIGHT_M: f64 = 1.5;

/// The `gta-sim` binary, built once per test process.
fn gta_sim() -> PathBuf {
    static BIN: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    BIN.get_or_init(|| {
        let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
        let target =
            std::env::var_os("CARGO_TARGET_DIR").map_or_else(|| root.join("target"), PathBuf::from);
        let bin = target.join("debug").join("gta-sim");
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
        let built = Command::new(&cargo)
            .args(["build", "-p", "gta-sim", "--bin", "gta-sim"])
            .current_dir(&root)
            .env("CARGO_TARGET_DIR", &target)
            .status();
        match built {
            Ok(s) if s.success() && bin.exists() => Ok(bin),
            Ok(s) => Err(format!(
                "`{cargo} build -p gta-sim --bin gta-sim` exited with {s}; {} exists: {}",
                bin.display(),
                bin.exists()
            )),
            Err(e) => Err(format!("cannot run {cargo} to build gta-sim: {e}")),
        }
    })
    .clone()
    .unwrap_or_else(|e| panic!("the simulator is needed for this test: {e}"))
}

struct Sim {
    child: Child,
    report: PathBuf,
}

impl Sim {
    fn start(autopilot: &str, port: u16, name: &str) -> Self {
        let report = std::env::temp_dir().join(format!(
            "gta-onboard-mavlink-{name}-{}.json",
            std::process::id()
        ));
        let _ = std::fs::remove_file(&report);
        let child = Command::new(gta_sim())
            .args([
                "serve",
                "--scene",
                "empty",
                "--vehicle",
                "drone",
                "--autopilot",
                autopilot,
                "--mavlink",
                &format!("udp:127.0.0.1:{port}"),
                "--mavlink-listen",
                "udp:127.0.0.1:0",
                "--speed",
                SPEED,
                "--duration-s",
                "600",
                "--report",
            ])
            .arg(&report)
            .stdout(Stdio::null())
            .spawn()
            .expect("starting gta-sim serve");
        Self { child, report }
    }

    /// Stops the simulator with SIGINT and returns its run report.
    fn stop(mut self) -> serde_json::Value {
        let status = Command::new("kill")
            .args(["-INT", &self.child.id().to_string()])
            .status()
            .expect("kill");
        assert!(status.success());
        let mut waited = 0;
        let exit = loop {
            if let Some(s) = self.child.try_wait().expect("waiting for gta-sim") {
                break s;
            }
            waited += 1;
            assert!(waited < 2000, "gta-sim did not exit on SIGINT");
            std::thread::sleep(Duration::from_millis(10));
        };
        assert!(exit.success(), "gta-sim serve exited with {exit}");
        let text = std::fs::read_to_string(&self.report).expect("the run report");
        let _ = std::fs::remove_file(&self.report);
        serde_json::from_str(&text).expect("the run report is JSON")
    }
}

impl Drop for Sim {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn free_port() -> u16 {
    UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn connect(flavor: MavlinkFlavor, port: u16) -> (MavlinkAutopilot, Arc<dyn Clock>) {
    let clock: Arc<dyn Clock> = Arc::new(SystemClock::new());
    let config = Autopilot {
        flavor,
        url: format!("udpin:127.0.0.1:{port}"),
        ..Autopilot::default()
    };
    let ap = MavlinkAutopilot::connect(&config, clock.clone(), LinkParams::default()).unwrap();
    let t = ap.wait_ready(Duration::from_secs(30)).unwrap();
    let expected = match flavor {
        MavlinkFlavor::Px4 => MavAutopilot::MAV_AUTOPILOT_PX4,
        MavlinkFlavor::Ardupilot => MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
    };
    assert_eq!(t.heartbeat.unwrap().autopilot, expected);
    // The estimator needs a moment after boot before arming.
    ap.wait_for("run 1 s", Duration::from_secs(20), |t| {
        t.pose.is_some_and(|p| p.time_boot_ms > 1000)
    })
    .unwrap();
    (ap, clock)
}

fn box_sdf(p: [f64; 3], lo: [f64; 3], hi: [f64; 3]) -> f64 {
    let mut outside = 0.0f64;
    let mut inside = f64::NEG_INFINITY;
    for a in 0..3 {
        let d = (lo[a] - p[a]).max(p[a] - hi[a]);
        outside += d.max(0.0).powi(2);
        inside = inside.max(d);
    }
    if outside > 0.0 {
        outside.sqrt()
    } else {
        inside
    }
}

/// The empty scene as the map knows it: a floor at z = 0, free space above it over
/// [-2, 5] × [-2, 5] up to 3 m.
fn empty_map() -> VoxelMap {
    let params = MapParams::new(0.1, 0.3).unwrap();
    let trunc = params.truncation_m;
    let mut map = VoxelMap::new(params);
    let mut edit = map.edit();
    for bz in -1..=3 {
        for by in -3..=6 {
            for bx in -3..=6 {
                let key = BlockKey::new(bx, by, bz);
                let mut block = Block::unobserved(trunc);
                let o = key.origin_voxel();
                for idx in 0..BLOCK_VOXELS {
                    let [x, y, z] = Block::coords(idx);
                    let g = [o[0] + x as i32, o[1] + y as i32, o[2] + z as i32];
                    let c = params.voxel_center(g);
                    let d = box_sdf(c, [-10.0, -10.0, -10.0], [10.0, 10.0, 0.0]);
                    let inside =
                        (-2.0..5.0).contains(&c[0]) && (-2.0..5.0).contains(&c[1]) && c[2] < 3.0;
                    if inside && d > -f64::from(trunc) {
                        block.tsdf[idx] = (d as f32).clamp(-trunc, trunc);
                        block.weight[idx] = 10.0;
                    }
                }
                let slot = edit.allocate(key).unwrap();
                *edit.block_mut(slot).unwrap() = block;
            }
        }
    }
    map
}

fn executor() -> Executor {
    Executor::new(ExecutorParams {
        max_speed_mps: 0.5,
        max_accel_mps2: 0.5,
        max_yaw_rate_radps: 1.0,
        tolerance_m: 0.15,
        settle_s: 0.3,
        timeout_factor: 3.0,
        timeout_slack_s: 10.0,
        validate: validate::Params {
            kind: VehicleKind::Drone,
            d_max_m: 5.0,
            clearance_m: 0.3,
            robot_radius_m: 0.2,
            body_height_m: 0.5,
            max_floor_step_m: 0.1,
            flight_height_m: HEIGHT_M,
            max_expansions: 400_000,
            start_free_radius_m: 0.3,
        },
    })
}

fn decision(now: Timestamp, response: Response, send_setpoints: bool) -> Decision {
    Decision {
        stamp: now,
        action: if response == Response::Proceed {
            Action::None
        } else {
            Action::Hold
        },
        response,
        causes: Vec::new(),
        send_setpoints,
        events: Vec::new(),
    }
}

fn position(t: &Telemetry) -> [f64; 3] {
    let v = t.pose.unwrap().world_from_body.translation.vector;
    [v.x, v.y, v.z]
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Arms and takes off to `HEIGHT_M`; waits for the hover.
fn take_off(ap: &MavlinkAutopilot, ex: &mut Executor) {
    ap.take_off(HEIGHT_M).unwrap();
    let t = ap
        .wait_for("climb to the flight height", Duration::from_secs(30), |t| {
            t.armed()
                && t.pose.is_some_and(|p| {
                    (p.world_from_body.translation.z - HEIGHT_M).abs() < 0.1
                        && p.velocity_mps.is_some_and(|v| v.norm() < 0.2)
                })
        })
        .unwrap();
    assert_eq!(t.landed, Landed::InAir);
    ex.set_hold(ap.setpoint().expect("the takeoff setpoint streams"));
}

/// Runs the executor at 20 Hz until the goal ends (or `cutoff` ticks); returns the outcome.
fn run_goal(
    ap: &MavlinkAutopilot,
    clock: &dyn Clock,
    ex: &mut Executor,
    map: &VoxelMap,
    cutoff: Option<usize>,
) -> Option<Outcome> {
    for i in 0..2000 {
        if cutoff.is_some_and(|c| i >= c) {
            return None;
        }
        let now = clock.now();
        let proceed = decision(now, Response::Proceed, true);
        let (tick, error) = control::drive(ap, ex, now, map, &proceed);
        assert!(error.is_none(), "{error:?}");
        if tick.outcome.is_some() {
            return tick.outcome;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    panic!("the goal neither finished nor timed out");
}

fn goto(
    ap: &MavlinkAutopilot,
    clock: &dyn Clock,
    ex: &mut Executor,
    map: &VoxelMap,
    id: u64,
    target: [f64; 3],
) {
    let pose = ap.pose().unwrap().world_from_body;
    let g = GoTo {
        command_id: id,
        target_m: target,
        yaw_rad: None,
        speed_mps: None,
    };
    ex.start(clock.now(), g, map, None, &pose).unwrap();
    let outcome = run_goal(ap, clock, ex, map, None).unwrap();
    assert!(
        matches!(outcome, Outcome::Reached { command_id, .. } if command_id == id),
        "{outcome:?}"
    );
    let here = position(&ap.telemetry());
    assert!(dist(here, target) < 0.2, "at {here:?}, goal {target:?}");
}

/// The true NED trajectory passes within `tol` of each world point, in order.
fn truth_visits(report: &serde_json::Value, points: &[[f64; 3]], tol: f64) {
    let traj = report["trajectory"].as_array().expect("a trajectory");
    let mut k = 0;
    for s in traj {
        let ned: Vec<f64> = s["ned"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        let world = [ned[0], -ned[1], -ned[2]];
        if k < points.len() && dist(world, points[k]) < tol {
            k += 1;
        }
    }
    assert_eq!(
        k,
        points.len(),
        "the true trajectory visits {:?}",
        &points[..k]
    );
    let last = &traj[traj.len() - 1]["ned"];
    assert!(last[2].as_f64().unwrap().abs() < 0.1, "landed: {last:?}");
    assert_eq!(report["collisions"].as_f64(), Some(0.0));
}

fn land(ap: &MavlinkAutopilot) {
    ap.land().unwrap();
    ap.wait_for("touch down and disarm", Duration::from_secs(40), |t| {
        t.landed == Landed::OnGround && !t.armed()
    })
    .unwrap();
    // Disarmed already: the flight controller accepts the disarm as a no-op.
    ap.disarm(false).unwrap();
    assert!(ap.setpoint().is_none(), "no setpoints after landing");
}

fn flight(flavor: MavlinkFlavor, name: &str) {
    let port = free_port();
    let sim = Sim::start(
        match flavor {
            MavlinkFlavor::Px4 => "px4",
            MavlinkFlavor::Ardupilot => "ardupilot",
        },
        port,
        name,
    );
    let (ap, clock) = connect(flavor, port);
    let map = empty_map();
    let mut ex = executor();

    // A refused command is reported with the flight controller's reason.
    let refused = match flavor {
        // Taking off while disarmed.
        MavlinkFlavor::Px4 => ap.takeoff_command(HEIGHT_M),
        // Arming in STABILIZE (the boot mode, no RC).
        MavlinkFlavor::Ardupilot => ap.arm(),
    };
    match refused {
        Err(Error::Refused {
            result: MavResult::MAV_RESULT_DENIED,
            reason: Some(reason),
            ..
        }) => assert!(reason.contains("denied"), "{reason}"),
        other => panic!("expected a refusal, got {other:?}"),
    }
    assert!(!ap.telemetry().armed());

    take_off(&ap, &mut ex);
    let c = clock.as_ref();
    let a = [2.0, 0.0, HEIGHT_M];
    let b = [2.0, 1.5, HEIGHT_M];
    goto(&ap, c, &mut ex, &map, 1, a);

    // Mid-way to the second goal the flight controller refuses a command (a takeoff while
    // flying): the goal fails with the refusal and the drone holds where it is.
    let pose = ap.pose().unwrap().world_from_body;
    let g = GoTo {
        command_id: 2,
        target_m: b,
        yaw_rad: None,
        speed_mps: None,
    };
    ex.start(clock.now(), g, &map, None, &pose).unwrap();
    assert!(run_goal(&ap, c, &mut ex, &map, Some(30)).is_none());
    let err = ap.takeoff_command(HEIGHT_M).unwrap_err();
    assert!(
        matches!(
            err,
            Error::Refused {
                command: MavCmd::MAV_CMD_NAV_TAKEOFF,
                ..
            }
        ),
        "{err}"
    );
    let pose = ap.pose().unwrap().world_from_body;
    let outcome = ex
        .fail(Failure::Refused, err.to_string(), Some(&pose))
        .unwrap();
    assert!(outcome.text().contains("NAV_TAKEOFF"), "{}", outcome.text());
    let held: [f64; 3] = pose.translation.vector.into();
    // Hold for 2 s: the drone stays there.
    for _ in 0..40 {
        let now = clock.now();
        let p = ap.pose().map(|p| p.world_from_body);
        let tick = ex.tick(
            now,
            p.as_ref(),
            &map,
            &decision(now, Response::Proceed, true),
        );
        assert!(tick.outcome.is_none());
        control::apply(&ap, &tick).unwrap();
        std::thread::sleep(Duration::from_millis(50));
    }
    let here = position(&ap.telemetry());
    assert!(dist(here, held) < 0.25, "held at {held:?}, now {here:?}");
    assert!(here[1] < b[1] - 0.5, "it did not carry on: {here:?}");

    // The goal again, to the end.
    goto(&ap, c, &mut ex, &map, 3, b);
    land(&ap);
    drop(ap);
    let report = sim.stop();
    truth_visits(&report, &[[0.0, 0.0, HEIGHT_M], a, b], 0.2);
}

#[test]
fn px4_arms_takes_off_flies_two_gotos_through_the_executor_and_lands() {
    flight(MavlinkFlavor::Px4, "px4");
}

#[test]
fn ardupilot_arms_takes_off_flies_two_gotos_through_the_executor_and_lands() {
    flight(MavlinkFlavor::Ardupilot, "ardupilot");
}

#[test]
fn px4_failsafe_when_the_setpoint_stream_stops() {
    let port = free_port();
    let sim = Sim::start("px4", port, "failsafe");
    let (ap, clock) = connect(MavlinkFlavor::Px4, port);
    let map = empty_map();
    let mut ex = executor();
    take_off(&ap, &mut ex);
    assert_eq!(ap.telemetry().mode(), Some(FlightMode::Offboard));
    // The supervisor says the setpoints must stop (as for a silent autopilot).
    let now = clock.now();
    let pose = ap.pose().map(|p| p.world_from_body);
    let tick = ex.tick(
        now,
        pose.as_ref(),
        &map,
        &decision(now, Response::PauseInPlace, false),
    );
    assert!(tick.setpoint.is_none());
    control::apply(&ap, &tick).unwrap();
    assert!(ap.setpoint().is_none());
    let t = ap
        .wait_for("the offboard-loss failsafe", Duration::from_secs(10), |t| {
            t.mode() == Some(FlightMode::Land)
        })
        .unwrap();
    assert!(
        t.texts.iter().any(|s| s.text.contains("Failsafe")),
        "{:?}",
        t.texts
    );
    ap.wait_for("touch down and disarm", Duration::from_secs(40), |t| {
        t.landed == Landed::OnGround && !t.armed()
    })
    .unwrap();
    drop(ap);
    let report = sim.stop();
    let traj = report["trajectory"].as_array().unwrap();
    let top = traj
        .iter()
        .map(|s| -s["ned"][2].as_f64().unwrap())
        .fold(f64::NEG_INFINITY, f64::max);
    assert!((top - HEIGHT_M).abs() < 0.3, "highest {top}");
}

#[test]
fn a_dead_flight_controller_makes_the_supervisor_stop_the_setpoints() {
    let port = free_port();
    let mut sim = Sim::start("px4", port, "silent");
    let (ap, clock) = connect(MavlinkFlavor::Px4, port);
    let map = empty_map();
    let mut ex = executor();
    take_off(&ap, &mut ex);
    let mut supervisor = Supervisor::new(VehicleKind::Drone, Limits::default(), None);
    let inputs = |ap: &MavlinkAutopilot, now: Timestamp| {
        // Everything else is fresh: only the flight controller can go quiet.
        let mut i = Inputs {
            last_server_message: Some(now),
            last_camera_frame: Some(now),
            ..Inputs::default()
        };
        ap.fill_safety_inputs(&mut i);
        i
    };
    let now = clock.now();
    let d = supervisor.update(now, &inputs(&ap, now));
    assert!(d.send_setpoints && d.causes.is_empty(), "{d:?}");
    let battery = inputs(&ap, now)
        .battery_percent
        .expect("SYS_STATUS battery");
    assert!(battery > 50.0, "{battery}");

    // The flight controller dies.
    sim.child.kill().unwrap();
    sim.child.wait().unwrap();
    let mut stopped = None;
    for _ in 0..100 {
        let now = clock.now();
        let d = supervisor.update(now, &inputs(&ap, now));
        let (tick, _) = control::drive(&ap, &mut ex, now, &map, &d);
        if !d.send_setpoints {
            assert!(d.causes.contains(&Cause::AutopilotSilent), "{d:?}");
            assert!(tick.setpoint.is_none());
            stopped = Some(now);
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let stopped = stopped.expect("the supervisor stops the setpoints");
    let last = ap.last_heartbeat().unwrap();
    let silent_s = (stopped.ns - last.ns) as f64 * 1e-9;
    // autopilot_timeout = 1 s after the last heartbeat (1 Hz), within a tick.
    assert!((1.0..1.5).contains(&silent_s), "{silent_s}");
    assert!(ap.setpoint().is_none(), "the stream is off");
}
