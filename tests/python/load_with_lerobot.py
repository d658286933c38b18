"""Loads a dataset with LeRobot's own LeRobotDataset and checks every item against the parquet.

Usage: load_with_lerobot.py DATASET VIDEO_BACKEND

Every item i has index i, its episode's frame, the task string, state and action equal to
the frames parquet, and images as (3, H, W) float tensors in [0, 1] (for PNG image features
equal to the PNG's pixels / 255). Then a query with delta_timestamps (the action at t and
t + 1/fps), which LeRobot checks against the fps grid. Prints a JSON summary.
"""

import io
import json
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image
from lerobot.datasets.lerobot_dataset import LeRobotDataset


def main():
    root, backend = Path(sys.argv[1]), sys.argv[2]
    ds = LeRobotDataset("local/dmdflow", root=root, video_backend=backend)
    frames = pa.concat_tables(pq.read_table(p) for p in sorted((root / "data").glob("*/*.parquet")))
    assert len(ds) == frames.num_rows, (len(ds), frames.num_rows)
    images = list(ds.meta.camera_keys)
    for i in range(len(ds)):
        item = ds[i]
        assert int(item["index"]) == i, (i, item["index"])
        for key in ("observation.state", "action"):
            want = np.asarray(frames[key][i].as_py(), dtype=np.float32)
            assert np.array_equal(item[key].numpy(), want), (i, key)
        assert item["task"] == ds.meta.tasks.index[int(item["task_index"])]
        for key in images:
            img = item[key].numpy()
            assert img.shape[0] == 3 and 0.0 <= img.min() and img.max() <= 1.0, (i, key, img.shape)
            if ds.meta.features[key]["dtype"] == "image":
                png = np.asarray(Image.open(io.BytesIO(frames[key][i].as_py()["bytes"])).convert("RGB"))
                assert np.allclose(img.transpose(1, 2, 0), png / 255.0, atol=1e-6), (i, key)
    step = 1.0 / ds.fps
    chunked = LeRobotDataset("local/dmdflow", root=root, video_backend=backend, delta_timestamps={"action": [0.0, step]})
    pair = chunked[0]["action"]
    assert tuple(pair.shape) == (2, ds.meta.features["action"]["shape"][0]), pair.shape
    print(json.dumps({"items": len(ds), "episodes": ds.num_episodes, "cameras": images, "fps": ds.fps}))


if __name__ == "__main__":
    main()
