//! Property tests of the map link: deltas, snapshots, the content hash, and hostile input.
// Tests may unwrap (STYLE §2.3); clippy's allow-unwrap-in-tests does not reach helper functions
// of an integration test crate.
#![allow(clippy::unwrap_used)]

use gta_proto::map::delta::{HEADER_LEN, TRAILER_LEN};
use gta_proto::map::{
    ApplyOutcome, BLOCK_VOXELS, BlockKey, DecodeLimits, DecodedDelta, Delta, DeltaError,
    MAX_BLOCK_COORD, MapParams, VoxelMap, dequantise_tsdf, dequantise_weight, quantise_tsdf,
    quantise_weight,
};
use proptest::prelude::*;

/// One change: blocks (small coordinates so that edits overlap) filled from a seed.
#[derive(Debug, Clone)]
struct Change {
    blocks: Vec<((i8, i8, i8), u64)>,
}

fn change() -> impl Strategy<Value = Change> {
    prop::collection::vec(((-3i8..3, -3i8..3, -2i8..2), any::<u64>()), 1..5)
        .prop_map(|blocks| Change { blocks })
}

fn params() -> MapParams {
    MapParams::new(0.05, 0.15).unwrap()
}

/// xorshift64*, so block contents come from one seed.
fn rng(seed: u64) -> impl FnMut() -> u64 {
    let mut s = seed | 1;
    move || {
        s ^= s >> 12;
        s ^= s << 25;
        s ^= s >> 27;
        s.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
}

fn apply_change(map: &mut VoxelMap, change: &Change) {
    let trunc = map.params().truncation_m;
    let mut edit = map.edit();
    for &((x, y, z), seed) in &change.blocks {
        let slot = edit
            .allocate(BlockKey::new(x.into(), y.into(), z.into()))
            .unwrap();
        let block = edit.block_mut(slot).unwrap();
        let mut r = rng(seed);
        let density = r() % 4; // 0: few voxels touched .. 3: all
        for i in 0..BLOCK_VOXELS {
            if r() % 4 > density {
                continue;
            }
            let v = r();
            // Distances beyond the truncation too, weights past 255 and fractional.
            block.tsdf[i] = ((v % 4001) as f32 / 1000.0 - 2.0) * trunc;
            block.weight[i] = match (v >> 16) % 4 {
                0 => 0.0,
                1 => ((v >> 20) % 1000) as f32 / 997.0,
                2 => ((v >> 20) % 300) as f32,
                _ => 1.0,
            };
            block.color[i] = [(v >> 32) as u8, (v >> 40) as u8, (v >> 48) as u8];
        }
    }
}

fn map_of(changes: &[Change]) -> VoxelMap {
    let mut map = VoxelMap::new(params());
    for c in changes {
        apply_change(&mut map, c);
    }
    map
}

fn mirror_of(map: &VoxelMap) -> VoxelMap {
    let mut mirror = VoxelMap::new(*map.params());
    mirror.apply(&map.snapshot().unwrap()).unwrap();
    mirror
}

/// Version and hash: what must not move when an apply fails.
fn state(map: &VoxelMap) -> (u64, [u8; 16]) {
    (map.version(), map.content_hash())
}

proptest! {
    #[test]
    fn delta_brings_a_mirror_to_the_senders_content(
        first in prop::collection::vec(change(), 0..4),
        then in prop::collection::vec(change(), 0..4),
    ) {
        let a = map_of(&first);
        let mut b = a.clone();
        for c in &then {
            apply_change(&mut b, c);
        }
        let mut mirror = mirror_of(&a);
        let delta = b.delta_since(a.version()).unwrap();
        prop_assert_eq!(delta.base_version, a.version());
        let outcome = mirror.apply(&delta).unwrap();
        if then.is_empty() {
            prop_assert_eq!(outcome, ApplyOutcome::AlreadyApplied);
        }
        prop_assert_eq!(mirror.version(), b.version());
        prop_assert_eq!(mirror.content_hash(), b.content_hash());
        prop_assert_eq!(mirror.content_hash(), delta.content_hash);
        prop_assert!(mirror.quantised_blocks() == b.quantised_blocks());
        // Re-sending is a no-op.
        prop_assert_eq!(mirror.apply(&delta), Ok(ApplyOutcome::AlreadyApplied));
        prop_assert_eq!(mirror.content_hash(), b.content_hash());
    }

    #[test]
    fn snapshot_decodes_to_the_quantised_map(changes in prop::collection::vec(change(), 0..5)) {
        let map = map_of(&changes);
        let trunc = map.params().truncation_m;
        let snap = map.snapshot().unwrap();
        let decoded = snap.decode().unwrap();
        prop_assert!(decoded.blocks == map.quantised_blocks());
        let mirror = mirror_of(&map);
        prop_assert_eq!(mirror.version(), map.version());
        prop_assert_eq!(mirror.block_count(), map.block_count());
        for (key, block) in map.blocks() {
            let got = mirror.block(key).unwrap();
            for i in 0..BLOCK_VOXELS {
                prop_assert_eq!(got.tsdf[i], dequantise_tsdf(quantise_tsdf(block.tsdf[i], trunc), trunc));
                prop_assert_eq!(got.weight[i], dequantise_weight(quantise_weight(block.weight[i])));
                prop_assert_eq!(got.weight[i] > 0.0, block.weight[i] > 0.0);
                prop_assert_eq!(got.color[i], block.color[i]);
            }
        }
        // A mirror of the mirror is the same again (quantisation is idempotent).
        let again = mirror_of(&mirror);
        prop_assert_eq!(again.content_hash(), map.content_hash());
        prop_assert!(mirror.snapshot().unwrap().bytes == snap.bytes);
    }

    #[test]
    fn arbitrary_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..512)) {
        let mut map = map_of(&[]);
        let before = state(&map);
        let _ = DecodedDelta::decode(&bytes, &DecodeLimits::default());
        let _ = Delta::from_bytes(bytes.clone());
        // As they are, with a valid integrity trailer (garbage for zstd), and as a valid zstd
        // frame (garbage payload).
        let mut trailed = bytes.clone();
        trailed.extend_from_slice(&xxhash_rust::xxh3::xxh3_64(&bytes).to_le_bytes());
        for input in [bytes.clone(), trailed, seal(&bytes)] {
            if map.apply_bytes(&input).is_err() {
                prop_assert_eq!(state(&map), before);
            }
        }
    }

    #[test]
    fn arbitrary_payload_inside_a_valid_frame_never_panics(
        changes in prop::collection::vec(change(), 1..3),
        edits in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..6),
        cut in any::<prop::sample::Index>(),
    ) {
        // Start from a valid payload, change a few bytes (or cut it), then re-compress and
        // re-seal it: every check past the integrity trailer gets exercised.
        let map = map_of(&changes);
        let snap = map.snapshot().unwrap();
        let raw = unseal_and_decompress(&snap.bytes);
        let mut bad = raw.clone();
        for (at, v) in &edits {
            let i = at.index(bad.len());
            bad[i] = *v;
        }
        let mut target = VoxelMap::new(params());
        let before = state(&target);
        if target.apply_bytes(&seal(&bad)).is_ok() {
            prop_assert_eq!(target.content_hash(), hash_of_decoded(&bad));
        } else {
            prop_assert_eq!(state(&target), before);
        }
        let short = &raw[..cut.index(raw.len())];
        prop_assert!(target.apply_bytes(&seal(short)).is_err());
    }

    #[test]
    fn corrupted_delta_is_refused_and_leaves_the_map_unchanged(
        changes in prop::collection::vec(change(), 1..4),
        more in change(),
        bit in any::<prop::sample::Index>(),
        cut in any::<prop::sample::Index>(),
    ) {
        let a = map_of(&changes);
        let mut b = a.clone();
        apply_change(&mut b, &more);
        let delta = b.delta_since(a.version()).unwrap();
        let mut mirror = mirror_of(&a);
        let before = state(&mirror);

        let mut flipped = delta.bytes.clone();
        let i = bit.index(flipped.len() * 8);
        flipped[i / 8] ^= 1 << (i % 8);
        prop_assert!(mirror.apply_bytes(&flipped).is_err());
        prop_assert_eq!(state(&mirror), before);
        let mut lying = delta.clone();
        lying.bytes = flipped;
        prop_assert!(mirror.apply(&lying).is_err());
        prop_assert_eq!(state(&mirror), before);

        let short = &delta.bytes[..cut.index(delta.bytes.len())];
        prop_assert!(mirror.apply_bytes(short).is_err());
        prop_assert_eq!(state(&mirror), before);

        prop_assert!(mirror.apply(&delta).is_ok());
        prop_assert_eq!(mirror.content_hash(), b.content_hash());
    }

    #[test]
    fn out_of_order_deltas_are_gaps_or_stale(
        changes in prop::collection::vec(change(), 1..3),
        c1 in change(),
        c2 in change(),
    ) {
        let a = map_of(&changes);
        let mut b = a.clone();
        apply_change(&mut b, &c1);
        let d1 = b.delta_since(a.version()).unwrap();
        let mut c = b.clone();
        apply_change(&mut c, &c2);
        let d2 = c.delta_since(b.version()).unwrap();

        let mut mirror = mirror_of(&a);
        let before = state(&mirror);
        prop_assert_eq!(
            mirror.apply(&d2),
            Err(DeltaError::Gap { have: a.version(), base: b.version() })
        );
        prop_assert_eq!(state(&mirror), before);
        mirror.apply(&d1).unwrap();
        mirror.apply(&d2).unwrap();
        let at_c = state(&mirror);
        prop_assert_eq!(at_c, state(&c));
        prop_assert_eq!(
            mirror.apply(&d1),
            Err(DeltaError::Stale { have: c.version(), version: b.version() })
        );
        prop_assert_eq!(mirror.apply(&d2), Ok(ApplyOutcome::AlreadyApplied));
        prop_assert_eq!(state(&mirror), at_c);
        // A snapshot replaces whatever the mirror holds.
        let replaced = matches!(mirror.apply(&a.snapshot().unwrap()), Ok(ApplyOutcome::Replaced { .. }));
        prop_assert!(replaced);
        prop_assert_eq!(state(&mirror), state(&a));
    }
}

