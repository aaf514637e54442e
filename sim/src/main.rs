//! `gta-sim`: the simulator's command line.
//!
//! - `gta-sim scene --seed N [--out FILE.xml] [--json FILE] [--check]` generates the house of a
//!   seed and writes its MJCF (to stdout without `--out`) and its annotations (rooms, doorways,
//!   objects with labels and colours, the ground-truth grids); timings go to stderr.
//! - `gta-sim metrics --episodes FILE [--gt FILE] --trajectories FILE [--distance
//!   geodesic|euclidean] [--vehicle rover|drone]` scores trajectories with the VLN-CE metrics and
//!   prints JSON: per episode and the mean.
//! - `gta-sim episodes --seed N [--count K] [--vehicle rover|drone] [--out FILE] [--gt FILE]`
//!   generates VLN episodes of a house in the R2R-CE layout (and their dense references).
//! - `gta-sim benchmark [--out DIR] [--check]` builds the shipped benchmark set (`sim/benchmark`)
//!   or checks that it is what the generator gives.
//! - `gta-sim serve --scene S|--episode ID --vehicle drone|rover [--start X,Y,YAW] [--control
//!   tcp:127.0.0.1:PORT] …` runs a vehicle behind its real interfaces until Ctrl-C; `--control`
//!   pauses, steps and paces it from outside (`gta_sim::control`).
//! - `gta-sim eval --out DIR [--episodes FILE] [--group G] [--shard i/n] [--workers N]
//!   [--resume] [--max-episodes K] …` runs many missions (`gta_sim::mission::eval`) and writes
//!   results.jsonl, summary.md/json and report.html; `--merge DIR...` combines shard folders.

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context as _, Result};
use clap::{Parser, Subcommand, ValueEnum};
use serde::Serialize;

use gta_sim::episode::{self, EpisodeFile, GroundTruthFile, TrajectoryFile};
use gta_sim::eval::{self, DistanceMode};
use gta_sim::physics::Physics;
use gta_sim::truth::{GridSummary, GroundTruth, Vehicle};
use gta_sim::world::{Scene, generate_house, mjcf};

#[derive(Debug, Parser)]
#[command(
    name = "gta-sim",
    version,
    about = "The gta simulator: houses, ground truth, VLN metrics"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Generate the house of a seed: its MJCF and its annotations.
    Scene {
        /// The seed (the scene id is gta:seed:SEED).
        #[arg(long, required_unless_present = "mesh", conflicts_with = "mesh")]
        seed: Option<u64>,
        /// A mesh scene instead: an OBJ file (with its .mtl and FILE.gta.json sidecar).
        #[arg(long)]
        mesh: Option<PathBuf>,
        /// Where to write the MJCF (default: stdout).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Where to write the annotations as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Also load the MJCF in `MuJoCo` and time 1000 physics steps.
        #[arg(long)]
        check: bool,
    },
    /// Score trajectories against episodes with the VLN-CE metrics.
    Metrics {
        /// Episodes in the R2R-CE layout.
        #[arg(long)]
        episodes: PathBuf,
        /// Dense reference paths in the R2R-CE `*_gt.json` layout (default: each episode's
        /// `reference_path`).
        #[arg(long)]
        gt: Option<PathBuf>,
        /// Episode id → `{"positions": [[x, y, z], …], "stop_called": bool}`, episode
        /// coordinates, the start included.
        #[arg(long)]
        trajectories: PathBuf,
        /// How distances to the goal are measured.
        #[arg(long, value_enum, default_value_t = DistanceArg::Geodesic)]
        distance: DistanceArg,
        /// Whose ground-truth grid gives geodesic distances (default: each episode's own: its
        /// `info.gta.vehicle`, else the drone in a two-storey house, else the rover).
        #[arg(long, value_enum)]
        vehicle: Option<VehicleArg>,
    },
    /// Generate VLN episodes of a seeded house or a mesh scene (R2R-CE JSON; to stdout without
    /// --out).
    Episodes {
        /// The house seed (the scene id is gta:seed:SEED).
        #[arg(long, required_unless_present = "mesh", conflicts_with = "mesh")]
        seed: Option<u64>,
        /// A mesh scene instead: an OBJ file (with its .mtl and FILE.gta.json sidecar). The
        /// episodes' `scene_id` is its path relative to --out's folder when it lies under it,
        /// else its absolute path (as given without --out).
        #[arg(long, conflicts_with = "stairs")]
        mesh: Option<PathBuf>,
        /// How many episodes.
        #[arg(long, default_value_t = 5)]
        count: usize,
        /// Whose ground-truth grid the reference paths are on (default: rover; with --stairs,
        /// the drone).
        #[arg(long, value_enum)]
        vehicle: Option<VehicleArg>,
        /// Where to write the episodes.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Where to write the dense references (`*_gt.json` layout).
        #[arg(long)]
        gt: Option<PathBuf>,
        /// Episodes of the seed's two-storey house instead (gta:seed:N:2f): for the drone, stair
        /// episodes (go upstairs into a room of the upper floor); for the rover (--vehicle
        /// rover), which cannot climb stairs, episodes on the ground floor.
        #[arg(long)]
        stairs: bool,
        /// The seed of a mesh scene's episodes.
        #[arg(long, default_value_t = 0, requires = "mesh")]
        episode_seed: u64,
    },
    /// Build the shipped benchmark set (sim/benchmark), or check it is up to date.
    Benchmark {
        /// The directory of the set.
        #[arg(long, default_value = "sim/benchmark")]
        out: PathBuf,
        /// Compare with the files there instead of writing; fail if any differs.
        #[arg(long)]
        check: bool,
    },
    /// Run the simulator by itself: a vehicle in a scene behind its real interfaces (the drone:
    /// an emulated flight controller speaking MAVLink 2 over UDP) until Ctrl-C.
    Serve(Box<ServeArgs>),
    /// Run one mission end to end: gta-sim, gta-onboard and gta-offboard as separate processes
    /// over the real transports on 127.0.0.1, a benchmark episode's instruction started through
    /// the operator API, until the brain says stop or a budget ends. Writes an episode folder.
    Run(Box<RunArgs>),
    /// Run many missions (the shipped benchmark, or an episode file's benchmark episodes) in
    /// parallel workers, sharded and resumable; write results.jsonl, summary.md/json and
    /// report.html. `--merge DIR...` combines shard folders instead.
    Eval(Box<EvalArgs>),
    /// Time the drone simulation (physics + flight controller, no camera, no UDP) hovering and
    /// flying as fast as possible; prints JSON.
    DroneBench {
        /// The scene: a seed (3, gta:seed:3) or "empty".
        #[arg(long, default_value = "3")]
        scene: String,
        /// Simulated seconds to run.
        #[arg(long, default_value_t = 60.0)]
        sim_s: f64,
    },
}

