#!/usr/bin/env bash
# Renders real Rerun viewer screenshots of a converted episode of CALVIN's simulator sample,
# headless (CPU Vulkan under Xvfb), for docs/mcap.md: the .mcap opened as it is (no blueprint),
# and the .rrd with docs/calvin_blueprint.py's layout. Not part of CI. Needs: apt-get install xvfb
# mesa-vulkan-drivers, and rerun-sdk (tests/run.sh puts it in .venv).
#
#   bash docs/make_screenshot.sh              # writes the two screenshots into a new temp folder
#   bash docs/make_screenshot.sh --update     # replaces the tracked docs/img/rerun_*.png
set -euo pipefail
cd "$(dirname "$0")/.."
case "${1:-}" in
  --update) IMG=docs/img ;;
  "") IMG=$(mktemp -d /tmp/calvin-screenshots-XXXXXX) ;;
  *) echo "usage: docs/make_screenshot.sh [--update]" >&2; exit 2 ;;
esac
RERUN=${RERUN:-.venv/bin/rerun}
SAMPLE=${CALVIN_SIM_SAMPLE:-../shared/data/calvin_sim_sample}
work=$(mktemp -d)
xvfb=
trap '[ -n "$xvfb" ] && kill "$xvfb" 2>/dev/null; rm -rf "$work"' EXIT

TOOL=${CALVIN_TOOL:-}
if [ -z "$TOOL" ]; then cargo build --quiet --release; TOOL=target/release/calvin-tool; fi
"$TOOL" convert "$SAMPLE" --out "$work/out" --splits training --to mcap --quiet
mcap=$(ls "$work"/out/mcap/training/*.mcap | head -1)
"$RERUN" mcap convert --application-id calvin "$mcap" -o "$work/ep.rrd"
"$(dirname "$RERUN")/python" docs/calvin_blueprint.py "$work/calvin.rbl"

Xvfb :77 -screen 0 1600x1000x24 >/dev/null 2>&1 &
xvfb=$!
sleep 2
# --bind 127.0.0.1 keeps the viewer's gRPC port on loopback; it exits after the screenshot.
DISPLAY=:77 timeout 120 "$RERUN" --bind 127.0.0.1 --port 9878 --window-size 1400x900 \
  --screenshot-to "$IMG/rerun_3d_no_blueprint.png" "$mcap"
DISPLAY=:77 timeout 120 "$RERUN" --bind 127.0.0.1 --port 9879 --window-size 1400x900 \
  --screenshot-to "$IMG/rerun_episode.png" "$work/ep.rrd" "$work/calvin.rbl"
echo "wrote $IMG/rerun_3d_no_blueprint.png and $IMG/rerun_episode.png"
