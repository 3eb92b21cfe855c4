"""What a first month of use found (issue 33), each driving the binary as a user would: relative
DATASET paths merge, no writing command writes into DATASET, one MCAP file of any recording is a
DATASET, problems.json counts frames, errors point the right way, small datasets are told the
values that fit, and tests/run.sh runs (and reports) every stage."""

import json
import os
import shutil
import subprocess
import zipfile
from fractions import Fraction
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from conftest import FIXTURES, REPO, tool_path
from test_reliability import tree

EXE = str(tool_path())
MINI = FIXTURES / "mini_D"


def run(*args, **kw):
    return subprocess.run([EXE, *map(str, args)], capture_output=True, text=True, timeout=300, **kw)


def ok(*args, **kw):
    r = run(*args, **kw)
    assert r.returncode == 0, (args, r.stderr)
    return r


def frames_of(out: Path, split="training"):
    parts = sorted((out / "parquet" / "frames" / f"split={split}").glob("*.parquet"))
    if not parts:
        return None
    import pyarrow as pa
    return pa.concat_tables([pq.read_table(p) for p in parts]).sort_by("frame")


# --- 1. relative DATASET paths merge ------------------------------------------------------------

@pytest.fixture
def work(tmp_path):
    """A working folder holding a copy of mini_D: relative paths are relative to it."""
    shutil.copytree(MINI, tmp_path / "data" / "mini_D")
    (tmp_path / "run").mkdir()
    return tmp_path


@pytest.mark.parametrize("dataset,cwd", [("data/mini_D", "."), ("../data/mini_D", "run"),
                                         ("./data/../data/mini_D/", ".")])
def test_a_relative_dataset_path_shards_and_merges(work, dataset, cwd):
    at = work / cwd
    cmds = {"stats": [], "windows": ["--unlabeled-len", "32", "--stride", "32"],
            "convert": ["--to", "parquet,mcap", "--mcap-max-frames", "40"]}
    for cmd, extra in cmds.items():
        for i in range(2):
            ok(cmd, dataset, "--num-shards", 2, "--shard-index", i, "--out", "shards", "-q", *extra, cwd=at)
    r = run("merge", "shards", "--out", "all", cwd=at)
    assert r.returncode == 0, r.stderr
    assert "no longer is" not in r.stderr
    # the merge equals a single run given the absolute path
    single = work / "single"
    for cmd, extra in cmds.items():
        ok(cmd, work / "data" / "mini_D", "--out", single, "-q", *extra)
    merged = at / "all"
    assert (merged / "stats.json").read_bytes() == (single / "stats.json").read_bytes()
    for name in ("labeled.npy", "unlabeled.npy"):
        a = np.load(merged / "windows" / "training" / name)
        b = np.load(single / "windows" / "training" / name)
        assert a.shape == b.shape and a.shape[0] > 0 and np.array_equal(a, b)
    assert frames_of(merged).equals(frames_of(single))
    assert frames_of(merged).num_rows == frames_of(single).num_rows > 0
    mcaps = sorted(p.name for p in (single / "mcap" / "training").glob("*.mcap"))
    assert len(mcaps) > 1 and sorted(p.name for p in (merged / "mcap" / "training").glob("*.mcap")) == mcaps
    # the shards record the dataset as resolved once: its absolute path, whatever it was given as
    m = json.loads((at / "shards" / "shard-0000-of-0002" / "manifest.json").read_text())
    absolute = str((work / "data" / "mini_D").resolve())
    assert m["shard"]["run"]["source"] == absolute
    # and so do the merged manifests, equal to the single run's
    for f in ("manifest.json", "windows/features.json", "stats.json"):
        got, want = json.loads((merged / f).read_text()), json.loads((single / f).read_text())
        assert got["source"] == want["source"] == absolute, f
    ok("split", dataset, "--out", "all", "--n", "1", "--allow-short", "-q", cwd=at)
    sp = json.loads((at / "all" / "splits" / "manifest.json").read_text())
    assert sp["source"] == absolute, sp["source"]


