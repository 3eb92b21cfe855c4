"""windows, scene diffs (both conventions), stats and few-shot splits, recomputed with numpy from the
fixture npz files; the same bytes from the npz, Parquet and MCAP sources."""

import json
import re
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import yaml

import calvin_numpy as cn

D = cn.FIXTURES / "mini_D"
W, S = 32, 32  # small unlabeled windows: the fixture's 40-frame episode is shorter than 2W, 80 is not a multiple


def episode_table(folder, a, b, scene, forward=False):
    """RO, SO (colour), actions, rel_actions, raw diff, scaled diff of one episode, with numpy."""
    rows = [cn.frame(folder, f) for f in range(a, b + 1)]
    ro = np.stack([r["robot_obs"] for r in rows])
    so = np.stack([cn.so(r["scene_obs"], scene) for r in rows])
    act = np.stack([r["actions"] for r in rows])
    rel = np.stack([r["rel_actions"] for r in rows])
    if forward:  # so_{t+1} - so_t, 0 at the last frame
        d = np.zeros_like(so)
        d[:-1] = so[1:] - so[:-1]
        d[:, cn.ANGLES] = cn.wrap(d[:, cn.ANGLES])
        s = np.clip(d, -0.02, 0.02) / 0.02
        s[:, cn.ANGLES] = np.clip(d[:, cn.ANGLES], -0.05, 0.05) / 0.05
        s[:, cn.BINARY] = d[:, cn.BINARY]
    else:
        d, s = cn.scene_diff(so)
    return dict(ro=ro, so=so, act=act, rel=rel, diff=d, sdiff=s)


def thesis36(t):
    return np.concatenate([t["ro"][:, :6], t["rel"][:, :6], t["sdiff"]], 1)


def expected_windows(root, split, T=64, keep_tail=True, feat=thesis36, forward=False):
    folder = cn.splits(root)[split]
    eps, scenes = cn.episodes(folder)
    lang = cn.load_obj(folder / "lang_annotations" / "auto_lang_ann.npy")
    names = cn.tasks()
    anns = []
    for i, ((s, e), task) in enumerate(zip(lang["info"]["indx"], lang["language"]["task"])):
        k = next(k for k, (a, b) in enumerate(eps) if a <= s and e - 1 <= b)
        anns.append((k, i, int(s), int(e), names.index(task)))
    anns.sort()
    lab, labels, pads, unl, unl_pads = [], [], [], [], []
    for k, ((a, b), sc) in enumerate(zip(eps, scenes)):
        x = feat(episode_table(folder, a, b, sc, forward))
        for (ek, i, s, e, tid) in anns:
            if ek == k:
                fr = np.clip(np.arange(e - T, e), a, None) - a  # repeat the episode's first frame
                lab.append(x[fr]); labels.append(tid); pads.append(max(0, a - (e - T)))
        n = b - a + 1
        starts = list(range(0, n - W + 1, S)) if n >= W else []
        covered = starts[-1] + W if starts else 0
        if keep_tail and covered < n:
            starts.append(len(starts) * S)
        for st in starts:
            fr = np.minimum(np.arange(st, st + W), n - 1)  # repeat the episode's last frame
            unl.append(x[fr]); unl_pads.append(max(0, st + W - n))
    F = feat(episode_table(folder, eps[0][0], eps[0][0], scenes[0])).shape[1]
    as_arr = lambda v, L: np.array(v, dtype=np.float32).reshape(len(v), L, F)
    return as_arr(lab, T), np.array(labels, np.int64), pads, as_arr(unl, W), unl_pads


@pytest.fixture(scope="module")
def windows_out(tool, tmp_path_factory):
    out = tmp_path_factory.mktemp("windows")
    tool("windows", D, "--out", out, "--unlabeled-len", W, "--stride", S, "--keep-tail", "--quiet")
    return out


