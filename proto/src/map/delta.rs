//! Map deltas: quantised blocks in one zstd frame, their order-checked application to a mirror,
//! and the content hash that both sides compare.
//!
//! # Quantisation
//! A voxel crosses the link as `tsdf: i8`, `weight: u8`, `color: [u8; 3]`
//! ([`quantise_tsdf`], [`quantise_weight`]). A mirror stores the dequantised values; quantising
//! those again gives back the same codes, so a sender (holding `f32`) and its mirror (holding
//! dequantised `f32`) that agree on the codes have the same [`VoxelMap::content_hash`].
//!
//! # Payload (format version 1)
//! One zstd frame (level [`ZSTD_LEVEL`], content checksum on) followed by an integrity trailer,
//! the little-endian xxh3-64 of the frame's bytes ([`TRAILER_LEN`] bytes; it makes every change
//! to the bytes detectable, including the few bits of a zstd frame that do not affect what it
//! decodes to). The frame holds, all little-endian:
//!
//! | bytes | field |
//! |---|---|
//! | 4 | magic [`MAGIC`] |
//! | 1 | format version [`FORMAT_VERSION`] |
//! | 1 | flags: bit 0 = full snapshot, other bits 0 |
//! | 4 + 4 | `voxel_size_m`, `truncation_m` (`f32`) |
//! | 8 + 8 | `base_version`, `version` (`u64`) |
//! | 4 | block count `n` (`u32`) |
//! | 16 | content hash of the sender's map at `version` |
//! | 3 · 4n | block keys, sorted strictly ascending, as three columns (all x, all y, all z), each value the wrapping `i32` difference from the previous key's coordinate (the first from 0) |
//! | 512n | tsdf codes, block by block; within a block voxel order `x + 8(y + 8z)`, each code stored as the wrapping difference from the code before it along x (the x = 0 code as is) |
//! | 512n | weight codes, block by block |
//! | 3 · 512n | colours, block by block, voxel by voxel, as `r g b` |
//!
//! Like values next to each other (all distances, then all weights, then all colours) and
//! smooth distance rows turned into small differences make the frame compress well. Measured
//! on the synthetic room of `bench/tsdf` (6 × 4 × 2.5 m, 100 frames, 5 cm voxels / 15 cm
//! truncation, 1204 blocks, integrated from the exact depth): a snapshot is about 0.56 MB
//! (0.77 MB from the noisy depth); interleaving whole voxels instead would give 0.65 MB
//! (0.99 MB), colour as three separate planes 0.69 MB. Colour stays interleaved because its
//! channels repeat together.
//!
//! # Content hash
//! xxh3-128 (little-endian bytes of the digest) over: the bytes `gta map content v1`,
//! `voxel_size_m` and `truncation_m` (`f32` LE), the block count (`u64` LE), then per block in
//! ascending key order its key (3 × `i32` LE), its 512 tsdf codes, its 512 weight codes and its
//! 512 `r g b` colours.

use std::io::{self, BufReader, Read};

use xxhash_rust::xxh3::{Xxh3Default, xxh3_64, xxh3_128};

use super::storage::{BLOCK_SIDE, BLOCK_VOXELS, Block, BlockKey, MapError, MapParams, VoxelMap};

/// First four bytes of every decompressed delta payload.
pub const MAGIC: [u8; 4] = *b"GTMD";
/// Version of the payload layout this build writes and reads.
pub const FORMAT_VERSION: u8 = 1;
/// zstd compression level of deltas.
pub const ZSTD_LEVEL: i32 = 3;
/// Blocks a delta may carry unless [`DecodeLimits`] says otherwise.
pub const DEFAULT_MAX_BLOCKS: u32 = 1 << 20;
/// Length of the payload header, bytes.
pub const HEADER_LEN: usize = 4 + 1 + 1 + 4 + 4 + 8 + 8 + 4 + 16;
/// Payload bytes per block after the header.
pub const BYTES_PER_BLOCK: usize = 12 + BLOCK_VOXELS * 5;
/// Largest zstd window (log2 bytes) the decoder accepts (the encoder at [`ZSTD_LEVEL`] uses at
/// most 2²¹); bounds the decoder's memory for hostile input.
const WINDOW_LOG_MAX: u32 = 24;
/// Bytes of the integrity trailer after the zstd frame.
pub const TRAILER_LEN: usize = 8;
const FLAG_FULL: u8 = 1;
const HASH_DOMAIN: &[u8] = b"gta map content v2";

