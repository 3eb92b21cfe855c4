"""What a first week of use found (issue 26), each driving the binary as a user would: a closed
pipe ends a command quietly, -q keeps warnings about the data, a broken frame's error says what to
do, --force replaces only what the run writes, and OUT may not sit inside DATASET."""

import json
import os
import shutil
import subprocess

import numpy as np
import pyarrow.parquet as pq
import pytest

from conftest import FIXTURES, tool_path
from test_reliability import tree

EXE = str(tool_path())
MINI = FIXTURES / "mini_D"


def run(*args, **kw):
    return subprocess.run([EXE, *map(str, args)], capture_output=True, text=True, timeout=120, **kw)


def closed_pipe_run(args, which):
    """Run with stdout or stderr a pipe whose reader is already gone; returns (rc, other stream)."""
    r, w = os.pipe()
    os.close(r)
    other = subprocess.PIPE
    kw = {"stdout": w, "stderr": other} if which == "stdout" else {"stdout": other, "stderr": w}
    p = subprocess.Popen([EXE, *map(str, args)], **kw)
    os.close(w)
    out, err = p.communicate(timeout=120)
    return p.returncode, (err if which == "stdout" else out).decode()


@pytest.mark.parametrize("args,which", [
    (["info", MINI], "stdout"), (["info", MINI, "--json"], "stdout"), (["dump", MINI], "stdout"),
    (["validate", MINI], "stderr"),  # validate reports on stderr
])
def test_a_reader_that_goes_away_ends_a_printing_command_quietly(args, which):
    rc, other = closed_pipe_run(args, which)
    # as `cat` ends: by SIGPIPE, without a word
    assert rc == -13, (rc, other)
    assert "internal error" not in other and "Broken pipe" not in other, other
    if which == "stdout":
        assert other == "", other


def test_a_closed_stderr_after_a_commit_is_quiet_and_the_output_complete(tmp_path):
    out = tmp_path / "o"
    rc, stdout = closed_pipe_run(["convert", MINI, "--out", out, "--to", "parquet"], "stderr")
    # the summary line meets the closed pipe after the commit: a line no one can read is dropped
    # (progress::note), so a completed run still exits 0 and OUT is complete
    assert rc == 0, rc
    assert "internal error" not in stdout
    m = json.loads((out / "manifest.json").read_text())
    assert all((out / f["path"]).is_file() for f in m["files"])
    assert not (out / ".calvin-tool-commit.json").exists()


def test_quiet_keeps_the_warnings_about_the_data(tmp_path):
    ds = tmp_path / "ds"
    shutil.copytree(MINI, ds)
    (ds / "training" / "statistics.yaml").write_text(": [bad\n")
    r = run("convert", ds, "--out", tmp_path / "o", "--to", "parquet", "-q")
    assert r.returncode == 0, r.stderr
    assert "warning:" in r.stderr and "statistics.yaml" in r.stderr, r.stderr
    # and the summary is what -q quiets
    assert "wrote" not in r.stderr
    r = run("convert", ds, "--out", tmp_path / "l", "--to", "lerobot", "--images", "none",
            "--lerobot-episodes", "annotations", "-q")
    assert r.returncode == 0, r.stderr
    assert "have no language annotation" in r.stderr or "warning:" in r.stderr, r.stderr


def test_a_broken_frame_error_says_what_to_do(tmp_path):
    ds = tmp_path / "ds"
    shutil.copytree(MINI, ds)
    f = ds / "training" / "episode_0000102.npz"
    f.write_bytes(f.read_bytes()[:500])
    for cmd in (["convert", ds, "--out", tmp_path / "o"], ["stats", ds, "--out", tmp_path / "s"],
                ["windows", ds, "--out", tmp_path / "w", "--unlabeled-len", 32]):
        r = run(*cmd, "-q")
        assert r.returncode == 2, r.stderr
        assert "episode_0000102.npz" in r.stderr and "--skip-bad" in r.stderr and "calvin-tool validate" in r.stderr, r.stderr
        assert not (tmp_path / "o").exists()
    # with --skip-bad the same run goes through
    assert run("convert", ds, "--out", tmp_path / "o", "--skip-bad", "-q").returncode == 0


