#!/usr/bin/env python3
"""Records the RealSense framesets the onboard's conversion tests read (`frames.json`,
`frames.bin.zst`), through librealsense itself: no camera exists on this project's machines, so
a librealsense *software device* (pyrealsense2) stands in for a D435 and streams a depth and a
colour sensor with their own intrinsics and a depth-to-colour extrinsic, in real time (the
syncer pairs frames by arrival), and librealsense's `align` to colour gives the framesets
`gta-onboard`'s native backend receives. What is recorded is exactly what librealsense hands
over: the aligned Z16 depth and the RGB8 colour bytes with their strides, the aligned depth's
profile intrinsics, the depth units and the hardware timestamps. The unaligned depth the device
was fed is recorded too, so a test can reproject it itself and check the alignment.

The images are frames of the shared TSDF benchmark (`../shared/bench/tsdf/dataset`), every
fourth pixel (160x120, so the depth camera's intrinsics are the dataset's divided by 4). The
colour image is the dataset's from the depth camera's viewpoint, not rendered from the colour
camera's: its content is not geometrically exact, its layout is.

    pip install pyrealsense2==2.59.1.11053 numpy pillow zstandard
    python3 onboard/tests/data/realsense/record.py --dataset ../shared/bench/tsdf/dataset
"""

import argparse
import json
import math
import os
import time

import numpy as np
import pyrealsense2 as rs
import zstandard
from PIL import Image

W, H = 160, 120
DEPTH_UNITS = 0.001  # D4xx default: 1 mm
# The depth camera: the dataset's (fx 385, centre (320, 240) at 640x480) at every 4th pixel.
DEPTH_INTR = (96.25, 96.25, 80.0, 60.0)
# A D435-like colour camera: a narrower field of view, off-centre principal point.
COLOR_INTR = (116.3, 116.1, 81.2, 59.4)
# Depth → colour: 14.8 mm along x (the D435's baseline to its RGB sensor), 0.3° about y.
YAW = math.radians(0.3)
ROTATION = [  # column-major, as rs2_extrinsics stores it
    math.cos(YAW), 0.0, -math.sin(YAW),
    0.0, 1.0, 0.0,
    math.sin(YAW), 0.0, math.cos(YAW),
]
TRANSLATION = [0.0148, 0.0001, 0.0003]
FRAMES = [0, 7, 13]  # dataset frames: different walls, corners and furniture
PERIOD_MS = 1000.0 / 30.0


def intrinsics(w, h, fx, fy, cx, cy):
    i = rs.intrinsics()
    i.width, i.height, i.fx, i.fy, i.ppx, i.ppy = w, h, fx, fy, cx, cy
    i.model = rs.distortion.brown_conrady
    i.coeffs = [0.0] * 5
    return i


