//! Frame conversion and clock mapping on framesets laid out as librealsense delivers them
//! (padded rows, BGR colour, a non-default depth scale).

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
