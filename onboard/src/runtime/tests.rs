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
    for _ in 0..2000 {
        let fx = rt.tick(t(now), &inputs(t(now), p, true, true), &map);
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
    for (i, y) in views.iter().enumerate() {
        let want = 0.3 + i as f64 * FRAC_PI_2;
        assert!(
            crate::keyframe::angle_difference(*y, want).abs() < 0.07,
            "view {i} at {y}"
        );
    }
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
