#!/usr/bin/env python3
"""Runs the DMD reference's own two sampling scripts on views dmdflow then synthesizes too.

Usage:
    run_reference_scripts.py --reference PATH --work DIR --images A.png B.png ...
        --focal-length F --mult M --steps N --pose-seed S --noise-seed T --weights-seed W

In DIR it sets up what the scripts read, runs them, exports the same weights to ONNX and
writes DIR/manifest.json naming every view's inputs and outputs:

1. `data/traj0/`: the images as `images/%05d.png` and a `raw_labels.json` keyed by their
   names (identity poses: `generate_inference_json.py` lists images from it and samples its
   perturbations independently of the poses).
2. `model/score.pth` (`score_sde_model` and `ema`, as the reference's trainer saves them) and
   `model/vqgan.ckpt` (`state_dict`): the reduced network of tools/export_reference.py with its
   seeded random weights.
3. `src/scripts/generate_inference_json.py --task stack --sample_rotation --sfm_method
   grabber_orbslam` writes `out/data.json` (numpy's global generator seeded first, so the
   poses repeat).
4. `src/scripts/sample-imgs-multi.py out/data.json -s N -b <all views> --model model/score.pth`
   writes every view's `%09d.png` and its cropped source `%09d_o.png`.
5. With --export-to, tools/export_reference.py exports those checkpoint files to ONNX. The
   weights are those of `export_reference.py export --random-weights W --size reduced` (both
   are the tool's `Networks(ref, "reduced", seed=W)`), so an export made so serves as well.

The scripts' own text runs unchanged, with these stand-ins, each only where this machine
lacks what the scripts assume, none touching their arithmetic:
- The device: sample-imgs-multi.py builds `cuda:<i>` from `--gpus`; the one line that does is
  replaced by `cpu` before the script is compiled (checked to occur once).
- The reduced network: its `LDM_config()` and `vqgan_32_4_config` (imported by the script from
  the reference's config modules) are the export tool's reduced ones, the VQ-GAN's
  `ckpt_path` pointing at model/vqgan.ckpt: the full-size network takes hours on a CPU.
- The noise: torch.randn / randn_like of latent shape [B, 4, 32, 32] (the prior and each
  predictor and corrector draw) take item b from view b's SplitMix64 stream (seed
  noise-seed + b), the stream dmdflow draws a view's noise from; every other draw (the
  networks' initial weights, all replaced by the checkpoint) is torch's own.
- Missing modules: `cv2` (only its `imwrite`/`cvtColor` of the cropped copy, done with Pillow
  as a PNG, and the constant `INTER_AREA` of an unused default), `pudb` (imported, never
  called), and `scipy.spatial.transform.Rotation.from_euler("xyz", degrees=True)`, the
  extrinsic x-y-z rotation scipy defines, for generate_inference_json.py.
- The reference's CUDA kernels are not compiled (tools/export_reference.py: their plain
  PyTorch paths are what the reference takes on a CPU).
"""

import argparse
import contextlib
import importlib.machinery
import importlib.util
import json
import math
import os
import runpy
import shutil
import subprocess
import sys
import types

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
TOOL = os.path.join(HERE, "..", "..", "tools", "export_reference.py")
LATENT_TAIL = (4, 32, 32)
DEVICE_LINE = "devices = [f'cuda:{i}' for i in cli_args.gpus]"
CPU_LINE = "devices = ['cpu' for i in cli_args.gpus]"


def load_exporter():
    spec = importlib.util.spec_from_file_location("export_reference", TOOL)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def stand_in(name):
    module = types.ModuleType(name)
    module.__spec__ = importlib.machinery.ModuleSpec(name, None)
    return module


