#!/bin/bash
# Submit a sharded conversion and its merge:  DATASET=... OUT=... FINAL=... bash submit.sh 16
# Extra sbatch options (partition, account) go in SBATCH_OPTS; calvin-tool options in
# CONVERT_OPTS, WINDOWS_OPTS, STATS_OPTS (shard.sbatch).
set -euo pipefail
N="${1:?usage: submit.sh NUM_SHARDS}"
HERE="$(cd "$(dirname "$0")" && pwd)"
: "${DATASET:?}" "${OUT:?}" "${FINAL:?}"
export DATASET OUT FINAL
# shellcheck disable=SC2086
jid=$(sbatch --parsable ${SBATCH_OPTS:-} --array=0-$((N - 1)) "$HERE/shard.sbatch")
# shellcheck disable=SC2086
mid=$(sbatch --parsable ${SBATCH_OPTS:-} --dependency=afterok:"${jid%%;*}" --kill-on-invalid-dep=yes "$HERE/merge.sbatch")
echo "array job ${jid%%;*} ($N shards), merge job ${mid%%;*}"