def test_a_relative_dataset_path_still_sees_a_changed_source(work):
    for i in range(2):
        ok("stats", "data/mini_D", "--num-shards", 2, "--shard-index", i, "--out", "shards", "-q", cwd=work)
    side = work / "data" / "mini_D" / "training" / "ep_start_end_ids.npy"
    side.write_bytes(side.read_bytes())  # same bytes: not a change
    assert run("merge", "shards", "--out", "all", cwd=work).returncode == 0
    lang = next((work / "data" / "mini_D" / "training" / "lang_annotations").iterdir())
    lang.write_bytes(lang.read_bytes() + b"\0")  # a side file's bytes changed
    r = run("merge", "shards", "--out", "all2", cwd=work)
    assert r.returncode == 2 and "the source changed" in r.stderr, r.stderr


def test_the_cluster_example_runs_with_relative_paths(work):
    """docs/cluster.md's scripts (examples/slurm/shard.sbatch, merge.sbatch) as the array tasks and
    the merge job run them, with DATASET, OUT and FINAL relative to the submit folder (sbatch's
    default working directory); the merge equals a single run."""
    bindir = work / "bin"
    bindir.mkdir()
    (bindir / "calvin-tool").symlink_to(EXE)
    env = dict(os.environ, PATH=f"{bindir}:{os.environ['PATH']}", DATASET="data/mini_D", OUT="shards",
               FINAL="final", CONVERT_OPTS="--mcap-max-frames 40", WINDOWS_OPTS="--unlabeled-len 32",
               SLURM_ARRAY_TASK_COUNT="3", SLURM_ARRAY_TASK_MIN="0", SLURM_CPUS_PER_TASK="1")
    for i in range(3):
        p = subprocess.run(["bash", REPO / "examples" / "slurm" / "shard.sbatch"], cwd=work, capture_output=True,
                           text=True, env=dict(env, SLURM_ARRAY_TASK_ID=str(i)), timeout=300)
        assert p.returncode == 0, p.stderr
    p = subprocess.run(["bash", REPO / "examples" / "slurm" / "merge.sbatch"], cwd=work, capture_output=True,
                       text=True, env=env, timeout=300)
    assert p.returncode == 0, p.stderr
    single = work / "single"
    ok("convert", work / "data" / "mini_D", "--out", single, "-q", "--mcap-max-frames", "40")
    ok("windows", work / "data" / "mini_D", "--out", single, "-q", "--unlabeled-len", "32")
    ok("stats", work / "data" / "mini_D", "--out", single, "-q", "--calvin-yaml")
    for f in ("stats.json", "statistics.yaml"):
        assert (work / "final" / f).read_bytes() == (single / f).read_bytes(), f
    assert frames_of(work / "final").equals(frames_of(single))
    assert frames_of(work / "final", "validation").equals(frames_of(single, "validation"))
    a = np.load(work / "final" / "windows" / "training" / "unlabeled.npy")
    assert a.shape[0] > 0 and np.array_equal(a, np.load(single / "windows" / "training" / "unlabeled.npy"))


# --- 2. no writing command writes into DATASET --------------------------------------------------

WRITERS = {
    "stats": ["stats"],
    "windows": ["windows", "--unlabeled-len", "32"],
    "split": ["split", "--n", "1", "--allow-short"],
    "report": ["report"],
}


@pytest.mark.parametrize("cmd", sorted(WRITERS))
def test_every_writing_command_refuses_an_out_inside_the_dataset(tmp_path, cmd):
    ds = tmp_path / "ds"
    shutil.copytree(MINI, ds)
    before = tree(ds, lock=True)
    name = "r.html" if cmd == "report" else "w"
    c, *extra = WRITERS[cmd]
    outs = [ds / name, ds / "training" / name] + ([] if cmd == "report" else [ds])
    for out in outs:
        r = run(c, ds, *extra, "--out", out, "-q")
        assert r.returncode == 2 and "inside the dataset" in r.stderr, (out, r.stderr)
    # relative, from inside it; and a split folder given as DATASET protects its CALVIN root
    r = run(c, ".", *extra, "--out", name, "-q", cwd=ds)
    assert r.returncode == 2 and "inside the dataset" in r.stderr, r.stderr
    if cmd != "split":  # split reads a root (it needs the training split's annotations)
        r = run(c, ds / "training", *extra, "--out", ds / name, "-q")
        assert r.returncode == 2 and "inside the dataset" in r.stderr, r.stderr
    assert tree(ds, lock=True) == before  # not a byte, not a lock file, not a folder
    # beside it is fine
    ok(c, ds, *extra, "--out", tmp_path / name, "-q")


