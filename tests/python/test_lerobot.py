"""convert --to lerobot: the LeRobot v3.0 invariants, read with pyarrow, pandas and `datasets`
(LeRobot's own stack without torch), against numpy's reading of the npz. LeRobot's loader itself
runs in tests/lerobot/check_lerobot.py (torch is too big for every run)."""

import json
import math
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

import calvin_numpy as cn
import lerobot_ref as ref
from conftest import FIXTURES, dataset_path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
import datasets  # noqa: E402

needs_ffmpeg = pytest.mark.skipif(shutil.which("ffmpeg") is None,
                                  reason="ffmpeg not on PATH (.ci/run installs Debian's ffmpeg)")
LOSSLESS = ["--video-codec", "libx264rgb", "--video-crf", "0", "--video-pix-fmt", "rgb24"]


def hf_features(features):
    """LeRobot's get_hf_features_from_features: what its loader casts the data files to."""
    out = {}
    for k, ft in features.items():
        if ft["dtype"] == "video":
            continue
        if ft["shape"] == [1]:
            out[k] = datasets.Value(ft["dtype"])
        else:
            out[k] = datasets.Sequence(length=ft["shape"][0], feature=datasets.Value(ft["dtype"]))
    return datasets.Features(out)


def load_data(root, cache):
    """The frames as LeRobot's load_nested_dataset loads them: every data file, sorted, cast."""
    inf = ref.info(root)
    paths = sorted((root / "data").glob("*/*.parquet"))
    ds = datasets.Dataset.from_parquet([str(p) for p in paths], features=hf_features(inf["features"]),
                                       cache_dir=str(cache))
    return ds.with_format("numpy")[:], paths


def load_episodes(root):
    paths = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    return pd.concat([pd.read_parquet(p) for p in paths], ignore_index=True), paths


