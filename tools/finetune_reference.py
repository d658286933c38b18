#!/usr/bin/env python3
"""Fine-tune the DMD reference's view-synthesis network with its own dataset and loss, on the CPU.

Usage:
    python tools/finetune_reference.py --data ROOT [ROOT ...] --out RUN
        [--focal-lengths F ...] [--size reduced|full] [--steps 6] [--batch 2] [--eval-batch 2]
        [--seed 0] [--lr 2e-4] [--warmup 0] [--threads 2]
        [--init SCORE.pth] [--vqgan VQGAN.ckpt] [--reference PATH]

Each ROOT is a folder of trajectory folders in the reference's layout (`images/%05d.jpg`,
`raw_labels.json`, optional `gripper_state.json`), as `tools/mcap_to_reference.py` writes
them and as the reference's `mini_train.py` takes them (`--colmap_data_folders`). The
reference's trainer (`Score_sde_trainer`) starts NCCL and moves everything to CUDA, so this
is a short loop of ours around the reference's own pieces:

- the data: its `SlamDataset` (`src/datasets/colmap_dataset.py`; `mini_train.py
  --sfm_method grabber_orbslam`), which draws a pair of frames 15 to 59 positions apart with
  the same gripper state and gives both images at 256x256 and their ray encodings;
- the networks: built by `tools/export_reference.py`'s `Networks` (imported, not copied), the
  same configuration `export --size` exports, its seeded random weights unless `--init` gives
  a checkpoint to start from; the frozen VQ-GAN from `--vqgan` or seeded random weights;
- each step as the trainer's `train_epoch` does it: encode both images with the VQ-GAN, pad
  the frequency-encoded rays to 56 channels, the reference's `loss_fn` (its denoising score
  matching loss on the first image conditioned on the second), backward, gradient norm
  clipped at 1, Adam at `--lr` (the reference's 2e-4) with its linear warm-up over `--warmup`
  steps (the reference's 5000; 0 by default here, since a few steps would otherwise train at
  nearly no rate), then its EMA (decay 0.999) updated.

After every step the loss on a fixed batch is printed beside the step's own: the same pairs
(drawn once, before training) with the same noise levels and noise each time, so the figure
moves only because the weights do. The run writes into RUN:

    score.pth      the trainer's checkpoint form: score_sde_model (its DistributedDataParallel
                   key names), ema, optimizer, epoch, total_iterations; what
                   `tools/export_reference.py export --checkpoint` loads (its EMA weights).
                   Not a point `mini_train.py` resumes from: it has no data sampler state
    vqgan.ckpt     {"state_dict": ...} as the reference's VQModel loads it (`--vqgan`)
    report.json    settings, per-step losses and times, what was read, which weights are random

Seeded (numpy for the reference's pair draws, torch for its noise): the same command gives
the same losses on the same machine. Then export and run dmdflow with it:

    python tools/export_reference.py export --checkpoint RUN/score.pth --vqgan RUN/vqgan.ckpt \\
        --pose-units metric --size reduced --out RUN/models

(`metric`: `SlamDataset` takes the poses of `raw_labels.json` as they are, so the model is
trained in the poses' own units; `synthesize` checks its `pose_units` against it.)
"""

import argparse
import bisect
import importlib
import importlib.util
import json
import os
import sys
import time
import types

EXIT_USAGE = 2
MIN_IMAGES = 30
HERE = os.path.dirname(os.path.abspath(__file__))
started = time.time()


def fail(message):
    print(f"finetune_reference: {message}", file=sys.stderr)
    sys.exit(EXIT_USAGE)


sys.path.insert(0, HERE)
import export_reference as er  # noqa: E402  (exits with the install hint when torch is missing)

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from PIL import Image  # noqa: E402

P = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV <-> OpenGL camera axes


class NotInstalled:
    """Stands in for a package the reference imports at the top of a file but that the
    pieces used here never call; fails loudly if anything does."""

    def __init__(self, what):
        self.what = what

    def __call__(self, *args, **kwargs):
        raise RuntimeError(f"{self.what} is not installed (the reference needs it for a path this tool does not take)")

    def __getattr__(self, name):
        raise RuntimeError(f"{self.what} is not installed (the reference needs it for a path this tool does not take)")


