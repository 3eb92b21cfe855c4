"""LeRobot's own loader on calvin-tool's export, offline (HF_HUB_OFFLINE=1): `LeRobotDataset(repo_id,
root=...)` over numpy-written CALVIN data, both layouts, with and without videos. Every state and
action value against numpy's float32 cast of the npz, the task text of every frame, delta_timestamps
neighbours and their padding, decoded video frames against the npz pixels (exact with a lossless
codec, within the stated bound with LeRobot's default AV1).

Needs lerobot (and torch): run it through tests/lerobot/run.sh, which makes its own venv. Usage:
    python tests/lerobot/check_lerobot.py CALVIN_TOOL [SIM_SAMPLE] [--smallest]
--smallest (what CI runs, tests/run.sh): mini_D's training recordings, state only and with lossless
videos, every item and delta_timestamps: LeRobot's own loader on our export in ~10 s.
"""

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ["HF_HUB_OFFLINE"] = "1"
os.environ["HF_DATASETS_OFFLINE"] = "1"

REPO = Path(__file__).resolve().parents[1].parent
sys.path.insert(0, str(REPO / "tests" / "python"))

import numpy as np  # noqa: E402
import lerobot  # noqa: E402
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

import lerobot_ref as ref  # noqa: E402

LOSSLESS = ["--video-codec", "libx264rgb", "--video-crf", "0", "--video-pix-fmt", "rgb24"]
# lerobot 0.3.x reads the v2.1 layout, 0.4 and later v3.0: every export here is made for the one installed.
RELEASE = tuple(int(x) for x in lerobot.__version__.split(".")[:2])
VERSION = "2.1" if RELEASE < (0, 4) else "3.0"
# Depth maps (12-bit log codes, depth_unit) are read from lerobot 0.6 on.
DEPTH = RELEASE >= (0, 6)
DELTAS = [-2, -1, 0, 1, 3]


