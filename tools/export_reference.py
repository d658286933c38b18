#!/usr/bin/env python3
"""Export the DMD reference view-synthesis model to ONNX in dmdflow's contract v2.

Usage:
    python tools/export_reference.py export --out DIR [--reference PATH]
        (--checkpoint SCORE.pth --vqgan VQGAN.ckpt --pose-units metric|trajectory-scale
         | --random-weights SEED [--pose-units ...])
        [--size full|reduced] [--check-steps N]
    python tools/export_reference.py sample --models DIR --image RGB.raw --pose M00,M01,...,M33
        --length-unit S --focal-y F --steps N --seed SEED --out TRACE.json

`export` builds the networks from the reference's own code and configuration (a checkout of
the DMD diffusion repository, `--reference PATH` or the environment variable
`DMD_REFERENCE`), loads the fine-tuned checkpoint's EMA weights the way its sampler
(`src/scripts/sample-imgs-multi.py`) does, or seeds random weights when none are given, and
writes `encoder.onnx`, `score.onnx`, `decoder.onnx` and `models.json` into DIR. `score.onnx`
records in its metadata the pose units the checkpoint was trained with (`dmdflow.pose_units`,
with `dmdflow.pose_scale` in words), which dmdflow's `synthesize` checks against the graph's
`pose_units`: `metric` for a model fine-tuned on `raw_labels.json` folders (the reference's
`SlamDataset`, `mini_train.py --sfm_method grabber_orbslam`, which takes the poses as they
are), `trajectory-scale` for one fine-tuned with its COLMAP dataset (which divides every
translation by the trajectory's scale). A checkpoint does not say which: `--pose-units` is
required with `--checkpoint`; random weights are trained on nothing and get `metric`, the
graphs' default, unless it is given. It then checks
itself: every exported model against PyTorch on fixed inputs (max abs difference, bounded),
and one image sampled end to end from the ONNX models against the reference's own predictor
and corrector with the same noise. The figures are printed and written to `models.json`.

`sample` runs the reference's own sampling steps (its `Score_sde_model` predictor and
corrector, in its sampler's order) on one source image with noise from a SplitMix64 stream
(the one dmdflow draws per view), and writes every step's latents and the decoded image, so
dmdflow's output can be compared with the reference's step by step.

Contract v2 (schemas/models.md): the score model takes `x` [N,4,32,32], `sigma` [N], `cond`
[N,4,32,32] (the source latent), `pose` [N,4,4] (the target camera in the source camera,
OpenGL axes, translation in the model's units) and `focal_y` [N]; the ray conditioning is
built inside the graph as the reference builds it: `rel_camera_ray_encoding` at 128x128 for
the identity, the pose and its inverse, `freq_enc`, padded to 56 channels, the reference's
ray downsampler, then `NCSNpp_dual` with the source latent at sigma 0.01.

Runs on the CPU with PyTorch (tests/requirements-torch.txt); the reference's custom CUDA
kernels are never built: their plain PyTorch paths are the ones its code takes on the CPU.
"""

import argparse
import contextlib
import functools
import hashlib
import importlib.util
import json
import math
import os
import sys
import time
import types

import numpy as np

EXIT_USAGE = 2
CONTRACT_VERSION = 2
OPSET = 18
RAY_SIZE = 128  # the reference's ray maps are 128x128 (its datasets' and sampler's im_size)
COND_SIGMA = 0.01  # the reference conditions on the source latent as if at sigma 0.01
LATENT = (4, 32, 32)


def fail(message):
    print(f"export_reference: {message}", file=sys.stderr)
    sys.exit(EXIT_USAGE)


try:
    import torch
    import torch.nn.functional as F
except ImportError:
    fail("PyTorch is missing. It is needed only by this tool and its tests: "
         "`.venv/bin/pip install -r tests/requirements-torch.txt` (the PyPI wheel with its CUDA "
         "dependency wheels, several GB; it runs on the CPU).")


