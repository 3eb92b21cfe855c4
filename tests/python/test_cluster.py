"""Sharded runs and `merge` (issue 11): merged shards equal the single run, faults are clear.

The dataset is written by numpy at test time (fixtures/make_fixtures.py --cluster: ~3,000 frames,
recordings of 1,500 to 50 frames, scenes B, C, D, dense overlapping annotations). The same
checks run through a real Slurm in tests/slurm/run.sh.
"""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import FIXTURES, tool_path

sys.path.insert(0, str(Path(__file__).parent))
import cluster_check as cc  # noqa: E402


def run_all(tool, data, out, *extra, env=None):
    """convert, windows and stats of one run (or one shard) into `out`."""
    for cmd, opts in (("convert", cc.CONVERT), ("windows", cc.WINDOWS), ("stats", cc.STATS)):
        tool(cmd, data, "--out", out, "--quiet", *opts, *extra)


@pytest.fixture(scope="session")
def single(tool, cluster_data, tmp_path_factory):
    out = tmp_path_factory.mktemp("single") / "out"
    run_all(tool, cluster_data, out)
    return out


def sharded(tool, data, out, n):
    for i in range(n):
        run_all(tool, data, out, "--num-shards", n, "--shard-index", i)
    return out


@pytest.mark.parametrize("n", [1, 3, 7])
def test_merged_shards_equal_the_single_run(tool, cluster_data, single, tmp_path, n):
    shards = sharded(tool, cluster_data, tmp_path / "shards", n)
    assert sorted(p.name for p in shards.iterdir()) == [f"shard-{i:04d}-of-{n:04d}" for i in range(n)]
    # the shards are disjoint, cover every frame and are balanced by frame count
    docs = [json.loads((shards / f"shard-{i:04d}-of-{n:04d}" / "stats.json").read_text()) for i in range(n)]
    sizes = [d["shard"]["frames"] for d in docs]
    assert sum(sizes) == docs[0]["shard"]["total_frames"] == 2350  # stats: training only
    assert max(sizes) - min(sizes) <= 1
    conv = [json.loads((shards / f"shard-{i:04d}-of-{n:04d}" / "manifest.json").read_text()) for i in range(n)]
    assert sum(c["shard"]["frames"] for c in conv) == 2950  # 3,000 ids, a 50-frame gap
    tool("merge", shards, "--out", tmp_path / "merged")
    cc.assert_same(single, tmp_path / "merged", tool)
    # the shards are intact (the merge links, it does not move)
    assert all((shards / f"shard-{i:04d}-of-{n:04d}" / "manifest.json").is_file() for i in range(n))


