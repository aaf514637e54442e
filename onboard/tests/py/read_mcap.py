"""Reads a gta-onboard recording with the Python `mcap` package (a third-party reader) and
prints what it found as one JSON object: channels (topic -> schema name, schema encoding,
message encoding), message counts, metadata, and the images decoded as their channels
declare them (ROS 2 CDR `sensor_msgs/msg/Image`, parsed here by hand).

Usage: python3 read_mcap.py RECORDING.mcap
Exit status 2 if the `mcap` package is missing.
"""

import json
import struct
import sys

try:
    from mcap.reader import make_reader
except ImportError:
    print("the Python mcap package is missing: python3 -m pip install mcap==1.6.0", file=sys.stderr)
    sys.exit(2)


class Cdr:
    """Little-endian CDR reader; alignment counts from the start of the payload."""

    def __init__(self, data):
        if data[:4] != b"\x00\x01\x00\x00":
            raise ValueError(f"not CDR_LE: {data[:4]!r}")
        self.b = data[4:]
        self.at = 0

    def align(self, n):
        self.at = (self.at + n - 1) // n * n

    def u8(self):
        v = self.b[self.at]
        self.at += 1
        return v

    def u32(self):
        self.align(4)
        (v,) = struct.unpack_from("<I", self.b, self.at)
        self.at += 4
        return v

    def i32(self):
        self.align(4)
        (v,) = struct.unpack_from("<i", self.b, self.at)
        self.at += 4
        return v

    def f64(self):
        self.align(8)
        (v,) = struct.unpack_from("<d", self.b, self.at)
        self.at += 8
        return v

    def string(self):
        n = self.u32()
        s = self.b[self.at : self.at + n]
        self.at += n
        return s.rstrip(b"\x00").decode()

    def octets(self):
        n = self.u32()
        s = self.b[self.at : self.at + n]
        if len(s) != n:
            raise ValueError("sequence runs past the message")
        self.at += n
        return s

    def header(self):
        sec = self.i32()
        nanosec = self.u32()
        return sec * 1_000_000_000 + nanosec, self.string()


def image(data):
    c = Cdr(data)
    stamp, frame_id = c.header()
    height, width = c.u32(), c.u32()
    encoding = c.string()
    bigendian = c.u8()
    step = c.u32()
    pixels = c.octets()
    bpp = {"rgb8": 3, "16UC1": 2, "32FC1": 4}[encoding]
    assert bigendian == 0, "big-endian image"
    assert step == width * bpp, (step, width, bpp)
    assert len(pixels) == step * height, (len(pixels), step, height)
    return stamp, frame_id, width, height, encoding, pixels


def main():
    path = sys.argv[1]
    out = {"channels": {}, "counts": {}, "metadata": {}, "images": {}, "pointcloud": None}
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        for ch in summary.channels.values():
            s = summary.schemas[ch.schema_id]
            out["channels"][ch.topic] = [s.name, s.encoding, ch.message_encoding]
            if s.encoding == "protobuf":
                # a FileDescriptorSet naming gta.proto and the message's type
                short = s.name.split(".")[-1].encode()
                assert b"gta.proto" in s.data and short in s.data, s.name
            elif s.encoding == "ros2msg":
                text = s.data.decode()
                assert text.strip(), s.name
        for m in reader.iter_metadata():
            out["metadata"][m.name] = dict(m.metadata)
        for schema, channel, message in reader.iter_messages():
            t = channel.topic
            out["counts"][t] = out["counts"].get(t, 0) + 1
            if schema.name == "sensor_msgs/msg/Image" and t not in out["images"]:
                stamp, frame_id, w, h, enc, px = image(message.data)
                if enc == "rgb8":
                    first = list(px[:3])
                elif enc == "16UC1":
                    first = [struct.unpack_from("<H", px, 2 * (w * (h // 2) + w // 2))[0]]
                else:
                    first = [struct.unpack_from("<f", px, 4 * (w * (h // 2) + w // 2))[0]]
                out["images"][t] = {
                    "stamp": stamp,
                    "frame_id": frame_id,
                    "width": w,
                    "height": h,
                    "encoding": enc,
                    "sample": first,
                    "log_time": message.log_time,
                }
            if schema.name == "sensor_msgs/msg/PointCloud2" and out["pointcloud"] is None:
                c = Cdr(message.data)
                c.header()
                height, width = c.u32(), c.u32()
                fields = []
                for _ in range(c.u32()):
                    name = c.string()
                    offset = c.u32()
                    datatype = c.u8()
                    count = c.u32()
                    fields.append([name, offset, datatype, count])
                c.u8()  # is_bigendian
                point_step, row_step = c.u32(), c.u32()
                data = c.octets()
                assert len(data) == row_step * height == point_step * width * height
                x, y, z = struct.unpack_from("<fff", data, 0) if data else (0, 0, 0)
                out["pointcloud"] = {"points": width * height, "fields": fields, "first": [x, y, z]}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
