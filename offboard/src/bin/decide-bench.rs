//! Decision overhead per reasoning step, everything but the model's own latency: columns of
//! the map, BEV render + PNG, view selection + 4 ego overlays + PNG, prompt, answer parsing,
//! traversability grid, decoding, and K = 3 rollouts, on a 20 m × 20 m synthetic map at 5 cm.
//! Prints the median and p95 of each stage and of the total.
//!
//! `cargo run --release -p gta-offboard --bin decide-bench -- [ITERATIONS]` (default 30).

use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use gta_offboard::answer::{Action, parse_step_answer};
use gta_offboard::columns::{ColumnGrid, ColumnParams};
use gta_offboard::decode::{DecodeConfig, DecodeInputs, EgoCamera, decode_move};
use gta_offboard::nav::{NavConfig, NavGrid, rollout};
use gta_offboard::prompt::{Alerts, HistoryEntry, ImageList, StepInputs, TopoState, step_prompt};
use gta_offboard::render::{
    BevConfig, BevOverlay, ImaginedConfig, PinholeCamera, Pose2, camera_looking_along, render_bev,
    render_imagined,
};
use gta_offboard::synth::{Room, default_params};
use gta_offboard::views::{KeyframeInfo, overlay_ego_grid, select_ego_views};
use nalgebra::{Point3, Vector3};

const STAGES: [&str; 8] = [
    "columns",
    "bev+png",
    "views+4 overlays+png",
    "prompt",
    "parse",
    "nav grid",
    "decode",
    "3 rollouts",
];