def test_force_replaces_only_the_targets_the_run_writes(tmp_path):
    out = tmp_path / "o"
    assert run("convert", MINI, "--out", out, "--to", "lerobot", "--images", "none", "-q").returncode == 0
    lerobot = {k: v for k, v in tree(out).items() if k.startswith("lerobot/")}
    assert len(lerobot) > 5
    r = run("convert", MINI, "--out", out, "--force", "-q")  # Parquet + MCAP
    assert r.returncode == 0, r.stderr
    t = tree(out)
    assert {k: v for k, v in t.items() if k.startswith("lerobot/")} == lerobot, "the LeRobot export was touched"
    assert any(k.startswith("parquet/") for k in t) and any(k.startswith("mcap/") for k in t)
    m = json.loads((out / "manifest.json").read_text())
    listed = {f["path"] for f in m["files"]}
    assert set(lerobot) <= listed, "kept files stay listed (owned)"
    assert m["kept_from_earlier_run"]["outputs"] == ["lerobot"]
    assert m["kept_from_earlier_run"]["source"] == m["source"]
    # a rerun of the same target replaces it: stale files of that target go
    assert run("convert", MINI, "--out", out, "--to", "mcap", "--mcap-max-frames", "40", "--force", "-q").returncode == 0
    t2 = tree(out)
    assert {k for k in t2 if k.startswith("lerobot/")} == set(lerobot)
    assert {k for k in t2 if k.startswith("parquet/")} == {k for k in t if k.startswith("parquet/")}
    assert len([k for k in t2 if k.startswith("mcap/")]) > len([k for k in t if k.startswith("mcap/")])
    # and LeRobot's own loader-facing files are exactly as the first run wrote them
    info = json.loads((out / "lerobot" / "training" / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0"


def test_out_inside_the_dataset_is_refused(tmp_path):
    ds = tmp_path / "ds"
    shutil.copytree(MINI, ds)
    before = tree(ds)
    for out in (ds, ds / "converted", ds / "training" / "x"):
        r = run("convert", ds, "--out", out, "-q")
        assert r.returncode == 2 and "inside the dataset" in r.stderr, r.stderr
    r = run("convert", ".", "--out", "out", "-q", cwd=ds)
    assert r.returncode == 2 and "inside the dataset" in r.stderr, r.stderr
    assert tree(ds) == before
    # beside it is fine
    assert run("convert", ds, "--out", tmp_path / "beside", "-q").returncode == 0


# --- shards: balanced by default, and said when they cannot be ---------------------------------

def test_mcap_shards_are_balanced_by_default_and_an_unbalanced_plan_is_said(tmp_path):
    # the cluster's case at small scale: recordings of ~80 frames, 7 shards of ~34 frames each
    r = run("convert", MINI, "--out", tmp_path / "a", "--num-shards", 7, "--shard-index", 0,
            "--mcap-max-frames", 0, "-q")
    assert r.returncode == 0, r.stderr
    assert "warning:" in r.stderr and "of 7 shards get less than half their share" in r.stderr, r.stderr
    assert "--mcap-max-frames" in r.stderr and "none" in r.stderr
    # the flag it names balances them: no warning, and every shard holds frames
    fix = r.stderr.split("--mcap-max-frames ")[1].split()[0]
    frames = []
    for i in range(7):
        r = run("convert", MINI, "--out", tmp_path / "b", "--num-shards", 7, "--shard-index", i,
                "--mcap-max-frames", fix, "-q")
        assert r.returncode == 0 and "warning" not in r.stderr, r.stderr
        shard = tmp_path / "b" / f"shard-{i:04d}-of-0007"
        frames.append(sum(pq.read_metadata(f).num_rows for f in (shard / "parquet" / "frames").rglob("*.parquet")))
    assert min(frames) > 0 and max(frames) <= 2 * min(frames), frames
    # Parquet alone is cut anywhere: never a warning
    r = run("convert", MINI, "--out", tmp_path / "c", "--to", "parquet", "--num-shards", 7, "--shard-index", 0, "-q")
    assert r.returncode == 0 and "warning" not in r.stderr, r.stderr


def test_mcap_files_are_cut_at_5000_frames_by_default(tmp_path):
    out = tmp_path / "o"
    # 0 keeps one file per recording; the default equals an explicit 5000
    for flag, sub in ((["--mcap-max-frames", "0"], "zero"), ([], "default"), (["--mcap-max-frames", "5000"], "five")):
        assert run("convert", MINI, "--out", out / sub, "--to", "mcap", *flag, "-q").returncode == 0
    files = {sub: sorted(p.name for p in (out / sub / "mcap").rglob("*.mcap")) for sub in ("zero", "default", "five")}
    assert files["default"] == files["five"] == files["zero"]  # mini_D's recordings are all < 5000 frames
    m = json.loads((out / "default" / "manifest.json").read_text())
    assert m["mcap_max_frames"] == 5000
    assert json.loads((out / "zero" / "manifest.json").read_text())["mcap_max_frames"] is None


# --- report papercuts ------------------------------------------------------------------------

def test_report_papercuts(tmp_path):
    from browser import Browser, chromium
    # an npz frame as --out: named as not a report, never "an earlier report"
    r = run("report", MINI, "--out", MINI / "training" / "episode_0000100.npz")
    assert r.returncode == 2 and "is not an .html file name" in r.stderr and "earlier report" not in r.stderr, r.stderr
    html = tmp_path / "r.html"
    assert run("report", MINI, "--out", html, "-q").returncode == 0
    page = html.read_text()
    # from CALVIN's own files: the page says where windows and splits are, rather than nothing
    assert 'id="windows-elsewhere"' in page and "calvin-tool report OUT" in page
    if not chromium():
        pytest.skip("chromium not on PATH (Debian: apt-get install chromium; .ci/run installs it)")
    fits = ("JSON.stringify([...document.querySelectorAll('.wide')].map(e => "
            "[e.scrollWidth, e.clientWidth, e.getBoundingClientRect().right]))")
    with Browser(width=1400, height=1000) as b:
        got = b.load(html, expr=fits)
    assert not got["exceptions"]
    wide = json.loads(got["eval"])
    assert wide, "no stats table"
    for scroll, client, right in wide:
        # every column of the stats tables shows at 1400 px, none cut off, inside the window
        assert scroll <= client + 1 and right <= 1400, (scroll, client, right)


# --- data defects: validate reports them, the report shows them ---------------------------------

def test_frames_shared_by_training_and_validation_and_a_missing_task_embedding_are_reported(tmp_path):
    ds = tmp_path / "ds"
    shutil.copytree(MINI, ds)
    # CALVIN's issue 40: validation frames copied into training (the npz holds no frame id)
    copied = [(0, 100), (5, 101), (9, 290)]
    for v, t in copied:
        shutil.copy(ds / "validation" / f"episode_{v:07d}.npz", ds / "training" / f"episode_{t:07d}.npz")
    # an annotated task without an embedding
    emb_path = ds / "validation" / "lang_annotations" / "embeddings.npy"
    emb = np.load(emb_path, allow_pickle=True).item()
    del emb["close_drawer"]
    np.save(emb_path, emb, allow_pickle=True)
    # the same found by numpy: states equal bit for bit
    def state(p):
        z = np.load(p)
        return np.concatenate([z["robot_obs"], z["scene_obs"]]).tobytes()
    def recorded(split):  # frames inside a recording (a stray file is ignored, as CALVIN's loader does)
        rows = np.load(ds / split / "ep_start_end_ids.npy")
        return [ds / split / f"episode_{i:07d}.npz" for a, b in rows for i in range(a, b + 1)]
    train = {state(p): p.name for p in recorded("training")}
    shared = sorted(n for n in (state(p) for p in recorded("validation")) if n in train)
    assert len(shared) == 3
    r = run("validate", ds, "-q")
    assert r.returncode == 1, r.stdout + r.stderr
    assert "3 frames of validation hold the same robot_obs and scene_obs as frames of training" in r.stdout, r.stdout
    assert "first: validation frame 0 = training frame 100" in r.stdout, r.stdout
    assert "embeddings.npy: lists 33 tasks but not 1 that auto_lang_ann.npy annotates: [close_drawer]" in r.stdout, r.stdout
    # a defect, not a broken dataset: convert goes on, with the warning
    r = run("convert", ds, "--out", tmp_path / "o", "--to", "parquet", "-q")
    assert r.returncode == 0 and "close_drawer" in r.stderr, r.stderr
    html = tmp_path / "r.html"
    r = run("report", ds, "--out", html, "-q")
    assert r.returncode == 0, r.stderr
    page = html.read_text()
    assert 'data-k="defects.duplicates.training.validation" data-v="3"' in page
    assert "close_drawer" in page.split('id="defects"')[1]
    # the clean fixture says so
    assert run("report", MINI, "--out", tmp_path / "clean.html", "-q").returncode == 0
    assert 'id="no-defects"' in (tmp_path / "clean.html").read_text()


def test_overlapping_recordings_and_an_annotation_across_two_are_reported(tmp_path):
    ds = tmp_path / "ds"
    shutil.copytree(MINI, ds)
    ids = ds / "training" / "ep_start_end_ids.npy"
    np.save(ids, np.array([[260, 339], [70, 160], [150, 189]]))  # [70, 160] overlaps [150, 189]
    r = run("validate", ds, "-q")
    assert r.returncode == 1 and "episodes [70, 160] and [150, 189] overlap" in r.stdout, r.stdout
    shutil.copy(MINI / "training" / "ep_start_end_ids.npy", ids)
    lang = ds / "training" / "lang_annotations" / "auto_lang_ann.npy"
    a = np.load(lang, allow_pickle=True).item()
    a["info"]["indx"][0] = (np.int64(140), np.int64(160))  # across [70, 149] and [150, 189]
    np.save(lang, a, allow_pickle=True)
    r = run("validate", ds, "-q")
    assert r.returncode == 1 and "covers frames [140, 160), which do not lie inside one episode" in r.stdout, r.stdout
