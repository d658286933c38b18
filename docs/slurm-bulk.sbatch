#!/bin/bash
# A Slurm job array running one slice of a bulk run per task: every task runs the same
# command with its own --shard (the task's index of the array's size); a dependent job merges
# when all have finished. Paths come from the environment, so one file serves every cluster
# (sbatch passes the submitting shell's environment to the tasks):
#
#   export DMDFLOW_INPUTS='/data/logs/**/*.mcap' DMDFLOW_OUT=/data/out/augment
#   JOB=$(sbatch --parsable --array=0-15 docs/slurm-bulk.sbatch)
#   sbatch --dependency=afterok:$JOB --wrap "dmdflow merge $DMDFLOW_OUT"
#
# A task that is killed or preempted is simply resubmitted: done inputs are skipped, and the
# folder ends as an uninterrupted run leaves it. .ci/slurm-bulk runs this file on a real
# single-node Slurm in CI and compares the result with a direct run byte for byte.
#
#   DMDFLOW         the dmdflow binary (default: dmdflow on the PATH)
#   DMDFLOW_GRAPH   the graph (default: graphs/augment.toml, relative to the submit folder)
#   DMDFLOW_INPUTS  the input glob (default: /data/logs/**/*.mcap)
#   DMDFLOW_OUT     the output folder (default: /data/out/augment)
#   DMDFLOW_JOBS    logs run at once per task (default: 4)
#   DMDFLOW_SHARDS  the number of shards (default: the array's size); set it to resubmit some
#                   tasks alone, e.g. DMDFLOW_SHARDS=16 sbatch --array=3 docs/slurm-bulk.sbatch
#SBATCH --job-name=dmdflow-augment
#SBATCH --array=0-15
#SBATCH --cpus-per-task=8
#SBATCH --mem=16G
#SBATCH --time=04:00:00
#SBATCH --requeue
set -euo pipefail
: "${SLURM_ARRAY_TASK_ID:?run this file as a Slurm array job (sbatch --array=0-N)}"
# Slurm sets the array's size; shards are numbered from 0, as the array's tasks must be.
if [ -n "${DMDFLOW_SHARDS:-}" ]; then
  SHARDS="$DMDFLOW_SHARDS"
else
  SHARDS="${SLURM_ARRAY_TASK_COUNT:?no SLURM_ARRAY_TASK_COUNT: not an array job}"
  if [ "${SLURM_ARRAY_TASK_MIN:-0}" != 0 ]; then
    echo "slurm-bulk.sbatch: the array must start at 0 (--array=0-$((SHARDS - 1))), or set DMDFLOW_SHARDS" >&2
    exit 2
  fi
fi
exec "${DMDFLOW:-dmdflow}" run "${DMDFLOW_GRAPH:-graphs/augment.toml}" \
  --inputs "${DMDFLOW_INPUTS:-/data/logs/**/*.mcap}" \
  --out "${DMDFLOW_OUT:-/data/out/augment}" \
  --jobs "${DMDFLOW_JOBS:-4}" \
  --shard "${SLURM_ARRAY_TASK_ID}/${SHARDS}"
