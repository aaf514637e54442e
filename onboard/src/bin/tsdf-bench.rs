//! TSDF integration benchmark on the shared RGB-D dataset (`shared/bench/tsdf/dataset`).
//!
//! ```text
//! cargo run --release -p gta-onboard --bin tsdf-bench -- --data ../shared/bench/tsdf/dataset \
//!     [--voxel 0.05] [--trunc 0.15] [--threads N] [--noisy] [--mesh out.ply]
//! ```
//!
//! Decodes every frame first, then times [`TsdfIntegrator::integrate`] per frame. Without
//! `--threads` it runs once on one thread and once on all cores (a fresh map each time) and
//! checks that both maps are bit-identical. Human-readable lines go to stderr; the last line of
//! stdout is one JSON object (the keys without prefix describe the first run).

// A bench binary: its report is its stdout.
#![allow(clippy::print_stdout)]

use std::fs::File;
use std::io::{BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail, ensure};
use clap::Parser;
use gta_onboard::mapping::{
    CameraIntrinsics, DepthFrame, DepthImage, IntegrationStats, IntegratorConfig,
    ObservationWeight, SignedDistance, TsdfIntegrator,
};
use gta_proto::map::{MapParams, VoxelMap};
use nalgebra::{Isometry3, Matrix3, Translation3, UnitQuaternion};
use serde::Deserialize;
use serde_json::{Value, json};

