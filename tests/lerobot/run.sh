#!/usr/bin/env bash
# LeRobot's own loader on our export (tests/lerobot/check_lerobot.py). Not part of tests/run.sh:
# lerobot needs torch (~8 GB installed, with its CUDA wheels), so it gets a venv of its own, .venv-lerobot, made on
# first use. Needs ffmpeg (Debian's package) for the video cases.
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=.venv-lerobot/bin/python
if [ ! -x "$PY" ] || ! "$PY" -c "import lerobot, yaml" 2>/dev/null; then
  echo "tests/lerobot/run.sh: creating .venv-lerobot with lerobot 0.4.4 (torch included: several minutes)" >&2
  python3 -m venv .venv-lerobot
  "$PY" -m pip install --quiet --disable-pip-version-check "lerobot==0.4.4" pyyaml
fi
# lerobot 0.3.3, the last release that reads the v2.1 layout, in a venv of its own.
PY21=.venv-lerobot-0.3/bin/python
if [ ! -x "$PY21" ] || ! "$PY21" -c "import lerobot, yaml" 2>/dev/null; then
  echo "tests/lerobot/run.sh: creating .venv-lerobot-0.3 with lerobot 0.3.3 (the v2.1 layout)" >&2
  python3 -m venv .venv-lerobot-0.3
  "$PY21" -m pip install --quiet --disable-pip-version-check "lerobot==0.3.3" pyyaml
fi
# lerobot 0.6 (depth maps) needs Python >= 3.12: a python3.12 on PATH, or pyenv's.
PY312="$(command -v python3.12 || ls -d "$HOME"/.pyenv/versions/3.12*/bin/python 2>/dev/null | tail -1 || true)"
PY06=.venv-lerobot-0.6/bin/python
if [ -n "$PY312" ] && { [ ! -x "$PY06" ] || ! "$PY06" -c "import lerobot.datasets, yaml" 2>/dev/null; }; then
  echo "tests/lerobot/run.sh: creating .venv-lerobot-0.6 with lerobot 0.6.1 (depth)" >&2
  "$PY312" -m venv .venv-lerobot-0.6
  "$PY06" -m pip install --quiet --disable-pip-version-check "lerobot[dataset]==0.6.1" pyyaml
fi
[ -x target/release/calvin-tool ] || cargo build --release --locked
SAMPLE="${CALVIN_SIM_SAMPLE:-$(cd .. && pwd)/shared/data/calvin_sim_sample}"
HF_HUB_OFFLINE=1 "$PY" tests/lerobot/check_lerobot.py "$PWD/target/release/calvin-tool" "$SAMPLE"
HF_HUB_OFFLINE=1 "$PY21" tests/lerobot/check_lerobot.py "$PWD/target/release/calvin-tool" "$SAMPLE"
if [ -x "$PY06" ]; then
  HF_HUB_OFFLINE=1 "$PY06" tests/lerobot/check_lerobot.py "$PWD/target/release/calvin-tool" "$SAMPLE"
else
  echo "tests/lerobot/run.sh: no Python 3.12 here: lerobot 0.6 (depth) not checked" >&2
fi
