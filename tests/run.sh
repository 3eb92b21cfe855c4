#!/usr/bin/env bash
# Runs every test: the Rust suite (cargo test), the Python checks that read our outputs with
# numpy, pyarrow and polars, and the benchmark's smoke mode. Installs the Python packages into
# .venv on first use.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=.venv/bin/python
if [ ! -x "$PY" ] || ! "$PY" -c "import numpy, pyarrow, polars, yaml, omegaconf, pytest, mcap, mcap_ros2, rerun, zstandard, foxglove_schemas_protobuf, mcap_protobuf" 2>/dev/null; then
  python3 -m venv .venv
  "$PY" -m pip install --quiet --disable-pip-version-check -r tests/python/requirements.txt
fi

cargo test --locked
CALVIN_TOOL="$PWD/target/debug/calvin-tool" "$PY" -m pytest -q tests/python
# The benchmark in smoke mode: every command and baseline runs on 120 frames and their outputs
# agree; nothing is timed (docs/BENCHMARKS.md has the real run).
"$PY" bench/run.py --smoke
