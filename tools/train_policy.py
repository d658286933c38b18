#!/usr/bin/env python3
"""Train the paper's policy in PyTorch on dmdflow's datasets and export it into the policy
contract that `policy-infer` runs (schemas/models.md). dmdflow itself never imports this.

Usage:
    python tools/train_policy.py train DATA... --out DIR [--arch resnet18|convnet]
        [--weights RESNET18.pth] [--real-only] [--epochs N | --steps N] [--batch N]
        [--input-size PX] [--lr RATE] [--seed N] [--val-fraction F] [--augment-images]
        [--threads N] [--device auto|cpu|cuda] [--quiet]
    python tools/train_policy.py predict DIR (--inputs X.f32 | --rgb FRAMES.u8 --width W --height H)
        --count N [--dump-inputs X.f32]
    python tools/train_policy.py export-lerobot POLICY_DIR --dataset LEROBOT_DIR --out POLICY.onnx

`train` reads DATA as `dmdflow train` reads its shards (a `shard-write` folder, or a folder
of them: a bulk run's output), or as a LeRobotDataset v3.0 folder that `lerobot-write` wrote
(graphs/dmd-lerobot.toml's samples, graphs/to-lerobot.toml's demonstrations). It writes
DIR/policy.onnx (checked against ONNX Runtime before it is kept), DIR/report.json (shaped
like `dmdflow train`'s), DIR/loss.csv (and DIR/loss.png where matplotlib is installed; the
test venv has none) and DIR/checkpoint.pt (what `predict` loads).

`predict` runs a trained DIR's PyTorch network on inputs already prepared as the model's
metadata says (`--inputs`, float32 NCHW), or on raw RGB8 frames it prepares itself with this
tool's crop and torchvision's resize (`--rgb`), and prints the outputs as JSON.

`export-lerobot` writes a LeRobot ACT policy that reads one wrist image and nothing else
into the same contract (see `export_lerobot` for which policies qualify and why).

No weights are ever downloaded: `--arch resnet18` starts from random weights unless
`--weights` names torchvision's ImageNet ResNet-18 file (resnet18-f37072fd.pth) on disk.
"""

import argparse
import contextlib
import csv
import hashlib
import io
import json
import math
import os
import sys
import tarfile
import time

import numpy as np

EXIT_FAILURE = 1
EXIT_USAGE = 2
OPSET = 18

# src/models/policy.rs: the preprocessing record a policy model carries, and its only values.
PREPROCESS_KEY = "dmdflow.preprocess"
POLICY_KEY = "dmdflow.policy"
CROP_CENTRE_SQUARE = "centre-square"
RESIZE_BILINEAR = "bilinear"
IMAGENET_MEAN = [0.485, 0.456, 0.406]
IMAGENET_STD = [0.229, 0.224, 0.225]
# src/train/mod.rs PARITY_LIMIT: above this ONNX-versus-trainer difference the export is refused.
PARITY_LIMIT = 1e-3
PARITY_EXAMPLES = 8
# The contract's heads in order, with their widths (src/models/contract.rs POLICY).
HEAD_WIDTHS = {"translation": 3, "rotation": 3, "gripper": 1}
MIN_INPUT = 16  # src/models/contract.rs MIN_IMAGE_SIDE

U64 = (1 << 64) - 1


def fail(message, code=EXIT_FAILURE):
    print(f"train_policy: {message}", file=sys.stderr)
    sys.exit(code)


# --- The validation split, exactly as dmdflow train draws it ---------------------------------

def mix64(z):
    """src/rng.rs `mix64`, the SplitMix64 output mix, in u64 arithmetic."""
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & U64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & U64
    return z ^ (z >> 31)


def name_hash(name):
    """src/train/dataset.rs `name_hash`: FNV-1a 64 over the log name's UTF-8 bytes."""
    h = 0xCBF29CE484222325
    for b in name.encode("utf-8"):
        h = ((h ^ b) * 0x100000001B3) & U64
    return h


def source_group(log, frame):
    """The group a sample is split with (src/train/dataset.rs `example`): its source frame."""
    return mix64(name_hash(log) ^ mix64(frame & U64))


def is_validation(group, seed, val_fraction):
    """src/train/dataset.rs `load`: the frame is held out when its seeded hash falls under the
    fraction of 2^64; the draw depends only on the seed and the frame."""
    if not val_fraction > 0.0:
        return False
    # `(f.clamp(0, 1) * u64::MAX as f64) as u64`: u64::MAX rounds to 2^64 as a double, and the
    # cast truncates and saturates.
    threshold = min(int(min(max(val_fraction, 0.0), 1.0) * float(U64)), U64)
    return mix64(group ^ mix64(seed & U64)) < threshold


# --- Reading: dmdflow's WebDataset shards -----------------------------------------------------

class Example:
    __slots__ = ("key", "kind", "group", "pixels", "translation", "rotation", "gripper")

    def __init__(self, key, kind, group, pixels, translation, rotation, gripper):
        self.key, self.kind, self.group, self.pixels = key, kind, group, pixels
        self.translation, self.rotation, self.gripper = translation, rotation, gripper


def is_webdataset(path):
    manifest = os.path.join(path, "manifest.json")
    if not os.path.isfile(manifest):
        return False
    try:
        with open(manifest, encoding="utf-8") as f:
            return json.load(f).get("format") == "webdataset"
    except (OSError, ValueError):
        return False


def is_lerobot(path):
    info = os.path.join(path, "meta", "info.json")
    if not os.path.isfile(info):
        return False
    with open(info, encoding="utf-8") as f:
        return str(json.load(f).get("codebase_version", "")).startswith("v3")


def shard_folders(path):
    """src/train/dataset.rs `shard_folders`: the folder itself, else its shard subfolders in
    name order."""
    if is_webdataset(path):
        return [path]
    if not os.path.isdir(path):
        fail(f"{path}: no such folder")
    found = sorted(os.path.join(path, n) for n in os.listdir(path)
                   if os.path.isdir(os.path.join(path, n)) and is_webdataset(os.path.join(path, n)))
    if not found:
        fail(f"{path}: no shard folder here or in its subfolders (a folder with a manifest.json "
             "of format `webdataset`, written by shard-write), and not a LeRobot v3 dataset")
    return found


def sha256_bytes(data):
    return hashlib.sha256(data).hexdigest()