def check_dataset(root, folder, layout, task_text="instruction", action="relative", videos=None,
                  cache=None, depth=False):
    """Every invariant of one exported split. videos: None, "lossless" or "lossy"."""
    exp = ref.expected_episodes(folder, layout, task_text)
    inf = ref.info(root)
    n = sum(e[2] - e[1] + 1 for e in exp)
    assert inf["codebase_version"] == "v3.0" and inf["fps"] == 30 and inf["robot_type"] == "franka"
    assert inf["total_episodes"] == len(exp) and inf["total_frames"] == n
    assert set(inf["splits"]) <= {"train", "validation"} and list(inf["splits"].values()) == [f"0:{len(exp)}"]
    assert (inf["video_path"] is None) == (videos is None)
    video_keys = [k for k, ft in inf["features"].items() if ft["dtype"] == "video"]
    want_keys = [c for c, _ in ref.CAMERAS] + ([k for k, _, _ in DEPTH_KEYS] if depth else [])
    assert video_keys == ([] if videos is None else want_keys)

    tab, data_paths = load_data(root, cache)
    st, env, act, ids = ref.expected_frames(folder, exp, action)
    assert np.array_equal(tab["index"], np.arange(n))
    assert np.array_equal(tab["calvin_frame"], ids)
    # float32 as LeRobot stores them: numpy's cast of the npz float64, bit for bit
    assert tab["observation.state"].dtype == np.float32
    assert np.array_equal(tab["observation.state"], st)
    assert np.array_equal(tab["observation.environment_state"], env)
    assert np.array_equal(tab["action"], act)
    ep_of_row = np.concatenate([np.full(e[2] - e[1] + 1, k) for k, e in enumerate(exp)])
    fi = np.concatenate([np.arange(e[2] - e[1] + 1) for e in exp])
    assert np.array_equal(tab["episode_index"], ep_of_row) and np.array_equal(tab["frame_index"], fi)
    assert np.array_equal(tab["timestamp"], (fi / 30).astype(np.float32))

    # tasks: the text is the pandas index (LeRobot: tasks.iloc[task_index].name)
    tasks = pd.read_parquet(root / "meta" / "tasks.parquet")
    assert tasks.index.name == "task" and list(tasks.columns) == ["task_index"]
    assert tasks["task_index"].tolist() == list(range(len(tasks))) == list(range(inf["total_tasks"]))
    want_text = [t for e in exp for t in e[4]]
    got_text = [tasks.iloc[i].name for i in tab["task_index"]]
    assert got_text == want_text
    assert list(tasks.index) == ref.first_appearance(want_text)

    # episodes: exact ranges, the data file that holds them, tasks, the CALVIN provenance
    eps, _ = load_episodes(root)
    assert eps["episode_index"].tolist() == list(range(len(exp)))
    lengths = [e[2] - e[1] + 1 for e in exp]
    assert eps["length"].tolist() == lengths
    assert eps["dataset_from_index"].tolist() == np.concatenate([[0], np.cumsum(lengths)[:-1]]).tolist()
    assert (eps["dataset_to_index"] - eps["dataset_from_index"]).tolist() == lengths
    file_rows, start = {}, 0
    for p in data_paths:
        k = pq.read_metadata(p).num_rows
        file_rows[(int(p.parent.name[6:]), int(p.stem[5:]))] = (start, start + k)
        start += k
    for _, e in eps.iterrows():
        lo, hi = file_rows[(e["data/chunk_index"], e["data/file_index"])]
        assert lo <= e["dataset_from_index"] and e["dataset_to_index"] <= hi
    assert [list(t) for t in eps["tasks"]] == [ref.first_appearance(e[4]) for e in exp]
    assert eps["calvin/recording"].tolist() == [e[0] for e in exp]
    assert eps["calvin/first_frame"].tolist() == [e[1] for e in exp]
    assert eps["calvin/last_frame"].tolist() == [e[2] for e in exp]
    assert eps["calvin/scene"].tolist() == [e[3] for e in exp]

    # stats: exact, of the stored values; per episode too
    sj = ref.stats(root)
    assert set(sj) == set(inf["features"])
    for k in ["observation.state", "observation.environment_state", "action", "timestamp", "frame_index",
              "episode_index", "index", "task_index", "calvin_frame"]:
        ref.check_vector_stats(sj[k], tab[k])
    for _, row in eps.iterrows():
        lo, hi = row["dataset_from_index"], row["dataset_to_index"]
        for f in ["observation.state", "action"]:
            x = tab[f][lo:hi].astype(np.float64)
            assert row[f"stats/{f}/min"].tolist() == x.min(0).tolist()
            assert row[f"stats/{f}/q50"].tolist() == np.quantile(x, 0.5, axis=0).tolist()
            assert row[f"stats/{f}/count"].tolist() == [hi - lo]
            np.testing.assert_allclose(row[f"stats/{f}/mean"], x.mean(0), rtol=1e-12, atol=1e-15)

    # the annotation windows, kept whatever the layout
    anns = pd.read_parquet(root / "meta" / "calvin_annotations.parquet")
    ra = ref.annotations(folder)
    assert anns["start_frame"].tolist() == [a[0] for a in ra] and anns["end_frame"].tolist() == [a[1] for a in ra]
    assert anns["instruction"].tolist() == [a[3] for a in ra] and anns["task"].tolist() == [a[2] for a in ra]
    for a in anns.itertuples():
        if pd.isna(a.episode_index):
            continue
        rows = np.arange(int(a.dataset_from_index), int(a.dataset_to_index))
        assert np.array_equal(tab["calvin_frame"][rows], np.arange(a.start_frame, a.end_frame))
        assert (tab["episode_index"][rows] == a.episode_index).all()

    if videos is None:
        assert not (root / "videos").exists()
        return
    for (key, npz_key) in ref.CAMERAS:
        ft = inf["features"][key]
        assert ft["info"]["video.fps"] == 30 and ft["info"]["video.codec"] == ("h264" if videos == "lossless" else "av1")
        px = ref.npz_pixels(folder, npz_key, ids)
        ref.check_image_stats(sj[key], px)
        by_file = {}
        for _, e in eps.iterrows():
            f = (e[f"videos/{key}/chunk_index"], e[f"videos/{key}/file_index"])
            by_file.setdefault(f, []).append(e)
        for (c, fidx), rows in by_file.items():
            frames = ref.decode(root / "videos" / key / f"chunk-{c:03d}" / f"file-{fidx:03d}.mp4")
            t = 0.0
            for e in rows:
                # episodes follow each other in the file, timestamps exact multiples of 1/30
                assert e[f"videos/{key}/from_timestamp"] == pytest.approx(t, abs=1e-9)
                assert e[f"videos/{key}/to_timestamp"] == pytest.approx(t + e["length"] / 30, abs=1e-9)
                t = e[f"videos/{key}/to_timestamp"]
            assert len(frames) == sum(e["length"] for e in rows)
            lo = rows[0]["dataset_from_index"]
            hi = rows[-1]["dataset_to_index"]
            ref.compare_pixels(frames, px[lo:hi], videos == "lossless")


