//! CPU and peak memory of mapping 640×480 at 15 Hz from a recording (issue 4, Benchmarks).
//!
//! ```text
//! # once: the shared TSDF dataset as a gta-onboard recording, stamped at 15 Hz
//! cargo run --release -p gta-onboard --bin replay-bench -- \
//!     --make-recording /tmp/gta-bench --data ../shared/bench/tsdf/dataset [--passes 3] [--noisy]
//! # then: replay it in real time and measure
//! cargo run --release -p gta-onboard --bin replay-bench -- /tmp/gta-bench/gta-bench-*.mcap \
//!     [--rate 1] [--threads N]
//! ```
//!
//! The replay is `gta-onboard replay`'s ([`gta_onboard::record::replay`]): streaming read,
//! zstd decompression, image decoding and TSDF integration, paced at `--rate` times the
//! recorded 15 Hz. Reported: cores used (process CPU time / wall time), peak RSS (`VmHWM`),
//! integration time, and whether the map hash equals the recorded one. Human-readable lines go
//! to stderr; the last line of stdout is one JSON object. Targets (issue 4): ≤ 1 core,
//! ≤ 200 MB.

// A bench binary: its report is its stdout.
#![allow(clippy::print_stdout, clippy::print_stderr)]

use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{Context, Result, bail, ensure};
use clap::Parser;
use gta_onboard::config::Config;
use gta_onboard::hal::{Clock, SystemClock, duration_between};
use gta_onboard::mapping::{CameraIntrinsics, TsdfIntegrator};
use gta_onboard::record::replay::{ReplayOptions, replay};
use gta_onboard::record::{Recorder, RecorderOptions};
use gta_onboard::ros2::capture::{CapturedFrame, DepthData};
use gta_proto::map::VoxelMap;
use gta_proto::wire::Timestamp;
use nalgebra::{Isometry3, Matrix3, Translation3, UnitQuaternion};
use serde::Deserialize;
use serde_json::json;

#[derive(Debug, Parser)]
#[command(about = "CPU and peak RSS of mapping from a recording")]
struct Args {
    /// The recording to replay.
    recording: Option<PathBuf>,
    /// Instead: write a recording of the dataset into this directory.
    #[arg(long)]
    make_recording: Option<PathBuf>,
    /// The dataset folder (holding dataset.json), for --make-recording.
    #[arg(long)]
    data: Option<PathBuf>,
    /// Passes over the dataset's frames in the recording.
    #[arg(long, default_value_t = 3)]
    passes: usize,
    /// Record the noisy depth images (`depth_noisy/`: σ = 0.0042·z² m), which compress less.
    #[arg(long)]
    noisy: bool,
    /// Frame rate of the recording's stamps.
    #[arg(long, default_value_t = 15.0)]
    hz: f64,
    /// Replay pace: multiple of the recorded rate (0: as fast as possible).
    #[arg(long, default_value_t = 1.0)]
    rate: f64,
    /// Mapping threads (default: the recorded config's).
    #[arg(long)]
    threads: Option<usize>,
}

#[derive(Debug, Deserialize)]
struct Meta {
    width: u32,
    height: u32,
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    frames: Vec<FrameMeta>,
}

