//! Decision overhead per reasoning step, everything but the model's own latency, on a
//! 20 m × 20 m synthetic map at 5 cm: preparing the step (columns of the map, BEV + PNG, view
//! selection, 4 keyframe JPEGs decoded with the grid drawn and PNG-encoded, traversability
//! grid, state and alerts), both prompts, answer parsing, decoding + validation, and K = 3
//! counterfactual candidates (decode, rollout, report). Prints the median and p95 of each stage
//! and of the total, then a breakdown of the preparation.
//!
//! `cargo run --release -p gta-offboard --bin decide-bench -- [ITERATIONS] [X,Y]` (default 30
//! iterations, the robot at 3,3: near a corner of the map, so the part of the map its moves can
//! reach is cut by the map's edges; at 10,10 it is not).

use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use gta_offboard::answer::{Action, Candidate, ChecklistItem, Move, ViewRef, parse_step_answer};
use gta_offboard::columns::{ColumnGrid, ColumnParams};
use gta_offboard::counterfactual::evaluate;
use gta_offboard::nav::FloorCache;
use gta_offboard::prompt::{HistoryEntry, propose_prompt, rollouts_prompt, step_prompt};
use gta_offboard::render::{
    BevOverlay, ImaginedConfig, PinholeCamera, Pose2, camera_looking_along, render_bev,
    render_imagined,
};
use gta_offboard::step::{
    StepCache, StepConfig, StoredKeyframe, World, prepare, prepare_cached, step_grid,
};
use gta_offboard::synth::{Room, default_params};
use gta_offboard::views::{KeyframeInfo, ego_image};
use nalgebra::Point3;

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
fn report(title: &str, samples: &[[f64; 5]], checksum: usize) {
    println!(
        "{} iterations, {title} (checksum {checksum})",
        samples.len()
    );
    println!("{:<48} {:>9} {:>9}", "stage", "median ms", "p95 ms");
    let stages = [
        "prepare (columns, BEV, 4 JPEG views, PNGs, grid)",
        "prompts (direct + proposal)",
        "parse",
        "decode + validate",
        "3 candidates: decode + rollout + report",
    ];
    for (k, name) in stages.iter().enumerate() {
        let mut v: Vec<f64> = samples.iter().map(|s| s[k]).collect();
        v.sort_by(f64::total_cmp);
        println!(
            "{name:<48} {:>9.2} {:>9.2}",
            quantile(&v, 0.5),
            quantile(&v, 0.95)
        );
    }
    let mut total: Vec<f64> = samples.iter().map(|s| s.iter().sum()).collect();
    total.sort_by(f64::total_cmp);
    println!(
        "{:<48} {:>9.2} {:>9.2}",
        "total",
        quantile(&total, 0.5),
        quantile(&total, 0.95)
    );
}

