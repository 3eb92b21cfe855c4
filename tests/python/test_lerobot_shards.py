"""convert --to lerobot in shards, joined by `calvin-tool merge`: exactly the single run's dataset
(every Parquet row, the meta tables, stats.json and info.json bytes, videos decoding to the same
frames), whatever the number of shards and of parallel encoders; and merge's refusals."""

import json
import shutil

import pyarrow.parquet as pq
import pytest

import cluster_check as cc
from cluster_check import decoded, tree
from conftest import FIXTURES, dataset_path
from test_lerobot import LOSSLESS, check_dataset, check_dataset_v21, needs_ffmpeg


assert_same_dataset = cc.assert_same_lerobot


def export(tool, src, out, *extra):
    tool("convert", src, "--out", out, "--to", "lerobot", "--quiet", *extra)


def sharded(tool, src, out, n, *extra):
    for i in range(n):
        export(tool, src, out / "shards", "--num-shards", str(n), "--shard-index", str(i), *extra)
    tool("merge", out / "shards", "--out", out / "merged", "--quiet")
    return out / "merged" / "lerobot"


# Small segments, files and chunk folders, so that shards cut files and segments in many places.
SMALL = ["--lerobot-segment-frames", "64", "--lerobot-data-file-mb", "0.02", "--lerobot-chunk-size", "2",
         "--lerobot-video-file-mb", "0.4"]


# Every pair of values of (version, dataset, layout) in 4 cases, not the 8 of the whole cross
# product (each case encodes its videos four times over: 20-55 s on 2 cores). 1 shard, and the
# layouts by version in every combination, are also covered without videos, below.
PAIRWISE = [("3.0", "mini_D", "annotations"), ("3.0", "sim_sample", "recordings"),
            ("2.1", "mini_D", "recordings"), ("2.1", "sim_sample", "annotations")]


@needs_ffmpeg
@pytest.mark.parametrize("version,name,layout", PAIRWISE)
def test_sharded_videos_merge_into_the_single_run(tool, tmp_path, name, layout, version):
    src = FIXTURES / "mini_D" if name == "mini_D" else dataset_path("sim_sample")
    opts = [*LOSSLESS, *SMALL, "--lerobot-episodes", layout, "--lerobot-version", version]
    export(tool, src, tmp_path / "single", *opts)
    single = tmp_path / "single" / "lerobot"
    for n in [3, 7]:
        merged = sharded(tool, src, tmp_path / f"n{n}", n, *opts)
        for split in sorted(p.name for p in single.iterdir()):
            assert_same_dataset(single / split, merged / split)
    # the merged dataset also holds every invariant against numpy (tests/python/test_lerobot.py)
    for split in sorted(p.name for p in single.iterdir()):
        if (src / split / "lang_annotations").is_dir() or layout == "recordings":
            if version == "3.0":
                check_dataset(merged / split, src / split, layout, videos="lossless", cache=tmp_path / "cache")
            else:
                check_dataset_v21(merged / split, src / split, layout, videos="lossless", cache=tmp_path / "cache",
                                  chunks_size=2)


@needs_ffmpeg
def test_sharded_depth_merges_into_the_single_run(tool, tmp_path):
    """--depth: the depth cameras' videos and their statistics (exact sums, code counts) merge too."""
    src = FIXTURES / "mini_D"
    opts = [*LOSSLESS, "--lerobot-segment-frames", "256", "--depth"]
    export(tool, src, tmp_path / "single", *opts)
    single = tmp_path / "single" / "lerobot"
    merged = sharded(tool, src, tmp_path / "n3", 3, *opts)
    for split in ["training", "validation"]:
        assert_same_dataset(single / split, merged / split)
        assert (merged / split / "videos" / "observation.images.depth_static").is_dir()