def test_our_own_output_still_takes_windows_stats_and_splits_beside_it(tmp_path):
    """The README's line: windows, stats and split of a convert output into the same OUT. Only the
    folders it is read from (parquet/, mcap/) are protected."""
    out = tmp_path / "out"
    ok("convert", MINI, "--out", out, "-q", "--to", "parquet")
    ok("windows", out, "--out", out, "--unlabeled-len", "32", "-q")
    ok("stats", out, "--out", out, "-q")
    ok("split", out, "--out", out, "--n", "1", "--allow-short", "-q")
    ok("report", out, "--out", out / "report.html", "-q")
    assert (out / "windows" / "training" / "labeled.npy").is_file() and (out / "stats.json").is_file()
    before = tree(out / "parquet", lock=True)
    for c, *extra in WRITERS.values():
        r = run(c, out, *extra, "--out", out / "parquet" / ("x.html" if c == "report" else "x"), "-q")
        assert r.returncode == 2 and "inside the dataset" in r.stderr, (c, r.stderr)
    assert tree(out / "parquet", lock=True) == before


# --- 4. one MCAP file of any recording is a DATASET ---------------------------------------------

def test_one_mcap_file_of_a_later_recording_is_a_dataset(tmp_path):
    full = tmp_path / "full"
    ok("convert", MINI, "--out", full, "-q")
    files = sorted((full / "mcap" / "training").glob("*.mcap"))
    assert len(files) >= 2
    ref = frames_of(full)
    for f in files[1:]:
        first, last = (int(x) for x in f.stem.split("_")[1:3])
        r = run("validate", f)
        assert r.returncode == 0, r.stderr
        out = tmp_path / f.stem
        ok("convert", f, "--out", out, "--to", "parquet", "-q")
        got = frames_of(out)
        assert got.column("frame").to_pylist() == list(range(first, last + 1))
        want = ref.filter(pq_in_range(ref, first, last))
        for col in ("tcp_pos_x", "robot_obs_joint_1" if "robot_obs_joint_1" in ref.column_names else "tcp_pos_y"):
            assert got.column(col).to_pylist() == want.column(col).to_pylist()
        eps = pq.read_table(out / "parquet" / "episodes.parquet").to_pylist()
        assert [(e["first_frame"], e["last_frame"]) for e in eps] == [(first, last)]
        info = json.loads(ok("info", f, "--json").stdout)
        assert info["splits"][0]["frames"] == last - first + 1


def pq_in_range(t, a, b):
    import pyarrow.compute as pc
    return pc.and_(pc.greater_equal(t.column("frame"), a), pc.less_equal(t.column("frame"), b))


# --- 5. problems.json counts frames -------------------------------------------------------------

def test_frames_left_out_counts_frames_only(tmp_path):
    """A truncated zip, side files first: the `archive` line (and any `side file` line) names no
    frame; frames_left_out is the frames the recordings have and the output lacks."""
    src = MINI
    files = sorted((p for p in src.rglob("*") if p.is_file()), key=lambda p: (p.suffix == ".npz", str(p)))
    zp = tmp_path / "sorted.zip"
    with zipfile.ZipFile(zp, "w", zipfile.ZIP_DEFLATED) as z:
        for p in files:
            z.write(p, f"mini_D/{p.relative_to(src).as_posix()}")
    with zipfile.ZipFile(zp) as z:
        victim = [i for i in z.infolist() if i.filename.endswith("training/episode_0000120.npz")][0]
    part = tmp_path / "mini_D.zip"
    part.write_bytes(zp.read_bytes()[:victim.header_offset + 40])
    out = tmp_path / "o"
    ok("convert", part, "--to", "parquet", "--out", out, "-q", "--skip-bad")
    doc = json.loads((out / "problems.json").read_text())
    kinds = [p["kind"] for p in doc["problems"]]
    assert "archive" in kinds
    total = 0
    for split in ("training", "validation"):
        eps = np.load(src / split / "ep_start_end_ids.npy")
        total += int(sum(b - a + 1 for a, b in eps))
    kept = sum(frames_of(out, s).num_rows for s in ("training", "validation") if frames_of(out, s) is not None)
    assert doc["frames_left_out"] == total - kept > 0
    assert doc["frames_left_out"] == sum(p["last_frame"] - p["first_frame"] + 1 for p in doc["problems"]
                                         if p["kind"] in ("frames", "episode"))