fn unseal_and_decompress(bytes: &[u8]) -> Vec<u8> {
    zstd::bulk::decompress(&bytes[..bytes.len() - TRAILER_LEN], 1 << 24).unwrap()
}

/// Compresses a raw payload and appends the integrity trailer, as the encoder does.
fn seal(raw: &[u8]) -> Vec<u8> {
    let mut c = zstd::bulk::Compressor::new(3).unwrap();
    c.set_parameter(zstd::zstd_safe::CParameter::ChecksumFlag(true))
        .unwrap();
    let mut frame = c.compress(raw).unwrap();
    let check = xxhash_rust::xxh3::xxh3_64(&frame).to_le_bytes();
    frame.extend_from_slice(&check);
    frame
}

/// The content hash a map holding exactly the payload's blocks has.
fn hash_of_decoded(raw: &[u8]) -> [u8; 16] {
    let d = DecodedDelta::decode(&seal(raw), &DecodeLimits::default()).unwrap();
    let mut m = VoxelMap::new(d.params);
    m.apply_decoded(&d).unwrap();
    m.content_hash()
}

#[test]
fn hand_crafted_out_of_range_key_is_refused() {
    let map = map_of(&[Change {
        blocks: vec![((0, 0, 0), 7), ((1, 0, 0), 8)],
    }]);
    let mut raw = unseal_and_decompress(&map.snapshot().unwrap().bytes);
    // The second key's y column entry (a difference from the first key's y).
    let at = HEADER_LEN + 2 * 4 + 4;
    raw[at..at + 4].copy_from_slice(&(MAX_BLOCK_COORD + 1).to_le_bytes());
    let mut target = VoxelMap::new(params());
    let err = target.apply_bytes(&seal(&raw)).unwrap_err();
    assert!(
        matches!(err, DeltaError::KeyOutOfRange { index: 1, .. }),
        "{err}"
    );
    assert!(err.to_string().contains("out-of-range key"), "{err}");
    assert!(target.is_empty() && target.version() == 0);
}

#[test]
fn oversized_block_count_is_refused_before_allocating() {
    let map = map_of(&[Change {
        blocks: vec![((0, 0, 0), 7)],
    }]);
    let mut raw = unseal_and_decompress(&map.snapshot().unwrap().bytes);
    let count_at = 4 + 1 + 1 + 4 + 4 + 8 + 8;
    raw[count_at..count_at + 4].copy_from_slice(&(u32::MAX - 1).to_le_bytes());
    let err = DecodedDelta::decode(&seal(&raw), &DecodeLimits::default()).unwrap_err();
    assert_eq!(
        err,
        DeltaError::TooManyBlocks {
            count: u32::MAX - 1,
            max: 1 << 20
        }
    );
    // Within the limit but far more than the payload holds: truncated, without allocating
    // for the claim.
    raw[count_at..count_at + 4].copy_from_slice(&(1u32 << 20).to_le_bytes());
    let err = DecodedDelta::decode(&seal(&raw), &DecodeLimits::default()).unwrap_err();
    assert!(matches!(err, DeltaError::Truncated { .. }), "{err}");
}
