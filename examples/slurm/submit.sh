#!/bin/bash
# Submit a sharded run and its merge, as one step that either queues both jobs or neither:
#
#   DATASET=/data/task_D_D OUT=/scratch/$USER/d_shards FINAL=/scratch/$USER/task_D_D bash submit.sh 16
#
# Environment (docs/cluster.md):
#   CALVIN_TOOL   the binary (default: calvin-tool on PATH); checked and resolved here, before
#                 anything is queued, so every task runs the same one
#   SBATCH_OPTS   sbatch options for both jobs (partition, account, --chdir, ...)
#   SHARD_CPUS SHARD_MEM MERGE_CPUS MERGE_MEM
#                 per array task and for the merge; default 8 CPUs / 8G and 2 CPUs / 16G, each
#                 lowered to what the cluster's largest node has (sinfo), and printed
#   CONVERT_OPTS WINDOWS_OPTS STATS_OPTS   calvin-tool options of each task (shard.sbatch)
# Prints each job id as it is queued; the last line is "ARRAY_ID MERGE_ID". If the merge is
# refused, the array is cancelled and submit.sh exits 1 with nothing left queued.
set -euo pipefail
N="${1:?usage: submit.sh NUM_SHARDS}"
HERE="$(cd "$(dirname "$0")" && pwd)"
: "${DATASET:?set DATASET to the CALVIN root (or split) to convert}"
: "${OUT:?set OUT to the folder for the shards (on a file system every node sees)}"
: "${FINAL:?set FINAL to the merged output folder}"
for t in sbatch scancel sinfo; do
  command -v "$t" >/dev/null || { echo "submit.sh: $t not found: run this on a Slurm login node" >&2; exit 1; }
done
CALVIN_TOOL="${CALVIN_TOOL:-calvin-tool}"
if ! bin="$(command -v "$CALVIN_TOOL")"; then
  echo "submit.sh: $CALVIN_TOOL not found: install it (cargo install --path . in a calvin-tool checkout" \
       "puts it in ~/.cargo/bin) or set CALVIN_TOOL=/path/to/calvin-tool; nothing was queued" >&2
  exit 1
fi
CALVIN_TOOL="$(readlink -f "$bin")"
"$CALVIN_TOOL" --version >/dev/null || { echo "submit.sh: $CALVIN_TOOL does not run; nothing was queued" >&2; exit 1; }
export DATASET OUT FINAL CALVIN_TOOL

# The largest node's CPUs and memory (MB); "+" marks mixed node sizes.
read -r node_cpus node_mem < <(sinfo -h -o "%c %m" | tr -d '+' | sort -n -k2 | tail -1) || true
fit_cpus() { if [ -n "${node_cpus:-}" ] && [ "$node_cpus" -lt "$1" ]; then echo "$node_cpus"; else echo "$1"; fi; }
fit_mem() { if [ -n "${node_mem:-}" ] && [ "$node_mem" -lt "$1" ]; then echo "${node_mem}M"; else echo "$(($1 / 1024))G"; fi; }
SHARD_CPUS="${SHARD_CPUS:-$(fit_cpus 8)}"
SHARD_MEM="${SHARD_MEM:-$(fit_mem 8192)}"
MERGE_CPUS="${MERGE_CPUS:-$(fit_cpus 2)}"
MERGE_MEM="${MERGE_MEM:-$(fit_mem 16384)}"

# shellcheck disable=SC2086  # SBATCH_OPTS is a word list
if ! jid=$(sbatch --parsable ${SBATCH_OPTS:-} --array=0-$((N - 1)) --cpus-per-task="$SHARD_CPUS" \
             --mem="$SHARD_MEM" "$HERE/shard.sbatch"); then
  echo "submit.sh: the array was refused (above); nothing was queued" >&2
  exit 1
fi
jid="${jid%%;*}"
echo "submit.sh: array job $jid: $N shards, $SHARD_CPUS CPUs and $SHARD_MEM each, of $CALVIN_TOOL"
# shellcheck disable=SC2086
if ! mid=$(sbatch --parsable ${SBATCH_OPTS:-} --cpus-per-task="$MERGE_CPUS" --mem="$MERGE_MEM" \
             --dependency=afterok:"$jid" --kill-on-invalid-dep=yes "$HERE/merge.sbatch"); then
  scancel "$jid" || true
  echo "submit.sh: the merge job was refused (above): array job $jid cancelled, nothing is left queued" >&2
  exit 1
fi
mid="${mid%%;*}"
echo "submit.sh: merge job $mid: after every task of $jid succeeds; $MERGE_CPUS CPUs, $MERGE_MEM"
echo "$jid $mid"