def open_shard_folder(folder):
    """A shard folder's manifest, its SHA-256, and an iterator over its samples."""
    with open(os.path.join(folder, "manifest.json"), "rb") as f:
        manifest_bytes = f.read()
    manifest = json.loads(manifest_bytes)
    return manifest, sha256_bytes(manifest_bytes), shard_samples(folder, manifest)


def shard_samples(folder, manifest):
    """Every sample of a shard folder as (shard, key, files) in manifest order, each shard
    checked against the manifest's size and SHA-256 first (src/augment/shard_read.rs
    `for_each_sample`). Consecutive entries are grouped as WebDataset groups them: the key is
    the base name up to its first dot."""
    for entry in manifest["shards"]:
        path = os.path.join(folder, entry["name"])
        with open(path, "rb") as f:
            data = f.read()
        if len(data) != entry["bytes"]:
            fail(f"{path}: its size is {len(data)}, the manifest says {entry['bytes']}")
        if sha256_bytes(data) != entry["sha256"]:
            fail(f"{path}: its SHA-256 differs from the manifest's: changed since it was written")
        key, files = None, {}
        with tarfile.open(fileobj=io.BytesIO(data), mode="r:") as tar:
            for member in tar:
                if not member.isreg():
                    continue
                base_start = member.name.rfind("/") + 1
                dot = member.name.find(".", base_start)
                if dot < 0:
                    continue
                k, ext = member.name[:dot], member.name[dot + 1:]
                if k != key and files:
                    yield path, key, files
                    files = {}
                key = k
                files[ext] = tar.extractfile(member).read()
        if files:
            yield path, key, files


def fill_invalid(rgb, valid):
    """src/train/dataset.rs `fill_invalid`: each pixel without a source takes the nearest valid
    pixel of its row (ties to the left one), and a row with none is a copy of the nearest row
    that has one (ties to the upper one), so no black border tells where the view moved."""
    h, w = valid.shape
    row_has = valid.any(axis=1)
    cols = np.arange(w)
    for y in np.nonzero(row_has)[0]:
        row = valid[y]
        if row.all():
            continue
        xs = np.nonzero(row)[0]
        # The nearest valid column: for each x, the valid columns left and right of it.
        right = np.searchsorted(xs, cols)
        left = np.clip(right - 1, 0, len(xs) - 1)
        right = np.clip(right, 0, len(xs) - 1)
        dl, dr = np.abs(cols - xs[left]), np.abs(xs[right] - cols)
        nearest = np.where(dr < dl, xs[right], xs[left])
        rgb[y, ~row] = rgb[y, nearest[~row]]
    filled = np.nonzero(row_has)[0]
    if len(filled) and len(filled) < h:
        for y in np.nonzero(~row_has)[0]:
            rgb[y] = rgb[filled[np.argmin(np.abs(filled - y))]]
    return rgb


def square_pixels(rgb, side):
    """src/models/policy.rs `Preprocess::square_pixels`: the largest centred square (origin
    rounded towards the top left, `frame::pixels::centred_origin`), resized to `side` with
    torchvision's antialiased bilinear filter (see schemas/models.md for how close that is to
    `frame::pixels::resize_rgb8`). Returns a uint8 tensor [3, side, side]."""
    import torch
    from torchvision.transforms.v2 import functional as tvf
    h, w, _ = rgb.shape
    s = min(w, h)
    x0, y0 = (w - s) // 2, (h - s) // 2
    square = torch.from_numpy(np.ascontiguousarray(rgb[y0:y0 + s, x0:x0 + s])).permute(2, 0, 1)
    if s == side:
        return square.contiguous()
    return tvf.resize(square, [side, side], interpolation=tvf.InterpolationMode.BILINEAR,
                      antialias=True).contiguous()


def decode_rgb(data):
    from PIL import Image
    with Image.open(io.BytesIO(data)) as im:
        return np.array(im.convert("RGB"))


def finite(values):
    return all(math.isfinite(v) for v in values)


def read_shards(path, side, real_only, seen, folders):
    """The examples of every shard folder under `path` (src/train/dataset.rs `load`/`example`)."""
    examples, left_out, units = [], 0, set()
    for folder in shard_folders(path):
        manifest, manifest_sha256, samples = open_shard_folder(folder)
        for shard, key, files in samples:
            if key in seen:
                fail(f"sample key `{key}` appears in {seen[key]} and in {shard}: a folder was given "
                     "twice, or two runs share a log name")
            seen[key] = shard
            if "json" not in files:
                fail(f"{shard}: sample `{key}`: no .json record")
            record = json.loads(files["json"])
            if real_only and record["kind"] == "synthesized":
                left_out += 1
                continue
            view = files.get("jpg", files.get("png"))
            if view is None:
                fail(f"{shard}: sample `{key}`: no .jpg or .png view")
            label = record["label"]
            t, r, g = label["translation"], label.get("rotation"), label.get("gripper")
            if not finite(t) or (r is not None and not finite(r)) or (g is not None and not finite([g])):
                fail(f"{shard}: sample `{key}`: its label has a non-finite value")
            rgb = decode_rgb(view)
            if "mask.png" in files:
                mask = decode_rgb(files["mask.png"])[..., 0]
                if mask.shape != rgb.shape[:2]:
                    fail(f"{shard}: sample `{key}`: its mask is {mask.shape[1]}x{mask.shape[0]}, "
                         f"its view {rgb.shape[1]}x{rgb.shape[0]}")
                rgb = fill_invalid(rgb, mask > 127)
            units.add(label.get("translation_units") or "unknown")
            examples.append(Example(key, record["kind"], source_group(record["log"], record["frame"]),
                                    square_pixels(rgb, side), t, r, g))
        folders.append({"path": folder, "samples": manifest["samples"], "manifest_sha256": manifest_sha256})
    return examples, left_out, units


# --- Reading: LeRobot datasets written by lerobot-write ---------------------------------------

def episode_logs(made_by):
    """Each episode's source log, from meta/dmdflow.json (a merge lists its inputs in order)."""
    if "merged" in made_by:
        return [log for m in made_by["merged"] for log in episode_logs(m["made_by"])]
    return [e["log"] for e in made_by.get("episodes", [])]


def video_frames(path):
    """Every frame of one episode's video, in order, as RGB8 arrays (PyAV)."""
    import av
    with av.open(path) as container:
        return [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]