def export(tool, src, out, *extra):
    tool("convert", src, "--out", out, "--to", "lerobot", "--quiet", *extra)
    return out / "lerobot"


def split_folder(src, split):
    return Path(src) / split


def test_state_only_both_layouts_mini_d(tool, tmp_path):
    src = FIXTURES / "mini_D"
    for layout in ["annotations", "recordings"]:
        out = export(tool, src, tmp_path / layout, "--images", "none", "--lerobot-episodes", layout)
        for split in ["training", "validation"]:
            check_dataset(out / split, src / split, layout, cache=tmp_path / "cache")
    # task names and absolute actions by flag
    out = export(tool, src, tmp_path / "names", "--images", "none", "--lerobot-task", "name",
                 "--lerobot-action", "absolute")
    check_dataset(out / "training", src / "training", "annotations", task_text="name", action="absolute",
                  cache=tmp_path / "cache")


def test_rolled_files_and_chunks_cluster(tool, tmp_path, cluster_data):
    """~3,000 frames with gaps and overlapping windows; files rolled small and 2 per chunk folder."""
    for layout in ["annotations", "recordings"]:
        out = export(tool, cluster_data, tmp_path / layout, "--images", "none", "--lerobot-episodes", layout,
                     "--lerobot-data-file-mb", "0.05", "--lerobot-chunk-size", "2")
        for split in ["training", "validation"]:
            if not (cluster_data / split).is_dir():
                continue
            root = out / split
            files = sorted((root / "data").glob("*/*.parquet"))
            if split == "training":
                assert len(files) >= 3 and (root / "data" / "chunk-001").is_dir(), files
            assert all(len(list(d.iterdir())) <= 2 for d in (root / "data").iterdir())
            check_dataset(root, cluster_data / split, layout, cache=tmp_path / "cache")


@needs_ffmpeg
def test_videos_lossless_and_default_mini_d(tool, tmp_path):
    src = FIXTURES / "mini_D"
    # files roll between segments: segments of one episode each (64 frames) to roll at 0.3 MB
    out = export(tool, src, tmp_path / "lossless", *LOSSLESS, "--lerobot-video-file-mb", "0.3",
                 "--lerobot-segment-frames", "1")
    root = out / "training"
    assert len(list((root / "videos" / "observation.images.static").glob("*/*.mp4"))) >= 2
    check_dataset(root, src / "training", "annotations", videos="lossless", cache=tmp_path / "cache")
    out = export(tool, src, tmp_path / "rec", *LOSSLESS, "--lerobot-episodes", "recordings")
    check_dataset(out / "validation", src / "validation", "recordings", videos="lossless", cache=tmp_path / "cache")


