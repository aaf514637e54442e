//! The emulated Nav2 driving the rover in `MuJoCo` (no DDS): it reaches a goal in another room of
//! a house by the simulator's truth without touching anything, it drives the benchmark episodes
//! whose doorways it once scraped without a bump, and when an obstacle the map does not know
//! blocks the path, it backs up and replans, then aborts with `FAILED_TO_MAKE_PROGRESS`.

#![allow(
    clippy::unwrap_used,
    reason = "test helpers: a failure there is the test failing"
)]

use gta_sim::episode::benchmark;
use gta_sim::episode::generate::{EpisodeSpec, densify};
use gta_sim::ros2::nav2::{AbortReason, NavParams, NavStatus, Navigator, Pose2};
use gta_sim::truth::{NavGrid, Vehicle};
use gta_sim::vehicle::rover::{RoverSim, start_on_ground};
use gta_sim::world::{generate_house, mjcf};

const SEED: u64 = 3;

struct Run {
    status: NavStatus,
    recoveries: u16,
    sim: RoverSim,
}

/// The rover's true planar pose.
fn pose(sim: &RoverSim) -> Pose2 {
    let s = sim.state();
    Pose2 {
        x: s.position.x,
        y: s.position.y,
        yaw: s.yaw_rad(),
    }
}

fn drive(xml: &str, grid: &NavGrid, start: [f64; 2], goal: [f64; 2], limit_s: f64) -> Run {
    let mut sim = RoverSim::from_mjcf(xml, start_on_ground(start[0], start[1], 0.0, 0.0)).unwrap();
    let mut nav = Navigator::new(grid.clone(), NavParams::default());
    nav.start(goal, Some(0.0), &pose(&sim), 0.0).unwrap();
    let mut recoveries = 0;
    let control_every = (0.05 / sim.clock().step_s()).round() as u64;
    loop {
        if sim.clock().steps().is_multiple_of(control_every) {
            let now = sim.clock().now_s();
            if let Some(p) = nav.progress(&pose(&sim), now) {
                recoveries = p.number_of_recoveries;
            }
            let (twist, status) = nav.step(&pose(&sim), now);
            sim.command(twist);
            if status != NavStatus::Running {
                return Run {
                    status,
                    recoveries,
                    sim,
                };
            }
        }
        sim.step();
        assert!(
            sim.clock().now_s() < limit_s,
            "still running after {limit_s} s"
        );
    }
}

fn house() -> (String, NavGrid, [f64; 2], Vec<[f64; 2]>) {
    let scene = generate_house(SEED);
    let grid = NavGrid::new(&scene, Vehicle::Rover);
    let start = scene
        .rooms
        .iter()
        .find_map(|r| grid.navigable_point_in(&r.interior))
        .unwrap();
    let field = grid.distance_field(start).unwrap();
    let goal = scene
        .rooms
        .iter()
        .filter_map(|r| field.reachable_point_in(&r.interior))
        .find(|p| {
            field
                .distance_from(*p)
                .is_some_and(|d| (4.0..9.0).contains(&d))
        })
        .unwrap();
    let path = grid.shortest_path(start, goal).unwrap();
    (mjcf::write_mjcf(&scene), grid, start, path)
}

#[test]
fn nav2_drives_the_mujoco_rover_to_another_room() {
    let (xml, grid, start, path) = house();
    let goal = *path.last().unwrap();
    let run = drive(&xml, &grid, start, goal, 120.0);
    assert_eq!(run.status, NavStatus::Succeeded);
    let s = run.sim.state();
    assert!(
        (s.position.x - goal[0]).hypot(s.position.y - goal[1]) < 0.2,
        "{s:?} vs {goal:?}"
    );
    assert!(s.yaw_rad().abs() < 0.2, "{}", s.yaw_rad());
    assert_eq!(run.sim.collisions(), 0);
    assert_eq!(run.recoveries, 0);
}