def read_lerobot(path, side, real_only, camera, seen, folders):
    """A LeRobotDataset v3.0 as training examples: the camera's image, `action` split by its
    names into translation (dx dy dz), rotation (rx ry rz) and gripper, real or synthesized by
    `dmd.synthesized` (demonstrations are all real), and the source frame for the split from
    `dmd.source_frame` (samples) or `frame_index` (demonstrations), its log from
    meta/dmdflow.json."""
    import pyarrow.parquet as pq
    with open(os.path.join(path, "meta", "info.json"), encoding="utf-8") as f:
        info = json.load(f)
    features = info["features"]
    cameras = sorted(k for k, v in features.items() if v["dtype"] in ("image", "video"))
    if camera is not None:
        cameras = [c for c in cameras if c in (camera, f"observation.images.{camera}")]
    if len(cameras) != 1:
        fail(f"{path}: image features {cameras}: name one with --camera")
    image_key = cameras[0]
    names = features["action"].get("names") or []
    if names[:3] != ["dx", "dy", "dz"]:
        fail(f"{path}: `action` is named {names}; a policy needs dx, dy, dz first "
             "(a dataset lerobot-write wrote)")
    rot = names[3:6] == ["rx", "ry", "rz"]
    grip = names.index("gripper") if "gripper" in names else None
    made_by, logs, units = {}, [], "unknown"
    own = os.path.join(path, "meta", "dmdflow.json")
    if os.path.isfile(own):
        with open(own, encoding="utf-8") as f:
            made_by = json.load(f).get("made_by", {})
        logs = episode_logs(made_by)
        inner = made_by.get("merged", [{}])[0].get("made_by", made_by) if "merged" in made_by else made_by
        # Samples name their labels' units; demonstrations' actions are metres.
        units = inner.get("label_units") or ("metric" if inner.get("input") == "posed" else "unknown")
    files = sorted(os.path.join(dp, n) for dp, _, ns in os.walk(os.path.join(path, "data"))
                   for n in ns if n.endswith(".parquet"))
    videos = {}
    episodes = None
    if features[image_key]["dtype"] == "video":
        meta = os.path.join(path, "meta", "episodes")
        episodes = {e["episode_index"]: e
                    for dp, _, ns in sorted(os.walk(meta)) for n in sorted(ns) if n.endswith(".parquet")
                    for e in pq.read_table(os.path.join(dp, n)).to_pylist()}
    examples, left_out = [], 0
    for file in files:
        table = pq.read_table(file).to_pylist()
        for row in table:
            episode = int(row["episode_index"])
            log = logs[episode] if episode < len(logs) else f"episode-{episode:06d}"
            synthesized = bool(row.get("dmd.synthesized", 0))
            frame = int(row["dmd.source_frame"]) if "dmd.source_frame" in row else int(row["frame_index"])
            if "dmd.sample_index" in row:
                key = f"{log}-{frame:06d}-" + (f"s{int(row['dmd.sample_index'])}" if synthesized else "real")
            else:
                key = f"{log}-{frame:06d}"
            if key in seen:
                fail(f"sample key `{key}` appears twice ({seen[key]} and {path})")
            seen[key] = path
            if real_only and synthesized:
                left_out += 1
                continue
            if features[image_key]["dtype"] == "image":
                rgb = decode_rgb(row[image_key]["bytes"])
            else:
                e = episodes[episode]
                video = os.path.join(path, info["video_path"].format(
                    video_key=image_key, chunk_index=e[f"videos/{image_key}/chunk_index"],
                    file_index=e[f"videos/{image_key}/file_index"]))
                if video not in videos:
                    videos = {video: video_frames(video)}
                at = round((e[f"videos/{image_key}/from_timestamp"] + row["timestamp"]) * info["fps"])
                rgb = videos[video][at]
            a = [float(v) for v in row["action"]]
            if not finite(a):
                fail(f"{file}: frame {row['index']}: its action has a non-finite value")
            examples.append(Example(key, "synthesized" if synthesized else "real", source_group(log, frame),
                                    square_pixels(rgb, side), a[0:3], a[3:6] if rot else None,
                                    a[grip] if grip is not None else None))
    with open(os.path.join(path, "meta", "info.json"), "rb") as f:
        # A LeRobot dataset has no manifest: the digest is its meta/info.json's.
        folders.append({"path": path, "samples": info["total_frames"], "manifest_sha256": sha256_bytes(f.read())})
    return examples, left_out, {units}


def load_dataset(paths, side, real_only, camera):
    """All examples of all inputs, with the facts the report lists."""
    examples, left_out, units, seen, folders = [], 0, set(), {}, []
    for path in paths:
        if is_lerobot(path):
            e, n, u = read_lerobot(path, side, real_only, camera, seen, folders)
        else:
            e, n, u = read_shards(path, side, real_only, seen, folders)
        examples += e
        left_out += n
        units |= u
    if not examples:
        fail("no samples to train on" + (" (--real-only keeps only real views, and there are none)"
                                         if real_only else ""))
    heads = ["translation"]
    for head in ("rotation", "gripper"):
        with_head = sum(getattr(e, head) is not None for e in examples)
        if with_head and with_head != len(examples):
            fail(f"{with_head} of {len(examples)} samples have a {head} label and "
                 f"{len(examples) - with_head} do not: mixed shards (every sample must have it, or none)")
        if with_head:
            heads.append(head)
    return examples, left_out, (units.pop() if len(units) == 1 else "mixed"), folders, heads


# --- Networks ---------------------------------------------------------------------------------

