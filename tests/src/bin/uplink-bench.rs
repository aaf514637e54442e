//! Uplink bytes per second during a synthetic map growth with the budget on, robot and server in
//! one process over TLS on 127.0.0.1 (printed, never asserted).
//!
//! `cargo run --release -p gta-tests --bin uplink-bench -- [BUDGET_BYTES_PER_S] [SECONDS]`
//! (defaults: 250000 = 2 Mbit/s, 6 s). The map grows at 15 Hz as a camera sweeping a room would
//! make it: each frame touches 60 blocks at 5 cm, a third of them new, noisy surfaces, then the
//! uplink flushes and the mirror's hash is compared with the robot's. Each frame's delta alone is
//! printed too, to compare with the coalesced deltas the budget lets through.
#![allow(
    clippy::print_stdout,
    clippy::disallowed_methods,
    reason = "a bench binary prints its numbers and measures wall time"
)]

use std::sync::{Arc, RwLock};
use std::time::{Duration, Instant};

use anyhow::Context as _;
use gta_offboard::link::{self, ServerConfig, ServerCredentials, TokenStore};
use gta_onboard::hal::SystemClock;
use gta_onboard::uplink::{self, Budget, SharedMap, UplinkConfig, parse_fingerprint};
use gta_proto::map::{BlockKey, MapParams, VoxelMap};
use gta_proto::wire::{self, CameraIntrinsics, Hello, VehicleKind};

fn hello() -> Hello {
    Hello {
        robot_id: "bench".into(),
        vehicle_kind: VehicleKind::Rover.into(),
        protocol_version: wire::PROTOCOL_VERSION,
        auth_token: String::new(),
        intrinsics: Some(CameraIntrinsics {
            width_px: 640,
            height_px: 480,
            fx_px: 525.0,
            fy_px: 525.0,
            cx_px: 320.0,
            cy_px: 240.0,
            depth_scale_m: 0.001,
        }),
        map_params: Some(wire::MapParams {
            voxel_size_m: 0.05,
            truncation_m: 0.15,
            block_side_voxels: 8,
        }),
    }
}

/// Frame `f`: 40 re-observed blocks and 20 new ones along a spiral; a plane at a per-block
/// height plus a few quantisation steps of seeded noise, weights growing, colour by position.
fn frame(map: &SharedMap, f: i32) {
    let mut m = map.write().expect("map lock");
    let mut e = m.edit();
    for i in 0..60 {
        let n = if i < 40 {
            f * 20 - 40 + i
        } else {
            f * 20 + i - 40
        };
        if n < 0 {
            continue;
        }
        let key = BlockKey::new(n % 40, (n / 40) % 40, (n / 1600) % 4);
        let Ok(slot) = e.allocate(key) else { continue };
        let Some(b) = e.block_mut(slot) else { continue };
        let h = f32::from((n % 5) as u8) * 0.05;
        for j in 0..b.tsdf.len() {
            // sensor noise of a few quantisation steps, seeded by (frame, block, voxel)
            let noise = ((j as u32 ^ (n as u32) << 9 ^ (f as u32) << 20)
                .wrapping_mul(2_654_435_761)
                >> 29) as f32;
            let z = (j / 64) as f32 * 0.05;
            b.tsdf[j] = (z - h + (noise - 3.5) * 0.002).clamp(-0.15, 0.15);
            b.weight[j] = (b.weight[j] + 1.0).min(64.0);
            b.color[j] = [
                (n * 3) as u8,
                ((j % 64) as u8 * 3).wrapping_add(noise as u8),
                128,
            ];
        }
    }
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let budget: u64 = args.next().map_or(Ok(250_000), |a| a.parse())?;
    let seconds: f64 = args.next().map_or(Ok(6.0), |a| a.parse())?;
    let creds = ServerCredentials::generate_localhost()?;
    let mut tokens = TokenStore::new();
    let token = tokens.issue("bench")?;
    let mut config = ServerConfig::new(tokens);
    config.uplink_budget_bytes_per_s = budget;
    let server = link::serve("127.0.0.1:0".parse()?, &creds, config).await?;
    let map: SharedMap = Arc::new(RwLock::new(VoxelMap::new(MapParams::new(0.05, 0.15)?)));
    let mut c = UplinkConfig::new(
        &server.addr.to_string(),
        parse_fingerprint(&creds.fingerprint)?,
        token,
        hello(),
    );
    c.budget = Budget {
        bytes_per_s: budget,
        burst_bytes: budget / 4,
    };
    let (up, _commands) = uplink::start(c, map.clone(), Arc::new(SystemClock::new()))?;
    let t0 = Instant::now();
    let mut f = 0;
    let mut rate = tokio::time::interval(Duration::from_micros(66_667));
    while t0.elapsed().as_secs_f64() < seconds {
        rate.tick().await;
        f += 1;
        frame(&map, f);
        up.map_changed();
    }
    let grow_s = t0.elapsed().as_secs_f64();
    let during = up.stats();
    let (version, hash, blocks, one_frame) = {
        let m = map.read().expect("map lock");
        let one = m.delta_since(m.version().saturating_sub(1))?.bytes.len();
        (m.version(), m.content_hash(), m.block_count(), one)
    };
    let flushed = tokio::time::timeout(Duration::from_mins(2), async {
        loop {
            let got = server
                .hub
                .with_mirror("bench", |m| (m.version(), m.map().content_hash()));
            if got == Some((version, hash)) {
                return;
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    })
    .await
    .is_ok();
    let total_s = t0.elapsed().as_secs_f64();
    let end = up.stats();
    println!(
        "uplink-bench: budget {budget} B/s ({:.2} Mbit/s), {f} frames at 15 Hz over {grow_s:.2} s, map {blocks} blocks, one frame's delta alone {one_frame} B",
        budget as f64 * 8e-6
    );
    println!(
        "  while growing: {} B sent = {:.0} B/s ({:.2} Mbit/s), {} deltas (mean {:.0} B, largest {} B)",
        during.bytes_sent,
        during.bytes_sent as f64 / grow_s,
        during.bytes_sent as f64 * 8e-6 / grow_s,
        during.deltas_sent,
        during.bytes_sent as f64 / during.deltas_sent.max(1) as f64,
        during.largest_delta_bytes
    );
    println!(
        "  flush: mirror at version {version} with the robot's hash: {flushed}, {:.2} s after growth stopped; total {} B = {:.0} B/s",
        total_s - grow_s,
        end.bytes_sent,
        end.bytes_sent as f64 / total_s
    );
    up.stop().context("uplink")?;
    server.shutdown().await?;
    anyhow::ensure!(flushed, "the mirror did not catch up");
    Ok(())
}
