#!/bin/bash
# The merge after the array: one job that runs only if every array task succeeded
# (--dependency=afterok), and is cancelled by Slurm otherwise (--kill-on-invalid-dep=yes).
# It checks that all shards are there, complete and from the same run, then writes $FINAL as
# one transaction: exactly what a single run over the whole dataset writes.
#
#   jid=$(sbatch --parsable --array=0-15 shard.sbatch)
#   sbatch --dependency=afterok:$jid --kill-on-invalid-dep=yes merge.sbatch
#
# The merge links the shards' Parquet and MCAP files (no copy on the same file system) and
# rewrites windows and stats: memory ~8 bytes per stats value of the split, one core is enough.
#SBATCH --job-name=calvin-merge
#SBATCH --cpus-per-task=2
#SBATCH --mem=16G
#SBATCH --time=02:00:00
#SBATCH --output=calvin-merge-%j.out
set -euo pipefail
: "${OUT:?set OUT to the folder holding the shards}"
: "${FINAL:?set FINAL to the merged output folder}"
CALVIN_TOOL="${CALVIN_TOOL:-calvin-tool}"
export RAYON_NUM_THREADS="${SLURM_CPUS_PER_TASK:-1}"
"$CALVIN_TOOL" merge "$OUT" --out "$FINAL"
