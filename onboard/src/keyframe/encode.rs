//! Building the wire [`Keyframe`] from a selected [`CapturedFrame`]: colour as a baseline JPEG,
//! optional depth as zstd of little-endian `u16` millimetres (`DEPTH_ENCODING_ZSTD_U16`), the
//! camera pose, the intrinsics and the scan angle.
//!
//! An optional integer downscale `k` averages each `k × k` block of colour (and of the valid
//! depth samples) into one pixel, dropping the right and bottom remainders. The intrinsics
//! follow, keeping the OpenCV / ROS convention (pixel `i`'s centre at `i`): the new pixel `u'`
//! covers old pixels `k·u' .. k·u' + k − 1`, centred at `k·u' + (k − 1)/2`, so `fx' = fx / k`,
//! `cx' = (cx − (k − 1)/2) / k` (and the same for y).

use std::fmt;

use gta_proto::wire::{self, CompressedDepth, DepthEncoding, Keyframe, Pose};
use jpeg_encoder::{ColorType, Encoder};
use nalgebra::Isometry3;

use super::Selected;
use crate::mapping::CameraIntrinsics;
use crate::ros2::CapturedFrame;
use crate::ros2::capture::DepthData;

/// Metres per depth unit on the wire: depth is always sent as millimetres.
pub const DEPTH_SCALE_M: f64 = 0.001;

/// How keyframes are encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EncodeParams {
    /// JPEG quality, 1 to 100. Below 90 the encoder subsamples chroma 2×2 (4:2:0).
    pub jpeg_quality: u8,
    /// Integer downscale factor, 1 for full size.
    pub downscale: u32,
    /// Whether to send the depth image.
    pub with_depth: bool,
    /// zstd level for the depth, 1 (fastest) to 22.
    pub depth_zstd_level: i32,
}

impl Default for EncodeParams {
    fn default() -> Self {
        Self {
            jpeg_quality: 85,
            downscale: 1,
            with_depth: false,
            depth_zstd_level: 3,
        }
    }
}

/// Why a keyframe could not be built. Each names the offending field.
#[derive(Debug, thiserror::Error)]
pub enum EncodeError {
    /// A parameter is out of its range.
    #[error("keyframe encode parameter {field} = {value} is out of range ({range})")]
    Param {
        /// The parameter.
        field: &'static str,
        /// Its value.
        value: i64,
        /// The allowed range.
        range: &'static str,
    },
    /// A buffer's length does not match the intrinsics' width × height.
    #[error("{field} has {actual} values, expected {expected} for {width}×{height}")]
    BufferSize {
        /// `color` or `depth`.
        field: &'static str,
        /// Its length.
        actual: usize,
        /// What `width × height` requires.
        expected: usize,
        /// Intrinsics width.
        width: u32,
        /// Intrinsics height.
        height: u32,
    },
    /// The image (after downscaling) is empty, or too large for JPEG (65535 pixels a side).
    #[error("image size {width}×{height} (after downscale) is not encodable: {why}")]
    ImageSize {
        /// Width, pixels.
        width: u32,
        /// Height, pixels.
        height: u32,
        /// Why.
        why: &'static str,
    },
    /// A pose or intrinsics value is not finite, or a focal length is not positive.
    #[error("{field} = {value} is not a finite{positive} number")]
    BadValue {
        /// The field, e.g. `world_from_camera.translation.x` or `intrinsics.fx`.
        field: String,
        /// Its value.
        value: f64,
        /// `" positive"` where the field must be positive, else empty.
        positive: &'static str,
    },
    /// The JPEG encoder failed.
    #[error("color JPEG encoding failed: {0}")]
    Jpeg(#[from] jpeg_encoder::EncodingError),
    /// zstd failed.
    #[error("depth zstd compression failed: {0}")]
    Zstd(std::io::Error),
    /// The encoded keyframe would not fit in one wire message.
    #[error("keyframe is {bytes} bytes encoded, over the wire limit of {max}")]
    TooLarge {
        /// Encoded size.
        bytes: usize,
        /// [`wire::MAX_MESSAGE_BYTES`] less the envelope's headroom.
        max: usize,
    },
}

/// Bytes left for the envelope around a keyframe (sequence number, stamp, tags).
const ENVELOPE_HEADROOM_BYTES: usize = 1024;

fn finite(field: impl fmt::Display, value: f64) -> Result<(), EncodeError> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(EncodeError::BadValue {
            field: field.to_string(),
            value,
            positive: "",
        })
    }
}

