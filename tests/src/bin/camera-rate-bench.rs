//! Camera frames over DDS, sent against received (printed, never asserted): `gta-sim serve`
//! (the rover, real time) publishes its RGB-D camera on loopback; this process receives it the
//! way `gta-onboard run` does (the capture thread polling a `Ros2Camera`, stamps on `/clock`)
//! and prints, per second of wall time, the frames delivered, the longest gap between two of
//! them, and the frames missing from the simulator's schedule. `LOAD` threads spin beside it,
//! as a busy companion computer (or a CI machine running tests) would.
//!
//! `cargo run --release -p gta-tests --bin camera-rate-bench -- [WxH@HZ] [SECONDS] [LOAD]
//! [--debug-sim]` (defaults: 320x240@15, 30 s, no load; `--debug-sim` runs the debug build of
//! `gta-sim`, as the tests do).
#![allow(
    clippy::print_stdout,
    clippy::print_stderr,
    clippy::disallowed_methods,
    reason = "a bench binary prints its numbers and measures wall time"
)]

use std::hint::black_box;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context as _, bail};
use gta_onboard::hal::Clock;
use gta_onboard::ros2::capture::{self, CameraTopics, CaptureParams};
use gta_onboard::ros2::{Ros2Camera, SimClock};
use gta_proto::ros::node::{loopback_context, topics};
use gta_tests::workspace::{build, build_release, debug_path, release_path};

const DOMAIN: u16 = 63;

/// A child process killed on drop.
struct Proc(Child);

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn main() -> anyhow::Result<()> {
    let mut debug_sim = false;
    let mut positional = vec![];
    for a in std::env::args().skip(1) {
        if a == "--debug-sim" {
            debug_sim = true;
        } else {
            positional.push(a);
        }
    }
    let camera = positional
        .first()
        .cloned()
        .unwrap_or_else(|| "320x240@15".into());
    let seconds: u64 = positional
        .get(1)
        .map_or(Ok(30), |s| s.parse())
        .context("SECONDS")?;
    let load: usize = positional
        .get(2)
        .map_or(Ok(0), |s| s.parse())
        .context("LOAD")?;
    let hz: f64 = camera
        .split_once('@')
        .and_then(|(_, hz)| hz.parse().ok())
        .context("the camera as WxH@HZ")?;
    let sim_bin = if debug_sim {
        build(&["gta-sim"]);
        debug_path("gta-sim")
    } else {
        build_release(&["gta-sim"]);
        release_path("gta-sim")
    };

    let stop = Arc::new(AtomicBool::new(false));
    let spinners: Vec<_> = (0..load)
        .map(|_| {
            let stop = stop.clone();
            std::thread::spawn(move || {
                let mut x = 1u64;
                while !stop.load(Ordering::Relaxed) {
                    for _ in 0..10_000 {
                        x = black_box(x.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1));
                    }
                }
            })
        })
        .collect();

    let _sim = Proc(
        Command::new(&sim_bin)
            .args(["serve", "--scene", "3", "--vehicle", "rover"])
            .args(["--ros-domain", &DOMAIN.to_string(), "--camera", &camera])
            .args(["--speed", "1", "--duration-s", &(seconds + 60).to_string()])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .with_context(|| format!("starting {}", sim_bin.display()))?,
    );
    let ctx = loopback_context(DOMAIN)?;
    let mut node = gta_onboard::ros2::node(&ctx, "gta_camera_rate_bench")?;
    let mut sim_clock = SimClock::new(&mut node)?;
    let clock = sim_clock.clock();
    let cam = Ros2Camera::new(
        &mut node,
        &CameraTopics {
            color: topics::COLOR.into(),
            depth: topics::DEPTH.into(),
            info: topics::CAMERA_INFO.into(),
        },
        CaptureParams::default(),
    )?;
    let (frames, thread) = capture::spawn(
        move || cam,
        Arc::new(clock.clone()),
        8,
        Duration::from_millis(5),
    )?;

    // Wait for the first frame (discovery), then measure.
    let t0 = Instant::now();
    while frames.try_recv().is_none() {
        sim_clock.poll();
        if t0.elapsed() > Duration::from_mins(1) {
            bail!("no camera frame within 60 s");
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    println!(
        "camera {camera}, {load} spinning threads, {} gta-sim; per second of wall time:",
        if debug_sim { "debug" } else { "release" }
    );
    println!("  s  frames  longest gap ms  missing from schedule  sim time s");
    let period_ns = (1e9 / hz).round() as i64;
    let start = Instant::now();
    let (mut last_stamp, mut last_arrival) = (None::<i64>, Instant::now());
    let (mut total, mut total_missing, mut worst_gap) = (0u64, 0i64, Duration::ZERO);
    let mut second = 1;
    let (mut count, mut gap, mut missing) = (0u64, Duration::ZERO, 0i64);
    while start.elapsed() < Duration::from_secs(seconds) {
        sim_clock.poll();
        while let Some(f) = frames.try_recv() {
            let ns = f.stamp.ns;
            if let Some(prev) = last_stamp {
                missing += ((ns - prev) + period_ns / 2) / period_ns - 1;
            }
            last_stamp = Some(ns);
            gap = gap.max(last_arrival.elapsed());
            last_arrival = Instant::now();
            count += 1;
        }
        if start.elapsed() >= Duration::from_secs(second) {
            gap = gap.max(last_arrival.elapsed());
            println!(
                "{second:>3}  {count:>6}  {:>14.0}  {missing:>21}  {:>10.2}",
                gap.as_secs_f64() * 1e3,
                clock.now().ns as f64 / 1e9
            );
            total += count;
            total_missing += missing;
            worst_gap = worst_gap.max(gap);
            (count, gap, missing) = (0, Duration::ZERO, 0);
            second += 1;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    // the part second at the end
    total += count;
    total_missing += missing;
    worst_gap = worst_gap.max(gap);
    let wall_s = start.elapsed().as_secs_f64();
    let stats = frames.stats();
    stop.store(true, Ordering::Relaxed);
    for s in spinners {
        let _ = s.join();
    }
    thread.stop();
    println!(
        "total: {total} frames in {wall_s:.1} s ({:.1} Hz of {hz}), {total_missing} missing from \
         the schedule, longest gap {:.0} ms; capture drops: {} unpaired, {} too old, {} out of \
         order, {} queue overflow",
        total as f64 / wall_s,
        worst_gap.as_secs_f64() * 1e3,
        stats.unpaired,
        stats.too_old,
        stats.out_of_order,
        stats.queue_overflow
    );
    Ok(())
}