/// Errors from encoding, decoding or applying a delta. On any of them the map is unchanged.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DeltaError {
    /// The input ends before the payload does.
    #[error("map delta is truncated: the input ends inside the {what}")]
    Truncated {
        /// The part that is cut short.
        what: &'static str,
    },
    /// The bytes do not match their integrity trailer: cut short or changed in transit.
    #[error("map delta fails its integrity check (truncated or corrupted in transit)")]
    IntegrityMismatch,
    /// Not a valid zstd frame, or one whose content checksum fails.
    #[error("map delta is corrupt (zstd: {0})")]
    Corrupt(String),
    /// Bytes after the payload inside the frame, or after the frame.
    #[error("map delta has unexpected bytes {0}")]
    TrailingData(&'static str),
    /// The payload does not start with [`MAGIC`].
    #[error("not a gta map delta: magic {found:02x?}, expected {MAGIC:02x?}")]
    BadMagic {
        /// The first four payload bytes.
        found: [u8; 4],
    },
    /// A payload layout this build cannot read.
    #[error(
        "map delta format version {found} is not supported (this build reads {FORMAT_VERSION})"
    )]
    UnsupportedFormat {
        /// The format version in the payload.
        found: u8,
    },
    /// The header is self-contradictory or has unknown bits set.
    #[error("map delta header is invalid: {0}")]
    BadHeader(String),
    /// The header's map parameters are not valid parameters.
    #[error("map delta carries invalid map parameters: {0}")]
    BadParams(#[from] MapError),
    /// More blocks than the decoder's limit; refused before anything is allocated for them.
    #[error("map delta claims {count} blocks, more than the limit of {max}")]
    TooManyBlocks {
        /// Blocks the header claims.
        count: u32,
        /// The limit in force.
        max: u32,
    },
    /// A block key outside `±MAX_BLOCK_COORD`.
    #[error("map delta block {index} has out-of-range key {key:?}")]
    KeyOutOfRange {
        /// Position of the block in the payload.
        index: u32,
        /// Its key.
        key: BlockKey,
    },
    /// Block keys out of order or repeated.
    #[error(
        "map delta block keys are not strictly ascending: block {index} is {key:?} after {prev:?}"
    )]
    KeysNotSorted {
        /// Position of the offending block in the payload.
        index: u32,
        /// The key before it.
        prev: BlockKey,
        /// Its key.
        key: BlockKey,
    },
    /// A tsdf code of −128, which the quantiser never produces.
    #[error("map delta block {key:?} voxel {voxel} has tsdf code -128 (codes are -127..=127)")]
    BadTsdfCode {
        /// The block.
        key: BlockKey,
        /// Voxel index in the block.
        voxel: usize,
    },
    /// A full snapshot whose blocks do not hash to the content hash it carries.
    #[error("map snapshot content hash {claimed:02x?} does not match its blocks ({actual:02x?})")]
    HashMismatch {
        /// Hash in the header.
        claimed: [u8; 16],
        /// Hash of the decoded blocks.
        actual: [u8; 16],
    },
    /// A [`Delta`]'s metadata fields disagree with its payload's header.
    #[error("map delta field {field} says {outer} but its payload says {inner}")]
    MetadataMismatch {
        /// Which field.
        field: &'static str,
        /// The field's value.
        outer: String,
        /// The payload's value.
        inner: String,
    },
    /// The delta is for a map with other parameters.
    #[error("map delta is for voxel {delta:?}, the map has {map:?}")]
    ParamsMismatch {
        /// The map's parameters.
        map: MapParams,
        /// The delta's parameters.
        delta: MapParams,
    },
    /// The delta builds on a version the map does not have yet: something in between is
    /// missing (ask for a snapshot).
    #[error("map delta gap: the map is at version {have}, the delta starts from version {base}")]
    Gap {
        /// The map's version.
        have: u64,
        /// The delta's base version.
        base: u64,
    },
    /// The delta leads to a version older than the map's.
    #[error("stale map delta: it leads to version {version}, the map is already at {have}")]
    Stale {
        /// The map's version.
        have: u64,
        /// The delta's version.
        version: u64,
    },
    /// The delta starts before the map's version and ends after it.
    #[error(
        "map delta {base}->{version} starts before the map's version {have}; only a delta from \
         exactly {have} applies"
    )]
    BaseBehind {
        /// The map's version.
        have: u64,
        /// The delta's base version.
        base: u64,
        /// The delta's version.
        version: u64,
    },
    /// zstd failed to compress (out of memory).
    #[error("compressing the map delta failed: {0}")]
    Compress(String),
}

/// Limits the decoder enforces on untrusted input.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DecodeLimits {
    /// Most blocks a delta may carry (the decompressed size is bounded by
    /// `HEADER_LEN + max_blocks · BYTES_PER_BLOCK`).
    pub max_blocks: u32,
}

impl Default for DecodeLimits {
    fn default() -> Self {
        Self {
            max_blocks: DEFAULT_MAX_BLOCKS,
        }
    }
}

/// A delta as it crosses the link: the compressed payload plus a copy of its header fields.
#[derive(Clone, PartialEq, Eq)]
pub struct Delta {
    /// The version the receiver must be at (0 for a snapshot).
    pub base_version: u64,
    /// The sender's version the delta brings the receiver to.
    pub version: u64,
    /// A full snapshot: replaces the receiver's map whatever its version.
    pub full: bool,
    /// Blocks in the payload.
    pub block_count: u32,
    /// [`VoxelMap::content_hash`] of the sender's map at `version`.
    pub content_hash: [u8; 16],
    /// The zstd frame (see the module docs for its layout).
    pub bytes: Vec<u8>,
}

impl std::fmt::Debug for Delta {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Delta")
            .field("base_version", &self.base_version)
            .field("version", &self.version)
            .field("full", &self.full)
            .field("block_count", &self.block_count)
            .field("content_hash", &format_args!("{:02x?}", self.content_hash))
            .field("bytes", &self.bytes.len())
            .finish()
    }
}

/// One block's quantised content.
#[derive(Clone, PartialEq, Eq)]
pub struct QuantBlock {
    /// The block's key.
    pub key: BlockKey,
    /// tsdf codes (see [`quantise_tsdf`]), voxel order as [`Block`].
    pub tsdf: [i8; BLOCK_VOXELS],
    /// Weight codes (see [`quantise_weight`]).
    pub weight: [u8; BLOCK_VOXELS],
    /// Colours.
    pub color: [[u8; 3]; BLOCK_VOXELS],
}

impl std::fmt::Debug for QuantBlock {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let observed = self.weight.iter().filter(|&&w| w > 0).count();
        f.debug_struct("QuantBlock")
            .field("key", &self.key)
            .field("observed_voxels", &observed)
            .finish_non_exhaustive()
    }
}

impl QuantBlock {
    /// Quantises `block` (see [`quantise_tsdf`], [`quantise_weight`]).
    pub fn from_block(key: BlockKey, block: &Block, truncation_m: f32) -> Self {
        Self {
            key,
            tsdf: block.tsdf.map(|t| quantise_tsdf(t, truncation_m)),
            weight: block.weight.map(quantise_weight),
            color: block.color,
        }
    }

    /// The dequantised block a mirror stores.
    pub fn to_block(&self, truncation_m: f32) -> Block {
        Block {
            tsdf: self.tsdf.map(|q| dequantise_tsdf(q, truncation_m)),
            weight: self.weight.map(dequantise_weight),
            color: self.color,
        }
    }
}

/// A decoded and validated delta.
#[derive(Debug, Clone, PartialEq)]
pub struct DecodedDelta {
    /// Parameters of the sender's map.
    pub params: MapParams,
    /// See [`Delta::base_version`].
    pub base_version: u64,
    /// See [`Delta::version`].
    pub version: u64,
    /// See [`Delta::full`].
    pub full: bool,
    /// See [`Delta::content_hash`].
    pub content_hash: [u8; 16],
    /// The blocks, keys strictly ascending.
    pub blocks: Vec<QuantBlock>,
}

/// What [`VoxelMap::apply`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ApplyOutcome {
    /// An incremental delta was applied; `blocks` blocks were written.
    Applied {
        /// Blocks written.
        blocks: usize,
    },
    /// A snapshot replaced the whole map; it now has `blocks` blocks.
    Replaced {
        /// Blocks in the map.
        blocks: usize,
    },
    /// The map is already at the delta's version; nothing changed.
    AlreadyApplied,
}