def stand_in_modules():
    """cv2, pudb and the piece of scipy the scripts import, where they are not installed."""
    from PIL import Image

    if importlib.util.find_spec("cv2") is None:
        cv2 = stand_in("cv2")
        cv2.cv2 = cv2  # `from cv2 import cv2`, as old OpenCV wheels allowed
        cv2.INTER_AREA = 3
        cv2.COLOR_RGB2BGR = 4

        def cvt_color(image, code):
            assert code == cv2.COLOR_RGB2BGR, f"stand-in cv2.cvtColor: unexpected code {code}"
            return np.ascontiguousarray(image[:, :, ::-1])

        def imwrite(path, bgr):
            Image.fromarray(np.ascontiguousarray(bgr[:, :, ::-1])).save(path)
            return True

        cv2.cvtColor, cv2.imwrite = cvt_color, imwrite
        sys.modules["cv2"] = cv2
    if importlib.util.find_spec("pudb") is None:
        sys.modules["pudb"] = stand_in("pudb")
    if importlib.util.find_spec("scipy") is None:
        class Rotation:
            def __init__(self, matrix):
                self.matrix = matrix

            @classmethod
            def from_euler(cls, seq, angles, degrees=False):
                assert seq == "xyz", f"stand-in Rotation.from_euler: only 'xyz', not {seq!r}"
                a, b, c = np.radians(angles) if degrees else np.asarray(angles, float)
                rx = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
                ry = np.array([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]])
                rz = np.array([[math.cos(c), -math.sin(c), 0], [math.sin(c), math.cos(c), 0], [0, 0, 1]])
                # Lower-case axes are extrinsic: x first, about the fixed axes.
                return cls(rz @ ry @ rx)

            def as_matrix(self):
                return self.matrix

        names = ["scipy", "scipy.spatial", "scipy.spatial.transform"]
        modules = [stand_in(n) for n in names]
        modules[0].spatial, modules[1].transform = modules[1], modules[2]
        modules[2].Rotation = Rotation
        sys.modules.update(zip(names, modules))


@contextlib.contextmanager
def latent_noise(exporter, seeds):
    """torch.randn / randn_like of latent shape from the views' SplitMix64 streams."""
    import torch

    streams = [exporter.SplitMix64(s) for s in seeds]
    randn, randn_like = torch.randn, torch.randn_like

    def draw(*shape, **kwargs):
        dims = tuple(shape[0]) if len(shape) == 1 and isinstance(shape[0], (tuple, list, torch.Size)) else shape
        if tuple(dims[1:]) != LATENT_TAIL:
            return randn(*shape, **kwargs)
        assert dims[0] == len(streams), f"a batch of {dims[0]} latents, {len(streams)} views"
        items = [s.normals(LATENT_TAIL) for s in streams]
        return torch.from_numpy(np.stack(items).astype(np.float32))

    def draw_like(x, **kwargs):
        if tuple(x.shape[1:]) != LATENT_TAIL:
            return randn_like(x, **kwargs)
        return draw(tuple(x.shape))

    torch.randn, torch.randn_like = draw, draw_like
    try:
        yield
    finally:
        torch.randn, torch.randn_like = randn, randn_like


def write_inputs(args, work):
    images = os.path.join(work, "data", "traj0", "images")
    os.makedirs(images)
    labels = {}
    for index, path in enumerate(args.images):
        name = "%05d.png" % index
        shutil.copyfile(path, os.path.join(images, name))
        labels[name] = np.eye(4).tolist()
    with open(os.path.join(work, "data", "traj0", "raw_labels.json"), "w") as fh:
        json.dump(labels, fh)


def write_checkpoint(exporter, ref, work, seed):
    """The reduced network with seeded random weights, saved as the reference's code saves it."""
    import torch

    nets = exporter.Networks(ref, "reduced", seed=seed)
    model = os.path.join(work, "model")
    os.makedirs(model)
    ema = ref.ExponentialMovingAverage(nets.score_sde.parameters(), decay=0.999)
    torch.save({"score_sde_model": nets.score_sde.state_dict(), "ema": ema.state_dict()},
               os.path.join(model, "score.pth"))
    torch.save({"state_dict": nets.vqgan.state_dict()}, os.path.join(model, "vqgan.ckpt"))
    return os.path.join(model, "score.pth"), os.path.join(model, "vqgan.ckpt")


