#!/usr/bin/env bash
# Re-run the benchmark of docs/BENCHMARKS.md: ./docs/bench/run.sh [FRAMES] (default 4000).
# Needs hyperfine (apt-get install hyperfine) and the .venv of tests/run.sh (numpy, pyarrow).
set -euo pipefail
cd "$(dirname "$0")/../.."
N=${1:-4000}
PY=${PY:-.venv/bin/python}
DATA=${BENCH_DATA:-/tmp/calvin-bench-$N}
[ -d "$DATA/training" ] || "$PY" docs/bench/make_data.py "$DATA" "$N"
cargo build --release --quiet
cat "$DATA"/training/*.npz > /dev/null   # warm the page cache for both
hyperfine --warmup 1 --runs 5 --export-markdown /tmp/calvin-bench.md \
  -n "calvin-tool convert --to parquet" "target/release/calvin-tool convert $DATA --to parquet --out /tmp/calvin-bench-out --force --quiet" \
  -n "numpy + pyarrow baseline" "$PY docs/bench/baseline.py $DATA/training /tmp/calvin-bench-baseline.parquet"
cat /tmp/calvin-bench.md