#[derive(Debug, Parser)]
#[allow(clippy::struct_excessive_bools)] // command-line switches
#[command(about = "Times TSDF integration of the shared RGB-D dataset")]
struct Args {
    /// Dataset folder (holding dataset.json).
    #[arg(long)]
    data: PathBuf,
    /// Voxel size, metres.
    #[arg(long, default_value_t = 0.05)]
    voxel: f32,
    /// Truncation distance, metres.
    #[arg(long, default_value_t = 0.15)]
    trunc: f32,
    /// Worker threads (0 = all cores). Omitted: one run on 1 thread, one on all cores.
    #[arg(long)]
    threads: Option<usize>,
    /// Use the noisy depth images (`depth_noisy/`).
    #[arg(long)]
    noisy: bool,
    /// Write the marching-cubes mesh of the (first run's) map to this PLY file.
    #[arg(long)]
    mesh: Option<PathBuf>,
    /// Integrate only N frames (0 = all).
    #[arg(long, default_value_t = 0)]
    frames: usize,
    /// Skip the first N frames of the dataset.
    #[arg(long, default_value_t = 0)]
    skip: usize,
    /// Allocation tile side in pixels (0 = automatic, 1 = every pixel).
    #[arg(long, default_value_t = 0)]
    alloc_tile: u32,
    /// Observation weight: 1 per observation, or falling with depth² beyond 1 m.
    #[arg(long, value_enum, default_value_t = Weighting::Constant)]
    weighting: Weighting,
    /// Signed distance of one observation: along the viewing ray, or the plain z-depth
    /// difference.
    #[arg(long, value_enum, default_value_t = Distance::Ray)]
    distance: Distance,
    /// Cap of the accumulated weight.
    #[arg(long, default_value_t = 255.0)]
    max_weight: f32,
    /// Do not fuse colour.
    #[arg(long)]
    no_color: bool,
    /// Integrate the whole sequence this many times per run (timings over all passes).
    #[arg(long, default_value_t = 1)]
    repeat: usize,
    /// Copy each frame into a fresh buffer just before its timed call (as a camera driver
    /// delivers it, and as the `Open3D` harness builds its `RGBDImage`), so it starts in cache.
    #[arg(long)]
    warm: bool,
    /// Encode each frame's map delta (outside the timed region) to report its size.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    deltas: bool,
    /// Write per-frame timings and counters (first run) to this CSV file.
    #[arg(long)]
    per_frame_csv: Option<PathBuf>,
    /// Voxel kernel build: `auto` picks AVX2 + FMA where the CPU has them, `portable` forces
    /// the baseline build (both give bit-identical maps).
    #[arg(long, value_enum, default_value_t = Kernel::Auto)]
    kernel: Kernel,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Kernel {
    Auto,
    Portable,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Distance {
    Ray,
    Z,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Weighting {
    Constant,
    Falling,
}

#[derive(Debug, Deserialize)]
struct Meta {
    width: u32,
    height: u32,
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    depth_scale: f64,
    depth_max: f64,
    frames: Vec<FrameMeta>,
}

#[derive(Debug, Deserialize)]
#[allow(non_snake_case)] // the dataset's field name
struct FrameMeta {
    depth: String,
    color: String,
    T_world_camera: [[f64; 4]; 4],
}

/// One decoded frame.
struct Frame {
    depth: Vec<u16>,
    color: Vec<u8>,
    world_from_camera: Isometry3<f64>,
}

fn read_png(path: &Path) -> Result<(png::OutputInfo, Vec<u8>)> {
    let file = File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let mut decoder = png::Decoder::new(BufReader::new(file));
    decoder.set_transformations(png::Transformations::EXPAND);
    let mut reader = decoder
        .read_info()
        .with_context(|| format!("reading {}", path.display()))?;
    let size = reader
        .output_buffer_size()
        .with_context(|| format!("{}: image too large", path.display()))?;
    let mut buf = vec![0; size];
    let info = reader
        .next_frame(&mut buf)
        .with_context(|| format!("decoding {}", path.display()))?;
    buf.truncate(info.buffer_size());
    Ok((info, buf))
}

fn load_frame(root: &Path, meta: &Meta, fm: &FrameMeta, noisy: bool) -> Result<Frame> {
    let depth_rel = if noisy {
        fm.depth.replacen("depth/", "depth_noisy/", 1)
    } else {
        fm.depth.clone()
    };
    let (info, bytes) = read_png(&root.join(&depth_rel))?;
    ensure!(
        info.bit_depth == png::BitDepth::Sixteen && info.color_type == png::ColorType::Grayscale,
        "{depth_rel}: expected a 16-bit grey PNG, got {:?} {:?}",
        info.bit_depth,
        info.color_type
    );
    ensure!(
        (info.width, info.height) == (meta.width, meta.height),
        "{depth_rel}: {}x{} does not match dataset.json",
        info.width,
        info.height
    );
    let depth = bytes
        .chunks_exact(2)
        .map(|b| u16::from_be_bytes([b[0], b[1]]))
        .collect();
    let (info, bytes) = read_png(&root.join(&fm.color))?;
    ensure!(
        info.bit_depth == png::BitDepth::Eight,
        "{}: expected 8-bit colour",
        fm.color
    );
    let color = match info.color_type {
        png::ColorType::Rgb => bytes,
        png::ColorType::Rgba => bytes
            .chunks_exact(4)
            .flat_map(|p| [p[0], p[1], p[2]])
            .collect(),
        png::ColorType::Grayscale => bytes.iter().flat_map(|&g| [g, g, g]).collect(),
        other => bail!("{}: unsupported colour type {other:?}", fm.color),
    };
    let t = &fm.T_world_camera;
    let rot = Matrix3::from_fn(|i, j| t[i][j]);
    let world_from_camera = Isometry3::from_parts(
        Translation3::new(t[0][3], t[1][3], t[2][3]),
        UnitQuaternion::from_matrix(&rot),
    );
    Ok(Frame {
        depth,
        color,
        world_from_camera,
    })
}

fn proc_status_mb(key: &str) -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with(key))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// Resets the peak-RSS counter (`VmHWM`) so each run reports its own peak; Linux ≥ 4.0.
fn reset_peak_rss() {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let pos = q * (sorted.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

fn median_u64(mut xs: Vec<u64>) -> f64 {
    xs.sort_unstable();
    let v: Vec<f64> = xs.iter().map(|&x| x as f64).collect();
    percentile(&v, 0.5)
}

/// A hash of the map's content in key order (bit-exact comparison of runs).
fn content_hash(map: &VoxelMap) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |x: u32| {
        h ^= u64::from(x);
        h = h.wrapping_mul(0x0100_0000_01b3);
    };
    for key in map.sorted_keys() {
        let Some(block) = map.block(key) else {
            continue;
        };
        eat(key.x as u32);
        eat(key.y as u32);
        eat(key.z as u32);
        for i in 0..block.tsdf.len() {
            eat(block.tsdf[i].to_bits());
            eat(block.weight[i].to_bits());
            let [r, g, b] = block.color[i];
            eat(u32::from_le_bytes([r, g, b, 0]));
        }
    }
    h
}

struct RunResult {
    threads: usize,
    wide_vectors: bool,
    ms: Vec<f64>,
    stats: Vec<IntegrationStats>,
    peak_rss_mb: Option<f64>,
    map: VoxelMap,
    delta_bytes: Vec<u64>,
    /// Time to encode each frame's delta (content hash included), milliseconds.
    delta_ms: Vec<f64>,
    snapshot_bytes: Option<u64>,
}

#[allow(clippy::disallowed_methods)] // bench binaries read the OS clock (DESIGN §9)
fn timed<T>(f: impl FnOnce() -> T) -> (T, Duration) {
    let t0 = Instant::now();
    let out = f();
    (out, t0.elapsed())
}

fn run(args: &Args, meta: &Meta, frames: &[Frame], threads: usize) -> Result<RunResult> {
    let params = MapParams::new(args.voxel, args.trunc)?;
    let mut map = VoxelMap::new(params);
    let config = IntegratorConfig {
        max_depth_m: meta.depth_max as f32,
        max_weight: args.max_weight,
        weighting: match args.weighting {
            Weighting::Constant => ObservationWeight::Constant,
            Weighting::Falling => ObservationWeight::FallingWithDepth {
                reference_depth_m: 1.0,
            },
        },
        distance: match args.distance {
            Distance::Ray => SignedDistance::AlongRay,
            Distance::Z => SignedDistance::ZDepth,
        },
        integrate_color: !args.no_color,
        threads,
        allocation_tile_px: args.alloc_tile,
        ..IntegratorConfig::default()
    };
    let mut integrator = TsdfIntegrator::new(config)?;
    integrator.set_wide_vectors(args.kernel == Kernel::Auto);
    let wide_vectors = integrator.wide_vectors();
    let intrinsics = CameraIntrinsics {
        width: meta.width,
        height: meta.height,
        fx: meta.fx,
        fy: meta.fy,
        cx: meta.cx,
        cy: meta.cy,
    };
    reset_peak_rss();
    let mut ms = Vec::with_capacity(frames.len() * args.repeat);
    let mut stats = Vec::with_capacity(frames.len() * args.repeat);
    let mut delta_bytes = Vec::with_capacity(frames.len() * args.repeat);
    let mut delta_ms = Vec::with_capacity(frames.len() * args.repeat);
    let (mut depth_buf, mut color_buf) = (Vec::new(), Vec::new());
    for _ in 0..args.repeat {
        for f in frames {
            let (depth, color) = if args.warm {
                depth_buf.clone_from(&f.depth);
                color_buf.clone_from(&f.color);
                (&depth_buf, &color_buf)
            } else {
                (&f.depth, &f.color)
            };
            let frame = DepthFrame {
                intrinsics,
                world_from_camera: f.world_from_camera,
                depth: DepthImage::U16 {
                    data: depth,
                    metres_per_unit: (1.0 / meta.depth_scale) as f32,
                },
                color: Some(color),
            };
            let before = map.version();
            let (result, dt) = timed(|| integrator.integrate(&mut map, &frame));
            stats.push(result?);
            ms.push(dt.as_secs_f64() * 1e3);
            if args.deltas {
                // Outside the timed region: this frame's map delta, as the uplink would send it.
                let (delta, dt) = timed(|| map.delta_since(before));
                let delta = delta.context("encoding a frame delta")?;
                delta_bytes.push(delta.bytes.len() as u64);
                delta_ms.push(dt.as_secs_f64() * 1e3);
            }
        }
    }
    let peak_rss_mb = proc_status_mb("VmHWM:");
    let snapshot_bytes = Some(map.snapshot().context("encoding the snapshot")?.bytes.len() as u64);
    Ok(RunResult {
        threads: integrator.threads(),
        wide_vectors,
        ms,
        stats,
        peak_rss_mb,
        map,
        delta_bytes,
        delta_ms,
        snapshot_bytes,
    })
}

fn summary(args: &Args, r: &RunResult) -> Value {
    let mut sorted = r.ms.clone();
    sorted.sort_by(f64::total_cmp);
    let mean = sorted.iter().sum::<f64>() / sorted.len().max(1) as f64;
    // with --repeat: per frame of the sequence the fastest of its passes (less noise)
    let per_seq = r.ms.len() / args.repeat.max(1);
    let mut best: Vec<f64> = (0..per_seq)
        .map(|i| {
            (0..args.repeat)
                .filter_map(|k| r.ms.get(k * per_seq + i))
                .copied()
                .fold(f64::INFINITY, f64::min)
        })
        .collect();
    best.sort_by(f64::total_cmp);
    let col = |f: fn(&IntegrationStats) -> u64| median_u64(r.stats.iter().map(f).collect());
    let block_bytes = std::mem::size_of::<gta_proto::map::Block>();
    json!({
        "threads": r.threads,
        "kernel": if r.wide_vectors { "avx2+fma" } else { "portable" },
        "frames": r.ms.len(),
        "ms_per_frame_median": percentile(&sorted, 0.5),
        "ms_per_frame_p95": percentile(&sorted, 0.95),
        "ms_per_frame_mean": mean,
        "ms_per_frame_median_best_of_repeats": percentile(&best, 0.5),
        "ms_per_frame_min": sorted.first().copied().unwrap_or(f64::NAN),
        "ms_per_frame_max": sorted.last().copied().unwrap_or(f64::NAN),
        "blocks": r.map.block_count(),
        "blocks_never_observed": r.map.blocks().filter(|(_, b)| b.weight.iter().all(|&w| w == 0.0)).count(),
        "map_mb": (r.map.block_count() * block_bytes) as f64 / (1024.0 * 1024.0),
        "peak_rss_mb": r.peak_rss_mb,
        "snapshot_bytes": r.snapshot_bytes,
        "delta_bytes_median": if r.delta_bytes.is_empty() { Value::Null } else { json!(median_u64(r.delta_bytes.clone())) },
        "delta_encode_ms_median": if r.delta_ms.is_empty() { Value::Null } else {
            let mut d = r.delta_ms.clone();
            d.sort_by(f64::total_cmp);
            json!(percentile(&d, 0.5))
        },
        "valid_pixels_median": col(|s| s.valid_pixels),
        "blocks_visited_median": col(|s| s.blocks_visited),
        "blocks_updated_median": col(|s| s.blocks_updated),
        "blocks_allocated_median": col(|s| s.blocks_allocated),
        "voxels_visited_median": col(|s| s.blocks_visited) * 512.0,
        "voxels_updated_median": col(|s| s.voxels_updated),
        "voxel": args.voxel,
        "trunc": args.trunc,
        "noisy": args.noisy,
    })
}

fn main() -> Result<()> {
    let args = Args::parse();
    let meta: Meta = serde_json::from_reader(BufReader::new(
        File::open(args.data.join("dataset.json"))
            .with_context(|| format!("opening {}/dataset.json", args.data.display()))?,
    ))
    .context("parsing dataset.json")?;
    let skip = args.skip.min(meta.frames.len());
    let n = if args.frames == 0 {
        meta.frames.len() - skip
    } else {
        args.frames.min(meta.frames.len() - skip)
    };
    let (frames, load) = timed(|| -> Result<Vec<Frame>> {
        meta.frames[skip..skip + n]
            .iter()
            .map(|fm| load_frame(&args.data, &meta, fm, args.noisy))
            .collect()
    });
    let frames = frames?;
    let rss_after_load = proc_status_mb("VmRSS:");
    eprintln!(
        "loaded {} frames ({}x{}{}) in {:.2} s, RSS {:.0} MB",
        frames.len(),
        meta.width,
        meta.height,
        if args.noisy { ", noisy depth" } else { "" },
        load.as_secs_f64(),
        rss_after_load.unwrap_or(f64::NAN)
    );
    let all = std::thread::available_parallelism().map_or(1, std::num::NonZero::get);
    let thread_runs = match args.threads {
        Some(t) => vec![t],
        None if all > 1 => vec![1, 0],
        None => vec![1],
    };
    let mut results = Vec::new();
    for &t in &thread_runs {
        let r = run(&args, &meta, &frames, t)?;
        let s = summary(&args, &r);
        eprintln!(
            "voxel {} trunc {} threads {}: {:.3} ms/frame median, p95 {:.3}, {} blocks, \
             {:.0} voxels updated/frame, peak RSS {:.0} MB",
            args.voxel,
            args.trunc,
            r.threads,
            s["ms_per_frame_median"].as_f64().unwrap_or(f64::NAN),
            s["ms_per_frame_p95"].as_f64().unwrap_or(f64::NAN),
            r.map.block_count(),
            s["voxels_updated_median"].as_f64().unwrap_or(f64::NAN),
            r.peak_rss_mb.unwrap_or(f64::NAN),
        );
        results.push((r, s));
    }
    let identical = results
        .windows(2)
        .all(|w| content_hash(&w[0].0.map) == content_hash(&w[1].0.map));
    if results.len() > 1 {
        eprintln!("maps of all runs bit-identical: {identical}");
    }
    if let Some(path) = &args.per_frame_csv {
        let r = &results[0].0;
        let mut w = BufWriter::new(File::create(path)?);
        writeln!(
            w,
            "frame,ms,valid_pixels,blocks_allocated,blocks_visited,blocks_updated,voxels_updated"
        )?;
        for (i, (ms, s)) in r.ms.iter().zip(&r.stats).enumerate() {
            writeln!(
                w,
                "{i},{ms:.4},{},{},{},{},{}",
                s.valid_pixels,
                s.blocks_allocated,
                s.blocks_visited,
                s.blocks_updated,
                s.voxels_updated
            )?;
        }
        w.flush()?;
    }
    if let Some(path) = &args.mesh {
        write_mesh(&results[0].0.map, path)?;
        eprintln!("mesh written to {}", path.display());
    }
    let mut out = results[0].1.clone();
    out["rss_after_load_mb"] = json!(rss_after_load);
    out["runs"] = Value::Array(results.iter().map(|(_, s)| s.clone()).collect());
    out["runs_bit_identical"] = json!(identical);
    if let Some((_, s)) = results.get(1) {
        out["all_threads"] = s.clone();
    }
    println!("{out}");
    Ok(())
}

fn write_mesh(map: &VoxelMap, path: &Path) -> Result<()> {
    let mesh = map.extract_mesh();
    let file = File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let mut w = BufWriter::new(file);
    mesh.write_ply(&mut w)
        .with_context(|| format!("writing {}", path.display()))?;
    w.flush()?;
    eprintln!(
        "mesh: {} vertices, {} triangles",
        mesh.vertices.len(),
        mesh.triangles.len()
    );
    Ok(())
}
