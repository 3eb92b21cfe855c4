#!/usr/bin/env bash
# Sharded runs through a real Slurm (issue 11): a one-node cluster started here without systemd
# (munged, slurmctld -D, slurmd -D, all under a temp dir, on their own socket and ports), the
# examples/slurm scripts submitted as a 4-task array plus a dependent merge job, and the merged
# output compared with a single run. Then the fault: a corrupt frame fails one array task, Slurm
# cancels the merge, nothing is merged; the frame restored, the resubmitted array redoes only
# that task and the merge equals the single run. Every daemon is stopped by PID, also on failure.
#
#   bash tests/slurm/run.sh        (as root, with Debian's slurmctld slurmd slurm-client munge)
set -euo pipefail
cd "$(dirname "$0")/../.."
REPO="$PWD"
PY="${PY:-$REPO/.venv/bin/python}"
EXE="${CALVIN_TOOL:-$REPO/target/release/calvin-tool}"

for t in slurmctld slurmd sbatch munged; do
  if ! command -v "$t" >/dev/null; then
    echo "tests/slurm/run.sh: $t not found: apt-get install slurmctld slurmd slurm-client munge (.ci/run does)" >&2
    exit 1
  fi
done
if [ "$(id -u)" != 0 ]; then
  echo "tests/slurm/run.sh: needs root (slurmd and munged run as root and munge)" >&2
  exit 1
fi

