#!/usr/bin/env python3
"""Write MCAP logs out in the DMD reference's training layout, one trajectory folder per log.

Usage:
    python tools/mcap_to_reference.py LOG.mcap [LOG.mcap ...] --out DIR
        [--max-gap-secs 0.1] [--height H] [--jpeg-quality 95] [--intrinsics FX,FY,CX,CY]
        [--image-topic /camera/image] [--pose-topic /camera/pose]
        [--calibration-topic /camera/calibration] [--gripper-topic /gripper]

The opposite direction of `dmdflow import reference`. For each log `NAME.mcap` it writes
`DIR/NAME/`:

    images/%05d.jpg          the log's images (JPEG bytes as recorded; see below)
    raw_labels.json          {"00012.jpg": 4x4 world_from_camera, row by row}, as the
                             reference's SlamDataset reads it (schemas/conventions.md,
                             "The reference's training layout")
    gripper_state.json       {"00012.jpg": 0|1|-1|-2}, only where the log has a gripper topic
    camera_trajectory.csv    the same poses in the ORB-SLAM3/UMI columns, which is what
                             `dmdflow import reference` reads back today
    layout.json              ours: the source log, the topics, the intrinsics at the written
                             size (pixel centres at integers, as OpenCV and the log's
                             calibration put them), the focal length to give the reference's
                             trainer, and how every frame got its pose

Poses are matched to images as dmdflow's `pose-join` does: the pose at the image's stamp, or
interpolated between the two poses bracketing it (linear in translation, shortest-arc slerp
in rotation) when those are at most `--max-gap-secs` apart. An image without such a pair of
poses is an error naming the log, the topic and the frame: the reference's trainer needs a
pose for every image, and a frame left out silently would shift every pair it draws.

Images are named by their frame number as dmdflow counts frames (the frame clock of
schemas/conventions.md, "Frame numbers and horizons"): a frame lost before the log was written
leaves a gap in the names, so a log imported from a reference layout comes back with its
original numbers. JPEG images are written byte for byte; PNG and raw images (rgb8, bgr8,
rgba8, mono8) are encoded as JPEG at `--jpeg-quality`, and layout.json counts them.
`--height H` resizes every image to H rows (bicubic, width in proportion) and re-encodes it,
with the intrinsics scaled to match: the reference's SlamDataset reads 360-row images only
(give `--height 360` for logs of another height; see the schema).

Reads with the official `mcap` Python reader; messages in Foxglove protobuf or Foxglove JSON
(the encodings in schemas/), the gripper topic as dmdflow writes it (`dmdflow.GripperState`,
JSON). Each log's folder is written as `NAME.partial/` and renamed when complete, replacing an
earlier export of that log only then.

Exit codes: 0 every log written; 1 a log could not be written (each is named with the
reason; the others are still written); 2 usage error.
"""

import argparse
import base64
import bisect
import io
import json
import math
import os
import shutil
import sys

EXIT_FAILED = 1
EXIT_USAGE = 2
# The reference names images %05d and sorts the names as strings: past 99999 a six-digit
# name would sort before a five-digit one.
MAX_FRAME = 99999
# The reference's SlamDataset pairs every frame it draws with one 15 to 59 list positions away:
# below 30 images some frames have none.
MIN_PAIR_FRAMES = 30


def fail(message):
    print(f"mcap_to_reference: {message}", file=sys.stderr)
    sys.exit(EXIT_USAGE)


try:
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory
    from PIL import Image
except ImportError as e:
    fail(f"{e.name} is missing: `.venv/bin/pip install -r tests/requirements.txt` "
         "(the official mcap reader, its protobuf support and Pillow)")


class ExportError(Exception):
    """A log that cannot be written; the message names the log, topic and frame."""


# --------------------------------------------------------------------------------------
# Poses: 4x4 row-major lists, quaternions (x, y, z, w)
# --------------------------------------------------------------------------------------
def normalised(q):
    n = math.sqrt(sum(v * v for v in q))
    if not (math.isfinite(n) and n > 1e-9):
        return None
    return [v / n for v in q]


