"""calvin_tool.data against numpy's and pyarrow's own reading of calvin-tool's files."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from calvin_tool.data import EPS, FewShot, Frames, OutputError, Windows
from conftest import run_tool


def splits_of(out):
    return list(json.loads((out / "windows" / "features.json").read_text())["counts"])


def annotations(data, split):
    """auto_lang_ann.npy as numpy unpickles it: annotation index -> task name."""
    lang = np.load(data / split / "lang_annotations" / "auto_lang_ann.npy", allow_pickle=True).item()
    return lang["language"]["task"]


def test_windows_items_equal_numpy_bit_for_bit(any_out):
    name, data, out = any_out
    doc = json.loads((out / "windows" / "features.json").read_text())
    tasks = doc["tasks"]
    for split in splits_of(out):
        base = out / "windows" / split
        for kind in ("labeled", "unlabeled"):
            ds = Windows(out, split, kind)
            ref = np.load(base / f"{kind}.npy")
            assert len(ds) == len(ref) and ds.features == [f["name"] for f in doc["features"]]
            table = pq.read_table(base / f"{kind}_index.parquet").to_pylist()
            ann_tasks = annotations(data, split) if kind == "labeled" else None
            for i in range(len(ds)):
                x, y, row = ds[i]
                assert x.dtype == np.float32 and x.tobytes() == ref[i].tobytes()
                t = table[i]
                for k in ("window", "episode", "scene", "first_frame", "last_frame", "padded", "pad_frames"):
                    assert row[k] == t[k], (name, split, kind, i, k)
                if kind == "labeled":
                    assert y == np.load(base / "labeled_labels.npy")[i] == t["task_id"]
                    # the label is the task of the annotation, as numpy reads auto_lang_ann.npy
                    assert tasks[y] == row["task"] == ann_tasks[row["annotation"]] == t["task"]
                    assert row["annotation"] == t["annotation"]
                else:
                    assert y == -1 and row["task_id"] == -1 and row["annotation"] == -1 and t["task"] is None


def parquet_frames(out, split):
    t = pq.read_table(out / "parquet" / "frames" / f"split={split}").to_pydict()
    return t


def test_frames_windows_equal_the_parquet_rows(any_out):
    """Every Frames window is the Parquet frames' rows of its recording, cast to float32."""
    name, data, out = any_out
    for split in splits_of(out):
        fr = Frames(out, split)
        t = parquet_frames(out, split)
        key = {(e, f): i for i, (e, f) in enumerate(zip(t["episode"], t["frame"]))}
        cols = np.stack([np.asarray(t[n], np.float64) for n in fr.features], 1)
        assert len(fr) == len(key)
        for length, stride in [(8, 8), (16, 5), (int(fr.episodes[:, 3].min()), 3)]:
            ws = fr.windows(length, stride)
            assert len(ws) > 0
            for i in range(len(ws)):
                x, y, row = ws[i]
                rows = [key[(row["episode"], f)] for f in range(row["first_frame"], row["first_frame"] + length)]
                assert y == -1 and x.shape == (length, len(fr.features))
                assert x.tobytes() == cols[rows].astype(np.float32).tobytes()
                assert row["last_frame"] == row["first_frame"] + length - 1
        # a labeled window drawn from the frames equals the `windows` tensor of the same annotation
        lab, ref = fr.labeled(), Windows(out, split, "labeled")
        assert len(lab) == len(ref)
        for i in range(len(lab)):
            assert lab[i][0].tobytes() == ref[i][0].tobytes() and lab[i][1] == ref[i][1]
            assert lab[i][2]["first_frame"] == ref[i][2]["first_frame"]
            assert lab[i][2]["pad_frames"] == ref[i][2]["pad_frames"]


