//! Frame conversion and clock mapping on framesets laid out as librealsense delivers them
//! (padded rows, BGR colour, a non-default depth scale), and on framesets recorded through
//! librealsense 2.59 (`tests/data/realsense/record.py`).

use super::*;

/// A D435's 640×480 colour intrinsics, scaled down to a 4×2 test image.
fn intr(width: u32, height: u32) -> RsIntrinsics {
    RsIntrinsics {
        width,
        height,
        ppx: 1.5,
        ppy: 0.5,
        fx: 385.0,
        fy: 385.5,
        coeffs: [0.0; 5],
    }
}

#[test]
fn depth_in_millimetre_units_with_padded_rows_is_copied_and_bgr_is_swapped() {
    // 4×2, depth rows padded to 6 values (12 bytes), colour rows to 14 bytes
    let depth: Vec<u16> = vec![
        1000, 1001, 0, 5000, 77, 77, //
        2000, 2001, 2002, 2003, 77, 77,
    ];
    let mut color = Vec::new();
    for i in 0..8u8 {
        color.extend_from_slice(&[i, 100 + i, 200 + i]); // B, G, R
        if i % 4 == 3 {
            color.extend_from_slice(&[9, 9]);
        }
    }
    let raw = RawFrameset {
        depth: &depth,
        depth_stride_bytes: 12,
        depth_scale: 0.001,
        color: &color,
        color_stride_bytes: 14,
        color_format: ColorFormat::Bgr8,
        intrinsics: intr(4, 2),
    };
    let f = convert(&raw, Timestamp::from_ns(42)).expect("convert");
    assert_eq!(f.stamp.ns, 42);
    assert_eq!(f.frame_id, COLOR_OPTICAL_FRAME);
    assert_eq!(
        f.depth,
        DepthData::Millimetres(vec![1000, 1001, 0, 5000, 2000, 2001, 2002, 2003])
    );
    assert_eq!(f.color.len(), 24);
    assert_eq!(&f.color[..6], &[200, 100, 0, 201, 101, 1]);
    assert_eq!(&f.color[21..], &[207, 107, 7]);
    assert_eq!(f.intrinsics.width, 4);
    assert!((f.intrinsics.cx - 1.5).abs() < 1e-9 && (f.intrinsics.fy - 385.5).abs() < 1e-6);
    // the integrator reads the same metres the device measured
    let df = f.depth_frame(nalgebra::Isometry3::identity());
    assert_eq!(df.depth.len(), 8);
}

#[test]
fn a_non_default_depth_scale_is_converted_to_millimetres() {
    // 0.0001 m per unit (D4xx "high accuracy" depth units): 12346 units = 1.2346 m → 1235 mm
    let depth = [12346u16, 0, 10, 65534];
    let color = [0u8; 12];
    let raw = RawFrameset {
        depth: &depth,
        depth_stride_bytes: 8,
        depth_scale: 0.0001,
        color: &color,
        color_stride_bytes: 12,
        color_format: ColorFormat::Rgb8,
        intrinsics: intr(4, 1),
    };
    let f = convert(&raw, Timestamp::from_ns(0)).expect("convert");
    assert_eq!(f.depth, DepthData::Millimetres(vec![1235, 0, 1, 6553]));

    // 0.01 m per unit: 7000 units = 70 m, beyond u16 millimetres → no measurement
    let raw = RawFrameset {
        depth_scale: 0.01,
        depth: &[7000, 1, 2, 3],
        ..raw
    };
    let f = convert(&raw, Timestamp::from_ns(0)).expect("convert");
    assert_eq!(f.depth, DepthData::Millimetres(vec![0, 10, 20, 30]));
}