def test_mcap_shards_cut_only_at_file_boundaries(tool, cluster_data, tmp_path):
    # one recording holds 1,500 of 3,000 frames: without --mcap-max-frames it is one file, and
    # the shard holding it is big (cuts are at recordings); with it, shards balance again
    for opts, worst in (([], 1500), (["--mcap-max-frames", "100"], 100 + 2950 // 4)):
        out = tmp_path / f"m{len(opts)}"
        for i in range(4):
            tool("convert", cluster_data, "--out", out, "--to", "mcap", "--images", "none", "--quiet",
                 "--num-shards", 4, "--shard-index", i, *opts)
        sizes = [json.loads((out / f"shard-{i:04d}-of-0004" / "manifest.json").read_text())["shard"]["frames"]
                 for i in range(4)]
        assert sum(sizes) == 2950 and max(sizes) <= worst, sizes
        for i in range(4):
            m = json.loads((out / f"shard-{i:04d}-of-0004" / "manifest.json").read_text())
            for r in m["shard"]["ranges"]:
                names = [f["path"] for f in m["files"] if f["path"].startswith(f"mcap/{r['split']}/")]
                assert any(f"episode_{r['first_frame']:07d}_" in p for p in names), (r, names)


def test_slurm_environment_picks_the_shard(tool, cluster_data, tmp_path):
    env = {**os.environ, "SLURM_ARRAY_TASK_ID": "5", "SLURM_ARRAY_TASK_MIN": "4", "SLURM_ARRAY_TASK_COUNT": "3"}
    exe = str(tool_path())
    subprocess.run([exe, "stats", cluster_data, "--out", tmp_path / "s", "--quiet"], env=env, check=True)
    assert [p.name for p in (tmp_path / "s").iterdir()] == ["shard-0001-of-0003"]
    # --num-shards 1 forces a single run whatever the environment says
    subprocess.run([exe, "stats", cluster_data, "--out", tmp_path / "one", "--quiet", "--num-shards", "1"],
                   env=env, check=True)
    assert (tmp_path / "one" / "stats.json").is_file()
    bad = {**env, "SLURM_ARRAY_TASK_ID": "9"}
    p = subprocess.run([exe, "stats", cluster_data, "--out", tmp_path / "x"], env=bad, capture_output=True, text=True)
    assert p.returncode == 2 and "not below the shard count 3" in p.stderr and not (tmp_path / "x").exists()


def test_a_complete_shard_is_skipped_on_rerun_and_redone_with_force(tool, cluster_data, tmp_path):
    args = ("stats", cluster_data, "--out", tmp_path, "--num-shards", 2, "--shard-index", 1)
    tool(*args)
    stats = tmp_path / "shard-0001-of-0002" / "stats.json"
    before = stats.stat().st_mtime_ns
    p = tool(*args)
    assert "skipped" in p.stderr and stats.stat().st_mtime_ns == before
    tool(*args, "--force")
    assert stats.stat().st_mtime_ns != before
    # the same folder with other options is not "complete": refused as any earlier output
    p = tool("stats", cluster_data, "--out", tmp_path, "--num-shards", 2, "--shard-index", 1, "--scene-diff",
             "forward", check=False)
    assert p.returncode == 2 and "--force" in p.stderr


@pytest.fixture
def three(tool, cluster_data, tmp_path):
    out = tmp_path / "shards"
    for i in range(3):
        tool("windows", cluster_data, "--out", out, "--quiet", "--num-shards", 3, "--shard-index", i, *cc.WINDOWS)
    return out


def merge_fails(tool, tmp_path, *args):
    p = tool("merge", *args, "--out", tmp_path / "merged", check=False)
    assert p.returncode == 2, p.stderr
    assert not (tmp_path / "merged").exists(), "a failed merge wrote something"
    assert "panicked" not in p.stderr
    return p.stderr


def test_merge_refuses_a_missing_shard(tool, tmp_path, three):
    shutil.rmtree(three / "shard-0001-of-0003")
    err = merge_fails(tool, tmp_path, three)
    assert "shard-0001-of-0003" in err and "missing" in err


def test_merge_refuses_a_duplicated_shard(tool, tmp_path, three):
    copy = tmp_path / "copy" / "shard-0002-of-0003"
    shutil.copytree(three / "shard-0002-of-0003", copy)
    err = merge_fails(tool, tmp_path, three, copy)
    assert "a second time" in err and "shard-0002-of-0003" in err


def test_merge_refuses_an_incomplete_shard(tool, tmp_path, three):
    (three / "shard-0000-of-0003" / "windows" / "features.json").unlink()
    err = merge_fails(tool, tmp_path, three)
    assert "shard-0000-of-0003" in err and "incomplete" in err


def test_merge_refuses_a_damaged_shard(tool, tmp_path, three):
    t = three / "shard-0001-of-0003" / "windows" / "training" / "unlabeled.npy"
    t.write_bytes(t.read_bytes()[:-4])
    err = merge_fails(tool, tmp_path, three)
    assert "unlabeled.npy" in err and "damaged" in err


def test_merge_refuses_a_foreign_shard(tool, cluster_data, tmp_path, three):
    other = tmp_path / "other"
    tool("windows", cluster_data, "--out", other, "--quiet", "--num-shards", 3, "--shard-index", 1,
         "--unlabeled-len", "64")
    shutil.rmtree(three / "shard-0001-of-0003")
    shutil.move(other / "shard-0001-of-0003", three / "shard-0001-of-0003")
    err = merge_fails(tool, tmp_path, three)
    assert "another run" in err and "unlabeled_len" in err


def test_merge_into_an_earlier_output_needs_force(tool, tmp_path, three):
    tool("merge", three, "--out", tmp_path / "merged")
    before = (tmp_path / "merged" / "windows" / "features.json").read_bytes()
    p = tool("merge", three, "--out", tmp_path / "merged", check=False)
    assert p.returncode == 2 and "--force" in p.stderr
    tool("merge", three, "--out", tmp_path / "merged", "--force")
    assert (tmp_path / "merged" / "windows" / "features.json").read_bytes() == before


def test_a_corrupt_frame_fails_only_its_shard_and_a_rerun_redoes_only_it(tool, cluster_data, single, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(cluster_data, data)
    victim = data / "training" / "episode_0001000.npz"  # in shard 1 of 3 (frames 1000-1999)
    good = victim.read_bytes()
    victim.write_bytes(good[:len(good) // 2])
    out = tmp_path / "shards"
    codes = [tool("stats", data, "--out", out, "--quiet", "--num-shards", 3, "--shard-index", i, *cc.STATS,
                  check=False) for i in range(3)]
    assert [c.returncode for c in codes] == [0, 2, 0]
    assert "episode_0001000.npz" in codes[1].stderr
    assert not (out / "shard-0001-of-0003").exists()
    err = merge_fails(tool, tmp_path, out)
    assert "shard-0001-of-0003" in err
    victim.write_bytes(good)
    mtimes = {i: (out / f"shard-{i:04d}-of-0003" / "stats.json").stat().st_mtime_ns for i in (0, 2)}
    reruns = [tool("stats", data, "--out", out, "--num-shards", 3, "--shard-index", i, *cc.STATS) for i in range(3)]
    assert ["skipped" in r.stderr for r in reruns] == [True, False, True]
    assert all((out / f"shard-{i:04d}-of-0003" / "stats.json").stat().st_mtime_ns == m for i, m in mtimes.items())
    tool("merge", out, "--out", tmp_path / "merged")
    # the copy's source path differs from the single run's: compare everything but it
    a = json.loads((single / "stats.json").read_text())
    b = json.loads((tmp_path / "merged" / "stats.json").read_text())
    assert a.pop("source") != b.pop("source")
    assert a == b
    assert (single / "statistics.yaml").read_bytes() == (tmp_path / "merged" / "statistics.yaml").read_bytes()


def test_sharding_refuses_skip_bad(tool, cluster_data, tmp_path):
    p = tool("convert", cluster_data, "--out", tmp_path / "o", "--num-shards", 2, "--shard-index", 0, "--skip-bad",
             check=False)
    assert p.returncode == 2 and "--skip-bad" in p.stderr and not (tmp_path / "o").exists()


def test_a_merge_failing_late_writes_nothing_and_keeps_the_shards(tool, tmp_path):
    # convert, windows and stats are merged as one transaction: stats failing last (a values
    # file damaged behind an intact size) leaves neither a new OUT nor a changed old one
    data = FIXTURES / "mini_D"
    for i in range(2):
        run_all(tool, data, tmp_path / "s", "--num-shards", 2, "--shard-index", i)
    shard_files = sorted(p for p in (tmp_path / "s").rglob("*") if p.is_file())
    v = tmp_path / "s" / "shard-0001-of-0002" / "stats_values.npy"
    good = v.read_bytes()
    v.write_bytes(b"X" + good[1:])
    err = merge_fails(tool, tmp_path, tmp_path / "s")
    assert "stats_values.npy" in err
    assert not list(tmp_path.glob(".merged.calvin-tool-staging-*"))
    v.write_bytes(good)
    assert sorted(p for p in (tmp_path / "s").rglob("*") if p.is_file()) == shard_files
    tool("merge", tmp_path / "s", "--out", tmp_path / "merged")
    def tree():  # the lock file holds the last writer's pid: bookkeeping, not output
        return {p: p.read_bytes() for p in (tmp_path / "merged").rglob("*") if p.is_file() and p.name != ".calvin-tool.lock"}

    before = tree()
    v.write_bytes(b"X" + good[1:])
    p = tool("merge", tmp_path / "s", "--out", tmp_path / "merged", "--force", check=False)
    assert p.returncode == 2
    assert tree() == before and len(before) > 20


def test_parquet_only_shards_cut_inside_recordings(tool, cluster_data, single, tmp_path):
    # without MCAP a shard may end anywhere, even mid-recording: the diffs at the cut read the
    # neighbouring frame of the other shard, and the rows equal the single run's
    for i in range(5):
        tool("convert", cluster_data, "--out", tmp_path / "s", "--to", "parquet", "--quiet", "--num-shards", 5,
             "--shard-index", i, *cc.CONVERT)
    sizes = [json.loads((tmp_path / "s" / f"shard-{i:04d}-of-0005" / "manifest.json").read_text())["shard"]["frames"]
             for i in range(5)]
    assert sizes == [590] * 5
    tool("merge", tmp_path / "s", "--out", tmp_path / "m")
    for split in ("training", "validation"):
        assert cc.frames_table(single, split).equals(cc.frames_table(tmp_path / "m", split)), split
    assert not (tmp_path / "m" / "mcap").exists()


def test_more_shards_than_mcap_files_leaves_empty_shards_that_merge(tool, tmp_path):
    # mini_D has 5 recordings: 7 MCAP shards can only cut at 4 places, so two shards hold nothing
    d = FIXTURES / "mini_D"
    for i in range(7):
        for cmd, opts in (("convert", ["--images", "none"]), ("windows", ["--unlabeled-len", "16", "--stride", "8"])):
            tool(cmd, d, "--out", tmp_path / "s", "--quiet", "--num-shards", 7, "--shard-index", i, *opts)
    sizes = [json.loads((tmp_path / "s" / f"shard-{i:04d}-of-0007" / "manifest.json").read_text())["shard"]["frames"]
             for i in range(7)]
    assert sum(sizes) == 340 and sizes.count(0) == 2, sizes
    tool("merge", tmp_path / "s", "--out", tmp_path / "m")
    tool("convert", d, "--out", tmp_path / "one", "--quiet", "--images", "none")
    tool("windows", d, "--out", tmp_path / "one", "--quiet", "--unlabeled-len", "16", "--stride", "8")
    cc.assert_same(tmp_path / "one", tmp_path / "m", kinds=("convert", "windows"))