#[derive(Debug, Deserialize)]
#[allow(non_snake_case)] // the dataset's field name
struct FrameMeta {
    depth: String,
    color: String,
    T_world_camera: [[f64; 4]; 4],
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

fn load(
    root: &Path,
    meta: &Meta,
    fm: &FrameMeta,
    noisy: bool,
) -> Result<(Vec<u16>, Vec<u8>, Isometry3<f64>)> {
    let depth_rel = if noisy {
        fm.depth.replacen("depth/", "depth_noisy/", 1)
    } else {
        fm.depth.clone()
    };
    let (info, bytes) = read_png(&root.join(&depth_rel))?;
    ensure!(
        info.bit_depth == png::BitDepth::Sixteen
            && (info.width, info.height) == (meta.width, meta.height),
        "{depth_rel}: expected a {}x{} 16-bit PNG",
        meta.width,
        meta.height
    );
    let depth = bytes
        .chunks_exact(2)
        .map(|b| u16::from_be_bytes([b[0], b[1]]))
        .collect();
    let (info, bytes) = read_png(&root.join(&fm.color))?;
    let color = match info.color_type {
        png::ColorType::Rgb => bytes,
        png::ColorType::Rgba => bytes
            .chunks_exact(4)
            .flat_map(|p| [p[0], p[1], p[2]])
            .collect(),
        other => bail!("{}: unsupported colour type {other:?}", fm.color),
    };
    let t = &fm.T_world_camera;
    let rot = Matrix3::from_fn(|i, j| t[i][j]);
    let pose = Isometry3::from_parts(
        Translation3::new(t[0][3], t[1][3], t[2][3]),
        UnitQuaternion::from_matrix(&rot),
    );
    Ok((depth, color, pose))
}

fn make_recording(dir: &Path, data: &Path, passes: usize, hz: f64, noisy: bool) -> Result<()> {
    let meta: Meta = serde_json::from_reader(BufReader::new(
        File::open(data.join("dataset.json")).context("opening dataset.json")?,
    ))?;
    let config_path = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/sim-drone.toml");
    let mut config = Config::load(&config_path)?;
    "bench".clone_into(&mut config.robot.id);
    let clock = SystemClock::new();
    let start = clock.now();
    let mut options = RecorderOptions::from_config(&config.recording);
    dir.clone_into(&mut options.dir);
    options.min_free_bytes = 0;
    options.quota_bytes = u64::MAX;
    let mut rec = Recorder::with_options(options, &config.robot.id, &config.to_toml()?, start)?;
    let k = CameraIntrinsics {
        width: meta.width,
        height: meta.height,
        fx: meta.fx,
        fy: meta.fy,
        cx: meta.cx,
        cy: meta.cy,
    };
    let mut map = VoxelMap::new(config.mapping.map_params()?);
    let mut integrator = TsdfIntegrator::new(config.mapping.integrator_config())?;
    let period_ns = 1e9 / hz;
    let mut n: i64 = 0;
    for pass in 0..passes {
        eprintln!("pass {}/{passes}", pass + 1);
        for fm in &meta.frames {
            let (depth, color, pose) = load(data, &meta, fm, noisy)?;
            #[allow(clippy::cast_possible_truncation, clippy::cast_precision_loss)]
            let stamp = Timestamp::from_ns(i64::from(start) + (n as f64 * period_ns) as i64);
            n += 1;
            let frame = CapturedFrame {
                stamp,
                frame_id: "camera_color_optical_frame".to_owned(),
                intrinsics: k,
                depth: DepthData::Millimetres(depth),
                color,
            };
            integrator.integrate(&mut map, &frame.depth_frame(pose))?;
            // Never drop: wait for the writer.
            while rec.queued_bytes() > 16 << 20 {
                std::thread::sleep(Duration::from_millis(2));
            }
            ensure!(rec.record_frame(&frame, Some(&pose)), "frame dropped");
            rec.record_pose(stamp, &pose, Some(&pose));
            rec.record_map(stamp, &map);
        }
    }
    let fin = rec.finish(clock.now(), &map)?;
    let size = std::fs::metadata(&fin.path)?.len();
    eprintln!(
        "{n} frames, {:.1} MB, hash {}",
        size as f64 / 1e6,
        fin.content_hash
    );
    println!("{}", fin.path.display());
    Ok(())
}

fn proc_status_mb(key: &str) -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with(key))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

#[cfg(target_os = "linux")]
fn cpu_time() -> Duration {
    let t = rustix::time::clock_gettime(rustix::time::ClockId::ProcessCPUTime);
    Duration::new(
        u64::try_from(t.tv_sec).unwrap_or(0),
        u32::try_from(t.tv_nsec).unwrap_or(0),
    )
}

#[cfg(not(target_os = "linux"))]
fn cpu_time() -> Duration {
    Duration::ZERO
}

fn bench(path: &Path, rate: f64, threads: Option<usize>) -> Result<()> {
    let clock = SystemClock::new();
    let options = ReplayOptions {
        rate: (rate > 0.0).then_some(rate),
        threads,
    };
    let rss_before = proc_status_mb("VmRSS:").unwrap_or(f64::NAN);
    let cpu0 = cpu_time();
    let t0 = clock.now();
    let r = replay(path, &options, &clock)?;
    let wall = duration_between(t0, clock.now());
    let cpu = cpu_time().saturating_sub(cpu0);
    let cores = cpu.as_secs_f64() / wall.as_secs_f64().max(1e-9);
    let peak = proc_status_mb("VmHWM:").unwrap_or(f64::NAN);
    #[allow(clippy::cast_precision_loss)]
    let per_frame_ms = r.integrate_time.as_secs_f64() * 1e3 / (r.integrated.max(1) as f64);
    #[allow(clippy::cast_precision_loss)]
    let fps = r.integrated as f64 / wall.as_secs_f64().max(1e-9);
    eprintln!(
        "{} frames in {:.2} s ({fps:.1} Hz): {:.3} cores, peak RSS {peak:.1} MB (at start {rss_before:.1} MB), integration {per_frame_ms:.2} ms/frame, hash {}",
        r.integrated,
        wall.as_secs_f64(),
        cores,
        if r.matches() == Some(true) {
            "equal"
        } else {
            "DIFFERENT"
        }
    );
    println!(
        "{}",
        json!({
            "recording": path.display().to_string(),
            "rate": rate,
            "frames": r.integrated,
            "wall_s": wall.as_secs_f64(),
            "fps": fps,
            "cpu_s": cpu.as_secs_f64(),
            "cores": cores,
            "peak_rss_mb": peak,
            "rss_at_start_mb": rss_before,
            "integrate_ms_per_frame": per_frame_ms,
            "hash_equal": r.matches() == Some(true),
        })
    );
    Ok(())
}

fn main() -> Result<()> {
    let args = Args::parse();
    if let Some(dir) = &args.make_recording {
        let data = args
            .data
            .as_deref()
            .context("--make-recording needs --data DATASET")?;
        return make_recording(dir, data, args.passes, args.hz, args.noisy);
    }
    let Some(path) = &args.recording else {
        bail!("give a recording to replay, or --make-recording DIR --data DATASET");
    };
    bench(path, args.rate, args.threads)
}