def training_pieces(ref):
    """The reference's SlamDataset, loss_fn, Score_sde_model and freq_enc, imported from its
    checkout. Its files import at the top scipy (COLMAP labels), TensorBoard (the trainer's
    writer), termcolor (its logger) and tqdm (the UMI dataset); where one is not installed, a
    stand-in takes that import alone."""
    if importlib.util.find_spec("scipy") is None:
        for name in ("scipy", "scipy.spatial", "scipy.spatial.transform"):
            sys.modules.setdefault(name, types.ModuleType(name))
        sys.modules["scipy.spatial.transform"].Rotation = NotInstalled("scipy")
    for package, name in (("termcolor", "colored"), ("tqdm", "tqdm")):
        if importlib.util.find_spec(package) is None:
            module = sys.modules.setdefault(package, types.ModuleType(package))
            setattr(module, name, NotInstalled(package))
    if importlib.util.find_spec("tensorboard") is None:
        board = types.ModuleType("torch.utils.tensorboard")
        board.SummaryWriter = NotInstalled("tensorboard")
        sys.modules["torch.utils.tensorboard"] = board
    src = os.path.abspath(os.path.join(ref.root, "src"))
    for name in ("datasets", "utils"):
        loaded = sys.modules.get(name)
        if loaded is not None and not os.path.abspath(getattr(loaded, "__file__", "") or "").startswith(src):
            fail(f"a package named `{name}` other than the reference's is already imported "
                 f"({loaded.__file__}); the reference's code imports its own by that name")
    with er.cpu_only_kernels():
        dataset_module = importlib.import_module("datasets.colmap_dataset")
        trainer_module = importlib.import_module("utils.trainers.Score_sde_trainer")
    for module in (dataset_module, trainer_module):
        if not os.path.abspath(module.__file__).startswith(src):
            fail(f"imported {module.__name__} from {module.__file__}, not from the reference at {src}")
    return dataset_module.SlamDataset, trainer_module.loss_fn, trainer_module.Score_sde_model, trainer_module.freq_enc


# --------------------------------------------------------------------------------------
# The data
# --------------------------------------------------------------------------------------
def trajectories(root):
    return sorted(os.path.join(root, f) for f in os.listdir(root)
                  if os.path.isfile(os.path.join(root, f, "raw_labels.json")))


def focal_length_of(root):
    """The focal length mcap_to_reference.py recorded for every trajectory under root."""
    found = {}
    for folder in trajectories(root):
        path = os.path.join(folder, "layout.json")
        if not os.path.isfile(path):
            fail(f"{folder} has no layout.json (not written by mcap_to_reference.py): give --focal-lengths")
        with open(path) as fh:
            found[folder] = float(json.load(fh)["focal_length"])
    values = sorted(set(found.values()))
    if not values:
        fail(f"{root}: no trajectory folder with a raw_labels.json")
    if len(values) > 1:
        fail(f"{root}: the trajectories have different focal lengths ({values}); the reference takes one per data "
             "folder: put them in separate folders or give --focal-lengths")
    return values[0]


def check_trajectory(folder):
    """What the reference's SlamDataset needs but does not check itself."""
    with open(os.path.join(folder, "raw_labels.json")) as fh:
        names = sorted(json.load(fh))
    if len(names) < MIN_IMAGES:
        # Every frame drawn needs a partner 15 to 59 positions away; below 30 images some have
        # none, and SlamDataset's draw fails on them (or, with gripper states, redraws).
        fail(f"{folder}: {len(names)} images; SlamDataset pairs frames 15 to 59 apart and needs at least {MIN_IMAGES}")
    with Image.open(os.path.join(folder, "images", names[0])) as im:
        width, height = im.size
    if height != 360:
        # colmap_dataset.py resizes other heights to 360 rows but crops with the original
        # width: the crop is empty or off-square.
        fail(f"{folder}: images are {width}x{height}; SlamDataset reads 360-row images only "
             "(export with tools/mcap_to_reference.py --height 360)")
    states_path = os.path.join(folder, "gripper_state.json")
    if os.path.isfile(states_path):
        with open(states_path) as fh:
            raw = json.load(fh)
        states = [int(raw[n]) for n in names if n in raw]
        if len(states) != len(names):
            fail(f"{folder}: gripper_state.json lacks some images (SlamDataset asserts every one is there)")
        # SlamDataset redraws until a frame in a non-negative state has a partner 15 to 60
        # positions away in the same state: make sure one exists.
        by_state = {}
        for i, state in enumerate(states):
            if state >= 0:
                by_state.setdefault(state, []).append(i)
        pairable = any(bisect.bisect_left(idx, i + 15) < bisect.bisect_right(idx, i + 60)
                       for idx in by_state.values() for i in idx)
        if not pairable:
            fail(f"{folder}: no two frames 15 or more apart share a gripper state: SlamDataset would draw forever")
    return {"folder": folder, "images": len(names), "width": width, "height": height,
            "gripper_state": os.path.isfile(states_path)}