def test_frame_windows_never_cross_a_recording_and_random_offsets_follow_the_seed(prepared):
    _, out = prepared("mini_D")
    fr = Frames(out, "training")
    ws = fr.windows(16, 16, offset="random", seed=5)
    starts = {}
    for epoch in range(4):
        ws.set_epoch(epoch)
        starts[epoch] = [ws[i][2]["first_frame"] for i in range(len(ws))]
        for i in range(len(ws)):
            r = ws[i][2]
            k = list(fr.episodes[:, 0]).index(r["episode"])
            first, n = fr.episodes[k, 1], fr.episodes[k, 3]
            assert first <= r["first_frame"] and r["last_frame"] <= first + n - 1
            assert (r["first_frame"] - first) % 16 < 16
    assert len({tuple(v) for v in starts.values()}) > 1  # offsets change with the epoch
    again = fr.windows(16, 16, offset="random", seed=5)
    again.set_epoch(2)
    assert [again[i][2]["first_frame"] for i in range(len(again))] == starts[2]
    tail = fr.windows(64, 64, keep_tail=True)
    padded = [tail[i][2] for i in range(len(tail)) if tail[i][2]["pad_frames"]]
    assert padded and all(tail[i][0].shape == (64, 36) for i in range(len(tail)))


@pytest.mark.parametrize("mode", ["mean_std", "q01_q99"])
def test_normalized_values_equal_numpy_on_stats_json(any_out, mode):
    """(x - mean) / (std + 1e-8) and 2 (x - q01) / (q99 - q01 + 1e-8) - 1 with stats.json's float64
    numbers, computed by numpy in float64 and rounded once to float32: tolerance 0 (bit-identical).
    Against the same formula evaluated in float32 throughout: within that computation's own
    rounding, 2^-22 (|x| + |mean|) / (std + 1e-8) plus 2 ulps."""
    name, data, out = any_out
    stats = json.loads((out / "stats.json").read_text())["columns"]
    for split in splits_of(out):
        ds = Windows(out, split, "labeled", normalize=mode)
        raw = np.load(out / "windows" / split / "labeled.npy").astype(np.float64)
        if mode == "mean_std":
            mean = np.array([stats[n]["mean"] for n in ds.features])
            std = np.array([stats[n]["std"] for n in ds.features])
            want = ((raw - mean) / (std + EPS)).astype(np.float32)
            f32 = (raw.astype(np.float32) - mean.astype(np.float32)) / (std.astype(np.float32) + np.float32(EPS))
        else:
            lo = np.array([stats[n]["q01"] for n in ds.features])
            hi = np.array([stats[n]["q99"] for n in ds.features])
            want = (2 * (raw - lo) / (hi - lo + EPS) - 1).astype(np.float32)
            f32 = None
        if not len(ds):
            continue
        got = np.stack([ds[i][0] for i in range(len(ds))])
        assert got.dtype == np.float32 and got.tobytes() == want.tobytes()
        if f32 is not None:
            # float32 throughout rounds x - mean (cancellation): within 2^-22 (|x| + |mean|) / (std + 1e-8)
            # of the exact value, plus the final rounding
            bound = 2.0**-22 * (np.abs(raw) + np.abs(mean)) / (std + EPS) + 2 * np.spacing(np.abs(want))
            assert np.all(np.abs(got.astype(np.float64) - f32) <= bound)
        # a feature constant over the training split normalizes to 0 (std 0 + 1e-8)
        const = [k for k, n in enumerate(ds.features) if stats[n]["std"] == 0]
        if split == "training" and mode == "mean_std" and const:
            assert np.all(got[:, :, const] == 0)
    if name == "motion" and mode == "mean_std":
        assert any(stats[n]["std"] == 0 for n in ds.features)  # its still scene: the case is exercised


def test_feature_selection_by_name_and_group(prepared):
    _, out = prepared("mini_D")
    full = Windows(out)
    tcp = Windows(out, features="tcp")
    assert tcp.features == full.features[:6]
    assert np.array_equal(tcp[3][0], full[3][0][:, :6])
    named = Windows(out, features=["sdiff_drawer", "tcp_pos_z"])
    k = [full.features.index("sdiff_drawer"), full.features.index("tcp_pos_z")]
    assert np.array_equal(named[0][0], full[0][0][:, k])
    assert Windows(out, features="thesis").features == full.features  # the default windows are the thesis set
    with pytest.raises(OutputError, match="rerun `calvin-tool windows` with --features ro"):
        Windows(out, features="RO")


