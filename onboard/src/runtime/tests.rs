//! Unit tests of the run loop's logic ([`Runtime`]), time stepped by hand on a hand-made map.

use std::f64::consts::FRAC_PI_2;

use gta_proto::map::{BLOCK_VOXELS, Block, BlockKey, MapParams, VoxelMap};
use gta_proto::wire::{
    AckReason, ActionStatus, ControlMode, EStop, GoTo, Scan, Timestamp, Vec3, downlink,
};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use super::*;
use crate::config::Config;
use crate::control::Request;
use crate::mavlink::Landed;
use crate::safety::Response;

const H: f64 = 1.2;

fn config() -> Config {
    let mut c = Config::from_toml_str(include_str!("../../config/sim-drone.toml")).unwrap();
    c.safety.link_land_after_s = 3.0;
    c
}

/// A floor at z = 0 and free space above it over [-2, 5]² up to 3 m, 0.1 m voxels.
fn open_map() -> VoxelMap {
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
                    let inside =
                        (-2.0..5.0).contains(&c[0]) && (-2.0..5.0).contains(&c[1]) && c[2] < 3.0;
                    if inside && c[2] > -f64::from(trunc) {
                        block.tsdf[idx] = (c[2] as f32).clamp(-trunc, trunc);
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

fn t(s: f64) -> Timestamp {
    Timestamp::from_ns((s * 1e9) as i64)
}

fn pose(x: f64, y: f64, z: f64, yaw: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(x, y, z),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
    )
}

/// Fresh inputs at `now` with the drone at `p`.
fn inputs(now: Timestamp, p: Isometry3<f64>, armed: bool, connected: bool) -> VehicleInputs {
    let v = p.translation.vector;
    VehicleInputs {
        pose: Some(p),
        velocity_mps: Some(Vector3::zeros()),
        safety: crate::safety::Inputs {
            last_autopilot_heartbeat: Some(now),
            last_pose: Some(now),
            position_m: Some([v.x, v.y, v.z]),
            battery_percent: Some(90.0),
            ..Default::default()
        },
        armed,
        landed: Some(if armed {
            Landed::InAir
        } else {
            Landed::OnGround
        }),
        link_connected: connected,
        last_frame: Some(now),
        ..VehicleInputs::default()
    }
}

fn goto(id: u64, x: f64, y: f64) -> downlink::Body {
    downlink::Body::GoTo(GoTo {
        command_id: id,
        target_m: Some(Vec3 { x, y, z: H }),
        yaw_rad: None,
        speed_mps: 0.0,
    })
}

/// A runtime that has taken off and hovers at (0, 0, H).
fn airborne(map: &VoxelMap) -> (Runtime, f64) {
    let mut rt = Runtime::new(&config());
    let ground = pose(0.0, 0.0, 0.05, 0.0);
    let fx = rt.tick(t(0.0), &inputs(t(0.0), ground, false, true), map);
    assert!(fx.take_off_m.is_none());
    rt.command(t(0.1), &goto(1, 0.5, 0.0), Some(&ground), map);
    let fx = rt.tick(t(0.1), &inputs(t(0.1), ground, false, true), map);
    assert_eq!(fx.acks.len(), 1);
    assert!(fx.acks[0].accepted, "{:?}", fx.acks);
    assert_eq!(fx.take_off_m, Some(H));
    assert_eq!(rt.phase(), Phase::TakingOff);
    let mut now = 0.2;
    let mut p = pose(0.0, 0.0, H, 0.0);
    for _ in 0..400 {
        let fx = rt.tick(t(now), &inputs(t(now), p, true, true), map);
        if let Some(sp) = fx.tick.and_then(|k| k.setpoint) {
            p = pose(
                sp.position_m[0],
                sp.position_m[1],
                sp.position_m[2],
                sp.yaw_rad.unwrap_or(0.0),
            );
        }
        now += 0.05;
        if rt.action() == Some((1, ActionStatus::Succeeded)) {
            return (rt, now);
        }
    }
    panic!("the first goal was not reached: {:?}", rt.action());
}

#[test]
fn a_goto_outside_the_geofence_is_refused_with_its_reason() {
    let map = open_map();
    let mut rt = Runtime::new(&config());
    let p = pose(0.0, 0.0, 0.05, 0.0);
    rt.command(t(0.0), &goto(7, 30.0, 0.0), Some(&p), &map);
    let fx = rt.tick(t(0.0), &inputs(t(0.0), p, false, true), &map);
    assert_eq!(fx.acks.len(), 1);
    let a = &fx.acks[0];
    assert!(!a.accepted);
    assert_eq!(a.reason(), AckReason::OutsideGeofence);
    assert!(a.reason_text.contains("geofence"), "{}", a.reason_text);
    assert!(fx.take_off_m.is_none(), "a refused goal does not take off");
    // Into unobserved space: unsafe, with what is missing.
    rt.command(t(0.1), &goto(8, 4.0, 4.0), Some(&p), &map);
    rt.command(t(0.1), &goto(9, -6.0, 0.0), Some(&p), &map);
    let fx = rt.tick(t(0.1), &inputs(t(0.1), p, false, true), &map);
    assert_eq!(fx.acks.len(), 2);
    assert!(fx.acks.iter().all(|a| !a.accepted), "{:?}", fx.acks);
}

#[test]
fn a_goto_on_the_ground_takes_off_first_then_flies_and_is_reached() {
    let map = open_map();
    let (rt, _) = airborne(&map);
    assert_eq!(rt.phase(), Phase::Airborne);
}

#[test]
fn a_scan_turns_through_four_angles_and_waits_for_each_view() {
    let map = open_map();
    let (mut rt, mut now) = airborne(&map);
    let mut p = pose(0.5, 0.0, H, 0.3);
    rt.command(
        t(now),
        &downlink::Body::Scan(Scan { command_id: 2 }),
        Some(&p),
        &map,
    );
    let mut views = Vec::new();
    let mut graph = None;
    for _ in 0..2000 {
        let fx = rt.tick(t(now), &inputs(t(now), p, true, true), &map);
        graph = fx.topo.or(graph);
        if let Some(sp) = fx.tick.and_then(|k| k.setpoint) {
            p = pose(
                sp.position_m[0],
                sp.position_m[1],
                sp.position_m[2],
                sp.yaw_rad.unwrap(),
            );
        }
        if let Some(w) = rt.scan_want() {
            assert_eq!(w.command_id, 2);
            assert_eq!(w.index as usize, views.len());
            views.push(p.rotation.euler_angles().2);
            rt.scan_view_taken(2, w.index);
        }
        now += 0.05;
        if rt.action() == Some((2, ActionStatus::Succeeded)) {
            break;
        }
    }
    assert_eq!(rt.action(), Some((2, ActionStatus::Succeeded)));
    assert_eq!(views.len(), 4);
    // Turning in place is no arrival: no visit counted, so the graph did not change.
    assert_eq!(graph, None, "the scan changed the graph");
    for (i, y) in views.iter().enumerate() {
        let want = 0.3 + i as f64 * FRAC_PI_2;
        assert!(
            crate::keyframe::angle_difference(*y, want).abs() < 0.07,
            "view {i} at {y}"
        );
    }
}

#[test]
fn a_scan_whose_heading_never_reaches_a_view_fails_with_the_angles_instead_of_hanging() {
    let map = open_map();
    let (mut rt, mut now) = airborne(&map);
    // The drone stays at its heading whatever it is told (a yaw that does not follow).
    let p = pose(0.5, 0.0, H, 0.3);
    rt.command(
        t(now),
        &downlink::Body::Scan(Scan { command_id: 2 }),
        Some(&p),
        &map,
    );
    let started = now;
    let mut alerts = Vec::new();
    while now - started < 40.0 {
        let fx = rt.tick(t(now), &inputs(t(now), p, true, true), &map);
        alerts.extend(fx.alerts);
        if let Some(w) = rt.scan_want() {
            rt.scan_view_taken(2, w.index);
        }
        now += 0.05;
        if rt.action() != Some((2, ActionStatus::Running)) {
            break;
        }
    }
    assert_eq!(rt.action(), Some((2, ActionStatus::Failed)));
    let failed_after = now - started;
    assert!(
        (30.0..31.0).contains(&failed_after),
        "failed after {failed_after} s"
    );
    assert!(
        alerts
            .iter()
            .any(|a| a.text.contains("scan angle 90° not reached") && a.text.contains("at 17°")),
        "{alerts:?}"
    );
    // The drone holds where it is and takes the next command.
    assert_eq!(rt.phase(), Phase::Airborne);
}

#[test]
fn losing_the_server_holds_within_a_second_then_lands() {
    let map = open_map();
    let (mut rt, mut now) = airborne(&map);
    let p = pose(0.5, 0.0, H, 0.0);
    rt.command(t(now), &goto(3, 3.0, 0.0), Some(&p), &map);
    let fx = rt.tick(t(now), &inputs(t(now), p, true, true), &map);
    assert!(fx.acks[0].accepted);
    let lost = now;
    let mut held_at = None;
    let mut land_at = None;
    let mut alerts = Vec::new();
    while now < lost + 5.0 {
        now += 0.05;
        let fx = rt.tick(t(now), &inputs(t(now), p, true, false), &map);
        alerts.extend(fx.alerts);
        let d = fx.decision.unwrap();
        if held_at.is_none() && d.response == Response::PauseInPlace {
            held_at = Some(now);
            assert_eq!(fx.state.unwrap().mode(), ControlMode::Holding);
        }
        if fx.tick.is_some_and(|k| k.request == Some(Request::Land)) {
            land_at = Some(now);
            break;
        }
    }
    let held_at = held_at.expect("held");
    assert!(held_at - lost <= 1.0, "held after {} s", held_at - lost);
    let land_at = land_at.expect("landed");
    assert!(
        (land_at - lost - 3.0).abs() < 0.2,
        "land after {} s",
        land_at - lost
    );
    assert_eq!(rt.phase(), Phase::Landing);
    assert!(
        alerts.iter().any(|a| a.text.contains("action hold")),
        "{alerts:?}"
    );
    assert!(
        alerts.iter().any(|a| a.text.contains("action land")),
        "{alerts:?}"
    );
    // The goal failed, and an alert says so.
    assert_eq!(rt.action().map(|a| a.1), Some(ActionStatus::Failed));
    assert!(
        alerts
            .iter()
            .any(|a| a.text.contains("previous action failed"))
    );
    // Touch-down: landed.
    let fx = rt.tick(
        t(now + 1.0),
        &inputs(t(now + 1.0), pose(0.5, 0.0, 0.0, 0.0), false, false),
        &map,
    );
    assert_eq!(rt.phase(), Phase::Ground { landed: true });
    assert_eq!(fx.state.unwrap().mode(), ControlMode::Landed);
}

#[test]
fn after_an_emergency_stop_commands_are_refused() {
    let map = open_map();
    let mut rt = Runtime::new(&config());
    let p = pose(0.0, 0.0, 0.05, 0.0);
    rt.command(
        t(0.0),
        &downlink::Body::Estop(EStop { command_id: 1 }),
        Some(&p),
        &map,
    );
    rt.command(t(0.0), &goto(2, 0.5, 0.0), Some(&p), &map);
    let fx = rt.tick(t(0.0), &inputs(t(0.0), p, false, true), &map);
    assert!(fx.acks[0].accepted);
    assert_eq!(fx.acks[1].reason(), AckReason::Estopped);
    assert_eq!(fx.state.unwrap().mode(), ControlMode::Estopped);
}

// ---- the rover: Nav2 goals, holds, the servo and rotate scans ----

use crate::ros2::Nav2Event;
use crate::ros2::nav2::{Nav2Failure, Nav2Feedback, Nav2Outcome};

fn rover_config(servo: bool) -> Config {
    let mut c = Config::from_toml_str(include_str!("../../config/sim-rover.toml")).unwrap();
    c.safety.link_land_after_s = 3.0;
    if !servo {
        c.servo.enabled = false;
        c.scan.mode = None;
    }
    c
}

/// Fresh rover inputs at `now` at `p`, the servo at `servo_rad`.
fn rover_inputs(now: Timestamp, p: Isometry3<f64>, servo_rad: Option<f64>) -> VehicleInputs {
    VehicleInputs {
        armed: true,
        landed: None,
        servo_rad,
        ..inputs(now, p, true, true)
    }
}

fn rover_goto(id: u64, x: f64, y: f64) -> downlink::Body {
    downlink::Body::GoTo(GoTo {
        command_id: id,
        target_m: Some(Vec3 { x, y, z: 0.0 }),
        yaw_rad: None,
        speed_mps: 0.0,
    })
}

fn feedback(remaining: f64) -> Nav2Event {
    Nav2Event::Feedback(Nav2Feedback {
        current: [0.0, 0.0, 0.0],
        distance_remaining: remaining,
        navigation_time_s: 1.0,
        recoveries: 0,
    })
}

#[test]
fn a_rover_goto_becomes_a_nav2_goal_whose_result_ends_the_action() {
    let map = open_map();
    let mut rt = Runtime::new(&rover_config(true));
    let p = pose(0.0, 0.0, 0.0, 0.0);
    rt.tick(t(0.0), &rover_inputs(t(0.0), p, Some(0.0)), &map);
    rt.command(t(0.1), &rover_goto(1, 1.5, 1.5), Some(&p), &map);
    let fx = rt.tick(t(0.1), &rover_inputs(t(0.1), p, Some(0.0)), &map);
    assert!(fx.acks[0].accepted, "{:?}", fx.acks);
    assert!(
        fx.take_off_m.is_none() && fx.tick.is_none(),
        "a rover does not fly"
    );
    let Some(NavRequest::Goal { x, y, yaw_rad }) = fx.nav else {
        panic!("no Nav2 goal: {:?}", fx.nav)
    };
    assert!(
        (x - 1.5).abs() < 0.11 && (y - 1.5).abs() < 0.11,
        "({x}, {y})"
    );
    // No yaw asked: it faces the way it drives.
    assert!(
        (yaw_rad - std::f64::consts::FRAC_PI_4).abs() < 0.1,
        "{yaw_rad}"
    );
    assert_eq!(fx.state.unwrap().mode(), ControlMode::Autonomous);
    // Sent once, then tracked.
    rt.nav_event(t(0.2), &Nav2Event::Accepted);
    rt.nav_event(t(0.3), &feedback(1.7));
    let fx = rt.tick(t(0.3), &rover_inputs(t(0.3), p, Some(0.0)), &map);
    assert_eq!(fx.nav, None);
    assert_eq!(rt.action(), Some((1, ActionStatus::Running)));
    assert_eq!(rt.nav_remaining_m(), Some(1.7));
    let there = pose(1.5, 1.5, 0.0, 0.8);
    rt.tick(t(5.0), &rover_inputs(t(5.0), there, Some(0.0)), &map);
    rt.nav_event(t(5.0), &Nav2Event::Done(Nav2Outcome::Reached));
    let fx = rt.tick(t(5.1), &rover_inputs(t(5.1), there, Some(0.0)), &map);
    assert_eq!(rt.action(), Some((1, ActionStatus::Succeeded)));
    assert_eq!(fx.state.unwrap().mode(), ControlMode::Idle);
    // The graph gained the goal's node.
    assert!(
        fx.topo.is_some_and(|g| g.nodes.iter().any(|n| n.x_m > 1.0)),
        "the reached goal is in the graph"
    );
    // Into the unobserved: refused, and Nav2 hears nothing.
    rt.command(t(5.2), &rover_goto(2, 6.0, 1.5), Some(&there), &map);
    let fx = rt.tick(t(5.2), &rover_inputs(t(5.2), there, Some(0.0)), &map);
    assert!(!fx.acks[0].accepted, "{:?}", fx.acks);
    assert_eq!(fx.nav, None);
}

/// The server holds the robot after a failed move, then sends the next one: the new goal is
/// the instruction to go on, not a goal that waits for a `Resume`.
#[test]
fn a_new_goal_after_a_hold_goes_without_a_resume() {
    let map = open_map();
    let mut rt = Runtime::new(&rover_config(true));
    let p = pose(0.0, 0.0, 0.0, 0.0);
    rt.command(
        t(0.0),
        &downlink::Body::Hold(gta_proto::wire::Hold { command_id: 1 }),
        Some(&p),
        &map,
    );
    let fx = rt.tick(t(0.0), &rover_inputs(t(0.0), p, Some(0.0)), &map);
    assert_eq!(fx.state.unwrap().mode(), ControlMode::Holding);
    rt.command(t(0.5), &rover_goto(2, 2.0, 0.0), Some(&p), &map);
    let fx = rt.tick(t(0.5), &rover_inputs(t(0.5), p, Some(0.0)), &map);
    assert!(fx.acks[0].accepted, "{:?}", fx.acks);
    assert!(
        matches!(fx.nav, Some(NavRequest::Goal { x, .. }) if (x - 2.0).abs() < 0.11),
        "{:?}",
        fx.nav
    );
    assert_eq!(rt.action(), Some((2, ActionStatus::Running)));
}

#[test]
fn a_rover_hold_cancels_the_nav2_goal_and_resume_sends_it_again_and_an_abort_fails_with_nav2s_error()
 {
    let map = open_map();
    let mut rt = Runtime::new(&rover_config(true));
    let p = pose(0.0, 0.0, 0.0, 0.0);
    rt.command(t(0.0), &rover_goto(1, 2.0, 0.0), Some(&p), &map);
    let fx = rt.tick(t(0.0), &rover_inputs(t(0.0), p, Some(0.0)), &map);
    assert!(matches!(fx.nav, Some(NavRequest::Goal { .. })));
    rt.command(
        t(0.5),
        &downlink::Body::Hold(gta_proto::wire::Hold { command_id: 2 }),
        Some(&p),
        &map,
    );
    let fx = rt.tick(t(0.5), &rover_inputs(t(0.5), p, Some(0.0)), &map);
    assert_eq!(fx.nav, Some(NavRequest::Cancel));
    assert_eq!(rt.action(), Some((1, ActionStatus::Held)));
    assert_eq!(fx.state.unwrap().mode(), ControlMode::Holding);
    // Nav2's answer to our cancel does not end the goal.
    rt.nav_event(
        t(0.6),
        &Nav2Event::Done(Nav2Outcome::Failed {
            failure: Nav2Failure::Canceled,
            error_code: 0,
            reason: "canceled".into(),
        }),
    );
    let fx = rt.tick(t(0.7), &rover_inputs(t(0.7), p, Some(0.0)), &map);
    assert_eq!(fx.nav, None, "nothing more while held");
    assert_eq!(rt.action(), Some((1, ActionStatus::Held)));
    rt.command(
        t(1.0),
        &downlink::Body::Resume(gta_proto::wire::Resume { command_id: 3 }),
        Some(&p),
        &map,
    );
    let fx = rt.tick(t(1.0), &rover_inputs(t(1.0), p, Some(0.0)), &map);
    assert!(
        matches!(fx.nav, Some(NavRequest::Goal { x, .. }) if (x - 2.0).abs() < 0.11),
        "{:?}",
        fx.nav
    );
    // Nav2 gives up: a failed action with Nav2's reason, and an alert.
    rt.nav_event(
        t(2.0),
        &Nav2Event::Done(Nav2Outcome::Failed {
            failure: Nav2Failure::Aborted,
            error_code: 203,
            reason: "no valid path".into(),
        }),
    );
    let fx = rt.tick(t(2.0), &rover_inputs(t(2.0), p, Some(0.0)), &map);
    assert_eq!(rt.action(), Some((1, ActionStatus::Failed)));
    let failed = fx
        .alerts
        .iter()
        .find(|a| a.text.contains("previous action failed"))
        .expect("an alert");
    assert!(
        failed.text.contains("no valid path") && failed.text.contains("203"),
        "{}",
        failed.text
    );
    // Stop cancels a running goal for good.
    rt.command(t(3.0), &rover_goto(4, 2.0, 0.0), Some(&p), &map);
    let fx = rt.tick(t(3.0), &rover_inputs(t(3.0), p, Some(0.0)), &map);
    assert!(matches!(fx.nav, Some(NavRequest::Goal { .. })));
    rt.command(
        t(3.5),
        &downlink::Body::Stop(gta_proto::wire::Stop { command_id: 5 }),
        Some(&p),
        &map,
    );
    let fx = rt.tick(t(3.5), &rover_inputs(t(3.5), p, Some(0.0)), &map);
    assert_eq!(fx.nav, Some(NavRequest::Cancel));
    assert_eq!(rt.action(), Some((4, ActionStatus::Cancelled)));
    // A rover cannot land.
    rt.command(
        t(4.0),
        &downlink::Body::Land(gta_proto::wire::Land { command_id: 6 }),
        Some(&p),
        &map,
    );
    let fx = rt.tick(t(4.0), &rover_inputs(t(4.0), p, Some(0.0)), &map);
    assert_eq!(fx.acks[0].reason(), AckReason::NotSupported);
}

#[test]
fn a_rover_losing_the_server_or_the_camera_holds_its_goal_and_stops_for_good_later() {
    let map = open_map();
    let mut rt = Runtime::new(&rover_config(true));
    let p = pose(0.0, 0.0, 0.0, 0.0);
    rt.command(t(0.0), &rover_goto(1, 2.0, 0.0), Some(&p), &map);
    let fx = rt.tick(t(0.0), &rover_inputs(t(0.0), p, Some(0.0)), &map);
    assert!(matches!(fx.nav, Some(NavRequest::Goal { .. })));
    // The camera goes stale: hold (the goal is cancelled at Nav2), then back.
    let mut now = 0.0;
    let mut cancelled_at = None;
    while now < 3.0 {
        now += 0.05;
        let v = VehicleInputs {
            last_frame: Some(t(0.0)),
            ..rover_inputs(t(now), p, Some(0.0))
        };
        let fx = rt.tick(t(now), &v, &map);
        if fx.nav == Some(NavRequest::Cancel) {
            cancelled_at = Some(now);
            break;
        }
    }
    let cancelled_at = cancelled_at.expect("the stale camera holds");
    assert!(cancelled_at <= 1.6, "held after {cancelled_at} s");
    assert_eq!(rt.action(), Some((1, ActionStatus::Held)));
    now += 0.05;
    let fx = rt.tick(t(now), &rover_inputs(t(now), p, Some(0.0)), &map);
    assert!(
        matches!(fx.nav, Some(NavRequest::Goal { .. })),
        "{:?}",
        fx.nav
    );
    // The server goes: hold at once, stop for good after link_land_after_s (no landing).
    let lost = now;
    let (mut held, mut stopped) = (None, None);
    let mut alerts = Vec::new();
    while now < lost + 5.0 {
        now += 0.05;
        let v = VehicleInputs {
            link_connected: false,
            ..rover_inputs(t(now), p, Some(0.0))
        };
        let fx = rt.tick(t(now), &v, &map);
        alerts.extend(fx.alerts);
        assert!(fx.tick.is_none() && fx.take_off_m.is_none());
        if held.is_none() && fx.nav == Some(NavRequest::Cancel) {
            held = Some(now);
        }
        if rt.action() == Some((1, ActionStatus::Failed)) {
            stopped = Some(now);
            break;
        }
    }
    assert!(held.expect("held") - lost <= 1.0);
    let stopped = stopped.expect("the goal ends");
    assert!(
        (stopped - lost - 3.0).abs() < 0.2,
        "after {} s",
        stopped - lost
    );
    assert!(
        alerts.iter().any(|a| a.text.contains("action hold")),
        "{alerts:?}"
    );
}

#[test]
fn a_rover_scan_sweeps_the_servo_through_four_angles_then_looks_ahead_again() {
    let map = open_map();
    let mut rt = Runtime::new(&rover_config(true));
    let p = pose(0.5, 0.0, 0.0, 0.3);
    rt.tick(t(0.0), &rover_inputs(t(0.0), p, Some(0.0)), &map);
    rt.command(
        t(0.0),
        &downlink::Body::Scan(Scan { command_id: 2 }),
        Some(&p),
        &map,
    );
    let mut servo = 0.0;
    let mut now = 0.05;
    let mut views = Vec::new();
    for _ in 0..2000 {
        let fx = rt.tick(t(now), &rover_inputs(t(now), p, Some(servo)), &map);
        assert_eq!(fx.nav, None, "the base stays put");
        let cmd = fx.servo_rad.expect("a servo command every tick");
        // The servo moves 1.5 rad/s toward its command.
        let step = 1.5 * 0.05;
        let err = cmd - servo;
        servo = if err.abs() <= step {
            cmd
        } else {
            servo + step.copysign(err)
        };
        if let Some(w) = rt.scan_want() {
            assert_eq!(w.index as usize, views.len());
            views.push(servo);
            rt.scan_view_taken(2, w.index);
        }
        now += 0.05;
        if rt.action() == Some((2, ActionStatus::Succeeded)) {
            break;
        }
    }
    assert_eq!(rt.action(), Some((2, ActionStatus::Succeeded)));
    assert_eq!(views.len(), 4);
    for (i, a) in views.iter().enumerate() {
        let want = i as f64 * FRAC_PI_2;
        assert!(
            crate::keyframe::angle_difference(*a, want).abs() < 0.07,
            "view {i} at servo {a}"
        );
    }
    let fx = rt.tick(t(now), &rover_inputs(t(now), p, Some(servo)), &map);
    assert_eq!(fx.servo_rad, Some(0.0), "back to looking ahead");
}

#[test]
fn a_rover_without_a_servo_scans_by_nav2_turns_in_place() {
    let map = open_map();
    let mut rt = Runtime::new(&rover_config(false));
    let mut p = pose(0.5, 0.0, 0.0, 0.3);
    rt.tick(t(0.0), &rover_inputs(t(0.0), p, None), &map);
    rt.command(
        t(0.0),
        &downlink::Body::Scan(Scan { command_id: 2 }),
        Some(&p),
        &map,
    );
    let mut now = 0.05;
    let mut turns = Vec::new();
    let mut views = Vec::new();
    for _ in 0..2000 {
        let fx = rt.tick(t(now), &rover_inputs(t(now), p, None), &map);
        assert_eq!(fx.servo_rad, None);
        if let Some(NavRequest::Goal { x, y, yaw_rad }) = fx.nav {
            // Nav2 turns it there at once (within its tolerance) and says so.
            assert!((x - 0.5).abs() < 1e-9 && y.abs() < 1e-9, "({x}, {y})");
            turns.push(yaw_rad);
            p = pose(0.5, 0.0, 0.0, yaw_rad + 0.1);
            rt.nav_event(t(now), &Nav2Event::Accepted);
            rt.nav_event(t(now), &Nav2Event::Done(Nav2Outcome::Reached));
        }
        if let Some(w) = rt.scan_want() {
            assert_eq!(w.index as usize, views.len());
            views.push(p.rotation.euler_angles().2);
            rt.scan_view_taken(2, w.index);
        }
        now += 0.05;
        if rt.action() == Some((2, ActionStatus::Succeeded)) {
            break;
        }
    }
    assert_eq!(rt.action(), Some((2, ActionStatus::Succeeded)));
    assert_eq!(turns.len(), 4, "{turns:?}");
    assert_eq!(views.len(), 4);
    for (i, y) in turns.iter().enumerate() {
        let want = 0.3 + i as f64 * FRAC_PI_2;
        assert!(
            crate::keyframe::angle_difference(*y, want).abs() < 1e-9,
            "turn {i} to {y}"
        );
    }
    // A turn Nav2 cannot make fails the scan with its reason.
    rt.command(
        t(now),
        &downlink::Body::Scan(Scan { command_id: 3 }),
        Some(&p),
        &map,
    );
    let fx = rt.tick(t(now), &rover_inputs(t(now), p, None), &map);
    assert!(matches!(fx.nav, Some(NavRequest::Goal { .. })));
    rt.nav_event(
        t(now),
        &Nav2Event::Done(Nav2Outcome::Failed {
            failure: Nav2Failure::Aborted,
            error_code: 105,
            reason: "the controller failed".into(),
        }),
    );
    let fx = rt.tick(t(now + 0.05), &rover_inputs(t(now + 0.05), p, None), &map);
    assert_eq!(rt.action(), Some((3, ActionStatus::Failed)));
    assert!(
        fx.alerts
            .iter()
            .any(|a| a.text.contains("turning in place") && a.text.contains("controller")),
        "{:?}",
        fx.alerts
    );
}

#[test]
fn the_camera_rate_is_counted_over_a_second_and_the_state_carries_it_with_the_reconnects() {
    let mut m = RateMeter::new(t(0.0));
    assert_eq!(m.update(t(0.0), 100), 0.0, "nothing measured yet");
    assert_eq!(m.update(t(0.5), 107), 0.0, "under a second");
    assert!((m.update(t(1.0), 115) - 15.0).abs() < 1e-4);
    assert!(
        (m.update(t(1.9), 200) - 15.0).abs() < 1e-4,
        "the last full second"
    );
    assert!((m.update(t(2.5), 200) - 56.666_668).abs() < 1e-3);
    assert_eq!(m.update(t(4.0), 200), 0.0, "stopped: 0 Hz");

    let map = open_map();
    let mut rt = Runtime::new(&config());
    let p = pose(0.0, 0.0, 0.0, 0.0);
    let vin = VehicleInputs {
        camera_rate_hz: 14.5,
        camera_reconnects: 3,
        ..inputs(t(0.0), p, false, true)
    };
    let st = rt.tick(t(0.0), &vin, &map).state.unwrap();
    assert_eq!(st.camera_rate_hz, 14.5);
    assert_eq!(st.camera_reconnects, 3);
}