def test_windows_equal_numpy(windows_out):
    meta = json.loads((windows_out / "windows" / "features.json").read_text())
    names = [f["name"] for f in meta["features"]]
    assert len(names) == 36 and names[:6] == ["tcp_pos_x", "tcp_pos_y", "tcp_pos_z", "tcp_euler_x", "tcp_euler_y", "tcp_euler_z"]
    assert names[6] == "rel_action_pos_x" and names[12] == "sdiff_sliding_door" and meta["scene_diff"] == "backward"
    for split in ("training", "validation"):
        d = windows_out / "windows" / split
        lab, labels, pads, unl, unl_pads = expected_windows(D, split)
        got = np.load(d / "labeled.npy", mmap_mode="r")
        assert got.dtype == np.float32 and got.flags["C_CONTIGUOUS"] and got.shape == lab.shape
        assert np.array_equal(got, lab)  # float64 values rounded to float32 once, as numpy does
        assert np.array_equal(np.load(d / "labeled_labels.npy"), labels)
        assert np.array_equal(np.load(d / "unlabeled.npy"), unl)
        idx = pl.read_parquet(d / "labeled_index.parquet")
        assert idx["pad_frames"].to_list() == pads and idx["padded"].to_list() == [p > 0 for p in pads]
        assert idx["task_id"].to_list() == labels.tolist()
        uidx = pl.read_parquet(d / "unlabeled_index.parquet")
        assert uidx["pad_frames"].to_list() == unl_pads
    # the branches the fixture must exercise
    tidx = pl.read_parquet(windows_out / "windows" / "training" / "labeled_index.parquet")
    assert tidx.filter(pl.col("padded")).height >= 2                       # labeled windows padded at an episode start
    uidx = pl.read_parquet(windows_out / "windows" / "training" / "unlabeled_index.parquet")
    assert uidx.filter(pl.col("episode") == 1).height == 2                  # 40-frame episode: one full window + padded tail
    assert uidx["first_frame"].min() == 70 and 190 not in uidx["first_frame"].to_list()  # never across the gap 190-259


def test_yaw_crossing_pi_is_wrapped_in_both_conventions(tool, tmp_path):
    for forward in (False, True):
        out = tmp_path / ("f" if forward else "b")
        args = ["--scene-diff", "forward"] if forward else []
        tool("windows", D, "--out", out, "--splits", "training", "--features", "scene_diff_raw,scene_diff",
             "--unlabeled-len", W, "--stride", S, "--quiet", *args)
        meta = json.loads((out / "windows" / "features.json").read_text())
        prefix = ("fdiff_", "fsdiff_") if forward else ("diff_", "sdiff_")
        assert meta["features"][0]["name"] == prefix[0] + "sliding_door" and meta["features"][24]["name"] == prefix[1] + "sliding_door"
        feat = lambda t: np.concatenate([t["diff"], t["sdiff"]], 1)
        lab, _, _, unl, _ = expected_windows(D, "training", keep_tail=False, feat=feat, forward=forward)
        got = np.load(out / "windows" / "training" / "unlabeled.npy")
        assert np.array_equal(got, unl) and np.array_equal(np.load(out / "windows" / "training" / "labeled.npy"), lab)
        yaw = meta["features"][11]["name"]
        assert yaw.endswith("red_block_euler_z")
        # raw yaw jumps by ~2 pi in episode [260, 339]; the wrapped diff stays small
        raw = episode_table(D / "training", 260, 339, "D")["so"][:, 11]
        assert np.abs(np.diff(raw)).max() > 6
        assert np.abs(got[..., 11]).max() < 0.1


def test_same_bytes_from_npz_parquet_and_mcap(tool, converted, windows_out, tmp_path):
    out = converted("mini_D")  # convert OUT with parquet/ and mcap/
    for name, src in [("parquet", out), ("mcap", out / "mcap")]:
        o = tmp_path / name
        tool("windows", src, "--out", o, "--unlabeled-len", W, "--stride", S, "--keep-tail", "--quiet")
        for f in sorted((windows_out / "windows").rglob("*.npy")):
            rel = f.relative_to(windows_out)
            assert (o / rel).read_bytes() == f.read_bytes(), (name, rel)