/// The tsdf code of `tsdf` metres: `round(clamp(tsdf / truncation_m, −1, 1) · 127)`, so codes
/// run `−127..=127` (NaN gives 0). Idempotent with [`dequantise_tsdf`].
#[inline]
pub fn quantise_tsdf(tsdf: f32, truncation_m: f32) -> i8 {
    ((tsdf / truncation_m).clamp(-1.0, 1.0) * 127.0).round() as i8
}

/// The distance, metres, of tsdf code `q`: `q / 127 · truncation_m`.
#[inline]
pub fn dequantise_tsdf(q: i8, truncation_m: f32) -> f32 {
    f32::from(q) / 127.0 * truncation_m
}

/// The weight code of `weight`: rounded up and saturated at 255, so any weight `> 0` gives at
/// least 1 and an observed voxel never turns unobserved; 0 (and negative or NaN) gives 0.
#[inline]
pub fn quantise_weight(weight: f32) -> u8 {
    if weight > 0.0 {
        weight.ceil().clamp(1.0, 255.0) as u8
    } else {
        0
    }
}

/// The weight of code `q`.
#[inline]
pub fn dequantise_weight(q: u8) -> f32 {
    f32::from(q)
}

/// The fixed-size header of a payload.
#[derive(Debug, Clone, Copy)]
struct Header {
    params: MapParams,
    base_version: u64,
    version: u64,
    full: bool,
    block_count: u32,
    content_hash: [u8; 16],
}

impl Header {
    fn write(&self, out: &mut Vec<u8>) {
        out.extend_from_slice(&MAGIC);
        out.push(FORMAT_VERSION);
        out.push(if self.full { FLAG_FULL } else { 0 });
        out.extend_from_slice(&self.params.voxel_size_m.to_le_bytes());
        out.extend_from_slice(&self.params.truncation_m.to_le_bytes());
        out.extend_from_slice(&self.base_version.to_le_bytes());
        out.extend_from_slice(&self.version.to_le_bytes());
        out.extend_from_slice(&self.block_count.to_le_bytes());
        out.extend_from_slice(&self.content_hash);
    }

    fn parse(b: &[u8; HEADER_LEN]) -> Result<Self, DeltaError> {
        let mut at = 0;
        let mut take = |n: usize| {
            let s = &b[at..at + n];
            at += n;
            s
        };
        let magic: [u8; 4] = take(4).try_into().unwrap_or_default();
        if magic != MAGIC {
            return Err(DeltaError::BadMagic { found: magic });
        }
        let format = take(1)[0];
        if format != FORMAT_VERSION {
            return Err(DeltaError::UnsupportedFormat { found: format });
        }
        let flags = take(1)[0];
        if flags & !FLAG_FULL != 0 {
            return Err(DeltaError::BadHeader(format!(
                "unknown flag bits {:#04x}",
                flags & !FLAG_FULL
            )));
        }
        let f32_at = |s: &[u8]| f32::from_le_bytes(s.try_into().unwrap_or_default());
        let u64_at = |s: &[u8]| u64::from_le_bytes(s.try_into().unwrap_or_default());
        let voxel = f32_at(take(4));
        let trunc = f32_at(take(4));
        let params = MapParams::new(voxel, trunc)?;
        let base_version = u64_at(take(8));
        let version = u64_at(take(8));
        let block_count = u32::from_le_bytes(take(4).try_into().unwrap_or_default());
        let content_hash: [u8; 16] = take(16).try_into().unwrap_or_default();
        let full = flags & FLAG_FULL != 0;
        if full && base_version != 0 {
            return Err(DeltaError::BadHeader(format!(
                "a full snapshot must have base version 0, not {base_version}"
            )));
        }
        if version < base_version {
            return Err(DeltaError::BadHeader(format!(
                "version {version} is older than base version {base_version}"
            )));
        }
        Ok(Self {
            params,
            base_version,
            version,
            full,
            block_count,
            content_hash,
        })
    }
}

/// xxh3-128 over the parameters and, in key order, each block's key and the xxh3-128 digest of
/// its quantised contents ([`block_digest`]). Hashing digests rather than the blocks lets a map
/// keep the digests of unchanged blocks between hashes.
struct ContentHasher(Xxh3Default);

impl ContentHasher {
    fn new(params: MapParams, block_count: usize) -> Self {
        let mut h = Xxh3Default::new();
        h.update(HASH_DOMAIN);
        h.update(&params.voxel_size_m.to_le_bytes());
        h.update(&params.truncation_m.to_le_bytes());
        h.update(&(block_count as u64).to_le_bytes());
        Self(h)
    }

    fn block(&mut self, key: BlockKey, digest: u128) {
        for c in [key.x, key.y, key.z] {
            self.0.update(&c.to_le_bytes());
        }
        self.0.update(&digest.to_le_bytes());
    }

    fn finish(&self) -> [u8; 16] {
        self.0.digest128().to_le_bytes()
    }
}

/// The digest of one quantised block's contents (codes, weights, colours; not its key).
fn block_digest(b: &QuantBlock) -> u128 {
    let mut bytes = Vec::with_capacity(BLOCK_VOXELS * 5);
    bytes.extend(b.tsdf.iter().map(|&q| q as u8));
    bytes.extend_from_slice(&b.weight);
    bytes.extend_from_slice(b.color.as_flattened());
    xxh3_128(&bytes)
}

fn hash_blocks(params: MapParams, blocks: &[QuantBlock]) -> [u8; 16] {
    let mut h = ContentHasher::new(params, blocks.len());
    for b in blocks {
        h.block(b.key, block_digest(b));
    }
    h.finish()
}

/// Stores each tsdf code as its difference from the previous one along x.
fn predict_rows(codes: &[i8; BLOCK_VOXELS]) -> [u8; BLOCK_VOXELS] {
    let mut out = [0u8; BLOCK_VOXELS];
    for (row_in, row_out) in codes
        .chunks_exact(BLOCK_SIDE)
        .zip(out.chunks_exact_mut(BLOCK_SIDE))
    {
        let mut prev = 0u8;
        for (&q, o) in row_in.iter().zip(row_out) {
            let q = q as u8;
            *o = q.wrapping_sub(prev);
            prev = q;
        }
    }
    out
}

/// Inverse of [`predict_rows`].
fn unpredict_rows(diffs: &[u8; BLOCK_VOXELS]) -> [i8; BLOCK_VOXELS] {
    let mut out = [0i8; BLOCK_VOXELS];
    for (row_in, row_out) in diffs
        .chunks_exact(BLOCK_SIDE)
        .zip(out.chunks_exact_mut(BLOCK_SIDE))
    {
        let mut prev = 0u8;
        for (&d, o) in row_in.iter().zip(row_out) {
            prev = prev.wrapping_add(d);
            *o = prev as i8;
        }
    }
    out
}