fn check_pose(iso: &Isometry3<f64>) -> Result<(), EncodeError> {
    let t = iso.translation.vector;
    for (axis, v) in ["x", "y", "z"].iter().zip(t.iter()) {
        finite(format_args!("world_from_camera.translation.{axis}"), *v)?;
    }
    let q = iso.rotation.quaternion();
    for (axis, v) in [("w", q.w), ("x", q.i), ("y", q.j), ("z", q.k)] {
        finite(format_args!("world_from_camera.rotation.{axis}"), v)?;
    }
    Ok(())
}

fn check_intrinsics(k: &CameraIntrinsics) -> Result<(), EncodeError> {
    for (field, v) in [("intrinsics.fx", k.fx), ("intrinsics.fy", k.fy)] {
        if !(v.is_finite() && v > 0.0) {
            return Err(EncodeError::BadValue {
                field: field.to_owned(),
                value: v,
                positive: " positive",
            });
        }
    }
    finite("intrinsics.cx", k.cx)?;
    finite("intrinsics.cy", k.cy)
}

fn check_params(p: &EncodeParams) -> Result<(), EncodeError> {
    if !(1..=100).contains(&p.jpeg_quality) {
        return Err(EncodeError::Param {
            field: "jpeg_quality",
            value: i64::from(p.jpeg_quality),
            range: "1 to 100",
        });
    }
    if p.downscale == 0 {
        return Err(EncodeError::Param {
            field: "downscale",
            value: 0,
            range: "1 or more",
        });
    }
    if p.with_depth && !(1..=22).contains(&p.depth_zstd_level) {
        return Err(EncodeError::Param {
            field: "depth_zstd_level",
            value: i64::from(p.depth_zstd_level),
            range: "1 to 22",
        });
    }
    Ok(())
}

/// The intrinsics of the image downscaled by the integer factor `k` (see the module doc).
pub fn downscaled_intrinsics(k: &CameraIntrinsics, factor: u32) -> CameraIntrinsics {
    let f = f64::from(factor);
    let half = (f - 1.0) / 2.0;
    CameraIntrinsics {
        width: k.width / factor,
        height: k.height / factor,
        fx: k.fx / f,
        fy: k.fy / f,
        cx: (k.cx - half) / f,
        cy: (k.cy - half) / f,
    }
}

/// The wire form of intrinsics, depth in millimetres.
pub fn wire_intrinsics(k: &CameraIntrinsics) -> wire::CameraIntrinsics {
    wire::CameraIntrinsics {
        width_px: k.width,
        height_px: k.height,
        fx_px: k.fx,
        fy_px: k.fy,
        cx_px: k.cx,
        cy_px: k.cy,
        depth_scale_m: DEPTH_SCALE_M,
    }
}

/// `color` (RGB8, `width × height`) with each `factor × factor` block averaged.
fn downscale_rgb(color: &[u8], width: usize, factor: usize, out_w: usize, out_h: usize) -> Vec<u8> {
    let mut out = Vec::with_capacity(3 * out_w * out_h);
    let n = u32::try_from(factor * factor).unwrap_or(u32::MAX);
    for v in 0..out_h {
        for u in 0..out_w {
            let mut sum = [0u32; 3];
            for row in v * factor..(v + 1) * factor {
                let start = 3 * (row * width + u * factor);
                for px in color[start..start + 3 * factor].chunks_exact(3) {
                    for (s, c) in sum.iter_mut().zip(px) {
                        *s += u32::from(*c);
                    }
                }
            }
            for s in sum {
                // The rounded mean of u8 values is a u8.
                out.push(u8::try_from((s + n / 2) / n).unwrap_or(u8::MAX));
            }
        }
    }
    out
}

/// Millimetres from a depth sample in metres: non-finite, non-positive or beyond the `u16`
/// range is 0 (no measurement).
fn metres_to_mm(m: f32) -> u16 {
    let mm = (f64::from(m) * 1000.0).round();
    if mm.is_finite() && mm >= 1.0 && mm <= f64::from(u16::MAX) {
        // In range by the check above.
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let v = mm as u16;
        v
    } else {
        0
    }
}