@needs_ffmpeg
def test_videos_default_codec_sim_sample(tool, tmp_path):
    """CALVIN's own renders with LeRobot's default encoding (AV1 crf 30): within the stated bound."""
    src = dataset_path("sim_sample")
    out = export(tool, src, tmp_path / "av1")
    for split in ["training", "validation"]:
        check_dataset(out / split, src / split, "annotations", videos="lossy", cache=tmp_path / "cache")
    out = export(tool, src, tmp_path / "rec", *LOSSLESS, "--lerobot-episodes", "recordings")
    check_dataset(out / "training", src / "training", "recordings", videos="lossless", cache=tmp_path / "cache")


def copy_split(src, dst):
    shutil.copytree(src, dst)
    return dst


def test_recording_without_annotations_is_left_out_and_said(tool, tmp_path):
    root = tmp_path / "data"
    copy_split(FIXTURES / "mini_D", root)
    folder = root / "training"
    p = folder / "lang_annotations" / "auto_lang_ann.npy"
    a = cn.load_obj(p)
    keep = [i for i, (s, e) in enumerate(a["info"]["indx"]) if not (150 <= s <= 189)]
    a["info"]["indx"] = [a["info"]["indx"][i] for i in keep]
    for k in a["language"]:
        a["language"][k] = [a["language"][k][i] for i in keep] if k != "emb" else a["language"][k][keep]
    np.save(p, a, allow_pickle=True)
    out = tmp_path / "out"
    r = tool("convert", folder, "--out", out, "--to", "lerobot", "--images", "none")
    assert "1 of 3 recordings (40 frames) have no language annotation and are left out" in r.stderr
    check_dataset(out / "lerobot" / "training", folder, "annotations", cache=tmp_path / "cache")
    eps, _ = load_episodes(out / "lerobot" / "training")
    assert 1 not in eps["calvin/recording"].tolist()
    # ... and the recordings layout keeps it, as "play"
    out2 = tmp_path / "out2"
    tool("convert", folder, "--out", out2, "--to", "lerobot", "--images", "none", "--lerobot-episodes",
         "recordings", "--quiet")
    eps, _ = load_episodes(out2 / "lerobot" / "training")
    assert eps["tasks"][1].tolist() == ["play"]


def assert_untouched(out, before):
    assert snapshot(out) == before
    assert not [p for p in out.rglob("*") if p.name.endswith(".tmp")]
    assert not [p for p in out.parent.iterdir() if "calvin-tool-staging" in p.name]


def snapshot(out):
    """Every file's bytes (the lock file holds the last run's PID, not output)."""
    return {p.relative_to(out): p.read_bytes() for p in out.rglob("*")
            if p.is_file() and p.name != ".calvin-tool.lock"}


def test_bad_input_never_leaves_a_half_written_dataset(tool, tmp_path):
    src = FIXTURES / "mini_D"
    out = tmp_path / "out"
    tool("convert", src, "--out", out, "--to", "lerobot", "--images", "none", "--quiet")
    before = snapshot(out)
    # a split without any annotation, in the annotations layout
    bare = tmp_path / "bare"
    copy_split(src / "training", bare)
    shutil.rmtree(bare / "lang_annotations")
    shutil.rmtree(bare / "lang_clip_ViTB32")
    r = tool("convert", bare, "--out", out, "--to", "lerobot", "--images", "none", "--force", check=False)
    assert r.returncode == 2 and "has no language annotations" in r.stderr and "recordings" in r.stderr
    assert_untouched(out, before)
    # an empty split
    empty = tmp_path / "empty"
    empty.mkdir()
    np.save(empty / "ep_start_end_ids.npy", np.zeros((0, 2), dtype=np.int64))
    r = tool("convert", empty, "--out", out, "--to", "lerobot", "--images", "none", "--force", check=False)
    assert r.returncode == 2 and ("empty" in r.stderr.lower() or "no frames" in r.stderr), r.stderr
    assert_untouched(out, before)
    # videos need the npz: our Parquet holds no camera frames
    pq_out = tmp_path / "pq"
    tool("convert", src, "--out", pq_out, "--to", "parquet", "--quiet")
    r = tool("convert", pq_out, "--out", out, "--to", "lerobot", "--force", check=False)
    assert r.returncode == 2 and "--images none" in r.stderr
    assert_untouched(out, before)
    # tactile images are not exported: asking for them is refused, not ignored
    r = tool("convert", src, "--out", out, "--to", "lerobot", "--tactile", "--force", check=False)
    assert r.returncode == 2 and "leaves tactile images out" in r.stderr
    assert_untouched(out, before)


