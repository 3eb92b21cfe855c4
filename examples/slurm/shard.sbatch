#!/bin/bash
# One shard of a sharded calvin-tool run per array task: convert (Parquet + MCAP), windows and
# stats of the task's frames into $OUT/shard-IIII-of-NNNN/. calvin-tool reads the shard from
# SLURM_ARRAY_TASK_ID (minus SLURM_ARRAY_TASK_MIN) and SLURM_ARRAY_TASK_COUNT; a shard already
# complete is skipped, so resubmitting the whole array after a failure redoes only what failed.
#
#   sbatch --array=0-15 --export=ALL,DATASET=/data/task_D_D,OUT=/scratch/$USER/d_shards shard.sbatch
#
# Sizing (docs/cluster.md): a task reads ~1/N of the frames (docs/BENCHMARKS.md has frames per
# second per core); stats keeps 8 bytes per value of its shard (101 columns: ~0.8 KB a frame).
#SBATCH --job-name=calvin-shard
#SBATCH --array=0-15
#SBATCH --cpus-per-task=8
#SBATCH --mem=8G
#SBATCH --time=04:00:00
#SBATCH --output=calvin-shard-%A_%a.out
set -euo pipefail
: "${DATASET:?set DATASET to the CALVIN root (or split) to convert}"
: "${OUT:?set OUT to the folder for the shards (on a file system every node sees)}"
CALVIN_TOOL="${CALVIN_TOOL:-calvin-tool}"
# calvin-tool's thread pool: the task's cores, not the node's.
export RAYON_NUM_THREADS="${SLURM_CPUS_PER_TASK:-1}"
# Options must be the same in every task (merge checks): pass them once, here or by --export.
CONVERT_OPTS="${CONVERT_OPTS:---mcap-max-frames 5000}"
WINDOWS_OPTS="${WINDOWS_OPTS:-}"
STATS_OPTS="${STATS_OPTS:---calvin-yaml}"
echo "task ${SLURM_ARRAY_TASK_ID} of ${SLURM_ARRAY_TASK_COUNT} on $(hostname) with ${RAYON_NUM_THREADS} cores"
# shellcheck disable=SC2086  # the option strings are word lists
"$CALVIN_TOOL" convert "$DATASET" --out "$OUT" --quiet $CONVERT_OPTS
# shellcheck disable=SC2086
"$CALVIN_TOOL" windows "$DATASET" --out "$OUT" --quiet $WINDOWS_OPTS
# shellcheck disable=SC2086
"$CALVIN_TOOL" stats "$DATASET" --out "$OUT" --quiet $STATS_OPTS
