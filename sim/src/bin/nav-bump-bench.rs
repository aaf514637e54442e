//! Bump benchmark of the emulated Nav2: how often the `MuJoCo` rover touches furniture or walls
//! while the navigator drives it through the shipped benchmark's rover episodes.
//!
//! ```text
//! cargo run --release -p gta-sim --bin nav-bump-bench -- [--episodes 1101,1601] [--leg-m 2.0]
//! ```
//!
//! No DDS and no agent: for each rover episode the rover starts at the episode's start pose and
//! the navigator is given goals every `--leg-m` along the reference path, then the episode's
//! goal, one after the other (about the waypoints an agent following the path sends). The
//! navigator is stepped at 20 Hz on simulation time, as `gta-sim serve` steps it. Counted per
//! episode: legs, legs that succeeded, contact onsets of a rover geom with anything but the
//! floor (what `gta-sim serve` reports as collisions; a scrape along a wall flickers and counts
//! many), where each began, and the simulated time in contact. Human-readable
//! lines go to stderr; the last line of stdout is one JSON object.

// A bench binary: its report is its stdout.
#![allow(clippy::print_stdout)]

use anyhow::{Context, Result, bail};
use clap::Parser;
use gta_sim::episode::EpisodeId;
use gta_sim::episode::benchmark::Benchmark;
use gta_sim::episode::generate::{EpisodeSpec, densify};
use gta_sim::ros2::nav2::{NavParams, NavStatus, Navigator, Pose2};
use gta_sim::truth::{NavGrid, Vehicle};
use gta_sim::vehicle::rover::{RoverSim, Twist, start_on_ground};
use gta_sim::world::{generate_house, mjcf::write_mjcf};
use serde_json::{Value, json};

#[derive(Debug, Parser)]
#[command(about = "Counts the rover's bumps while the emulated Nav2 drives the benchmark episodes")]
struct Args {
    /// Episode ids, comma-separated (default: every rover episode of the shipped set).
    #[arg(long, value_delimiter = ',')]
    episodes: Vec<u64>,
    /// Distance between successive goals along the reference path, m.
    #[arg(long, default_value_t = 2.0)]
    leg_m: f64,
    /// Give up a leg after this long, simulated s.
    #[arg(long, default_value_t = 120.0)]
    leg_limit_s: f64,
    /// The navigator's pure-pursuit lookahead, m (default: the navigator's).
    #[arg(long)]
    lookahead_m: Option<f64>,
    /// Its shortest lookahead when the arc is blocked, m (equal to `--lookahead-m`: never
    /// shortened).
    #[arg(long)]
    min_lookahead_m: Option<f64>,
    /// The planner's clearance beyond which a cell costs its length only, m.
    #[arg(long)]
    preferred_m: Option<f64>,
    /// The planner's extra cost of a cell on the inflated boundary (0: shortest paths).
    #[arg(long)]
    cost_weight: Option<f64>,
}

impl Args {
    /// The navigator's tuning: its defaults with the options given.
    fn nav_params(&self) -> NavParams {
        let mut p = NavParams::default();
        p.lookahead_m = self.lookahead_m.unwrap_or(p.lookahead_m);
        p.min_lookahead_m = self.min_lookahead_m.unwrap_or(p.min_lookahead_m);
        p.costs.preferred_m = self.preferred_m.unwrap_or(p.costs.preferred_m);
        p.costs.weight = self.cost_weight.unwrap_or(p.costs.weight);
        p
    }
}

/// One contact onset.
struct Bump {
    t_s: f64,
    at: [f64; 2],
    rover_geom: String,
    world_geom: String,
}

/// What one episode's drive gave.
struct Drive {
    legs: usize,
    succeeded: usize,
    ended: Vec<String>,
    sim_s: f64,
    bumps: Vec<Bump>,
    /// Simulated time spent touching something.
    contact_s: f64,
}

fn seed_of(scene_id: &str) -> Result<u64> {
    scene_id
        .strip_prefix("gta:seed:")
        .and_then(|s| s.parse().ok())
        .with_context(|| format!("scene {scene_id} is not a generated one-storey house"))
}

fn pose_of(sim: &RoverSim) -> Pose2 {
    let s = sim.state();
    Pose2 {
        x: s.position.x,
        y: s.position.y,
        yaw: s.yaw_rad(),
    }
}

