"""Reads a dmdflow shard directory back with webdataset, as PyTorch training would.

Usage: read_shards.py DIR

Prints one JSON object: {"samples": N, "labels": {key: translation}, "order": [key, ...],
"shards": {key: shard name}, "image_sizes": {key: [w, h]}}. Exits non-zero on any sample
that lacks a decodable JSON or image entry, so the Rust test sees failures loudly.
"""

import json
import os
import sys

import webdataset as wds
from PIL import Image


def main() -> int:
    if len(sys.argv) != 2:
        print("usage: read_shards.py DIR", file=sys.stderr)
        return 2
    root = sys.argv[1]
    with open(os.path.join(root, "manifest.json"), encoding="utf-8") as f:
        manifest = json.load(f)
    # Manifest order is the write order; no shuffling so the output order can be checked.
    urls = [os.path.join(root, shard["name"]) for shard in manifest["shards"]]
    dataset = wds.WebDataset(urls, shardshuffle=False).decode("pil")

    labels, order, shards, sizes = {}, [], {}, {}
    for sample in dataset:
        key = sample["__key__"]
        meta = sample["json"]
        if not isinstance(meta, dict):
            raise SystemExit(f"{key}: json entry decoded to {type(meta).__name__}")
        images = [v for k, v in sample.items() if isinstance(v, Image.Image)]
        if not images:
            raise SystemExit(f"{key}: no decodable image entry among {sorted(sample)}")
        labels[key] = meta["label"]["translation"]
        order.append(key)
        shards[key] = os.path.basename(sample["__url__"])
        sizes[key] = list(images[0].size)
    json.dump(
        {"samples": len(order), "labels": labels, "order": order, "shards": shards,
         "image_sizes": sizes},
        sys.stdout,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
