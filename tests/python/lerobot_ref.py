"""What a LeRobot export of a CALVIN split must hold, read with numpy alone (docs/lerobot.md), and
the checks that both the light test (pyarrow, pandas, datasets) and LeRobot's own loader share."""

import json
import subprocess
from pathlib import Path

import numpy as np

import calvin_numpy as cn

PLAY = "play"
CAMERAS = [("observation.images.static", "rgb_static"), ("observation.images.gripper", "rgb_gripper")]
STATS = ["min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"]
# The default encoding (AV1, crf 30, yuv420p) against the npz pixels: the bound we state in
# docs/lerobot.md (measured on the simulator sample: mean |error| ~3, PSNR 31-34 dB).
LOSSY_MEAN_ABS = 8.0
LOSSY_PSNR_DB = 28.0


def annotations(folder, lang="lang_annotations"):
    """[(start, end, task, instruction)] in file order; [start, end) as docs/conventions.md reads indx."""
    p = Path(folder) / lang / "auto_lang_ann.npy"
    if not p.exists():
        return []
    a = cn.load_obj(p)
    return [(int(s), int(e), a["language"]["task"][i], a["language"]["ann"][i])
            for i, (s, e) in enumerate(a["info"]["indx"])]


def expected_episodes(folder, layout, task_text="instruction"):
    """[(recording, first, last, scene, [task text of each frame], annotation index or None)]."""
    eps, scenes = cn.episodes(folder)
    anns = annotations(folder)
    text = (lambda a: a[3]) if task_text == "instruction" else (lambda a: a[2])
    out = []
    if layout == "annotations":
        for i, a in enumerate(anns):
            rec = next(k for k, (s, e) in enumerate(eps) if s <= a[0] <= e)
            out.append((rec, a[0], a[1] - 1, scenes[rec], [text(a)] * (a[1] - a[0]), i))
        return out
    for k, (s, e) in enumerate(eps):
        tasks = []
        for f in range(s, e + 1):
            # the latest-starting annotation covering the frame (equal starts: the later one in the file)
            cover = [(a[0], i) for i, a in enumerate(anns) if a[0] <= f < a[1]]
            tasks.append(text(anns[max(cover)[1]]) if cover else PLAY)
        out.append((k, s, e, scenes[k], tasks, None))
    return out


def expected_frames(folder, episodes, action="relative"):
    """Per row of the dataset: state, environment state, action as float32, the frame id."""
    st, env, act, ids = [], [], [], []
    for rec, first, last, scene, _, _ in episodes:
        for f in range(first, last + 1):
            z = cn.frame(folder, f)
            st.append(z["robot_obs"])
            env.append(cn.so(z["scene_obs"], scene))
            act.append(z["rel_actions"] if action == "relative" else z["actions"])
            ids.append(f)
    f32 = lambda v: np.asarray(v, dtype=np.float64).astype(np.float32)
    return f32(st), f32(env), f32(act), np.array(ids)


def first_appearance(texts):
    out = []
    for t in texts:
        if t not in out:
            out.append(t)
    return out


def check_vector_stats(st, x, exact_mean=False):
    """stats.json entry `st` against numpy over `x` (rows x dims), float64 of the stored values."""
    x = np.asarray(x, dtype=np.float64).reshape(len(x), -1)
    assert st["count"] == [len(x)]
    assert st["min"] == x.min(0).tolist() and st["max"] == x.max(0).tolist()
    for q in (1, 10, 50, 90, 99):
        assert st[f"q{q:02d}"] == np.quantile(x, q / 100, axis=0).tolist(), q
    np.testing.assert_allclose(st["mean"], x.mean(0), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(st["std"], x.std(0), rtol=1e-9, atol=1e-12)


def check_image_stats(st, pixels):
    """Per channel of N x H x W x 3 uint8 pixels, on value / 255, shape [3, 1, 1] (as LeRobot)."""
    v = pixels.reshape(-1, 3).astype(np.float64) / 255.0
    assert st["count"] == [len(pixels)]
    arr = {k: np.asarray(st[k]) for k in STATS if k != "count"}
    assert all(a.shape == (3, 1, 1) for a in arr.values())
    assert arr["min"].ravel().tolist() == v.min(0).tolist()
    assert arr["max"].ravel().tolist() == v.max(0).tolist()
    for q in (1, 10, 50, 90, 99):
        assert arr[f"q{q:02d}"].ravel().tolist() == np.quantile(v, q / 100, axis=0).tolist(), q
    # numpy's float64 mean of ~10^7 values is itself ~1e-10 off; the integer sums are exact
    ints = pixels.reshape(-1, 3).astype(np.int64)
    n, s, s2 = len(ints), ints.sum(0), (ints * ints).sum(0)
    np.testing.assert_allclose(arr["mean"].ravel(), s / n / 255.0, rtol=1e-15)
    exact_std = np.sqrt([float(n * int(b) - int(a) * int(a)) / (n * n) for a, b in zip(s, s2)]) / 255.0
    np.testing.assert_allclose(arr["std"].ravel(), exact_std, rtol=1e-12)
    np.testing.assert_allclose(arr["mean"].ravel(), v.mean(0), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(arr["std"].ravel(), v.std(0), rtol=1e-8, atol=1e-9)


def npz_pixels(folder, key, frames):
    return np.stack([np.load(Path(folder) / f"episode_{f:07d}.npz")[key] for f in frames])


def decode(mp4):
    """Every frame of an mp4 as rgb24, by Debian's ffmpeg (libdav1d for AV1)."""
    probe = subprocess.run(["ffprobe", "-v", "error", "-select_streams", "v:0", "-show_entries",
                            "stream=width,height", "-of", "csv=p=0", str(mp4)],
                           capture_output=True, text=True, check=True).stdout.strip()
    w, h = map(int, probe.split(","))
    raw = subprocess.run(["ffmpeg", "-v", "error", "-i", str(mp4), "-f", "rawvideo", "-pix_fmt", "rgb24", "-"],
                         capture_output=True, check=True).stdout
    return np.frombuffer(raw, np.uint8).reshape(-1, h, w, 3)


def compare_pixels(got, want, lossless):
    """Decoded frames against the npz pixels: equal when lossless, else within the stated bound."""
    assert got.shape == want.shape, (got.shape, want.shape)
    if lossless:
        assert np.array_equal(got, want)
        return 0.0
    d = np.abs(got.astype(np.int16) - want.astype(np.int16)).astype(np.float64)
    per_frame = d.reshape(len(d), -1).mean(1)
    assert per_frame.max() <= LOSSY_MEAN_ABS, per_frame.max()
    psnr = 10 * np.log10(255.0 ** 2 / max((d ** 2).mean(), 1e-12))
    assert psnr >= LOSSY_PSNR_DB, psnr
    return psnr


def info(root):
    return json.loads((Path(root) / "meta" / "info.json").read_text())


def stats(root):
    return json.loads((Path(root) / "meta" / "stats.json").read_text())