def test_ro_so_rso_groups_from_rso_windows(tmp_path):
    from conftest import FIXTURES
    run_tool("windows", FIXTURES / "mini_D", "--out", tmp_path, "-q", "--features", "rso", "--unlabeled-len", "32",
             "--stride", "32")
    ro, so, rso = (Windows(tmp_path, features=g) for g in ("ro", "SO", "rso"))
    assert (len(ro.features), len(so.features), len(rso.features)) == (15, 24, 39)
    assert np.array_equal(np.concatenate([ro[2][0], so[2][0]], 1), rso[2][0])


def test_fewshot_ids_equal_the_split_json(any_out):
    name, data, out = any_out
    for n in (1, 2, 4):
        doc = json.loads((out / "splits" / f"fewshot_n{n}_seed0.json").read_text())
        shot = FewShot(out, n)
        assert shot.ids.tolist() == doc["window_ids"] and shot.tasks == [w["task"] for w in doc["windows"]]
        ds = shot.windows()
        full = Windows(out, "training", "labeled")
        for j, w in enumerate(doc["windows"]):
            x, y, row = ds[j]
            assert row["window"] == w["window_id"] and y == w["task_id"] and row["task"] == w["task"]
            assert x.tobytes() == full[w["window_id"]][0].tobytes()
        # nested: N=1 inside N=2 inside N=4 for one seed
    one, four = set(FewShot(out, 1).ids), set(FewShot(out, 4).ids)
    assert one <= four


def frame_keys(ds_windows):
    """(episode-independent) frame ids each window reads."""
    out = set()
    for i in range(len(ds_windows)):
        r = ds_windows[i][2]
        out.update(range(r["first_frame"], r["last_frame"] + 1))
    return out


def test_no_evaluation_window_shares_a_frame_with_a_training_window(any_out):
    """Frame ids, and the state rows themselves (a copied frame would repeat its values)."""
    name, data, out = any_out
    if "validation" not in splits_of(out):
        pytest.skip(f"n/a: {name} has no validation split")
    train = set()
    for kind in ("labeled", "unlabeled"):
        train |= frame_keys(Windows(out, "training", kind))
    train |= frame_keys(Frames(out, "training").windows(8, 1))
    evaluation = frame_keys(Windows(out, "validation", "labeled")) | frame_keys(Windows(out, "validation", "unlabeled"))
    assert train and evaluation and not (train & evaluation)
    raw_t = np.load(out / "windows" / "training" / "frames.npy")
    raw_v = np.load(out / "windows" / "validation" / "frames.npy")
    rows_t = {r.tobytes() for r in raw_t[:, :6]}  # the TCP pose: never repeats across splits
    assert not any(r.tobytes() in rows_t for r in raw_v[:, :6])


def test_errors_name_the_file_and_the_fix(prepared, tmp_path):
    import shutil
    _, out = prepared("mini_D")
    bare = tmp_path / "bare"
    shutil.copytree(out / "windows", bare / "windows")
    with pytest.raises(OutputError, match=r"stats\.json: not found; .*calvin-tool stats"):
        Windows(bare, normalize="mean_std")
    # stats of another dataset than the windows
    _, abc = prepared("mini_ABC")
    with pytest.raises(OutputError, match="computed on another dataset"):
        Windows(out, normalize="mean_std", stats=abc / "stats.json")
    with pytest.raises(OutputError, match="no feature or group 'tcp_velocity'"):
        Windows(out, features=["tcp_velocity"])
    with pytest.raises(OutputError, match="window id 999 is beyond its 13 windows"):
        Windows(out, ids=[0, 999])
    # a few-shot split drawn from other windows
    fake = tmp_path / "fake"
    shutil.copytree(out, fake)
    doc = json.loads((fake / "splits" / "fewshot_n1_seed0.json").read_text())
    doc["window_ids"][0] = 40
    (fake / "splits" / "fewshot_n1_seed0.json").write_text(json.dumps(doc))
    with pytest.raises(OutputError, match="beyond the 13 labeled training windows"):
        FewShot(fake, 1)
    # an id within range that now names another annotation's window (windows rerun since)
    doc["window_ids"][0] = doc["windows"][0]["window_id"] = (doc["windows"][0]["window_id"] + 1) % 13
    (fake / "splits" / "fewshot_n1_seed0.json").write_text(json.dumps(doc))
    with pytest.raises(OutputError, match="the split was drawn from other windows"):
        FewShot(fake, 1)
    with pytest.raises(OutputError, match=r"fewshot_n8_seed0\.json: not found; run `calvin-tool split"):
        FewShot(out, 8)
    with pytest.raises(OutputError, match=r"features\.json: not found; run `calvin-tool windows"):
        Windows(tmp_path / "nothing")
    # windows already normalized by calvin-tool: normalizing again is refused
    norm = tmp_path / "norm"
    from conftest import FIXTURES
    run_tool("windows", FIXTURES / "mini_D", "--out", norm, "-q", "--unlabeled-len", "32", "--stride", "32",
             "--normalize", out / "stats.json")
    with pytest.raises(OutputError, match="normalized by `calvin-tool windows --normalize` already"):
        Windows(norm, normalize="mean_std", stats=out / "stats.json")


