#!/usr/bin/env bash
# Fuzz every target for SECONDS each (default 60): cargo-fuzz (libFuzzer + AddressSanitizer) on
# the stable toolchain, with RUSTC_BOOTSTRAP=1 unlocking the -Z flags cargo-fuzz passes.
# Needs `cargo install cargo-fuzz` and the seeds (made here from fixtures/ and a convert).
# Crashes land in fuzz/artifacts/<target>/; each one found became a regression test.
set -euo pipefail
cd "$(dirname "$0")"
SECONDS_EACH="${1:-60}"
# A fixed seed by default: the CI smoke replays exactly what was run here (FUZZ_SEED=0: random).
SEED="${FUZZ_SEED:-1}"
export RUSTC_BOOTSTRAP=1
command -v cargo-fuzz >/dev/null || cargo install cargo-fuzz --locked --quiet
PY="${PY:-../.venv/bin/python}"
[ -x ../target/release/calvin-tool ] || (cd .. && cargo build --release --locked --quiet)
"$PY" make_seeds.py ../target/release/calvin-tool
# CALVIN_FUZZ_TARGET_DIR: a build folder kept between runs (.ci/run passes one outside the clone).
TD=(); [ -n "${CALVIN_FUZZ_TARGET_DIR:-}" ] && TD=(--target-dir "$CALVIN_FUZZ_TARGET_DIR")
t0=$SECONDS
cargo fuzz build -O --debug-assertions "${TD[@]}"
echo "fuzz/run.sh: build took $((SECONDS - t0)) s" >&2
for t in $(cargo fuzz list); do
  echo "== fuzz $t for ${SECONDS_EACH}s"
  # -malloc_limit_mb: a lying size that becomes a 1 GiB allocation is a finding, not a slow run.
  cargo fuzz run -O --debug-assertions "${TD[@]}" "$t" "corpus/$t" -- \
    -max_total_time="$SECONDS_EACH" -seed="$SEED" -rss_limit_mb=2048 -malloc_limit_mb=1024 -timeout=10 -print_final_stats=1 2>&1 \
    | grep -E "stat::number_of_executed_units|stat::peak_rss|Done|SUMMARY|panicked|ERROR" || true
  if ls "artifacts/$t"/crash-* "artifacts/$t"/oom-* "artifacts/$t"/timeout-* >/dev/null 2>&1; then
    echo "fuzz $t: findings in fuzz/artifacts/$t" >&2
    exit 1
  fi
done
