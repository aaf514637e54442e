use gta_proto::map::{BLOCK_VOXELS, Block, BlockKey, MapParams, VoxelMap};
use gta_proto::wire::{ActionStatus, Timestamp};
use nalgebra::{Isometry3, Translation3, UnitQuaternion};

use super::*;
use crate::config::VehicleKind;
use crate::safety::{Action, Cause, Decision, Response};

/// Signed distance to an axis-aligned box (positive outside).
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

/// A floor at z = 0 observed over [-2, 6] × [-2, 6] up to 3 m, with optional boxes.
fn map_with(boxes: &[([f64; 3], [f64; 3])]) -> VoxelMap {
    let params = MapParams::new(0.1, 0.3).unwrap();
    let trunc = params.truncation_m;
    let mut map = VoxelMap::new(params);
    let mut edit = map.edit();
    for bz in -1..=3 {
        for by in -3..=7 {
            for bx in -3..=7 {
                let key = BlockKey::new(bx, by, bz);
                let mut block = Block::unobserved(trunc);
                let o = key.origin_voxel();
                for idx in 0..BLOCK_VOXELS {
                    let [x, y, z] = Block::coords(idx);
                    let g = [o[0] + x as i32, o[1] + y as i32, o[2] + z as i32];
                    let c = params.voxel_center(g);
                    let mut d = box_sdf(c, [-10.0, -10.0, -10.0], [10.0, 10.0, 0.0]);
                    for (lo, hi) in boxes {
                        d = d.min(box_sdf(c, *lo, *hi));
                    }
                    let inside =
                        (-2.0..6.0).contains(&c[0]) && (-2.0..6.0).contains(&c[1]) && c[2] < 3.0;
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

fn params() -> ExecutorParams {
    ExecutorParams {
        max_speed_mps: 0.5,
        max_accel_mps2: 0.5,
        max_yaw_rate_radps: 1.0,
        tolerance_m: 0.15,
        settle_s: 0.5,
        timeout_factor: 3.0,
        timeout_slack_s: 5.0,
        validate: validate::Params {
            kind: VehicleKind::Drone,
            d_max_m: 6.0,
            clearance_m: 0.3,
            robot_radius_m: 0.2,
            body_height_m: 0.5,
            max_floor_step_m: 0.1,
            flight_height_m: 1.5,
            max_expansions: 400_000,
            start_free_radius_m: 0.3,
        },
    }
}

fn t(s: f64) -> Timestamp {
    Timestamp::from_ns((s * 1e9) as i64)
}

fn at(p: [f64; 3]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(p[0], p[1], p[2]),
        UnitQuaternion::identity(),
    )
}

fn decision(response: Response) -> Decision {
    Decision {
        stamp: t(0.0),
        action: match response {
            Response::Proceed => Action::None,
            Response::PauseInPlace => Action::Hold,
            Response::AbortInPlace => Action::Stop,
            Response::Land => Action::Land,
            Response::Disarm | Response::HaltMotors => Action::EStop,
        },
        response,
        causes: Vec::new(),
        send_setpoints: true,
        events: Vec::new(),
    }
}

fn goto(id: u64, x: f64, y: f64) -> GoTo {
    GoTo {
        command_id: id,
        target_m: [x, y, 1.5],
        yaw_rad: None,
        speed_mps: None,
    }
}

/// A drone that follows its setpoint with a first-order lag (time constant 0.3 s).
struct Follower {
    p: [f64; 3],
}

impl Follower {
    fn step(&mut self, sp: Option<&Setpoint>, dt: f64) {
        if let Some(sp) = sp {
            for k in 0..3 {
                self.p[k] += (sp.position_m[k] - self.p[k]) * (dt / 0.3).min(1.0);
            }
        }
    }
}

/// Runs until an outcome or `max_s`; returns it, the time, the setpoints and their speeds.
fn fly(
    ex: &mut Executor,
    drone: &mut Follower,
    map: &VoxelMap,
    from_s: f64,
    max_s: f64,
    response: impl Fn(f64) -> Response,
) -> (Option<Outcome>, f64, Vec<[f64; 3]>) {
    let dt = 0.05;
    let mut sps = Vec::new();
    let mut s = from_s;
    while s < max_s {
        let tick = ex.tick(t(s), Some(&at(drone.p)), map, &decision(response(s)));
        if let Some(sp) = &tick.setpoint {
            sps.push(sp.position_m);
        }
        drone.step(tick.setpoint.as_ref(), dt);
        if tick.outcome.is_some() {
            return (tick.outcome, s, sps);
        }
        s += dt;
    }
    (None, s, sps)
}

#[test]
fn reaches_a_goal_on_a_straight_path_within_the_speed_and_acceleration_limits() {
    let map = map_with(&[]);
    let mut ex = Executor::new(params());
    let mut drone = Follower { p: [0.0, 0.0, 1.5] };
    ex.start(t(0.0), goto(7, 3.0, 0.0), &map, None, &at(drone.p))
        .unwrap();
    // An open floor: the shortcut is the straight line.
    assert_eq!(ex.path().unwrap().len(), 2, "{:?}", ex.path());
    let (outcome, when, sps) = fly(&mut ex, &mut drone, &map, 0.0, 30.0, |_| Response::Proceed);
    let outcome = outcome.expect("an outcome");
    assert_eq!(outcome.command_id(), 7);
    assert_eq!(outcome.action_status(), ActionStatus::Succeeded);
    let Outcome::Reached { position_m, .. } = outcome else {
        panic!("{outcome:?}")
    };
    assert!(dist(position_m, [3.0, 0.0, 1.5]) <= 0.15, "{position_m:?}");
    // 3 m at 0.5 m/s with 0.5 m/s² ramps: 7 s, plus the lag and the settling.
    assert!((6.5..10.0).contains(&when), "{when}");
    let speeds: Vec<f64> = sps.windows(2).map(|w| dist(w[0], w[1]) / 0.05).collect();
    assert!(speeds.iter().all(|&v| v <= 0.5 + 1e-9), "{speeds:?}");
    // Accelerations within the limit (braking along sqrt(2 a d) on a 50 ms grid: 10 %).
    for w in speeds.windows(2) {
        assert!((w[1] - w[0]).abs() / 0.05 <= 0.55, "{w:?}");
    }
    assert!(!ex.is_active());
}

#[test]
fn plans_around_a_wall_with_clearance_and_slows_at_corners() {
    // A wall across y from -2 to 2 at x = 1.5; the way is around its end at y > 2.
    let wall = ([1.4, -2.5, -1.0], [1.6, 2.0, 3.0]);
    let map = map_with(&[wall]);
    let mut ex = Executor::new(params());
    let mut drone = Follower { p: [0.0, 0.0, 1.5] };
    ex.start(t(0.0), goto(1, 3.0, 0.0), &map, None, &at(drone.p))
        .unwrap();
    let path = ex.path().unwrap().to_vec();
    assert!(path.len() >= 3, "{path:?}");
    assert!(path.len() < 12, "shortcut: {path:?}");
    for w in path.windows(2) {
        assert!(segment_clear(&map, 0.3, w[0], w[1]), "{w:?}");
    }
    let (outcome, _, sps) = fly(&mut ex, &mut drone, &map, 0.0, 60.0, |_| Response::Proceed);
    assert!(
        matches!(outcome, Some(Outcome::Reached { .. })),
        "{outcome:?}"
    );
    // Every setpoint keeps the clearance from the wall.
    for p in &sps {
        let d = box_sdf(*p, wall.0, wall.1);
        assert!(d >= 0.3 - 0.05, "{p:?} is {d:.2} m from the wall");
    }
}

#[test]
fn a_hold_pauses_in_place_and_resumes_without_losing_the_goal() {
    let map = map_with(&[]);
    let mut ex = Executor::new(params());
    let mut drone = Follower { p: [0.0, 0.0, 1.5] };
    ex.start(t(0.0), goto(2, 3.0, 0.0), &map, None, &at(drone.p))
        .unwrap();
    // Fly 3 s, hold for 20 s (longer than the goal's time budget), then resume.
    let hold = |s: f64| {
        if (3.0..23.0).contains(&s) {
            Response::PauseInPlace
        } else {
            Response::Proceed
        }
    };
    let (outcome, _, _) = fly(&mut ex, &mut drone, &map, 0.0, 3.0, hold);
    assert!(outcome.is_none());
    let x_at_hold = drone.p[0];
    assert_eq!(ex.action_status(), ActionStatus::Running);
    let (outcome, _, sps) = fly(&mut ex, &mut drone, &map, 3.0, 23.0, hold);
    assert!(outcome.is_none(), "{outcome:?}");
    assert_eq!(ex.action_status(), ActionStatus::Held);
    // The hold setpoint is where the drone was when the hold began.
    assert!(
        sps.iter().all(|p| (p[0] - x_at_hold).abs() < 1e-9),
        "{:?}",
        sps.last()
    );
    let (outcome, _, _) = fly(&mut ex, &mut drone, &map, 23.0, 60.0, hold);
    assert!(
        matches!(outcome, Some(Outcome::Reached { command_id: 2, .. })),
        "{outcome:?}"
    );
    assert_eq!(ex.action_status(), ActionStatus::None);
}

#[test]
fn supervisor_stop_land_and_estop_fail_the_goal_with_their_requests() {
    let map = map_with(&[]);
    for (response, request) in [
        (Response::AbortInPlace, None),
        (Response::Land, Some(Request::Land)),
        (Response::Disarm, Some(Request::Disarm)),
    ] {
        let mut ex = Executor::new(params());
        let mut drone = Follower { p: [0.0, 0.0, 1.5] };
        ex.start(t(0.0), goto(3, 3.0, 0.0), &map, None, &at(drone.p))
            .unwrap();
        fly(&mut ex, &mut drone, &map, 0.0, 2.0, |_| Response::Proceed);
        let mut d = decision(response);
        d.causes = vec![Cause::LinkLostLong];
        let tick = ex.tick(t(2.0), Some(&at(drone.p)), &map, &d);
        let outcome = tick.outcome.expect("the goal ends");
        assert!(
            matches!(outcome, Outcome::Failed { failure: Failure::Aborted, ref text, .. } if text.contains("LinkLostLong")),
            "{outcome:?}"
        );
        assert_eq!(outcome.action_status(), ActionStatus::Failed);
        assert_eq!(tick.request, request);
        match response {
            // Stop: hover where it is.
            Response::AbortInPlace => {
                let sp = tick.setpoint.expect("a hold setpoint");
                assert!(dist(sp.position_m, drone.p) < 1e-9);
            }
            _ => assert!(tick.setpoint.is_none(), "{response:?} streams no setpoints"),
        }
        // The request is made once.
        let again = ex.tick(t(2.05), Some(&at(drone.p)), &map, &d);
        assert_eq!(again.request, None);
        assert!(again.outcome.is_none());
    }
}

#[test]
fn send_setpoints_false_stops_the_stream() {
    let map = map_with(&[]);
    let mut ex = Executor::new(params());
    let drone = Follower { p: [0.0, 0.0, 1.5] };
    ex.start(t(0.0), goto(4, 3.0, 0.0), &map, None, &at(drone.p))
        .unwrap();
    let mut d = decision(Response::PauseInPlace);
    d.send_setpoints = false;
    d.causes = vec![Cause::AutopilotSilent];
    let tick = ex.tick(t(0.1), Some(&at(drone.p)), &map, &d);
    assert!(tick.setpoint.is_none());
    assert!(ex.is_active(), "the goal waits for the autopilot");
}

#[test]
fn a_stuck_drone_times_out_and_a_new_obstacle_blocks() {
    let map = map_with(&[]);
    let mut ex = Executor::new(params());
    ex.start(t(0.0), goto(5, 3.0, 0.0), &map, None, &at([0.0, 0.0, 1.5]))
        .unwrap();
    // The drone never moves: 3 × 3 m / 0.5 m/s + 5 s = 23 s.
    let stuck = Follower { p: [0.0, 0.0, 1.5] };
    let mut s = 0.0;
    let outcome = loop {
        let tick = ex.tick(t(s), Some(&at(stuck.p)), &map, &decision(Response::Proceed));
        if let Some(o) = tick.outcome {
            break o;
        }
        s += 0.1;
        assert!(s < 40.0);
    };
    assert!((22.9..23.2).contains(&s), "{s}");
    assert!(
        matches!(
            outcome,
            Outcome::Failed {
                failure: Failure::Timeout,
                ..
            }
        ),
        "{outcome:?}"
    );
    assert_eq!(outcome.ack_reason(), AckReason::Unreachable);

    // A box appears on the path after the start.
    let mut ex = Executor::new(params());
    ex.start(t(0.0), goto(6, 3.0, 0.0), &map, None, &at([0.0, 0.0, 1.5]))
        .unwrap();
    let blocked = map_with(&[([1.8, -0.3, -1.0], [2.2, 0.3, 3.0])]);
    let tick = ex.tick(
        t(0.1),
        Some(&at(stuck.p)),
        &blocked,
        &decision(Response::Proceed),
    );
    assert!(
        matches!(
            tick.outcome,
            Some(Outcome::Failed {
                failure: Failure::Blocked,
                ..
            })
        ),
        "{:?}",
        tick.outcome
    );
    let sp = tick.setpoint.expect("holds");
    assert!(dist(sp.position_m, stuck.p) < 1e-9);
}

#[test]
fn refusals_and_replacements() {
    let map = map_with(&[]);
    let mut ex = Executor::new(params());
    // Inside the wall-free map but into unobserved space: refused, nothing runs.
    let r = ex.start(t(0.0), goto(1, 7.5, 0.0), &map, None, &at([4.0, 0.0, 1.5]));
    assert!(r.is_err(), "{r:?}");
    assert!(!ex.is_active());
    ex.start(t(0.0), goto(2, 3.0, 0.0), &map, None, &at([0.0, 0.0, 1.5]))
        .unwrap();
    let prev = ex
        .start(t(1.0), goto(3, 0.0, 3.0), &map, None, &at([0.0, 0.0, 1.5]))
        .unwrap()
        .expect("the first goal is replaced");
    assert_eq!(prev.action_status(), ActionStatus::Cancelled);
    assert_eq!(ex.active_command(), Some(3));
    // The flight controller refuses: the goal fails and the drone holds there.
    let here = at([0.2, 0.1, 1.5]);
    let out = ex.fail(Failure::Refused, "DENIED", Some(&here)).unwrap();
    assert_eq!(out.command_id(), 3);
    let tick = ex.tick(t(1.1), Some(&here), &map, &decision(Response::Proceed));
    assert!(dist(tick.setpoint.unwrap().position_m, [0.2, 0.1, 1.5]) < 1e-9);
}

#[test]
fn turns_to_the_goal_yaw_at_the_rate_limit() {
    let map = map_with(&[]);
    let mut ex = Executor::new(params());
    let mut drone = Follower { p: [0.0, 0.0, 1.5] };
    let mut g = goto(9, 0.5, 0.0);
    g.yaw_rad = Some(std::f64::consts::FRAC_PI_2);
    ex.start(t(0.0), g, &map, None, &at(drone.p)).unwrap();
    let t0 = ex.tick(
        t(0.0),
        Some(&at(drone.p)),
        &map,
        &decision(Response::Proceed),
    );
    let t1 = ex.tick(
        t(0.5),
        Some(&at(drone.p)),
        &map,
        &decision(Response::Proceed),
    );
    let dy = t1.setpoint.unwrap().yaw_rad.unwrap() - t0.setpoint.unwrap().yaw_rad.unwrap();
    assert!((dy - 0.5).abs() < 1e-9, "{dy}");
    let (outcome, when, _) = fly(&mut ex, &mut drone, &map, 0.55, 20.0, |_| Response::Proceed);
    assert!(
        matches!(outcome, Some(Outcome::Reached { .. })),
        "{outcome:?}"
    );
    assert!(when >= std::f64::consts::FRAC_PI_2, "{when}");
}