def test_memmapped_not_copied(prepared):
    _, out = prepared("sim_sample")
    ds = Windows(out, "training", "unlabeled")
    assert isinstance(ds._arrays["x"], np.memmap)
    import pickle
    clone = pickle.loads(pickle.dumps(ds))  # what a spawned worker gets: paths, no open maps
    assert clone._arrays._open is None and clone[0][0].tobytes() == ds[0][0].tobytes()


def test_hostile_outputs_are_output_errors_naming_the_file(prepared, tmp_path):
    """Files edited or damaged by hand (issue 32): never a raw IndexError, ValueError or
    RecursionError from numpy, json or indexing, but an OutputError naming the file."""
    import shutil
    _, out = prepared("mini_D")

    def copy(name):
        d = tmp_path / name
        shutil.copytree(out, d)
        return d

    # JSON nested past Python's recursion limit
    deep = copy("deep")
    (deep / "windows" / "features.json").write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(OutputError, match=r"features\.json: unreadable \(RecursionError"):
        Windows(deep)
    # a JSON value of another type where an object is written
    (deep / "windows" / "features.json").write_text("[1, 2]")
    with pytest.raises(OutputError, match=r"features\.json: holds a JSON list"):
        Windows(deep)
    # features that are not a list of {"name": ...}
    feats = copy("feats")
    doc = json.loads((feats / "windows" / "features.json").read_text())
    doc["features"] = 7
    (feats / "windows" / "features.json").write_text(json.dumps(doc))
    with pytest.raises(OutputError, match=r"windows: not a readable calvin-tool output \(TypeError"):
        Windows(feats)
    # a few-shot split whose window ids lie past the index (the window count edited to match)
    shot = copy("shot")
    fdoc = json.loads((shot / "windows" / "features.json").read_text())
    fdoc["counts"]["training"]["labeled"] = 10 ** 7
    (shot / "windows" / "features.json").write_text(json.dumps(fdoc))
    doc = json.loads((shot / "splits" / "fewshot_n1_seed0.json").read_text())
    doc["windows"][0]["window_id"] = doc["window_ids"][0] = 10 ** 6
    (shot / "splits" / "fewshot_n1_seed0.json").write_text(json.dumps(doc))
    with pytest.raises(OutputError, match=r"IndexError, reading .*labeled_index\.npy"):
        FewShot(shot, 1)
    # a label file that numpy can only read as a pickle
    pick = copy("pick")
    np.save(pick / "windows" / "training" / "labeled_labels.npy", np.array([{"a": 1}], dtype=object),
            allow_pickle=True)
    with pytest.raises(OutputError, match=r"labeled_labels\.npy"):
        Windows(pick)
    # the caller's own mistakes stay ValueErrors of their own kind
    from calvin_tool.data import ArgumentError
    with pytest.raises(ArgumentError):
        Windows(out, kind="both")