DIR="$(mktemp -d /tmp/calvin-slurm.XXXXXX)"
chmod 755 "$DIR"
PIDS=()
cleanup() {
  local rc=$?
  for pid in "${PIDS[@]}"; do kill "$pid" 2>/dev/null || true; done
  for pid in "${PIDS[@]}"; do
    for _ in $(seq 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
    kill -9 "$pid" 2>/dev/null || true
  done
  if [ "$rc" != 0 ]; then
    echo "--- slurm test failed ($rc); logs:" >&2
    tail -n 20 "$DIR"/log/* "$DIR"/jobs/*.out 2>/dev/null >&2 || true
  fi
  rm -rf "$DIR"
  exit "$rc"
}
trap cleanup EXIT

# munge on its own socket and key, as the munge user.
mkdir -p "$DIR/munge" "$DIR/log" "$DIR/state" "$DIR/spool" "$DIR/jobs"
chown munge:munge "$DIR/munge"
chmod 711 "$DIR/munge"  # munged requires others to traverse to its socket
runuser -u munge -- /usr/sbin/mungekey --create --keyfile="$DIR/munge/munge.key"
runuser -u munge -- /usr/sbin/munged --foreground --socket="$DIR/munge/munge.sock" \
  --key-file="$DIR/munge/munge.key" --pid-file="$DIR/munge/munged.pid" \
  --log-file="$DIR/munge/munged.log" --seed-file="$DIR/munge/munged.seed" 2>"$DIR/log/munged.stderr" &
PIDS+=($!)
for _ in $(seq 50); do [ -S "$DIR/munge/munge.sock" ] && break; sleep 0.1; done
[ -S "$DIR/munge/munge.sock" ] || { echo "munged did not start" >&2; exit 1; }

HOST="$(hostname -s)"
export SLURM_CONF="$DIR/slurm.conf"
cat > "$SLURM_CONF" <<EOF
ClusterName=calvintest
SlurmctldHost=$HOST(127.0.0.1)
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=$DIR/munge/munge.sock
SlurmUser=root
SlurmdUser=root
StateSaveLocation=$DIR/state
SlurmdSpoolDir=$DIR/spool
SlurmctldPidFile=$DIR/slurmctld.pid
SlurmdPidFile=$DIR/slurmd.pid
SlurmctldLogFile=$DIR/log/slurmctld.log
SlurmdLogFile=$DIR/log/slurmd.log
SlurmctldPort=${CALVIN_SLURMCTLD_PORT:-16817}
SlurmdPort=${CALVIN_SLURMD_PORT:-16818}
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
ReturnToService=2
MpiDefault=none
JobCompType=jobcomp/none
AccountingStorageType=accounting_storage/none
SchedulerParameters=sched_interval=1
NodeName=$HOST NodeAddr=127.0.0.1 CPUs=$(nproc) RealMemory=2000 State=UNKNOWN
PartitionName=debug Nodes=$HOST Default=YES MaxTime=INFINITE State=UP
EOF
slurmctld -D >"$DIR/log/slurmctld.stdout" 2>&1 &
PIDS+=($!)
slurmd -D >"$DIR/log/slurmd.stdout" 2>&1 &
PIDS+=($!)
for _ in $(seq 100); do
  [ "$(timeout 5 sinfo -h -o %T 2>/dev/null)" = idle ] && break
  sleep 0.2
done
[ "$(timeout 5 sinfo -h -o %T)" = idle ] || { echo "the node never became idle" >&2; exit 1; }
echo "slurm: node $HOST idle ($(sinfo -V))"

# A numpy-written dataset and the single run to compare with.
DATA="$DIR/data"
"$PY" fixtures/make_fixtures.py --cluster "$DATA" 2>/dev/null
opts() { "$PY" -c "import sys; sys.path.insert(0, 'tests/python'); import cluster_check as c; print(' '.join(c.$1))"; }
# convert exports LeRobot too (the sharded LeRobot export and its merge, lossless videos)
export CONVERT_OPTS="$(opts CONVERT) $(opts LEROBOT)" WINDOWS_OPTS="$(opts WINDOWS)" STATS_OPTS="$(opts STATS)"
# shellcheck disable=SC2086
{
  "$EXE" convert "$DATA" --out "$DIR/single" --quiet $CONVERT_OPTS
  "$EXE" windows "$DATA" --out "$DIR/single" --quiet $WINDOWS_OPTS
  "$EXE" stats "$DATA" --out "$DIR/single" --quiet $STATS_OPTS
}

job_state() { scontrol show job "$1" -o 2>/dev/null | sed -n 's/.*JobState=\([A-Z_]*\).*/\1/p'; }
job_reason() { scontrol show job "$1" -o 2>/dev/null | sed -n 's/.*Reason=\([^ ]*\).*/\1/p'; }
# Wait until every job named has left the queue; fail after 120 s.
wait_jobs() {
  for _ in $(seq 600); do
    [ -z "$(squeue -h -j "$(IFS=,; echo "$*")" 2>/dev/null)" ] && return 0
    sleep 0.2
  done
  echo "jobs $* did not finish in 120 s" >&2
  squeue >&2
  return 1
}
# Submit the array (4 tasks) and the merge with examples/slurm/submit.sh itself; small sizes so
# that the 4 tasks run side by side on this node. Prints "ARRAY_ID MERGE_ID". DATASET, OUT and
# FINAL are given relative to the jobs' working folder (--chdir), as docs/cluster.md allows.
rel() { realpath -m --relative-to="$DIR/jobs" "$1"; }
submit() {
  local out="$1" final="$2"
  OUT="$(rel "$out")" DATASET="$(rel "$DATA")" FINAL="$(rel "$final")" CALVIN_TOOL="$EXE" SBATCH_OPTS="--chdir=$DIR/jobs" \
    SHARD_CPUS=1 SHARD_MEM=400M MERGE_CPUS=1 MERGE_MEM=400M bash examples/slurm/submit.sh 4 | tail -1
}

t0=$(date +%s)
read -r JID MID < <(submit "$DIR/shards" "$DIR/final")
wait_jobs "$JID" "$MID"
[ "$(job_state "$MID")" = COMPLETED ] || { echo "merge job $MID: $(job_state "$MID") $(job_reason "$MID")" >&2; exit 1; }
for i in 0 1 2 3; do
  [ "$(job_state "${JID}_$i")" = COMPLETED ] || { echo "array task $i: $(job_state "${JID}_$i")" >&2; exit 1; }
done
CALVIN_TOOL="$EXE" "$PY" tests/python/cluster_check.py "$DIR/single" "$DIR/final"
echo "slurm: 4-task array + merge equal to the single run ($(( $(date +%s) - t0 )) s)"

# The fault: a frame of shard 2 (of 4) cut in half.
VICTIM="$DATA/training/episode_0001500.npz"
cp "$VICTIM" "$DIR/victim.npz"
head -c 2000 "$DIR/victim.npz" > "$VICTIM"
read -r JID MID < <(submit "$DIR/shards2" "$DIR/final2")
wait_jobs "$JID" "$MID"
states="$(for i in 0 1 2 3; do job_state "${JID}_$i"; done | tr '\n' ' ')"
[ "$states" = "COMPLETED COMPLETED FAILED COMPLETED " ] || { echo "array tasks: $states" >&2; exit 1; }
[ "$(job_state "$MID")" = CANCELLED ] || { echo "merge job after a failed task: $(job_state "$MID")" >&2; exit 1; }
echo "slurm: merge job $(job_state "$MID") ($(job_reason "$MID")) after task 2 failed"
grep -q "episode_0001500.npz" "$DIR"/jobs/calvin-shard-"${JID}"_2.out || { echo "task 2's log does not name the bad frame" >&2; exit 1; }
[ ! -e "$DIR/final2" ] || { echo "a merged output exists after the fault" >&2; exit 1; }
[ ! -e "$DIR/shards2/shard-0002-of-0004" ] || [ ! -e "$DIR/shards2/shard-0002-of-0004/manifest.json" ] ||
  { echo "the failed shard left a manifest" >&2; exit 1; }

# Fixed: the whole array resubmitted redoes only task 2; the merge then equals the single run.
cp "$DIR/victim.npz" "$VICTIM"
read -r JID MID < <(submit "$DIR/shards2" "$DIR/final2")
wait_jobs "$JID" "$MID"
[ "$(job_state "$MID")" = COMPLETED ] || { echo "merge after the fix: $(job_state "$MID")" >&2; exit 1; }
skipped="$(for i in 0 1 2 3; do grep -c "skipped" "$DIR"/jobs/calvin-shard-"${JID}"_"$i".out || true; done | tr '\n' ' ')"
[ "$skipped" = "3 3 0 3 " ] || { echo "skipped per task (convert, windows, stats): $skipped" >&2; exit 1; }
CALVIN_TOOL="$EXE" "$PY" tests/python/cluster_check.py "$DIR/single" "$DIR/final2"
echo "slurm: fault cancelled the merge; the rerun redid only shard 2 and merged equal ($(( $(date +%s) - t0 )) s in all)"

# submit.sh is one step. Unsized, the example asked 8 CPUs and 8G a task and 16G for the merge:
# on this node Slurm queued the array for ever (PartitionConfig) and refused the merge. Sized
# from the node, both are accepted and can run (then cancelled); a refused merge cancels the
# queued array; a missing binary queues nothing. (--hold would skip Slurm's check, so none here.)
queued() { squeue -h -o %i 2>/dev/null | wc -l; }
sub() { OUT="$DIR/s3" DATASET="$DATA" FINAL="$DIR/f3" SBATCH_OPTS="--chdir=$DIR/jobs" bash examples/slurm/submit.sh 2 2>&1; }
log="$(CALVIN_TOOL="$EXE" sub)" || { echo "submit.sh with node-sized defaults failed: $log" >&2; exit 1; }
echo "$log" | grep -q "$(nproc) CPUs and 2000M each" || { echo "defaults not sized from the node: $log" >&2; exit 1; }
read -r A M < <(echo "$log" | tail -1)
[ "$(job_reason "${A}_0")" != PartitionConfig ] && [ "$(job_reason "$A")" != PartitionConfig ] ||
  { echo "the sized array can never run: $(job_reason "$A")" >&2; exit 1; }
scancel "$A" "$M"; wait_jobs "$A" "$M"
if log="$(CALVIN_TOOL="$EXE" MERGE_MEM=100000M sub)"; then echo "a refused merge was not an error: $log" >&2; exit 1; fi
echo "$log" | grep -q "cancelled, nothing is left queued" || { echo "refused merge: $log" >&2; exit 1; }
wait_jobs "$(echo "$log" | sed -n 's/^submit.sh: array job \([0-9]*\).*/\1/p')"
[ "$(queued)" = 0 ] || { echo "jobs left queued after a refused merge" >&2; squeue >&2; exit 1; }
if log="$(CALVIN_TOOL=/nonexistent/calvin-tool sub)"; then echo "a missing binary was not an error" >&2; exit 1; fi
echo "$log" | grep -q "not found.*cargo install --path" || { echo "missing binary: $log" >&2; exit 1; }
[ "$(queued)" = 0 ] || { echo "jobs queued without a binary" >&2; exit 1; }
echo "slurm: submit.sh sizes from the node, cancels the array when the merge is refused, checks the binary first"
