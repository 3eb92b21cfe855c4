"""Every command line of the README, run in a fresh clone as a user types it (issue 33): the main
job, the polars snippet, windows and split on the converted output, the LeRobot export. Lines
another runner owns are left to it, and named: `cargo install` and `bash tests/run.sh` (this is
that run), the training lines (tests/training/test_install.py), the LeRobot venv
(tests/lerobot/run.sh). `cargo run --release --` is the binary the tests run (cargo would build
it again in the clone)."""

import os
import re
import shutil
import subprocess
import sys

import pytest

from conftest import REPO, tool_path

EXE = str(tool_path())
OWNED_ELSEWHERE = ("cargo install", "bash tests/run.sh", "pip install", "python -m calvin_tool", "python fixtures/",
                   "python3 -m venv .venv-lerobot", "HF_HUB_OFFLINE=1 .venv-lerobot")


def blocks(text):
    """(language, lines) of each fenced block, continuation lines joined."""
    out = []
    for m in re.finditer(r"^```(\w*)\n(.*?)^```", text, re.S | re.M):
        lines = m.group(2).replace("\\\n", " ").splitlines()
        out.append((m.group(1), [l for l in lines if l.strip()]))
    return out


@pytest.fixture(scope="module")
def clone(tmp_path_factory):
    d = tmp_path_factory.mktemp("readme") / "calvin-tool"
    subprocess.run(["git", "clone", "--quiet", str(REPO), str(d)], check=True, capture_output=True)
    return d


def test_every_readme_line_runs_in_a_fresh_clone(clone):
    text = (clone / "README.md").read_text()
    ran, python, skipped = [], [], []
    for lang, lines in blocks(text):
        if lang == "python":
            python.append("\n".join(lines))
            continue
        for line in lines:
            cmd = line.split("  #")[0].strip()
            if cmd.startswith(OWNED_ELSEWHERE):
                skipped.append(cmd)
                continue
            if not cmd.startswith(("cargo run", ".venv/bin/python")):
                continue  # the command list, the layout: not commands
            if "--to lerobot" in cmd and not shutil.which("ffmpeg"):
                continue
            cmd = cmd.replace("cargo run --release --", EXE).replace(".venv/bin/python", sys.executable)
            p = subprocess.run(["bash", "-c", cmd], cwd=clone, capture_output=True, text=True, timeout=600)
            assert p.returncode == 0, f"{line}\n{p.stderr[-3000:]}"
            ran.append((line, p.stdout))
    assert any("convert fixtures/mini_D --out out/mini_D " in l for l, _ in ran), ran
    assert {"cargo install --path . --locked", "bash tests/run.sh"} <= set(skipped), skipped  # named above
    assert any("windows out/mini_D" in l for l, _ in ran) and any("split out/mini_D" in l for l, _ in ran)
    shape = next(o for l, o in ran if "labeled.npy" in l)
    assert re.fullmatch(r"\(\d+, 64, \d+\)\n", shape), shape
    assert (clone / "out" / "mini_D" / "splits" / "manifest.json").is_file()
    # the polars snippet, after the main job
    assert python
    for code in python:
        p = subprocess.run([sys.executable, "-c", code], cwd=clone, capture_output=True, text=True, timeout=120)
        assert p.returncode == 0, p.stderr
        rows = re.findall(r"│ (\w+)\s+┆ (\w+)\s+┆ (\d+)\s+│", p.stdout)
        assert sorted(rows) == [("training", "D", "200"), ("validation", "D", "140")], p.stdout