# --- 10. errors that point the right way ---------------------------------------------------------

def test_a_file_named_zip_that_is_not_one_is_said_to_be_no_zip(tmp_path):
    f = tmp_path / "task_D_D.zip"
    f.write_bytes(os.urandom(4096))
    for args in (["info", f], ["convert", f, "--out", tmp_path / "o"], ["validate", f]):
        r = run(*args)
        assert r.returncode == 2 and "is not a zip archive" in r.stderr, (args, r.stderr)
        assert "give a CALVIN dataset root" not in r.stderr
    r = run("verify", f)
    assert r.returncode == 1 and "NOT A ZIP ARCHIVE" in r.stdout, r.stdout
    assert "TRUNCATED" not in r.stdout


def test_a_users_own_file_in_out_is_named_first_not_force(tmp_path):
    out = tmp_path / "o"
    (out / "parquet").mkdir(parents=True)
    (out / "parquet" / "episodes.parquet").write_bytes(b"mine")
    r = run("convert", MINI, "--out", out, "--to", "parquet", "-q")
    assert r.returncode == 2 and "was not written by calvin-tool" in r.stderr, r.stderr
    assert "use --force" not in r.stderr
    r = run("convert", MINI, "--out", out, "--to", "parquet", "-q", "--force")
    assert r.returncode == 2 and "was not written by calvin-tool" in r.stderr, r.stderr
    assert (out / "parquet" / "episodes.parquet").read_bytes() == b"mine"
    # an earlier run's output still asks for --force
    ok("convert", MINI, "--out", tmp_path / "p", "--to", "parquet", "-q")
    r = run("convert", MINI, "--out", tmp_path / "p", "--to", "parquet", "-q")
    assert r.returncode == 2 and "use --force" in r.stderr, r.stderr


def test_a_folder_of_windows_and_stats_only_names_convert(tmp_path):
    out = tmp_path / "o"
    ok("windows", MINI, "--out", out, "--unlabeled-len", "32", "-q")
    ok("stats", MINI, "--out", out, "-q")
    for args in (["report", out, "--out", tmp_path / "r.html"], ["windows", out, "--out", tmp_path / "w"],
                 ["info", out]):
        r = run(*args)
        assert r.returncode == 2, r.stderr
        assert "calvin-tool convert" in r.stderr and "windows, stats output" in r.stderr, r.stderr
        assert "no CALVIN split here" not in r.stderr


# --- 11. small data: the value that fits ---------------------------------------------------------

def test_windows_and_split_say_the_value_that_fits_the_data(tmp_path):
    # the longest window every split allows: the shortest of the splits' longest recordings
    longest = min(max(int(b - a + 1) for a, b in np.load(MINI / s / "ep_start_end_ids.npy"))
                  for s in ("training", "validation"))
    r = run("windows", MINI, "--out", tmp_path / "w", "-q")
    assert r.returncode == 2 and f"pass --unlabeled-len {longest} " in r.stderr, r.stderr
    # the value said works
    ok("windows", MINI, "--out", tmp_path / "w", "-q", "--unlabeled-len", longest)
    for split in ("training", "validation"):
        u = np.load(tmp_path / "w" / "windows" / split / "unlabeled.npy")
        assert u.shape[1] == longest and u.shape[0] >= 1
    r = run("split", MINI, "--out", tmp_path / "s", "--n", "1", "-q")
    anns = np.load(MINI / "training" / "lang_annotations" / "auto_lang_ann.npy", allow_pickle=True).item()
    tasks = set(anns["language"]["task"])
    assert r.returncode == 2, r.stderr
    assert f"{34 - len(tasks)} of 34 tasks have no window here, so every N needs --allow-short" in r.stderr, r.stderr