def collate(items):
    return torch.utils.data.default_collate(items)


def prepare(nets, batch, freq_enc):
    """As Score_sde_trainer.train_epoch: both images through the frozen VQ-GAN, the ray
    encodings frequency-encoded and padded by one zero channel each side (56 channels)."""
    with torch.no_grad():
        encoded_a = nets.vqgan.encode(batch["im_a"])
        encoded_b = nets.vqgan.encode(batch["im_b"])
    rays = [F.pad(freq_enc(batch[k]), [0, 0, 0, 0, 1, 1, 0, 0])
            for k in ("camera_enc_ref", "camera_enc_a", "camera_enc_b")]
    return encoded_a, encoded_b, rays


def fixed_batch_loss(loss_fn, score_sde, prepared, seed):
    """The reference's loss on the fixed batch with the same noise every time: its t and z
    come from torch's global generator, seeded here and restored after."""
    state = torch.get_rng_state()
    try:
        torch.manual_seed(seed)
        with torch.no_grad():
            encoded_a, encoded_b, rays = prepared
            return float(loss_fn(score_sde, encoded_a, encoded_b, *rays))
    finally:
        torch.set_rng_state(state)


def ddp_key(key):
    """The trainer wraps both modules in DistributedDataParallel: `score_model.module.…`."""
    head, _, rest = key.partition(".")
    return f"{head}.module.{rest}"


def load_start(score_sde, path):
    """Score weights to start from: a checkpoint of the reference's trainer (`score_sde_model`,
    its DistributedDataParallel names or plain ones)."""
    state = torch.load(path, map_location="cpu")
    if "score_sde_model" not in state:
        fail(f"{path}: no `score_sde_model` (not a checkpoint of the reference's trainer)")
    plain = {}
    for key, value in state["score_sde_model"].items():
        parts = key.split(".")
        if len(parts) > 1 and parts[1] == "module":
            parts.pop(1)
        plain[".".join(parts)] = value
    score_sde.load_state_dict(plain)


