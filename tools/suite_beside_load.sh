#!/usr/bin/env bash
# The whole test suite, RUNS times (default 3), each with LOAD CPU-bound shells (default 2)
# running beside it: the check that no test counts what depends on the machine's speed
# (issue #35). Builds the tests first, then runs the built binaries, so a run is never a
# build. Prints one line per run and exits non-zero if any run failed.
#   tools/suite_beside_load.sh [RUNS] [LOAD]
set -uo pipefail
cd "$(dirname "$0")/.."
runs="${1:-3}"
load="${2:-2}"
cargo test --no-run --message-format=json 2>/dev/null \
  | python3 -c 'import json,sys
for line in sys.stdin:
    m = json.loads(line)
    if m.get("reason") == "compiler-artifact" and m.get("executable") and m["target"]["kind"] != ["bin"]:
        print(m["executable"])' >target/suite-binaries.txt || exit 1
mapfile -t binaries <target/suite-binaries.txt
failed=0
for run in $(seq 1 "$runs"); do
    pids=()
    for _ in $(seq 1 "$load"); do
        sh -c 'while :; do :; done' &
        pids+=($!)
    done
    started=$(date +%s)
    status=0
    for binary in "${binaries[@]}"; do
        "$binary" >"target/suite-run-$run-$(basename "$binary").log" 2>&1 || status=1
    done
    kill "${pids[@]}"
    echo "run $run beside $load busy processes: $([ $status = 0 ] && echo passed || echo FAILED) in $(( $(date +%s) - started )) s (logs: target/suite-run-$run-*.log)"
    [ $status = 0 ] || failed=1
done
exit $failed
