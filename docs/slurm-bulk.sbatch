#!/bin/bash
# A Slurm job array running one slice of a bulk run per task: every task runs the same
# command with its own --shard; a dependent job merges when all have finished.
#
#   sbatch docs/slurm-bulk.sbatch
#   sbatch --dependency=afterany:$JOBID --wrap 'dmdflow merge /data/out/augment'
#
# A task that is killed or preempted is simply resubmitted: done inputs are skipped.
#SBATCH --job-name=dmdflow-augment
#SBATCH --array=0-15
#SBATCH --cpus-per-task=8
#SBATCH --mem=16G
#SBATCH --time=04:00:00
#SBATCH --requeue
set -euo pipefail
SHARDS=16   # the size of --array above
dmdflow run graphs/augment.toml \
  --inputs '/data/logs/**/*.mcap' \
  --out /data/out/augment \
  --jobs 4 \
  --shard "${SLURM_ARRAY_TASK_ID}/${SHARDS}"
