#!/usr/bin/env bash
# The RLDS side (docs/rlds.md): `convert --to rlds` read by TensorFlow Datasets. Runs tests/rlds in
# a venv of its own with tensorflow-cpu and tensorflow-datasets from PyPI (a 1.8 GB venv, under a
# minute to install the first time), kept out of .venv: $CALVIN_RLDS_VENV, or
# ~/.cache/calvin-tool-ci/venv-rlds (.ci/run keeps it in its cache). The binary is $CALVIN_TOOL
# (tests/run.sh passes its copy), else target/release/calvin-tool.
set -euo pipefail
cd "$(dirname "$0")/../.."
VENV="${CALVIN_RLDS_VENV:-${XDG_CACHE_HOME:-$HOME/.cache}/calvin-tool-ci/venv-rlds}"
PY="$VENV/bin/python"
if [ ! -x "$PY" ] || ! "$PY" -c "import tensorflow, tensorflow_datasets, numpy, pytest, xdist, importlib_resources" 2>/dev/null; then
  echo "tests/rlds/run.sh: creating $VENV with tensorflow-cpu and tensorflow-datasets from PyPI (a 1.8 GB venv; under a minute the first time)" >&2
  mkdir -p "$(dirname "$VENV")"
  if ! python3 -m venv "$VENV" || ! "$PY" -m pip install --quiet --disable-pip-version-check -r tests/rlds/requirements.txt; then
    rm -rf "$VENV"
    echo "could not make $VENV (python3 -m venv, then pip install -r tests/rlds/requirements.txt from PyPI; the error is above)" >&2
    exit 1
  fi
fi
# --venv-only: only make the venv (tests/run.sh skips the stage, with the reason, where it cannot).
if [ "${1:-}" = "--venv-only" ]; then exit 0; fi
export CALVIN_TOOL="${CALVIN_TOOL:-$PWD/target/release/calvin-tool}"
# TensorFlow's start-up chatter (CPU features, oneDNN) is not a test result.
export TF_CPP_MIN_LOG_LEVEL=2
"$PY" -m pytest -q -rs -n "${CALVIN_TEST_WORKERS:-2}" -p no:cacheprovider tests/rlds "$@"
