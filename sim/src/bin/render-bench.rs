//! RGB-D rendering benchmark: milliseconds per frame of [`RgbdCamera`] on a generated house.
//!
//! ```text
//! cargo run --release -p gta-sim --bin render-bench -- [--seed 1] [--frames 60]
//! ```
//!
//! For 320×240 and 640×480, with the depth model off and on, renders `--frames` frames (after
//! five untimed ones) from poses cycling through the house's rooms and headings, and times each
//! whole `render` call (scene update, draw, read-back, flip, depth linearisation, noise). Also
//! times `MuJoCo` ray casting of the same 320×240 view, the ground truth the tests compare with.
//! Human-readable lines go to stderr; the last line of stdout is one JSON object.

// A bench binary: its report is its stdout.
#![allow(clippy::print_stdout)]

use std::time::Instant;

use anyhow::{Context, Result};
use clap::Parser;
use gta_sim::camera::{
    CameraConfig, DEFAULT_GEOM_GROUPS, DepthNoise, Intrinsics, RgbdCamera, ray_cast_depth,
    world_from_optical,
};
use gta_sim::physics::Physics;
use gta_sim::world::{generate_house, mjcf::write_mjcf};
use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use serde_json::{Map, Value, json};

#[derive(Debug, Parser)]
#[command(about = "Times headless RGB-D rendering on a generated house")]
struct Args {
    /// House seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Timed frames per configuration.
    #[arg(long, default_value_t = 60)]
    frames: usize,
}

/// Median and 95th percentile of the samples, milliseconds.
fn stats(mut ms: Vec<f64>) -> (f64, f64) {
    ms.sort_by(f64::total_cmp);
    let at = |q: f64| ms[((ms.len() - 1) as f64 * q).round() as usize];
    (at(0.5), at(0.95))
}

#[allow(clippy::disallowed_methods)] // bench binaries read the OS clock (DESIGN §9)
fn time_ms<T>(f: impl FnOnce() -> T) -> (T, f64) {
    let t0 = Instant::now();
    let out = f();
    (out, t0.elapsed().as_secs_f64() * 1e3)
}

fn main() -> Result<()> {
    let args = Args::parse();
    let scene = generate_house(args.seed);
    let mut physics = Physics::from_mjcf(&write_mjcf(&scene)).context("loading the house")?;
    physics.data_mut().forward();
    let poses: Vec<Isometry3<f64>> = scene
        .rooms
        .iter()
        .flat_map(|room| {
            let [x, y] = room.interior.centre();
            (0..4).map(move |k| {
                world_from_optical(&Isometry3::from_parts(
                    Translation3::new(x, y, 1.2),
                    UnitQuaternion::from_euler_angles(0.0, 0.1, 0.4 + f64::from(k) * 1.57),
                ))
            })
        })
        .collect();
    eprintln!(
        "house seed {}: {} rooms, {} geoms, {} poses, {} timed frames per configuration",
        args.seed,
        scene.rooms.len(),
        physics.geom_count(),
        poses.len(),
        args.frames
    );

    let mut report = Map::new();
    report.insert("seed".into(), json!(args.seed));
    report.insert("frames".into(), json!(args.frames));
    for (w, h) in [(320u32, 240u32), (640, 480)] {
        for noise in [false, true] {
            let config = CameraConfig {
                intrinsics: Intrinsics::d435_at(w, h),
                noise: noise.then(|| DepthNoise::d435_at(7, w)),
                ..CameraConfig::default()
            };
            let mut camera = RgbdCamera::new(physics.model(), config)?;
            let mut samples = Vec::with_capacity(args.frames);
            let mut valid = 0usize;
            for i in 0..args.frames + 5 {
                let pose = &poses[i % poses.len()];
                let stamp = i as i64 * 66_666_667;
                let (frame, ms) = time_ms(|| camera.render(&mut physics, pose, stamp));
                let frame = frame?;
                if i >= 5 {
                    samples.push(ms);
                    valid += frame.depth_m.iter().filter(|d| **d > 0.0).count();
                }
            }
            let (median, p95) = stats(samples);
            let key = format!("{w}x{h}{}", if noise { "_noise" } else { "" });
            let valid_fraction = valid as f64 / (args.frames * (w * h) as usize) as f64;
            eprintln!(
                "{key:>16}: median {median:6.2} ms, p95 {p95:6.2} ms per RGB-D frame ({:.0} % pixels with depth)",
                100.0 * valid_fraction
            );
            report.insert(format!("{key}_median_ms"), json!(median));
            report.insert(format!("{key}_p95_ms"), json!(p95));
        }
    }
    let k = Intrinsics::d435_at(320, 240);
    let mut samples = Vec::new();
    for i in 0..10.min(args.frames) {
        let pose = &poses[i % poses.len()];
        let (_, ms) = time_ms(|| ray_cast_depth(&mut physics, &k, pose, DEFAULT_GEOM_GROUPS, 20.0));
        samples.push(ms);
    }
    let (median, p95) = stats(samples);
    eprintln!(
        "raycast 320x240: median {median:6.2} ms, p95 {p95:6.2} ms (mj_multiRay ground truth)"
    );
    report.insert("raycast_320x240_median_ms".into(), json!(median));
    println!("{}", Value::Object(report));
    Ok(())
}
