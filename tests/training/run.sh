#!/usr/bin/env bash
# The training side (docs/training.md): installs this checkout's `calvin_tool` package with pip
# (maturin builds the calvin-tool binary, in target/) into a venv that has torch, then runs
# tests/training: the readers against numpy and Parquet, the DataLoader, leakage, the reference
# backend's CPU smoke training, a fresh `pip install .`, the README's training lines and the
# loader benchmark's smoke run. The venv is .venv-training, or $CALVIN_TRAINING_VENV (.ci/run keeps
# it in its cache: torch makes it a 5.9 GB venv).
set -euo pipefail
cd "$(dirname "$0")/../.."
VENV="${CALVIN_TRAINING_VENV:-$PWD/.venv-training}"
# maturin's cargo builds in target/ (the release build's artifacts are reused: no second cold
# build); tests/run.sh's pytest and Slurm stages run their own copy of the binary
# (target/tests-bin/), so a rebuild here cannot replace it under them.
export CARGO_TARGET_DIR="${CALVIN_TRAINING_TARGET:-$PWD/target}"
PY="$VENV/bin/python"
if [ ! -x "$PY" ] || ! "$PY" -c "import torch, numpy, pyarrow, yaml, pytest, maturin, omegaconf" 2>/dev/null; then
  echo "tests/training/run.sh: creating $VENV with torch from PyPI (a 5.9 GB venv with its CUDA wheels; ~5 min the first time)" >&2
  python3 -m venv "$VENV"
  "$PY" -m pip install --quiet --disable-pip-version-check -r tests/training/requirements.txt
fi
# This checkout, as a user installs it (no build isolation: maturin is in the venv already).
PATH="$VENV/bin:$PATH" "$PY" -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation --force-reinstall .
PATH="$VENV/bin:$PATH" "$PY" -m pytest -q -rs --durations=8 tests/training "$@"
