use std::time::Duration;

use gta_proto::wire::{AlertKind, AlertSeverity, Timestamp};
use proptest::prelude::*;

use super::*;
use crate::config::VehicleKind;
use crate::geofence::Geofence;

const MS: i64 = 1_000_000;

fn t(ms: i64) -> Timestamp {
    Timestamp::from_ns(ms * MS)
}

fn fence() -> Geofence {
    Geofence::new_box([-5.0, -5.0], [5.0, 5.0], 3.0).unwrap()
}

fn supervisor(kind: VehicleKind) -> Supervisor {
    Supervisor::new(kind, Limits::default(), Some(fence()))
}

/// Everything fresh at `ms`, inside the fence, a full battery.
fn fresh(ms: i64) -> Inputs {
    Inputs {
        last_server_message: Some(t(ms)),
        last_autopilot_heartbeat: Some(t(ms)),
        last_camera_frame: Some(t(ms)),
        last_pose: Some(t(ms)),
        position_m: Some([0.0, 0.0, 1.0]),
        path_obstacle_distance_m: None,
        battery_percent: Some(90.0),
        command: None,
    }
}

fn with(mut inputs: Inputs, f: impl FnOnce(&mut Inputs)) -> Inputs {
    f(&mut inputs);
    inputs
}

/// Steps `sup` every 100 ms from `from_ms` to `to_ms` (inclusive) with `inputs(ms)`, and
/// returns the decisions.
fn run(
    sup: &mut Supervisor,
    from_ms: i64,
    to_ms: i64,
    inputs: impl Fn(i64) -> Inputs,
) -> Vec<(i64, Decision)> {
    (from_ms..=to_ms)
        .step_by(100)
        .map(|ms| (ms, sup.update(t(ms), &inputs(ms))))
        .collect()
}

fn first_time(decisions: &[(i64, Decision)], action: Action) -> Option<i64> {
    decisions
        .iter()
        .find(|(_, d)| d.action == action)
        .map(|(ms, _)| *ms)
}

#[test]
fn all_fresh_is_none_and_proceeds_without_events_after_the_first() {
    let mut sup = supervisor(VehicleKind::Drone);
    let decisions = run(&mut sup, 0, 2_000, fresh);
    for (_, d) in &decisions {
        assert_eq!(d.action, Action::None);
        assert_eq!(d.response, Response::Proceed);
        assert!(d.causes.is_empty() && d.send_setpoints && !d.changed());
    }
}

#[test]
fn boot_without_link_holds_and_clears_when_the_link_arrives_without_resume() {
    let mut sup = supervisor(VehicleKind::Drone);
    let booting = |ms| with(fresh(ms), |i| i.last_server_message = None);
    let d = run(&mut sup, 0, 600, booting);
    assert_eq!(d[0].1.action, Action::None, "not stale at the first update");
    assert_eq!(first_time(&d, Action::Hold), Some(500));
    let d = sup.update(t(700), &fresh(700));
    assert_eq!(
        d.action,
        Action::None,
        "never-seen link clears without Resume"
    );
    assert_eq!(d.events.len(), 1);
    assert!(!d.events[0].raised && d.events[0].code == "link_lost");
}

