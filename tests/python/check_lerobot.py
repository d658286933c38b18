"""Reads a LeRobotDataset v3.0 folder the way LeRobot's loader does, without its torch stack,
and checks it against itself.

Usage: check_lerobot.py DATASET [--source SOURCE]

- every parquet reads with pyarrow under the schema the features declare (scalars as
  float32/int64, vectors as fixed-size float32 lists, images as struct<bytes, path>);
- meta/tasks.parquet reads with pandas as LeRobot's load_tasks does (task strings as the
  index named "task");
- the episodes' [dataset_from_index, dataset_to_index) ranges cover the frames exactly, in
  order, each in the data file the episode names; index, frame_index and timestamp
  (frame_index / fps) are contiguous;
- every video decodes with PyAV, one frame per dataset frame, at from_timestamp + timestamp;
- meta/stats.json and every episode's stats/* columns equal a numpy recomputation (numbers
  exactly; pixels exactly for PNG images, within the codec's loss for videos);
- with --source (the same frames written as PNG images), every video frame equals its source
  frame within the codec's loss (PSNR).

Prints one JSON object with what it found; exits non-zero with the reason on any mismatch.
"""

import argparse
import io
import json
import sys
from pathlib import Path

import av
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

QUANTILES = [("q01", 0.01), ("q10", 0.10), ("q50", 0.50), ("q90", 0.90), ("q99", 0.99)]


class Mismatch(Exception):
    pass


def expect(cond, message):
    if not cond:
        raise Mismatch(message)


def arrow_type(feature):
    dtype, shape = feature["dtype"], feature["shape"]
    if dtype in ("image", "video"):
        return pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    scalar = {"float32": pa.float32(), "int64": pa.int64()}[dtype]
    if shape == [1]:
        return scalar
    return pa.list_(scalar, int(np.prod(shape)))


def stats_of(values):
    """LeRobot's stats of an (N, D) array, computed directly."""
    values = np.asarray(values, dtype=np.float64)
    out = {
        "min": values.min(axis=0),
        "max": values.max(axis=0),
        "mean": values.mean(axis=0),
        "std": values.std(axis=0),
    }
    for key, q in QUANTILES:
        out[key] = np.quantile(values, q, axis=0)
    return out


def compare(name, got, want, atol, rtol=1e-6):
    for key, value in want.items():
        g = np.asarray(got[key], dtype=np.float64).reshape(-1)
        w = np.asarray(value, dtype=np.float64).reshape(-1)
        expect(g.shape == w.shape, f"{name}.{key}: shape {g.shape}, recomputed {w.shape}")
        expect(
            np.allclose(g, w, atol=atol, rtol=rtol),
            f"{name}.{key}: written {g.tolist()}, recomputed {w.tolist()} (atol {atol})",
        )


def pixels_of_png(cell):
    return np.asarray(Image.open(io.BytesIO(cell["bytes"])).convert("RGB"))


def decode_video(path):
    """Every frame of an mp4 as (timestamp, HxWx3 uint8)."""
    frames = []
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        for frame in container.decode(stream):
            frames.append((float(frame.pts * frame.time_base), frame.to_ndarray(format="rgb24")))
    return frames


def psnr(a, b):
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)


