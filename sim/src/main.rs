//! `gta-sim`: the simulator's command line.
//!
//! - `gta-sim scene --seed N [--out FILE.xml] [--json FILE] [--check]` generates the house of a
//!   seed and writes its MJCF (to stdout without `--out`) and its annotations (rooms, doorways,
//!   objects with labels and colours, the ground-truth grids); timings go to stderr.
//! - `gta-sim metrics --episodes FILE [--gt FILE] --trajectories FILE [--distance
//!   geodesic|euclidean] [--vehicle rover|drone]` scores trajectories with the VLN-CE metrics and
//!   prints JSON: per episode and the mean.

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
        #[arg(long)]
        seed: u64,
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
        /// Whose ground-truth grid gives geodesic distances.
        #[arg(long, value_enum, default_value_t = VehicleArg::Rover)]
        vehicle: VehicleArg,
    },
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
    vehicle: VehicleArg,
) -> Result<()> {
    let episodes: EpisodeFile = episode::load(episodes).context("reading the episodes")?;
    let gt: Option<GroundTruthFile> = gt
        .map(|path| episode::load(path).context("reading the gt file"))
        .transpose()?;
    let trajectories: TrajectoryFile =
        episode::load(trajectories).context("reading the trajectories")?;
    let mode = match distance {
        DistanceArg::Geodesic => DistanceMode::Geodesic,
        DistanceArg::Euclidean => DistanceMode::Euclidean,
    };
    let vehicle = match vehicle {
        VehicleArg::Rover => Vehicle::Rover,
        VehicleArg::Drone => Vehicle::Drone,
    };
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
            out,
            json,
            check,
        } => scene(seed, out.as_deref(), json.as_deref(), check),
        Command::Metrics {
            episodes,
            gt,
            trajectories,
            distance,
            vehicle,
        } => metrics(&episodes, gt.as_deref(), &trajectories, distance, vehicle),
    }
}