#[allow(clippy::print_stdout)] // a bench prints its numbers
fn main() -> Result<()> {
    let iterations: usize = match std::env::args().nth(1) {
        Some(a) => a.parse().context("ITERATIONS must be a number")?,
        None => 30,
    };
    let [rx, ry] = match std::env::args().nth(2) {
        Some(a) => {
            let xy: Vec<f64> = a
                .split(',')
                .map(str::parse)
                .collect::<Result<_, _>>()
                .ok()
                .filter(|v: &Vec<f64>| v.len() == 2)
                .context("X,Y must be two numbers, e.g. 10,10")?;
            [xy[0], xy[1]]
        }
        None => [3.0, 3.0],
    };
    let mut room = Room::large(20.0, 16);
    room.unobserved_xy = Some([14.0, 14.0, 21.0, 21.0]);
    let t = now();
    let mut map = room.build(default_params())?;
    println!(
        "map: 20 m x 20 m x 2.5 m at 5 cm, {} blocks, built in {:.0} ms",
        map.block_count(),
        ms(t.elapsed())
    );
    // A ground robot: its base on the floor.
    let robot = Point3::new(rx, ry, 0.0);
    let yaw = 0.3f64;
    // Keyframes every 30° around the robot.
    let camera = PinholeCamera::d435_scaled(640, 480);
    let keyframes: Vec<KeyframeInfo> = (0..12u32)
        .map(|k| KeyframeInfo {
            keyframe_id: u64::from(k),
            world_from_camera: camera_looking_along(
                Point3::new(rx + 0.05 * f64::from(k % 3), ry, 1.0),
                f64::from(k) * 30f64.to_radians(),
                0.35,
            ),
            camera,
        })
        .collect();
    let t = now();
    let _ = render_imagined(
        &map,
        &keyframes[1].world_from_camera,
        &camera,
        &ImaginedConfig::default(),
    );
    println!(
        "imagined view 640x480 (a ray cast per pixel): {:.1} ms",
        ms(t.elapsed())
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

    // The keyframes' colour images: one real JPEG (a 640x480 render of this map), shared.
    let jpeg: &[u8] = include_bytes!("../../tests/fixtures/ego_640x480.jpg");
    let stored: Vec<StoredKeyframe<'_>> = keyframes
        .iter()
        .map(|info| StoredKeyframe { info, jpeg })
        .collect();
    let graph = gta_proto::wire::TopoGraph {
        nodes: (0..40)
            .map(|i| gta_proto::wire::TopoNode {
                node_id: i,
                x_m: f64::from(i % 8) * 2.0,
                y_m: f64::from(i / 8) * 2.0,
                visit_count: i % 5,
            })
            .collect(),
        edges: vec![],
        current_node_id: Some(4),
        vertical_status: 0,
    };
    // The step's world over the map as it is now (the map changes between steps below).
    macro_rules! world_of {
        ($map:expr) => {
            World {
                map: $map,
                keyframes: &stored,
                position: robot,
                yaw_rad: yaw,
                floor_z_m: 0.0,
                height_change_m: 0.0,
                trajectory: &trajectory,
                waypoints: &trajectory[..5],
                graph: Some(&graph),
                alerts: &[],
            }
        };
    }
    let config = StepConfig::ground();
    let checklist = [ChecklistItem {
        done: false,
        text: "Walk past the tables".into(),
    }];

    // The move the canned answer makes: about 2 m ahead of the robot, on the first heading
    // (ahead, then alternately left and right in 15° steps) whose point decodes to a valid
    // waypoint on this map.
    let target = {
        let step = prepare(&world_of!(&map), &config)?;
        let offsets = (0..24).map(|k| {
            let side = if k % 2 == 0 { 1.0 } else { -1.0 };
            side * f64::from((k + 1) / 2) * 15f64.to_radians()
        });
        let decodes = |heading: f64, distance: f64| {
            let xy = [
                robot.x + distance * heading.cos(),
                robot.y + distance * heading.sin(),
            ];
            let [u, v] = step.bev.transform.world_to_uv(xy[0], xy[1]);
            let mv = Move {
                view: ViewRef::Bev,
                u: u.round(),
                v: v.round(),
            };
            step.decode(&map, robot, &mv, &config).is_ok().then_some(xy)
        };
        offsets
            .flat_map(|o| [2.0, 1.5, 2.5].map(|d| (yaw + o, d)))
            .find_map(|(heading, distance)| decodes(heading, distance))
            .context("no point about 2 m from the robot decodes to a waypoint")?
    };
    println!(
        "the canned move: to ({:.2}, {:.2}), {:.2} m from the robot",
        target[0],
        target[1],
        (target[0] - robot.x).hypot(target[1] - robot.y)
    );

    // What the mirror changes between two steps of an episode: the blocks the camera saw on the
    // way, here every block over a 3.5 m x 3 m patch ahead of the robot, all heights.
    let seen: Vec<usize> = (0..map.block_count())
        .filter(|&slot| {
            map.key_at(slot).is_some_and(|k| {
                let b = f64::from(map.params().block_size_m());
                let [x, y] = [(f64::from(k.x) + 0.5) * b, (f64::from(k.y) + 0.5) * b];
                (robot.x - 0.5..=robot.x + 3.0).contains(&x)
                    && (robot.y - 1.5..=robot.y + 1.5).contains(&y)
            })
        })
        .collect();

    let mut samples: Vec<[f64; 5]> = Vec::with_capacity(iterations);
    let mut checksum = 0usize;
    let mut cache = StepCache::default();
    let modes = [
        "from scratch".to_string(),
        "columns and floor classes kept, the map unchanged (the best case)".to_string(),
        format!(
            "kept, {} blocks ahead of the robot changed between steps",
            seen.len()
        ),
    ];
    for iteration in 0..3 * iterations {
        // First from scratch, then keeping the caches between steps over an unchanged map, then
        // with the patch ahead of the robot changed before each step (outside the timing: the
        // mirror applies deltas between decisions).
        let mode = iteration / iterations;
        if iteration > 0 && iteration % iterations == 0 {
            report(&modes[mode - 1], &samples, checksum);
            samples.clear();
        }
        if mode == 2 {
            let mut edit = map.edit();
            for &slot in &seen {
                edit.block_mut(slot);
            }
        }
        let world = world_of!(&map);
        let mut s = [0.0; 5];
        let t = now();
        let step = if mode > 0 {
            prepare_cached(&world, &config, &mut cache)?
        } else {
            prepare(&world, &config)?
        };
        checksum += step.bev_png.len() + step.ego_pngs.iter().map(Vec::len).sum::<usize>();
        s[0] = ms(t.elapsed());

        let t = now();
        let inputs = step.inputs(
            &config,
            "Walk past the tables and stop next to the third pillar.",
            &checklist,
            &history,
        );
        checksum += step_prompt(&inputs)?.len() + propose_prompt(&inputs, 3)?.len();
        s[1] = ms(t.elapsed());

        let t = now();
        let [u, v] = step.bev.transform.world_to_uv(target[0], target[1]);
        let text = answer.replace(
            "\"u\": 0, \"v\": 0",
            &format!("\"u\": {u:.0}, \"v\": {v:.0}"),
        );
        let parsed = parse_step_answer(&text)?;
        s[2] = ms(t.elapsed());

        let t = now();
        let Action::Move(mv) = parsed.action else {
            anyhow::bail!("the canned answer is a move");
        };
        let waypoint = step.decode(&map, robot, &mv, &config)?;
        checksum += waypoint.path.len();
        s[3] = ms(t.elapsed());

        let t = now();
        let candidates: Vec<Candidate> = [[2.0, 0.5], [-1.0, 2.5], [1.5, 1.5]]
            .iter()
            .map(|&[dx, dy]| {
                let [u, v] = step.bev.transform.world_to_uv(robot.x + dx, robot.y + dy);
                Candidate {
                    mv: Move {
                        view: ViewRef::Bev,
                        u,
                        v,
                    },
                    why: String::new(),
                }
            })
            .collect();
        let outcomes = evaluate(
            &step.decode_inputs(&map, robot),
            &candidates,
            &config.decode,
            Some(&graph),
        );
        checksum += rollouts_prompt(&outcomes, &[], config.decode.d_max_m)?.len();
        s[4] = ms(t.elapsed());
        samples.push(s);
    }
    report(&modes[2], &samples, checksum);
    let world = world_of!(&map);

    // Inside prepare, for orientation.
    let mut parts: Vec<[f64; 4]> = Vec::with_capacity(iterations);
    for _ in 0..iterations {
        let mut s = [0.0; 4];
        let t = now();
        let columns = ColumnGrid::from_map(
            &map,
            ColumnParams::for_robot(0.0, config.nav.robot_height_m),
        );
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
        checksum += render_bev(&columns, &overlay, &config.bev)
            .image
            .to_png()?
            .len();
        s[1] = ms(t.elapsed());
        let t = now();
        for view_id in 0..4u8 {
            checksum += ego_image(jpeg, &camera, view_id)?.to_png()?.len();
        }
        s[2] = ms(t.elapsed());
        let t = now();
        let grid = step_grid(columns, &world, &config, &mut FloorCache::default());
        checksum += usize::from(grid.traversable((0, 0)));
        s[3] = ms(t.elapsed());
        parts.push(s);
    }
    for (k, name) in [
        "  columns",
        "  BEV + PNG",
        "  4 x (JPEG decode + grid + PNG)",
        "  traversability grid (floor classified, inflated)",
    ]
    .iter()
    .enumerate()
    {
        let mut v: Vec<f64> = parts.iter().map(|s| s[k]).collect();
        v.sort_by(f64::total_cmp);
        println!(
            "{name:<48} {:>9.2} {:>9.2}",
            quantile(&v, 0.5),
            quantile(&v, 0.95)
        );
    }
    println!("(checksum {checksum})");
    Ok(())
}
