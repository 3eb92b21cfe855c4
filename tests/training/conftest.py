"""Datasets for the training tests: calvin-tool's outputs (convert --to parquet, windows, stats,
split) of the fixtures, the simulator sample and the motion fixture, made once per session by the
calvin-tool that `pip install .` put on PATH."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
FIXTURES = REPO / "fixtures"
SIM_SAMPLE = Path(os.environ.get("CALVIN_SIM_SAMPLE", REPO.parent / "shared" / "data" / "calvin_sim_sample"))

# windows flags per dataset: its recordings are short, so unlabeled windows are too
WINDOWS = {
    "mini_D": ["--unlabeled-len", "32", "--stride", "32"],
    "mini_ABC": ["--unlabeled-len", "32", "--stride", "32"],
    "sim_sample": ["--unlabeled-len", "32", "--stride", "16"],
    "motion": ["--labeled-len", "32", "--unlabeled-len", "32", "--stride", "32"],
}
ALL = list(WINDOWS)


def tool_exe():
    exe = shutil.which("calvin-tool")
    assert exe, "calvin-tool is not on PATH: run the tests through tests/training/run.sh (it pip-installs it)"
    return exe


def run_tool(*args):
    p = subprocess.run([tool_exe(), *map(str, args)], capture_output=True, text=True)
    if p.returncode != 0:
        raise AssertionError(f"calvin-tool {' '.join(map(str, args))} exited {p.returncode}:\n{p.stderr}")
    return p


@pytest.fixture(scope="session")
def motion_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("motion") / "data"
    subprocess.run([sys.executable, str(FIXTURES / "make_fixtures.py"), "--motion", str(root)], check=True,
                   capture_output=True)
    return root


@pytest.fixture(scope="session")
def prepared(tmp_path_factory, motion_data):
    """name -> (dataset, OUT) with Parquet frames, windows, stats.json and few-shot splits."""
    cache = {}

    def get(name):
        if name not in cache:
            if name == "sim_sample":
                if not SIM_SAMPLE.is_dir():
                    pytest.skip(f"CALVIN simulator sample not found at {SIM_SAMPLE} (set CALVIN_SIM_SAMPLE)")
                data = SIM_SAMPLE
            elif name == "motion":
                data = motion_data
            else:
                data = FIXTURES / name
            out = tmp_path_factory.mktemp(name)
            run_tool("convert", data, "--to", "parquet", "--out", out, "-q")
            run_tool("windows", data, "--out", out, "-q", *WINDOWS[name])
            run_tool("stats", data, "--out", out, "-q")
            run_tool("split", data, "--out", out, "-q", "--n", "1", "--n", "2", "--n", "4", "--allow-short")
            cache[name] = (data, out)
        return cache[name]

    return get


@pytest.fixture(params=ALL)
def any_out(request, prepared):
    return request.param, *prepared(request.param)


# CI's CALVIN_REQUIRE_ALL=1: a skipped test fails (tests/require_all.py, shared with the other folder).
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from require_all import pytest_runtest_makereport  # noqa: E402,F401