fn encode(header: &Header, blocks: &[QuantBlock]) -> Result<Delta, DeltaError> {
    let n = blocks.len();
    let mut raw = Vec::with_capacity(HEADER_LEN + n * BYTES_PER_BLOCK);
    header.write(&mut raw);
    for axis in 0..3 {
        let mut prev = 0i32;
        for b in blocks {
            let c = [b.key.x, b.key.y, b.key.z][axis];
            raw.extend_from_slice(&c.wrapping_sub(prev).to_le_bytes());
            prev = c;
        }
    }
    for b in blocks {
        raw.extend_from_slice(&predict_rows(&b.tsdf));
    }
    for b in blocks {
        raw.extend_from_slice(&b.weight);
    }
    for b in blocks {
        raw.extend_from_slice(b.color.as_flattened());
    }
    let compress_err = |e: io::Error| DeltaError::Compress(e.to_string());
    let mut zstd = zstd::bulk::Compressor::new(ZSTD_LEVEL).map_err(compress_err)?;
    zstd.set_parameter(zstd::zstd_safe::CParameter::ChecksumFlag(true))
        .map_err(compress_err)?;
    let bytes = seal(zstd.compress(&raw).map_err(compress_err)?);
    Ok(Delta {
        base_version: header.base_version,
        version: header.version,
        full: header.full,
        block_count: header.block_count,
        content_hash: header.content_hash,
        bytes,
    })
}

fn read_err(what: &'static str) -> impl Fn(io::Error) -> DeltaError {
    move |e| {
        if e.kind() == io::ErrorKind::UnexpectedEof {
            DeltaError::Truncated { what }
        } else {
            DeltaError::Corrupt(e.to_string())
        }
    }
}

/// Appends the integrity trailer to a zstd frame.
pub(crate) fn seal(mut frame: Vec<u8>) -> Vec<u8> {
    let check = xxh3_64(&frame).to_le_bytes();
    frame.extend_from_slice(&check);
    frame
}

/// The zstd frame of sealed `bytes`, once the trailer matches.
fn unseal(bytes: &[u8]) -> Result<&[u8], DeltaError> {
    let Some(at) = bytes.len().checked_sub(TRAILER_LEN) else {
        return Err(DeltaError::Truncated {
            what: "integrity trailer",
        });
    };
    let (frame, trailer) = bytes.split_at(at);
    if xxh3_64(frame).to_le_bytes()[..] != *trailer {
        return Err(DeltaError::IntegrityMismatch);
    }
    Ok(frame)
}

/// A zstd stream decoder over `bytes` that stops after one frame.
fn frame_reader(bytes: &[u8]) -> Result<zstd::stream::read::Decoder<'static, &[u8]>, DeltaError> {
    let corrupt = |e: io::Error| DeltaError::Corrupt(e.to_string());
    let mut dec = zstd::stream::read::Decoder::with_buffer(bytes)
        .map_err(corrupt)?
        .single_frame();
    dec.window_log_max(WINDOW_LOG_MAX).map_err(corrupt)?;
    Ok(dec)
}

fn read_header(r: &mut impl Read) -> Result<Header, DeltaError> {
    let mut header = [0u8; HEADER_LEN];
    r.read_exact(&mut header).map_err(read_err("header"))?;
    Header::parse(&header)
}

/// Reads exactly `len` bytes without trusting `len` for the allocation.
fn read_vec(r: &mut impl Read, len: usize, what: &'static str) -> Result<Vec<u8>, DeltaError> {
    let mut out = Vec::new();
    r.take(len as u64)
        .read_to_end(&mut out)
        .map_err(read_err(what))?;
    if out.len() == len {
        Ok(out)
    } else {
        Err(DeltaError::Truncated { what })
    }
}

impl DecodedDelta {
    /// Decompresses and validates a payload: magic, format version, header consistency, the
    /// block count against `limits` (before allocating anything for blocks), the exact payload
    /// length, keys in range and strictly ascending, tsdf codes, the zstd checksum, no trailing
    /// bytes, and for a full snapshot the content hash against its blocks.
    pub fn decode(bytes: &[u8], limits: &DecodeLimits) -> Result<Self, DeltaError> {
        let mut r = BufReader::with_capacity(1 << 16, frame_reader(unseal(bytes)?)?);
        let header = read_header(&mut r)?;
        if header.block_count > limits.max_blocks {
            return Err(DeltaError::TooManyBlocks {
                count: header.block_count,
                max: limits.max_blocks,
            });
        }
        let n = header.block_count as usize;

        let mut coords = [const { Vec::new() }; 3];
        for (axis, col) in coords.iter_mut().enumerate() {
            let raw = read_vec(&mut r, n * 4, "block keys")?;
            let mut prev = 0i32;
            *col = raw
                .chunks_exact(4)
                .map(|c| {
                    prev = prev.wrapping_add(i32::from_le_bytes([c[0], c[1], c[2], c[3]]));
                    prev
                })
                .collect::<Vec<i32>>();
            debug_assert_eq!(col.len(), n, "axis {axis}");
        }
        let mut keys: Vec<BlockKey> = Vec::with_capacity(n);
        let [xs, ys, zs] = &coords;
        for (i, ((&x, &y), &z)) in xs.iter().zip(ys).zip(zs).enumerate() {
            let key = BlockKey::new(x, y, z);
            if !key.in_range() {
                return Err(DeltaError::KeyOutOfRange {
                    index: i as u32,
                    key,
                });
            }
            if let Some(&prev) = keys.last()
                && prev >= key
            {
                return Err(DeltaError::KeysNotSorted {
                    index: i as u32,
                    prev,
                    key,
                });
            }
            keys.push(key);
        }
        drop(coords);

        let mut blocks: Vec<QuantBlock> = Vec::with_capacity(n.min(1 << 12));
        let mut plane = [0u8; BLOCK_VOXELS];
        for &key in &keys {
            r.read_exact(&mut plane).map_err(read_err("tsdf codes"))?;
            let tsdf = unpredict_rows(&plane);
            if let Some(voxel) = tsdf.iter().position(|&q| q == i8::MIN) {
                return Err(DeltaError::BadTsdfCode { key, voxel });
            }
            blocks.push(QuantBlock {
                key,
                tsdf,
                weight: [0; BLOCK_VOXELS],
                color: [[0; 3]; BLOCK_VOXELS],
            });
        }
        for b in &mut blocks {
            r.read_exact(&mut b.weight)
                .map_err(read_err("weight codes"))?;
        }
        for b in &mut blocks {
            r.read_exact(b.color.as_flattened_mut())
                .map_err(read_err("colours"))?;
        }
        // The frame must end here; reading to its end also checks the zstd checksum.
        let mut probe = [0u8; 1];
        match r.read(&mut probe) {
            Ok(0) => {}
            Ok(_) => {
                return Err(DeltaError::TrailingData(
                    "after the payload, inside the zstd frame",
                ));
            }
            Err(e) => return Err(read_err("zstd frame")(e)),
        }
        if !r.into_inner().finish().is_empty() {
            return Err(DeltaError::TrailingData("after the zstd frame"));
        }
        if header.full {
            let actual = hash_blocks(header.params, &blocks);
            if actual != header.content_hash {
                return Err(DeltaError::HashMismatch {
                    claimed: header.content_hash,
                    actual,
                });
            }
        }
        Ok(Self {
            params: header.params,
            base_version: header.base_version,
            version: header.version,
            full: header.full,
            content_hash: header.content_hash,
            blocks,
        })
    }
}

