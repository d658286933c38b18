"""Writes small RGB-D MCAP logs with known depth, through the official writers, for
tests/it/mcap_depth.rs: mcap-ros2-support's ROS 2 writer (sensor_msgs/msg/Image 16UC1 and
32FC1, sensor_msgs/msg/CompressedImage with a 16-bit PNG, CameraInfo, PoseStamped),
mcap-protobuf-support's writer (foxglove.RawImage and foxglove.CompressedImage, their
descriptors built here from Foxglove's field numbers) and mcap's own writer for Foxglove JSON.

Usage: write_rgbd_logs.py OUT_DIR
       write_rgbd_logs.py --fixture fixtures/rgbd/realsense_box.mcap  (the example log
       graphs/augment-depth.toml reads: fixtures/README.md)

Every log has three colour frames 8x6 at 1.0, 1.1 and 1.2 s; depth 3 ms after frames 0
and 1 only (frame 2 has none); ROS logs have poses at 0.9 to 1.3 s and a colour CameraInfo.
The depth pattern is a ramp with a step edge, in millimetres:
    mm(i, j) = 300 + 10 i + 100 j for i < 4, and 2000 + j for i >= 4; mm(0, 0) = 0
(no reading). The test computes the same numbers; `layout.json` records what was written.
"""

import io
import json
import struct
import sys
from pathlib import Path

import numpy as np
from PIL import Image as PilImage

W, H = 8, 6
COLOUR_STAMPS = [1_000_000_000, 1_100_000_000, 1_200_000_000]
DEPTH_OFFSET = 3_000_000
DEPTH_FRAMES = 2
POSE_STAMPS = [900_000_000 + k * 100_000_000 for k in range(5)]
# OpenCV's numbers (pixel centres at integers), as CameraInfo carries them.
FX, FY, CX, CY = 10.0, 10.0, 3.5, 2.5

TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
SEP = "=" * 80 + "\n"


def with_deps(body, *deps):
    return body + "".join(SEP + d for d in deps)


IMAGE_DEF = with_deps(
    "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\n"
    "uint8 is_bigendian\nuint32 step\nuint8[] data\n",
    HEADER,
    TIME,
)
COMPRESSED_DEF = with_deps(
    "std_msgs/Header header\nstring format\nuint8[] data\n", HEADER, TIME
)
CAMERA_INFO_DEF = with_deps(
    "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\n"
    "float64[] d\nfloat64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\n"
    "uint32 binning_y\nsensor_msgs/RegionOfInterest roi\n",
    HEADER,
    TIME,
    "MSG: sensor_msgs/RegionOfInterest\nuint32 x_offset\nuint32 y_offset\nuint32 height\n"
    "uint32 width\nbool do_rectify\n",
)
POSE_DEF = with_deps(
    "std_msgs/Header header\ngeometry_msgs/Pose pose\n",
    HEADER,
    TIME,
    "MSG: geometry_msgs/Pose\ngeometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n",
    "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n",
    "MSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 w\n",
)

COLOUR_TOPIC = "/camera/camera/color/image_raw"
INFO_TOPIC = "/camera/camera/color/camera_info"
DEPTH_TOPIC = "/camera/camera/aligned_depth_to_color/image_raw"
DEPTH_INFO_TOPIC = "/camera/camera/depth/camera_info"
POSE_TOPIC = "/camera/pose"


def depth_mm(width=W, height=H):
    mm = np.zeros((height, width), dtype=np.uint16)
    for j in range(height):
        for i in range(width):
            mm[j, i] = 300 + 10 * i + 100 * j if i < width // 2 else 2000 + j
    mm[0, 0] = 0
    return mm


