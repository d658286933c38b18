#!/usr/bin/env python3
"""dmdflow's hand-written CPU trainer against PyTorch on the CPU, in one run: the same network
(src/train/network.rs, rebuilt layer for layer as `--arch convnet` of tools/train_policy.py),
the same shards, batch, input size, thread count and number of steps, no augmentation and no
validation; samples/s of each training loop and the ratio.

Usage:
    python tools/bench_trainers.py [--shards DIR] [--dmdflow PATH] [--steps N] [--batch N]
        [--input-size PX] [--threads N] [--rounds N]

Without --shards it makes them from the fixture (graphs/augment.toml). The two trainers run
alternately `--rounds` times, so a change in the machine's load hits both (the summary's
figure is the median of the rounds' paired ratios; the best round of each is printed too, the
nearest to an idle machine). Each rate is the training loop's own
(dmdflow train's `samples_per_second`; for PyTorch the same span, from the first step to
the last; data loading and export excluded). Both start from their
own seeded weights; the parameter counts are checked equal, so the networks are the same.
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

# The trainer's module, imported without leaving a __pycache__ in the checkout.
sys.dont_write_bytecode = True
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import train_policy as tp  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def make_shards(dmdflow, out):
    subprocess.run([dmdflow, "--quiet", "run", "graphs/augment.toml", "--set", f"shards.path={out}"],
                   cwd=ROOT, check=True)
    return out


def run_dmdflow(dmdflow, shards, args, out):
    cmd = [dmdflow, "--quiet", "train", shards, "--out", out, "--steps", str(args.steps), "--batch",
           str(args.batch), "--input-size", str(args.input_size), "--threads", str(args.threads),
           "--val-fraction", "0", "--seed", "0"]
    subprocess.run(cmd, cwd=ROOT, check=True)
    with open(os.path.join(out, "report.json"), encoding="utf-8") as f:
        report = json.load(f)
    return report["samples_per_second"], report["parameters"]


def run_torch(images, targets, args):
    import torch
    torch.manual_seed(0)
    model = tp.build_model("convnet", args.input_size, ["translation"])
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-4)
    generator = torch.Generator().manual_seed(0)
    n, step, samples = images.shape[0], 0, 0
    started = time.perf_counter()
    while step < args.steps:
        order = torch.randperm(n, generator=generator)
        for i in range(0, n, args.batch):
            if step >= args.steps:
                break
            idx = order[i:i + args.batch]
            x = tp.normalise(images[idx], tp.IMAGENET_MEAN, tp.IMAGENET_STD)
            loss = tp.l1_loss(model(x), [targets[idx]]).mean()
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            step += 1
            samples += len(idx)
    elapsed = time.perf_counter() - started
    return samples / elapsed, sum(p.numel() for p in model.parameters())


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--shards")
    default_bin = os.path.join(ROOT, "target", "release", "dmdflow")
    if not os.path.exists(default_bin):
        default_bin = os.path.join(ROOT, "target", "debug", "dmdflow")
    parser.add_argument("--dmdflow", default=default_bin)
    parser.add_argument("--steps", type=int, default=45)
    parser.add_argument("--batch", type=int, default=32, help="dmdflow train's default")
    parser.add_argument("--input-size", type=int, default=64, help="dmdflow train's default")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=7)
    args = parser.parse_args()

    import torch
    torch.set_num_threads(args.threads)
    torch.set_num_interop_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        shards = args.shards or make_shards(args.dmdflow, os.path.join(tmp, "shards"))
        examples, _, _, _, _ = tp.load_dataset([shards], args.input_size, False, None)
        images = torch.stack([e.pixels for e in examples])
        targets = torch.tensor([e.translation for e in examples], dtype=torch.float32)
        rates = {"dmdflow": [], "pytorch": []}
        params = {}
        for r in range(args.rounds):
            rate, params["dmdflow"] = run_dmdflow(args.dmdflow, shards, args, os.path.join(tmp, f"d{r}"))
            rates["dmdflow"].append(rate)
            rate, params["pytorch"] = run_torch(images, targets, args)
            rates["pytorch"].append(rate)
            print(f"round {r + 1}: dmdflow train {rates['dmdflow'][-1]:.0f} samples/s, "
                  f"PyTorch {rates['pytorch'][-1]:.0f} samples/s, ratio "
                  f"{rates['dmdflow'][-1] / rates['pytorch'][-1]:.2f}", flush=True)
    if params["dmdflow"] != params["pytorch"]:
        sys.exit(f"not the same network: dmdflow {params['dmdflow']} parameters, PyTorch {params['pytorch']}")
    d, p = statistics.median(rates["dmdflow"]), statistics.median(rates["pytorch"])
    # Each round's two runs share the machine's load of the moment: the paired ratio's median
    # is the figure to read when the load moves between rounds.
    ratios = [a / b for a, b in zip(rates["dmdflow"], rates["pytorch"])]
    summary = {
        "network": f"src/train/network.rs, {params['dmdflow']} parameters, {len(examples)} samples",
        "batch": args.batch, "input_size": args.input_size, "threads": args.threads, "steps": args.steps,
        "rounds": args.rounds, "torch": torch.__version__, "dmdflow": args.dmdflow,
        "dmdflow_samples_per_second": rates["dmdflow"], "pytorch_samples_per_second": rates["pytorch"],
        "median_dmdflow": d, "median_pytorch": p, "round_ratios": ratios,
        "median_round_ratio": statistics.median(ratios),
        "best_dmdflow": max(rates["dmdflow"]), "best_pytorch": max(rates["pytorch"]),
        "best_over_best": max(rates["dmdflow"]) / max(rates["pytorch"]),
        "load_average_at_end": os.getloadavg(),
    }
    print(f"median: dmdflow train {d:.0f} samples/s, PyTorch {p:.0f} samples/s; dmdflow over PyTorch, "
          f"median of the rounds' ratios: {statistics.median(ratios):.2f}x")
    print(f"best round each (the least disturbed): dmdflow train {max(rates['dmdflow']):.0f}, PyTorch "
          f"{max(rates['pytorch']):.0f} samples/s: {max(rates['dmdflow']) / max(rates['pytorch']):.2f}x")
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