/// Depth as millimetres, `factor × factor` blocks reduced to the mean of their valid (non-zero)
/// samples, 0 where none is valid.
fn depth_mm(
    depth: &DepthData,
    width: usize,
    factor: usize,
    out_w: usize,
    out_h: usize,
) -> Vec<u16> {
    let sample = |i: usize| match depth {
        DepthData::Millimetres(d) => d[i],
        DepthData::Metres(d) => metres_to_mm(d[i]),
    };
    if factor == 1 {
        return (0..out_w * out_h).map(sample).collect();
    }
    let mut out = Vec::with_capacity(out_w * out_h);
    for v in 0..out_h {
        for u in 0..out_w {
            let (mut sum, mut n) = (0u64, 0u64);
            for row in v * factor..(v + 1) * factor {
                for col in u * factor..(u + 1) * factor {
                    let s = sample(row * width + col);
                    if s != 0 {
                        sum += u64::from(s);
                        n += 1;
                    }
                }
            }
            // No valid sample → 0; the mean of u16 values is a u16.
            let mean = (sum + n / 2).checked_div(n).unwrap_or(0);
            out.push(u16::try_from(mean).unwrap_or(u16::MAX));
        }
    }
    out
}

/// zstd of the little-endian `u16` samples (`DEPTH_ENCODING_ZSTD_U16`).
pub fn compress_depth_mm(depth_mm: &[u16], level: i32) -> Result<CompressedDepth, EncodeError> {
    let bytes: Vec<u8> = depth_mm.iter().flat_map(|d| d.to_le_bytes()).collect();
    let data = zstd::bulk::compress(&bytes, level).map_err(EncodeError::Zstd)?;
    Ok(CompressedDepth {
        encoding: DepthEncoding::ZstdU16.into(),
        data,
    })
}

/// Builds the wire keyframe for `frame`, taken at `world_from_camera`, chosen as `selected`.
/// Validates every input first; nothing is encoded from a bad one.
pub fn encode(
    frame: &CapturedFrame,
    world_from_camera: &Isometry3<f64>,
    selected: Selected,
    params: &EncodeParams,
) -> Result<Keyframe, EncodeError> {
    check_params(params)?;
    let k = &frame.intrinsics;
    check_intrinsics(k)?;
    check_pose(world_from_camera)?;
    let pixels = k.pixel_count();
    if frame.color.len() != 3 * pixels {
        return Err(EncodeError::BufferSize {
            field: "color",
            actual: frame.color.len(),
            expected: 3 * pixels,
            width: k.width,
            height: k.height,
        });
    }
    let depth_len = match &frame.depth {
        DepthData::Millimetres(d) => d.len(),
        DepthData::Metres(d) => d.len(),
    };
    if params.with_depth && depth_len != pixels {
        return Err(EncodeError::BufferSize {
            field: "depth",
            actual: depth_len,
            expected: pixels,
            width: k.width,
            height: k.height,
        });
    }
    let out_k = downscaled_intrinsics(k, params.downscale);
    let (Ok(out_w), Ok(out_h)) = (u16::try_from(out_k.width), u16::try_from(out_k.height)) else {
        return Err(EncodeError::ImageSize {
            width: out_k.width,
            height: out_k.height,
            why: "JPEG allows at most 65535 pixels a side",
        });
    };
    if out_w == 0 || out_h == 0 {
        return Err(EncodeError::ImageSize {
            width: out_k.width,
            height: out_k.height,
            why: "empty",
        });
    }
    let (width, factor) = (k.width as usize, params.downscale as usize);
    let (ow, oh) = (usize::from(out_w), usize::from(out_h));

    let scaled;
    let rgb: &[u8] = if factor == 1 {
        &frame.color
    } else {
        scaled = downscale_rgb(&frame.color, width, factor, ow, oh);
        &scaled
    };
    let mut color_jpeg = Vec::new();
    Encoder::new(&mut color_jpeg, params.jpeg_quality).encode(rgb, out_w, out_h, ColorType::Rgb)?;

    let depth = if params.with_depth {
        let mm = depth_mm(&frame.depth, width, factor, ow, oh);
        Some(compress_depth_mm(&mm, params.depth_zstd_level)?)
    } else {
        None
    };

    let keyframe = Keyframe {
        keyframe_id: selected.keyframe_id,
        stamp: Some(frame.stamp),
        world_from_camera: Some(Pose::from(world_from_camera)),
        intrinsics: Some(wire_intrinsics(&out_k)),
        color_jpeg,
        depth,
        scan_angle_index: selected.scan_angle_index(),
    };
    let bytes = prost::Message::encoded_len(&keyframe);
    let max = wire::MAX_MESSAGE_BYTES - ENVELOPE_HEADROOM_BYTES;
    if bytes > max {
        return Err(EncodeError::TooLarge { bytes, max });
    }
    Ok(keyframe)
}

