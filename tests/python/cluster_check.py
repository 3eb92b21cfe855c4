"""Shared by the sharding tests and the Slurm test: the options, and "merged equals single run".

    python tests/python/cluster_check.py SINGLE MERGED    # exit 1 with the first difference

Checks with the readers users use (pyarrow, numpy, the mcap reader with CRCs): every Parquet
table row for row, stats.json and statistics.yaml byte for byte, window tensors and index tables,
the MCAP files' messages, and `split` run on both outputs.
"""

import filecmp
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from mcap.reader import make_reader

# The options every sharded run and its single-run twin use (examples/slurm passes the same).
CONVERT = ["--mcap-max-frames", "256", "--rows-per-file", "700"]
WINDOWS = ["--unlabeled-len", "128", "--stride", "64", "--keep-tail"]
STATS = ["--calvin-yaml"]
# The Slurm test's convert also exports LeRobot (lossless videos, segments small enough to shard).
LEROBOT = ["--to", "parquet,mcap,lerobot", "--video-codec", "libx264rgb", "--video-crf", "0",
           "--video-pix-fmt", "rgb24", "--lerobot-segment-frames", "256"]


def tree(root):
    return sorted(str(p.relative_to(root)) for p in Path(root).rglob("*") if p.is_file())


def decoded(path):
    """Every frame of an mp4 as Debian's ffmpeg decodes it, and each frame's pts."""
    raw = subprocess.run(["ffmpeg", "-v", "error", "-i", str(path), "-f", "rawvideo", "-pix_fmt", "rgb24", "-"],
                         capture_output=True, check=True).stdout
    pts = subprocess.run(["ffprobe", "-v", "error", "-select_streams", "v:0", "-show_entries", "packet=pts_time",
                          "-of", "csv=p=0", str(path)], capture_output=True, text=True, check=True).stdout.split()
    return raw, sorted(float(t) for t in pts)


def assert_same_lerobot(single, merged):
    """A merged LeRobot split equals the single run's: the same files, every Parquet row, the
    meta JSON bytes, and videos decoding to the same frames at exact multiples of 1/30 s."""
    single, merged = Path(single), Path(merged)
    assert tree(merged) == tree(single), f"{merged}: other files than {single}"
    for rel in tree(single):
        a, b = single / rel, merged / rel
        if rel.endswith(".parquet"):
            ta, tb = pq.read_table(a), pq.read_table(b)
            assert ta.schema == tb.schema, rel
            assert ta.equals(tb), rel
        elif rel.endswith(".mp4"):
            # the same bytes decode to the same frames; other bytes are decoded and compared
            fb, pb = decoded(b)
            if a.read_bytes() != b.read_bytes():
                fa, pa = decoded(a)
                assert fa == fb and pa == pb, rel
            assert len(fb) > 0, rel
            # LeRobot finds a frame by its timestamp within 1e-4 s: exact multiples of 1/30
            assert np.allclose(pb, np.arange(len(pb)) / 30, atol=1e-6, rtol=0), rel
        else:
            assert a.read_bytes() == b.read_bytes(), rel


def frames_table(root, split):
    parts = sorted((Path(root) / "parquet" / "frames" / f"split={split}").glob("part-*.parquet"))
    assert parts, f"no Parquet parts for {split} in {root}"
    return pa.concat_tables([pq.read_table(p) for p in parts])


def mcap_messages(path):
    with open(path, "rb") as f:
        r = make_reader(f, validate_crcs=True)
        return [(c.topic, m.log_time, m.publish_time, bytes(m.data)) for _, c, m in r.iter_messages()]


def rel_files(root, pattern):
    return sorted(str(p.relative_to(root)) for p in Path(root).glob(pattern))