impl Delta {
    /// The wire message that carries it, the sender's `delta_seq`-th.
    pub fn into_wire(self, delta_seq: u64) -> crate::wire::MapDelta {
        crate::wire::MapDelta {
            delta_seq,
            base_version: self.base_version,
            version: self.version,
            block_count: self.block_count,
            payload: self.bytes,
            content_hash: self.content_hash.to_vec(),
            full: self.full,
        }
    }

    /// A delta from a received payload alone, its fields read from the payload's header (which
    /// is checked; the rest is checked when it is decoded or applied).
    pub fn from_bytes(bytes: Vec<u8>) -> Result<Self, DeltaError> {
        let header = read_header(&mut frame_reader(unseal(&bytes)?)?)?;
        Ok(Self {
            base_version: header.base_version,
            version: header.version,
            full: header.full,
            block_count: header.block_count,
            content_hash: header.content_hash,
            bytes,
        })
    }

    /// Decodes and validates the payload with the default [`DecodeLimits`], checking that this
    /// delta's fields agree with the payload's header.
    pub fn decode(&self) -> Result<DecodedDelta, DeltaError> {
        self.decode_with(&DecodeLimits::default())
    }

    /// As [`Delta::decode`], with explicit limits.
    pub fn decode_with(&self, limits: &DecodeLimits) -> Result<DecodedDelta, DeltaError> {
        let d = DecodedDelta::decode(&self.bytes, limits)?;
        let mismatch = |field: &'static str, outer: String, inner: String| {
            Err(DeltaError::MetadataMismatch {
                field,
                outer,
                inner,
            })
        };
        if self.base_version != d.base_version {
            return mismatch(
                "base_version",
                self.base_version.to_string(),
                d.base_version.to_string(),
            );
        }
        if self.version != d.version {
            return mismatch("version", self.version.to_string(), d.version.to_string());
        }
        if self.full != d.full {
            return mismatch("full", self.full.to_string(), d.full.to_string());
        }
        if self.block_count as usize != d.blocks.len() {
            return mismatch(
                "block_count",
                self.block_count.to_string(),
                d.blocks.len().to_string(),
            );
        }
        if self.content_hash != d.content_hash {
            return mismatch(
                "content_hash",
                format!("{:02x?}", self.content_hash),
                format!("{:02x?}", d.content_hash),
            );
        }
        Ok(d)
    }
}

impl VoxelMap {
    /// The quantised content of every block, keys ascending.
    pub fn quantised_blocks(&self) -> Vec<QuantBlock> {
        let trunc = self.params().truncation_m;
        self.sorted_keys()
            .into_iter()
            .filter_map(|k| self.block(k).map(|b| QuantBlock::from_block(k, b, trunc)))
            .collect()
    }

    /// xxh3-128 of the parameters and the quantised blocks in key order (the version is not
    /// part of it). A mirror that applied every delta (or a snapshot) of a map has the same hash
    /// as that map at the same version.
    pub fn content_hash(&self) -> [u8; 16] {
        let trunc = self.params().truncation_m;
        let n = self.block_count();
        let mut slots: Vec<usize> = (0..n).collect();
        slots.sort_unstable_by_key(|&s| self.key_at(s));
        let mut cache = self.digest_cache().lock();
        cache.resize(n, None);
        let mut h = ContentHasher::new(*self.params(), n);
        for s in slots {
            let (Some(key), Some(block), Some(stamp)) =
                (self.key_at(s), self.block_at(s), self.changed_in(s))
            else {
                continue;
            };
            let digest = match cache[s] {
                Some((at, d)) if at == stamp => d,
                _ => {
                    let d = block_digest(&QuantBlock::from_block(key, block, trunc));
                    cache[s] = Some((stamp, d));
                    d
                }
            };
            h.block(key, digest);
        }
        h.finish()
    }

    /// The blocks changed after version `since` (changed in `since + 1 ..= version()`), as a
    /// delta from `since` to the current version. A `since` at or past the current version
    /// gives an empty delta from and to the current version.
    pub fn delta_since(&self, since: u64) -> Result<Delta, DeltaError> {
        let since = since.min(self.version());
        let trunc = self.params().truncation_m;
        let mut changed: Vec<usize> = (0..self.block_count())
            .filter(|&s| self.changed_in(s).is_some_and(|v| v > since))
            .collect();
        changed.sort_unstable_by_key(|&s| self.key_at(s));
        let blocks: Vec<QuantBlock> = changed
            .into_iter()
            .filter_map(|s| {
                Some(QuantBlock::from_block(
                    self.key_at(s)?,
                    self.block_at(s)?,
                    trunc,
                ))
            })
            .collect();
        self.encode_blocks(since, false, &blocks)
    }

    /// Every block, as a full snapshot (base version 0) at the current version.
    pub fn snapshot(&self) -> Result<Delta, DeltaError> {
        let blocks = self.quantised_blocks();
        self.encode_blocks(0, true, &blocks)
    }

