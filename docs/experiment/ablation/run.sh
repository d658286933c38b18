#!/usr/bin/env bash
# The ablation of docs/experiment/ablation/README.md: replicate 1 of the experiment at 8
# demonstrations, BC with image augmentation against DMD-warp, with the perturbation's
# magnitude (relative to the trajectory's largest step) and the views per perturbed frame
# changed from the push preset's [0.2, 1] and 2. Each setting is one `sim experiment` run of
# its own (its own demos, shards, policies and results.md, with the paired statistics),
# made with the release binary of commit dcfd244 (the main results' first run; the committed
# main results, from e163a0b, are byte-identical to it). The last two change only
# the training and augmentation seed (same demos, same settings as the main run): how much
# two policies trained alike on the same 8 demos differ. The last one trains replicate 3's
# demos (its demo and evaluation seeds) with another training seed: is its DMD-warp policy's
# 34% the demos' or the training's?
#   docs/experiment/ablation/run.sh [OUT]      (default out/ablation)
set -euo pipefail
out=${1:-out/ablation}
dmdflow=${DMDFLOW:-target/release/dmdflow}
run() {
  local name=$1
  shift
  local sets=()
  for s in "$@"; do sets+=(--augment-set "$s"); done
  echo "== $name: $*"
  /usr/bin/time -f "$name: %e s" "$dmdflow" --quiet sim experiment --replicates 1 --demos 8 \
    --methods bc-aug,dmd-warp "${sets[@]}" ${seed:+--seed "$seed"} ${extra:-} --out "$out/$name"
}
run views-6 perturb.samples=6
run magnitude-1-2 'perturb.magnitude=[1.0, 2.0]'
run magnitude-1-2-views-6 'perturb.magnitude=[1.0, 2.0]' perturb.samples=6
run magnitude-2-4 'perturb.magnitude=[2.0, 4.0]'
seed=10 run seed-10
seed=20 run seed-20
seed=12 extra="--demo-seed 200001 --eval-seed 1200000" run replicate-3-seed-12