def header(stamp, frame_id):
    return {"stamp": {"sec": stamp // 10**9, "nanosec": stamp % 10**9}, "frame_id": frame_id}


def colour_bytes(k):
    return bytes((k * 40 + i) % 256 for i in range(W * H * 3))


def padded(rows, step):
    return b"".join(r + b"\0" * (step - len(r)) for r in rows)


def camera_info(stamp, width, height, fx, fy, cx, cy, frame_id):
    return {
        "header": header(stamp, frame_id),
        "height": height,
        "width": width,
        "distortion_model": "plumb_bob",
        "d": [0.0] * 5,
        "k": [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
        "r": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        "p": [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
        "binning_x": 0,
        "binning_y": 0,
        "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
    }


def png16(mm):
    out = io.BytesIO()
    PilImage.fromarray(mm.astype(np.uint16)).save(out, format="PNG")
    return out.getvalue()


def depth_message(kind, stamp):
    """The depth message of one kind: (schema key, message dict)."""
    mm = depth_mm()
    if kind == "16UC1":
        rows = [r.astype("<u2").tobytes() for r in mm]
        step = W * 2 + 4  # padded rows
        return "image", image_msg(stamp, "16UC1", False, step, padded(rows, step))
    if kind == "16UC1-be":
        rows = [r.astype(">u2").tobytes() for r in mm]
        return "image", image_msg(stamp, "16UC1", True, W * 2, b"".join(rows))
    if kind == "32FC1":
        metres = mm.astype(np.float32) / np.float32(1000.0)
        metres[0, 0] = np.nan
        metres[0, 1] = np.inf
        rows = [r.astype("<f4").tobytes() for r in metres]
        step = W * 4 + 8
        return "image", image_msg(stamp, "32FC1", False, step, padded(rows, step))
    if kind == "png":
        return "compressed", compressed_msg(stamp, "png", png16(mm))
    if kind == "compressedDepth":
        data = struct.pack("<iff", 0, 0.0, 0.0) + png16(mm)
        return "compressed", compressed_msg(stamp, "16UC1; compressedDepth png", data)
    raise ValueError(kind)


def image_msg(stamp, encoding, big_endian, step, data, frame_id="depth_optical"):
    return {
        "header": header(stamp, frame_id),
        "height": H,
        "width": W,
        "encoding": encoding,
        "is_bigendian": 1 if big_endian else 0,
        "step": step,
        "data": data,
    }


def compressed_msg(stamp, fmt, data):
    return {"header": header(stamp, "depth_optical"), "format": fmt, "data": data}


def write_ros2(path, depth_kind, registered=False):
    from mcap_ros2.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        schemas = {
            "image": w.register_msgdef("sensor_msgs/msg/Image", IMAGE_DEF),
            "compressed": w.register_msgdef("sensor_msgs/msg/CompressedImage", COMPRESSED_DEF),
            "info": w.register_msgdef("sensor_msgs/msg/CameraInfo", CAMERA_INFO_DEF),
            "pose": w.register_msgdef("geometry_msgs/msg/PoseStamped", POSE_DEF),
        }
        events = []
        for k, t in enumerate(POSE_STAMPS):
            pose = {
                "header": header(t, "world"),
                "pose": {
                    "position": {"x": 0.01 * k, "y": 0.0, "z": 0.0},
                    "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                },
            }
            events.append((t, 0, POSE_TOPIC, "pose", pose))
        first = COLOUR_STAMPS[0]
        info = camera_info(first, W, H, FX, FY, CX, CY, "color_optical")
        events.append((first, 1, INFO_TOPIC, "info", info))
        for k, t in enumerate(COLOUR_STAMPS):
            colour = image_msg(t, "rgb8", False, W * 3, colour_bytes(k), "color_optical")
            events.append((t, 2, COLOUR_TOPIC, "image", colour))
        for k in range(DEPTH_FRAMES):
            t = COLOUR_STAMPS[k] + DEPTH_OFFSET
            if registered:
                # A 4x3 depth camera of half the focal length at the colour camera.
                mm = depth_mm(4, 3)
                rows = [r.astype("<u2").tobytes() for r in mm]
                msg = image_msg(t, "16UC1", False, 8, b"".join(rows))
                msg["width"], msg["height"] = 4, 3
                events.append((t, 3, DEPTH_TOPIC, "image", msg))
            else:
                key, msg = depth_message(depth_kind, t)
                events.append((t, 3, DEPTH_TOPIC, key, msg))
        if registered:
            # Half the focal length, principal point placed so that depth pixel (i, j)'s
            # centre projects to the middle of colour pixel (2i + 1, 2j + 1).
            dinfo = camera_info(first, 4, 3, FX / 2, FY / 2, 1.25, 0.75, "depth_optical")
            events.append((first, 1, DEPTH_INFO_TOPIC, "info", dinfo))
        for t, _, topic, key, msg in sorted(events, key=lambda e: (e[0], e[1])):
            w.write_message(topic, schemas[key], msg, log_time=t, publish_time=t)
        w.finish()


def foxglove_classes():
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    from google.protobuf import timestamp_pb2  # noqa: F401  (registers its file in the pool)

    F = descriptor_pb2.FieldDescriptorProto
    pool = descriptor_pool.Default()

    def add(name, fields):
        fdp = descriptor_pb2.FileDescriptorProto(
            name=f"foxglove/{name}.proto",
            package="foxglove",
            syntax="proto3",
            dependency=["google/protobuf/timestamp.proto"],
        )
        m = fdp.message_type.add(name=name)
        for fname, number, ftype in fields:
            field = m.field.add(name=fname, number=number, label=F.LABEL_OPTIONAL)
            if ftype == "timestamp":
                field.type = F.TYPE_MESSAGE
                field.type_name = ".google.protobuf.Timestamp"
            else:
                field.type = ftype
        pool.Add(fdp)
        return message_factory.GetMessageClass(pool.FindMessageTypeByName(f"foxglove.{name}"))

    raw = add(
        "RawImage",
        [
            ("timestamp", 1, "timestamp"),
            ("frame_id", 7, F.TYPE_STRING),
            ("width", 2, F.TYPE_FIXED32),
            ("height", 3, F.TYPE_FIXED32),
            ("encoding", 4, F.TYPE_STRING),
            ("step", 5, F.TYPE_FIXED32),
            ("data", 6, F.TYPE_BYTES),
        ],
    )
    compressed = add(
        "CompressedImage",
        [
            ("timestamp", 1, "timestamp"),
            ("frame_id", 4, F.TYPE_STRING),
            ("data", 2, F.TYPE_BYTES),
            ("format", 3, F.TYPE_STRING),
        ],
    )
    return raw, compressed


def write_foxglove_proto(path):
    """Colour and 16UC1 depth as foxglove.RawImage, the same depth as a 16-bit PNG in a
    foxglove.CompressedImage; poses come from a TUM file beside it."""
    from mcap_protobuf.writer import Writer

    RawImage, CompressedImage = foxglove_classes()

    def stamp_of(msg, t):
        msg.timestamp.seconds, msg.timestamp.nanos = t // 10**9, t % 10**9

    with open(path, "wb") as f:
        w = Writer(f)
        for k, t in enumerate(COLOUR_STAMPS):
            colour = RawImage(frame_id="color", width=W, height=H, encoding="rgb8", step=W * 3)
            colour.data = colour_bytes(k)
            stamp_of(colour, t)
            w.write_message("/cam/color", colour, log_time=t, publish_time=t)
            if k < DEPTH_FRAMES:
                td = t + DEPTH_OFFSET
                mm = depth_mm()
                depth = RawImage(frame_id="depth", width=W, height=H, encoding="16UC1", step=W * 2)
                depth.data = mm.astype("<u2").tobytes()
                stamp_of(depth, td)
                w.write_message("/cam/depth_raw", depth, log_time=td, publish_time=td)
                png = CompressedImage(frame_id="depth", format="png", data=png16(mm))
                stamp_of(png, td)
                w.write_message("/cam/depth_png", png, log_time=td, publish_time=td)
        w.finish()


def write_foxglove_json(path):
    """Colour and 32FC1 depth as foxglove.RawImage in Foxglove's JSON encoding."""
    import base64

    from mcap.writer import Writer

    schema = json.dumps({"type": "object", "title": "foxglove.RawImage"}).encode()
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("foxglove.RawImage", "jsonschema", schema)
        colour_ch = w.register_channel("/cam/color", "json", sid)
        depth_ch = w.register_channel("/cam/depth", "json", sid)

        def msg(t, encoding, step, data):
            return json.dumps(
                {
                    "timestamp": {"sec": t // 10**9, "nsec": t % 10**9},
                    "frame_id": "cam",
                    "width": W,
                    "height": H,
                    "encoding": encoding,
                    "step": step,
                    "data": base64.b64encode(data).decode(),
                }
            ).encode()

        for k, t in enumerate(COLOUR_STAMPS):
            w.add_message(colour_ch, t, msg(t, "rgb8", W * 3, colour_bytes(k)), t)
            if k < DEPTH_FRAMES:
                td = t + DEPTH_OFFSET
                metres = depth_mm().astype(np.float32) / np.float32(1000.0)
                metres[0, 0] = np.nan
                w.add_message(depth_ch, td, msg(td, "32FC1", W * 4, metres.astype("<f4").tobytes()), td)
        w.finish()


def write_tum(path):
    lines = [f"{t / 1e9:.9f} {0.01 * k} 0 0 0 0 0 1" for k, t in enumerate(POSE_STAMPS)]
    Path(path).write_text("\n".join(lines) + "\n")


def write_fixture(path):
    """A RealSense-style RGB-D log for graphs/augment-depth.toml: 12 frames at 10 Hz of a
    32x24 wrist camera (fx = fy = 30, OpenCV centre 15.5, 11.5) over a textured table 0.4 m
    away with a box 0.1 m tall in view (depth 300 mm on it, 400 mm around, the last column no
    reading), moving 1.5 cm and turning 2 degrees per frame; depth aligned to colour, stamped
    as the colour frame."""
    import math

    from mcap_ros2.writer import Writer

    w_, h_ = 32, 24
    stamps = [1_000_000_000 + k * 100_000_000 for k in range(12)]
    mm = np.full((h_, w_), 400, dtype=np.uint16)
    mm[8:16, 10:20] = 300
    mm[:, w_ - 1] = 0
    rgb = np.zeros((h_, w_, 3), dtype=np.uint8)
    for j in range(h_):
        for i in range(w_):
            on_box = 8 <= j < 16 and 10 <= i < 20
            checker = ((i // 4) + (j // 4)) % 2
            rgb[j, i] = (200, 60, 40) if on_box else ((230, 230, 210) if checker else (60, 90, 120))
    with open(path, "wb") as f:
        w = Writer(f)
        image = w.register_msgdef("sensor_msgs/msg/Image", IMAGE_DEF)
        info = w.register_msgdef("sensor_msgs/msg/CameraInfo", CAMERA_INFO_DEF)
        pose = w.register_msgdef("geometry_msgs/msg/PoseStamped", POSE_DEF)
        for k, t in enumerate(stamps):
            if k == 0:
                msg = camera_info(t, w_, h_, 30.0, 30.0, 15.5, 11.5, "camera_color_optical_frame")
                w.write_message(INFO_TOPIC, info, msg, log_time=t, publish_time=t)
            half = math.radians(2.0 * k) / 2
            p = {
                "header": header(t, "world"),
                "pose": {
                    "position": {"x": 0.015 * k, "y": 0.0, "z": 0.0},
                    "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(half), "w": math.cos(half)},
                },
            }
            w.write_message(POSE_TOPIC, pose, p, log_time=t, publish_time=t)
            colour = {
                "header": header(t, "camera_color_optical_frame"),
                "height": h_,
                "width": w_,
                "encoding": "rgb8",
                "is_bigendian": 0,
                "step": w_ * 3,
                "data": rgb.tobytes(),
            }
            w.write_message(COLOUR_TOPIC, image, colour, log_time=t, publish_time=t)
            depth = dict(colour, encoding="16UC1", step=w_ * 2, data=mm.astype("<u2").tobytes())
            w.write_message(DEPTH_TOPIC, image, depth, log_time=t, publish_time=t)
        w.finish()


def main():
    if sys.argv[1] == "--fixture":
        write_fixture(Path(sys.argv[2]))
        return
    out = Path(sys.argv[1])
    out.mkdir(parents=True, exist_ok=True)
    for name, kind in [
        ("ros2_16uc1", "16UC1"),
        ("ros2_16uc1_be", "16UC1-be"),
        ("ros2_32fc1", "32FC1"),
        ("ros2_png16", "png"),
        ("ros2_compressed_depth", "compressedDepth"),
    ]:
        write_ros2(out / f"{name}.mcap", kind)
    write_ros2(out / "ros2_registered.mcap", None, registered=True)
    write_foxglove_proto(out / "foxglove_proto.mcap")
    write_foxglove_json(out / "foxglove_json.mcap")
    write_tum(out / "poses.tum")
    layout = {"width": W, "height": H, "colour_stamps": COLOUR_STAMPS, "depth_frames": DEPTH_FRAMES}
    (out / "layout.json").write_text(json.dumps(layout))


if __name__ == "__main__":
    main()