    fn encode_blocks(
        &self,
        base_version: u64,
        full: bool,
        blocks: &[QuantBlock],
    ) -> Result<Delta, DeltaError> {
        let block_count = u32::try_from(blocks.len()).map_err(|_| {
            DeltaError::Compress(format!("{} blocks do not fit one delta", blocks.len()))
        })?;
        let content_hash = if full {
            hash_blocks(*self.params(), blocks)
        } else {
            self.content_hash()
        };
        let header = Header {
            params: *self.params(),
            base_version,
            version: self.version(),
            full,
            block_count,
            content_hash,
        };
        encode(&header, blocks)
    }

    /// Decodes, validates and applies `delta` (see [`VoxelMap::apply_decoded`]); its fields must
    /// agree with its payload. On any error the map is unchanged.
    pub fn apply(&mut self, delta: &Delta) -> Result<ApplyOutcome, DeltaError> {
        let decoded = delta.decode()?;
        self.apply_decoded(&decoded)
    }

    /// Decodes, validates and applies a bare payload with the default [`DecodeLimits`].
    pub fn apply_bytes(&mut self, bytes: &[u8]) -> Result<ApplyOutcome, DeltaError> {
        let decoded = DecodedDelta::decode(bytes, &DecodeLimits::default())?;
        self.apply_decoded(&decoded)
    }