def slerp(a, b, s):
    """Shortest-arc spherical interpolation of unit quaternions (x, y, z, w)."""
    dot = sum(x * y for x, y in zip(a, b))
    if dot < 0.0:
        b = [-v for v in b]
        dot = -dot
    if dot >= 1.0:
        return list(a)
    angle = math.acos(dot)
    sin = math.sin(angle)
    if sin < 1e-12:  # the same rotation to the last bits: either end
        return list(a) if s < 0.5 else list(b)
    wa = math.sin((1.0 - s) * angle) / sin
    wb = math.sin(s * angle) / sin
    return [wa * x + wb * y for x, y in zip(a, b)]


def matrix(t, q):
    """world_from_camera as 4 rows of 4 from a translation and a unit quaternion (x, y, z, w)."""
    x, y, z, w = q
    return [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w), t[0]],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w), t[1]],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y), t[2]],
        [0.0, 0.0, 0.0, 1.0],
    ]


class PoseTable:
    """Poses in stamp order, looked up as `pose-join` looks them up."""

    def __init__(self, log, topic, max_gap_nanos):
        self.log, self.topic, self.max_gap = log, topic, max_gap_nanos
        self.stamps, self.poses = [], []

    def add(self, stamp, t, q):
        if self.stamps and stamp < self.stamps[-1]:
            raise ExportError(f"{self.log}: topic {self.topic}: pose at {stamp} ns comes after one at "
                              f"{self.stamps[-1]} ns: poses must come in time order (as pose-join requires)")
        self.stamps.append(stamp)
        self.poses.append((t, q))

    def at(self, stamp):
        """(translation, quaternion, how) or (None, None, why not)."""
        after = bisect.bisect_left(self.stamps, stamp)
        if after < len(self.stamps) and self.stamps[after] == stamp:
            t, q = self.poses[after]
            return t, q, "exact"
        if after == 0:
            return None, None, "before the first pose" if self.stamps else "the log has no poses"
        if after == len(self.stamps):
            return None, None, f"after the last pose at {self.stamps[-1]} ns"
        t0, t1 = self.stamps[after - 1], self.stamps[after]
        if t1 - t0 > self.max_gap:
            return None, None, (f"the poses bracketing it, at {t0} and {t1} ns, are {(t1 - t0) // 1_000_000} ms "
                                f"apart (more than --max-gap-secs)")
        s = (stamp - t0) / (t1 - t0)
        (pa, qa), (pb, qb) = self.poses[after - 1], self.poses[after]
        t = [a + (b - a) * s for a, b in zip(pa, pb)]
        return t, slerp(qa, qb, s), "interpolated"