@pytest.mark.parametrize("version", ["3.0", "2.1"])
@pytest.mark.parametrize("layout", ["annotations", "recordings"])
def test_sharded_state_only_cluster_merges_into_the_single_run(tool, tmp_path, cluster_data, layout, version):
    """~3,000 frames with gaps and overlapping windows, data files rolled small into chunks."""
    opts = ["--images", "none", "--lerobot-episodes", layout, "--lerobot-data-file-mb", "0.05",
            "--lerobot-chunk-size", "2", "--lerobot-version", version]
    export(tool, cluster_data, tmp_path / "single", *opts)
    single = tmp_path / "single" / "lerobot"
    for n in [1, 3, 7]:
        merged = sharded(tool, cluster_data, tmp_path / f"n{n}", n, *opts)
        for split in sorted(p.name for p in single.iterdir()):
            assert_same_dataset(single / split, merged / split)
            if n == 7 and version == "3.0":
                check_dataset(merged / split, cluster_data / split, layout, cache=tmp_path / "cache")
            elif n == 7:
                check_dataset_v21(merged / split, cluster_data / split, layout, cache=tmp_path / "cache",
                                  chunks_size=2)


@needs_ffmpeg
def test_parallel_encoders_write_the_same_bytes(tool, tmp_path):
    """--jobs 1 and --jobs 3 (segments encoded at once): byte-identical datasets (x264 is
    deterministic), with the default AV1 frame-identical."""
    src = FIXTURES / "mini_D"
    for codec, opts in [("x264", LOSSLESS), ("av1", [])]:
        outs = []
        for jobs in ["1", "3"]:
            out = tmp_path / f"{codec}-{jobs}"
            export(tool, src, out, *opts, "--lerobot-segment-frames", "64", "--jobs", jobs)
            outs.append(out / "lerobot" / "training")
        a, b = outs
        assert tree(a) == tree(b)
        for rel in tree(a):
            if rel.endswith(".mp4"):
                assert decoded(a / rel) == decoded(b / rel), rel
            if codec == "x264" or rel.endswith(".json"):
                assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel


def test_merge_refuses_missing_duplicated_foreign_and_incomplete_shards(tool, tmp_path):
    src = FIXTURES / "mini_D"
    opts = ["--images", "none"]
    for i in range(3):
        export(tool, src, tmp_path / "a", "--num-shards", "3", "--shard-index", str(i), *opts)
    final = tmp_path / "final"

    def refused(*inputs, says):
        r = tool("merge", *inputs, "--out", final, check=False)
        assert r.returncode == 2 and says in r.stderr, r.stderr
        assert not final.exists()

    a = tmp_path / "a"
    s = [a / f"shard-000{i}-of-0003" for i in range(3)]
    refused(s[0], s[2], says="missing")
    refused(s[0], s[1], s[2], s[1], says="a second time")
    # a shard of another run (other LeRobot options)
    export(tool, src, tmp_path / "b", "--num-shards", "3", "--shard-index", "1", *opts,
           "--lerobot-episodes", "recordings")
    refused(s[0], tmp_path / "b" / "shard-0001-of-0003", s[2], says="another run")
    # incomplete: a shard killed before its manifest, or a file of it lost
    shutil.copytree(a, tmp_path / "c")
    c = tmp_path / "c"
    (c / "shard-0002-of-0003" / "manifest.json").unlink()
    refused(c, says="incomplete")
    shutil.copytree(a, tmp_path / "d")
    d = tmp_path / "d"
    victim = next((d / "shard-0001-of-0003" / "lerobot" / "training" / "data").rglob("*.parquet"))
    victim.unlink()
    refused(d, says="missing")
    # the three of one run merge
    tool("merge", a, "--out", final, "--quiet")
    info = json.loads((final / "lerobot" / "training" / "meta" / "info.json").read_text())
    assert info["total_episodes"] == pq.read_table(final / "lerobot" / "training" / "meta" / "episodes" /
                                                   "chunk-000" / "file-000.parquet").num_rows


def test_a_complete_shard_is_skipped_on_rerun(tool, tmp_path):
    src = FIXTURES / "mini_D"
    export(tool, src, tmp_path / "a", "--num-shards", "2", "--shard-index", "0", "--images", "none")
    r = tool("convert", src, "--out", tmp_path / "a", "--to", "lerobot", "--images", "none", "--num-shards", "2",
             "--shard-index", "0")
    assert "is complete" in r.stderr and "skipped" in r.stderr
