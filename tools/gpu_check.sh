#!/usr/bin/env bash
# The GPU figures of issues #25 and #26, prepared to run on a machine with CUDA, from the
# repository's root, after the set-up of docs/testing.md:
#
#   1. the machine: the card's name, driver and memory (nvidia-smi), what PyTorch and ONNX
#      Runtime see;
#   2. the paper's policy: tools/train_policy.py trains ResNet-18 on CUDA for --policy-steps
#      steps on the fixture's shards (graphs/augment.toml's output) and reports samples/s;
#   3. cargo bench --bench models on the CUDA execution provider: that policy's latency
#      through the engine against ONNX Runtime called directly, and the full-size reference
#      network's --steps-step sampling per view and per batch (1 and 4) through the engine
#      against the models called directly;
#   4. the reference's own trainer: the fixture exported to its training layout
#      (tools/mcap_to_reference.py), scripts/mini_train.py run unchanged on one GPU for
#      --mini-train-epochs epochs (one step each: one trajectory, batch 1), its checkpoint
#      exported (tools/export_reference.py) and run in graphs/augment-diffuse.toml on CUDA.
#
# Everything goes to --out: each stage's command and output, and summary.md with the figures.
#
# What it needs (it stops, saying which, when something is missing):
#   - the NVIDIA driver (nvidia-smi) and a CUDA GPU;
#   - in --python (default .venv/bin/python, which the bench also uses for the export):
#     tests/requirements-torch.txt with PyTorch's CUDA build, and onnxruntime-gpu==1.31.1 in
#     place of onnxruntime (`pip uninstall -y onnxruntime && pip install onnxruntime-gpu==1.31.1`);
#   - the reference checkout (--reference or DMD_REFERENCE) and, for stage 4, a Python with the
#     reference's environment (--reference-python, its environment.yaml; default --python).
#     mini_train.py loads the frozen VQ-GAN from the path in
#     src/models/vqgan/configs/vqgan_32_4.py: stage 4 runs a copy of the checkout with that path
#     pointed at --vqgan (the pre-trained taming-32-4-realestate-256.ckpt), or at seeded random
#     weights when none is given (then the views say nothing about quality). The reference's
#     own files are not changed.
#
# --device cpu runs stages 2 and 3 on the CPU at the sizes given (a smoke run of the script
# itself on a machine without a GPU) and says that stage 4 needs CUDA and NCCL.
set -euo pipefail

usage() {
    sed -n '2,/^set -euo/p' "$0" | sed '$d' | sed 's/^# \{0,1\}//'
    cat <<'EOF'
Options:
  --out DIR                 where everything goes [out/gpu-check]
  --device cuda|cpu         [cuda]
  --steps N                 sampler steps of the full-size network [500]
  --policy-steps N          ResNet-18 training steps [200]
  --mini-train-epochs N     mini_train.py epochs [3]
  --python PATH             [.venv/bin/python]
  --reference PATH          the reference checkout [$DMD_REFERENCE]
  --reference-python PATH   the reference's environment for mini_train.py [--python]
  --vqgan FILE              the pre-trained VQ-GAN for mini_train.py [seeded random weights]
EOF
}

fail() {
    echo "gpu_check: $*" >&2
    exit 1
}

out=out/gpu-check
device=cuda
steps=500
policy_steps=200
mini_epochs=3
python=.venv/bin/python
reference=${DMD_REFERENCE:-}
reference_python=
vqgan=
while [ $# -gt 0 ]; do
    case "$1" in
        --out) out=$2; shift 2 ;;
        --device) device=$2; shift 2 ;;
        --steps) steps=$2; shift 2 ;;
        --policy-steps) policy_steps=$2; shift 2 ;;
        --mini-train-epochs) mini_epochs=$2; shift 2 ;;
        --python) python=$2; shift 2 ;;
        --reference) reference=$2; shift 2 ;;
        --reference-python) reference_python=$2; shift 2 ;;
        --vqgan) vqgan=$2; shift 2 ;;
        -h|--help) usage; exit 0 ;;
        *) usage >&2; fail "unknown option $1" ;;
    esac
done
case "$device" in cuda|cpu) ;; *) fail "--device $device: expected cuda or cpu" ;; esac
for n in "$steps" "$policy_steps" "$mini_epochs"; do
    [[ "$n" =~ ^[1-9][0-9]*$ ]] || fail "steps and epochs are whole numbers above 0, got $n"