#[test]
fn short_buffers_and_bad_intrinsics_are_refused() {
    let depth = [0u16; 7];
    let color = [0u8; 24];
    let raw = RawFrameset {
        depth: &depth,
        depth_stride_bytes: 8,
        depth_scale: 0.001,
        color: &color,
        color_stride_bytes: 12,
        color_format: ColorFormat::Rgb8,
        intrinsics: intr(4, 2),
    };
    assert!(matches!(
        convert(&raw, Timestamp::from_ns(0)),
        Err(ConvertError::Buffer { what: "depth", .. })
    ));
    let raw = RawFrameset {
        depth: &[0u16; 8],
        color: &color[..23],
        ..raw
    };
    assert!(matches!(
        convert(&raw, Timestamp::from_ns(0)),
        Err(ConvertError::Buffer { what: "color", .. })
    ));
    let mut bad = intr(4, 2);
    bad.fx = 0.0;
    let raw = RawFrameset {
        color: &color,
        intrinsics: bad,
        ..raw
    };
    assert!(matches!(
        convert(&raw, Timestamp::from_ns(0)),
        Err(ConvertError::Intrinsics(_))
    ));
    let raw = RawFrameset {
        intrinsics: intr(4, 2),
        depth_scale: 0.0,
        ..raw
    };
    assert!(matches!(
        convert(&raw, Timestamp::from_ns(0)),
        Err(ConvertError::DepthScale(_))
    ));
}

#[test]
#[allow(clippy::cast_precision_loss, clippy::cast_possible_wrap)]
fn the_clock_offset_is_the_least_delayed_frame_and_restarts_when_the_device_clock_resets() {
    const MS: i64 = 1_000_000;
    // device clock starts at 5000 ms; host clock = device + 1e12 ns; frames arrive 20–35 ms
    // after exposure, one of them only 8 ms after
    let base = 1_000_000_000_000i64;
    let delays_ms = [30, 25, 8, 35, 20, 22];
    let mut m = ClockMapper::new(30);
    let mut stamps = Vec::new();
    for (i, d) in delays_ms.iter().enumerate() {
        let hw_ms = 5000.0 + 66.0 * i as f64;
        let hw_ns = (5000 + 66 * i as i64) * MS;
        let host = Timestamp::from_ns(base + hw_ns + d * MS);
        stamps.push(m.map(hw_ms, host).expect("stamp").ns - (base + hw_ns));
    }
    // the first frame only knows its own delay; from the 8 ms frame on every frame is stamped
    // 8 ms after exposure (the unknown least delay), whatever its own delay
    assert_eq!(stamps[0], 30 * MS);
    assert_eq!(stamps[1], 25 * MS);
    assert!(stamps[2..].iter().all(|&s| s == 8 * MS), "{stamps:?}");
    assert_eq!(m.resets(), 0);

    // the camera was replugged: its clock restarts near 0, and the estimate starts over
    let host = Timestamp::from_ns(base + 9_000 * MS);
    let s = m.map(12.0, host).expect("stamp");
    assert_eq!(s.ns, host.ns, "one sample: stamped at arrival");
    assert_eq!(m.resets(), 1);
    assert!(m.map(f64::NAN, host).is_none());
}

#[test]
fn the_window_forgets_old_offsets() {
    const MS: i64 = 1_000_000;
    let mut m = ClockMapper::new(3);
    // an early 1 ms frame, then the host clock is 50 ms further per frame (drift, or a slower
    // path): after 3 frames the early one no longer counts
    m.map(0.0, Timestamp::from_ns(MS));
    for i in 1..=3 {
        let hw = i * 100;
        #[allow(clippy::cast_precision_loss)]
        let s = m
            .map(hw as f64, Timestamp::from_ns((hw + 20) * MS))
            .expect("stamp");
        if i == 3 {
            assert_eq!(s.ns, (hw + 20) * MS);
        } else {
            assert_eq!(s.ns, (hw + 1) * MS);
        }
    }
}

fn ms(v: i64) -> Timestamp {
    Timestamp::from_ns(v * 1_000_000)
}

/// A 4×2 frameset in millimetre units, RGB.
fn frameset<'a>(depth: &'a [u16], color: &'a [u8]) -> RawFrameset<'a> {
    RawFrameset {
        depth,
        depth_stride_bytes: 8,
        depth_scale: 0.001,
        color,
        color_stride_bytes: 12,
        color_format: ColorFormat::Rgb8,
        intrinsics: intr(4, 2),
    }
}