def run_with_path(tool, path_dirs, *args):
    from conftest import tool_path
    env = dict(os.environ, PATH=os.pathsep.join(map(str, path_dirs)))
    return subprocess.run([str(tool_path()), *map(str, args)], capture_output=True, text=True, env=env)


@needs_ffmpeg
def test_ffmpeg_missing_or_failing(tool, tmp_path):
    src = FIXTURES / "mini_D"
    out = tmp_path / "out"
    tool("convert", src, "--out", out, "--to", "lerobot", *LOSSLESS, "--quiet")
    before = snapshot(out)
    # missing: a PATH without ffmpeg fails before a frame is read
    nobin = tmp_path / "nobin"
    nobin.mkdir()
    r = run_with_path(tool, [nobin], "convert", src, "--out", out, "--to", "lerobot", "--force")
    assert r.returncode == 2 and "ffmpeg not found on PATH" in r.stderr and "--images none" in r.stderr, r.stderr
    assert_untouched(out, before)
    # failing mid-episode: an ffmpeg that takes ~40 frames, then dies with a message
    fake = tmp_path / "fakebin"
    fake.mkdir()
    real = shutil.which("ffmpeg")
    (fake / "ffmpeg").write_text(
        "#!/bin/sh\n"
        f'if [ "$1" = -version ]; then exec {real} "$@"; fi\n'
        "head -c 1600000 >/dev/null\n"
        "echo 'simulated encoder crash' >&2\n"
        "exit 1\n")
    (fake / "ffmpeg").chmod(0o755)
    r = run_with_path(tool, [fake, "/usr/bin", "/bin"], "convert", src, "--out", out, "--to", "lerobot",
                      "--force", *LOSSLESS)
    assert r.returncode == 2, r.stderr
    assert "simulated encoder crash" in r.stderr and ".mp4" in r.stderr and "panick" not in r.stderr
    assert_untouched(out, before)


def test_skip_bad_cuts_around_a_truncated_frame(tool, tmp_path):
    """--skip-bad: the bad frame is in no episode, windows holding it are dropped (and listed), the rest
    is exported as without the fault."""
    root = tmp_path / "data"
    copy_split(FIXTURES / "mini_D", root)
    bad = root / "training" / "episode_0000120.npz"
    bad.write_bytes(bad.read_bytes()[:2000])
    out = tmp_path / "out"
    r = tool("convert", root, "--out", out, "--to", "lerobot", "--images", "none", check=False)
    assert r.returncode == 2 and "episode_0000120.npz" in r.stderr and not out.exists()
    tool("convert", root, "--out", out, "--to", "lerobot", "--images", "none", "--skip-bad", "--quiet")
    ds = out / "lerobot" / "training"
    tab, _ = load_data(ds, tmp_path / "cache")
    assert 120 not in tab["calvin_frame"].tolist()
    kept = [i for i, a in enumerate(ref.annotations(root / "training")) if not a[0] <= 120 < a[1]]
    eps, _ = load_episodes(ds)
    assert eps["calvin/annotation"].tolist() == kept
    dropped = [p for p in json.loads((out / "problems.json").read_text())["problems"]
               if p["kind"] == "annotation" and "/lang_annotations/" in p["file"]]
    assert len(dropped) == len(ref.annotations(root / "training")) - len(kept)
    # every kept window is exported exactly as from the intact data
    clean = export(tool, FIXTURES / "mini_D", tmp_path / "clean", "--images", "none") / "training"
    ctab, _ = load_data(clean, tmp_path / "cache")
    ceps, _ = load_episodes(clean)
    for _, e in eps.iterrows():
        c = ceps.iloc[int(e["calvin/annotation"])]
        a, b = e["dataset_from_index"], e["dataset_to_index"]
        ca, cb = c["dataset_from_index"], c["dataset_to_index"]
        assert np.array_equal(tab["observation.state"][a:b], ctab["observation.state"][ca:cb])
        assert np.array_equal(tab["calvin_frame"][a:b], ctab["calvin_frame"][ca:cb])