#[test]
fn link_loss_holds_within_one_second_then_lands_after_the_timeout_and_resumes_only_on_command() {
    let mut sup = supervisor(VehicleKind::Drone);
    run(&mut sup, 0, 1_000, fresh);
    // The link dies after the message at 1000 ms.
    let lost = |ms| with(fresh(ms), |i| i.last_server_message = Some(t(1_000)));
    let d = run(&mut sup, 1_100, 12_000, lost);
    let hold = first_time(&d, Action::Hold).unwrap();
    assert!(hold - 1_000 <= 1_000, "hold {hold} ms");
    assert_eq!(hold, 1_500);
    let held = &d.iter().find(|(ms, _)| *ms == hold).unwrap().1;
    assert_eq!(held.response, Response::PauseInPlace);
    assert_eq!(held.events.len(), 1);
    assert_eq!(held.events[0].kind, AlertKind::Link);
    assert_eq!(held.events[0].severity, AlertSeverity::Error);
    assert!(
        held.events[0].text.contains("link lost"),
        "{}",
        held.events[0].text
    );
    assert_eq!(first_time(&d, Action::Land), Some(11_000));
    let landing = &d.iter().find(|(ms, _)| *ms == 11_000).unwrap().1;
    assert_eq!(landing.response, Response::Land);
    assert_eq!(landing.events[0].severity, AlertSeverity::Critical);

    // The link comes back: still landing, until an explicit Resume.
    let d = run(&mut sup, 12_100, 13_000, fresh);
    assert!(d.iter().all(|(_, d)| d.action == Action::Land));
    assert_eq!(
        sup.active_causes(),
        vec![Cause::LinkLost, Cause::LinkLostLong]
    );
    let d = sup.update(
        t(13_100),
        &with(fresh(13_100), |i| i.command = Some(Command::Resume)),
    );
    assert_eq!(d.action, Action::None);
    assert_eq!(d.events.len(), 2, "both link causes cleared");
    assert!(
        d.events
            .iter()
            .all(|e| !e.raised && e.severity == AlertSeverity::Info)
    );
}

#[test]
fn link_loss_on_a_rover_stays_stopped_instead_of_landing() {
    let mut sup = supervisor(VehicleKind::Rover);
    run(&mut sup, 0, 500, fresh);
    let lost = |ms| with(fresh(ms), |i| i.last_server_message = Some(t(500)));
    let d = run(&mut sup, 600, 11_000, lost);
    assert_eq!(first_time(&d, Action::Hold), Some(1_000));
    assert_eq!(first_time(&d, Action::Land), None);
    assert_eq!(first_time(&d, Action::Stop), Some(10_500));
    assert_eq!(d.last().unwrap().1.response, Response::AbortInPlace);
}

#[test]
fn resume_while_the_link_is_still_down_does_not_clear() {
    let mut sup = supervisor(VehicleKind::Drone);
    run(&mut sup, 0, 500, fresh);
    let lost = |ms| with(fresh(ms), |i| i.last_server_message = Some(t(500)));
    run(&mut sup, 600, 1_500, lost);
    let d = sup.update(
        t(1_600),
        &with(lost(1_600), |i| i.command = Some(Command::Resume)),
    );
    assert_eq!(d.action, Action::Hold);
    assert!(!d.changed());
}

#[test]
fn autopilot_silence_stops_setpoints_holds_and_needs_resume() {
    let mut sup = supervisor(VehicleKind::Drone);
    run(&mut sup, 0, 500, fresh);
    let silent = |ms| with(fresh(ms), |i| i.last_autopilot_heartbeat = Some(t(500)));
    let d = run(&mut sup, 600, 2_000, silent);
    let (ms, first) = d.iter().find(|(_, d)| d.action == Action::Hold).unwrap();
    assert_eq!(*ms, 1_500);
    assert!(!first.send_setpoints);
    assert_eq!(first.events[0].kind, AlertKind::Autopilot);
    assert!(first.events[0].text.contains("setpoints stopped"));
    // Heartbeats again: still holding without setpoints until Resume.
    let d = sup.update(t(2_100), &fresh(2_100));
    assert_eq!((d.action, d.send_setpoints), (Action::Hold, false));
    let d = sup.update(
        t(2_200),
        &with(fresh(2_200), |i| i.command = Some(Command::Resume)),
    );
    assert_eq!((d.action, d.send_setpoints), (Action::None, true));
}