#[test]
fn the_intake_stamps_from_the_hardware_clock_and_drops_old_late_and_bad_frames() {
    let (depth, color) = (vec![1000u16; 8], vec![7u8; 24]);
    let raw = frameset(&depth, &color);
    let mut intake = Intake::new(Duration::from_millis(200));
    // Hardware clock 5000 ms behind ours, 10 ms of USB delay: stamped at exposure.
    let f = intake.take(&raw, 100.0, ms(5110)).unwrap();
    assert_eq!(
        f.stamp,
        ms(5110),
        "the first frame has only itself for the offset"
    );
    let f = intake.take(&raw, 166.0, ms(5170)).unwrap();
    assert_eq!(
        f.stamp,
        ms(5170),
        "4 ms of delay: the new least, the offset follows it"
    );
    let f = intake.take(&raw, 200.0, ms(5230)).unwrap();
    assert_eq!(
        f.stamp,
        ms(5204),
        "26 ms of delay: stamped by the least-delay offset"
    );
    assert!(matches!(f.depth, DepthData::Millimetres(ref d) if d == &depth));
    assert_eq!(intake.stats().delivered, 3);

    // The same exposure again: not after the last delivered stamp.
    assert!(intake.take(&raw, 200.0, ms(5240)).is_none());
    assert_eq!(intake.stats().out_of_order, 1);
    assert!(intake.last_drop().unwrap().contains("out of order"));
    // Queued in the device for 300 ms: too old on arrival.
    assert!(intake.take(&raw, 250.0, ms(5554)).is_none());
    assert_eq!(intake.stats().too_old, 1);
    assert!(
        intake.last_drop().unwrap().contains("old"),
        "{:?}",
        intake.last_drop()
    );
    // A short buffer and a non-finite timestamp: bad images.
    assert!(
        intake
            .take(&frameset(&depth[..6], &color), 300.0, ms(5310))
            .is_none()
    );
    assert!(intake.last_drop().unwrap().contains("depth"));
    assert!(intake.take(&raw, f64::NAN, ms(5320)).is_none());
    assert_eq!(intake.stats().bad_image, 2);
    assert_eq!(intake.stats().dropped(), 4);
    assert_eq!(intake.stats().reconnects, 0);

    // Reopened: the device clock started again from 0, the offset is estimated afresh.
    intake.reopened();
    let f = intake.take(&raw, 10.0, ms(9020)).unwrap();
    assert_eq!(f.stamp, ms(9020));
    assert_eq!(intake.stats().reconnects, 1);
    assert_eq!(intake.stats().delivered, 4);
    assert_eq!(intake.stats().dropped(), 4, "a reconnect is not a drop");
}

#[test]
fn the_camera_is_reopened_after_a_loss_or_a_stall_and_reopens_are_counted() {
    let (retry, stall) = (Duration::from_secs(1), Duration::from_secs(2));
    let mut r = Reconnect::new(retry, stall, ms(0));
    assert!(r.should_open(ms(0)) && !r.is_open());
    // The first open fails: the next try a second later.
    r.closed(ms(0));
    assert!(!r.should_open(ms(999)));
    assert!(r.should_open(ms(1000)));
    assert!(!r.opened(ms(1000)), "the first open is not a reconnect");
    assert!(r.is_open() && !r.should_open(ms(1000)));
    r.frame(ms(1500));
    assert!(!r.stalled(ms(3500)));
    assert!(r.stalled(ms(3501)), "nothing for more than 2 s");
    // Off USB at 4 s: closed, retried at 5 s, open again, counted.
    r.closed(ms(4000));
    assert!(!r.is_open() && !r.stalled(ms(9000)));
    assert!(r.should_open(ms(5000)));
    assert!(r.opened(ms(5000)), "a reconnect");
    assert!(
        !r.stalled(ms(7000)),
        "the open counts as the last sign of life"
    );
}

/// The framesets `tests/data/realsense/record.py` recorded through librealsense 2.59
/// (pyrealsense2's software device standing in for a D435: a depth and a colour sensor with
/// their own intrinsics and a depth → colour extrinsic, streamed in real time, paired by
/// librealsense's syncer and aligned to colour by its `align`).
struct Recorded {
    meta: serde_json::Value,
    blob: Vec<u8>,
}