def run_generate(args, ref_root, work):
    from PIL import Image

    heights = {Image.open(p).size[1] for p in args.images}
    assert len(heights) == 1, f"the images differ in height: {sorted(heights)}"
    script = os.path.join(ref_root, "src", "scripts", "generate_inference_json.py")
    sys.argv = [script, "--task", "stack", "--sample_rotation", "--sfm_method", "grabber_orbslam",
                "--data_folders", os.path.join(work, "data"), "--focal_lengths", str(args.focal_length),
                "--image_heights", str(heights.pop()), "--output_root", os.path.join(work, "out"),
                "--every_x_frame", "1", "--mult", str(args.mult)]
    np.random.seed(args.pose_seed)
    runpy.run_path(script, run_name="__main__")
    with open(os.path.join(work, "out", "data.json")) as fh:
        return json.load(fh)


def run_sample(args, exporter, ref, ref_root, work, score_ckpt, vqgan_ckpt, views):
    script = os.path.join(ref_root, "src", "scripts", "sample-imgs-multi.py")
    with open(script) as fh:
        text = fh.read()
    assert text.count(DEVICE_LINE) == 1, f"{script}: expected the device line `{DEVICE_LINE}` once"
    code = compile(text.replace(DEVICE_LINE, CPU_LINE), script, "exec")
    # The reduced network, through the config modules the script imports its settings from.
    sys.modules["models.score_sde.configs.LDM"].LDM_config = lambda: exporter.score_config(ref, "reduced")
    vq = sys.modules["models.vqgan.configs.vqgan_32_4"].vqgan_32_4_config
    reduced = exporter.vqgan_config(ref, "reduced", vqgan_ckpt)
    vq.clear()
    vq.update(reduced)
    sys.argv = [script, os.path.join(work, "out", "data.json"), "-s", str(args.steps), "-b", str(len(views)),
                "--model", score_ckpt]
    seeds = [args.noise_seed + b for b in range(len(views))]
    cwd = os.getcwd()
    try:
        with exporter.cpu_only_kernels(), latent_noise(exporter, seeds):
            exec(code, {"__name__": "__main__", "__file__": script})
    finally:
        os.chdir(cwd)  # the script changes to its src folder
    return seeds


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--reference", required=True)
    parser.add_argument("--work", required=True, help="an empty or missing folder")
    parser.add_argument("--images", nargs="+", required=True, help="source images of one size")
    parser.add_argument("--focal-length", type=float, required=True, help="fy in pixels")
    parser.add_argument("--mult", type=int, default=2, help="views per image")
    parser.add_argument("--steps", type=int, required=True)
    parser.add_argument("--pose-seed", type=int, default=0)
    parser.add_argument("--noise-seed", type=int, default=1000)
    parser.add_argument("--weights-seed", type=int, default=7,
                        help="the seed of the reduced network's random weights: the same weights as "
                             "`tools/export_reference.py export --random-weights SEED --size reduced`")
    parser.add_argument("--export-to", help="also export the written checkpoint files to ONNX here")
    args = parser.parse_args()
    ref_root = os.path.abspath(args.reference)
    work = os.path.abspath(args.work)
    args.images = [os.path.abspath(p) for p in args.images]
    os.makedirs(work, exist_ok=True)
    if os.listdir(work):
        print(f"run_reference_scripts: {work} is not empty", file=sys.stderr)
        return 2

    stand_in_modules()
    exporter = load_exporter()
    import torch

    torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))
    ref = exporter.Reference(ref_root)
    write_inputs(args, work)
    score_ckpt, vqgan_ckpt = write_checkpoint(exporter, ref, work, args.weights_seed)
    views = run_generate(args, ref_root, work)
    seeds = run_sample(args, exporter, ref, ref_root, work, score_ckpt, vqgan_ckpt, views)
    if args.export_to:
        subprocess.run([sys.executable, TOOL, "export", "--reference", ref_root, "--out", args.export_to,
                        "--checkpoint", score_ckpt, "--vqgan", vqgan_ckpt, "--pose-units", "metric",
                        "--size", "reduced", "--check-steps", "1"], check=True, stdout=sys.stderr)
    manifest = {
        "steps": args.steps,
        "weights_seed": args.weights_seed,
        "focal_length": args.focal_length,
        "views": [{"image": v["img"], "cropped": v["orig_img_copy_path"], "output": v["output"],
                   "focal_y": v["focal_y"], "transformation": v["transformation"], "seed": seed}
                  for v, seed in zip(views, seeds)],
    }
    with open(os.path.join(work, "manifest.json"), "w") as fh:
        json.dump(manifest, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
