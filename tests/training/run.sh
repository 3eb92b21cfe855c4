#!/usr/bin/env bash
# The training side (docs/training.md): installs this checkout's `calvin_tool` package with pip
# (maturin builds the calvin-tool binary, reusing target/) into a venv that has torch, then runs
# tests/training: the readers against numpy and Parquet, the DataLoader, leakage, the reference
# backend's CPU smoke training, a fresh `pip install .`, the README's training lines and the
# loader benchmark's smoke run. The venv is .venv-training, or $CALVIN_TRAINING_VENV (.ci/run keeps
# it in its cache: torch is ~2.5 GB of wheels).
set -euo pipefail
cd "$(dirname "$0")/../.."
VENV="${CALVIN_TRAINING_VENV:-$PWD/.venv-training}"
PY="$VENV/bin/python"
if [ ! -x "$PY" ] || ! "$PY" -c "import torch, numpy, pyarrow, yaml, pytest, maturin, omegaconf" 2>/dev/null; then
  echo "tests/training/run.sh: creating $VENV with torch from PyPI (~2.5 GB of CUDA wheels; ~4 min the first time)" >&2
  python3 -m venv "$VENV"
  "$PY" -m pip install --quiet --disable-pip-version-check -r tests/training/requirements.txt
fi
# This checkout, as a user installs it (no build isolation: maturin is in the venv already).
PATH="$VENV/bin:$PATH" "$PY" -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation --force-reinstall .
PATH="$VENV/bin:$PATH" "$PY" -m pytest -q -rs tests/training "$@"