# --------------------------------------------------------------------------------------
# Loading the reference's code from its checkout
# --------------------------------------------------------------------------------------
class Reference:
    """The reference's modules, imported from a checkout of its repository."""

    def __init__(self, root):
        src = os.path.join(root, "src")
        needed = ["models/score_sde/ncsnpp_dual.py", "models/vqgan/vqgan.py",
                  "utils/camera_tools.py", "utils/score_tools.py", "models/score_sde/configs/LDM.py"]
        missing = [n for n in needed if not os.path.isfile(os.path.join(src, n))]
        if missing:
            fail(f"no reference checkout at {root}: missing {', '.join('src/' + m for m in missing)}. "
                 "Point --reference or DMD_REFERENCE at a checkout of the DMD diffusion repository "
                 "(in this project: ../shared/third_party/dmd_diffusion).")
        self.root = root
        if src not in sys.path:
            sys.path.insert(0, src)
        # `score_tools` imports the pudb debugger at the top and never calls it; without pudb
        # installed an empty module stands in for that import alone.
        if importlib.util.find_spec("pudb") is None:
            sys.modules.setdefault("pudb", types.ModuleType("pudb"))
        with cpu_only_kernels():
            from models.score_sde.ncsnpp_dual import NCSNpp_dual
            from models.score_sde import sde_lib
            from models.score_sde.configs.LDM import LDM_config
            from models.score_sde.ema import ExponentialMovingAverage
            from models.score_sde.layerspp import ResnetBlockBigGANpp
            from models.vqgan.vqgan import VQModel
            from models.vqgan.configs.vqgan_32_4 import vqgan_32_4_config
        self.NCSNpp_dual = NCSNpp_dual
        self.sde_lib = sde_lib
        self.LDM_config = LDM_config
        self.ExponentialMovingAverage = ExponentialMovingAverage
        self.ResnetBlockBigGANpp = ResnetBlockBigGANpp
        self.VQModel = VQModel
        self.vqgan_config = vqgan_32_4_config
        # `utils/__init__.py` also imports a terminal-colour logger; load the two helper
        # files themselves instead of the package.
        self.camera_tools = load_file("dmd_reference_camera_tools", os.path.join(src, "utils/camera_tools.py"))
        self.score_tools = load_file("dmd_reference_score_tools", os.path.join(src, "utils/score_tools.py"))


def load_file(name, path):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@contextlib.contextmanager
def cpu_only_kernels():
    """Import the reference without compiling its CUDA kernels.

    Its `op` package JIT-compiles two CUDA extensions at import (`cpp_extension.load`); on the
    CPU its `upfirdn2d` takes the plain PyTorch path and the fused activation is unused by the
    score model, so the compiled modules are replaced by a placeholder that fails if touched.
    """
    from torch.utils import cpp_extension

    class NotBuilt:
        def __init__(self, name):
            self.name = name

        def __getattr__(self, attr):
            raise RuntimeError(f"the reference's CUDA kernel `{self.name}` is not built (CPU export only)")

    original = cpp_extension.load
    cpp_extension.load = lambda name, *a, **k: NotBuilt(name)
    try:
        yield
    finally:
        cpp_extension.load = original


# --------------------------------------------------------------------------------------
# Building the reference's networks
# --------------------------------------------------------------------------------------
def score_config(ref, size):
    config = ref.LDM_config()
    if size == "reduced":
        # Same structure (4 levels, attention and cross-attention at 32, 16, 8, 4, the fixed
        # 128/256-channel conditioning pyramid), fewer channels and one block per level.
        config.model.nf = 16
        config.model.num_res_blocks = 1
    return config


def vqgan_config(ref, size, ckpt):
    config = dict(ref.vqgan_config)
    config["ddconfig"] = dict(config["ddconfig"])
    config["ckpt_path"] = ckpt
    if size == "reduced":
        config["ddconfig"]["ch"] = 32
        config["ddconfig"]["num_res_blocks"] = 1
    return config


def ray_downsampler(ref):
    # As the reference's sampler builds it (sample-imgs-multi.py).
    block = functools.partial(ref.ResnetBlockBigGANpp, act=torch.nn.SiLU(), dropout=False, fir=True,
                              fir_kernel=[1, 3, 3, 1], init_scale=0, skip_rescale=True, temb_dim=None)
    return torch.nn.Sequential(block(in_ch=56, out_ch=128, down=True), block(in_ch=128, out_ch=128, down=True))


def seeded_weights(module, seed):
    """Replace every trainable weight with seeded normals of a width-aware scale.

    The reference initialises its output layers at 1e-10 (init_scale 0), which would make
    a random network's score nearly constant; these weights make every layer count, so the
    parity check sees the whole network.
    """
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in module.named_parameters():
            if not p.requires_grad:
                continue  # fixed buffers such as the Fourier projection keep their own init
            if p.dim() >= 2:
                fan_in = p[0].numel() if p.shape[0] != 1 else p.numel()
                if name.endswith(".W"):  # NIN weights are [in, out]
                    fan_in = p.shape[0]
                p.copy_(torch.randn(p.shape, generator=gen) / math.sqrt(fan_in))
            elif "GroupNorm" in name or "group_norm" in name or "norm" in name.lower():
                p.copy_((1.0 if name.endswith("weight") else 0.0) + 0.1 * torch.randn(p.shape, generator=gen))
            else:
                p.copy_(0.05 * torch.randn(p.shape, generator=gen))


