"""The RLDS tests (tests/rlds/run.sh runs them in a venv with TensorFlow and TensorFlow Datasets):
`convert --to rlds` of the fixtures and the simulator sample, made once per session with the binary
in $CALVIN_TOOL."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tests"))
from require_all import pytest_runtest_makereport  # noqa: E402,F401  (CALVIN_REQUIRE_ALL=1: a skip fails)

FIXTURES = REPO / "fixtures"
SIM_SAMPLE = Path(os.environ.get("CALVIN_SIM_SAMPLE", REPO.parent / "shared" / "data" / "calvin_sim_sample"))
DATASETS = ["mini_D", "mini_ABC", "sim_sample"]


def dataset_path(name):
    if name == "sim_sample":
        if not SIM_SAMPLE.is_dir():
            pytest.skip(f"CALVIN simulator sample not found at {SIM_SAMPLE} (set CALVIN_SIM_SAMPLE)")
        return SIM_SAMPLE
    return FIXTURES / name


def tool(*args, check=True, env=None):
    exe = os.environ.get("CALVIN_TOOL", str(REPO / "target" / "release" / "calvin-tool"))
    p = subprocess.run([exe, *map(str, args)], capture_output=True, text=True,
                       env=None if env is None else dict(os.environ, **env))
    if check and p.returncode != 0:
        raise AssertionError(f"calvin-tool {' '.join(map(str, args))} exited {p.returncode}:\n{p.stderr}")
    return p


@pytest.fixture(scope="session")
def converted(tmp_path_factory):
    """(dataset name, layout) -> OUT of `convert --to rlds` (made once per worker)."""
    cache = {}

    def get(name, layout="annotations", *extra):
        key = (name, layout, extra)
        if key not in cache:
            out = tmp_path_factory.mktemp(f"rlds-{name}-{layout}")
            tool("convert", dataset_path(name), "--out", out, "--to", "rlds", "--rlds-episodes", layout,
                 "--quiet", *extra)
            cache[key] = out
        return cache[key]

    return get
