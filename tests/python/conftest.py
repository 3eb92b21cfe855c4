"""Shared fixtures for the Python checks: the calvin-tool binary and the datasets."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
FIXTURES = REPO / "fixtures"
# CALVIN's own simulator output; present in CI (shared/ beside the checkout), absent in a user's clone.
SIM_SAMPLE = Path(os.environ.get("CALVIN_SIM_SAMPLE", REPO.parent / "shared" / "data" / "calvin_sim_sample"))


def tool_path():
    exe = os.environ.get("CALVIN_TOOL")
    if exe:
        return Path(exe)
    exe = REPO / "target" / "release" / "calvin-tool"
    if not exe.exists():
        subprocess.run(["cargo", "build", "--release", "--quiet"], cwd=REPO, check=True)
    return exe


@pytest.fixture(scope="session")
def tool():
    exe = tool_path()

    def run(*args, check=True):
        p = subprocess.run([str(exe), *map(str, args)], capture_output=True, text=True)
        if check and p.returncode != 0:
            raise AssertionError(f"calvin-tool {' '.join(map(str, args))} exited {p.returncode}:\n{p.stderr}")
        return p

    return run


def made_once(tmp_path_factory, name, make):
    """A read-only input folder made once per pytest run, not once per xdist worker: the first
    worker to ask makes it under the run's shared temporary root, holding a lock the others wait
    on (numpy's ~20 s for the cluster data, which both workers need)."""
    import fcntl
    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent  # the run's root, above each worker's own popen-gwN
    root, done = base / f"shared-{name}", base / f"shared-{name}.done"
    with open(base / f"shared-{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not done.exists():
            shutil.rmtree(root, ignore_errors=True)  # a worker that died half-way
            make(root)
            done.touch()
    return root


@pytest.fixture(scope="session")
def cluster_data(tmp_path_factory):
    """fixtures/make_fixtures.py --cluster: ~3,000 frames, gaps, overlapping annotations (numpy-written).
    Shared by every test and both workers: tests read it, and copy it to change it."""
    import sys

    def make(root):
        subprocess.run([sys.executable, str(FIXTURES / "make_fixtures.py"), "--cluster", str(root / "data")],
                       check=True, capture_output=True)

    return made_once(tmp_path_factory, "cluster", make) / "data"


DATASETS = ["mini_D", "mini_ABC", "sim_sample"]


def dataset_path(name):
    if name == "sim_sample":
        if not SIM_SAMPLE.is_dir():
            pytest.skip(f"CALVIN simulator sample not found at {SIM_SAMPLE} (set CALVIN_SIM_SAMPLE); "
                        "it ships with the team's shared/ folder, not with this repository")
        return SIM_SAMPLE
    return FIXTURES / name


@pytest.fixture(params=DATASETS)
def dataset(request):
    return dataset_path(request.param)


@pytest.fixture(scope="session")
def converted(tool, tmp_path_factory):
    """convert each dataset to Parquet once per session."""
    cache = {}

    def get(name, *extra):
        key = (name, extra)
        if key not in cache:
            out = tmp_path_factory.mktemp(name)
            tool("convert", dataset_path(name), "--out", out, "--quiet", *extra)
            cache[key] = out
        return cache[key]

    return get


def dump(tool, path, *extra):
    p = tool("dump", path, *extra)
    return [json.loads(line) for line in p.stdout.splitlines()]


# CI's CALVIN_REQUIRE_ALL=1: a skipped test fails (tests/require_all.py, shared with the other folder).
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from require_all import pytest_runtest_makereport  # noqa: E402,F401
