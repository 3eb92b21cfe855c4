#!/usr/bin/env bash
# Fuzz every target for SECONDS each (default 60): cargo-fuzz (libFuzzer + AddressSanitizer) on
# the stable toolchain, with RUSTC_BOOTSTRAP=1 unlocking the -Z flags cargo-fuzz passes.
# Needs `cargo install cargo-fuzz` and the seeds (made here from fixtures/ and a convert).
# Crashes land in fuzz/artifacts/<target>/; each one found became a regression test.
set -euo pipefail
cd "$(dirname "$0")"
# `--build-only`: compile the targets and stop (.ci/run starts this at low priority beside the
# tests, whose training, Slurm and loader stages leave a core idle, and fuzzes after them).
BUILD_ONLY=0
if [ "${1:-}" = --build-only ]; then BUILD_ONLY=1; shift; fi
SECONDS_EACH="${1:-60}"
# A fixed seed by default: the CI smoke replays exactly what was run here (FUZZ_SEED=0: random).
SEED="${FUZZ_SEED:-1}"
export RUSTC_BOOTSTRAP=1
command -v cargo-fuzz >/dev/null || cargo install cargo-fuzz --locked --quiet
# CALVIN_FUZZ_TARGET_DIR: a build folder kept between runs (.ci/run passes one outside the clone).
TD=(); [ -n "${CALVIN_FUZZ_TARGET_DIR:-}" ] && TD=(--target-dir "$CALVIN_FUZZ_TARGET_DIR")
t0=$SECONDS
cargo fuzz build -O --debug-assertions "${TD[@]}"
echo "fuzz/run.sh: build took $((SECONDS - t0)) s" >&2
[ "$BUILD_ONLY" = 1 ] && exit 0
PY="${PY:-../.venv/bin/python}"
[ -x ../target/release/calvin-tool ] || (cd .. && cargo build --release --locked --quiet)
"$PY" make_seeds.py ../target/release/calvin-tool
# The targets run JOBS at a time (default: one a core): each libFuzzer run is one process on one
# core, so on 2 cores two targets at once take half the wall time of one after another.
JOBS="${FUZZ_JOBS:-$(nproc)}"
LOGS=$(mktemp -d)
trap 'rm -rf "$LOGS"' EXIT
# The targets' scratch files (src/fuzzing.rs) go under LOGS: libFuzzer exits without cleaning up.
export TMPDIR="$LOGS/tmp"
mkdir "$TMPDIR"
fuzz_one() {
  local t=$1
  # -malloc_limit_mb: a lying size that becomes a 1 GiB allocation is a finding, not a slow run.
  cargo fuzz run -O --debug-assertions "${TD[@]}" "$t" "corpus/$t" -- \
    -max_total_time="$SECONDS_EACH" -seed="$SEED" -rss_limit_mb=2048 -malloc_limit_mb=1024 -timeout=10 \
    -print_final_stats=1 >"$LOGS/$t.log" 2>&1 || true
}
TARGETS=$(cargo fuzz list)
running=0
for t in $TARGETS; do
  fuzz_one "$t" &
  running=$((running + 1))
  if [ "$running" -ge "$JOBS" ]; then wait -n || true; running=$((running - 1)); fi
done
wait
# Each target's summary, in order, after all ran (interleaved output would be unreadable).
FOUND=0
for t in $TARGETS; do
  echo "== fuzz $t for ${SECONDS_EACH}s"
  grep -E "stat::number_of_executed_units|stat::peak_rss|Done|SUMMARY|panicked|ERROR" "$LOGS/$t.log" || true
  # A run that never reached the end of its time (it did not start, or died outside libFuzzer's
  # own reports) fails too: a smoke that ran nothing must not pass.
  if ! grep -q "^Done " "$LOGS/$t.log"; then
    echo "fuzz $t: did not run to its end; its output:" >&2
    tail -20 "$LOGS/$t.log" >&2
    FOUND=1
  fi
  if ls "artifacts/$t"/crash-* "artifacts/$t"/oom-* "artifacts/$t"/timeout-* >/dev/null 2>&1; then
    echo "fuzz $t: findings in fuzz/artifacts/$t" >&2
    FOUND=1
  fi
done
exit "$FOUND"