/// Benchmark episodes 100 and 1101: with goals every 2 m along the reference path (about what an
/// agent following it sends), the shortest-path planner and a fixed 0.4 m lookahead had the
/// rover grind against a bedroom and a bathroom door jamb (39 and 62 contact onsets,
/// `nav-bump-bench`). Planned clear of the jambs, with the lookahead's arc kept off blocked
/// cells, it touches nothing.
#[test]
fn nav2_drives_the_episodes_it_once_scraped_doorways_in_without_a_bump() {
    for id in [100, 1101] {
        let episode = EpisodeSpec::from_episode(&benchmark::episode(id).unwrap()).unwrap();
        let seed: u64 = episode
            .scene_id
            .strip_prefix("gta:seed:")
            .unwrap()
            .parse()
            .unwrap();
        let scene = generate_house(seed);
        let grid = NavGrid::new(&scene, Vehicle::Rover);
        let mut sim = RoverSim::from_mjcf(
            &mjcf::write_mjcf(&scene),
            start_on_ground(
                episode.start[0],
                episode.start[1],
                0.0,
                episode.start_yaw_rad,
            ),
        )
        .unwrap();
        let mut nav = Navigator::new(grid, NavParams::default());
        let mut goals: Vec<[f64; 2]> = densify(&episode.reference_path, 2.0)
            .into_iter()
            .skip(1)
            .map(|p| [p[0], p[1]])
            .collect();
        goals.push([episode.goal[0], episode.goal[1]]);
        let control_every = (0.05 / sim.clock().step_s()).round() as u64;
        for goal in goals {
            nav.start(goal, None, &pose(&sim), sim.clock().now_s())
                .unwrap();
            let begun = sim.clock().now_s();
            loop {
                if sim.clock().steps().is_multiple_of(control_every) {
                    let (twist, status) = nav.step(&pose(&sim), sim.clock().now_s());
                    sim.command(twist);
                    if status != NavStatus::Running {
                        assert_eq!(status, NavStatus::Succeeded, "episode {id} goal {goal:?}");
                        break;
                    }
                }
                sim.step();
                assert!(
                    sim.touching().is_none(),
                    "episode {id}: touching {:?} at {:?}",
                    sim.touching(),
                    sim.state().position
                );
                assert!(
                    sim.clock().now_s() - begun < 60.0,
                    "episode {id} goal {goal:?}"
                );
            }
        }
        assert_eq!(sim.collisions(), 0, "episode {id}");
    }
}

#[test]
fn nav2_aborts_when_an_unmapped_obstacle_blocks_the_path() {
    let (xml, grid, start, path) = house();
    let goal = *path.last().unwrap();
    // A 0.8 m block 1.2 m along the planned path, unknown to the grid.
    let mut along = 0.0;
    let mut at = path[0];
    for w in path.windows(2) {
        let seg = (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]);
        if along + seg >= 1.2 {
            let t = (1.2 - along) / seg;
            at = [
                w[0][0] + t * (w[1][0] - w[0][0]),
                w[0][1] + t * (w[1][1] - w[0][1]),
            ];
            break;
        }
        along += seg;
    }
    let block = format!(
        "    <geom name=\"blocker\" type=\"box\" pos=\"{} {} 0.3\" size=\"0.4 0.4 0.3\" rgba=\"1 0 0 1\"/>\n",
        at[0], at[1]
    );
    let wb = xml.rfind("</worldbody>").unwrap();
    let blocked = format!("{}{}{}", &xml[..wb], block, &xml[wb..]);
    let params = NavParams::default();
    let run = drive(&blocked, &grid, start, goal, 120.0);
    assert_eq!(run.status, NavStatus::Aborted(AbortReason::NoProgress));
    assert_eq!(run.recoveries, params.max_recoveries);
    assert!(run.sim.collisions() >= 1, "it never touched the block");
    let s = run.sim.state();
    let from_block = (s.position.x - at[0]).hypot(s.position.y - at[1]);
    assert!(from_block < 1.0, "it stopped {from_block} m from the block");
}