/// The depth of a keyframe back as millimetres: the inverse of [`compress_depth_mm`] for
/// `DEPTH_ENCODING_ZSTD_U16`, `None` for another encoding, corrupt data or a wrong size.
pub fn decompress_depth_mm(depth: &CompressedDepth, pixels: usize) -> Option<Vec<u16>> {
    if depth.encoding != i32::from(DepthEncoding::ZstdU16) {
        return None;
    }
    let bytes = zstd::bulk::decompress(&depth.data, 2 * pixels).ok()?;
    if bytes.len() != 2 * pixels {
        return None;
    }
    Some(
        bytes
            .chunks_exact(2)
            .map(|b| u16::from_le_bytes([b[0], b[1]]))
            .collect(),
    )
}

#[cfg(test)]
mod tests {
    use gta_proto::wire::{Timestamp, Uplink, uplink};
    use nalgebra::Vector3;
    use zune_jpeg::JpegDecoder;
    use zune_jpeg::zune_core::bytestream::ZCursor;
    use zune_jpeg::zune_core::colorspace::ColorSpace;
    use zune_jpeg::zune_core::options::DecoderOptions;

    use super::*;
    use crate::keyframe::Reason;

    const W: u32 = 640;
    const H: u32 = 480;

    fn intrinsics(width: u32, height: u32) -> CameraIntrinsics {
        CameraIntrinsics {
            width,
            height,
            fx: 380.0,
            fy: 381.0,
            cx: 319.5,
            cy: 239.5,
        }
    }

    /// Flat colour regions: an 8 × 6 grid of 80 × 80 tiles, each its own colour.
    fn tiles(width: u32, height: u32) -> Vec<u8> {
        let mut c = Vec::with_capacity(3 * (width * height) as usize);
        for v in 0..height {
            for u in 0..width {
                let t = (u / 80 + 8 * (v / 80)) as u8;
                c.extend_from_slice(&[
                    t.wrapping_mul(37),
                    t.wrapping_mul(91) ^ 0x55,
                    255u8.wrapping_sub(t.wrapping_mul(5)),
                ]);
            }
        }
        c
    }

    fn depth_mm_ramp(width: u32, height: u32) -> Vec<u16> {
        (0..width * height)
            .map(|i| match i % 97 {
                0 => 0,
                1 => u16::MAX,
                _ => (400 + (i * 7) % 9000) as u16,
            })
            .collect()
    }

    fn frame(width: u32, height: u32) -> CapturedFrame {
        CapturedFrame {
            stamp: Timestamp::from_ns(1_234_567_890),
            frame_id: "camera_color_optical_frame".to_owned(),
            intrinsics: intrinsics(width, height),
            depth: DepthData::Millimetres(depth_mm_ramp(width, height)),
            color: tiles(width, height),
        }
    }

    fn pose() -> Isometry3<f64> {
        Isometry3::new(Vector3::new(1.5, -2.0, 1.2), Vector3::new(0.1, -0.2, 0.7))
    }

    const SCAN: Selected = Selected {
        keyframe_id: 7,
        reason: Reason::ScanAngle(2),
    };

    fn decode_jpeg(bytes: &[u8]) -> (usize, usize, Vec<u8>) {
        let options = DecoderOptions::default().jpeg_set_out_colorspace(ColorSpace::RGB);
        let mut d = JpegDecoder::new_with_options(ZCursor::new(bytes), options);
        let data = d.decode().expect("decodes");
        let info = d.info().expect("header");
        (usize::from(info.width), usize::from(info.height), data)
    }