# --- 13. minor -----------------------------------------------------------------------------------

def test_help_names_every_output_of_convert():
    top = ok("--help").stdout
    assert "LeRobot" in top and "MCAP" in top and "Parquet" in top
    conv = next(l for l in top.splitlines() if l.strip().startswith("convert"))
    assert "LeRobot" in conv and "zip" in conv, conv


def test_the_mean_in_stats_is_the_exact_mean(tmp_path):
    """docs/windows.md: the mean is the exact sum over n, correctly rounded (math.fsum's), which
    np.mean's pairwise float sum can miss in the last digit."""
    ok("convert", MINI, "--out", tmp_path, "--to", "parquet", "-q")
    ok("stats", MINI, "--out", tmp_path, "-q")
    cols = json.loads((tmp_path / "stats.json").read_text())["columns"]
    t = frames_of(tmp_path)
    checked = differs = 0
    for name in [c for c in cols if c in t.column_names]:
        x = np.asarray(t.column(name).to_numpy(zero_copy_only=False), dtype=np.float64)
        exact = float(sum(Fraction(v) for v in x.tolist()) / len(x))
        assert cols[name]["mean"] == exact, name
        checked += 1
        differs += cols[name]["mean"] != float(np.mean(x))
    assert checked >= 40
    print(f"{differs} of {checked} means differ from np.mean's in the last digit")


# --- 6. tests/run.sh runs every stage and sums them up -------------------------------------------