def build_model(arch, side, heads, weights=None):
    import torch
    from torch import nn

    class Policy(nn.Module):
        """A trunk, then one MLP head per output the labels carry (translation always; rotation
        and gripper when every sample has them), the gripper through a sigmoid."""

        def __init__(self, trunk, features, make_head):
            super().__init__()
            self.trunk = trunk
            self.head_names = list(heads)
            self.heads = nn.ModuleList(make_head(features, HEAD_WIDTHS[h]) for h in heads)

        def forward(self, image):
            f = self.trunk(image)
            out = []
            for name, head in zip(self.head_names, self.heads):
                y = head(f)
                out.append(torch.sigmoid(y) if name == "gripper" else y)
            return tuple(out)

    if arch == "resnet18":
        import torchvision
        # The paper (DMD, "Policy Architecture and Execution"): an ImageNet-pretrained ResNet-18
        # backbone, as VIME's policy with AlexNet replaced. No download: the ImageNet weights
        # come only from a file the user names.
        backbone = torchvision.models.resnet18(weights=None)
        backbone.fc = nn.Identity()
        if weights is not None:
            state = torch.load(weights, map_location="cpu", weights_only=True)
            state = state.get("state_dict", state)
            state = {k: v for k, v in state.items() if not k.startswith("fc.")}
            try:
                missing, unexpected = backbone.load_state_dict(state, strict=False)
            except RuntimeError as e:
                fail(f"{weights}: not torchvision's ResNet-18 weights: {str(e).splitlines()[-1].strip()}")
            if missing or unexpected:
                fail(f"{weights}: not torchvision's ResNet-18 weights (missing {missing[:3]}, "
                     f"unexpected {unexpected[:3]})")

        # The paper: "followed by 3 MLPs that predict the action", and for pouring "an
        # additional MLP-head to predict rotation": one MLP per output, read here as three
        # linear layers each (the paper gives no widths; 256 is ours).
        def head(features, width):
            return nn.Sequential(nn.Linear(features, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(),
                                 nn.Linear(256, width))
        return Policy(backbone, 512, head)

    if arch == "convnet":
        # src/train/network.rs, layer for layer: four stride-2 convolutions with ReLU (CONVS),
        # the last map flattened in [channel, row, column] order, a dense layer of
        # TRUNK_FEATURES with ReLU, and per head a hidden layer of HEAD_HIDDEN with ReLU.
        layers, channels, s = [], 3, side
        for out, kernel, pad in [(16, 5, 2), (32, 3, 1), (64, 3, 1), (64, 3, 1)]:
            layers += [nn.Conv2d(channels, out, kernel, stride=2, padding=pad), nn.ReLU()]
            channels, s = out, (s + 2 * pad - kernel) // 2 + 1
        layers += [nn.Flatten(), nn.Linear(channels * s * s, 128), nn.ReLU()]
        trunk = nn.Sequential(*layers)

        def head(features, width):
            return nn.Sequential(nn.Linear(features, 64), nn.ReLU(), nn.Linear(64, width))
        model = Policy(trunk, 128, head)
        # network.rs `Layout::init`: Kaiming-uniform (bound sqrt(6 / fan-in)) for layers a ReLU
        # follows, sqrt(1 / fan-in) for the heads' outputs, biases zero.
        with torch.no_grad():
            for m in model.modules():
                if isinstance(m, (nn.Conv2d, nn.Linear)):
                    fan_in = m.weight[0].numel()
                    nn.init.uniform_(m.weight, -math.sqrt(6 / fan_in), math.sqrt(6 / fan_in))
                    nn.init.zeros_(m.bias)
            for h in model.heads:
                fan_in = h[-1].weight.shape[1]
                nn.init.uniform_(h[-1].weight, -math.sqrt(1 / fan_in), math.sqrt(1 / fan_in))
        return model
    fail(f"--arch {arch}: expected resnet18 or convnet", EXIT_USAGE)


def l1_loss(outputs, targets):
    """src/train/network.rs `l1`: per sample, the sum over heads of the mean absolute error over
    the head's components; the batch's loss is its mean (the paper: L1 regression)."""
    total = 0
    for y, t in zip(outputs, targets):
        total = total + (y - t).abs().mean(dim=1)
    return total


# --- Training ---------------------------------------------------------------------------------

def stack_targets(examples, heads):
    import torch
    cols = []
    for h in heads:
        if h == "gripper":
            cols.append(torch.tensor([[float(e.gripper)] for e in examples], dtype=torch.float32))
        else:
            cols.append(torch.tensor([list(getattr(e, h)) for e in examples], dtype=torch.float32))
    return cols


def normalise(pixels, mean, std):
    """src/models/policy.rs `normalise_into`: (rgb / 255 - mean) / std per channel, in float32."""
    import torch
    x = pixels.float() / 255.0
    m = torch.tensor(mean, dtype=torch.float32, device=x.device).view(1, 3, 1, 1)
    s = torch.tensor(std, dtype=torch.float32, device=x.device).view(1, 3, 1, 1)
    return (x - m) / s


def augment(pixels, targets, heads, generator):
    """The paper's standard augmentation (its Table "Comparisons ... Standard Augmentation
    Schemes": colour jitter and horizontal flip, best together): brightness, contrast and
    saturation each scaled by a factor in [0.8, 1.2] (the paper gives no strength; 0.2 is
    dmdflow train's `augment::JITTER`), computed as torchvision's ColorJitter computes each, in
    that fixed order; then a flip with probability 1/2, the labels mirrored with the image (a
    mirror in x: translation x negated, rotation vector (rx, -ry, -rz)). Factors are drawn
    from `generator` on the CPU, so a seed gives the same draws on every device."""
    import torch
    n = pixels.shape[0]
    draw = lambda: (0.8 + 0.4 * torch.rand(n, generator=generator)).view(n, 1, 1, 1).to(pixels.device)
    brightness, contrast, saturation = draw(), draw(), draw()
    flip = (torch.rand(n, generator=generator) < 0.5).to(pixels.device)
    x = pixels.float() / 255.0
    x = (x * brightness).clamp(0, 1)
    grey = lambda v: (0.299 * v[:, 0] + 0.587 * v[:, 1] + 0.114 * v[:, 2]).unsqueeze(1)
    mean = grey(x).mean(dim=(2, 3), keepdim=True)
    x = (contrast * x + (1 - contrast) * mean).clamp(0, 1)
    x = (saturation * x + (1 - saturation) * grey(x)).clamp(0, 1)
    x = torch.where(flip.view(n, 1, 1, 1), x.flip(3), x)
    mirrored = []
    for h, t in zip(heads, targets):
        if h == "translation":
            sign = torch.tensor([-1.0, 1.0, 1.0], device=t.device)
        elif h == "rotation":
            sign = torch.tensor([1.0, -1.0, -1.0], device=t.device)
        else:
            sign = torch.ones(1, device=t.device)
        mirrored.append(torch.where(flip.view(n, 1), t * sign, t))
    return x * 255.0, mirrored


def pick_device(name):
    import torch
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        fail("--device cuda: this PyTorch sees no CUDA device", EXIT_USAGE)
    return name


def mean_loss(model, images, targets, preprocess, device, batch=64):
    import torch
    if images.shape[0] == 0:
        return None
    model.eval()
    total = 0.0
    with torch.no_grad():
        for i in range(0, images.shape[0], batch):
            x = normalise(images[i:i + batch].to(device), preprocess["mean"], preprocess["std"])
            out = model(x)
            total += float(l1_loss(out, [t[i:i + batch].to(device) for t in targets]).sum())
    model.train()
    return total / images.shape[0]


def write_atomic(path, data):
    staged = path + ".partial"
    with open(staged, "wb") as f:
        f.write(data)
    os.replace(staged, path)


def train(args):
    import torch
    threads = args.threads or os.cpu_count() or 1
    torch.set_num_threads(threads)
    device = pick_device(args.device)
    if device == "cpu":
        torch.use_deterministic_algorithms(True)
    torch.manual_seed(args.seed)
    side = args.input_size
    if not MIN_INPUT <= side <= 512:
        fail(f"--input-size must be between {MIN_INPUT} and 512, got {side}", EXIT_USAGE)
    if args.batch < 1 or (args.steps is not None and args.steps < 1) or (args.steps is None and args.epochs < 1):
        fail("--batch, --steps and --epochs must be at least 1", EXIT_USAGE)
    if not 0.0 <= args.val_fraction < 1.0:
        fail(f"--val-fraction must be in [0, 1), got {args.val_fraction}", EXIT_USAGE)
    preprocess = {"crop": CROP_CENTRE_SQUARE, "resize": RESIZE_BILINEAR, "side": side,
                  "mean": IMAGENET_MEAN, "std": IMAGENET_STD}
    log = (lambda *a: None) if args.quiet else (lambda *a: print(*a, file=sys.stderr, flush=True))

    started_load = time.time()
    examples, left_out, units, folders, heads = load_dataset(args.data, side, args.real_only, args.camera)
    train_set = [e for e in examples if not is_validation(e.group, args.seed, args.val_fraction)]
    val_set = [e for e in examples if is_validation(e.group, args.seed, args.val_fraction)]
    if not train_set:
        fail(f"validation fraction {args.val_fraction} leaves 0 training samples: use a smaller --val-fraction")
    counts = lambda s: {"real": sum(e.kind == "real" for e in s), "synthesized": sum(e.kind != "real" for e in s)}
    log(f"read {len(examples)} samples in {time.time() - started_load:.1f} s: train {counts(train_set)}, "
        f"validation {counts(val_set)}, {left_out} synthesized left out; heads {heads}")

    images = torch.stack([e.pixels for e in train_set])
    targets = stack_targets(train_set, heads)
    val_images = torch.stack([e.pixels for e in val_set]) if val_set else torch.zeros(0, 3, side, side, dtype=torch.uint8)
    val_targets = stack_targets(val_set, heads) if val_set else [torch.zeros(0, HEAD_WIDTHS[h]) for h in heads]

    model = build_model(args.arch, side, heads, args.weights).to(device)
    model.train()
    # The paper: Adam, learning rate 1e-4 (the default of --lr, as of dmdflow train).
    optimiser = torch.optim.Adam(model.parameters(), lr=args.lr)
    parameters = sum(p.numel() for p in model.parameters())
    generator = torch.Generator().manual_seed(args.seed)
    n = len(train_set)
    per_epoch = -(-n // args.batch)
    total_steps = args.steps if args.steps is not None else per_epoch * args.epochs
    every = max(1, total_steps // 20)
    step, epoch, step_loss, epochs, seen_total = 0, 0, [], [], 0
    started = time.time()
    while step < total_steps:
        epoch_started, loss_sum, seen = time.time(), 0.0, 0
        order = torch.randperm(n, generator=generator)
        for i in range(0, n, args.batch):
            if step >= total_steps:
                break
            idx = order[i:i + args.batch]
            if len(idx) == 1 and args.arch == "resnet18" and n > 1:
                # A batch of one has one value per channel at ResNet's last BatchNorm layers,
                # which train mode cannot normalise; the sample is in the next epoch's batches.
                continue
            x, t = images[idx].to(device), [c[idx].to(device) for c in targets]
            if args.augment_images:
                x, t = augment(x, t, heads, generator)
            out = model(normalise(x, preprocess["mean"], preprocess["std"]))
            loss = l1_loss(out, t).mean()
            if not torch.isfinite(loss):
                fail(f"the loss became {float(loss)} at step {step + 1}: lower --lr, or check the labels")
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            step += 1
            value = float(loss.detach())
            step_loss.append(value)
            loss_sum += value * len(idx)
            seen += len(idx)
            seen_total += len(idx)
            if step % every == 0 or step == total_steps:
                rate = seen_total / max(time.time() - started, 1e-9)
                log(f"step {step}/{total_steps}: loss {value:.4f}, {rate:.1f} samples/s")
        val = mean_loss(model, val_images, val_targets, preprocess, device)
        record = {"epoch": epoch, "step": step, "train_loss": loss_sum / max(seen, 1), "val_loss": val,
                  "samples_per_second": seen / max(time.time() - epoch_started, 1e-9)}
        epochs.append(record)
        log(f"epoch {epoch}: step {step}, train loss {record['train_loss']:.4f}, val loss "
            f"{'-' if val is None else f'{val:.4f}'}, {record['samples_per_second']:.0f} samples/s")
        epoch += 1
    samples_per_second = seen_total / max(time.time() - started, 1e-9)

    os.makedirs(args.out, exist_ok=True)
    model = model.to("cpu").eval()
    checkpoint = {"arch": args.arch, "heads": heads, "preprocess": preprocess, "state_dict": model.state_dict()}
    torch.save(checkpoint, os.path.join(args.out, "checkpoint.pt"))
    facts = {"architecture": args.arch, "heads": heads, "translation_units": units,
             "trained_by": f"tools/train_policy.py (torch {torch.__version__})", "real_only": args.real_only,
             "augment_images": args.augment_images, "steps": step, "seed": args.seed,
             "imagenet_weights": args.weights is not None}
    parity_pool = val_set if val_set else train_set
    check_inputs = normalise(torch.stack([e.pixels for e in parity_pool[:PARITY_EXAMPLES]]),
                             preprocess["mean"], preprocess["std"])
    model_path = os.path.join(args.out, "policy.onnx")
    diff = export(model, heads, preprocess, facts, check_inputs, model_path)
    with open(model_path, "rb") as f:
        onnx_bytes = f.read()
    log(f"wrote {model_path} (ONNX Runtime matches PyTorch to {diff:.1e} on {len(check_inputs)} held-out samples)")

    write_curve(args.out, step_loss, epochs)
    report = {
        "command": sys.argv,
        "trainer": "pytorch",
        "torch": torch.__version__,
        "device": device,
        "options": {"inputs": args.data, "out": args.out, "real_only": args.real_only, "epochs": args.epochs,
                    "steps": args.steps, "batch": args.batch, "input_size": side, "seed": args.seed,
                    "learning_rate": args.lr, "val_fraction": args.val_fraction,
                    "augment_images": args.augment_images, "threads": args.threads, "arch": args.arch,
                    "weights": args.weights, "device": args.device, "camera": args.camera},
        "threads": threads,
        "heads": {"rotation": "rotation" in heads, "gripper": "gripper" in heads},
        "translation_units": units,
        "preprocess": preprocess,
        "folders": folders,
        "train_samples": counts(train_set),
        "validation_samples": counts(val_set),
        "left_out_synthesized": left_out,
        "parameters": parameters,
        "epochs": epochs,
        "step_loss": step_loss,
        "steps": step,
        "resumed_after_epoch": None,
        "samples_per_second": samples_per_second,
        "model": {"file": "policy.onnx", "bytes": len(onnx_bytes), "sha256": sha256_bytes(onnx_bytes),
                  "onnx_max_abs_diff": diff, "onnx_checked_examples": len(check_inputs)},
    }
    write_atomic(os.path.join(args.out, "report.json"), json.dumps(report, indent=2).encode())
    last = epochs[-1]
    log(f"trained {step} steps on {counts(train_set)['real']} real + {counts(train_set)['synthesized']} "
        f"synthesized samples ({left_out} left out) on {device}, {samples_per_second:.1f} samples/s; "
        f"final train loss {last['train_loss']:.4f}, val loss "
        f"{'-' if last['val_loss'] is None else format(last['val_loss'], '.4f')}")


def write_curve(out, step_loss, epochs):
    """loss.csv always (step, train loss of the step's batch, and the epoch's validation loss
    on the epoch's last step); loss.png only where matplotlib is installed."""
    val_at = {e["step"]: e["val_loss"] for e in epochs}
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["step", "train_loss", "val_loss"])
    for i, v in enumerate(step_loss, 1):
        val = val_at.get(i)
        w.writerow([i, repr(v), "" if val is None else repr(val)])
    write_atomic(os.path.join(out, "loss.csv"), buf.getvalue().encode())
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(range(1, len(step_loss) + 1), step_loss, label="train (batch)")
    pts = [(e["step"], e["val_loss"]) for e in epochs if e["val_loss"] is not None]
    if pts:
        ax.plot(*zip(*pts), "o-", label="validation")
    ax.set_xlabel("step")
    ax.set_ylabel("L1 loss")
    ax.legend()
    fig.savefig(os.path.join(out, "loss.png"), dpi=100)


# --- Export into the policy contract ----------------------------------------------------------

def export(module, heads, preprocess, facts, check_inputs, path):
    """Writes `module` (image -> one tensor per head, in `heads` order) as an ONNX policy in
    the contract (input `image` [batch, 3, S, S], outputs named by the heads), with the
    preprocessing record and the training facts in its metadata; then runs it in ONNX Runtime
    on `check_inputs` against PyTorch and keeps it only when they agree within PARITY_LIMIT.
    Returns the largest absolute difference."""
    import onnx
    import torch
    module = module.eval()
    side = preprocess["side"]
    staged = path + ".partial"
    # torch.export specialises a batch of 1, so the example batch is 2; only the batch is
    # symbolic. Its progress lines go to stderr, keeping stdout for results.
    example = torch.zeros(2, 3, side, side)
    batch = torch.export.Dim("batch", min=1, max=1024)
    with torch.no_grad(), contextlib.redirect_stdout(sys.stderr):
        program = torch.onnx.export(module, (example,), dynamo=True, opset_version=OPSET,
                                    input_names=["image"], output_names=list(heads),
                                    dynamic_shapes={"image": {0: batch}}, external_data=False, optimize=True)
        program.save(staged, external_data=False)
    model = onnx.load(staged)
    del model.metadata_props[:]
    for key, value in ((PREPROCESS_KEY, json.dumps(preprocess)), (POLICY_KEY, json.dumps(facts))):
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    model.producer_name = "dmdflow tools/train_policy.py"
    onnx.save(model, staged)
    try:
        check_contract(staged, heads, side)
        with torch.no_grad():
            ours = [o.numpy() for o in module(check_inputs)]
        theirs = run_onnx(staged, check_inputs.numpy())
        diff = max(float(np.abs(a - theirs[h]).max()) for a, h in zip(ours, heads))
        if not diff <= PARITY_LIMIT:
            fail(f"the exported policy differs from the PyTorch network by {diff:e} (limit "
                 f"{PARITY_LIMIT:e}): the export is wrong, not written")
    except BaseException:
        os.remove(staged)
        raise
    os.replace(staged, path)
    return diff


def onnx_session(path, threads=1):
    import onnxruntime as ort
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    return ort.InferenceSession(path, options, providers=["CPUExecutionProvider"])


def run_onnx(path, inputs):
    session = onnx_session(path)
    names = [o.name for o in session.get_outputs()]
    return dict(zip(names, session.run(names, {"image": inputs.astype(np.float32)})))


def check_contract(path, heads, side):
    """schemas/models.md's policy contract, checked in ONNX Runtime as dmdflow checks it
    (src/models/contract.rs): one input `image` [batch, 3, S, S], the heads' outputs."""
    session = onnx_session(path)
    inputs = [(i.name, i.shape) for i in session.get_inputs()]
    problems = []
    if len(inputs) != 1 or inputs[0][0] != "image" or list(inputs[0][1][1:]) != [3, side, side] \
            or isinstance(inputs[0][1][0], int):
        problems.append(f"inputs {inputs}, expected image [batch, 3, {side}, {side}]")
    outputs = {o.name: o.shape for o in session.get_outputs()}
    for h in heads:
        if h not in outputs or list(outputs[h][1:]) != [HEAD_WIDTHS[h]]:
            problems.append(f"output {h}: {outputs.get(h)}, expected [batch, {HEAD_WIDTHS[h]}]")
    if problems:
        fail(f"{path}: not a policy model: " + "; ".join(problems))


# --- Running a trained network ----------------------------------------------------------------

def load_trained(out):
    import torch
    checkpoint = torch.load(os.path.join(out, "checkpoint.pt"), map_location="cpu", weights_only=True)
    model = build_model(checkpoint["arch"], checkpoint["preprocess"]["side"], checkpoint["heads"])
    model.load_state_dict(checkpoint["state_dict"])
    return model.eval(), checkpoint


def predict(args):
    import torch
    torch.set_num_threads(1)
    model, checkpoint = load_trained(args.dir)
    pre = checkpoint["preprocess"]
    side = pre["side"]
    if args.inputs:
        x = torch.from_numpy(np.fromfile(args.inputs, dtype="<f4").reshape(args.count, 3, side, side).copy())
    else:
        frames = np.fromfile(args.rgb, dtype=np.uint8).reshape(args.count, args.height, args.width, 3)
        x = normalise(torch.stack([square_pixels(f, side) for f in frames]), pre["mean"], pre["std"])
    if args.dump_inputs:
        x.numpy().astype("<f4").tofile(args.dump_inputs)
    with torch.no_grad():
        outputs = model(x)
    json.dump({h: o.double().tolist() for h, o in zip(checkpoint["heads"], outputs)}, sys.stdout)


# --- LeRobot policies -------------------------------------------------------------------------

def export_lerobot(args):
    """Exports a LeRobot policy that maps one wrist image to an action into the contract.

    Only ACT qualifies among LeRobot 0.4.4's policies, and only when its inputs are exactly one
    `observation.images.*` feature (no `observation.state`, no environment state) and it runs
    one action per call (`n_action_steps` 1, no temporal ensembling): then one forward pass of
    the image gives the action `policy-infer` needs, and the exported graph is LeRobot's own
    pipeline: its normaliser on the image (in [0, 1], as LeRobot feeds it), ACT's forward with
    a zero latent (its inference path), the first action of the chunk, its unnormaliser. The
    action is split by the dataset's names (dx dy dz [rx ry rz] [gripper]) into the contract's
    heads; the gripper is passed as the policy predicts it, not squashed.
    Not exported, and why (schemas/models.md says the same):
    - ACT with `observation.state`, VQ-BeT and diffusion: they read the robot state, which
      the contract (one image in) has none of; policy-infer would have to be given it.
    - ACT with n_action_steps > 1 or temporal ensembling, and diffusion: they execute a chunk
      of actions across frames or average past chunks, state kept between calls, and
      diffusion also samples iteratively from noise with a history of `n_obs_steps` frames;
      a stateless per-frame model is not that policy.
    - TDMPC and SAC: reinforcement-learning policies (trained from rewards, not from these
      datasets); TDMPC plans by sampling, warm-started from the previous frame's plan.
    - pi0, pi0.5, pi0-fast, SmolVLA, GR00T, X-VLA, WALL-X: language-conditioned
      vision-language-action models that also take the state.
    """
    import torch
    torch.set_num_threads(1)
    with open(os.path.join(args.policy, "config.json"), encoding="utf-8") as f:
        config = json.load(f)
    kind = config.get("type")
    if kind != "act":
        fail(f"{args.policy}: a `{kind}` policy: only ACT that reads one image and no state maps one "
             "wrist image to an action (see `export_lerobot` in this file, and schemas/models.md)")
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.processor import PolicyProcessorPipeline
    from lerobot.processor.converters import (batch_to_transition, policy_action_to_transition,
                                              transition_to_batch, transition_to_policy_action)
    from lerobot.processor.normalize_processor import NormalizerProcessorStep, UnnormalizerProcessorStep
    from lerobot.configs.types import NormalizationMode
    policy = ACTPolicy.from_pretrained(args.policy).eval()
    cfg = policy.config
    images = list(cfg.image_features)
    others = [k for k in cfg.input_features if k not in images]
    if len(images) != 1 or others:
        fail(f"{args.policy}: ACT reads {sorted(cfg.input_features)}: the contract gives one image and "
             "nothing else (a policy with the robot state needs it as an input policy-infer does not have)")
    if cfg.n_action_steps != 1 or cfg.temporal_ensemble_coeff is not None:
        fail(f"{args.policy}: ACT runs {cfg.n_action_steps} actions per call"
             f"{' with temporal ensembling' if cfg.temporal_ensemble_coeff is not None else ''}: "
             "a per-frame model is not that policy; train it with n_action_steps=1")
    image_key = images[0]
    c, h, w = cfg.input_features[image_key].shape
    if h != w:
        fail(f"{args.policy}: its image is {w}x{h}; the contract's crop is the centre square")
    with open(os.path.join(args.dataset, "meta", "info.json"), encoding="utf-8") as f:
        names = json.load(f)["features"]["action"]["names"]
    if names[:3] != ["dx", "dy", "dz"]:
        fail(f"{args.dataset}: `action` is named {names}; expected dx, dy, dz first")
    slices = {"translation": slice(0, 3)}
    if names[3:6] == ["rx", "ry", "rz"]:
        slices["rotation"] = slice(3, 6)
    if "gripper" in names:
        slices["gripper"] = slice(names.index("gripper"), names.index("gripper") + 1)
    # As lerobot.policies.factory.make_pre_post_processors loads a saved policy's processors
    # (not imported: it pulls in gymnasium for the simulation environments).
    pre = PolicyProcessorPipeline.from_pretrained(args.policy, config_filename="policy_preprocessor.json",
                                                  to_transition=batch_to_transition, to_output=transition_to_batch)
    post = PolicyProcessorPipeline.from_pretrained(args.policy, config_filename="policy_postprocessor.json",
                                                   to_transition=policy_action_to_transition,
                                                   to_output=transition_to_policy_action)
    norm = next(s for s in pre.steps if isinstance(s, NormalizerProcessorStep))
    unnorm = next(s for s in post.steps if isinstance(s, UnnormalizerProcessorStep))

    def affine(step, key, kind_name):
        """LeRobot's transform of one feature as `x * scale + shift` (normalize_processor.py
        `_apply_transform`): IDENTITY, MEAN_STD ((x - mean) / (std + eps); inverse x * std +
        mean) and MIN_MAX are affine; the quantile modes too, by their q01/q99 or q10/q90."""
        mode = step.norm_map.get(kind_name, NormalizationMode.IDENTITY)
        stats = step._tensor_stats.get(key)
        if mode == NormalizationMode.IDENTITY or stats is None:
            return None
        s = {k: v.float().cpu() for k, v in stats.items()}
        if mode == NormalizationMode.MEAN_STD:
            lo, scale = s["mean"], s["std"] + (0 if step is unnorm else step.eps)
        else:
            a, b = {NormalizationMode.MIN_MAX: ("min", "max"), NormalizationMode.QUANTILES: ("q01", "q99"),
                    NormalizationMode.QUANTILE10: ("q10", "q90")}[mode]
            span = s[b] - s[a]
            span = torch.where(span == 0, torch.tensor(step.eps), span)
            # [a, b] onto [-1, 1]: (x - a) / span * 2 - 1 = (x - centre) / (span / 2).
            lo, scale = s[a] + span / 2, span / 2
        return (lo, scale)

    from lerobot.configs.types import FeatureType
    image_norm = affine(norm, image_key, FeatureType.VISUAL)
    action_norm = affine(unnorm, "action", FeatureType.ACTION)
    heads = list(slices)

    class Wrapped(torch.nn.Module):
        """image in [0, 1] (the contract's input with mean 0, std 1) -> the contract's heads."""

        def __init__(self):
            super().__init__()
            self.act = policy.model
            if image_norm is not None:
                self.register_buffer("image_shift", image_norm[0].reshape(1, 3, 1, 1))
                self.register_buffer("image_scale", image_norm[1].reshape(1, 3, 1, 1))
            if action_norm is not None:
                self.register_buffer("action_shift", action_norm[0].reshape(1, -1))
                self.register_buffer("action_scale", action_norm[1].reshape(1, -1))

        def forward(self, image):
            x = image
            if image_norm is not None:
                x = (x - self.image_shift) / self.image_scale
            # ACT's eval path reads `observation.state` only for its device (modeling_act.py,
            # the zero latent), never as data when the config has no state feature: an empty
            # tensor stands in.
            batch = {"observation.images": [x], "observation.state": image.new_zeros(image.shape[0], 0)}
            actions = self.act(batch)[0][:, 0]
            if action_norm is not None:
                actions = actions * self.action_scale + self.action_shift
            return tuple(actions[:, slices[h]] for h in heads)

    wrapped = Wrapped().eval()
    preprocess = {"crop": CROP_CENTRE_SQUARE, "resize": RESIZE_BILINEAR, "side": h,
                  "mean": [0.0, 0.0, 0.0], "std": [1.0, 1.0, 1.0]}
    facts = {"architecture": "lerobot-act", "heads": heads, "lerobot_policy": os.path.abspath(args.policy),
             "action_names": names, "image_feature": image_key,
             "trained_by": "LeRobot; exported by tools/train_policy.py"}
    # Held-out check inputs: the dataset's own first frames.
    examples, _, _, _, _ = load_dataset([args.dataset], h, False, image_key)
    check = torch.stack([e.pixels for e in examples[:PARITY_EXAMPLES]]).float() / 255.0
    diff = export(wrapped, heads, preprocess, facts, check, args.out)
    # Against LeRobot's own inference path: preprocessor, select_action, postprocessor.
    with torch.no_grad():
        batch = pre({image_key: check, "observation.state": torch.zeros(check.shape[0], 0)})
        policy.reset()
        theirs = post(policy.select_action(batch)).numpy()
    onnx_out = run_onnx(args.out, check.numpy())
    lerobot_diff = max(float(np.abs(onnx_out[hd] - theirs[:, slices[hd]]).max()) for hd in heads)
    if not lerobot_diff <= PARITY_LIMIT:
        os.remove(args.out)
        fail(f"the exported policy differs from LeRobot's own pipeline by {lerobot_diff:e}: not written")
    return {"out": args.out, "heads": heads, "side": h, "onnx_max_abs_diff": diff,
            "lerobot_pipeline_max_abs_diff": lerobot_diff, "checked_examples": int(check.shape[0])}


# --- Command line -----------------------------------------------------------------------------

def main():
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog="No weights are downloaded: --arch resnet18 starts from random initialisation "
               "unless --weights names torchvision's ImageNet ResNet-18 file on disk.")
    sub = parser.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train", help="train a policy on shards or a LeRobot dataset and export it",
                       epilog="No weights are downloaded: without --weights the ResNet-18 starts from "
                              "random initialisation.")
    t.add_argument("data", nargs="+", help="shard folders (or folders of them) or LeRobot v3 datasets")
    t.add_argument("--out", required=True, help="the output folder")
    t.add_argument("--arch", default="resnet18", choices=["resnet18", "convnet"],
                   help="resnet18: the paper's policy; convnet: dmdflow train's network")
    t.add_argument("--weights", help="torchvision's ImageNet ResNet-18 state dict (a local .pth file)")
    t.add_argument("--real-only", action="store_true", help="train on real views only (behaviour cloning)")
    t.add_argument("--epochs", type=int, default=10)
    t.add_argument("--steps", type=int, help="total optimiser steps, overriding --epochs")
    t.add_argument("--batch", type=int, default=32)
    t.add_argument("--input-size", type=int, default=224,
                   help="input side in pixels (default 224, the ImageNet ResNet-18's)")
    t.add_argument("--lr", type=float, default=1e-4, help="Adam's learning rate (the paper's 1e-4)")
    t.add_argument("--seed", type=int, default=0, help="seeds the weights, shuffles, augmentation and split")
    t.add_argument("--val-fraction", type=float, default=0.1,
                   help="share of source frames held out, drawn as dmdflow train draws them")
    t.add_argument("--augment-images", action="store_true",
                   help="the paper's colour jitter and horizontal flip (labels mirrored)")
    t.add_argument("--threads", type=int, default=0, help="PyTorch CPU threads; 0 = every core")
    t.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    t.add_argument("--camera", help="a LeRobot dataset's image feature, where it has several")
    t.add_argument("--quiet", action="store_true")
    p = sub.add_parser("predict", help="run a trained folder's PyTorch network on prepared inputs")
    p.add_argument("dir")
    p.add_argument("--inputs", help="float32 NCHW inputs, prepared as the model's metadata says")
    p.add_argument("--rgb", help="raw RGB8 frames, prepared here")
    p.add_argument("--width", type=int)
    p.add_argument("--height", type=int)
    p.add_argument("--count", type=int, required=True)
    p.add_argument("--dump-inputs", help="write the network's float32 inputs here")
    e = sub.add_parser("export-lerobot", help="export a LeRobot ACT policy that reads one image")
    e.add_argument("policy", help="a LeRobot pretrained-policy folder (config.json, model.safetensors, processors)")
    e.add_argument("--dataset", required=True, help="the LeRobot dataset it was trained on (action names)")
    e.add_argument("--out", required=True)
    args = parser.parse_args()
    if args.command == "train":
        train(args)
    elif args.command == "predict":
        if bool(args.inputs) == bool(args.rgb) or (args.rgb and not (args.width and args.height)):
            fail("predict: give --inputs, or --rgb with --width and --height", EXIT_USAGE)
        predict(args)
    else:
        # LeRobot and the exporter print progress; stdout is kept for the JSON summary.
        with contextlib.redirect_stdout(sys.stderr):
            summary = export_lerobot(args)
        json.dump(summary, sys.stdout)


if __name__ == "__main__":
    main()