    fn mean_abs_diff(a: &[u8], b: &[u8]) -> f64 {
        assert_eq!(a.len(), b.len());
        let sum: u64 = a
            .iter()
            .zip(b)
            .map(|(x, y)| u64::from(x.abs_diff(*y)))
            .sum();
        sum as f64 / a.len() as f64
    }

    #[test]
    #[allow(
        clippy::disallowed_methods,
        reason = "prints the encode time of a 640×480 keyframe; nothing asserts on it"
    )]
    fn colour_decodes_to_same_size_and_close_colours() {
        let f = frame(W, H);
        let params = EncodeParams::default();
        let t0 = std::time::Instant::now();
        let kf = encode(&f, &pose(), SCAN, &params).expect("encodes");
        let elapsed = t0.elapsed();
        println!(
            "640x480 keyframe, JPEG q{}: {} bytes colour, encode {:.2} ms (test profile)",
            params.jpeg_quality,
            kf.color_jpeg.len(),
            elapsed.as_secs_f64() * 1e3
        );
        let (w, h, rgb) = decode_jpeg(&kf.color_jpeg);
        assert_eq!((w, h), (640, 480));
        let mad = mean_abs_diff(&rgb, &f.color);
        println!("mean abs diff {mad:.3}");
        assert!(mad < 3.0, "mean abs diff {mad}");
        assert!(kf.depth.is_none(), "depth is off by default");
    }

    #[test]
    fn fields_carry_pose_intrinsics_stamp_and_scan_angle() {
        let f = frame(W, H);
        let kf = encode(&f, &pose(), SCAN, &EncodeParams::default()).expect("encodes");
        assert_eq!(kf.keyframe_id, 7);
        assert_eq!(kf.scan_angle_index, Some(2));
        assert_eq!(kf.stamp, Some(Timestamp::from_ns(1_234_567_890)));
        let iso = wire::isometry(kf.world_from_camera.as_ref(), "world_from_camera").expect("pose");
        assert!((iso.translation.vector - pose().translation.vector).norm() < 1e-12);
        assert!(iso.rotation.angle_to(&pose().rotation) < 1e-12);
        let k = kf.intrinsics.expect("intrinsics");
        assert_eq!((k.width_px, k.height_px), (W, H));
        assert_eq!(
            (k.fx_px, k.fy_px, k.cx_px, k.cy_px),
            (380.0, 381.0, 319.5, 239.5)
        );
        assert_eq!(k.depth_scale_m, 0.001);

        let moved = Selected {
            keyframe_id: 8,
            reason: Reason::Moved,
        };
        let kf = encode(&f, &pose(), moved, &EncodeParams::default()).expect("encodes");
        assert_eq!(kf.scan_angle_index, None);
    }

    #[test]
    #[allow(
        clippy::disallowed_methods,
        reason = "prints the encode time with depth; nothing asserts on it"
    )]
    fn depth_round_trip_is_exact_and_fits_the_wire() {
        let f = frame(W, H);
        let params = EncodeParams {
            with_depth: true,
            ..EncodeParams::default()
        };
        let t0 = std::time::Instant::now();
        let kf = encode(&f, &pose(), SCAN, &params).expect("encodes");
        let elapsed = t0.elapsed();
        let depth = kf.depth.as_ref().expect("depth sent");
        assert_eq!(depth.encoding, i32::from(DepthEncoding::ZstdU16));
        let back = decompress_depth_mm(depth, (W * H) as usize).expect("decompresses");
        let DepthData::Millimetres(orig) = &f.depth else {
            unreachable!()
        };
        assert_eq!(&back, orig);
        assert_eq!(decompress_depth_mm(depth, (W * H) as usize - 1), None);

        let msg = Uplink {
            msg_seq: 42,
            stamp: Some(Timestamp::from_ns(5)),
            body: Some(uplink::Body::Keyframe(kf.clone())),
        };
        let bytes = wire::encode(&msg).expect("fits the wire limit");
        println!(
            "640x480 keyframe with depth: {} bytes colour + {} bytes depth, envelope {} bytes, \
             encode {:.2} ms (test profile)",
            kf.color_jpeg.len(),
            depth.data.len(),
            bytes.len(),
            elapsed.as_secs_f64() * 1e3
        );
        assert!(bytes.len() < wire::MAX_MESSAGE_BYTES);
        let decoded: Uplink = wire::decode(&bytes).expect("decodes");
        assert_eq!(decoded, msg);
    }

    #[test]
    fn noise_frame_with_depth_fits_the_wire() {
        // Worst case for both codecs: pseudo-random colour and depth.
        let mut f = frame(W, H);
        let mut x = 0x9e37_79b9_u32;
        let mut next = || {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            x
        };
        f.color = (0..3 * W * H).map(|_| next() as u8).collect();
        f.depth = DepthData::Millimetres((0..W * H).map(|_| next() as u16).collect());
        let params = EncodeParams {
            with_depth: true,
            jpeg_quality: 100,
            ..EncodeParams::default()
        };
        let kf = encode(&f, &pose(), SCAN, &params).expect("encodes");
        let msg = Uplink {
            msg_seq: 1,
            stamp: None,
            body: Some(uplink::Body::Keyframe(kf)),
        };
        let bytes = wire::encode(&msg).expect("fits");
        println!(
            "640x480 noise keyframe, q100 + depth: {} bytes",
            bytes.len()
        );
    }

    #[test]
    #[allow(
        clippy::disallowed_methods,
        reason = "prints the encode time of a textured 640×480 keyframe; nothing asserts on it"
    )]
    fn textured_frame_size_and_time() {
        // Closer to a camera image than flat tiles: gradients plus ±8 of pseudo-random texture.
        let mut f = frame(W, H);
        let mut x = 0x2545_f491_u32;
        f.color = (0..W * H)
            .flat_map(|i| {
                let (u, v) = (i % W, i / W);
                x ^= x << 13;
                x ^= x >> 17;
                x ^= x << 5;
                let n = (x % 17) as i32 - 8;
                let base = [u * 200 / W, v * 200 / H, (u + v) * 100 / (W + H)];
                base.map(|b| (b as i32 + 28 + n).clamp(0, 255) as u8)
            })
            .collect();
        let t0 = std::time::Instant::now();
        let kf = encode(&f, &pose(), SCAN, &EncodeParams::default()).expect("encodes");
        let elapsed = t0.elapsed();
        let (w, h, rgb) = decode_jpeg(&kf.color_jpeg);
        assert_eq!((w, h), (640, 480));
        let mad = mean_abs_diff(&rgb, &f.color);
        println!(
            "640x480 textured keyframe, JPEG q85: {} bytes, encode {:.2} ms (test profile), \
             mean abs diff {mad:.2}",
            kf.color_jpeg.len(),
            elapsed.as_secs_f64() * 1e3
        );
        assert!(mad < 6.0, "mean abs diff {mad}");
    }

    #[test]
    fn metres_depth_becomes_millimetres() {
        let mut f = frame(4, 2);
        f.depth = DepthData::Metres(vec![
            1.234,
            0.0,
            -1.0,
            f32::NAN,
            f32::INFINITY,
            70.0,
            0.4,
            65.535,
        ]);
        let params = EncodeParams {
            with_depth: true,
            ..EncodeParams::default()
        };
        let kf = encode(&f, &pose(), SCAN, &params).expect("encodes");
        let back = decompress_depth_mm(kf.depth.as_ref().expect("depth"), 8).expect("depth");
        assert_eq!(back, vec![1234, 0, 0, 0, 0, 0, 400, 65535]);
    }

    #[test]
    fn downscale_halves_size_and_moves_principal_point() {
        let mut f = frame(W + 1, H + 1);
        // Depth: one block with only one valid sample, one with none.
        let mut d = vec![1000u16; ((W + 1) * (H + 1)) as usize];
        let row = (W + 1) as usize;
        d[0] = 0;
        d[1] = 0;
        d[row] = 0;
        d[row + 1] = 2000;
        d[2] = 0;
        d[3] = 0;
        d[row + 2] = 0;
        d[row + 3] = 0;
        f.depth = DepthData::Millimetres(d);
        f.color = tiles(W + 1, H + 1);
        let params = EncodeParams {
            downscale: 2,
            with_depth: true,
            ..EncodeParams::default()
        };
        let kf = encode(&f, &pose(), SCAN, &params).expect("encodes");
        let k = kf.intrinsics.expect("intrinsics");
        assert_eq!((k.width_px, k.height_px), (320, 240));
        assert_eq!((k.fx_px, k.fy_px), (190.0, 190.5));
        assert_eq!(
            (k.cx_px, k.cy_px),
            ((319.5 - 0.5) / 2.0, (239.5 - 0.5) / 2.0)
        );
        let (w, h, rgb) = decode_jpeg(&kf.color_jpeg);
        assert_eq!((w, h), (320, 240));
        // The tiles are 80 px, even, so each 2 × 2 block is flat: the reference is the
        // full-size colour sampled at even pixels.
        let full = tiles(W + 1, H + 1);
        let reference: Vec<u8> = (0..240)
            .flat_map(|v| (0..320).map(move |u| 3 * (2 * v * row + 2 * u)))
            .flat_map(|i| full[i..i + 3].to_vec())
            .collect();
        let mad = mean_abs_diff(&rgb, &reference);
        assert!(mad < 3.0, "mean abs diff {mad}");
        let depth = decompress_depth_mm(kf.depth.as_ref().expect("depth"), 320 * 240).expect("d");
        assert_eq!(&depth[..3], &[2000, 0, 1000]);
    }

    #[test]
    fn bad_inputs_are_refused_naming_the_field() {
        let good = frame(W, H);
        let p = EncodeParams::default();
        let with_depth = EncodeParams {
            with_depth: true,
            ..p
        };
        let err = |f: &CapturedFrame, pose: &Isometry3<f64>, p: &EncodeParams| {
            encode(f, pose, SCAN, p).expect_err("refused").to_string()
        };

        let mut f = good.clone();
        f.color.pop();
        let e = err(&f, &pose(), &p);
        assert!(
            e.starts_with("color has 921599 values, expected 921600"),
            "{e}"
        );

        let mut f = good.clone();
        f.depth = DepthData::Millimetres(vec![0; 10]);
        let e = err(&f, &pose(), &with_depth);
        assert!(e.starts_with("depth has 10 values"), "{e}");
        // Without depth, the depth buffer is not used and not checked.
        assert!(encode(&f, &pose(), SCAN, &p).is_ok());

        let mut bad_pose = pose();
        bad_pose.translation.vector.y = f64::NAN;
        let e = err(&good, &bad_pose, &p);
        assert!(e.contains("world_from_camera.translation.y"), "{e}");

        let mut bad_pose = pose();
        bad_pose.rotation = nalgebra::UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(
            f64::INFINITY,
            0.0,
            0.0,
            0.0,
        ));
        let e = err(&good, &bad_pose, &p);
        assert!(e.contains("world_from_camera.rotation.w"), "{e}");

        let mut f = good.clone();
        f.intrinsics.fx = 0.0;
        let e = err(&f, &pose(), &p);
        assert!(e.contains("intrinsics.fx") && e.contains("positive"), "{e}");
        let mut f = good.clone();
        f.intrinsics.cy = f64::NAN;
        assert!(err(&f, &pose(), &p).contains("intrinsics.cy"));

        for (params, field) in [
            (
                EncodeParams {
                    jpeg_quality: 0,
                    ..p
                },
                "jpeg_quality",
            ),
            (
                EncodeParams {
                    jpeg_quality: 101,
                    ..p
                },
                "jpeg_quality",
            ),
            (EncodeParams { downscale: 0, ..p }, "downscale"),
            (
                EncodeParams {
                    depth_zstd_level: 0,
                    ..with_depth
                },
                "depth_zstd_level",
            ),
        ] {
            let e = err(&good, &pose(), &params);
            assert!(e.contains(field), "{e}");
        }

        let e = err(
            &good,
            &pose(),
            &EncodeParams {
                downscale: 641,
                ..p
            },
        );
        assert!(e.contains("0×0") && e.contains("empty"), "{e}");

        let mut f = frame(0, 0);
        f.color.clear();
        assert!(err(&f, &pose(), &p).contains("empty"));
    }
}