def check(root, source):
    info = json.loads((root / "meta/info.json").read_text())
    expect(info["codebase_version"] == "v3.0", f"codebase_version {info['codebase_version']}")
    fps = info["fps"]
    features = info["features"]
    for key, f in features.items():
        expect(f.get("names"), f"feature {key} has no names")
    stored = {k: f for k, f in features.items() if f["dtype"] != "video"}
    videos = [k for k, f in features.items() if f["dtype"] == "video"]
    images = [k for k, f in features.items() if f["dtype"] == "image"]
    numeric = [k for k, f in features.items() if f["dtype"] in ("float32", "int64")]

    # Frames, file by file, under the declared schema.
    data_files = sorted((root / "data").glob("*/*.parquet"))
    expect(data_files, "no data files")
    tables = {}
    for path in data_files:
        table = pq.read_table(path)
        for key, f in stored.items():
            expect(key in table.column_names, f"{path}: no column {key}")
            expect(
                table.schema.field(key).type == arrow_type(f),
                f"{path}: {key} is {table.schema.field(key).type}, declared {arrow_type(f)}",
            )
        tables[path.relative_to(root).as_posix()] = table
    frames = pa.concat_tables(tables.values())
    total = info["total_frames"]
    expect(frames.num_rows == total, f"{frames.num_rows} frames, info says {total}")
    index = frames["index"].to_numpy()
    expect((index == np.arange(total)).all(), "index is not 0..total_frames in order")

    tasks = pd.read_parquet(root / "meta/tasks.parquet")
    expect(tasks.index.name == "task", f"tasks index is {tasks.index.name!r}, LeRobot wants 'task'")
    expect(len(tasks) == info["total_tasks"], "total_tasks")
    expect(
        set(frames["task_index"].to_numpy().tolist()) <= set(tasks["task_index"].tolist()),
        "a frame's task_index is not in tasks.parquet",
    )

    episodes = pa.concat_tables(
        pq.read_table(p) for p in sorted((root / "meta/episodes").glob("*/*.parquet"))
    ).to_pylist()
    expect(len(episodes) == info["total_episodes"], "total_episodes")
    expect(info["splits"] == {"train": f"0:{len(episodes)}"}, f"splits {info['splits']}")
    next_from = 0
    worst_psnr = float("inf")
    video_frames = {k: [] for k in videos}
    for n, ep in enumerate(episodes):
        expect(ep["episode_index"] == n, f"episode {n} has episode_index {ep['episode_index']}")
        lo, hi = ep["dataset_from_index"], ep["dataset_to_index"]
        expect(lo == next_from and hi - lo == ep["length"] and ep["length"] >= 1, f"episode {n}: range [{lo}, {hi}) length {ep['length']}, expected from {next_from}")
        next_from = hi
        rows = frames.slice(lo, hi - lo)
        expect((rows["episode_index"].to_numpy() == n).all(), f"episode {n}: frames of another episode in its range")
        fi = rows["frame_index"].to_numpy()
        expect((fi == np.arange(hi - lo)).all(), f"episode {n}: frame_index not 0..length")
        ts = rows["timestamp"].to_numpy()
        expect(np.allclose(ts, (fi / fps).astype(np.float32), atol=1e-6), f"episode {n}: timestamps off frame_index / fps")
        data_path = info["data_path"].format(chunk_index=ep["data/chunk_index"], file_index=ep["data/file_index"])
        in_file = tables[data_path]["index"].to_numpy()
        expect(lo in in_file and hi - 1 in in_file, f"episode {n}: frames not in {data_path}")
        expect(ep["tasks"] and all(t in tasks.index for t in ep["tasks"]), f"episode {n}: tasks {ep['tasks']}")

        # Per-episode stats: numbers exactly.
        for key in numeric + ["timestamp", "frame_index", "episode_index", "index", "task_index"]:
            if key not in stored:
                continue
            values = np.asarray(rows[key].to_pylist(), dtype=np.float64).reshape(hi - lo, -1)
            got = {s: ep[f"stats/{key}/{s}"] for s in ["min", "max", "mean", "std"] + [q for q, _ in QUANTILES]}
            compare(f"episode {n} {key}", got, stats_of(values), atol=1e-6)
            expect(ep[f"stats/{key}/count"] == [hi - lo], f"episode {n} {key}: count")

        for key in videos:
            path = root / info["video_path"].format(
                video_key=key, chunk_index=ep[f"videos/{key}/chunk_index"], file_index=ep[f"videos/{key}/file_index"]
            )
            decoded = decode_video(path)
            start = ep[f"videos/{key}/from_timestamp"]
            window = [(t, px) for t, px in decoded if start - 1e-4 <= t < ep[f"videos/{key}/to_timestamp"] - 1e-4]
            expect(len(window) == hi - lo, f"{path}: {len(window)} frames in the episode's span, episode has {hi - lo}")
            for (t, px), want_t in zip(window, ts):
                expect(abs(t - (start + float(want_t))) < 1e-4, f"{path}: a frame at {t} s, expected {start + want_t} s")
                expect(px.shape == tuple(features[key]["shape"]), f"{path}: frame shape {px.shape}")
            video_frames[key].extend(px for _, px in window)
    expect(next_from == total, f"episodes cover {next_from} of {total} frames")

    # Dataset stats.
    stats = json.loads((root / "meta/stats.json").read_text())
    for key in numeric + ["timestamp", "frame_index", "episode_index", "index", "task_index"]:
        values = np.asarray(frames[key].to_pylist(), dtype=np.float64).reshape(total, -1)
        compare(f"stats {key}", stats[key], stats_of(values), atol=1e-6)
        expect(stats[key]["count"] == [total], f"stats {key}: count")
    image_pixels = {}
    for key in images:
        pixels = np.stack([pixels_of_png(c) for c in frames[key].to_pylist()])
        expect(pixels.shape[1:] == tuple(features[key]["shape"]), f"{key}: PNG shape {pixels.shape[1:]}")
        image_pixels[key] = pixels
        want = stats_of(pixels.reshape(-1, 3) / 255.0)
        compare(f"stats {key}", stats[key], want, atol=1e-9)
        expect(np.asarray(stats[key]["mean"]).shape == (3, 1, 1), f"stats {key}: shape")
    for key in videos:
        pixels = np.stack(video_frames[key]).reshape(-1, 3) / 255.0
        want = stats_of(pixels)
        # Written from the source pixels; recomputed from the decoded video.
        compare(f"stats {key} (video)", stats[key], {k: want[k] for k in ("mean", "std", "q50")}, atol=0.02, rtol=0)
        expect(stats[key]["count"] == [total], f"stats {key}: count")

    if source is not None:
        src = pa.concat_tables(pq.read_table(p) for p in sorted((source / "data").glob("*/*.parquet")))
        expect(src.num_rows == total, f"source has {src.num_rows} frames")
        for key in videos:
            for i, (decoded, cell) in enumerate(zip(video_frames[key], src[key].to_pylist())):
                value = psnr(decoded, pixels_of_png(cell))
                worst_psnr = min(worst_psnr, value)
                expect(value >= 28.0, f"{key} frame {i}: PSNR {value:.1f} dB against the source frame")

    synthesized = None
    if "dmd.synthesized" in stored:
        synthesized = int(frames["dmd.synthesized"].to_numpy().sum())
    return {
        "frames": total,
        "episodes": len(episodes),
        "lengths": [ep["length"] for ep in episodes],
        "tasks": list(tasks.index),
        "videos": videos,
        "images": images,
        "worst_psnr_db": None if worst_psnr == float("inf") else round(worst_psnr, 2),
        "synthesized": synthesized,
        "features": sorted(features),
    }


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("dataset", type=Path)
    parser.add_argument("--source", type=Path)
    args = parser.parse_args()
    try:
        report = check(args.dataset, args.source)
    except Mismatch as e:
        print(f"{args.dataset}: {e}", file=sys.stderr)
        return 1
    json.dump(report, sys.stdout)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