def test_run_sh_runs_every_stage_and_ends_with_a_summary(tmp_path):
    """A checkout whose pytest stage fails: the Slurm, training, RLDS and benchmark stages run all the
    same, the summary names each stage's result and time, and the exit status is 1."""
    (tmp_path / "tests" / "training").mkdir(parents=True)
    (tmp_path / "tests" / "lerobot").mkdir(parents=True)
    (tmp_path / "bench").mkdir()
    shutil.copy(REPO / "tests" / "run.sh", tmp_path / "tests" / "run.sh")
    log = tmp_path / "ran.log"
    (tmp_path / "tests" / "training" / "run.sh").write_text(f"echo training >> {log}\n")
    (tmp_path / "tests" / "lerobot" / "run.sh").write_text(f"echo lerobot \"$@\" >> {log}\n")
    (tmp_path / "tests" / "rlds").mkdir()
    (tmp_path / "tests" / "rlds" / "run.sh").write_text(
        f"if [ \"$1\" = --venv-only ]; then exit 0; fi\necho rlds CALVIN_TOOL=$CALVIN_TOOL >> {log}\n")
    (tmp_path / ".venv" / "bin").mkdir(parents=True)
    py = tmp_path / ".venv" / "bin" / "python"
    py.write_text(f"""#!/bin/bash
case "$*" in
  "-c "*) exit 0;;
  "-m pytest"*) echo "pytest CALVIN_TOOL=$CALVIN_TOOL" >> {log}; exit 3;;
  bench/*) echo "bench $1" >> {log}; exit 0;;
esac
exit 9
""")
    py.chmod(0o755)
    fake = tmp_path / "fakebin"
    fake.mkdir()
    (fake / "cargo").write_text(f"#!/bin/bash\necho cargo \"$@\" >> {log}\nmkdir -p target/release\n"
                                "printf '#!/bin/sh\\n' > target/release/calvin-tool\n")
    (fake / "cargo").chmod(0o755)
    # no Slurm on this PATH: that stage is skipped, and said so
    env = dict(os.environ, PATH=f"{fake}:/usr/bin:/bin")
    env.pop("CALVIN_REQUIRE_ALL", None)
    p = subprocess.run(["bash", tmp_path / "tests" / "run.sh"], cwd=tmp_path, env=env, capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 1, p.stderr
    ran = log.read_text().splitlines()
    assert ran[0] == "cargo test --release --locked"
    # pytest got the tests' own copy of the binary, not target/release's
    assert ran[1] == f"pytest CALVIN_TOOL={tmp_path}/target/tests-bin/calvin-tool", ran
    assert ran[2:] == ["training", "lerobot --smallest", f"rlds CALVIN_TOOL={tmp_path}/target/tests-bin/calvin-tool",
                       "bench bench/run.py", "bench bench/archive.py", "bench bench/calvin_out.py",
                       "bench bench/http_remote.py"], ran
    summary = p.stderr.split("tests/run.sh: summary", 1)[1].splitlines()
    names = ["cargo test", "pytest tests/python", "Slurm test", "training (tests/training/run.sh)",
             "LeRobot loaders (tests/lerobot/run.sh)", "rlds (tests/rlds/run.sh)",
             "benchmark smoke (bench/run.py)", "benchmark smoke (bench/archive.py)",
             "benchmark smoke (bench/calvin_out.py)", "benchmark smoke (bench/http_remote.py)"]
    lines = {n: next(l for l in summary if l.strip().startswith(n + " ")) for n in names}
    assert "ok" in lines["cargo test"] and lines["cargo test"].rstrip().endswith(" s")
    assert "FAILED (exit 3)" in lines["pytest tests/python"]
    assert "skipped: needs root" in lines["Slurm test"]
    assert " ok " in lines["training (tests/training/run.sh)"]
    assert " ok " in lines["rlds (tests/rlds/run.sh)"]
    assert " ok " in lines["benchmark smoke (bench/run.py)"]
    assert p.stderr.rstrip().endswith("tests/run.sh: FAILED (a stage above failed)")
    # all passing: exit 0
    py.write_text(py.read_text().replace("exit 3", "exit 0"))
    p = subprocess.run(["bash", tmp_path / "tests" / "run.sh"], cwd=tmp_path, env=env, capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 0 and "all stages passed" in p.stderr, p.stderr
    # in CI (CALVIN_REQUIRE_ALL=1) a skipped stage is a failed one
    p = subprocess.run(["bash", tmp_path / "tests" / "run.sh"], cwd=tmp_path, env=dict(env, CALVIN_REQUIRE_ALL="1"),
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 1 and "FAILED (skipped under CALVIN_REQUIRE_ALL=1" in p.stderr, p.stderr


# --- 12. our Lichtblick / Foxglove layout ------------------------------------------------------

def test_the_docs_layout_shows_the_block_cubes_and_preloads_transforms(tmp_path):
    """docs/lichtblick_layout.json: the SceneUpdate cubes on (the VoxelGrid copies off), transform
    preloading on in every 3D and Image panel (no 'Transform topics detected' alert), and every
    topic it names is one our MCAP has."""
    from mcap.reader import make_reader
    doc = json.loads((REPO / "docs" / "lichtblick_layout.json").read_text())
    panels = doc["configById"]
    three = [v for k, v in panels.items() if k.startswith("3D!")]
    assert three and all(p["topics"]["/scene/blocks"]["visible"] is True for p in three)
    assert all(p["topics"][f"/scene/{c}_block"]["visible"] is False for p in three for c in ("red", "blue", "pink"))
    for k, v in panels.items():
        if k.startswith(("3D!", "Image!")):
            assert v["scene"]["transforms"]["enablePreloading"] is True, k
    ok("convert", MINI, "--out", tmp_path, "--to", "mcap", "--splits", "training", "-q")
    f = sorted((tmp_path / "mcap" / "training").glob("*.mcap"))[0]
    with open(f, "rb") as h:
        have = {c.topic for c in make_reader(h).get_summary().channels.values()}
    named = {t for p in three for t in p["topics"]} | {panels["Image!static"]["imageMode"]["imageTopic"]}
    named |= {p["value"].split(".")[0] for p in panels["Plot!tcp"]["paths"]}
    named.add(panels["RosOut!language"]["topicToRender"])
    assert named <= have, named - have
    # the panel layout names only panels that are configured
    def leaves(n):
        return [n] if isinstance(n, str) else leaves(n["first"]) + leaves(n["second"])
    assert sorted(leaves(doc["layout"])) == sorted(panels)


def test_docs_minor_points():
    """pin_memory only with CUDA in docs/training.md's loader line; the mean's exactness said."""
    training = (REPO / "docs" / "training.md").read_text()
    assert "pin_memory=True" not in training and "pin_memory=torch.cuda.is_available()" in training
    assert "ours is exact" in (REPO / "docs" / "windows.md").read_text()
