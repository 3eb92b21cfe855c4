#!/usr/bin/env bash
# LeRobot's own loader on our export (tests/lerobot/check_lerobot.py): lerobot 0.4.4 (the v3.0
# layout) and 0.3.3 (v2.1). lerobot needs torch (~8 GB installed with its CUDA wheels), so each
# release gets a venv of its own, made on first use: CALVIN_LEROBOT_VENV and CALVIN_LEROBOT03_VENV
# (.ci/run keeps them in its cache; ~6 and ~7 min to install), else .venv-lerobot and
# .venv-lerobot-0.3 here. Needs ffmpeg (Debian's package) for the video cases.
#   bash tests/lerobot/run.sh              every case, and lerobot 0.6.1 (depth) where a Python 3.12 is
#   bash tests/lerobot/run.sh --smallest   mini_D's training recordings only (tests/run.sh, CI)
set -euo pipefail
cd "$(dirname "$0")/../.."
SMALLEST=()
if [ "${1:-}" = "--smallest" ]; then SMALLEST=(--smallest); fi
venv() {  # venv DIR SPEC: DIR with SPEC installed (made or repaired when its import fails)
  local dir=$1 spec=$2
  if [ ! -x "$dir/bin/python" ] || ! "$dir/bin/python" -c "import lerobot, yaml" 2>/dev/null; then
    echo "tests/lerobot/run.sh: creating $dir with $spec (torch included: several minutes)" >&2
    python3 -m venv "$dir"
    "$dir/bin/python" -m pip install --quiet --disable-pip-version-check "$spec" pyyaml
  fi
}
V04="${CALVIN_LEROBOT_VENV:-$PWD/.venv-lerobot}"
V03="${CALVIN_LEROBOT03_VENV:-$PWD/.venv-lerobot-0.3}"
venv "$V04" "lerobot==0.4.4"
# lerobot 0.3.3, the last release that reads the v2.1 layout.
venv "$V03" "lerobot==0.3.3"
TOOL="${CALVIN_TOOL:-$PWD/target/release/calvin-tool}"
[ -x "$TOOL" ] || { cargo build --release --locked; TOOL="$PWD/target/release/calvin-tool"; }
SAMPLE="${CALVIN_SIM_SAMPLE:-$(cd .. && pwd)/shared/data/calvin_sim_sample}"
HF_HUB_OFFLINE=1 "$V04/bin/python" tests/lerobot/check_lerobot.py "$TOOL" "$SAMPLE" "${SMALLEST[@]}"
HF_HUB_OFFLINE=1 "$V03/bin/python" tests/lerobot/check_lerobot.py "$TOOL" "$SAMPLE" "${SMALLEST[@]}"
if [ ${#SMALLEST[@]} -gt 0 ]; then exit 0; fi
# lerobot 0.6 (depth maps) needs Python >= 3.12: a python3.12 on PATH, or pyenv's.
PY312="$(command -v python3.12 || ls -d "$HOME"/.pyenv/versions/3.12*/bin/python 2>/dev/null | tail -1 || true)"
PY06=.venv-lerobot-0.6/bin/python
if [ -n "$PY312" ] && { [ ! -x "$PY06" ] || ! "$PY06" -c "import lerobot.datasets, yaml" 2>/dev/null; }; then
  echo "tests/lerobot/run.sh: creating .venv-lerobot-0.6 with lerobot 0.6.1 (depth)" >&2
  "$PY312" -m venv .venv-lerobot-0.6
  "$PY06" -m pip install --quiet --disable-pip-version-check "lerobot[dataset]==0.6.1" pyyaml
fi
if [ -x "$PY06" ]; then
  HF_HUB_OFFLINE=1 "$PY06" tests/lerobot/check_lerobot.py "$TOOL" "$SAMPLE"
else
  echo "tests/lerobot/run.sh: no Python 3.12 here: lerobot 0.6 (depth) not checked" >&2
fi