#[test]
fn stale_camera_or_pose_holds_and_clears_by_itself() {
    for (cause, stale) in [
        (
            Cause::CameraStale,
            (|ms| with(fresh(ms), |i| i.last_camera_frame = Some(t(500)))) as fn(i64) -> Inputs,
        ),
        (Cause::PoseStale, |ms| {
            with(fresh(ms), |i| i.last_pose = Some(t(500)))
        }),
    ] {
        let mut sup = supervisor(VehicleKind::Rover);
        run(&mut sup, 0, 500, fresh);
        let d = run(&mut sup, 600, 1_500, stale);
        let hold = first_time(&d, Action::Hold).unwrap();
        let expected = if cause == Cause::CameraStale {
            1_000
        } else {
            800
        };
        assert_eq!(hold, expected, "{cause}");
        assert_eq!(sup.active_causes(), vec![cause]);
        assert_eq!(
            d.iter().find(|(ms, _)| *ms == hold).unwrap().1.events[0].kind,
            AlertKind::SensorStale
        );
        let d = sup.update(t(1_600), &fresh(1_600));
        assert_eq!(d.action, Action::None, "{cause} clears without Resume");
    }
}

#[test]
fn obstacle_closer_than_clearance_stops_and_alerts_blocked_until_a_new_goal_on_a_clear_path() {
    let mut sup = supervisor(VehicleKind::Rover);
    let near = |ms| with(fresh(ms), |i| i.path_obstacle_distance_m = Some(0.2));
    let d = sup.update(
        t(0),
        &with(fresh(0), |i| i.path_obstacle_distance_m = Some(0.5)),
    );
    assert_eq!(d.action, Action::None, "beyond the clearance");
    let d = sup.update(t(100), &near(100));
    assert_eq!(
        (d.action, d.response),
        (Action::Stop, Response::AbortInPlace)
    );
    assert_eq!(d.events[0].kind, AlertKind::Blocked);
    assert!(d.events[0].text.contains("blocked"), "{}", d.events[0].text);
    // The path is no longer in the way (no path): still stopped without a command.
    let d = sup.update(t(200), &fresh(200));
    assert_eq!(d.action, Action::Stop);
    // A new goal while the obstacle is still close does not clear.
    let d = sup.update(
        t(300),
        &with(near(300), |i| i.command = Some(Command::NewGoal)),
    );
    assert_eq!(d.action, Action::Stop);
    // A new goal with a clear path does.
    let d = sup.update(
        t(400),
        &with(fresh(400), |i| {
            i.path_obstacle_distance_m = Some(2.0);
            i.command = Some(Command::NewGoal);
        }),
    );
    assert_eq!(d.action, Action::None);
    // NaN distance counts as blocked.
    let d = sup.update(
        t(500),
        &with(fresh(500), |i| i.path_obstacle_distance_m = Some(f64::NAN)),
    );
    assert_eq!(d.action, Action::Stop);
}

#[test]
fn geofence_breach_and_ceiling_land_a_drone_and_stop_a_rover_until_back_inside_and_resumed() {
    for kind in [VehicleKind::Drone, VehicleKind::Rover] {
        let want = Action::land_or_stop(kind);
        let mut sup = supervisor(kind);
        sup.update(t(0), &fresh(0));
        let d = sup.update(
            t(100),
            &with(fresh(100), |i| i.position_m = Some([5.5, 0.0, 1.0])),
        );
        assert_eq!(d.action, want);
        assert_eq!(d.causes, vec![Cause::OutsideGeofence]);
        assert_eq!(d.events[0].kind, AlertKind::Geofence);
        // Back inside: still latched.
        let d = sup.update(t(200), &fresh(200));
        assert_eq!(d.action, want);
        let resume = |ms| with(fresh(ms), |i| i.command = Some(Command::Resume));
        let d = sup.update(t(300), &resume(300));
        assert_eq!(d.action, Action::None);
        // Above the ceiling.
        let d = sup.update(
            t(400),
            &with(fresh(400), |i| i.position_m = Some([0.0, 0.0, 3.2])),
        );
        assert_eq!(d.causes, vec![Cause::AboveCeiling]);
        assert_eq!(d.action, want);
        // Resume while still too high: stays.
        let d = sup.update(
            t(500),
            &with(resume(500), |i| i.position_m = Some([0.0, 0.0, 3.2])),
        );
        assert_eq!(d.action, want);
        let d = sup.update(t(600), &resume(600));
        assert_eq!(d.action, Action::None);
    }
}