class Networks:
    """The reference's VQ-GAN, score model and ray downsampler, weights loaded."""

    def __init__(self, ref, size, checkpoint=None, vqgan_ckpt=None, seed=None, steps=500):
        torch.manual_seed(0 if seed is None else seed)
        self.config = score_config(ref, size)
        self.vqgan = ref.VQModel(**vqgan_config(ref, size, vqgan_ckpt)).eval()
        score_model = ref.NCSNpp_dual(self.config)
        self.sde = ref.sde_lib.VESDE(sigma_min=self.config.model.sigma_min,
                                     sigma_max=self.config.model.sigma_max, N=steps)
        downsampler = ray_downsampler(ref)
        self.score_sde = ref.score_tools.Score_sde_model(score_model, self.sde, downsampler,
                                                         rays_require_downsample=False, rays_as_list=True)
        if checkpoint is not None:
            # As the reference's sampler: drop DataParallel's `module`, load, then the EMA.
            state = torch.load(checkpoint, map_location="cpu")
            adapted = {}
            for key, value in state["score_sde_model"].items():
                parts = key.split(".")
                if parts[1] == "module":
                    parts.pop(1)
                adapted[".".join(parts)] = value
            self.score_sde.load_state_dict(adapted)
            ema = ref.ExponentialMovingAverage(self.score_sde.parameters(), decay=0.999)
            ema.load_state_dict(state["ema"])
            ema.copy_to(self.score_sde.parameters())
        else:
            seeded_weights(self.score_sde, seed)
            if vqgan_ckpt is None:
                seeded_weights(self.vqgan, seed + 1)
        self.score_sde.eval()
        self.ref = ref

    @property
    def score_model(self):
        return self.score_sde.score_model

    @property
    def downsampler(self):
        return self.score_sde.ray_downsampler


# --------------------------------------------------------------------------------------
# The exported graphs
# --------------------------------------------------------------------------------------
def ray_encoding(pose, focal_y, size=RAY_SIZE):
    """Torch form of the reference's `rel_camera_ray_encoding`, batched: [N,4,4], [N] -> [N,6,S,S].

    Pixel centres on a [-1, 1] grid scaled by 1/(2 focal_y), rays (x, -y, -1) rotated by the
    pose and normalised, then the camera centre repeated: checked against the reference's
    numpy function by `export` (max abs difference in models.json).
    """
    grid = torch.linspace(-1.0, 1.0, size)
    y, x = torch.meshgrid(grid, grid, indexing="ij")
    max_pos = (0.5 / focal_y).reshape(-1, 1, 1)
    xs = x[None] * max_pos
    pix = torch.stack([xs, -y[None] * max_pos, -torch.ones_like(xs)], 1)
    flat = pix.reshape(pix.shape[0], 3, size * size)
    rays = torch.matmul(pose[:, :3, :3], flat)
    rays = rays / torch.sqrt(torch.sum(rays * rays, dim=1, keepdim=True))
    rays = rays.reshape(-1, 3, size, size)
    centre = pose[:, :3, 3].reshape(-1, 3, 1, 1).expand(-1, 3, size, size)
    return torch.cat([rays, centre], 1)


def rigid_inverse(pose):
    rot_t = pose[:, :3, :3].transpose(1, 2)
    t = -torch.matmul(rot_t, pose[:, :3, 3:4])
    bottom = pose[:, 3:4, :]
    return torch.cat([torch.cat([rot_t, t], 2), bottom], 1)


class ScoreV2(torch.nn.Module):
    """Contract v2: the reference's conditioning and score model in one graph."""

    def __init__(self, nets):
        super().__init__()
        self.score_model = nets.score_model
        self.downsampler = nets.downsampler
        self.freq_enc = nets.ref.camera_tools.freq_enc

    def conditioning(self, pose, focal_y):
        eye = torch.eye(4).reshape(1, 4, 4).expand_as(pose)
        maps = [ray_encoding(p, focal_y) for p in (eye, pose, rigid_inverse(pose))]
        # freq_enc then one zero channel each side (56 channels), as the reference pads them.
        feats = [F.pad(self.freq_enc(m), [0, 0, 0, 0, 1, 1, 0, 0]) for m in maps]
        n = pose.shape[0]
        down = self.downsampler(torch.cat(feats, 0))
        return down[:n], down[n:2 * n], down[2 * n:]

    def forward(self, x, sigma, cond, pose, focal_y):
        ref, a, b = self.conditioning(pose, focal_y)
        score_a, _ = self.score_model(x, cond, sigma, torch.ones_like(sigma) * COND_SIGMA, ref, a, b)
        return score_a


class Encoder(torch.nn.Module):
    def __init__(self, nets):
        super().__init__()
        self.vqgan = nets.vqgan

    def forward(self, image):
        return self.vqgan.encode(image)