def check(root, folder, layout, videos, action="relative", depth=False):
    exp = ref.expected_episodes(folder, layout)
    st, env, act, ids = ref.expected_frames(folder, exp, action)
    texts = [t for e in exp for t in e[4]]
    ep_rows = []
    for k, e in enumerate(exp):
        ep_rows += [k] * (e[2] - e[1] + 1)
    starts = np.concatenate([[0], np.cumsum([e[2] - e[1] + 1 for e in exp])])
    t0 = time.time()
    ds = LeRobotDataset("calvin/" + Path(folder).name, root=root)
    assert len(ds) == len(ids) and ds.num_episodes == len(exp) and ds.fps == 30
    stored = ds.hf_dataset.with_format("numpy")[:]
    assert np.array_equal(stored["observation.state"], st)
    assert np.array_equal(stored["observation.environment_state"], env)
    assert np.array_equal(stored["action"], act)
    assert np.array_equal(stored["calvin_frame"], ids)
    depth_keys = ["observation.images.depth_static", "observation.images.depth_gripper"] if depth else []
    assert ds.meta.video_keys == ([] if videos is None else [c for c, _ in ref.CAMERAS] + depth_keys)
    # the RGB cameras here; depth is checked by check_depth
    video_keys = [k for k in ds.meta.video_keys if k not in depth_keys]
    pixels = {k: ref.npz_pixels(folder, npz, ids) for k, npz in ref.CAMERAS} if videos else {}
    # every item through __getitem__: task text, values; videos decoded by LeRobot's backend
    worst = {}
    for i in range(len(ds)):
        it = ds[i]
        assert it["task"] == texts[i], (i, it["task"], texts[i])
        assert np.array_equal(it["observation.state"].numpy(), st[i])
        assert np.array_equal(it["action"].numpy(), act[i])
        assert int(it["index"]) == i and int(it["episode_index"]) == ep_rows[i]
        for k in video_keys:
            got = np.round(it[k].numpy().transpose(1, 2, 0) * 255).astype(np.uint8)
            d = np.abs(got.astype(np.int16) - pixels[k][i].astype(np.int16))
            worst[k] = max(worst.get(k, 0.0), float(d.mean()))
            if videos == "lossless":
                assert d.max() == 0, (k, i)
            else:
                assert d.mean() <= ref.LOSSY_MEAN_ABS, (k, i, d.mean())
    # delta_timestamps: neighbours inside the episode, clamped and flagged as padding outside it
    fps = 30
    dt = {"action": [d / fps for d in DELTAS], "observation.state": [d / fps for d in DELTAS]}
    for k in video_keys:
        dt[k] = [-1 / fps, 0.0]
    dq = LeRobotDataset("calvin/" + Path(folder).name, root=root, delta_timestamps=dt)
    for i in list(range(0, len(ds), max(1, len(ds) // 97))) + [len(ds) - 1]:
        it = dq[i]
        e = ep_rows[i]
        lo, hi = starts[e], starts[e + 1]
        want = [min(max(i + d, lo), hi - 1) for d in DELTAS]
        pad = [not (lo <= i + d < hi) for d in DELTAS]
        assert np.array_equal(it["action"].numpy(), act[want]), i
        assert np.array_equal(it["observation.state"].numpy(), st[want]), i
        assert it["action_is_pad"].tolist() == pad, i
        for k in video_keys:
            prev = [min(max(i - 1, lo), hi - 1), i]
            got = np.round(it[k].numpy().transpose(0, 2, 3, 1) * 255).astype(np.uint8)
            d = np.abs(got.astype(np.int16) - pixels[k][prev].astype(np.int16))
            assert d.max() == 0 if videos == "lossless" else d.mean() <= ref.LOSSY_MEAN_ABS, (k, i)
            assert it[f"{k}_is_pad"].tolist() == [i - 1 < lo, False]
    s = ds.meta.stats
    assert s["observation.state"]["min"].tolist() == st.astype(np.float64).min(0).tolist()
    if videos:
        assert s["observation.images.static"]["mean"].shape == (3, 1, 1)
    tag = {None: "state only", "lossless": "videos libx264rgb crf 0", "lossy": "videos AV1 (default)"}[videos]
    extra = "".join(f", {k.split('.')[-1]} mean |err| max {v:.2f}" for k, v in worst.items())
    print(f"  ok {Path(folder).parent.name}/{Path(folder).name} {layout:11s} {tag:24s}: {len(ds)} frames, "
          f"{ds.num_episodes} episodes, {len(ds.meta.tasks)} tasks, every item + delta_timestamps "
          f"({time.time() - t0:.1f} s{extra})")


def main():
    smallest = "--smallest" in sys.argv
    argv = [a for a in sys.argv if a != "--smallest"]
    tool = argv[1]
    sim = Path(argv[2]) if len(argv) > 2 else None
    try:
        from lerobot.datasets.video_utils import get_safe_default_codec as backend
    except ImportError:  # lerobot 0.6 moved it
        from lerobot.utils.import_utils import get_safe_default_video_backend as backend
    print(f"lerobot {lerobot.__version__}, codebase v{VERSION}, video backend {backend()}")
    cases = [(REPO / "fixtures" / "mini_D", s) for s in ("training", "validation")]
    if sim and sim.is_dir():
        cases.append((sim, "training"))
    if smallest:
        with tempfile.TemporaryDirectory() as tmp:
            src = REPO / "fixtures" / "mini_D"
            for videos, flags in ((None, ["--images", "none"]), ("lossless", LOSSLESS)):
                out = Path(tmp) / f"smallest-{videos}"
                subprocess.run([tool, "convert", src, "--out", out, "--to", "lerobot", "--splits", "training",
                                "--lerobot-episodes", "recordings", "--lerobot-version", VERSION, "--quiet", *flags],
                               check=True)
                check(out / "lerobot" / "training", src / "training", "recordings", videos)
        print("LeRobot's loader read the smallest exports")
        return
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for n, (src, split) in enumerate(cases):
            for layout in ("annotations", "recordings"):
                for videos, flags in ((None, ["--images", "none"]), ("lossless", LOSSLESS), ("lossy", [])):
                    if videos == "lossy" and src.name != "calvin_sim_sample" and split != "training":
                        continue
                    out = tmp / f"{n}-{layout}-{videos}"
                    subprocess.run([tool, "convert", src, "--out", out, "--to", "lerobot", "--splits", split,
                                    "--lerobot-episodes", layout, "--lerobot-version", VERSION, "--quiet", *flags],
                                   check=True)
                    check(out / "lerobot" / split, src / split, layout, videos)
        # files rolled small, two per chunk folder: LeRobot finds every episode's file and offset
        out = tmp / "rolled"
        subprocess.run([tool, "convert", cases[0][0], "--out", out, "--to", "lerobot", "--quiet", *LOSSLESS,
                        "--lerobot-data-file-mb", "0.02", "--lerobot-video-file-mb", "0.3",
                        "--lerobot-segment-frames", "64", "--lerobot-chunk-size", "2",
                        "--lerobot-version", VERSION], check=True)
        root = out / "lerobot" / "training"
        n_data = len(list((root / "data").glob("*/*.parquet")))
        n_vid = len(list((root / "videos").glob("*/*/*.mp4")))
        assert n_data >= 3 and n_vid >= 3, (n_data, n_vid)
        print(f"  rolled: {n_data} data files, {n_vid} video files in chunk folders of 2")
        check(root, cases[0][0] / "training", "annotations", "lossless")
        # a sharded export (3 shards, as a Slurm array makes it) joined by merge
        for layout in ("annotations", "recordings"):
            sh = tmp / f"shards-{layout}"
            for i in range(3):
                subprocess.run([tool, "convert", cases[0][0], "--out", sh, "--to", "lerobot", "--quiet", *LOSSLESS,
                                "--lerobot-segment-frames", "64", "--lerobot-episodes", layout, "--num-shards", "3",
                                "--shard-index", str(i), "--lerobot-version", VERSION], check=True)
            subprocess.run([tool, "merge", sh, "--out", tmp / f"merged-{layout}", "--quiet"], check=True)
            check(tmp / f"merged-{layout}" / "lerobot" / "training", cases[0][0] / "training", layout, "lossless")
        if DEPTH:
            check_depth(tool, tmp)
        elif VERSION == "3.0":
            check_depth_random_access_old(tool, tmp)
    print("LeRobot's loader read every export")


def check_depth(tool, tmp):
    """--depth through LeRobot's reader: every frame's depth (mm, its default output unit) within
    half a 12-bit log code of the npz metres, and the depth stats it rescales to mm."""
    src = REPO / "fixtures" / "mini_D"
    out = tmp / "depth"
    subprocess.run([tool, "convert", src, "--out", out, "--to", "lerobot", "--quiet", *LOSSLESS, "--depth",
                    "--splits", "training", "--lerobot-episodes", "recordings"], check=True)
    root = out / "lerobot" / "training"
    check(root, src / "training", "recordings", "lossless", depth=True)
    exp = ref.expected_episodes(src / "training", "recordings")
    ids = ref.expected_frames(src / "training", exp, "relative")[3]
    # random order first (no B-frames: any frame decodes first), then every frame in order
    first = LeRobotDataset("calvin/depth", root=root)
    order = np.random.default_rng(33).permutation(len(first))[:24]
    early = {int(i): first[int(i)]["observation.images.depth_static"].numpy().copy() for i in order}
    ds = LeRobotDataset("calvin/depth", root=root)
    for i, v in early.items():
        assert np.array_equal(ds[i]["observation.images.depth_static"].numpy(), v), i
    lo, hi = np.log(0.01 + 3.5), np.log(10.0 + 3.5)
    step = np.exp(hi) - np.exp(hi - (hi - lo) / 4095)  # the largest code step, at 10 m
    worst = {}
    for key, npz_key in (("observation.images.depth_static", "depth_static"),
                         ("observation.images.depth_gripper", "depth_gripper")):
        for i in range(len(ds)):
            got = ds[i][key].numpy()[0].astype(np.float64)
            want = np.load(src / "training" / f"episode_{ids[i]:07d}.npz")[npz_key].astype(np.float64) * 1000
            # half a code at that depth ((d + shift) x half the log step), plus the reader's
            # rounding to whole millimetres (its default output)
            bound = (want / 1000 + 3.5) * ((hi - lo) / 4095 / 2) * 1000 + 0.5 + 1e-6
            assert (np.abs(got - want) <= bound).all(), (key, i, np.abs(got - want).max())
            worst[key] = max(worst.get(key, 0.0), float(np.abs(got - want).max()))
        st = ds.meta.stats[key]
        want_min = min(float(np.load(src / "training" / f"episode_{f:07d}.npz")[npz_key].min()) for f in ids)
        assert abs(float(st["min"].ravel()[0]) - want_min * 1000) < 1e-6, (st["min"], want_min)
    print(f"  ok depth (lerobot {lerobot.__version__}): {len(ds)} frames, max |err| "
          + ", ".join(f"{k.split('.')[-1]} {v:.3f} mm" for k, v in worst.items())
          + f" (bound: half a code, at most {step / 2 * 1000:.2f} mm at 10 m, + 0.5 mm of rounding)")


def check_depth_random_access_old(tool, tmp):
    """A --depth export in a LeRobot without depth support (0.4.x): any frame loads first, in any
    order (the HEVC depth videos have no B-frames; with them ds[5] as the first access raised
    FrameTimestampError), and depth comes back as docs/lerobot.md says: a [3, H, W] image in
    [0, 1], not metres."""
    src = REPO / "fixtures" / "mini_D"
    out = tmp / "depth-old"
    subprocess.run([tool, "convert", src, "--out", out, "--to", "lerobot", "--quiet", *LOSSLESS, "--depth",
                    "--splits", "training", "--lerobot-episodes", "recordings"], check=True)
    root = out / "lerobot" / "training"
    ds = LeRobotDataset("calvin/depth", root=root)
    order = [5] + [int(i) for i in np.random.default_rng(33).permutation(len(ds))[:24]]
    for i in order:
        for key, size in (("observation.images.depth_static", 200), ("observation.images.depth_gripper", 84)):
            v = ds[i][key]
            assert tuple(v.shape) == (3, size, size), (key, tuple(v.shape))
            assert 0.0 <= float(v.min()) and float(v.max()) <= 1.0, (key, float(v.min()), float(v.max()))
    print(f"  ok depth (lerobot {lerobot.__version__}, no depth support): {len(order)} frames in random order "
          "first, each a [3, H, W] image in [0, 1]")


if __name__ == "__main__":
    main()