impl Recorded {
    fn load() -> Self {
        let meta = serde_json::from_str(include_str!("../../tests/data/realsense/frames.json"))
            .expect("frames.json");
        let blob =
            zstd::decode_all(&include_bytes!("../../tests/data/realsense/frames.bin.zst")[..])
                .expect("frames.bin.zst");
        Self { meta, blob }
    }

    fn framesets(&self) -> &[serde_json::Value] {
        self.meta["framesets"].as_array().expect("framesets")
    }

    fn bytes(&self, part: &serde_json::Value) -> &[u8] {
        let at = |k: &str| usize::try_from(part[k].as_u64().expect(k)).expect(k);
        &self.blob[at("offset")..at("offset") + at("bytes")]
    }
}

fn f32_of(v: &serde_json::Value) -> f32 {
    v.as_f64().expect("a number") as f32
}

fn u16s(bytes: &[u8]) -> Vec<u16> {
    // librealsense hands over Z16 in the host's byte order (little-endian on x86 and arm64)
    bytes
        .chunks_exact(2)
        .map(|b| u16::from_le_bytes([b[0], b[1]]))
        .collect()
}

fn raw_of<'a>(rec: &'a Recorded, fs: &serde_json::Value, depth: &'a [u16]) -> RawFrameset<'a> {
    let i = &fs["intrinsics"];
    assert_eq!(
        fs["color_format"], "format.rgb8",
        "the format the device asks for"
    );
    RawFrameset {
        depth,
        depth_stride_bytes: fs["depth"]["stride_bytes"].as_u64().unwrap() as usize,
        depth_scale: f32_of(&fs["depth_units"]),
        color: rec.bytes(&fs["color"]),
        color_stride_bytes: fs["color"]["stride_bytes"].as_u64().unwrap() as usize,
        color_format: ColorFormat::Rgb8,
        intrinsics: RsIntrinsics {
            width: i["width"].as_u64().unwrap() as u32,
            height: i["height"].as_u64().unwrap() as u32,
            ppx: f32_of(&i["ppx"]),
            ppy: f32_of(&i["ppy"]),
            fx: f32_of(&i["fx"]),
            fy: f32_of(&i["fy"]),
            coeffs: [0.0; 5],
        },
    }
}

