#!/usr/bin/env bash
# Runs every test: the Rust suite (cargo test), the Python checks that read our outputs with
# numpy, pyarrow and polars, the training side (tests/training, with torch), and the benchmark's
# smoke mode. Installs the Python packages into .venv on first use.
#
# Every stage runs, whatever an earlier one did; at the end a summary gives each stage's result
# and time, and the exit status is 1 when any stage failed (tests/python/test_first_month.py).
set -uo pipefail
cd "$(dirname "$0")/.."

PY=.venv/bin/python
if [ ! -x "$PY" ] || ! "$PY" -c "import numpy, pyarrow, polars, yaml, omegaconf, pytest, pandas, datasets, mcap, mcap_ros2, rerun, zstandard, foxglove_schemas_protobuf, mcap_protobuf, playwright, PIL, xdist, xxhash" 2>/dev/null; then
  echo "tests/run.sh: creating .venv and installing tests/python/requirements.txt (numpy, pyarrow, polars, pandas, datasets, mcap, rerun-sdk, playwright, ...): about a minute the first time" >&2
  python3 -m venv .venv && "$PY" -m pip install --quiet --disable-pip-version-check -r tests/python/requirements.txt \
    || { echo "tests/run.sh: could not set up .venv" >&2; exit 1; }
fi

# One line per stage: name, result (ok, FAILED (exit N), skipped: why), seconds.
SUMMARY=()
FAILED=0
stage() {
  local name=$1; shift
  local t0=$SECONDS rc=0
  echo "tests/run.sh: == $name" >&2
  "$@" || rc=$?
  local dt=$((SECONDS - t0))
  if [ "$rc" = 0 ]; then
    SUMMARY+=("$(printf '%-34s ok          %5d s' "$name" "$dt")")
  else
    FAILED=1
    SUMMARY+=("$(printf '%-34s FAILED (exit %s) %5d s' "$name" "$rc" "$dt")")
  fi
  echo "tests/run.sh: $name took $dt s" >&2
}
skipped() {
  # CI (CALVIN_REQUIRE_ALL=1, .ci/run) installs what every stage needs: there a skip is a failure.
  if [ "${CALVIN_REQUIRE_ALL:-}" = 1 ]; then
    FAILED=1
    SUMMARY+=("$(printf '%-34s FAILED (skipped under CALVIN_REQUIRE_ALL=1: %s)' "$1" "$2")")
  else
    SUMMARY+=("$(printf '%-34s skipped: %s' "$1" "$2")")
  fi
  echo "tests/run.sh: $1 skipped ($2)" >&2
}

# The release profile: the README's main job already built it, so only the test harnesses compile.
stage "cargo test" cargo test --release --locked
# The Python and Slurm stages run a copy of the binary cargo test built, so that a
# `pip install .` in this checkout meanwhile (maturin's cargo writes target/release/) cannot
# replace it under them; tests/training builds its package in a target folder of its own.
TOOL="$PWD/target/tests-bin/calvin-tool"
mkdir -p target/tests-bin && cp -f target/release/calvin-tool "$TOOL.tmp" && mv -f "$TOOL.tmp" "$TOOL" \
  || TOOL="$PWD/target/release/calvin-tool"
# On every core (pytest-xdist): each test has its own temporary folders, and session fixtures are
# made once per worker (the cluster data once per run: conftest's made_once). --dist worksteal: a
# worker that runs out takes queued tests from the other. CALVIN_TEST_WORKERS=0 runs them in this
# process, one after another.
stage "pytest tests/python" env CALVIN_TOOL="$TOOL" "$PY" -m pytest -q -rs --durations=12 -n "${CALVIN_TEST_WORKERS:-2}" --dist worksteal tests/python
# Sharded runs through a real one-node Slurm (needs root and Debian's slurm packages; .ci/run
# installs them): a 4-task array and a dependent merge, equal to a single run; a fault case.
if [ "$(id -u)" = 0 ] && command -v slurmctld >/dev/null && command -v sbatch >/dev/null && command -v munged >/dev/null; then
  stage "Slurm test" env PY="$PWD/$PY" CALVIN_TOOL="$TOOL" bash tests/slurm/run.sh
else
  skipped "Slurm test" "needs root and slurmctld slurmd slurm-client munge: apt-get install them, as .ci/run does"
fi
# The training side (docs/training.md): `pip install .` into a venv with torch (.venv-training),
# the readers against numpy and Parquet, the DataLoader, the reference backend's CPU smoke
# training, a fresh install without torch, the README's training lines.
stage "training (tests/training/run.sh)" bash tests/training/run.sh
# LeRobot's own loader (0.4.4 on the v3.0 layout, 0.3.3 on v2.1) over our export of mini_D's
# smallest case, each in a venv of its own with torch (tests/lerobot/run.sh has every case).
stage "LeRobot loaders (tests/lerobot/run.sh)" env CALVIN_TOOL="$TOOL" bash tests/lerobot/run.sh --smallest
# The RLDS export (docs/rlds.md) read by TensorFlow Datasets, in a venv of its own with
# tensorflow-cpu and tensorflow-datasets (tests/rlds/run.sh makes it; 1.8 GB): skipped with the
# reason where it cannot be made (no network, no python3 venv).
# (Its output is kept and echoed, not passed through `tee /dev/stderr`: that reopens stderr, and
# where stderr is a file, CI's log, it truncates everything written before.)
RLDS_OK=0; RLDS_WHY=$(bash tests/rlds/run.sh --venv-only 2>&1) || RLDS_OK=$?
[ -n "$RLDS_WHY" ] && echo "$RLDS_WHY" >&2
if [ "$RLDS_OK" = 0 ]; then
  stage "rlds (tests/rlds/run.sh)" env CALVIN_TOOL="$TOOL" bash tests/rlds/run.sh
else
  skipped "rlds (tests/rlds/run.sh)" "${RLDS_WHY##*$'\n'}"
fi
# The benchmark in smoke mode: every command and baseline runs on 120 frames and their outputs
# agree; nothing is timed (docs/BENCHMARKS.md has the real run).
stage "benchmark smoke (bench/run.py)" "$PY" bench/run.py --smoke
stage "benchmark smoke (bench/archive.py)" "$PY" bench/archive.py --smoke
stage "benchmark smoke (bench/calvin_out.py)" "$PY" bench/calvin_out.py --smoke
stage "benchmark smoke (bench/http_remote.py)" "$PY" bench/http_remote.py --smoke

echo "tests/run.sh: summary" >&2
for l in "${SUMMARY[@]}"; do echo "  $l" >&2; done
if [ "$FAILED" != 0 ]; then
  echo "tests/run.sh: FAILED (a stage above failed)" >&2
  exit 1
fi
echo "tests/run.sh: all stages passed" >&2