def test_stats_equal_numpy(tool, tmp_path):
    tool("stats", D, "--out", tmp_path, "--calvin-yaml", "--quiet")
    st = json.loads((tmp_path / "stats.json").read_text())
    assert st["split"] == "training"
    folder = D / "training"
    eps, scenes = cn.episodes(folder)
    tabs = [episode_table(folder, a, b, sc) for (a, b), sc in zip(eps, scenes)]
    cat = {k: np.concatenate([t[k] for t in tabs]) for k in tabs[0]}
    f = json.load(open(cn.FIXTURES.parent / "schemas" / "fields.json"))
    groups = [("ro", "ro"), ("so", "so"), ("act", "action"), ("rel", "rel_action"), ("diff", "scene_diff_raw"), ("sdiff", "scene_diff")]
    assert len(st["columns"]) == 101
    for key, group in groups:
        for j, field in enumerate(f[group]):
            x = cat[key][:, j]
            c = st["columns"][field["name"]]
            assert c["count"] == len(x) == 200
            assert c["min"] == x.min() and c["max"] == x.max()
            assert c["mean"] == pytest.approx(np.mean(x), rel=1e-13, abs=1e-300)
            assert c["std"] == pytest.approx(np.std(x), rel=1e-10, abs=1e-15)
            for q in (1, 10, 50, 90, 99):
                assert c[f"q{q:02d}"] == np.quantile(x, q / 100), (field["name"], q)
    # CALVIN's statistics.yaml: raw vectors, the structure CALVIN's loaders read
    from omegaconf import OmegaConf
    y = OmegaConf.to_container(OmegaConf.load(tmp_path / "statistics.yaml"))
    raw_scene = np.stack([cn.frame(folder, fr)["scene_obs"] for a, b in eps for fr in range(a, b + 1)])
    assert y["robot_obs"][0]["_target_"].endswith("utils.transforms.NormalizeVector")
    assert np.allclose(y["robot_obs"][0]["mean"], cat["ro"].mean(0), rtol=1e-13)
    assert np.allclose(y["scene_obs"][0]["std"], raw_scene.std(0), rtol=1e-10, atol=1e-15)
    assert y["act_min_bound"] == cat["act"].min(0).tolist() and y["act_max_bound"] == cat["act"].max(0).tolist()


def test_normalized_windows(tool, tmp_path, windows_out):
    tool("stats", D, "--out", tmp_path, "--quiet")
    tool("windows", D, "--out", tmp_path, "--unlabeled-len", W, "--stride", S, "--keep-tail", "--quiet",
         "--normalize", tmp_path / "stats.json")
    meta = json.loads((tmp_path / "windows" / "features.json").read_text())
    st = json.loads((tmp_path / "stats.json").read_text())["columns"]
    names = [f["name"] for f in meta["features"]]
    mean = np.array([st[n]["mean"] for n in names])
    std = np.array([st[n]["std"] or 1.0 for n in names])
    assert meta["normalized"]["mean"] == mean.tolist()
    raw = np.load(windows_out / "windows" / "training" / "labeled.npy").astype(np.float64)
    got = np.load(tmp_path / "windows" / "training" / "labeled.npy")
    assert np.allclose(got, (raw - mean) / std, rtol=1e-5, atol=1e-5)  # float32 asked for


M = (1 << 64) - 1


def splitmix(state):
    while True:
        state = (state + 0x9E3779B97F4A7C15) & M
        z = state
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & M
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & M
        yield z ^ (z >> 31)


def permutation(ids, seed, task):
    """The documented draw (docs/windows.md), reimplemented independently."""
    g = splitmix((seed * 0x9E3779B97F4A7C15 + task + 1) & M)
    v = list(ids)
    for i in range(len(v) - 1, 0, -1):
        n = i + 1
        limit = M - ((M % n) + 1) % n
        x = next(g)
        while x > limit:
            x = next(g)
        j = x % n
        v[i], v[j] = v[j], v[i]
    return v


def test_fewshot_splits(tool, tmp_path, windows_out):
    p = tool("split", D, "--out", tmp_path, "--n", 1, "--n", 2, "--n", 4, "--seed", 0, "--seed", 1, check=False)
    assert p.returncode == 2 and "open_drawer" not in re.search(r"N=1: (.*?);", p.stderr).group(1)  # names the short tasks
    tool("split", D, "--out", tmp_path, "--n", 1, "--n", 2, "--n", 4, "--seed", 0, "--seed", 1, "--allow-short")
    idx = pl.read_parquet(windows_out / "windows" / "training" / "labeled_index.parquet")
    by_task = {}
    for w, t in zip(idx["window"].to_list(), idx["task_id"].to_list()):
        by_task.setdefault(t, []).append(w)
    assert len(by_task[14]) == 6 and len(by_task[9]) == 4  # open_drawer, push_blue_block_left
    sets = {}
    for seed in (0, 1):
        for n in (1, 2, 4):
            doc = json.loads((tmp_path / "splits" / f"fewshot_n{n}_seed{seed}.json").read_text())
            want = [w for t in sorted(by_task) for w in permutation(by_task[t], seed, t)[:n]]
            assert doc["window_ids"] == want, (n, seed)
            twin = pl.read_parquet(tmp_path / "splits" / f"fewshot_n{n}_seed{seed}.parquet")
            assert twin["window_id"].to_list() == want
            assert all(idx["task_id"][r["window_id"]] == r["task_id"] for r in doc["windows"])
            sets[(seed, n)] = set(want)
        assert sets[(seed, 1)] <= sets[(seed, 2)] <= sets[(seed, 4)]
    assert sets[(0, 4)] != sets[(1, 4)] or sets[(0, 2)] != sets[(1, 2)]
    ev = json.loads((tmp_path / "splits" / "eval.json").read_text())
    vidx = pl.read_parquet(windows_out / "windows" / "validation" / "labeled_index.parquet")
    assert ev["window_ids"] == vidx["window"].to_list() and len(ev["window_ids"]) == 3