#[test]
fn no_geofence_or_no_position_means_no_geofence_cause() {
    let mut sup = Supervisor::new(VehicleKind::Drone, Limits::default(), None);
    let d = sup.update(
        t(0),
        &with(fresh(0), |i| i.position_m = Some([1e6, 0.0, 1e3])),
    );
    assert_eq!(d.action, Action::None);
    let mut sup = supervisor(VehicleKind::Drone);
    let d = sup.update(t(0), &with(fresh(0), |i| i.position_m = None));
    assert_eq!(d.action, Action::None);
}

#[test]
fn battery_warns_then_lands_with_hysteresis_and_resume() {
    let mut sup = supervisor(VehicleKind::Drone);
    let battery = |ms, pct: f32| with(fresh(ms), |i| i.battery_percent = Some(pct));
    assert_eq!(sup.update(t(0), &battery(0, 31.0)).action, Action::None);
    let d = sup.update(t(100), &battery(100, 29.0));
    assert_eq!(d.action, Action::Warn);
    assert_eq!(d.response, Response::Proceed);
    assert_eq!(
        (d.events[0].severity, d.events[0].kind),
        (AlertSeverity::Warn, AlertKind::Battery)
    );
    // Hysteresis: 31 % does not clear the warning, 35 % does.
    assert_eq!(sup.update(t(200), &battery(200, 31.0)).action, Action::Warn);
    assert_eq!(sup.update(t(300), &battery(300, 35.0)).action, Action::None);
    // Low: land.
    let d = sup.update(t(400), &battery(400, 14.0));
    assert_eq!(d.action, Action::Land);
    assert_eq!(d.causes, vec![Cause::BatteryLow, Cause::BatteryWarn]);
    // A reading just above the threshold with Resume does not clear (hysteresis).
    let d = sup.update(
        t(500),
        &with(battery(500, 16.0), |i| i.command = Some(Command::Resume)),
    );
    assert_eq!(d.action, Action::Land);
    // A swapped battery clears the warning by itself, the landing only on Resume.
    let d = sup.update(t(600), &battery(600, 95.0));
    assert_eq!(d.action, Action::Land);
    assert_eq!(d.causes, vec![Cause::BatteryLow]);
    let d = sup.update(
        t(700),
        &with(battery(700, 95.0), |i| i.command = Some(Command::Resume)),
    );
    assert_eq!(d.action, Action::None);
    // Unknown battery: no battery cause.
    let d = sup.update(t(800), &with(fresh(800), |i| i.battery_percent = None));
    assert_eq!(d.action, Action::None);
}

#[test]
fn estop_is_immediate_latched_and_only_reset_clears_it() {
    for (kind, response) in [
        (VehicleKind::Drone, Response::Disarm),
        (VehicleKind::Rover, Response::HaltMotors),
    ] {
        let mut sup = supervisor(kind);
        sup.update(t(0), &fresh(0));
        let d = sup.update(
            t(10),
            &with(fresh(10), |i| i.command = Some(Command::EStop)),
        );
        assert_eq!((d.action, d.response), (Action::EStop, response));
        assert!(!d.send_setpoints);
        assert_eq!(d.events[0].severity, AlertSeverity::Critical);
        for (ms, cmd) in [
            (20, None),
            (30, Some(Command::Resume)),
            (40, Some(Command::NewGoal)),
        ] {
            let d = sup.update(t(ms), &with(fresh(ms), |i| i.command = cmd));
            assert_eq!(d.action, Action::EStop, "{cmd:?} must not clear an estop");
        }
        let d = sup.update(
            t(50),
            &with(fresh(50), |i| i.command = Some(Command::ResetEStop)),
        );
        assert_eq!((d.action, d.send_setpoints), (Action::None, true));
    }
}