#[allow(clippy::disallowed_methods)] // bench binaries read the OS clock (DESIGN §9)
fn now() -> Instant {
    Instant::now()
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

fn quantile(sorted: &[f64], q: f64) -> f64 {
    let i = ((sorted.len() as f64 - 1.0) * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

#[allow(clippy::print_stdout)] // a bench prints its numbers
fn main() -> Result<()> {
    let iterations: usize = match std::env::args().nth(1) {
        Some(a) => a.parse().context("ITERATIONS must be a number")?,
        None => 30,
    };
    let mut room = Room::large(20.0, 16);
    room.unobserved_xy = Some([14.0, 14.0, 21.0, 21.0]);
    let t = now();
    let map = room.build(default_params())?;
    println!(
        "map: 20 m x 20 m x 2.5 m at 5 cm, {} blocks, built in {:.0} ms",
        map.block_count(),
        ms(t.elapsed())
    );
    let nav = NavConfig::default();
    let robot = Point3::new(3.0, 3.0, 0.3);
    let yaw = 0.3f64;
    // Keyframes every 30° around the robot, and their images (rendered once, not timed).
    let camera = PinholeCamera::d435_scaled(640, 480);
    let keyframes: Vec<KeyframeInfo> = (0..12u32)
        .map(|k| KeyframeInfo {
            keyframe_id: u64::from(k),
            world_from_camera: camera_looking_along(
                Point3::new(3.0 + 0.05 * f64::from(k % 3), 3.0, 1.0),
                f64::from(k) * 30f64.to_radians(),
                0.35,
            ),
            camera,
        })
        .collect();
    let t = now();
    let images: Vec<_> = keyframes
        .iter()
        .map(|k| {
            render_imagined(
                &map,
                &k.world_from_camera,
                &camera,
                &ImaginedConfig::default(),
            )
        })
        .collect();
    println!(
        "imagined view 640x480 (ray cast per pixel): {:.1} ms each",
        ms(t.elapsed()) / images.len() as f64
    );
    let small = PinholeCamera::d435_scaled(320, 240);
    let t = now();
    let _ = render_imagined(
        &map,
        &keyframes[0].world_from_camera,
        &small,
        &ImaginedConfig::default(),
    );
    println!("imagined view 320x240: {:.1} ms", ms(t.elapsed()));

    let trajectory: Vec<[f64; 2]> = (0..20)
        .map(|i| [1.0 + 0.1 * f64::from(i), 1.0 + 0.1 * f64::from(i)])
        .collect();
    let history: Vec<HistoryEntry> = (1..=8)
        .map(|i| HistoryEntry {
            step: i,
            thought: "The corridor continues ahead; the table is on the left.".repeat(3),
            view: None,
            action: "move to (500, 400) in view bev".into(),
            outcome: "reached".into(),
        })
        .collect();
    let answer = r#"{"reasoning": "The doorway is ahead, slightly to the right.",
        "checklist": [{"done": true, "item": "Leave the room"}, {"done": false, "item": "Stop at the table"}],
        "action": {"kind": "move", "view": "bev", "u": 0, "v": 0}}"#;

    let mut samples: Vec<[f64; 8]> = Vec::with_capacity(iterations);
    let mut checksum = 0usize;
    for _ in 0..iterations {
        let mut s = [0.0; 8];
        let t = now();
        let columns = ColumnGrid::from_map(&map, ColumnParams::for_robot(0.0, nav.robot_height_m));
        s[0] = ms(t.elapsed());

        let t = now();
        let overlay = BevOverlay {
            agent: Pose2 {
                x_m: robot.x,
                y_m: robot.y,
                yaw_rad: yaw,
            },
            trajectory: &trajectory,
            waypoints: &trajectory[..5],
        };
        let bev = render_bev(&columns, &overlay, &BevConfig::default());
        checksum += bev.image.to_png()?.len();
        s[1] = ms(t.elapsed());

        let t = now();
        let sel = select_ego_views(&keyframes, Vector3::new(robot.x, robot.y, 1.0), yaw, 0.5)?;
        for v in &sel.views {
            let mut img = images[v.index].image.clone();
            overlay_ego_grid(&mut img, v.view_id);
            checksum += img.to_png()?.len();
        }
        s[2] = ms(t.elapsed());

        let t = now();
        let graph = gta_proto::wire::TopoGraph {
            nodes: (0..40)
                .map(|i| gta_proto::wire::TopoNode {
                    node_id: i,
                    x_m: 0.0,
                    y_m: 0.0,
                    visit_count: i % 5,
                })
                .collect(),
            edges: vec![],
            current_node_id: Some(4),
            vertical_status: 0,
        };
        let topo = TopoState::from_graph(&graph, 0.0);
        let alerts = Alerts::collect(&topo, 3, &[]);
        let prompt = step_prompt(&StepInputs {
            robot_kind: "ground robot",
            instruction: "Walk past the tables and stop next to the third pillar.",
            checklist: &[],
            topo: &topo,
            alerts: &alerts,
            history: &history,
            history_window: 5,
            images: &ImageList {
                bev_side_m: bev.transform.side_m,
                ego_view_ids: vec![0, 1, 2, 3],
                ego_fallback_m: None,
            },
            d_max_m: 3.0,
        })?;
        checksum += prompt.len();
        s[3] = ms(t.elapsed());

        let t = now();
        // Aim 2 m ahead of the robot in the BEV.
        let [u, v] = bev
            .transform
            .world_to_uv(robot.x + 2.0 * yaw.cos(), robot.y + 2.0 * yaw.sin());
        let text = answer.replace(
            "\"u\": 0, \"v\": 0",
            &format!("\"u\": {u:.0}, \"v\": {v:.0}"),
        );
        let parsed = parse_step_answer(&text)?;
        s[4] = ms(t.elapsed());

        let t = now();
        let grid = NavGrid::from_columns(columns, nav.robot_radius_m);
        s[5] = ms(t.elapsed());

        let t = now();
        let ego: Vec<EgoCamera> = sel
            .views
            .iter()
            .map(|v| EgoCamera {
                view_id: v.view_id,
                keyframe_id: v.keyframe_id,
                world_from_camera: keyframes[v.index].world_from_camera,
                camera,
            })
            .collect();
        let inputs = DecodeInputs {
            map: &map,
            grid: &grid,
            bev: &bev.transform,
            ego: &ego,
            robot,
        };
        let Action::Move(mv) = parsed.action else {
            anyhow::bail!("the canned answer is a move");
        };
        let waypoint = decode_move(&inputs, &mv, &DecodeConfig::ground())?;
        s[6] = ms(t.elapsed());

        let t = now();
        for target in [[5.0, 3.5, 0.0], [2.0, 5.5, 0.0], [6.0, 6.0, 0.0]] {
            let r = rollout(&grid, [robot.x, robot.y, 0.0], target);
            checksum += r.path.len();
        }
        s[7] = ms(t.elapsed());
        checksum += waypoint.path.len();
        samples.push(s);
    }
    println!("{iterations} iterations (checksum {checksum})");
    println!("{:<22} {:>9} {:>9}", "stage", "median ms", "p95 ms");
    for (k, name) in STAGES.iter().enumerate() {
        let mut v: Vec<f64> = samples.iter().map(|s| s[k]).collect();
        v.sort_by(f64::total_cmp);
        println!(
            "{name:<22} {:>9.2} {:>9.2}",
            quantile(&v, 0.5),
            quantile(&v, 0.95)
        );
    }
    let mut total: Vec<f64> = samples.iter().map(|s| s.iter().sum()).collect();
    total.sort_by(f64::total_cmp);
    println!(
        "{:<22} {:>9.2} {:>9.2}",
        "total",
        quantile(&total, 0.5),
        quantile(&total, 0.95)
    );
    Ok(())
}
