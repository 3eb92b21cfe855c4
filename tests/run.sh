#!/usr/bin/env bash
# Runs every test: the Rust suite (cargo test) and the Python checks that read our outputs with
# numpy, pyarrow and polars. Installs the Python packages into .venv on first use.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=.venv/bin/python
if [ ! -x "$PY" ] || ! "$PY" -c "import numpy, pyarrow, polars, yaml, omegaconf, pytest, mcap, mcap_ros2, rerun" 2>/dev/null; then
  python3 -m venv .venv
  "$PY" -m pip install --quiet --disable-pip-version-check -r tests/python/requirements.txt
fi

cargo test --locked
CALVIN_TOOL="$PWD/target/debug/calvin-tool" "$PY" -m pytest -q tests/python