fn drive(episode: &EpisodeSpec, args: &Args) -> Result<Drive> {
    let scene = generate_house(seed_of(&episode.scene_id)?);
    let grid = NavGrid::new(&scene, Vehicle::Rover);
    let [x, y, _] = episode.start;
    let mut sim = RoverSim::from_mjcf(
        &write_mjcf(&scene),
        start_on_ground(x, y, 0.0, episode.start_yaw_rad),
    )
    .context("building the rover's world")?;
    let mut nav = Navigator::new(grid, args.nav_params());
    let mut goals: Vec<[f64; 2]> = densify(&episode.reference_path, args.leg_m)
        .into_iter()
        .skip(1)
        .map(|p| [p[0], p[1]])
        .collect();
    goals.push([episode.goal[0], episode.goal[1]]);
    let control_every = (0.05 / sim.clock().step_s()).round() as u64;
    let mut out = Drive {
        legs: goals.len(),
        succeeded: 0,
        ended: Vec::new(),
        sim_s: 0.0,
        bumps: Vec::new(),
        contact_s: 0.0,
    };
    for goal in goals {
        let begun = sim.clock().now_s();
        if let Err(e) = nav.start(goal, None, &pose_of(&sim), begun) {
            out.ended.push(format!("refused: {e}"));
            continue;
        }
        loop {
            if sim.clock().steps().is_multiple_of(control_every) {
                let (twist, status) = nav.step(&pose_of(&sim), sim.clock().now_s());
                sim.command(twist);
                match status {
                    NavStatus::Running => {}
                    NavStatus::Succeeded => {
                        out.succeeded += 1;
                        break;
                    }
                    other => {
                        out.ended.push(format!("{other:?}"));
                        break;
                    }
                }
            }
            if sim.clock().now_s() - begun > args.leg_limit_s {
                nav.cancel();
                sim.command(Twist::default());
                out.ended.push("timed out".to_owned());
                break;
            }
            let before = sim.collisions();
            sim.step();
            let touching = sim.touching();
            if touching.is_some() {
                out.contact_s += sim.clock().step_s();
            }
            if sim.collisions() > before {
                let s = sim.state();
                let (rover_geom, world_geom) = touching.unwrap_or_default();
                out.bumps.push(Bump {
                    t_s: sim.clock().now_s(),
                    at: [s.position.x, s.position.y],
                    rover_geom,
                    world_geom,
                });
            }
        }
    }
    out.sim_s = sim.clock().now_s();
    Ok(out)
}

fn main() -> Result<()> {
    let args = Args::parse();
    let positive = |x: f64| x.is_finite() && x > 0.0;
    if !positive(args.leg_m) {
        bail!("--leg-m must be positive, not {}", args.leg_m);
    }
    let p = args.nav_params();
    if !positive(p.min_lookahead_m) || p.min_lookahead_m > p.lookahead_m {
        bail!(
            "the lookahead must be positive and at least the shortest one: {} and {}",
            p.lookahead_m,
            p.min_lookahead_m
        );
    }
    if !positive(p.costs.preferred_m) || !p.costs.weight.is_finite() || p.costs.weight < 0.0 {
        bail!(
            "the planner's preferred clearance must be positive and its weight not negative: {} and {}",
            p.costs.preferred_m,
            p.costs.weight
        );
    }
    let bench = Benchmark::build();
    let rover: Vec<&EpisodeSpec> = bench
        .episodes
        .iter()
        .filter(|e| e.gta.as_ref().is_some_and(|g| g.vehicle == Vehicle::Rover))
        .filter(|e| {
            args.episodes.is_empty()
                || matches!(e.episode_id, EpisodeId::Number(n) if args.episodes.contains(&n))
        })
        .collect();
    if rover.is_empty() {
        bail!(
            "no rover episode of the shipped set matches {:?}",
            args.episodes
        );
    }
    let mut per_episode = serde_json::Map::new();
    let (mut legs, mut succeeded, mut bumps, mut bumped_episodes) = (0, 0, 0, 0);
    let mut contact_s = 0.0;
    for episode in rover {
        let d = drive(episode, &args).with_context(|| format!("episode {}", episode.episode_id))?;
        let places: Vec<String> = d
            .bumps
            .iter()
            .map(|b| {
                format!(
                    "{:.2} s ({:.2}, {:.2}) {}–{}",
                    b.t_s, b.at[0], b.at[1], b.rover_geom, b.world_geom
                )
            })
            .collect();
        eprintln!(
            "episode {}: {}/{} legs succeeded{} in {:.0} s, {} bumps, {:.2} s in contact{}",
            episode.episode_id,
            d.succeeded,
            d.legs,
            if d.ended.is_empty() {
                String::new()
            } else {
                format!(" ({})", d.ended.join(", "))
            },
            d.sim_s,
            d.bumps.len(),
            d.contact_s,
            if places.is_empty() {
                String::new()
            } else {
                format!(": {}", places.join("; "))
            }
        );
        legs += d.legs;
        succeeded += d.succeeded;
        bumps += d.bumps.len();
        contact_s += d.contact_s;
        bumped_episodes += usize::from(!d.bumps.is_empty());
        per_episode.insert(
            episode.episode_id.to_string(),
            json!({
                "legs": d.legs,
                "succeeded": d.succeeded,
                "ended": d.ended,
                "sim_s": d.sim_s,
                "bumps": d.bumps.len(),
                "contact_s": d.contact_s,
                "bump_places": places,
            }),
        );
    }
    let episodes = per_episode.len();
    eprintln!(
        "{episodes} episodes, {succeeded}/{legs} legs succeeded, {bumps} bumps in {bumped_episodes} episodes, {contact_s:.2} s in contact"
    );
    let report = json!({
        "episodes": episodes,
        "leg_m": args.leg_m,
        "lookahead_m": p.lookahead_m,
        "min_lookahead_m": p.min_lookahead_m,
        "preferred_m": p.costs.preferred_m,
        "cost_weight": p.costs.weight,
        "legs": legs,
        "legs_succeeded": succeeded,
        "bumps": bumps,
        "episodes_with_bumps": bumped_episodes,
        "contact_s": contact_s,
        "per_episode": Value::Object(per_episode),
    });
    println!("{report}");
    Ok(())
}