done
[ -f Cargo.toml ] && [ -f tools/train_policy.py ] || fail "run from the repository's root"
[ -x "$python" ] || fail "no Python at $python (docs/testing.md's set-up makes .venv; or give --python)"
[ -n "$reference" ] || fail "no reference checkout: give --reference PATH or set DMD_REFERENCE"
[ -f "$reference/src/scripts/mini_train.py" ] || fail "no reference checkout at $reference (src/scripts/mini_train.py is missing)"
[ -z "$vqgan" ] || [ -f "$vqgan" ] || fail "--vqgan: no such file $vqgan"
reference_python=${reference_python:-$python}
root=$(pwd)
mkdir -p "$out"
out=$(cd "$out" && pwd)
reference=$(cd "$reference" && pwd)
export DMD_REFERENCE=$reference
summary=$out/summary.md

# Runs a stage's command with its output kept in $out/NAME.log (and shown), the command first.
stage() {
    local name=$1
    shift
    echo "== $name: $*" | tee "$out/$name.log"
    if ! "$@" 2>&1 | tee -a "$out/$name.log"; then
        fail "stage $name failed (its output: $out/$name.log)"
    fi
}

# --- 1. the machine -------------------------------------------------------------------------
card="CPU only (--device cpu)"
if [ "$device" = cuda ]; then
    command -v nvidia-smi >/dev/null || fail "--device cuda and no nvidia-smi: no NVIDIA driver here"
    nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader >"$out/card.txt" \
        || fail "nvidia-smi cannot list a GPU"
    card=$(head -1 "$out/card.txt")
fi
"$python" - "$device" >"$out/python.txt" <<'EOF' || fail "--python $python: $(tail -1 "$out/python.txt")"
import sys
import torch, onnxruntime
device = sys.argv[1]
print(f"torch {torch.__version__}, CUDA {torch.version.cuda}, cuda available: {torch.cuda.is_available()}")
if torch.cuda.is_available():
    print(f"torch sees: {torch.cuda.get_device_name(0)}")
providers = onnxruntime.get_available_providers()
print(f"onnxruntime {onnxruntime.__version__}, providers: {', '.join(providers)}")
if device == "cuda" and not torch.cuda.is_available():
    sys.exit("PyTorch sees no CUDA device: install PyTorch's CUDA build")
if device == "cuda" and "CUDAExecutionProvider" not in providers:
    sys.exit("ONNX Runtime has no CUDAExecutionProvider: install onnxruntime-gpu==1.31.1 instead of onnxruntime")
EOF
cat "$out/python.txt"
# The engine loads ONNX Runtime's library itself: the one in --python's onnxruntime package
# (the GPU build there), with the CUDA libraries PyTorch's wheels bring on the loader's path
# (onnxruntime-gpu's CUDA provider links libcublas and libcudnn by name).
ORT_DYLIB_PATH=$("$python" -c 'import glob, os, onnxruntime; print(sorted(glob.glob(os.path.join(os.path.dirname(onnxruntime.__file__), "capi", "libonnxruntime.so.*")))[-1])') \
    || fail "no libonnxruntime.so in $python's onnxruntime package"
export ORT_DYLIB_PATH
nvidia_libs=$("$python" -c 'import glob, os, site; print(":".join(sorted(glob.glob(os.path.join(site.getsitepackages()[0], "nvidia", "*", "lib")))))')
export LD_LIBRARY_PATH=${nvidia_libs}${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}
{
    echo "# GPU check, $(date -u +%Y-%m-%dT%H:%M:%SZ)"
    echo
    echo "Card: $card. Commit: $(git rev-parse HEAD 2>/dev/null || echo '?')$(git diff --quiet 2>/dev/null || echo ' (dirty)')."
    echo
    sed 's/^/    /' "$out/python.txt"
    echo
    echo "ONNX Runtime for the engine: $ORT_DYLIB_PATH"
    echo
} >"$summary"

# --- 2. the paper's policy on the device ----------------------------------------------------
stage build cargo build --release
stage shards target/release/dmdflow run graphs/augment.toml --set "shards.path=$out/shards"
stage policy "$python" tools/train_policy.py train "$out/shards" --out "$out/policy" --arch resnet18 \
    --device "$device" --steps "$policy_steps" --batch 32 --input-size 224 --augment-images
