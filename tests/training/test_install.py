"""`pip install .` as a new user runs it, the README's training lines as written, and the loader
benchmark's smoke run."""

import os
import re
import shutil
import subprocess
import sys
import venv
from pathlib import Path

from conftest import REPO


def test_pip_install_into_a_fresh_venv_without_torch(tmp_path):
    """numpy is the only dependency: the command and the readers work, the backend says it needs torch."""
    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=True)
    py, bin_ = env_dir / "bin" / "python", env_dir / "bin"
    p = subprocess.run([py, "-m", "pip", "install", "--quiet", "--disable-pip-version-check", str(REPO)],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr[-3000:]
    version = subprocess.run([bin_ / "calvin-tool", "--version"], capture_output=True, text=True)
    cargo = re.search(r'^version = "([^"]+)"', (REPO / "Cargo.toml").read_text(), re.M).group(1)
    assert version.returncode == 0 and version.stdout.strip() == f"calvin-tool {cargo}"
    probe = subprocess.run([py, "-c", "import calvin_tool, numpy; from calvin_tool.data import Windows, Frames, FewShot;"
                            "print(calvin_tool.__version__, calvin_tool.__file__)"],
                           capture_output=True, text=True, cwd=tmp_path)
    assert probe.returncode == 0, probe.stderr
    assert probe.stdout.split()[0] == cargo and str(env_dir) in probe.stdout
    no_torch = subprocess.run([py, "-c", "import torch"], capture_output=True)
    assert no_torch.returncode != 0  # nothing pulled torch in
    p = subprocess.run([py, "-m", "calvin_tool.blind_robot", "pretrain", "--out", ".", "--run", "r"],
                       capture_output=True, text=True, cwd=tmp_path)
    assert p.returncode == 2 and "pip install 'calvin-tool[torch]'" in p.stderr


def readme_training_lines():
    text = (REPO / "README.md").read_text()
    block = text.split("<!-- training-lines: tests/training/test_install.py runs them -->", 1)[1]
    block = block.split("```", 2)[1]
    return [l for l in block.splitlines()[1:] if l.strip() and not l.lstrip().startswith("#")]


def test_the_readme_training_lines_run_as_written(tmp_path):
    lines = readme_training_lines()
    assert any("blind_robot pretrain" in l for l in lines) and any("blind_robot probe" in l for l in lines)
    work = tmp_path / "checkout"  # a copy of the checkout's inputs, so out/ lands in tmp
    shutil.copytree(REPO / "fixtures", work / "fixtures", ignore=shutil.ignore_patterns("bad"))
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}:{os.environ['PATH']}")
    for line in lines:
        if line.startswith("pip install"):  # installs this checkout (already done by run.sh the same way)
            line = line.replace(" .", f" {REPO}", 1).replace("'.[", f"'{REPO}[", 1)
        p = subprocess.run(["bash", "-c", line], cwd=work, env=env, capture_output=True, text=True)
        assert p.returncode == 0, f"{line}\n{p.stderr[-3000:]}"
    assert (work / "out" / "run" / "probe.json").is_file() and (work / "out" / "run" / "encoder.pt").is_file()
    # what the README says the lines give: a result that means something
    import json
    doc = json.loads((work / "out" / "run" / "probe.json").read_text())
    assert doc["val_windows"] == 72 and doc["val_accuracy"] >= 0.9, doc
    readme = (REPO / "README.md").read_text()
    assert "validation\naccuracy 1.000 on 72 windows" in readme or "validation accuracy 1.000 on 72 windows" in readme


def test_one_venv_serves_the_readme_and_the_tests():
    """The README's venv is the tests' (tests/training/run.sh's default), with measured figures."""
    readme = (REPO / "README.md").read_text()
    run_sh = (REPO / "tests" / "training" / "run.sh").read_text()
    assert "$PWD/.venv-training" in run_sh
    assert "python3 -m venv .venv-training" in readme and ".venv-train " not in readme
    assert "~2.5 GB" not in readme and "~2.5 GB" not in (REPO / "docs" / "training.md").read_text()


def test_loader_benchmark_smoke(tmp_path):
    p = subprocess.run([sys.executable, str(REPO / "bench" / "loader.py"), "--smoke", "--work", str(tmp_path)],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "agree" in p.stdout


def test_maturin_builds_a_wheel_with_the_binary_and_the_package(tmp_path):
    import zipfile
    maturin = shutil.which("maturin")
    assert maturin, "maturin is in tests/training/requirements.txt"
    p = subprocess.run([maturin, "build", "--release", "--out", str(tmp_path), "--quiet"], cwd=REPO,
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr[-3000:]
    wheels = list(tmp_path.glob("calvin_tool-*.whl"))
    assert len(wheels) == 1, wheels
    names = zipfile.ZipFile(wheels[0]).namelist()
    assert any(n.endswith(".data/scripts/calvin-tool") for n in names), names
    for mod in ("calvin_tool/__init__.py", "calvin_tool/data.py", "calvin_tool/torch.py",
                "calvin_tool/blind_robot/__main__.py", "calvin_tool/blind_robot/model.py"):
        assert mod in names, mod
    meta = next(n for n in names if n.endswith(".dist-info/METADATA"))
    text = zipfile.ZipFile(wheels[0]).read(meta).decode()
    assert "Requires-Dist: numpy" in text and "Requires-Dist: torch" in text and "extra == 'torch'" in text.replace('"', "'")