#[test]
fn recorded_librealsense_framesets_convert_to_millimetres_aligned_to_colour() {
    let rec = Recorded::load();
    let m = &rec.meta;
    let (w, h) = (160usize, 120usize);
    assert_eq!(
        (m["width"].as_u64(), m["height"].as_u64()),
        (Some(160), Some(120))
    );
    let di = &m["depth_intrinsics"];
    let ci = &m["color_intrinsics"];
    let get = |v: &serde_json::Value, k: &str| v[k].as_f64().unwrap();
    let r: Vec<f64> = m["depth_to_color"]["rotation_column_major"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let t: Vec<f64> = m["depth_to_color"]["translation_m"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert_eq!(rec.framesets().len(), 3);
    for fs in rec.framesets() {
        let depth = u16s(rec.bytes(&fs["depth"]));
        let frame = convert(&raw_of(&rec, fs, &depth), Timestamp::from_ns(0)).unwrap();
        // The aligned frame has the colour camera's intrinsics, and librealsense's 1 mm units
        // (as an f32: 0.0010000000474974513) are taken as exact millimetres.
        let intr = frame.intrinsics;
        assert_eq!((intr.width, intr.height), (160, 120));
        assert!((intr.fx - get(ci, "fx")).abs() < 1e-4 && (intr.cy - get(ci, "ppy")).abs() < 1e-4);
        assert_eq!(frame.frame_id, COLOR_OPTICAL_FRAME);
        assert_eq!(
            frame.color,
            rec.bytes(&fs["color"]),
            "RGB8 without padding is kept"
        );
        let DepthData::Millimetres(mm) = &frame.depth else {
            panic!("millimetres expected");
        };
        assert_eq!(mm, &depth, "1 mm units are copied as they are");
        // Checked against the depth the device was fed, reprojected here: each depth pixel,
        // through the extrinsic, lands on a colour pixel whose aligned depth is that pixel's
        // value or a neighbour's (librealsense copies the depth camera's z and splats each
        // pixel over its footprint in the colour image, the later pixel winning).
        let source = u16s(rec.bytes(&fs["source_depth"]));
        let (mut checked, mut agree, mut valid) = (0, 0, 0);
        for v in 0..h {
            for u in 0..w {
                let z = f64::from(source[v * w + u]) / 1000.0;
                let p = [
                    (u as f64 - get(di, "ppx")) / get(di, "fx") * z,
                    (v as f64 - get(di, "ppy")) / get(di, "fy") * z,
                    z,
                ];
                let q: Vec<f64> = (0..3)
                    .map(|row| r[row] * p[0] + r[3 + row] * p[1] + r[6 + row] * p[2] + t[row])
                    .collect();
                let uc = (get(ci, "fx") * q[0] / q[2] + get(ci, "ppx")).round();
                let vc = (get(ci, "fy") * q[1] / q[2] + get(ci, "ppy")).round();
                if z == 0.0 || !(0.0..w as f64).contains(&uc) || !(0.0..h as f64).contains(&vc) {
                    continue;
                }
                checked += 1;
                let got = mm[vc as usize * w + uc as usize];
                let around = (v.saturating_sub(1)..(v + 2).min(h))
                    .flat_map(|y| (u.saturating_sub(1)..(u + 2).min(w)).map(move |x| (x, y)))
                    .map(|(x, y)| source[y * w + x]);
                let (lo, hi) = around.fold((u16::MAX, 0), |(lo, hi), d| (lo.min(d), hi.max(d)));
                if (lo..=hi).contains(&got) {
                    agree += 1;
                }
            }
        }
        valid += mm.iter().filter(|&&d| d > 0).count();
        assert!(
            checked > w * h / 2,
            "{checked} pixels land in the colour image"
        );
        assert!(
            agree * 100 >= checked * 98,
            "frame {}: {agree} of {checked} reprojected pixels hold their own or a neighbour's depth",
            fs["source_frame"]
        );
        // The colour camera's narrower view is filled, less the holes splatting leaves.
        assert!(valid * 100 >= w * h * 90, "{valid} pixels with depth");
    }
}

#[test]
fn recorded_framesets_are_stamped_from_their_hardware_clock() {
    let rec = Recorded::load();
    let mut intake = Intake::new(Duration::from_millis(500));
    let mut stamps = vec![];
    for (k, fs) in rec.framesets().iter().enumerate() {
        let depth = u16s(rec.bytes(&fs["depth"]));
        let hw_ms = fs["timestamp_ms"].as_f64().unwrap();
        // Delivered 3 ms after exposure, the middle one 12 ms (a USB hiccup): the offset is
        // the least delayed frame's, so the late one keeps its place on the device's clock.
        let delay_ms = if k == 1 { 12.0 } else { 3.0 };
        let now = Timestamp::from_ns(((hw_ms + delay_ms) * 1e6).round() as i64);
        let frame = intake
            .take(&raw_of(&rec, fs, &depth), hw_ms, now)
            .expect("delivered");
        let expected = if k == 1 { now.ns - 9_000_000 } else { now.ns };
        assert!(
            (frame.stamp.ns - expected).abs() < 1_000,
            "frame {k}: stamp {} for arrival {}",
            frame.stamp.ns,
            now.ns
        );
        stamps.push(frame.stamp.ns);
    }
    assert_eq!(intake.stats().delivered, 3);
    // As far apart as the device stamped them (30 Hz).
    for w in stamps.windows(2) {
        let dt_ms = (w[1] - w[0]) as f64 / 1e6;
        assert!((dt_ms - 1000.0 / 30.0).abs() < 0.01, "{dt_ms}");
    }
    // The same frame again is refused as out of order.
    let fs = &rec.framesets()[2];
    let depth = u16s(rec.bytes(&fs["depth"]));
    let again = intake.take(
        &raw_of(&rec, fs, &depth),
        fs["timestamp_ms"].as_f64().unwrap(),
        Timestamp::from_ns(stamps[2] + 40_000_000),
    );
    assert!(again.is_none());
    assert_eq!(intake.stats().out_of_order, 1);
}
