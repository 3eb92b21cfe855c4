#!/usr/bin/env bash
# Runs every test: the Rust suite (cargo test), the Python checks that read our outputs with
# numpy, pyarrow and polars, the training side (tests/training, with torch), and the benchmark's
# smoke mode. Installs the Python packages into
# .venv on first use.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=.venv/bin/python
if [ ! -x "$PY" ] || ! "$PY" -c "import numpy, pyarrow, polars, yaml, omegaconf, pytest, pandas, datasets, mcap, mcap_ros2, rerun, zstandard, foxglove_schemas_protobuf, mcap_protobuf, playwright, PIL" 2>/dev/null; then
  echo "tests/run.sh: creating .venv and installing tests/python/requirements.txt (numpy, pyarrow, polars, pandas, datasets, mcap, rerun-sdk, playwright, ...): about a minute the first time" >&2
  python3 -m venv .venv
  "$PY" -m pip install --quiet --disable-pip-version-check -r tests/python/requirements.txt
fi

# Each stage's wall time on stderr.
t0=$SECONDS
took() { echo "tests/run.sh: $1 took $((SECONDS - t0)) s" >&2; t0=$SECONDS; }
# The release profile: the README's main job already built it, so only the test harnesses compile.
cargo test --release --locked
took "cargo test"
CALVIN_TOOL="$PWD/target/release/calvin-tool" "$PY" -m pytest -q -rs tests/python
took "pytest"
# Sharded runs through a real one-node Slurm (needs root and Debian's slurm packages; .ci/run
# installs them): a 4-task array and a dependent merge, equal to a single run; a fault case.
if [ "$(id -u)" = 0 ] && command -v slurmctld >/dev/null && command -v sbatch >/dev/null && command -v munged >/dev/null; then
  PY="$PWD/$PY" CALVIN_TOOL="$PWD/target/release/calvin-tool" bash tests/slurm/run.sh
  took "Slurm test"
else
  echo "tests/run.sh: Slurm test skipped (needs root and slurmctld slurmd slurm-client munge: apt-get install them, as .ci/run does)" >&2
fi
# The training side (docs/training.md): `pip install .` into a venv with torch (.venv-training,
# ~2.5 GB the first time), the readers against numpy and Parquet, the DataLoader, the reference
# backend's CPU smoke training, a fresh install without torch, the README's training lines.
bash tests/training/run.sh
took "training tests (tests/training/run.sh)"
# The benchmark in smoke mode: every command and baseline runs on 120 frames and their outputs
# agree; nothing is timed (docs/BENCHMARKS.md has the real run).
"$PY" bench/run.py --smoke
"$PY" bench/archive.py --smoke
took "benchmark smoke"
