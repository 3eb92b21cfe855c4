#!/usr/bin/env bash
# Renders a real Rerun viewer screenshot of a converted fixture episode, headless (CPU Vulkan under
# Xvfb), for docs/mcap.md. Not part of CI. Needs: apt-get install xvfb mesa-vulkan-drivers, and
# rerun-sdk (tests/run.sh puts it in .venv).
set -euo pipefail
cd "$(dirname "$0")/.."
RERUN=${RERUN:-.venv/bin/rerun}
work=$(mktemp -d)
trap 'kill "$xvfb" 2>/dev/null || true; rm -rf "$work"' EXIT

TOOL=${CALVIN_TOOL:-}
if [ -z "$TOOL" ]; then cargo build --quiet --release; TOOL=target/release/calvin-tool; fi
"$TOOL" convert fixtures/mini_D --out "$work/out" --splits training --quiet
"$RERUN" mcap convert --application-id calvin "$work/out/mcap/training/episode_0000260_0000339.mcap" -o "$work/ep.rrd"

"$(dirname "$RERUN")/python" docs/calvin_blueprint.py "$work/calvin.rbl"

Xvfb :77 -screen 0 1600x1000x24 >/dev/null 2>&1 &
xvfb=$!
sleep 2
# --bind 127.0.0.1 keeps the viewer's gRPC port on loopback; it exits after the screenshot.
DISPLAY=:77 timeout 120 "$RERUN" --bind 127.0.0.1 --port 9878 --window-size 1400x900 \
  --screenshot-to docs/img/rerun_episode.png "$work/ep.rrd" "$work/calvin.rbl"
echo "wrote docs/img/rerun_episode.png"