def stream(kind, uid, bpp, fmt, intr):
    s = rs.video_stream()
    s.type, s.index, s.uid = kind, 0, uid
    s.width, s.height, s.fps, s.bpp, s.fmt = W, H, 30, bpp, fmt
    s.intrinsics = intr
    return s


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--out", default=os.path.dirname(os.path.abspath(__file__)))
    args = ap.parse_args()

    dev = rs.software_device()
    depth_sensor = dev.add_sensor("Stereo Module")
    color_sensor = dev.add_sensor("RGB Camera")
    depth_profile = depth_sensor.add_video_stream(
        stream(rs.stream.depth, 0, 2, rs.format.z16, intrinsics(W, H, *DEPTH_INTR)))
    depth_sensor.add_read_only_option(rs.option.depth_units, DEPTH_UNITS)
    color_profile = color_sensor.add_video_stream(
        stream(rs.stream.color, 1, 3, rs.format.rgb8, intrinsics(W, H, *COLOR_INTR)))
    extrinsics = rs.extrinsics()
    extrinsics.rotation, extrinsics.translation = ROTATION, TRANSLATION
    depth_profile.register_extrinsics_to(color_profile, extrinsics)
    dev.create_matcher(rs.matchers.default)
    sync = rs.syncer()
    depth_sensor.open(depth_profile)
    color_sensor.open(color_profile)
    depth_sensor.start(sync)
    color_sensor.start(sync)
    align = rs.align(rs.stream.color)

    meta = json.load(open(os.path.join(args.dataset, "dataset.json")))
    sources = []
    for k in FRAMES:
        f = meta["frames"][k]
        depth = np.array(Image.open(os.path.join(args.dataset, f["depth"])))[::4, ::4]
        color = np.array(Image.open(os.path.join(args.dataset, f["color"])).convert("RGB"))[::4, ::4]
        sources.append((k, np.ascontiguousarray(depth, dtype=np.uint16), np.ascontiguousarray(color)))

    blob = bytearray()
    records = []
    keep = []  # librealsense reads the pixels after on_video_frame returns
    # Stamped on the host's clock in milliseconds: the syncer (2.59) paired nothing after its
    # first frameset when the stamps were a device's milliseconds since power-up.
    t0 = time.time() * 1000.0
    n = 0
    # Stream the frames round and round (the syncer needs a steady stream before it pairs),
    # and record the first aligned pair of each source frame.
    while len(records) < len(sources) and n < 30 * 20:
        k, depth, color = sources[n % len(sources)]
        for sensor, profile, data, bpp in (
            (color_sensor, color_profile, color, 3),
            (depth_sensor, depth_profile, depth, 2),
        ):
            frame = rs.software_video_frame()
            frame.pixels = data.tobytes()
            frame.stride, frame.bpp = W * bpp, bpp
            frame.timestamp = t0 + n * PERIOD_MS
            frame.domain = rs.timestamp_domain.hardware_clock
            frame.frame_number = n
            frame.profile = profile.as_video_stream_profile()
            if bpp == 2:
                frame.depth_units = DEPTH_UNITS
            keep.append(frame)
            sensor.on_video_frame(frame)
        deadline = time.time() + PERIOD_MS / 1000.0
        while time.time() < deadline:
            ok, frames = sync.try_wait_for_frames(5)
            if not ok or frames.size() != 2 or frames.get_frame_number() != n:
                continue
            if any(r["source_frame"] == k for r in records):
                continue
            aligned = align.process(frames)
            d, c = aligned.get_depth_frame(), aligned.get_color_frame()
            if not d or not c:
                continue
            di = d.get_profile().as_video_stream_profile().get_intrinsics()
            rec = {"source_frame": k, "frame_number": n, "timestamp_ms": c.get_timestamp(),
                   "timestamp_domain": str(c.get_frame_timestamp_domain()),
                   "depth_units": d.get_units(),
                   "intrinsics": {"width": di.width, "height": di.height, "ppx": di.ppx,
                                  "ppy": di.ppy, "fx": di.fx, "fy": di.fy,
                                  "coeffs": list(di.coeffs)},
                   "color_format": str(c.get_profile().format())}
            for name, fr in (("depth", d), ("color", c)):
                data = bytes(fr.get_data())
                rec[name] = {"offset": len(blob), "bytes": len(data),
                             "stride_bytes": fr.get_stride_in_bytes()}
                blob += data
            raw = depth.tobytes()
            rec["source_depth"] = {"offset": len(blob), "bytes": len(raw), "stride_bytes": W * 2}
            blob += raw
            records.append(rec)
        n += 1
        time.sleep(max(0.0, (t0 + n * PERIOD_MS) / 1000.0 - time.time()))
    depth_sensor.stop()
    color_sensor.stop()
    if len(records) < len(sources):
        raise SystemExit(f"only {len(records)} of {len(sources)} framesets paired in {n} frames")
    records.sort(key=lambda r: r["frame_number"])
    out = {
        "recorded_with": f"pyrealsense2 {rs.__version__ if hasattr(rs, '__version__') else ''} "
                         "software_device, syncer, align to colour".replace("  ", " "),
        "source": "shared TSDF benchmark frames, every 4th pixel",
        "depth_intrinsics": dict(zip(("fx", "fy", "ppx", "ppy"), DEPTH_INTR)),
        "color_intrinsics": dict(zip(("fx", "fy", "ppx", "ppy"), COLOR_INTR)),
        "depth_to_color": {"rotation_column_major": ROTATION, "translation_m": TRANSLATION},
        "width": W, "height": H,
        "framesets": records,
    }
    with open(os.path.join(args.out, "frames.json"), "w") as f:
        json.dump(out, f, indent=1)
        f.write("\n")
    with open(os.path.join(args.out, "frames.bin.zst"), "wb") as f:
        f.write(zstandard.ZstdCompressor(level=19).compress(bytes(blob)))
    print(f"{len(records)} framesets from {n} streamed, {len(blob)} bytes raw")


if __name__ == "__main__":
    main()