def frame_numbers(stamps):
    """dmdflow's frame clock: the lower median step is one frame; each next frame is
    max(1, round(dt / period)) numbers after the one before."""
    steps = sorted(b - a for a, b in zip(stamps, stamps[1:]) if b > a)
    period = steps[(len(steps) - 1) // 2] if steps else 0
    numbers = []
    for i, stamp in enumerate(stamps):
        if i == 0:
            numbers.append(0)
            continue
        # Rust's f64::round rounds half away from zero (Python's round() to even); a stamp
        # before the last one counts as the next frame, as the saturating difference there.
        ratio = max(0, stamp - stamps[i - 1]) / period if period > 0 else 1.0
        numbers.append(numbers[-1] + max(1, math.floor(ratio + 0.5)))
    return numbers, period


# --------------------------------------------------------------------------------------
# Messages: Foxglove protobuf (decoded by mcap_protobuf) or Foxglove JSON (dicts)
# --------------------------------------------------------------------------------------
def field(msg, *path):
    for name in path:
        msg = msg[name] if isinstance(msg, dict) else getattr(msg, name)
    return msg


def stamp_of(msg, log_time):
    """The message's own stamp where it has one, else its log time (as mcap-source)."""
    ts = field(msg, "timestamp")
    if isinstance(ts, dict):
        nanos = int(ts.get("sec", 0)) * 1_000_000_000 + int(ts.get("nsec", 0))
    else:
        nanos = int(ts.seconds) * 1_000_000_000 + int(ts.nanos)
    return nanos if nanos > 0 else log_time


def data_of(msg):
    data = field(msg, "data")
    return base64.b64decode(data + "=" * (-len(data) % 4)) if isinstance(data, str) else bytes(data)


SUPPORTED = {
    "image": ("foxglove.CompressedImage", "foxglove.RawImage"),
    "pose": ("foxglove.PoseInFrame", "foxglove.PosesInFrame"),
    "calibration": ("foxglove.CameraCalibration",),
}


class Decoders:
    def __init__(self):
        self.factory = DecoderFactory()
        self.cache = {}

    def decode(self, schema, channel, data):
        enc = channel.message_encoding
        if enc == "json":
            return json.loads(data)
        if enc == "protobuf":
            key = channel.id
            if key not in self.cache:
                self.cache[key] = self.factory.decoder_for(enc, schema)
            return self.cache[key](data)
        raise ExportError(f"topic {channel.topic}: message encoding `{enc}` is not supported here "
                          "(Foxglove protobuf or JSON; convert a ROS 2 log with graphs/convert.toml first)")


def rgb_image(msg, schema_name, log, topic, frame):
    """(PIL RGB image, recorded JPEG bytes or None)."""
    if schema_name == "foxglove.CompressedImage":
        fmt = str(field(msg, "format")).lower()
        data = data_of(msg)
        if fmt in ("jpeg", "jpg"):
            return None, data
        if fmt != "png":
            raise ExportError(f"{log}: topic {topic}: frame {frame}: image format `{fmt}` is neither jpeg nor png")
        return Image.open(io.BytesIO(data)).convert("RGB"), None
    width, height = int(field(msg, "width")), int(field(msg, "height"))
    encoding, step = str(field(msg, "encoding")), int(field(msg, "step"))
    modes = {"rgb8": ("RGB", 3), "bgr8": ("RGB", 3), "rgba8": ("RGBA", 4), "mono8": ("L", 1), "8UC1": ("L", 1)}
    if encoding not in modes:
        raise ExportError(f"{log}: topic {topic}: frame {frame}: raw encoding `{encoding}` is not one of "
                          "rgb8, bgr8, rgba8, mono8")
    mode, channels = modes[encoding]
    data = data_of(msg)
    row = width * channels
    step = step or row
    if width == 0 or height == 0 or step < row or len(data) < step * height:
        raise ExportError(f"{log}: topic {topic}: frame {frame}: {width}x{height} {encoding} needs rows of {row} "
                          f"bytes, found step {step} and {len(data)} bytes")
    packed = b"".join(data[r * step:r * step + row] for r in range(height))
    image = Image.frombytes(mode, (width, height), packed)
    if encoding == "bgr8":
        b, g, r = image.split()
        image = Image.merge("RGB", (r, g, b))
    return image.convert("RGB"), None


# --------------------------------------------------------------------------------------
# One log
# --------------------------------------------------------------------------------------
def read_log(path, args):
    log = path  # messages name the log as it was given
    topics = {"image": args.image_topic, "pose": args.pose_topic, "calibration": args.calibration_topic}
    decoders = Decoders()
    images, calibration, gripper = [], None, None
    poses = PoseTable(log, args.pose_topic, int(args.max_gap_secs * 1e9))
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        channels = {c.topic: c for c in summary.channels.values()} if summary else {}
        schemas = summary.schemas if summary else {}
        for kind, topic in topics.items():
            if kind == "calibration" and args.intrinsics is not None:
                continue
            if topic not in channels:
                raise ExportError(f"{log}: no topic {topic} (the {kind} topic; the log has "
                                  f"{', '.join(sorted(channels)) or 'no topics'})")
            name = schemas[channels[topic].schema_id].name if channels[topic].schema_id in schemas else "?"
            if name not in SUPPORTED[kind]:
                raise ExportError(f"{log}: topic {topic}: schema `{name}` is not a {kind} message "
                                  f"({' or '.join(SUPPORTED[kind])})")
        gripper_topic = args.gripper_topic or "/gripper"
        if gripper_topic in channels:
            gripper = {}
        elif args.gripper_topic:
            raise ExportError(f"{log}: no topic {gripper_topic} (the gripper topic given with --gripper-topic)")
        wanted = [t for k, t in topics.items() if not (k == "calibration" and args.intrinsics is not None)]
        if gripper is not None:
            wanted.append(gripper_topic)
        for schema, channel, message in reader.iter_messages(topics=wanted, log_time_order=True):
            topic = channel.topic
            if topic == gripper_topic:
                try:
                    m = json.loads(message.data)
                    state = int(m["state"])
                    if state not in (0, 1, -1, -2):
                        raise ValueError(f"state {state} is not 0, 1, -1 or -2")
                    gripper[int(m["stamp_nanos"])] = state
                except (ValueError, KeyError, TypeError) as e:
                    raise ExportError(f"{log}: topic {topic}: message at log time {message.log_time} ns is not a "
                                      f"dmdflow.GripperState: {e}")
                continue
            msg = decoders.decode(schema, channel, message.data)
            if topic == args.image_topic:
                images.append((stamp_of(msg, message.log_time), schema.name, msg))
            elif topic == args.pose_topic:
                stamp = stamp_of(msg, message.log_time)
                if schema.name == "foxglove.PoseInFrame":
                    entries = [(stamp, field(msg, "pose"))]
                else:  # PosesInFrame: one header, many poses
                    entries = [(stamp, p) for p in field(msg, "poses")]
                for stamp, pose in entries:
                    t = [float(field(pose, "position", a)) for a in "xyz"]
                    q = normalised([float(field(pose, "orientation", a)) for a in "xyzw"])
                    if q is None or not all(math.isfinite(v) for v in t):
                        raise ExportError(f"{log}: topic {topic}: pose at {stamp} ns is not finite or its "
                                          "quaternion is zero")
                    poses.add(stamp, t, q)
            elif topic == args.calibration_topic and calibration is None:
                k = [float(v) for v in field(msg, "K")]
                if len(k) != 9 or not (k[0] > 0 and k[4] > 0):
                    raise ExportError(f"{log}: topic {topic}: calibration K {k} has no positive fx, fy")
                calibration = {"fx": k[0], "fy": k[4], "cx": k[2], "cy": k[5],
                               "width": int(field(msg, "width")), "height": int(field(msg, "height"))}
    if not images:
        raise ExportError(f"{log}: topic {args.image_topic} has no messages")
    if args.intrinsics is not None:
        fx, fy, cx, cy = args.intrinsics
        calibration = {"fx": fx, "fy": fy, "cx": cx, "cy": cy, "width": None, "height": None}
    elif calibration is None:
        raise ExportError(f"{log}: topic {args.calibration_topic} has no messages (give --intrinsics)")
    return log, images, poses, calibration, gripper, gripper_topic


def scaled_centre(c, scale):
    """A principal point, pixel centres at integers as the log's calibration and --intrinsics
    give it (OpenCV, ROS, Foxglove), of an image resized by `scale`: the resize scales
    distances from the image's top-left corner, which lies half a pixel before pixel 0's
    centre, so `c * scale` alone would move the principal point by (scale - 1) / 2 pixels."""
    return (c + 0.5) * scale - 0.5


def export_log(path, args):
    log, images, poses, calibration, gripper, gripper_topic = read_log(path, args)
    name = os.path.splitext(os.path.basename(path))[0]
    numbers, period = frame_numbers([s for s, _, _ in images])
    if numbers[-1] > MAX_FRAME:
        raise ExportError(f"{log}: topic {args.image_topic}: frame {numbers[-1]} needs more than five digits; the "
                          f"reference names images %05d and sorts them as text (at most {MAX_FRAME})")
    out = os.path.join(args.out, name)
    staging = out + ".partial"
    shutil.rmtree(staging, ignore_errors=True)
    os.makedirs(os.path.join(staging, "images"))
    labels, states, rows, frames = {}, {}, [], []
    encoded = 0
    size = None
    intrinsics = dict(calibration)
    try:
        for sequence, ((stamp, schema_name, msg), number) in enumerate(zip(images, numbers)):
            image_name = f"{number:05d}.jpg"
            where = f"{log}: topic {args.image_topic}: frame {number} (image {sequence}, stamp {stamp} ns)"
            t, q, how = poses.at(stamp)
            if t is None:
                raise ExportError(f"{where}: no pose on {args.pose_topic}: {how}")
            picture, jpeg = rgb_image(msg, schema_name, log, args.image_topic, number)
            if args.height is not None:
                if picture is None:
                    picture = Image.open(io.BytesIO(jpeg)).convert("RGB")
                if picture.height != args.height:
                    width = round(picture.width * args.height / picture.height)
                    scale_x, scale_y = width / picture.width, args.height / picture.height
                    if size is None:
                        intrinsics.update(fx=calibration["fx"] * scale_x, cx=scaled_centre(calibration["cx"], scale_x),
                                          fy=calibration["fy"] * scale_y, cy=scaled_centre(calibration["cy"], scale_y))
                    picture = picture.resize((width, args.height), Image.BICUBIC)
                    jpeg = None
            if jpeg is None:
                buffer = io.BytesIO()
                picture.save(buffer, format="JPEG", quality=args.jpeg_quality)
                jpeg = buffer.getvalue()
                encoded += 1
            if picture is None:
                with Image.open(io.BytesIO(jpeg)) as probe:
                    dims = probe.size
            else:
                dims = picture.size
            if size is None:
                size = dims
            elif dims != size:
                raise ExportError(f"{where}: {dims[0]}x{dims[1]}, but the log's first image is {size[0]}x{size[1]}")
            with open(os.path.join(staging, "images", image_name), "wb") as fh:
                fh.write(jpeg)
            labels[image_name] = matrix(t, q)
            if gripper is not None:
                if stamp not in gripper:
                    raise ExportError(f"{where}: no gripper state on {gripper_topic} for this stamp (the reference "
                                      "needs one for every image once the log has the topic)")
                states[image_name] = gripper[stamp]
            rows.append(f"{number},{repr(stamp / 1e9)},2,false,false,{t[0]!r},{t[1]!r},{t[2]!r},"
                        f"{q[0]!r},{q[1]!r},{q[2]!r},{q[3]!r}")
            frames.append({"image": image_name, "sequence": sequence, "stamp_nanos": stamp, "pose": how})

        with open(os.path.join(staging, "raw_labels.json"), "w") as fh:
            # One image per entry, its matrix row by row on one line (as the reference's README
            # shows the file); floats in their shortest exact form.
            entries = [f'    {json.dumps(k)}: {json.dumps(labels[k])}' for k in sorted(labels)]
            fh.write("{\n" + ",\n".join(entries) + "\n}\n")
        if gripper is not None:
            with open(os.path.join(staging, "gripper_state.json"), "w") as fh:
                json.dump(states, fh, indent=1, sort_keys=True)
                fh.write("\n")
        with open(os.path.join(staging, "camera_trajectory.csv"), "w") as fh:
            fh.write("frame_idx,timestamp,state,is_lost,is_keyframe,x,y,z,q_x,q_y,q_z,q_w\n")
            fh.write("\n".join(rows) + "\n")
        width, height = size
        if intrinsics.get("width") not in (None, width) and args.height is None:
            print(f"mcap_to_reference: warning: {log}: calibration is for {intrinsics['width']}x{intrinsics['height']}, "
                  f"images are {width}x{height}", file=sys.stderr)
        intrinsics.update(width=width, height=height)
        warnings = []
        if height != 360:
            warnings.append(f"images are {height} rows high: the reference's SlamDataset reads 360-row images only "
                            "(export with --height 360)")
        if len(images) < MIN_PAIR_FRAMES:
            warnings.append(f"{len(images)} images: the reference's SlamDataset pairs frames 15 to 59 apart and "
                            f"needs at least {MIN_PAIR_FRAMES}")
        if abs(intrinsics["fx"] - intrinsics["fy"]) > 1e-6 * intrinsics["fy"]:
            warnings.append("fx != fy: the reference uses fy alone (square pixels)")
        record = {
            "generator": "tools/mcap_to_reference.py",
            "source": os.path.abspath(path),
            "topics": {"image": args.image_topic, "pose": args.pose_topic,
                       "calibration": None if args.intrinsics else args.calibration_topic,
                       "gripper": gripper_topic if gripper is not None else None},
            "max_gap_secs": args.max_gap_secs,
            "frame_period_secs": period / 1e9,
            "images": {"count": len(frames), "width": width, "height": height,
                       "as_recorded": len(frames) - encoded, "encoded_jpeg": encoded,
                       "jpeg_quality": args.jpeg_quality if encoded else None},
            "intrinsics": intrinsics,
            # What the reference's trainer takes per data folder: the focal length in pixels
            # of these images (it divides by the image height for focal_y).
            "focal_length": intrinsics["fy"],
            "focal_y": intrinsics["fy"] / height,
            "pose_units": "as the log's poses (metres for dmdflow's recorder and ORB-SLAM3/UMI logs)",
            "poses": {"exact": sum(f["pose"] == "exact" for f in frames),
                      "interpolated": sum(f["pose"] == "interpolated" for f in frames)},
            "gripper_states": gripper is not None,
            "warnings": warnings,
            "frames": frames,
        }
        with open(os.path.join(staging, "layout.json"), "w") as fh:
            json.dump(record, fh, indent=1)
            fh.write("\n")
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    if os.path.isdir(out):
        shutil.rmtree(out)
    os.rename(staging, out)
    return out, record


def intrinsics_arg(text):
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != 4 or not (values[0] > 0 and values[1] > 0):
        raise argparse.ArgumentTypeError("expected FX,FY,CX,CY in pixels (fx, fy > 0)")
    return values


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("logs", nargs="+", help="MCAP logs")
    parser.add_argument("--out", required=True, help="the folder the trajectory folders go to")
    parser.add_argument("--max-gap-secs", type=float, default=0.1,
                        help="largest time between the two poses bracketing an image (pose-join's default 0.1)")
    parser.add_argument("--height", type=int, help="resize every image to this many rows (the reference reads 360)")
    parser.add_argument("--jpeg-quality", type=int, default=95, help="for images that must be encoded")
    parser.add_argument("--intrinsics", type=intrinsics_arg, metavar="FX,FY,CX,CY",
                        help="pinhole intrinsics of the recorded images, where the log has no calibration topic")
    parser.add_argument("--image-topic", default="/camera/image")
    parser.add_argument("--pose-topic", default="/camera/pose")
    parser.add_argument("--calibration-topic", default="/camera/calibration")
    parser.add_argument("--gripper-topic", default=None,
                        help="gripper states (dmdflow.GripperState); default /gripper where the log has it")
    parser.add_argument("-q", "--quiet", action="store_true")
    args = parser.parse_args()
    if not (math.isfinite(args.max_gap_secs) and args.max_gap_secs > 0):
        fail("--max-gap-secs must be a finite number > 0")
    if args.height is not None and args.height < 1:
        fail("--height must be at least 1")
    if not 1 <= args.jpeg_quality <= 100:
        fail("--jpeg-quality must be in 1..100")
    names = {}
    for path in args.logs:
        if not os.path.isfile(path):
            fail(f"no such log: {path}")
        name = os.path.splitext(os.path.basename(path))[0]
        if name in names:
            fail(f"{path} and {names[name]} would both be written to {name}/: rename one")
        names[name] = path
    os.makedirs(args.out, exist_ok=True)
    failed = 0
    for path in args.logs:
        try:
            out, record = export_log(path, args)
        except ExportError as e:
            print(f"mcap_to_reference: {e}", file=sys.stderr)
            failed += 1
            continue
        if not args.quiet:
            images, poses = record["images"], record["poses"]
            print(f"{path} -> {out}: {images['count']} images {images['width']}x{images['height']} "
                  f"({images['as_recorded']} as recorded, {images['encoded_jpeg']} encoded), poses "
                  f"{poses['exact']} exact + {poses['interpolated']} interpolated, gripper states "
                  f"{'yes' if record['gripper_states'] else 'none'}, focal length {record['focal_length']:.6g} px")
        for w in record["warnings"]:
            print(f"mcap_to_reference: warning: {path}: {w}", file=sys.stderr)
    return EXIT_FAILED if failed else 0


if __name__ == "__main__":
    sys.exit(main())