def relative_pose_check(items, folder_poses):
    """The pose the reference conditions on (its `tform_a_relative`, Blender axes) against the
    same pair's pose from raw_labels.json read as OpenCV world_from_camera: P inv(W_b) W_a P.
    The pair is found by the absolute poses SlamDataset gives (`tform_a`, `tform_b`)."""
    worst = 0.0
    for item in items:
        raw = folder_poses[item["sequence_code"]]
        converted = [np.asarray(p) for p in raw["poses"]]

        def index_of(tform):
            return int(np.argmin([np.abs(c - np.asarray(tform)).max() for c in converted]))

        a, b = index_of(item["tform_a"]), index_of(item["tform_b"])
        w_a, w_b = np.asarray(raw["poses_orig"][a]), np.asarray(raw["poses_orig"][b])
        ours = P @ np.linalg.inv(w_b) @ w_a @ P
        worst = max(worst, float(np.abs(ours - np.asarray(item["tform_a_relative"])).max()))
    return worst


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--reference", default=os.environ.get("DMD_REFERENCE"),
                        help="checkout of the DMD diffusion repository (default: $DMD_REFERENCE)")
    parser.add_argument("--data", nargs="+", required=True,
                        help="folders of trajectory folders (mini_train.py's --colmap_data_folders)")
    parser.add_argument("--focal-lengths", nargs="+", type=float,
                        help="focal length in pixels per data folder (default: from each trajectory's layout.json)")
    parser.add_argument("--out", required=True)
    parser.add_argument("--size", choices=["full", "reduced"], default="reduced",
                        help="as tools/export_reference.py: reduced (nf 16, one block per level) or full")
    parser.add_argument("--steps", type=int, default=6)
    parser.add_argument("--batch", type=int, default=2, help="pairs per step")
    parser.add_argument("--eval-batch", type=int, default=2, help="pairs of the fixed batch")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--lr", type=float, default=2e-4)
    parser.add_argument("--warmup", type=int, default=0, help="linear warm-up steps (the reference's: 5000)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--init", help="score checkpoint to start from (score_sde_model), instead of random weights")
    parser.add_argument("--vqgan", help="the frozen VQ-GAN's checkpoint (state_dict), instead of random weights")
    args = parser.parse_args()
    if not args.reference:
        fail("no reference checkout given: pass --reference PATH or set DMD_REFERENCE")
    if args.steps < 1 or args.batch < 1 or args.eval_batch < 1:
        fail("--steps, --batch and --eval-batch must be at least 1")
    if args.focal_lengths is not None and len(args.focal_lengths) != len(args.data):
        fail(f"--focal-lengths gives {len(args.focal_lengths)} values for {len(args.data)} data folders")
    for path in [args.init, args.vqgan]:
        if path is not None and not os.path.isfile(path):
            fail(f"no such checkpoint: {path}")
    for root in args.data:
        if not os.path.isdir(root):
            fail(f"no such data folder: {root}")
    torch.set_num_threads(args.threads)
    focal_lengths = args.focal_lengths or [focal_length_of(root) for root in args.data]
    read = [check_trajectory(folder) for root in args.data for folder in trajectories(root)]
    if not read:
        fail("no trajectory folder with a raw_labels.json under " + ", ".join(args.data))

    ref = er.Reference(args.reference)
    SlamDataset, loss_fn, Score_sde_model, freq_enc = training_pieces(ref)
    imported = time.time() - started

    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    dataset = SlamDataset(args.data, focal_lengths)
    if len(dataset) == 0:
        fail("the reference's SlamDataset found no trajectory")
    built_at = time.time()
    nets = er.Networks(ref, args.size, vqgan_ckpt=args.vqgan, seed=args.seed)
    config = nets.config
    # The trainer's model: the score network and the ray downsampler, rays downsampled per call.
    sde = ref.sde_lib.VESDE(sigma_min=config.model.sigma_min, sigma_max=config.model.sigma_max,
                            N=config.model.num_scales)
    score_sde = Score_sde_model(nets.score_model, sde, nets.downsampler)
    if args.init:
        load_start(score_sde, args.init)
    nets.vqgan.eval()
    for p in nets.vqgan.parameters():
        p.requires_grad_(False)
    ema = ref.ExponentialMovingAverage(score_sde.parameters(), decay=0.999)
    optimizer = torch.optim.Adam(score_sde.parameters(), lr=args.lr)
    built = time.time() - built_at

    def draw(count, offset):
        return [dataset[(offset + i) % len(dataset)] for i in range(count)]

    fixed_items = draw(args.eval_batch, 0)
    fixed = prepare(nets, collate(fixed_items), freq_enc)
    eval_seed = args.seed + 1_000_003
    before = fixed_batch_loss(loss_fn, score_sde, fixed, eval_seed)
    print(f"fixed batch ({args.eval_batch} pairs, fixed noise) before training: loss {before:.6g}", flush=True)
    steps = []
    drawn = list(fixed_items)
    train_started = time.time()
    for step in range(1, args.steps + 1):
        t0 = time.time()
        items = draw(args.batch, step * args.batch)
        drawn.extend(items)
        encoded_a, encoded_b, rays = prepare(nets, collate(items), freq_enc)
        optimizer.zero_grad()
        loss = loss_fn(score_sde, encoded_a, encoded_b, *rays)
        loss.backward()
        lr = args.lr * min(step / args.warmup, 1.0) if args.warmup > 0 else args.lr
        for group in optimizer.param_groups:
            group["lr"] = lr
        torch.nn.utils.clip_grad_norm_(score_sde.parameters(), max_norm=1.0)
        optimizer.step()
        ema.update(score_sde.parameters())
        secs = time.time() - t0
        on_fixed = fixed_batch_loss(loss_fn, score_sde, fixed, eval_seed)
        steps.append({"step": step, "loss": float(loss.detach()), "fixed_batch_loss": on_fixed, "lr": lr,
                      "secs": secs})
        print(f"step {step}/{args.steps}: loss {float(loss.detach()):.6g}, fixed batch {on_fixed:.6g}, lr {lr:.3g}, "
              f"{secs:.2f} s", flush=True)
    train_secs = time.time() - train_started

    # The exported network runs the EMA weights: their loss on the fixed batch too.
    ema.store(score_sde.parameters())
    ema.copy_to(score_sde.parameters())
    after_ema = fixed_batch_loss(loss_fn, score_sde, fixed, eval_seed)
    ema.restore(score_sde.parameters())
    print(f"fixed batch with the EMA weights (what is exported): loss {after_ema:.6g}", flush=True)

    os.makedirs(args.out, exist_ok=True)
    checkpoint = os.path.join(args.out, "score.pth")
    vqgan_path = os.path.join(args.out, "vqgan.ckpt")
    torch.save({"epoch": 0, "total_iterations": args.steps, "optimizer": optimizer.state_dict(),
                "score_sde_model": {ddp_key(k): v for k, v in score_sde.state_dict().items()},
                "ema": ema.state_dict()}, checkpoint + ".partial")
    os.replace(checkpoint + ".partial", checkpoint)
    torch.save({"state_dict": nets.vqgan.state_dict()}, vqgan_path + ".partial")
    os.replace(vqgan_path + ".partial", vqgan_path)

    # The exporter must load exactly these weights: the EMA into the score network, and the
    # VQ-GAN (whose loader is not strict) key for key.
    loaded = er.Networks(ref, args.size, checkpoint, vqgan_path)
    trainable = [p for p in loaded.score_sde.parameters() if p.requires_grad]  # as the EMA keeps them
    if len(trainable) != len(ema.shadow_params):
        fail("the exporter's score network does not have the parameters of the one trained")
    score_diff = max(float((a.detach() - b).abs().max()) for a, b in zip(trainable, ema.shadow_params))
    # Parameters the EMA skips (the fixed Fourier projection) load from score_sde_model.
    theirs_score, ours_score = loaded.score_sde.state_dict(), score_sde.state_dict()
    frozen = [n for n, p in score_sde.named_parameters() if not p.requires_grad]
    score_diff = max([score_diff] + [float((theirs_score[n] - ours_score[n]).abs().max()) for n in frozen])
    ours = nets.vqgan.state_dict()
    theirs = loaded.vqgan.state_dict()
    if ours.keys() != theirs.keys():
        fail("the exporter's VQ-GAN does not have the keys of the one trained with")
    vqgan_diff = max(float((ours[k].float() - theirs[k].float()).abs().max()) for k in ours)
    print(f"exporter loads the checkpoint: score (EMA) max |diff| {score_diff:.3g}, VQ-GAN {vqgan_diff:.3g}")

    poses = {folder: {"poses": d["poses"], "poses_orig": d["poses_orig"]} for folder, d in dataset.poses.items()}
    record = {
        "generator": "tools/finetune_reference.py",
        "reference": os.path.abspath(args.reference),
        "size": args.size,
        "parameters": {"score": er.count(score_sde), "vqgan": er.count(nets.vqgan)},
        "weights": {
            "score_start": os.path.abspath(args.init) if args.init else
            f"random: tools/export_reference.py's seeded weights, seed {args.seed}",
            "vqgan": os.path.abspath(args.vqgan) if args.vqgan else
            f"random and frozen: tools/export_reference.py's seeded weights, seed {args.seed + 1} "
            "(no VQ-GAN weights given; the reference fine-tunes with the pre-trained RealEstate10K VQ-GAN)",
        },
        "settings": {"steps": args.steps, "batch": args.batch, "eval_batch": args.eval_batch, "seed": args.seed,
                     "lr": args.lr, "warmup": args.warmup, "grad_clip": 1.0, "ema_decay": 0.999,
                     "threads": args.threads},
        "data": [{"root": os.path.abspath(r), "focal_length": f} for r, f in zip(args.data, focal_lengths)],
        "trajectories": read,
        # What the reference's SlamDataset read, per trajectory: image names, the poses as in
        # raw_labels.json (poses_orig) and its gripper states.
        "dataset": [{"folder": folder, "imgs": d["imgs"], "poses_orig": [np.asarray(p).tolist() for p in d["poses_orig"]],
                     "gripper_state": d.get("gripper_state"), "focal_length": d["focal_length"]}
                    for folder, d in dataset.poses.items()],
        "relative_pose_max_abs_diff": relative_pose_check(drawn, poses),
        # SlamDataset takes raw_labels.json's translations as they are: what to export with.
        "pose_units": "metric",
        "fixed_batch_loss_before": before,
        "fixed_batch_loss_after_ema": after_ema,
        "steps": steps,
        "exporter_load_max_abs_diff": {"score_ema": score_diff, "vqgan": vqgan_diff},
        "checkpoint": os.path.abspath(checkpoint),
        "vqgan_checkpoint": os.path.abspath(vqgan_path),
        "timings_secs": {"imports": imported, "build": built, "train": train_secs,
                         "total": time.time() - started},
    }
    with open(os.path.join(args.out, "report.json"), "w") as fh:
        json.dump(record, fh, indent=1)
        fh.write("\n")
    print(f"wrote {checkpoint}, {vqgan_path} and report.json ({time.time() - started:.1f} s in all); export with\n"
          f"  python tools/export_reference.py export --checkpoint {checkpoint} --vqgan {vqgan_path} "
          f"--pose-units metric --size {args.size} --out {os.path.join(args.out, 'models')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