#[derive(Debug, clap::Args)]
struct RunArgs {
    /// The benchmark episode (seed · 100 + k), or an episode of --episodes.
    #[arg(long, default_value_t = gta_sim::mission::DEFAULT_EPISODE)]
    episode: u64,
    /// An episode file (R2R-CE layout, as `gta-sim episodes` writes: seeded houses, or mesh
    /// scenes whose `scene_id` names an OBJ file) to take --episode from instead of the shipped
    /// benchmark.
    #[arg(long)]
    episodes: Option<PathBuf>,
    /// Where the OBJ files that --episodes names are (default: beside the episode file).
    #[arg(long, requires = "episodes")]
    scenes: Option<PathBuf>,
    /// The vehicle.
    #[arg(long, value_enum, default_value_t = VehicleArg::Drone)]
    vehicle: VehicleArg,
    /// The drone's flight controller.
    #[arg(long, value_enum, default_value_t = AutopilotArg::Px4)]
    autopilot: AutopilotArg,
    /// Who answers: oracle (privileged, follows the reference path), openai (the endpoint in
    /// `GTA_MLLM_BASE_URL`, `GTA_MLLM_MODEL`, `GTA_MLLM_API_KEY`) or replay (--replay FILE).
    /// Default: openai when `GTA_MLLM_BASE_URL` is set, else oracle.
    #[arg(long, value_enum)]
    brain: Option<BrainArg>,
    /// The recording a replay brain answers from (a run's model.mcap).
    #[arg(long, required_if_eq("brain", "replay"))]
    replay: Option<PathBuf>,
    /// Simulation speed (1: real time).
    #[arg(long, default_value_t = 1.0)]
    speed: f64,
    /// The camera stream, WIDTHxHEIGHT@HZ.
    #[arg(long, default_value = "320x240@15")]
    camera: String,
    /// The ROS 2 domain of the run (DDS stays on 127.0.0.1).
    #[arg(long, default_value_t = 77)]
    ros_domain: u16,
    /// The episode folder (default: runs/episode-ID-VEHICLE).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Where gta-onboard and gta-offboard are (default: next to this binary).
    #[arg(long)]
    bin_dir: Option<PathBuf>,
    /// The step budget.
    #[arg(long, default_value_t = 40)]
    max_steps: u32,
    /// The time budget, wall-clock seconds.
    #[arg(long, default_value_t = 300.0)]
    max_time_s: f64,
    /// Let the world run while the brain thinks (the robot holds in real time, as on
    /// hardware). Default: the simulator is paused during each model request.
    #[arg(long)]
    realtime_reasoning: bool,
    /// The robot steps the simulator in lockstep: the world moves only when
    /// gta-onboard has taken in everything the last steps produced, so the same episode flies
    /// the same however loaded the machine is (as fast as the robot keeps up; --speed then only
    /// applies once the robot lets go at its shutdown).
    #[arg(long, conflicts_with = "realtime_reasoning")]
    lockstep: bool,
    /// Start no episode: with everything up, print the operator console's URL and wait for an
    /// episode started there to end (or Ctrl-C); once it is scored, the console stays up with
    /// its metrics until Ctrl-C. The operator token is `GTA_OPERATOR_TOKEN` when set.
    #[arg(long)]
    operator_only: bool,
    /// Fault injection: cut the robot's link to the server for SECONDS once step STEP is
    /// moving (STEP:SECONDS, e.g. 2:5); the robot reaches the server through a loopback relay
    /// that closes every connection and refuses new ones meanwhile.
    #[arg(long, value_name = "STEP:SECONDS")]
    link_cut: Option<gta_sim::mission::LinkCut>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum BrainArg {
    Oracle,
    Openai,
    Replay,
}

#[derive(Debug, clap::Args)]
struct ServeArgs {
    /// The scene: a seed (3, gta:seed:3), a seed's house with a second storey (3:2f,
    /// gta:seed:3:2f; the rover stays on its ground floor), "empty" (a bare floor; the drone
    /// only), an MJCF file (.xml; the drone only) or a mesh scene (FILE.obj, with its .mtl and
    /// FILE.gta.json). Required unless --episode gives it.
    #[arg(long, required_unless_present = "episode")]
    scene: Option<String>,
    /// Start the vehicle here instead of the scene's start pose: world X,Y on the floor and a
    /// heading YAW in radians (counter-clockwise from +x).
    #[arg(long, value_name = "X,Y,YAW", value_parser = parse_start, allow_hyphen_values = true)]
    start: Option<[f64; 3]>,
    /// The height of the floor under the --start point (the drone stands on it; default 0).
    #[arg(long, requires = "start", allow_hyphen_values = true)]
    start_z: Option<f64>,
    /// Put the vehicle at this episode's start in its scene: an id of the shipped benchmark
    /// (its house is rebuilt from the seed), or of --episodes. --start overrides the pose.
    #[arg(long)]
    episode: Option<String>,
    /// The episode file (R2R-CE layout) --episode looks in (default: the shipped benchmark).
    /// A `scene_id` naming an .obj file is found beside the episode file (or under --scenes).
    #[arg(long, requires = "episode")]
    episodes: Option<PathBuf>,
    /// Where the mesh scenes (.obj) that --episodes' `scene_id`s name are (default: beside the
    /// episode file, else the working directory).
    #[arg(long, requires = "episodes")]
    scenes: Option<PathBuf>,
    /// Serve the control line protocol (pause, resume, step N, status, `set_speed X`; JSON
    /// replies) on this loopback TCP address, e.g. tcp:127.0.0.1:7600 (port 0: any free port,
    /// printed at start). See the `gta_sim::control` docs.
    #[arg(long, value_name = "tcp:127.0.0.1:PORT")]
    control: Option<String>,
    /// The vehicle.
    #[arg(long, value_enum)]
    vehicle: VehicleArg,
    /// Whose flight-controller behaviour the drone plays.
    #[arg(long, value_enum, default_value_t = AutopilotArg::Px4)]
    autopilot: AutopilotArg,
    /// Where the flight controller streams MAVLink (it also answers whoever sends to it).
    #[arg(long, default_value = "udp:127.0.0.1:14540")]
    mavlink: String,
    /// Where the flight controller listens (port 0: any free port; printed at start).
    #[arg(long, default_value = "udp:127.0.0.1:14580")]
    mavlink_listen: String,
    /// Simulation speed: 1 is real time, 5 five times faster; "inf" as fast as possible; 0
    /// starts paused (resume or step over --control).
    #[arg(long, default_value_t = 1.0)]
    speed: f64,
    /// Stop after this much simulation time (default: run until Ctrl-C).
    #[arg(long)]
    duration_s: Option<f64>,
    /// PX4-like offboard-loss failsafe action.
    #[arg(long, value_enum, default_value_t = OffboardLossArg::Land)]
    offboard_loss: OffboardLossArg,
    /// Write the run report (start pose, true trajectory at 10 Hz) as JSON here on exit.
    #[arg(long)]
    report: Option<PathBuf>,
    /// The ROS 2 domain id (default: `ROS_DOMAIN_ID`, else 0). DDS stays on 127.0.0.1. The
    /// drone speaks ROS 2 (`/clock`, `/tf`, the camera) only with this or --camera.
    #[arg(long)]
    ros_domain: Option<u16>,
    /// Whose `NavigateToPose` layout the rover's Nav2 speaks: jazzy or humble.
    #[arg(long, default_value = "jazzy")]
    ros_distro: String,
    /// The camera's stream: WIDTHxHEIGHT@HZ (e.g. 640x480@15), or "off" (default: 640x480@15;
    /// for the drone off unless --ros-domain is given).
    #[arg(long)]
    camera: Option<String>,
    /// Rover: put the camera servo on an emulated sysfs PWM channel in this folder
    /// (`pwmchip0/pwm0`, 0.5–2.5 ms over ±π, gta-onboard's `[servo.pwm]` defaults with
    /// `sysfs_root` set to it): the servo follows the channel's duty cycle, not /servo/command.
    #[arg(long, value_name = "DIR")]
    servo_pwm: Option<PathBuf>,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum AutopilotArg {
    Px4,
    Ardupilot,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum OffboardLossArg {
    Land,
    Hold,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum DistanceArg {
    Geodesic,
    Euclidean,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum VehicleArg {
    Rover,
    Drone,
}

/// What `scene --json` writes.
#[derive(Debug, Serialize)]
struct Annotations<'a> {
    scene: &'a Scene,
    ground_truth: Vec<GridSummary>,
    mjcf_geoms: usize,
}

/// Wall-clock time, for the timings printed on stderr.
#[expect(
    clippy::disallowed_methods,
    reason = "benchmark numbers printed by the CLI are wall-clock, not simulation time"
)]
fn now() -> Instant {
    Instant::now()
}

/// How many physics steps `scene --check` times.
const CHECK_STEPS: u32 = 1000;

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

fn write_stdout(text: &str) -> Result<()> {
    let mut out = std::io::stdout().lock();
    out.write_all(text.as_bytes())
        .and_then(|()| out.flush())
        .context("writing to stdout")
}

/// `gta-sim scene --mesh FILE.obj`: the MJCF of a mesh scene and its ground truth.
fn mesh_scene(path: &Path, out: Option<&Path>, json: Option<&Path>, check: bool) -> Result<()> {
    use gta_sim::world::mesh_scene::{self, MeshTruth};
    let t0 = now();
    let scene = mesh_scene::load(path)?;
    let truth = MeshTruth::new(&scene);
    let t_truth = t0.elapsed();
    let xml = mesh_scene::write_mjcf(&scene, "");
    let ground_truth: Vec<serde_json::Value> = Vehicle::ALL
        .iter()
        .map(|&v| {
            let g = truth.grid(v);
            serde_json::json!({
                "vehicle": v.name(),
                "cells": g.grid().len(),
                "navigable_area_m2": g.navigable_area_m2(),
            })
        })
        .collect();
    eprintln!(
        "gta-sim scene: mesh {}: {} pieces, {} triangles, moved {:.3} m down to put the floor at \
         z = 0; load and ground truth {:.2} ms; {}",
        path.display(),
        scene.pieces.len(),
        scene
            .pieces
            .iter()
            .map(|p| p.triangles.len())
            .sum::<usize>(),
        scene.floor_offset_m,
        ms(t_truth),
        serde_json::to_string(&ground_truth)?
    );
    if check {
        let mut physics = Physics::from_mjcf(&xml).context("loading the mesh MJCF in MuJoCo")?;
        for _ in 0..CHECK_STEPS {
            physics.step();
        }
        eprintln!(
            "gta-sim scene: MuJoCo loaded {} geoms and ran {CHECK_STEPS} steps",
            physics.geom_count()
        );
    }
    match out {
        Some(p) => std::fs::write(p, &xml)
            .with_context(|| format!("writing the MJCF to {}", p.display()))?,
        None => write_stdout(&xml)?,
    }
    if let Some(p) = json {
        let annotations = serde_json::json!({
            "scene_id": scene.scene_id,
            "bounds": scene.bounds,
            "floor_offset_m": scene.floor_offset_m,
            "rooms": scene.sidecar.rooms,
            "objects": scene.sidecar.objects,
            "ground_truth": ground_truth,
        });
        std::fs::write(p, serde_json::to_string_pretty(&annotations)?)
            .with_context(|| format!("writing the annotations to {}", p.display()))?;
    }
    Ok(())
}

fn scene(seed: u64, out: Option<&Path>, json: Option<&Path>, check: bool) -> Result<()> {
    let t0 = now();
    let scene = generate_house(seed);
    let t_house = t0.elapsed();
    let t1 = now();
    let truth = GroundTruth::new(&scene);
    let t_truth = t1.elapsed();
    // One geodesic distance field (what scoring an episode costs), from the hallway.
    let t_field = scene
        .rooms
        .first()
        .and_then(|hallway| truth.rover.navigable_point_in(&hallway.interior))
        .and_then(|start| {
            let t = now();
            truth.rover.distance_field(start).map(|_| t.elapsed())
        });
    let t2 = now();
    let xml = mjcf::write_mjcf(&scene);
    let t_mjcf = t2.elapsed();
    eprintln!(
        "gta-sim scene: seed {seed}: {} rooms, {} doorways, {} objects, {} geoms; \
         house {:.2} ms, ground truth (rover + drone grids, {} cells each) {:.2} ms, \
         one geodesic distance field {:.2} ms, MJCF {:.2} ms ({} bytes)",
        scene.rooms.len(),
        scene.doorways.len(),
        scene.objects.len(),
        mjcf::geom_count(&scene),
        ms(t_house),
        truth.rover.grid().len(),
        ms(t_truth),
        t_field.map_or(f64::NAN, ms),
        ms(t_mjcf),
        xml.len()
    );
    if check {
        let t3 = now();
        let mut physics =
            Physics::from_mjcf(&xml).context("loading the generated MJCF in MuJoCo")?;
        let t_load = t3.elapsed();
        let t4 = now();
        for _ in 0..CHECK_STEPS {
            physics.step();
        }
        let t_steps = t4.elapsed();
        eprintln!(
            "gta-sim scene: MuJoCo loaded {} geoms, {} bodies in {:.2} ms; {CHECK_STEPS} steps of {} s at {:.2} µs per step",
            physics.geom_count(),
            physics.body_count(),
            ms(t_load),
            physics.timestep_s(),
            t_steps.as_secs_f64() * 1e6 / f64::from(CHECK_STEPS)
        );
    }
    match out {
        Some(path) => std::fs::write(path, &xml)
            .with_context(|| format!("writing the MJCF to {}", path.display()))?,
        None => write_stdout(&xml)?,
    }
    if let Some(path) = json {
        let annotations = Annotations {
            scene: &scene,
            ground_truth: truth.summary(),
            mjcf_geoms: mjcf::geom_count(&scene),
        };
        episode::save(path, &annotations).context("writing the annotations")?;
    }
    Ok(())
}

fn metrics(
    episodes: &Path,
    gt: Option<&Path>,
    trajectories: &Path,
    distance: DistanceArg,
    vehicle: Option<VehicleArg>,
) -> Result<()> {
    let episodes_path = episodes;
    let mut episodes: EpisodeFile = episode::load(episodes).context("reading the episodes")?;
    // A mesh scene_id is found beside the episode file (else from the working directory).
    for e in &mut episodes.episodes {
        if gta_sim::world::mesh_scene::is_mesh_scene_id(&e.scene_id) {
            e.scene_id =
                gta_sim::world::mesh_scene::resolve(&e.scene_id, Some(episodes_path), None)
                    .display()
                    .to_string();
        }
    }
    let gt: Option<GroundTruthFile> = gt
        .map(|path| episode::load(path).context("reading the gt file"))
        .transpose()?;
    let trajectories: TrajectoryFile =
        episode::load(trajectories).context("reading the trajectories")?;
    let mode = match distance {
        DistanceArg::Geodesic => DistanceMode::Geodesic,
        DistanceArg::Euclidean => DistanceMode::Euclidean,
    };
    let vehicle = vehicle.map(|v| match v {
        VehicleArg::Rover => Vehicle::Rover,
        VehicleArg::Drone => Vehicle::Drone,
    });
    let report = eval::evaluate(&episodes, gt.as_ref(), &trajectories, mode, vehicle)
        .context("scoring the trajectories")?;
    if !report.ignored_trajectories.is_empty() {
        eprintln!(
            "gta-sim metrics: ignored {} trajectories of episodes not in the episode file",
            report.ignored_trajectories.len()
        );
    }
    let text = serde_json::to_string_pretty(&report).context("encoding the report")?;
    write_stdout(&(text + "\n"))
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Scene {
            seed,
            mesh,
            out,
            json,
            check,
        } => match (seed, mesh) {
            (_, Some(mesh)) => mesh_scene(&mesh, out.as_deref(), json.as_deref(), check),
            (Some(seed), None) => scene(seed, out.as_deref(), json.as_deref(), check),
            (None, None) => anyhow::bail!("give --seed or --mesh"),
        },
        Command::Metrics {
            episodes,
            gt,
            trajectories,
            distance,
            vehicle,
        } => metrics(&episodes, gt.as_deref(), &trajectories, distance, vehicle),
        Command::Episodes {
            seed,
            mesh,
            count,
            vehicle,
            out,
            gt,
            stairs,
            episode_seed,
        } => match (seed, mesh) {
            (_, Some(mesh)) => mesh_episodes(
                &mesh,
                count,
                vehicle.unwrap_or(VehicleArg::Rover),
                episode_seed,
                out.as_deref(),
                gt.as_deref(),
            ),
            (Some(seed), None) if stairs => {
                stair_episodes(seed, count, vehicle, out.as_deref(), gt.as_deref())
            }
            (Some(seed), None) => episodes(
                seed,
                count,
                vehicle.unwrap_or(VehicleArg::Rover),
                out.as_deref(),
                gt.as_deref(),
            ),
            (None, None) => anyhow::bail!("give --seed or --mesh"),
        },
        Command::Benchmark { out, check } => benchmark(&out, check),
        Command::Serve(args) => serve(&args),
        Command::Run(args) => mission(&args),
        Command::Eval(args) => evaluate(&args),
        Command::DroneBench { scene, sim_s } => drone_bench(&scene, sim_s),
    }
}

fn mission(args: &RunArgs) -> Result<()> {
    use gta_sim::mission::{self, Brain, MissionConfig, Progress};
    let model_env = std::env::var("GTA_MLLM_BASE_URL").is_ok_and(|v| !v.is_empty());
    let brain = match args.brain {
        None if model_env => Brain::OpenAi,
        Some(BrainArg::Openai) => Brain::OpenAi,
        Some(BrainArg::Replay) => Brain::Replay(args.replay.clone().context("--replay FILE")?),
        Some(BrainArg::Oracle) | None => Brain::Oracle,
    };
    let vehicle = match args.vehicle {
        VehicleArg::Drone => Vehicle::Drone,
        VehicleArg::Rover => Vehicle::Rover,
    };
    write_stdout(&match &brain {
        Brain::Oracle => "brain: oracle (privileged: it follows the episode's reference path; \
             set GTA_MLLM_BASE_URL, GTA_MLLM_MODEL and GTA_MLLM_API_KEY to use a model)\n"
            .to_owned(),
        Brain::OpenAi => "brain: openai (the model at GTA_MLLM_BASE_URL)\n".to_owned(),
        Brain::Replay(f) => format!("brain: replay of {}\n", f.display()),
    })?;
    let bin_dir = match &args.bin_dir {
        Some(d) => d.clone(),
        None => std::env::current_exe()?
            .parent()
            .context("the directory of gta-sim")?
            .to_owned(),
    };
    let out = args.out.clone().unwrap_or_else(|| {
        PathBuf::from(format!("runs/episode-{}-{}", args.episode, vehicle.name()))
    });
    let config = MissionConfig {
        episode_id: args.episode,
        episodes_file: args.episodes.clone(),
        scenes_dir: args.scenes.clone(),
        vehicle,
        autopilot: match args.autopilot {
            AutopilotArg::Px4 => "px4".into(),
            AutopilotArg::Ardupilot => "ardupilot".into(),
        },
        brain,
        speed: args.speed,
        camera: args.camera.clone(),
        ros_domain: args.ros_domain,
        out_dir: out,
        bin_dir,
        max_steps: args.max_steps,
        max_time_s: args.max_time_s,
        realtime_reasoning: args.realtime_reasoning,
        lockstep: args.lockstep,
        operator_only: args.operator_only,
        link_cut: args.link_cut,
    };
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    {
        let stop = std::sync::Arc::clone(&stop);
        ctrlc::set_handler(move || stop.store(true, std::sync::atomic::Ordering::Relaxed))
            .context("installing the Ctrl-C handler")?;
    }
    let mut print = |p: Progress| {
        let line = match p {
            Progress::Note(text) => format!("{text}\n"),
            Progress::Step {
                step,
                action,
                outcome,
                to_goal_m,
                alerts,
            } => {
                let d = to_goal_m.map_or_else(|| "?".to_owned(), |d| format!("{d:.1}"));
                let mut line = format!("step {step:>2}: {action} -> {outcome}; {d} m to the goal");
                for a in alerts {
                    line.push_str("\n         alert ");
                    line.push_str(&a);
                }
                line + "\n"
            }
        };
        let _ = write_stdout(&line);
    };
    let result = mission::run(&config, &mut print, &|| {
        stop.load(std::sync::atomic::Ordering::Relaxed)
    })?;
    let m = &result.metrics;
    write_stdout(&format!(
        "episode {}: {} after {} steps{}; NE {:.2} m, SR {}, OSR {}, SPL {:.2}, nDTW {:.2}, TL {:.1} m\n\
         episode folder: {}\n",
        args.episode,
        result.status,
        result.steps,
        result.reason.map(|r| format!(" ({r})")).unwrap_or_default(),
        m.distance_to_goal,
        m.success,
        m.oracle_success,
        m.spl,
        m.ndtw,
        m.path_length,
        result.out_dir.display()
    ))?;
    Ok(())
}

fn episodes(
    seed: u64,
    count: usize,
    vehicle: VehicleArg,
    out: Option<&Path>,
    gt: Option<&Path>,
) -> Result<()> {
    use gta_sim::episode::generate::{self, GenerateParams, generate_episodes};

    let scene = generate_house(seed);
    let truth = GroundTruth::new(&scene);
    let params = GenerateParams {
        vehicle: match vehicle {
            VehicleArg::Rover => Vehicle::Rover,
            VehicleArg::Drone => Vehicle::Drone,
        },
        ..GenerateParams::new(&scene, count)
    };
    let specs = generate_episodes(&scene, &truth, &params);
    if specs.len() < count {
        eprintln!(
            "gta-sim episodes: only {} of {count} episodes could be generated in {}",
            specs.len(),
            scene.scene_id
        );
    }
    let file = generate::to_file(&specs);
    match out {
        Some(path) => episode::save(path, &file).context("writing the episodes")?,
        None => write_stdout(
            &(serde_json::to_string_pretty(&file).context("encoding the episodes")? + "\n"),
        )?,
    }
    if let Some(path) = gt {
        episode::save(path, &generate::gt_file(&specs)).context("writing the gt file")?;
    }
    Ok(())
}

fn stair_episodes(
    seed: u64,
    count: usize,
    vehicle: Option<VehicleArg>,
    out: Option<&Path>,
    gt: Option<&Path>,
) -> Result<()> {
    use gta_sim::episode::generate;
    use gta_sim::world::storey::generate_two_storey_house;

    let house = generate_two_storey_house(seed)
        .with_context(|| format!("seed {seed}'s house has no room for a stair"))?;
    let specs = match vehicle {
        // The rover cannot climb: its episodes stay on the ground floor.
        Some(VehicleArg::Rover) => {
            episode::stairs::one_storey_episodes(&house, Vehicle::Rover, count, seed * 100)
        }
        Some(VehicleArg::Drone) | None => {
            episode::stairs::stair_episodes(&house, count, seed * 100)
        }
    };
    anyhow::ensure!(
        !specs.is_empty(),
        "no episode in {} for the {}",
        house.scene.scene_id,
        if matches!(vehicle, Some(VehicleArg::Rover)) {
            "rover"
        } else {
            "drone"
        }
    );
    if specs.len() < count {
        eprintln!(
            "gta-sim episodes: only {} of {count} episodes could be generated in {}",
            specs.len(),
            house.scene.scene_id
        );
    }
    let file = generate::to_file(&specs);
    match out {
        Some(path) => episode::save(path, &file).context("writing the episodes")?,
        None => write_stdout(
            &(serde_json::to_string_pretty(&file).context("encoding the episodes")? + "\n"),
        )?,
    }
    if let Some(path) = gt {
        episode::save(path, &generate::gt_file(&specs)).context("writing the gt file")?;
    }
    Ok(())
}

/// The `scene_id` episodes of the mesh scene at `mesh` get when written to `out`: its path
/// relative to `out`'s folder when it lies under it, else its absolute path (as given without
/// `out`), so [`gta_sim::world::mesh_scene::resolve`] finds it again.
fn mesh_scene_id(mesh: &Path, out: Option<&Path>) -> Result<String> {
    let Some(out) = out else {
        return Ok(mesh.display().to_string());
    };
    let abs =
        std::fs::canonicalize(mesh).with_context(|| format!("cannot read {}", mesh.display()))?;
    let dir = out
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let dir = std::fs::canonicalize(dir)
        .with_context(|| format!("the folder of {} does not exist", out.display()))?;
    Ok(abs
        .strip_prefix(&dir)
        .map_or_else(|_| abs.display().to_string(), |r| r.display().to_string()))
}

/// `gta-sim episodes --mesh FILE.obj`: VLN episodes of a mesh scene.
fn mesh_episodes(
    mesh: &Path,
    count: usize,
    vehicle: VehicleArg,
    seed: u64,
    out: Option<&Path>,
    gt: Option<&Path>,
) -> Result<()> {
    use gta_sim::episode::generate;
    use gta_sim::episode::mesh::{MeshEpisodeParams, mesh_episodes};
    use gta_sim::world::mesh_scene;

    let vehicle = match vehicle {
        VehicleArg::Rover => Vehicle::Rover,
        VehicleArg::Drone => Vehicle::Drone,
    };
    let mut scene = mesh_scene::load(mesh)?;
    scene.scene_id = mesh_scene_id(mesh, out)?;
    let grid = mesh_scene::nav_grid(&scene, vehicle, gta_sim::truth::CELL_M);
    let params = MeshEpisodeParams {
        count,
        vehicle,
        first_id: 0,
        seed,
    };
    let specs = mesh_episodes(&scene, &grid, &params);
    anyhow::ensure!(
        !specs.is_empty(),
        "no episode in {}: the {} finds no two points at least {} m apart (geodesic) on its grid",
        mesh.display(),
        vehicle.name(),
        generate::MIN_GEODESIC_M
    );
    if specs.len() < count {
        eprintln!(
            "gta-sim episodes: only {} of {count} episodes could be generated in {}",
            specs.len(),
            mesh.display()
        );
    }
    let file = generate::to_file(&specs);
    match out {
        Some(path) => episode::save(path, &file).context("writing the episodes")?,
        None => write_stdout(
            &(serde_json::to_string_pretty(&file).context("encoding the episodes")? + "\n"),
        )?,
    }
    if let Some(path) = gt {
        episode::save(path, &generate::gt_file(&specs)).context("writing the gt file")?;
    }
    Ok(())
}

fn benchmark(dir: &Path, check: bool) -> Result<()> {
    use gta_sim::episode::benchmark::Benchmark;

    let t0 = now();
    let set = Benchmark::build();
    let built = t0.elapsed();
    if check {
        let differ = set
            .differences(dir)
            .context("comparing the benchmark set")?;
        anyhow::ensure!(
            differ.is_empty(),
            "the benchmark set differs from its generator in: {} (regenerate with gta-sim benchmark --out {})",
            differ.join(", "),
            dir.display()
        );
    } else {
        set.write(dir).context("writing the benchmark set")?;
    }
    eprintln!(
        "gta-sim benchmark: {} episodes and {} stair episodes built in {:.0} ms; {} {}",
        set.episodes.len(),
        set.stairs.len(),
        ms(built),
        if check { "up to date in" } else { "written to" },
        dir.display()
    );
    Ok(())
}

/// `X,Y,YAW` as three numbers.
fn parse_start(text: &str) -> Result<[f64; 3], String> {
    let v: Vec<f64> = text
        .split(',')
        .map(|p| p.trim().parse::<f64>().map_err(|e| format!("{p:?}: {e}")))
        .collect::<Result<_, _>>()?;
    match v.as_slice() {
        [x, y, yaw] if v.iter().all(|a| a.is_finite()) => Ok([*x, *y, *yaw]),
        _ => Err(format!("{text:?} is not X,Y,YAW")),
    }
}

/// `udp:HOST:PORT` (or `HOST:PORT`) on loopback.
fn udp_addr(text: &str) -> Result<std::net::SocketAddr> {
    let addr: std::net::SocketAddr = text
        .strip_prefix("udp:")
        .unwrap_or(text)
        .parse()
        .with_context(|| format!("{text:?} is not udp:HOST:PORT"))?;
    anyhow::ensure!(
        addr.ip().is_loopback(),
        "{text}: the simulator only talks on loopback (127.0.0.1)"
    );
    Ok(addr)
}

/// A start: `[x, y, yaw]` and the floor height.
type Start = ([f64; 3], f64);

/// The scene and the start of a serve run: --episode's, then
/// --scene and --start over them.
fn scene_and_start(args: &ServeArgs) -> Result<(String, Option<Start>)> {
    let mut scene = args.scene.clone();
    let mut start = None;
    if let Some(id_text) = &args.episode {
        let episode = if let Some(path) = &args.episodes {
            let file: EpisodeFile = episode::load(path).context("reading the episodes")?;
            file.episodes
                .into_iter()
                .find(|e| e.episode_id.to_string() == *id_text)
                .with_context(|| format!("no episode {id_text} in {}", path.display()))?
        } else {
            let id: u64 = id_text
                .parse()
                .with_context(|| format!("benchmark episode ids are numbers, not {id_text:?}"))?;
            episode::benchmark::episode(id)
                .with_context(|| format!("the shipped benchmark has no episode {id}"))?
        };
        let (p, yaw) = episode.start_world();
        let episode_scene = if gta_sim::world::mesh_scene::is_mesh_scene_id(&episode.scene_id) {
            gta_sim::world::mesh_scene::resolve(
                &episode.scene_id,
                args.episodes.as_deref(),
                args.scenes.as_deref(),
            )
            .display()
            .to_string()
        } else {
            episode.scene_id.clone()
        };
        if let Some(s) = &scene {
            let a: gta_sim::serve::SceneSpec = s.parse()?;
            let b: gta_sim::serve::SceneSpec = episode_scene.parse()?;
            // Two spellings of one mesh file are the same scene.
            let same_file = match (&a, &b) {
                (gta_sim::serve::SceneSpec::Mesh(x), gta_sim::serve::SceneSpec::Mesh(y)) => {
                    std::fs::canonicalize(x)
                        .ok()
                        .is_some_and(|x| std::fs::canonicalize(y).ok().is_some_and(|y| x == y))
                }
                _ => false,
            };
            anyhow::ensure!(
                a == b || same_file,
                "--scene {s} is not episode {id_text}'s scene {episode_scene}"
            );
        }
        scene = Some(episode_scene);
        // Drone episodes are at flight height: the vehicle starts on the floor under it.
        start = Some(([p[0], p[1], yaw], gta_sim::world::storey::floor_under(p[2])));
    }
    if let Some(s) = args.start {
        start = Some((s, args.start_z.unwrap_or(0.0)));
    }
    let scene = scene.context("give --scene or --episode")?;
    Ok((scene, start))
}

/// `tcp:HOST:PORT` (or `HOST:PORT`) on loopback.
fn tcp_addr(text: &str) -> Result<std::net::SocketAddr> {
    let addr: std::net::SocketAddr = text
        .strip_prefix("tcp:")
        .unwrap_or(text)
        .parse()
        .with_context(|| format!("{text:?} is not tcp:HOST:PORT"))?;
    anyhow::ensure!(
        addr.ip().is_loopback(),
        "{text}: the simulator only talks on loopback (127.0.0.1)"
    );
    Ok(addr)
}

/// The control port of --control, serving `handle` until `stop`; prints where it listens.
fn start_control(
    args: &ServeArgs,
    handle: &gta_sim::control::ControlHandle,
    stop: &std::sync::Arc<std::sync::atomic::AtomicBool>,
) -> Result<Option<std::thread::JoinHandle<()>>> {
    let Some(text) = &args.control else {
        return Ok(None);
    };
    let addr = tcp_addr(text)?;
    let listener = gta_sim::control::bind(addr)
        .with_context(|| format!("binding the control port at {addr}"))?;
    let local = listener.local_addr()?;
    let thread = gta_sim::control::serve_tcp(listener, handle.clone(), std::sync::Arc::clone(stop))
        .context("starting the control port")?;
    write_stdout(&format!(
        "control listening tcp:{local} (pause, resume, step N, status, set_speed X)\n"
    ))?;
    Ok(Some(thread))
}

fn serve(args: &ServeArgs) -> Result<()> {
    use gta_sim::control::Controller;
    use gta_sim::serve::{DroneSim, MavlinkUdp, SceneSpec, Server};
    use gta_sim::vehicle::fc::{Autopilot, OffboardLossAction};

    if matches!(args.vehicle, VehicleArg::Rover) {
        return serve_rover(args);
    }
    anyhow::ensure!(
        args.servo_pwm.is_none(),
        "--servo-pwm: the drone has no camera servo (it yaws for the scan)"
    );
    let autopilot = match args.autopilot {
        AutopilotArg::Px4 => Autopilot::Px4,
        AutopilotArg::Ardupilot => Autopilot::ArduPilot,
    };
    let (scene_text, start) = scene_and_start(args)?;
    let scene: SceneSpec = scene_text.parse()?;
    let target = udp_addr(&args.mavlink)?;
    let listen = udp_addr(&args.mavlink_listen)?;
    let start =
        start.map(|([x, y, yaw], z)| gta_sim::vehicle::drone::StartPose::on_ground(x, y, z, yaw));
    let mut sim =
        DroneSim::with_start(&scene, autopilot, start).context("building the drone's world")?;
    sim.fc_mut()
        .set_offboard_loss_action(match args.offboard_loss {
            OffboardLossArg::Land => OffboardLossAction::Land,
            OffboardLossArg::Hold => OffboardLossAction::Hold,
        });
    let link = MavlinkUdp::bind(listen, Some(target), autopilot)
        .with_context(|| format!("binding the MAVLink socket at {listen}"))?;
    let local = link.local_addr()?;
    let start = *sim.start();
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    {
        let stop = std::sync::Arc::clone(&stop);
        ctrlc::set_handler(move || stop.store(true, std::sync::atomic::Ordering::Relaxed))
            .context("installing the Ctrl-C handler")?;
    }
    let (mut controller, handle) = Controller::new(gta_sim::clock::Pacing::from_speed(args.speed));
    let [x, y, z] = start.position;
    write_stdout(&format!(
        "gta-sim serve: scene {} vehicle drone autopilot {} speed {} physics {} Hz\n\
         mavlink listening udp:{local} streaming to udp:{target}\n\
         start pose world x {x:.3} y {y:.3} z {z:.3} yaw {:.3} rad (local NED origin; north = +x, east = -y, down = -z)\n",
        sim.scene_id(),
        match autopilot {
            Autopilot::Px4 => "px4",
            Autopilot::ArduPilot => "ardupilot",
        },
        args.speed,
        (1.0 / sim.clock().step_s()).round(),
        start.yaw_rad,
    ))?;
    let mut server = Server::new(sim, link);
    if args.ros_domain.is_some() || args.camera.is_some() {
        use gta_sim::ros2::node::{domain_id_from_env, loopback_context, topics};
        let domain = match args.ros_domain {
            Some(d) => d,
            None => domain_id_from_env()?.unwrap_or(0),
        };
        let camera_text = args.camera.as_deref().unwrap_or(DEFAULT_CAMERA);
        let context = loopback_context(domain).context("making the DDS participant")?;
        let ros =
            gta_sim::ros2::drone::DroneRos::new(&context, server.sim(), camera_arg(camera_text)?)
                .context("starting the drone's ROS 2 node")?;
        server = server.with_ros(ros);
        write_stdout(&format!(
            "ros2 domain {domain} on 127.0.0.1 only; node /{}; topics {} {} {} {} {} (camera {camera_text})\n",
            gta_sim::ros2::drone::NODE_NAME,
            topics::CLOCK,
            topics::TF,
            topics::COLOR,
            topics::DEPTH,
            topics::CAMERA_INFO,
        ))?;
    }
    let control = start_control(args, &handle, &stop)?;
    let report = server
        .run_controlled(&mut controller, &stop, args.duration_s)
        .context("running the simulator");
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    if let Some(t) = control {
        let _ = t.join();
    }
    let report = report?;
    eprintln!(
        "gta-sim serve: stopped at {:.3} s simulation time after {} steps; {} MAVLink messages in, {} out; {} camera frames; {} collisions",
        report.sim_s,
        report.steps,
        report.messages_received,
        report.messages_sent,
        report.camera_frames,
        report.collisions
    );
    if let Some(path) = &args.report {
        episode::save(path, &report).context("writing the run report")?;
    }
    Ok(())
}

fn drone_bench(scene: &str, sim_s: f64) -> Result<()> {
    use gta_sim::serve::{DroneSim, SceneSpec};
    use gta_sim::vehicle::fc::{Autopilot, Mode, Setpoint};

    let spec: SceneSpec = scene.parse()?;
    let mut sim = DroneSim::new(&spec, Autopilot::Px4).context("building the drone's world")?;
    let start = sim.start().position;
    let steps = (sim_s / sim.clock().step_s()).round() as u64;
    let setpoint_every = (0.05 / sim.clock().step_s()).round() as u64;
    // Hover 1.5 m above the start, sweeping ±0.5 m in x every 4 s (stays inside a room).
    let setpoint = |t: f64| Setpoint {
        position: [
            Some(
                start[0]
                    + if ((t / 4.0) as u64).is_multiple_of(2) {
                        0.5
                    } else {
                        -0.5
                    },
            ),
            Some(start[1]),
            Some(start[2] + 1.5),
        ],
        yaw_rad: Some(0.0),
        ..Setpoint::default()
    };
    let t0 = now();
    for k in 0..steps {
        let t = sim.clock().now_s();
        if k % setpoint_every == 0 {
            let (fc, s) = sim.fc_and_state();
            fc.position_target(setpoint(t), &s);
            if k > 0 && fc.mode() != Mode::Offboard && t > 0.6 {
                let _ = fc.set_mode(Mode::Offboard, &s);
                let _ = fc.arm();
            }
        }
        sim.step();
    }
    let wall = t0.elapsed().as_secs_f64();
    let sim_done = sim.clock().now_s();
    let report = serde_json::json!({
        "bench": "drone",
        "scene": sim.scene_id(),
        "physics_hz": (1.0 / sim.clock().step_s()).round(),
        "sim_s": sim_done,
        "wall_s": wall,
        "real_time_factor": sim_done / wall,
        "us_per_step": wall * 1e6 / steps as f64,
        "armed_at_end": sim.fc().armed(),
        "collisions": sim.fc().collisions(),
    });
    write_stdout(&(report.to_string() + "\n"))
}

/// The camera's stream when ROS 2 is on and --camera is not given.
const DEFAULT_CAMERA: &str = "640x480@15";

/// `WIDTHxHEIGHT@HZ` or `off`.
fn camera_arg(text: &str) -> Result<Option<gta_sim::ros2::server::CameraOptions>> {
    if text == "off" {
        return Ok(None);
    }
    let parse = || -> Option<gta_sim::ros2::server::CameraOptions> {
        let (size, rate) = text.split_once('@')?;
        let (w, h) = size.split_once('x')?;
        Some(gta_sim::ros2::server::CameraOptions {
            width: w.parse().ok()?,
            height: h.parse().ok()?,
            rate_hz: rate.parse().ok().filter(|r: &f64| *r > 0.0)?,
        })
    };
    parse()
        .map(Some)
        .with_context(|| format!("--camera {text:?} is not WIDTHxHEIGHT@HZ or off"))
}

/// `gta-sim serve --vehicle rover`: the rover behind an emulated Nav2 over ROS 2.
fn serve_rover(args: &ServeArgs) -> Result<()> {
    use gta_sim::control::Controller;
    use gta_sim::ros2::node::{domain_id_from_env, loopback_context, topics};
    use gta_sim::ros2::server::{RoverOptions, RoverServer};
    use gta_sim::serve::SceneSpec;

    let (scene_text, start) = scene_and_start(args)?;
    let spec: SceneSpec = scene_text.parse()?;
    if let Some((_, z)) = start {
        anyhow::ensure!(
            z.abs() < 1e-9,
            "the rover drives on the ground floor (--start-z 0): it cannot climb stairs"
        );
    }
    let world = spec
        .world(Vehicle::Rover)
        .context("building the rover's world")?;
    let grid = world.grid.with_context(|| {
        format!(
            "the rover plans on ground truth, which scene {} has none of: give a seed, SEED:2f or a mesh scene FILE.obj",
            spec.id()
        )
    })?;
    let [x, y, yaw] = match start {
        Some(([x, y, yaw], _)) => {
            anyhow::ensure!(
                grid.is_navigable([x, y]),
                "scene {}: the start ({x:.3}, {y:.3}) is not navigable for the rover{}",
                spec.id(),
                if matches!(spec, SceneSpec::TwoStorey(_)) {
                    " on the ground floor (it cannot climb the stairs)"
                } else {
                    ""
                }
            );
            [x, y, yaw]
        }
        None => [world.start[0], world.start[1], 0.0],
    };
    let domain = match args.ros_domain {
        Some(d) => d,
        None => domain_id_from_env()?.unwrap_or(0),
    };
    let distro = args
        .ros_distro
        .parse()
        .map_err(|e: String| anyhow::anyhow!(e))?;
    let camera_text = args.camera.as_deref().unwrap_or(DEFAULT_CAMERA);
    let options = RoverOptions {
        distro,
        camera: camera_arg(camera_text)?,
        servo_pwm: args.servo_pwm.clone(),
        ..RoverOptions::default()
    };
    let context = loopback_context(domain).context("making the DDS participant")?;
    let sim = gta_sim::vehicle::rover::RoverSim::from_mjcf(
        &world.mjcf,
        gta_sim::vehicle::rover::start_on_ground(x, y, 0.0, yaw),
    )
    .context("building the rover's world")?;
    let mut server =
        RoverServer::new(sim, grid, spec.id(), &context, &options).context("starting the rover")?;
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    {
        let stop = std::sync::Arc::clone(&stop);
        ctrlc::set_handler(move || stop.store(true, std::sync::atomic::Ordering::Relaxed))
            .context("installing the Ctrl-C handler")?;
    }
    let start = *server.sim().start();
    let [x, y, z] = start.position;
    write_stdout(&format!(
        "gta-sim serve: scene {} vehicle rover distro {} speed {} physics {} Hz\n\
         ros2 domain {domain} on 127.0.0.1 only; node /gta_sim_rover; action {} (nav2_msgs/action/NavigateToPose, goals in map = odom)\n\
         topics {} {} {} {} {} {} {} {} {} (camera {})\n\
         start pose world x {x:.3} y {y:.3} z {z:.3} yaw {:.3} rad (the odom frame's origin)\n",
        server.scene_id(),
        args.ros_distro,
        args.speed,
        (1.0 / server.sim().clock().step_s()).round(),
        topics::NAVIGATE_TO_POSE,
        topics::CLOCK,
        topics::ODOM,
        topics::TF,
        topics::SERVO_COMMAND,
        topics::SERVO_STATE,
        topics::CMD_VEL,
        topics::COLOR,
        topics::DEPTH,
        topics::CAMERA_INFO,
        camera_text,
        start.yaw_rad,
    ))?;
    let (mut controller, handle) = Controller::new(gta_sim::clock::Pacing::from_speed(args.speed));
    let control = start_control(args, &handle, &stop)?;
    let report = server
        .run_controlled(&mut controller, &stop, args.duration_s)
        .context("running the simulator");
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    if let Some(t) = control {
        let _ = t.join();
    }
    let report = report?;
    eprintln!(
        "gta-sim serve: stopped at {:.3} s simulation time after {} steps; {} goals ended; {} camera frames; {} collisions",
        report.sim_s,
        report.steps,
        report.goals.len(),
        report.frames,
        report.collisions
    );
    if let Some(path) = &args.report {
        episode::save(path, &report).context("writing the report")?;
    }
    Ok(())
}

#[derive(Debug, clap::Args)]
struct EvalArgs {
    /// The eval folder: episodes/ID per episode, results.jsonl, summary.md, summary.json,
    /// report.html.
    #[arg(long)]
    out: PathBuf,
    /// An episode file in the R2R-CE layout with numeric ids (`gta-sim episodes` writes them:
    /// seeded houses, or mesh scenes whose `scene_id` names an OBJ file found beside it);
    /// default: the shipped benchmark.
    #[arg(long)]
    episodes: Option<PathBuf>,
    /// Only this episode group (single-room, multi-room, long-horizon, object-goal).
    #[arg(long, alias = "split")]
    group: Option<String>,
    /// Every n-th episode starting at i (i/n, 0 <= i < n), for independent shard jobs.
    #[arg(long)]
    shard: Option<gta_sim::mission::eval::Shard>,
    /// At most this many episodes (after group and shard).
    #[arg(long)]
    max_episodes: Option<usize>,
    /// Parallel workers (each with its own ROS 2 domain: --ros-domain-base + worker).
    #[arg(long, default_value_t = 1)]
    workers: usize,
    /// The ROS 2 domain of the first worker.
    #[arg(long, default_value_t = gta_sim::mission::eval::DOMAIN_BASE)]
    ros_domain_base: u16,
    /// Skip the episodes already in DIR/results.jsonl.
    #[arg(long)]
    resume: bool,
    /// Combine these eval folders' results.jsonl (de-duplicated by id) into --out's
    /// summaries instead of running anything.
    #[arg(long, num_args = 1..)]
    merge: Vec<PathBuf>,
    /// The vehicle.
    #[arg(long, value_enum, default_value_t = VehicleArg::Drone)]
    vehicle: VehicleArg,
    /// The drone's flight controller.
    #[arg(long, value_enum, default_value_t = AutopilotArg::Px4)]
    autopilot: AutopilotArg,
    /// Who answers (default: openai when `GTA_MLLM_BASE_URL` is set, else oracle).
    #[arg(long, value_enum)]
    brain: Option<BrainArg>,
    /// Simulation speed (1: real time).
    #[arg(long, default_value_t = 1.0)]
    speed: f64,
    /// The camera stream, WIDTHxHEIGHT@HZ.
    #[arg(long, default_value = "320x240@15")]
    camera: String,
    /// Where gta-onboard and gta-offboard are (default: next to this binary).
    #[arg(long)]
    bin_dir: Option<PathBuf>,
    /// The step budget of each episode.
    #[arg(long, default_value_t = 40)]
    max_steps: u32,
    /// The time budget of each episode, wall-clock seconds.
    #[arg(long, default_value_t = 900.0)]
    max_time_s: f64,
    /// Let the world run while the brain thinks.
    #[arg(long)]
    realtime_reasoning: bool,
    /// The robot steps the simulator in lockstep (see `gta-sim run --lockstep`).
    #[arg(long, conflicts_with = "realtime_reasoning")]
    lockstep: bool,
}

fn evaluate(args: &EvalArgs) -> Result<()> {
    use gta_sim::mission::eval::{self, EvalConfig};
    use gta_sim::mission::{Brain, MissionConfig};
    if !args.merge.is_empty() {
        let results = eval::merge(&args.merge)?;
        let summary = eval::write_summaries(&args.out, &results)?;
        return write_stdout(&eval::summary_markdown(&summary));
    }
    let all = match &args.episodes {
        Some(path) => {
            let file: EpisodeFile = episode::load(path)?;
            eval::episodes_of(&file).map_err(anyhow::Error::msg)?
        }
        None => eval::benchmark_episodes(),
    };
    let selected = eval::select(&all, args.group.as_deref(), args.shard, args.max_episodes);
    anyhow::ensure!(!selected.is_empty(), "no episodes selected");
    let model_env = std::env::var("GTA_MLLM_BASE_URL").is_ok_and(|v| !v.is_empty());
    let brain = match args.brain {
        None if model_env => Brain::OpenAi,
        Some(BrainArg::Openai) => Brain::OpenAi,
        Some(BrainArg::Replay) => anyhow::bail!("gta-sim eval does not replay; use gta-sim run"),
        Some(BrainArg::Oracle) | None => Brain::Oracle,
    };
    let bin_dir = match &args.bin_dir {
        Some(d) => d.clone(),
        None => std::env::current_exe()?
            .parent()
            .context("the directory of gta-sim")?
            .to_owned(),
    };
    let config = EvalConfig {
        mission: MissionConfig {
            episode_id: 0,
            episodes_file: args.episodes.clone(),
            scenes_dir: None,
            vehicle: match args.vehicle {
                VehicleArg::Drone => Vehicle::Drone,
                VehicleArg::Rover => Vehicle::Rover,
            },
            autopilot: match args.autopilot {
                AutopilotArg::Px4 => "px4".into(),
                AutopilotArg::Ardupilot => "ardupilot".into(),
            },
            brain,
            speed: args.speed,
            camera: args.camera.clone(),
            ros_domain: eval::DOMAIN_BASE,
            out_dir: args.out.clone(),
            bin_dir,
            max_steps: args.max_steps,
            max_time_s: args.max_time_s,
            realtime_reasoning: args.realtime_reasoning,
            lockstep: args.lockstep,
            operator_only: false,
            link_cut: None,
        },
        out_dir: args.out.clone(),
        workers: args.workers,
        ros_domain_base: args.ros_domain_base,
        resume: args.resume,
    };
    write_stdout(&format!(
        "gta-sim eval: {} episodes ({} workers), brain {:?}, into {}\n",
        selected.len(),
        args.workers,
        config.mission.brain,
        args.out.display()
    ))?;
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    {
        let stop = std::sync::Arc::clone(&stop);
        ctrlc::set_handler(move || stop.store(true, std::sync::atomic::Ordering::Relaxed))
            .context("installing the Ctrl-C handler")?;
    }
    let clock = gta_proto::clock::SystemClock::new();
    let progress = |line: &str| {
        let mut err = std::io::stderr().lock();
        let _ = write!(err, "\r{line}   ");
        let _ = err.flush();
    };
    let outcome = eval::run_eval(&config, &selected, &clock, &progress, &|| {
        stop.load(std::sync::atomic::Ordering::Relaxed)
    });
    let _ = writeln!(std::io::stderr());
    let (_, summary) = outcome?;
    write_stdout(&eval::summary_markdown(&summary))?;
    write_stdout(&format!(
        "results: {}\n",
        args.out.join(eval::RESULTS).display()
    ))
}