    /// Applies a decoded delta, checked against the map's parameters and version first:
    ///
    /// - a full snapshot replaces every block, whatever the map's version;
    /// - an incremental delta with `version == self.version()` is a no-op
    ///   ([`ApplyOutcome::AlreadyApplied`]), so re-sending is harmless;
    /// - `version < self.version()` is [`DeltaError::Stale`];
    /// - `base_version > self.version()` is [`DeltaError::Gap`];
    /// - `base_version < self.version() < version` is [`DeltaError::BaseBehind`];
    /// - `base_version == self.version()` overwrites (or adds) the delta's blocks.
    ///
    /// Blocks written are stamped with the delta's version, and the map's version becomes the
    /// delta's. The map stores dequantised values. On any error the map is unchanged.
    pub fn apply_decoded(&mut self, delta: &DecodedDelta) -> Result<ApplyOutcome, DeltaError> {
        if delta.params != *self.params() {
            return Err(DeltaError::ParamsMismatch {
                map: *self.params(),
                delta: delta.params,
            });
        }
        let trunc = self.params().truncation_m;
        if delta.full {
            self.clear_blocks();
            for b in &delta.blocks {
                self.put_block(b.key, b.to_block(trunc), delta.version);
            }
            self.set_version(delta.version);
            return Ok(ApplyOutcome::Replaced {
                blocks: delta.blocks.len(),
            });
        }
        let have = self.version();
        if delta.version == have {
            return Ok(ApplyOutcome::AlreadyApplied);
        }
        if delta.version < have {
            return Err(DeltaError::Stale {
                have,
                version: delta.version,
            });
        }
        if delta.base_version > have {
            return Err(DeltaError::Gap {
                have,
                base: delta.base_version,
            });
        }
        if delta.base_version < have {
            return Err(DeltaError::BaseBehind {
                have,
                base: delta.base_version,
                version: delta.version,
            });
        }
        for b in &delta.blocks {
            self.put_block(b.key, b.to_block(trunc), delta.version);
        }
        self.set_version(delta.version);
        Ok(ApplyOutcome::Applied {
            blocks: delta.blocks.len(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> MapParams {
        MapParams::new(0.05, 0.15).unwrap()
    }

    /// A map with a few blocks of smooth but varied content, changed in several edits.
    fn sample_map() -> VoxelMap {
        let mut map = VoxelMap::new(params());
        for (n, key) in [
            BlockKey::new(0, 0, 0),
            BlockKey::new(-1, 2, 0),
            BlockKey::new(3, -2, 1),
        ]
        .into_iter()
        .enumerate()
        {
            let mut edit = map.edit();
            let slot = edit.allocate(key).unwrap();
            let b = edit.block_mut(slot).unwrap();
            for i in 0..BLOCK_VOXELS {
                let [x, y, z] = Block::coords(i);
                if (x + y + n) % 5 != 0 {
                    b.tsdf[i] = (z as f32 - 3.5) * 0.04 + x as f32 * 0.003;
                    b.weight[i] = 0.3 + (i % 7) as f32 * 1.7;
                    b.color[i] = [x as u8 * 30, y as u8 * 30, (z * 30 + n) as u8];
                }
            }
        }
        map
    }

    /// The hash with no cached digests: straight from the quantised blocks.
    fn uncached_hash(map: &VoxelMap) -> [u8; 16] {
        hash_blocks(*map.params(), &map.quantised_blocks())
    }

    #[test]
    fn cached_block_digests_never_hide_a_change() {
        let mut map = sample_map();
        let first = map.content_hash();
        assert_eq!(first, uncached_hash(&map));
        assert_eq!(
            map.content_hash(),
            first,
            "a second hash from the cache is the same"
        );

        // An edit of one block changes the hash, and only that block is re-quantised.
        {
            let mut edit = map.edit();
            let slot = edit.map().slot(BlockKey::new(-1, 2, 0)).unwrap();
            edit.block_mut(slot).unwrap().tsdf[17] = 0.11;
        }
        let edited = map.content_hash();
        assert_ne!(edited, first);
        assert_eq!(edited, uncached_hash(&map));

        // A clone carries the cache and stays right when it diverges.
        let mut other = map.clone();
        assert_eq!(other.content_hash(), edited);
        {
            let mut edit = other.edit();
            let slot = edit.allocate(BlockKey::new(5, 5, 5)).unwrap();
            edit.block_mut(slot).unwrap().weight[0] = 2.0;
        }
        assert_eq!(other.content_hash(), uncached_hash(&other));
        assert_eq!(map.content_hash(), edited, "the original is unchanged");

        // A block rewritten in place by a delta at the stamp it already had is re-hashed.
        let slot = map.slot(BlockKey::new(0, 0, 0)).unwrap();
        let stamp = map.changed_in(slot).unwrap();
        let mut block = map.block_at(slot).unwrap().clone();
        block.color[3] = [1, 2, 3];
        map.put_block(BlockKey::new(0, 0, 0), block, stamp);
        assert_eq!(map.content_hash(), uncached_hash(&map));
        assert_ne!(map.content_hash(), edited);

        // Dropping every block drops the cache with them.
        map.clear_blocks();
        assert_eq!(map.content_hash(), uncached_hash(&map));
    }

    #[test]
    fn tsdf_quantisation_is_idempotent_for_every_code() {
        for trunc in [0.06f32, 0.1, 0.15, 0.3, 1.0, 7.5] {
            for q in -127..=127i8 {
                assert_eq!(
                    quantise_tsdf(dequantise_tsdf(q, trunc), trunc),
                    q,
                    "{q} at {trunc}"
                );
            }
            assert_eq!(quantise_tsdf(dequantise_tsdf(i8::MIN, trunc), trunc), -127);
            assert_eq!(quantise_tsdf(10.0 * trunc, trunc), 127);
            assert_eq!(quantise_tsdf(-10.0 * trunc, trunc), -127);
        }
        assert_eq!(quantise_tsdf(f32::NAN, 0.15), 0);
    }

    #[test]
    fn weight_quantisation_keeps_observed_voxels_observed() {
        assert_eq!(quantise_weight(0.0), 0);
        assert_eq!(quantise_weight(-1.0), 0);
        assert_eq!(quantise_weight(f32::NAN), 0);
        assert_eq!(quantise_weight(1e-9), 1);
        assert_eq!(quantise_weight(1.0), 1);
        assert_eq!(quantise_weight(1.01), 2);
        assert_eq!(quantise_weight(1e6), 255);
        for q in 0..=255u8 {
            assert_eq!(quantise_weight(dequantise_weight(q)), q);
        }
    }

    #[test]
    fn predicted_rows_round_trip() {
        let mut codes = [0i8; BLOCK_VOXELS];
        for (i, c) in codes.iter_mut().enumerate() {
            *c = ((i * 37) % 255) as i8;
        }
        assert_eq!(unpredict_rows(&predict_rows(&codes)), codes);
    }

    #[test]
    fn snapshot_round_trips_and_hashes_agree() {
        let map = sample_map();
        let snap = map.snapshot().unwrap();
        assert!(snap.full && snap.base_version == 0 && snap.version == map.version());
        assert_eq!(snap.block_count, 3);
        assert_eq!(snap.content_hash, map.content_hash());
        let mut mirror = VoxelMap::new(params());
        assert_eq!(
            mirror.apply(&snap),
            Ok(ApplyOutcome::Replaced { blocks: 3 })
        );
        assert_eq!(mirror.version(), map.version());
        assert_eq!(mirror.content_hash(), map.content_hash());
        assert_eq!(mirror.quantised_blocks(), map.quantised_blocks());
        // Stored values are the dequantised ones.
        let k = BlockKey::new(3, -2, 1);
        let (a, b) = (map.block(k).unwrap(), mirror.block(k).unwrap());
        assert_eq!(
            b.tsdf[9],
            dequantise_tsdf(quantise_tsdf(a.tsdf[9], 0.15), 0.15)
        );
        assert_eq!(b.weight[9], a.weight[9].ceil());
        // The header alone gives the same metadata.
        let again = Delta::from_bytes(snap.bytes.clone()).unwrap();
        assert_eq!(again, snap);
    }

    #[test]
    fn incremental_deltas_apply_in_order_only() {
        let mut map = sample_map();
        let mut mirror = VoxelMap::new(params());
        mirror.apply(&map.snapshot().unwrap()).unwrap();
        let v = map.version();
        // Two more changes.
        {
            let mut edit = map.edit();
            let slot = edit.allocate(BlockKey::new(0, 0, 0)).unwrap();
            edit.block_mut(slot).unwrap().tsdf[0] = -0.1;
        }
        let d1 = map.delta_since(v).unwrap();
        {
            let mut edit = map.edit();
            let slot = edit.allocate(BlockKey::new(9, 9, 9)).unwrap();
            edit.block_mut(slot).unwrap().weight[5] = 2.0;
        }
        let d2 = map.delta_since(v + 1).unwrap();
        assert_eq!((d1.block_count, d2.block_count), (1, 1));
        // Out of order: a gap.
        let before = mirror.content_hash();
        assert_eq!(
            mirror.apply(&d2),
            Err(DeltaError::Gap {
                have: v,
                base: v + 1
            })
        );
        assert_eq!((mirror.content_hash(), mirror.version()), (before, v));
        // In order, then re-sent (idempotent), then stale.
        assert_eq!(mirror.apply(&d1), Ok(ApplyOutcome::Applied { blocks: 1 }));
        assert_eq!(mirror.apply(&d1), Ok(ApplyOutcome::AlreadyApplied));
        assert_eq!(mirror.apply(&d2), Ok(ApplyOutcome::Applied { blocks: 1 }));
        assert_eq!(
            mirror.apply(&d1),
            Err(DeltaError::Stale {
                have: v + 2,
                version: v + 1
            })
        );
        assert_eq!(mirror.version(), map.version());
        assert_eq!(mirror.content_hash(), map.content_hash());
        // A delta that spans the mirror's version is refused.
        let mut behind = VoxelMap::new(params());
        behind.apply(&map.snapshot().unwrap()).unwrap();
        behind.set_version(v + 1);
        let mut ahead = map.clone();
        ahead.edit().allocate(BlockKey::new(1, 1, 1)).unwrap();
        let span = ahead.delta_since(v).unwrap();
        assert!(matches!(
            behind.apply(&span),
            Err(DeltaError::BaseBehind { .. })
        ));
        // An empty delta is a no-op.
        let empty = map.delta_since(map.version()).unwrap();
        assert_eq!(empty.block_count, 0);
        assert_eq!(mirror.apply(&empty), Ok(ApplyOutcome::AlreadyApplied));
        let future = map.delta_since(map.version() + 10).unwrap();
        assert_eq!(
            (future.base_version, future.version),
            (map.version(), map.version())
        );
    }

    #[test]
    fn mismatched_params_and_metadata_are_refused() {
        let map = sample_map();
        let snap = map.snapshot().unwrap();
        let mut other = VoxelMap::new(MapParams::new(0.02, 0.06).unwrap());
        assert!(matches!(
            other.apply(&snap),
            Err(DeltaError::ParamsMismatch { .. })
        ));
        let mut lying = snap.clone();
        lying.version += 1;
        let err = VoxelMap::new(params()).apply(&lying).unwrap_err();
        assert!(
            matches!(
                err,
                DeltaError::MetadataMismatch {
                    field: "version",
                    ..
                }
            ),
            "{err}"
        );
    }

    fn compress(raw: &[u8]) -> Vec<u8> {
        let mut c = zstd::bulk::Compressor::new(3).unwrap();
        c.set_parameter(zstd::zstd_safe::CParameter::ChecksumFlag(true))
            .unwrap();
        seal(c.compress(raw).unwrap())
    }

    fn raw_payload(map: &VoxelMap) -> Vec<u8> {
        let bytes = map.snapshot().unwrap().bytes;
        zstd::bulk::decompress(&bytes[..bytes.len() - TRAILER_LEN], 1 << 24).unwrap()
    }

    #[test]
    fn hand_crafted_payloads_are_refused_with_a_reason() {
        let map = sample_map();
        let raw = raw_payload(&map);
        let decode = |raw: &[u8]| DecodedDelta::decode(&compress(raw), &DecodeLimits::default());
        assert!(decode(&raw).is_ok());

        let mut bad = raw.clone();
        bad[0] = b'X';
        assert!(matches!(decode(&bad), Err(DeltaError::BadMagic { .. })));
        let mut bad = raw.clone();
        bad[4] = 2;
        assert_eq!(
            decode(&bad),
            Err(DeltaError::UnsupportedFormat { found: 2 })
        );
        let mut bad = raw.clone();
        bad[5] |= 0x80;
        assert!(matches!(decode(&bad), Err(DeltaError::BadHeader(_))));
        let mut bad = raw.clone();
        bad[6..10].copy_from_slice(&(-1.0f32).to_le_bytes());
        assert!(matches!(decode(&bad), Err(DeltaError::BadParams(_))));

        // First key's x, as a difference from 0: out of range.
        let keys_at = HEADER_LEN;
        let mut bad = raw.clone();
        bad[keys_at..keys_at + 4].copy_from_slice(&(crate::map::MAX_BLOCK_COORD + 1).to_le_bytes());
        assert!(matches!(
            decode(&bad),
            Err(DeltaError::KeyOutOfRange { index: 0, .. })
        ));
        // Second key's x difference made 0 and its y/z differences too: a duplicate.
        let mut bad = raw.clone();
        for axis in 0..3 {
            let at = keys_at + axis * 12 + 4;
            bad[at..at + 4].copy_from_slice(&0i32.to_le_bytes());
        }
        assert!(matches!(
            decode(&bad),
            Err(DeltaError::KeysNotSorted { index: 1, .. })
        ));

        // Block count: more than the limit, more than present, fewer than present.
        let count_at = 4 + 1 + 1 + 4 + 4 + 8 + 8;
        let mut bad = raw.clone();
        bad[count_at..count_at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(matches!(
            decode(&bad),
            Err(DeltaError::TooManyBlocks { .. })
        ));
        for count in [0u32, 2, 4] {
            let mut bad = raw.clone();
            bad[count_at..count_at + 4].copy_from_slice(&count.to_le_bytes());
            assert!(decode(&bad).is_err(), "count {count} accepted");
        }
        let mut bad = raw.clone();
        bad.truncate(raw.len() - 1);
        assert!(matches!(
            decode(&bad),
            Err(DeltaError::Truncated { what: "colours" })
        ));
        let mut bad = raw.clone();
        bad.push(0);
        assert!(matches!(decode(&bad), Err(DeltaError::TrailingData(_))));
        // Content changed under the same hash.
        let mut bad = raw.clone();
        *bad.last_mut().unwrap() ^= 1;
        assert!(matches!(decode(&bad), Err(DeltaError::HashMismatch { .. })));
        // A −128 tsdf code (first voxel of the first block, stored as is).
        let tsdf_at = HEADER_LEN + 3 * 4 * 3;
        let mut bad = raw.clone();
        bad[tsdf_at] = 0x80;
        assert!(matches!(
            decode(&bad),
            Err(DeltaError::BadTsdfCode { voxel: 0, .. })
        ));
        // A full snapshot with a base version.
        let mut bad = raw.clone();
        bad[14..22].copy_from_slice(&1u64.to_le_bytes());
        assert!(matches!(decode(&bad), Err(DeltaError::BadHeader(_))));
        // A smaller limit.
        let limits = DecodeLimits { max_blocks: 2 };
        assert!(matches!(
            DecodedDelta::decode(&compress(&raw), &limits),
            Err(DeltaError::TooManyBlocks { count: 3, max: 2 })
        ));
        // Bytes after the frame (sealed with it), a changed trailer, not zstd at all, nothing.
        let mut c = zstd::bulk::Compressor::new(3).unwrap();
        let mut frame = c.compress(&raw).unwrap();
        frame.push(0);
        let r = DecodedDelta::decode(&seal(frame), &DecodeLimits::default());
        assert_eq!(r, Err(DeltaError::TrailingData("after the zstd frame")));
        let mut bytes = compress(&raw);
        *bytes.last_mut().unwrap() ^= 1;
        let r = DecodedDelta::decode(&bytes, &DecodeLimits::default());
        assert_eq!(r, Err(DeltaError::IntegrityMismatch));
        let r = DecodedDelta::decode(&seal(b"hello world".to_vec()), &DecodeLimits::default());
        assert!(matches!(r, Err(DeltaError::Corrupt(_))), "{r:?}");
        let r = DecodedDelta::decode(&[], &DecodeLimits::default());
        assert!(matches!(r, Err(DeltaError::Truncated { .. })), "{r:?}");
        // A frame without the zstd checksum is still read (the trailer covers the bytes).
        let r = DecodedDelta::decode(&seal(c.compress(&raw).unwrap()), &DecodeLimits::default());
        assert!(r.is_ok(), "{r:?}");
    }

    #[test]
    fn every_single_bit_flip_and_truncation_is_refused() {
        let mut map = sample_map();
        let v = map.version();
        let mut mirror = VoxelMap::new(params());
        mirror.apply(&map.snapshot().unwrap()).unwrap();
        {
            let mut edit = map.edit();
            let slot = edit.allocate(BlockKey::new(0, 0, 0)).unwrap();
            edit.block_mut(slot).unwrap().tsdf[3] = 0.01;
        }
        let delta = map.delta_since(v).unwrap();
        let hash = mirror.content_hash();
        for bit in 0..delta.bytes.len() * 8 {
            let mut bad = delta.bytes.clone();
            bad[bit / 8] ^= 1 << (bit % 8);
            assert!(mirror.apply_bytes(&bad).is_err(), "bit {bit} flip accepted");
            assert_eq!((mirror.version(), mirror.content_hash()), (v, hash));
        }
        for len in 0..delta.bytes.len() {
            assert!(
                mirror.apply_bytes(&delta.bytes[..len]).is_err(),
                "length {len} accepted"
            );
        }
        assert_eq!(mirror.version(), v);
        assert!(mirror.apply_bytes(&delta.bytes).is_ok());
        assert_eq!(mirror.content_hash(), map.content_hash());
    }
}