"$python" - "$out/policy/report.json" >>"$summary" <<'EOF'
import json, sys
r = json.load(open(sys.argv[1]))
print(f"ResNet-18 (tools/train_policy.py, 224 px, batch 32, {r.get('steps')} steps) on {r.get('device')}: "
      f"{r['samples_per_second']:.1f} samples/s (torch {r.get('torch')}).")
print()
EOF

# --- 3. the engine on the device ------------------------------------------------------------
stage bench cargo bench --bench models -- --device "$device" --reference-steps "$steps" \
    --reference-batch 1 --reference-batch 4 --policy "$out/policy/policy.onnx"
{
    echo "cargo bench --bench models -- --device $device --reference-steps $steps --reference-batch 1 --reference-batch 4:"
    echo
    # The measurements, from the policy's on: not the build, the models' making or the
    # exporter's progress lines.
    awk '/^policy \(/ { keep = 1 } keep && !/\[torch\.onnx\]|UserWarning|rename_mapping/' \
        "$out/bench.log" | sed 's/^/    /'
    echo
} >>"$summary"

# --- 4. the reference's own trainer ---------------------------------------------------------
if [ "$device" != cuda ]; then
    echo "stage mini-train: NOT RUN (--device cpu: the reference's mini_train.py needs CUDA and NCCL)" | tee -a "$summary"
    echo "gpu_check: done; $summary"
    exit 0
fi
stage layout "$python" tools/mcap_to_reference.py fixtures/push_demo.mcap --out "$out/reference-data" --height 360
focal=$("$python" -c 'import glob, json, sys; print(json.load(open(sorted(glob.glob(sys.argv[1] + "/*/layout.json"))[0]))["focal_length"])' "$out/reference-data")
rm -rf "$out/reference" "$out/mini-train"
cp -r "$reference" "$out/reference"
if [ -z "$vqgan" ]; then
    vqgan=$out/vqgan-random.ckpt
    stage vqgan "$python" -c "
import sys, torch
sys.path.insert(0, 'tools')
import export_reference as er
nets = er.Networks(er.Reference('$reference'), 'full', seed=0)
torch.save({'state_dict': nets.vqgan.state_dict()}, '$vqgan')
print('seeded random VQ-GAN weights:', '$vqgan')
"
fi
vqgan=$(cd "$(dirname "$vqgan")" && pwd)/$(basename "$vqgan")
config=$out/reference/src/models/vqgan/configs/vqgan_32_4.py
grep -q "'ckpt_path':" "$config" || fail "$config has no 'ckpt_path' entry to point at the VQ-GAN"
sed -i "s|'ckpt_path': *\"[^\"]*\"|'ckpt_path': \"$vqgan\"|" "$config"
mkdir -p "$out/mini-train"
started=$(date +%s)
(cd "$out/reference/src" && stage mini-train env CUDA_VISIBLE_DEVICES=0 MASTER_ADDR=127.0.0.1 MASTER_PORT=25678 \
    "$reference_python" scripts/mini_train.py --num_gpus_per_node 1 --batch_size 1 \
    --sfm_method grabber_orbslam --task stack --instance_data_path "$out/mini-train" \
    --colmap_data_folders "$out/reference-data" --focal_lengths "$focal" --max_epoch "$mini_epochs")
mini_secs=$(( $(date +%s) - started ))
checkpoint=$(ls "$out/mini-train/checkpoints/"*.pth 2>/dev/null | sort | tail -1)
[ -n "$checkpoint" ] || fail "mini_train.py wrote no checkpoint under $out/mini-train/checkpoints"
stage export "$python" tools/export_reference.py export --checkpoint "$checkpoint" --vqgan "$vqgan" \
    --pose-units metric --out "$out/models-finetuned"
stage diffuse target/release/dmdflow run graphs/augment-diffuse.toml \
    --set perturb.every_n=60 --set perturb.samples=2 --set "synth.steps=$steps" --set synth.device=cuda \
    --set "synth.encoder=$out/models-finetuned/encoder.onnx" \
    --set "synth.score=$out/models-finetuned/score.onnx" \
    --set "synth.decoder=$out/models-finetuned/decoder.onnx" --set "shards.path=$out/augment-diffuse"
{
    echo "The reference's mini_train.py, unchanged, on one GPU: $mini_epochs epochs of the fixture's one trajectory"
    echo "(batch 1) in $mini_secs s including its start-up; checkpoint $(basename "$checkpoint"), exported and run in"
    echo "graphs/augment-diffuse.toml on CUDA at $steps steps: its output is in $out/augment-diffuse."
} >>"$summary"
echo "gpu_check: done; $summary"