#[test]
fn the_most_severe_active_cause_wins_and_clearing_one_keeps_the_others() {
    let mut sup = supervisor(VehicleKind::Drone);
    sup.update(t(0), &fresh(0));
    let d = sup.update(
        t(100),
        &with(fresh(100), |i| {
            i.last_camera_frame = Some(t(-1_000));
            i.battery_percent = Some(10.0);
        }),
    );
    assert_eq!(d.action, Action::Land);
    assert_eq!(d.events.len(), 3, "camera, battery low, battery warn");
    // Camera back: battery landing remains.
    let d = sup.update(
        t(200),
        &with(fresh(200), |i| i.battery_percent = Some(10.0)),
    );
    assert_eq!(d.action, Action::Land);
    assert_eq!(d.events.len(), 1);
    assert!(!d.events[0].raised && d.events[0].cause == Cause::CameraStale);
    assert!(
        d.events[0].text.contains("action land"),
        "{}",
        d.events[0].text
    );
}

#[test]
fn events_become_wire_alerts() {
    let mut sup = supervisor(VehicleKind::Drone);
    let d = sup.update(t(0), &with(fresh(0), |i| i.command = Some(Command::EStop)));
    let alert = d.events[0].to_alert(t(0));
    assert_eq!(alert.stamp, Some(t(0)));
    assert_eq!(alert.severity(), AlertSeverity::Critical);
    assert_eq!(alert.text, d.events[0].text);
    assert!(alert.text.contains("emergency stop"));
}

#[test]
fn clocks_that_step_back_do_not_panic_and_count_as_fresh() {
    let mut sup = supervisor(VehicleKind::Drone);
    sup.update(t(1_000), &fresh(1_000));
    let d = sup.update(t(500), &fresh(1_000));
    assert_eq!(d.action, Action::None);
}

// --- property: severity never drops before the clear condition holds ---

#[allow(clippy::struct_excessive_bools, reason = "one flag per input")]
#[derive(Debug, Clone)]
struct Step {
    dt_ms: i64,
    server: bool,
    autopilot: bool,
    camera: bool,
    pose: bool,
    obstacle_m: Option<f64>,
    position: [f64; 3],
    battery: Option<f32>,
    command: Option<Command>,
}

fn step() -> impl Strategy<Value = Step> {
    let command = prop_oneof![
        6 => Just(None),
        2 => Just(Some(Command::Resume)),
        1 => Just(Some(Command::NewGoal)),
        1 => Just(Some(Command::EStop)),
        1 => Just(Some(Command::ResetEStop)),
    ];
    (
        0i64..800,
        prop::bool::weighted(0.7),
        prop::bool::weighted(0.8),
        prop::bool::weighted(0.8),
        prop::bool::weighted(0.8),
        prop::option::of(0.0f64..1.0),
        (-6.0f64..6.0, -6.0f64..6.0, 0.0f64..4.0),
        prop::option::of(0.0f32..100.0),
        command,
    )
        .prop_map(
            |(dt_ms, server, autopilot, camera, pose, obstacle_m, (x, y, z), battery, command)| {
                Step {
                    dt_ms,
                    server,
                    autopilot,
                    camera,
                    pose,
                    obstacle_m,
                    position: [x, y, z],
                    battery,
                    command,
                }
            },
        )
}