def assert_same(single, merged, tool=None, kinds=("convert", "windows", "stats")):
    single, merged = Path(single), Path(merged)
    if "convert" in kinds:
        m1 = json.loads((single / "manifest.json").read_text())
        m2 = json.loads((merged / "manifest.json").read_text())
        for k in ("source", "splits", "counts", "schema", "block_order", "scene_diff", "conventions"):
            assert m1[k] == m2[k], f"manifest {k}"
        assert "shard" not in m2 and m2["merged_from"]["shards"] >= 1
        for split in m1["splits"]:
            a, b = frames_table(single, split), frames_table(merged, split)
            assert a.schema == b.schema, f"{split} frames schema"
            assert a.num_rows == b.num_rows and a.equals(b), f"{split} frames differ"
        for t in ("episodes", "annotations", "task_embeddings"):
            p = single / "parquet" / f"{t}.parquet"
            if p.exists():
                assert pq.read_table(p).equals(pq.read_table(merged / "parquet" / f"{t}.parquet")), t
        if (single / "lerobot").is_dir():
            for d in sorted((single / "lerobot").iterdir()):
                assert_same_lerobot(d, merged / "lerobot" / d.name)
        names = rel_files(single, "mcap/*/*.mcap")
        assert names and names == rel_files(merged, "mcap/*/*.mcap"), "MCAP file names"
        for n in names:
            assert mcap_messages(single / n) == mcap_messages(merged / n), n
        # every file the merged manifest lists is there with its size
        for f in m2["files"]:
            assert (merged / f["path"]).stat().st_size == f["bytes"], f["path"]
    if "windows" in kinds:
        f1 = json.loads((single / "windows" / "features.json").read_text())
        f2 = json.loads((merged / "windows" / "features.json").read_text())
        for k in ("features", "counts", "labeled", "unlabeled", "source", "scene_diff", "split_fingerprints",
                  "group_columns", "tasks", "index_columns"):
            assert f1[k] == f2[k], f"features.json {k}"
        for n in rel_files(single, "windows/*/*"):
            a, b = single / n, merged / n
            if n.endswith(".npy"):
                x, y = np.load(a), np.load(b)
                assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y), n
                assert filecmp.cmp(a, b, shallow=False), n
            elif n.endswith(".parquet"):
                assert pq.read_table(a).equals(pq.read_table(b)), n
        assert rel_files(single, "windows/*/*") == rel_files(merged, "windows/*/*")
    if "stats" in kinds:
        for n in ("stats.json", "statistics.yaml"):
            assert (single / n).read_bytes() == (merged / n).read_bytes(), f"{n} not byte-identical"
    if tool is not None and "convert" in kinds:
        for root in (single, merged):
            tool("split", root, "--out", root / "split-check", "--n", "1", "--n", "2", "--seed", "0", "--quiet",
                 "--allow-short", "--force")
        a = rel_files(single / "split-check", "**/*.*")
        assert a and a == rel_files(merged / "split-check", "**/*.*")
        for n in a:
            p, q = single / "split-check" / n, merged / "split-check" / n
            if n.endswith(".parquet"):
                assert pq.read_table(p).equals(pq.read_table(q)), n
            elif n.endswith(".json") and not n.endswith("manifest.json"):  # manifests name their source
                assert p.read_bytes() == q.read_bytes(), n


def main():
    exe = os.environ.get("CALVIN_TOOL", "calvin-tool")

    def tool(*args):
        subprocess.run([exe, *map(str, args)], check=True, capture_output=True)

    try:
        assert_same(sys.argv[1], sys.argv[2], tool)
    except AssertionError as e:
        print(f"cluster_check: merged output differs from the single run: {e}", file=sys.stderr)
        sys.exit(1)
    lerobot = Path(sys.argv[1], "lerobot")
    also = f" (LeRobot splits too: {', '.join(sorted(p.name for p in lerobot.iterdir()))})" if lerobot.is_dir() else ""
    print(f"cluster_check: {sys.argv[2]} equals {sys.argv[1]}{also}")


if __name__ == "__main__":
    main()
