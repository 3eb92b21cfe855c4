#!/usr/bin/env bash
# Runs every test: the Rust suite (cargo test), the Python checks that read our outputs with
# numpy, pyarrow and polars, and the benchmark's smoke mode. Installs the Python packages into
# .venv on first use.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=.venv/bin/python
if [ ! -x "$PY" ] || ! "$PY" -c "import numpy, pyarrow, polars, yaml, omegaconf, pytest, mcap, mcap_ros2, rerun, zstandard, foxglove_schemas_protobuf, mcap_protobuf" 2>/dev/null; then
  echo "tests/run.sh: creating .venv and installing tests/python/requirements.txt (numpy, pyarrow, polars, mcap, rerun-sdk, ...): about a minute the first time" >&2
  python3 -m venv .venv
  "$PY" -m pip install --quiet --disable-pip-version-check -r tests/python/requirements.txt
fi

# The release profile: the README's main job already built it, so only the test harnesses compile.
cargo test --release --locked
CALVIN_TOOL="$PWD/target/release/calvin-tool" "$PY" -m pytest -q -rs tests/python
# The benchmark in smoke mode: every command and baseline runs on 120 frames and their outputs
# agree; nothing is timed (docs/BENCHMARKS.md has the real run).
"$PY" bench/run.py --smoke