class Decoder(torch.nn.Module):
    """The reference's `VQModel.decode`, its nearest-code lookup as a gather.

    The reference builds a one-hot matrix [pixels, codes] and multiplies it by the codebook;
    picking the row by its index gives the same values without a 4096x16384 tensor.
    """

    def __init__(self, nets):
        super().__init__()
        self.vqgan = nets.vqgan

    def forward(self, latent):
        q = self.vqgan.quantize
        z = latent.permute(0, 2, 3, 1)
        flat = z.reshape(-1, q.e_dim)
        codes = q.embedding.weight
        d = torch.sum(flat ** 2, dim=1, keepdim=True) + torch.sum(codes ** 2, dim=1) - 2 * torch.matmul(flat, codes.t())
        chosen = codes[torch.argmin(d, dim=1)]
        z_q = chosen.reshape(z.shape).permute(0, 3, 1, 2)
        return self.vqgan.decoder(self.vqgan.post_quant_conv(z_q))


# --------------------------------------------------------------------------------------
# Noise: the SplitMix64 stream dmdflow draws per view
# --------------------------------------------------------------------------------------
MASK64 = (1 << 64) - 1


class SplitMix64:
    """SplitMix64 with Box-Muller normals (cosine half), as dmdflow's `sim::rng::SplitMix64`."""

    def __init__(self, seed):
        self.state = seed & MASK64

    def next_u64(self):
        self.state = (self.state + 0x9E3779B97F4A7C15) & MASK64
        z = self.state
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK64
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK64
        return z ^ (z >> 31)

    def uniform(self):
        return (self.next_u64() >> 11) * (2.0 ** -53)

    def normals(self, shape):
        n = int(np.prod(shape))
        out = np.empty(n, np.float64)
        for k in range(n):
            u1 = 1.0 - self.uniform()
            u2 = self.uniform()
            out[k] = math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)
        return out.reshape(shape)


@contextlib.contextmanager
def noise_from(rng):
    """Make torch.randn / randn_like (what the reference's sampler draws with) read `rng`."""
    randn, randn_like = torch.randn, torch.randn_like

    def draw(*shape, **_):
        shape = tuple(shape[0]) if len(shape) == 1 and isinstance(shape[0], (tuple, list, torch.Size)) else shape
        return torch.from_numpy(rng.normals(shape).astype(np.float32))

    torch.randn = draw
    torch.randn_like = lambda x, **_: draw(tuple(x.shape))
    try:
        yield
    finally:
        torch.randn, torch.randn_like = randn, randn_like


# --------------------------------------------------------------------------------------
# The reference's sampling, step by step
# --------------------------------------------------------------------------------------
def model_pose(opencv_pose, length_unit):
    """The reference's pose input: P T P (P = diag(1, -1, -1, 1)), translation / s."""
    p = np.diag([1.0, -1.0, -1.0, 1.0])
    pose = p @ np.asarray(opencv_pose, np.float64).reshape(4, 4) @ np.linalg.inv(p)
    pose[:3, 3] /= length_unit
    return pose


def reference_sample(nets, source_rgb, pose, focal_y, steps, seed):
    """Sample one view as the reference's `sample-imgs-multi.py` does, tracing every step.

    Conditioning from the reference's numpy ray encoding and `freq_enc`, its ray downsampler;
    per step its `reverse_diffusion_predictor`, then its `langevin_corrector`; the corrector's
    last mean decoded by its VQ-GAN, quantised as it quantises (clip, truncate).
    """
    ref = nets.ref
    sde = ref.sde_lib.VESDE(sigma_min=nets.config.model.sigma_min, sigma_max=nets.config.model.sigma_max, N=steps)
    score_sde = ref.score_tools.Score_sde_model(nets.score_model, sde, nets.downsampler,
                                                rays_require_downsample=False, rays_as_list=True)
    # As the sampler: its Score_modifier feeds the network from the per-view lists.
    score_sde.score_model = ref.score_tools.Score_modifier(nets.score_model, max_batch_size=16)
    rng = SplitMix64(seed)
    trace = []
    with torch.no_grad(), noise_from(rng):
        im = torch.Tensor(source_rgb.astype(np.float32).transpose(2, 0, 1) / 127.5 - 1).unsqueeze(0)
        cond = [[nets.vqgan.encode(im)]]
        encodings = []
        for tform in (np.eye(4), pose, np.linalg.inv(pose)):
            enc = torch.Tensor(ref.camera_tools.rel_camera_ray_encoding(tform, RAY_SIZE, focal_y)).unsqueeze(0)
            # Per view a list of conditioning views, as the sampler's ff_refs / ff_as / ff_bs.
            encodings.append([[nets.downsampler(F.pad(ref.camera_tools.freq_enc(enc), [0, 0, 0, 0, 1, 1, 0, 0]))]])
        ff_ref, ff_a, ff_b = encodings
        x = sde.prior_sampling((1,) + LATENT)
        timesteps = torch.linspace(sde.T, 1e-5, sde.N)
        for i in range(sde.N):
            vec_t = torch.ones(1) * timesteps[i]
            x, p_mean = score_sde.reverse_diffusion_predictor(x, cond, vec_t, ff_ref, ff_a, ff_b)
            p_x = x
            x, c_mean = score_sde.langevin_corrector(x, cond, vec_t, ff_ref, ff_a, ff_b)
            _, std = sde.marginal_prob(x, vec_t)
            trace.append({"step": i + 1, "sigma": float(std[0]),
                          "predictor_mean": p_mean.reshape(-1).tolist(), "predictor_x": p_x.reshape(-1).tolist(),
                          "corrector_mean": c_mean.reshape(-1).tolist(), "corrector_x": x.reshape(-1).tolist()})
        decoded = nets.vqgan.decode(c_mean)
        image = torch.clip((decoded / 2 + 0.5).permute(0, 2, 3, 1) * 255.0, 0, 255).type(torch.uint8).numpy()[0]
    return trace, image