/// The oracle: whether `cause` may clear at this step, written from the table in the module
/// docs rather than from the implementation.
fn oracle_may_clear(cause: Cause, limits: &Limits, now: i64, last: &[i64; 4], s: &Step) -> bool {
    let fresh = |i: usize, limit: Duration| (now - last[i]) * MS < limit.as_nanos() as i64;
    let resume = s.command == Some(Command::Resume);
    let inside = s.position[0].abs() <= 5.0 && s.position[1].abs() <= 5.0;
    let battery_above = |th: f32| s.battery.is_none_or(|b| b >= th + 5.0);
    match cause {
        Cause::EStop => s.command == Some(Command::ResetEStop),
        Cause::LinkLost => fresh(0, limits.link_timeout) && resume,
        Cause::LinkLostLong => fresh(0, limits.link_land_after) && resume,
        Cause::AutopilotSilent => fresh(1, limits.autopilot_timeout) && resume,
        Cause::CameraStale => fresh(2, limits.camera_timeout),
        Cause::PoseStale => fresh(3, limits.pose_timeout),
        Cause::Blocked => {
            s.obstacle_m.is_none_or(|d| d >= limits.clearance_m)
                && matches!(s.command, Some(Command::Resume | Command::NewGoal))
        }
        Cause::OutsideGeofence => inside && resume,
        Cause::AboveCeiling => s.position[2] <= 3.0 && resume,
        Cause::BatteryLow => battery_above(limits.battery_low_percent) && resume,
        Cause::BatteryWarn => battery_above(limits.battery_warn_percent),
    }
}

proptest! {
    #[test]
    fn severity_never_drops_before_the_clear_condition_holds(
        drone in any::<bool>(),
        steps in prop::collection::vec(step(), 1..120),
    ) {
        let kind = if drone { VehicleKind::Drone } else { VehicleKind::Rover };
        let mut sup = supervisor(kind);
        let limits = Limits::default();
        let mut now = 0i64;
        // Every input was seen at the start, so every cause latches.
        let mut last = [0i64; 4];
        let mut prev: Vec<Cause> = Vec::new();
        let mut prev_action = Action::None;
        for s in &steps {
            now += s.dt_ms;
            for (i, ok) in [s.server, s.autopilot, s.camera, s.pose].into_iter().enumerate() {
                if ok {
                    last[i] = now;
                }
            }
            let inputs = Inputs {
                last_server_message: Some(t(last[0])),
                last_autopilot_heartbeat: Some(t(last[1])),
                last_camera_frame: Some(t(last[2])),
                last_pose: Some(t(last[3])),
                position_m: Some(s.position),
                path_obstacle_distance_m: s.obstacle_m,
                battery_percent: s.battery,
                command: s.command,
            };
            let d = sup.update(t(now), &inputs);
            let want = d.causes.iter().map(|c| c.action(kind)).max().unwrap_or(Action::None);
            prop_assert_eq!(d.action, want, "action is the max of the causes");
            for cause in &prev {
                if !d.causes.contains(cause) {
                    prop_assert!(
                        oracle_may_clear(*cause, &limits, now, &last, s),
                        "{} cleared at {} ms without its clear condition ({:?})", cause, now, s
                    );
                }
            }
            if d.action < prev_action {
                prop_assert!(prev.iter().any(|c| !d.causes.contains(c)), "drop without a clear");
            }
            let changed = d.causes != prev;
            prop_assert_eq!(d.changed(), changed, "events exactly when the causes change");
            prop_assert_eq!(d.send_setpoints,
                !d.causes.contains(&Cause::AutopilotSilent) && !d.causes.contains(&Cause::EStop));
            prev.clone_from(&d.causes);
            prev_action = d.action;
        }
    }
}

#[test]
fn server_resume_and_estop_map_to_supervisor_commands() {
    use gta_proto::wire::{self, downlink::Body};
    assert_eq!(
        Command::from_downlink(&Body::Resume(wire::Resume { command_id: 1 })),
        Some(Command::Resume)
    );
    assert_eq!(
        Command::from_downlink(&Body::Estop(wire::EStop { command_id: 2 })),
        Some(Command::EStop)
    );
    assert_eq!(
        Command::from_downlink(&Body::Hold(wire::Hold { command_id: 3 })),
        None
    );
}