def check_dataset_v21(root, folder, layout, videos=None, cache=None, chunks_size=1000):
    """The v2.1 layout (lerobot 0.3.3) of one split, with pyarrow, pandas and `datasets`: a data file
    and a video per episode, episodes.jsonl, tasks.jsonl and episodes_stats.jsonl, against numpy."""
    exp = ref.expected_episodes(folder, layout)
    inf = ref.info(root)
    lengths = [e[2] - e[1] + 1 for e in exp]
    n = sum(lengths)
    assert inf["codebase_version"] == "v2.1" and inf["fps"] == 30 and inf["chunks_size"] == chunks_size
    assert inf["total_episodes"] == len(exp) and inf["total_frames"] == n
    assert inf["total_chunks"] == -(-len(exp) // chunks_size)
    assert inf["total_videos"] == (0 if videos is None else 2 * len(exp))
    assert inf["data_path"] == "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
    assert (inf["video_path"] is None) == (videos is None)
    # one data file per episode, at LeRobot's path for it; LeRobot loads them all, cast by its features
    paths = [root / inf["data_path"].format(episode_chunk=k // chunks_size, episode_index=k) for k in range(len(exp))]
    assert sorted((root / "data").glob("*/*.parquet")) == sorted(paths)
    for k, p in enumerate(paths):
        assert pq.read_table(p, columns=["episode_index"]).column(0).to_pylist() == [k] * lengths[k]
    tab = datasets.Dataset.from_parquet([str(p) for p in paths], features=hf_features(inf["features"]),
                                        cache_dir=str(cache)).with_format("numpy")[:]
    st, env, act, ids = ref.expected_frames(folder, exp, "relative")
    assert np.array_equal(tab["index"], np.arange(n)) and np.array_equal(tab["calvin_frame"], ids)
    assert np.array_equal(tab["observation.state"], st) and np.array_equal(tab["action"], act)
    assert np.array_equal(tab["observation.environment_state"], env)
    fi = np.concatenate([np.arange(m) for m in lengths])
    assert np.array_equal(tab["frame_index"], fi) and np.array_equal(tab["timestamp"], (fi / 30).astype(np.float32))
    # episodes.jsonl and tasks.jsonl, as lerobot 0.3.3 loads them
    eps = [json.loads(line) for line in (root / "meta" / "episodes.jsonl").read_text().splitlines()]
    assert [e["episode_index"] for e in eps] == list(range(len(exp)))
    assert [e["length"] for e in eps] == lengths
    assert [e["tasks"] for e in eps] == [ref.first_appearance(e[4]) for e in exp]
    tasks = [json.loads(line) for line in (root / "meta" / "tasks.jsonl").read_text().splitlines()]
    assert [t["task_index"] for t in tasks] == list(range(len(tasks))) == list(range(inf["total_tasks"]))
    text = {t["task_index"]: t["task"] for t in tasks}
    want_text = [t for e in exp for t in e[4]]
    assert [text[i] for i in tab["task_index"]] == want_text
    # episodes_stats.jsonl: each episode's exact statistics (LeRobot aggregates them)
    es = [json.loads(line) for line in (root / "meta" / "episodes_stats.jsonl").read_text().splitlines()]
    assert [e["episode_index"] for e in es] == list(range(len(exp)))
    lo = 0
    for k, e in enumerate(es):
        x = tab["observation.state"][lo:lo + lengths[k]].astype(np.float64)
        s = e["stats"]["observation.state"]
        assert s["min"] == x.min(0).tolist() and s["max"] == x.max(0).tolist() and s["count"] == [lengths[k]]
        assert s["q50"] == np.quantile(x, 0.5, axis=0).tolist()
        np.testing.assert_allclose(s["mean"], x.mean(0), rtol=1e-12, atol=1e-15)
        for key, npz_key in (ref.CAMERAS if videos else []):
            assert np.array(e["stats"][key]["mean"]).shape == (3, 1, 1)
            mp4 = root / inf["video_path"].format(episode_chunk=k // chunks_size, video_key=key, episode_index=k)
            px = ref.npz_pixels(folder, npz_key, ids[lo:lo + lengths[k]])
            ref.compare_pixels(ref.decode(mp4), px, videos == "lossless")
        lo += lengths[k]
    ref.check_vector_stats(ref.stats(root)["action"], tab["action"])


def test_v21_layout_for_lerobot_0_3(tool, tmp_path):
    """--lerobot-version 2.1: both layouts, state only and with lossless videos, chunk folders."""
    src = FIXTURES / "mini_D"
    for layout in ["annotations", "recordings"]:
        out = export(tool, src, tmp_path / layout, "--images", "none", "--lerobot-episodes", layout,
                     "--lerobot-version", "2.1", "--lerobot-chunk-size", "2")
        for split in ["training", "validation"]:
            check_dataset_v21(out / split, src / split, layout, cache=tmp_path / "cache", chunks_size=2)
    if shutil.which("ffmpeg"):
        out = export(tool, src, tmp_path / "videos", *LOSSLESS, "--lerobot-version", "2.1")
        check_dataset_v21(out / "training", src / "training", "annotations", videos="lossless", cache=tmp_path / "c")
        sim = dataset_path("sim_sample")
        out = export(tool, sim, tmp_path / "sim", *LOSSLESS, "--lerobot-version", "2.1", "--lerobot-episodes",
                     "recordings")
        check_dataset_v21(out / "training", sim / "training", "recordings", videos="lossless", cache=tmp_path / "c")


DEPTH_KEYS = [("observation.images.depth_static", "depth_static", 200),
              ("observation.images.depth_gripper", "depth_gripper", 84)]


def depth_codes_numpy(metres):
    """Upstream LeRobot's quantize_depth (log, min 0.01 m, max 10 m, shift 3.5 m) in numpy float32."""
    lo, hi = math.log(0.01 + 3.5), math.log(10.0 + 3.5)
    norm = (np.log(metres.astype(np.float32) + np.float32(3.5)) - lo) / (hi - lo)
    return np.rint(norm * 4095).clip(0, 4095).astype(np.uint16)


def depth_metres(codes):
    """Upstream's dequantize_depth to metres."""
    lo, hi = math.log(0.01 + 3.5), math.log(10.0 + 3.5)
    return np.exp(codes.astype(np.float64) * ((hi - lo) / 4095) + lo) - 3.5


@needs_ffmpeg
@pytest.mark.parametrize("name", ["mini_D", "sim_sample"])
def test_depth_cameras_as_lerobot_stores_depth(tool, tmp_path, name):
    """--depth: each depth camera an HEVC gray12le video of 12-bit log codes: decoded codes equal
    upstream's quantization of the npz metres (float32 ties aside: within one code), the depth they
    stand for within half a code (at most 1.65 mm at 10 m) of the npz; stats of the metres."""
    src = FIXTURES / "mini_D" if name == "mini_D" else dataset_path("sim_sample")
    out = export(tool, src, tmp_path / "d", *LOSSLESS, "--depth", "--lerobot-episodes", "recordings")
    root = out / "training"
    check_dataset(root, src / "training", "recordings", videos="lossless", cache=tmp_path / "cache", depth=True)
    inf = ref.info(root)
    exp = ref.expected_episodes(src / "training", "recordings")
    _, _, _, ids = ref.expected_frames(src / "training", exp, "relative")
    eps, _ = load_episodes(root)
    sj = ref.stats(root)
    half = (depth_metres(np.array([4095])) - depth_metres(np.array([4094])))[0] / 2
    for key, npz_key, size in DEPTH_KEYS:
        ft = inf["features"][key]
        assert ft["shape"] == [size, size, 1] and ft["dtype"] == "video"
        i = ft["info"]
        assert i["is_depth_map"] is True and i["depth_unit"] == "m" and i["video.pix_fmt"] == "gray12le"
        assert i["video.codec"] == "hevc" and i["video.channels"] == 1 and "video.is_depth_map" not in i
        assert (i["video.depth_min"], i["video.depth_max"], i["video.shift"], i["video.use_log"]) == (0.01, 10.0, 3.5, True)
        want = np.stack([np.load(src / "training" / f"episode_{f:07d}.npz")[npz_key] for f in ids])
        got = []
        for f in sorted({(e[f"videos/{key}/chunk_index"], e[f"videos/{key}/file_index"]) for _, e in eps.iterrows()}):
            mp4 = root / "videos" / key / f"chunk-{f[0]:03d}" / f"file-{f[1]:03d}.mp4"
            raw = subprocess.run(["ffmpeg", "-v", "error", "-i", str(mp4), "-f", "rawvideo", "-pix_fmt", "gray12le",
                                  "-"], capture_output=True, check=True).stdout
            got.append(np.frombuffer(raw, dtype="<u2").reshape(-1, size, size))
            # no B-frames (as the AV1 cameras): any frame decodes first, in any order
            probe = subprocess.run(["ffprobe", "-v", "error", "-select_streams", "v:0", "-show_entries",
                                    "stream=has_b_frames", "-of", "csv=p=0", str(mp4)],
                                   capture_output=True, text=True, check=True).stdout.strip()
            assert probe == "0", (mp4, probe)
            for k in sorted({min(5, len(got[-1]) - 1), len(got[-1]) - 1, len(got[-1]) // 2}, reverse=True):
                one = subprocess.run(["ffmpeg", "-v", "error", "-ss", f"{k / 30:.6f}", "-i", str(mp4), "-frames:v", "1",
                                      "-f", "rawvideo", "-pix_fmt", "gray12le", "-"], capture_output=True, check=True).stdout
                assert np.array_equal(np.frombuffer(one, dtype="<u2").reshape(size, size), got[-1][k]), (mp4, k)
        codes = np.concatenate(got)
        assert codes.shape == want.shape
        q = depth_codes_numpy(want)
        diff = np.abs(codes.astype(np.int32) - q)
        assert diff.max() <= 1 and (diff == 0).mean() > 0.999, (diff.max(), (diff == 0).mean())
        err = np.abs(depth_metres(codes) - want.astype(np.float64))
        assert err.max() <= half + 1e-6, (err.max(), half)
        st = sj[key]
        assert st["min"] == [[[float(want.min())]]] and st["max"] == [[[float(want.max())]]]
        assert st["count"] == [len(ids)]
        np.testing.assert_allclose(st["mean"][0][0][0], want.astype(np.float64).mean(), rtol=1e-12)
        np.testing.assert_allclose(st["q50"][0][0][0], np.quantile(want.astype(np.float64), 0.5), atol=half + 1e-6)
    # refused where it cannot be: state only, or v2.1 (LeRobot reads depth from 0.6 on, v3.0 only)
    for extra in (["--images", "none"], ["--lerobot-version", "2.1"]):
        r = tool("convert", src, "--out", tmp_path / "no", "--to", "lerobot", "--depth", *extra, check=False)
        assert r.returncode == 2 and "--depth" in r.stderr and not (tmp_path / "no").exists(), r.stderr