def onnx_sample(sessions, source_rgb, pose, focal_y, steps, seed, snr=0.075):
    """The same sampling on the exported ONNX models, written from the description of the
    reference's order (predictor, corrector, decode the corrector's mean), for the self-check."""
    enc, score, dec = sessions
    rng = SplitMix64(seed)
    im = (source_rgb.astype(np.float32).transpose(2, 0, 1) / 127.5 - 1)[None]
    cond = enc.run(None, {"image": im})[0]
    smin, smax = 0.01, 378.0
    x = rng.normals((1,) + LATENT) * smax
    ts = np.linspace(1.0, 1e-5, steps)
    table = np.exp(np.linspace(np.log(smin), np.log(smax), steps))
    feeds = {"cond": cond, "pose": pose[None].astype(np.float32), "focal_y": np.array([focal_y], np.float32)}

    def s(x, sigma):
        return score.run(None, {"x": x.astype(np.float32), "sigma": np.array([sigma], np.float32), **feeds})[0].astype(np.float64)

    for i in range(steps):
        sigma = smin * (smax / smin) ** ts[i]
        idx = steps - 1 - i
        g = math.sqrt(table[idx] ** 2 - (table[idx - 1] ** 2 if idx > 0 else 0.0))
        x = x + g * g * s(x, sigma)
        x = x + g * rng.normals(x.shape)
        grad = s(x, sigma)
        z = rng.normals(x.shape)
        step = 2 * (snr * np.linalg.norm(z) / np.linalg.norm(grad)) ** 2
        mean = x + step * grad
        x = mean + math.sqrt(2 * step) * z
    image = dec.run(None, {"latent": mean.astype(np.float32)})[0]
    return np.clip((image[0].transpose(1, 2, 0) + 1) * 127.5, 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------------------
# export
# --------------------------------------------------------------------------------------
def test_pose():
    """A fixed perturbation: 3 cm along a skewed direction, 8 degrees about a tilted axis."""
    axis = np.array([0.3, -0.5, 0.8])
    axis /= np.linalg.norm(axis)
    angle = math.radians(8.0)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rot = np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k
    pose = np.eye(4)
    pose[:3, :3] = rot
    pose[:3, 3] = 0.03 * np.array([0.6, -0.3, 0.74]) / np.linalg.norm([0.6, -0.3, 0.74])
    return pose


def test_image():
    """A smooth colour pattern with edges, 256x256 RGB8 (deterministic)."""
    v, u = np.mgrid[0:256, 0:256].astype(np.float64)
    r = 127.5 + 100 * np.sin(u / 23.0) * np.cos(v / 31.0)
    g = 127.5 + 90 * np.cos((u + v) / 41.0)
    b = np.where((u - 128) ** 2 + (v - 110) ** 2 < 60 ** 2, 220.0, 40.0)
    return np.clip(np.stack([r, g, b], -1), 0, 255).astype(np.uint8)


def export_onnx(module, args, path, inputs, outputs):
    """torch.export (the dynamo exporter) with a dynamic batch, one self-contained file.

    The TorchScript exporter cannot trace the reference's score model (it looks up its
    conditioning pyramid by a traced shape); torch.export keeps the spatial sizes static and
    only the batch symbolic. The example batch is 2, since export specialises a batch of 1.
    """
    batch = torch.export.Dim("batch", min=1, max=1024)
    dynamic = {name: {0: batch} for name in inputs}
    with torch.no_grad():
        program = torch.onnx.export(module.eval(), args, dynamo=True, opset_version=OPSET, input_names=inputs,
                                    output_names=outputs, dynamic_shapes=dynamic, external_data=False,
                                    optimize=True)
        program.save(path, external_data=False)


# What one unit of the score network's pose translation is, per `--pose-units`, in the
# reference's own terms (schemas/models.md): `synthesize` shows it when it refuses a graph.
POSE_UNITS_KEY = "dmdflow.pose_units"
POSE_SCALE_KEY = "dmdflow.pose_scale"
POSE_SCALES = {
    "metric": "1: the poses' own unit, unscaled (the reference's SlamDataset on raw_labels.json; "
              "metres for ORB-SLAM3 with an IMU)",
    "trajectory-scale": "s: each trajectory's largest adjacent-frame camera step (the reference's "
                        "COLMAP dataset divides every translation by it)",
}


def record_pose_units(path, units, trained):
    """Writes the pose units into the ONNX file's metadata (in place)."""
    import onnx
    model = onnx.load(path)
    kept = [p for p in model.metadata_props if p.key not in (POSE_UNITS_KEY, POSE_SCALE_KEY)]
    del model.metadata_props[:]
    model.metadata_props.extend(kept)
    scale = POSE_SCALES[units] if trained else POSE_SCALES[units] + "; random weights, trained on nothing"
    for key, value in ((POSE_UNITS_KEY, units), (POSE_SCALE_KEY, scale)):
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(model, path)
    return {"units": units, "scale": scale}


def sha256(path):
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def open_sessions(out):
    import onnxruntime as ort
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 2
    return [ort.InferenceSession(os.path.join(out, f), opts, providers=["CPUExecutionProvider"])
            for f in ("encoder.onnx", "score.onnx", "decoder.onnx")]


def bounded(name, diff, scale, rtol):
    limit = rtol * max(scale, 1e-6)
    ok = diff <= limit
    print(f"  {name}: max |onnx - torch| = {diff:.3g} (largest |value| {scale:.3g}; bound {limit:.3g}) "
          f"{'ok' if ok else 'TOO LARGE'}")
    return {"max_abs_diff": diff, "max_abs_value": scale, "bound": limit, "ok": bool(ok)}


def self_check(nets, out, check_steps, seed):
    print("self-check (ONNX Runtime, CPU, against PyTorch):")
    enc, score, dec = open_sessions(out)
    gen = torch.Generator().manual_seed(1234)
    figures = {}
    with torch.no_grad():
        image = torch.rand((2, 3, 256, 256), generator=gen) * 2 - 1
        want = nets.vqgan.encode(image).numpy()
        got = enc.run(None, {"image": image.numpy()})[0]
        figures["encoder"] = bounded("encoder", float(np.abs(got - want).max()), float(np.abs(want).max()), 1e-4)

        poses = np.stack([model_pose(test_pose(), 1.0), model_pose(np.linalg.inv(test_pose()), 0.5)]).astype(np.float32)
        focal = np.array([0.727, 0.9], np.float32)
        x = torch.randn((2,) + LATENT, generator=gen) * torch.tensor([30.0, 0.5]).reshape(2, 1, 1, 1)
        sigma = torch.tensor([30.0, 0.5])
        cond = torch.from_numpy(want)
        wrapper = ScoreV2(nets)
        # The in-graph ray encoding against the reference's numpy function.
        rays = ray_encoding(torch.from_numpy(poses), torch.from_numpy(focal)).numpy()
        theirs = np.stack([nets.ref.camera_tools.rel_camera_ray_encoding(p.astype(np.float64), RAY_SIZE, float(f))
                           for p, f in zip(poses, focal)])
        figures["ray_encoding"] = bounded("ray encoding vs rel_camera_ray_encoding",
                                          float(np.abs(rays - theirs).max()), float(np.abs(theirs).max()), 1e-5)
        # The whole conditioning path, as the reference's sampler runs it (one view at a time).
        want_score = []
        for b in range(2):
            feats = []
            for tform in (np.eye(4), poses[b].astype(np.float64), np.linalg.inv(poses[b].astype(np.float64))):
                enc_b = torch.Tensor(nets.ref.camera_tools.rel_camera_ray_encoding(tform, RAY_SIZE, float(focal[b]))).unsqueeze(0)
                feats.append(nets.downsampler(F.pad(nets.ref.camera_tools.freq_enc(enc_b), [0, 0, 0, 0, 1, 1, 0, 0])))
            cond_std = torch.ones(1) * COND_SIGMA
            sa, _ = nets.score_model(x[b:b + 1], cond[b:b + 1], sigma[b:b + 1], cond_std, *feats)
            want_score.append(sa.numpy())
        want_score = np.concatenate(want_score)
        got_score = score.run(None, {"x": x.numpy(), "sigma": sigma.numpy(), "cond": want, "pose": poses, "focal_y": focal})[0]
        # 1e-3 of the largest value, not 1e-4 as the other models: ONNX Runtime's score differs
        # from PyTorch's by about 4e-4 at sigma 0.5 whatever the weights (seeded random: 5e-5
        # of the largest value; a few fine-tuning steps, whose scores are smaller: 1.03e-4),
        # with its graph optimisations off as well, while each side agrees with itself across
        # threads and batches to 6e-6. Consistent with its InstanceNormalization (the exported
        # GroupNorm) losing precision where the mean is large against the spread. The
        # end-to-end check below bounds what reaches an image.
        figures["score"] = bounded("score (batch 2, per-view reference conditioning)",
                                   float(np.abs(got_score - want_score).max()), float(np.abs(want_score).max()), 1e-3)

        latent = torch.from_numpy(want)
        want_img = nets.vqgan.decode(latent).numpy()
        got_img = dec.run(None, {"latent": want})[0]
        figures["decoder"] = bounded("decoder vs VQModel.decode", float(np.abs(got_img - want_img).max()),
                                     float(np.abs(want_img).max()), 1e-4)

    source = test_image()
    pose = model_pose(test_pose(), 1.0)
    started = time.time()
    _, ref_image = reference_sample(nets, source, pose, 0.727, check_steps, seed=99)
    onnx_image = onnx_sample((enc, score, dec), source, pose, 0.727, check_steps, seed=99)
    worst = int(np.abs(ref_image.astype(int) - onnx_image.astype(int)).max())
    mean = float(np.abs(ref_image.astype(int) - onnx_image.astype(int)).mean())
    ok = worst <= 2
    print(f"  end to end ({check_steps} predictor-corrector steps, one 256x256 view): "
          f"max |onnx - reference| = {worst} levels, mean {mean:.3g} {'ok' if ok else 'TOO LARGE'} "
          f"({time.time() - started:.1f} s)")
    figures["end_to_end"] = {"steps": check_steps, "max_abs_diff_levels": worst, "mean_abs_diff_levels": mean,
                             "bound_levels": 2, "ok": ok}
    return figures


def count(module):
    return int(sum(p.numel() for p in module.parameters()))


def cmd_export(args):
    ref = Reference(args.reference)
    if (args.checkpoint is None) == (args.random_weights is None):
        fail("give either --checkpoint (with --vqgan) or --random-weights SEED")
    if args.checkpoint is not None and args.vqgan is None:
        fail("--checkpoint needs --vqgan (the frozen VQ-GAN checkpoint the score model was trained with)")
    if args.checkpoint is not None and args.pose_units is None:
        fail("--checkpoint needs --pose-units: metric for a model fine-tuned on raw_labels.json folders "
             "(the reference's SlamDataset, --sfm_method grabber_orbslam; tools/finetune_reference.py), "
             "trajectory-scale for one fine-tuned with its COLMAP dataset (--sfm_method colmap)")
    for path in (args.checkpoint, args.vqgan):
        if path is not None and not os.path.isfile(path):
            fail(f"no such checkpoint: {path}")
    torch.set_num_threads(max(1, min(4, os.cpu_count() or 1)))
    started = time.time()
    nets = Networks(ref, args.size, args.checkpoint, args.vqgan, args.random_weights)
    os.makedirs(args.out, exist_ok=True)
    print(f"building the reference's networks ({args.size}): score {count(nets.score_sde):,} parameters "
          f"(ray downsampler included), VQ-GAN {count(nets.vqgan):,}")
    export_onnx(Encoder(nets), (torch.zeros(2, 3, 256, 256),), os.path.join(args.out, "encoder.onnx"),
                ["image"], ["latent"])
    export_onnx(ScoreV2(nets), (torch.zeros((2,) + LATENT), torch.ones(2), torch.zeros((2,) + LATENT),
                                torch.eye(4).reshape(1, 4, 4).repeat(2, 1, 1), torch.ones(2) * 0.7),
                os.path.join(args.out, "score.onnx"), ["x", "sigma", "cond", "pose", "focal_y"], ["score"])
    export_onnx(Decoder(nets), (torch.zeros((2,) + LATENT),), os.path.join(args.out, "decoder.onnx"),
                ["latent"], ["image"])
    pose_units = record_pose_units(os.path.join(args.out, "score.onnx"), args.pose_units or "metric",
                                   trained=args.checkpoint is not None)
    print(f"exported in {time.time() - started:.1f} s; score.onnx takes pose_units = \"{pose_units['units']}\"")
    figures = self_check(nets, args.out, args.check_steps, args.random_weights or 0)
    files = {}
    for name in ("encoder.onnx", "score.onnx", "decoder.onnx"):
        path = os.path.join(args.out, name)
        files[name] = {"sha256": sha256(path), "bytes": os.path.getsize(path)}
    record = {
        "generator": "tools/export_reference.py",
        "contract_version": CONTRACT_VERSION,
        "reference": os.path.abspath(args.reference),
        "size": args.size,
        "weights": ({"checkpoint": os.path.abspath(args.checkpoint), "vqgan": os.path.abspath(args.vqgan), "ema": True}
                    if args.checkpoint else {"random_seed": args.random_weights}),
        "score_config": {"nf": nets.config.model.nf, "ch_mult": list(nets.config.model.ch_mult),
                         "num_res_blocks": nets.config.model.num_res_blocks,
                         "attn_resolutions": list(nets.config.model.attn_resolutions),
                         "sigma_min": nets.config.model.sigma_min, "sigma_max": nets.config.model.sigma_max},
        "parameters": {"score": count(nets.score_sde), "vqgan": count(nets.vqgan)},
        "pose_units": pose_units,
        "opset": OPSET,
        "files": files,
        "self_check": figures,
    }
    with open(os.path.join(args.out, "models.json"), "w") as fh:
        json.dump(record, fh, indent=1)
        fh.write("\n")
    bad = [k for k, v in figures.items() if not v["ok"]]
    if bad:
        print(f"self-check FAILED: {', '.join(bad)}", file=sys.stderr)
        return 1
    print(f"wrote {args.out}/encoder.onnx, score.onnx, decoder.onnx and models.json")
    return 0


def cmd_sample(args):
    with open(os.path.join(args.models, "models.json")) as fh:
        record = json.load(fh)
    ref = Reference(args.reference)
    weights = record["weights"]
    torch.set_num_threads(max(1, min(4, os.cpu_count() or 1)))
    nets = Networks(ref, record["size"], weights.get("checkpoint"), weights.get("vqgan"), weights.get("random_seed"))
    source = np.fromfile(args.image, np.uint8)
    if source.size != 256 * 256 * 3:
        fail(f"{args.image}: expected 256x256 RGB8 (196608 bytes), found {source.size}")
    values = [float(v) for v in args.pose.split(",")]
    if len(values) != 16:
        fail(f"--pose: expected 16 comma-separated numbers, found {len(values)}")
    pose = model_pose(np.array(values, np.float64), args.length_unit)
    trace, image = reference_sample(nets, source.reshape(256, 256, 3), pose, args.focal_y, args.steps, args.seed)
    with open(args.out, "w") as fh:
        json.dump({"model_pose": pose.tolist(), "steps": trace, "image": image.reshape(-1).tolist()}, fh)
    return 0


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    default_ref = os.environ.get("DMD_REFERENCE")

    def reference_arg(p):
        p.add_argument("--reference", default=default_ref,
                       help="checkout of the DMD diffusion repository (default: $DMD_REFERENCE)")

    e = sub.add_parser("export", help="export encoder, score and decoder ONNX models and check them")
    reference_arg(e)
    e.add_argument("--out", required=True)
    e.add_argument("--checkpoint", help="the fine-tuned score checkpoint (score_sde_model and ema)")
    e.add_argument("--vqgan", help="the VQ-GAN checkpoint (state_dict)")
    e.add_argument("--random-weights", type=int, metavar="SEED", help="seeded random weights instead")
    e.add_argument("--pose-units", choices=sorted(POSE_SCALES),
                   help="the units the checkpoint's poses were trained in, recorded in score.onnx "
                        "(required with --checkpoint): metric for raw_labels.json / SlamDataset, "
                        "trajectory-scale for the reference's COLMAP dataset")
    e.add_argument("--size", choices=["full", "reduced"], default="full",
                   help="full: the reference's configuration; reduced: nf 16, one block per level (tests)")
    e.add_argument("--check-steps", type=int, default=3, help="sampler steps of the end-to-end check")
    s = sub.add_parser("sample", help="the reference's sampler on one view, traced step by step")
    reference_arg(s)
    s.add_argument("--models", required=True, help="a folder written by `export` (its models.json)")
    s.add_argument("--image", required=True, help="256x256 RGB8, raw bytes")
    s.add_argument("--pose", required=True,
                   help="target camera in source camera, OpenCV axes, 4x4 row-major, raw units: 16 comma-separated numbers")
    s.add_argument("--length-unit", type=float, default=1.0, help="the translation is divided by it")
    s.add_argument("--focal-y", type=float, required=True)
    s.add_argument("--steps", type=int, required=True)
    s.add_argument("--seed", type=int, required=True, help="the view's SplitMix64 seed")
    s.add_argument("--out", required=True)
    args = parser.parse_args()
    if not args.reference:
        fail("no reference checkout given: pass --reference PATH or set DMD_REFERENCE "
             "(in this project: ../shared/third_party/dmd_diffusion)")
    return cmd_export(args) if args.command == "export" else cmd_sample(args)


if __name__ == "__main__":
    sys.exit(main())