def test_pytorch_dataset_from_the_docs_runs_with_numpy(tool, tmp_path, windows_out):
    tool("split", D, "--out", windows_out, "--n", 2, "--allow-short")
    text = (cn.FIXTURES.parent / "docs" / "windows.md").read_text()
    code = re.search(r"## Reading windows in PyTorch.*?```python\n(.*?)```", text, re.S).group(1)
    ns = {}
    exec(compile(code, "docs/windows.md", "exec"), ns)
    ds = ns["CalvinWindows"](windows_out)
    x, y = ds[0]
    assert x.shape == (64, 36) and x.dtype == np.float32 and y == np.load(windows_out / "windows" / "training" / "labeled_labels.npy")[0]
    few = ns["CalvinWindows"].few_shot(windows_out, n=2, seed=0)
    assert len(few) == 2 + 2 + 1 + 1 + 1  # two for open_drawer and push_blue_block_left, one for three others
    assert ns["CalvinWindows"](windows_out, kind="unlabeled")[0][1] == -1


def test_an_episode_shorter_than_w_gives_no_window_or_one_padded(tool, tmp_path):
    for keep in (False, True):
        out = tmp_path / str(keep)
        tool("windows", D, "--out", out, "--splits", "training", "--unlabeled-len", 64, "--stride", 64, "--quiet",
             *(["--keep-tail"] if keep else []))
        idx = pl.read_parquet(out / "windows" / "training" / "unlabeled_index.parquet")
        short = idx.filter(pl.col("episode") == 1)  # frames 150-189: 40 < 64
        if keep:
            assert short.rows(named=True) == [{**short.row(0, named=True), "first_frame": 150, "last_frame": 189, "pad_frames": 24, "padded": True}]
        else:
            assert short.height == 0
        x = np.load(out / "windows" / "training" / "unlabeled.npy")
        assert x.shape == (len(idx), 64, 36)
        if keep:
            row = x[short["window"][0]]
            assert (row[40:] == row[39]).all()  # padded by repeating the episode's last frame


def test_sharded_stats_merge_bit_for_bit(tool, tmp_path):
    tool("stats", D, "--out", tmp_path / "all", "--quiet")
    for i in range(2):
        tool("stats", D, "--num-shards", 2, "--shard-index", i, "--out", tmp_path / "s", "--quiet")
    a = json.loads((tmp_path / "s" / "shard-0000-of-0002" / "stats.json").read_text())
    assert a["frames"] == 100 and a["columns"]["tcp_pos_x"]["count"] == 100  # half of 200 frames
    tool("merge", tmp_path / "s", "--out", tmp_path / "m")
    assert (tmp_path / "m" / "stats.json").read_bytes() == (tmp_path / "all" / "stats.json").read_bytes()
    merged = json.loads((tmp_path / "m" / "stats.json").read_text())
    assert merged["frames"] == 200 and merged["columns"]["tcp_pos_x"]["q50"] is not None


def test_convert_forward_scene_diff_columns(tool, tmp_path):
    tool("convert", D, "--to", "parquet", "--scene-diff", "forward", "--out", tmp_path, "--quiet")
    t = pl.read_parquet(tmp_path / "parquet" / "frames" / "split=training" / "*.parquet")
    assert "diff_drawer" not in t.columns and json.loads((tmp_path / "manifest.json").read_text())["scene_diff"] == "forward"
    f = json.load(open(cn.FIXTURES.parent / "schemas" / "fields.json"))
    names = [x["name"] for x in f["so"]]
    folder = D / "training"
    eps, scenes = cn.episodes(folder)
    ref = [episode_table(folder, a, b, sc, forward=True) for (a, b), sc in zip(eps, scenes)]
    got_d = t.select([f"fdiff_{n}" for n in names]).to_numpy()
    got_s = t.select([f"fsdiff_{n}" for n in names]).to_numpy()
    assert got_d.tobytes() == np.concatenate([r["diff"] for r in ref]).tobytes()
    assert got_s.tobytes() == np.concatenate([r["sdiff"] for r in ref]).tobytes()
    last_rows = np.cumsum([b - a + 1 for a, b in eps]) - 1
    assert (got_d[last_rows] == 0).all()  # 0 at each episode's last frame
