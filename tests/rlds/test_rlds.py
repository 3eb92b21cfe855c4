"""`convert --to rlds` read by TensorFlow Datasets (`tfds.builder_from_directory`, as OpenVLA-style
loaders open it) and compared with the npz read by numpy: every step's images (decoded), state,
actions (numpy's float32 casts), language and flags, the episode metadata, shardLengths,
features.json against TFDS's own FeaturesDict, dataset_statistics.json against numpy; from a zip
equal to from the folder; 3 and 7 shards merged equal to the single run."""

import json
import os
import zipfile
from pathlib import Path

import numpy as np
import pytest
import tensorflow as tf
import tensorflow_datasets as tfds
from google.protobuf import json_format

from conftest import DATASETS, dataset_path, tool

tf.config.set_visible_devices([], "GPU")

BUILDER = Path("rlds") / "calvin" / "1.0.0"
TFDS_SPLIT = {"training": "train", "validation": "val"}
LAYOUTS = ["annotations", "recordings"]


# ---- the reference: the CALVIN folder read with numpy alone ----

def splits(root):
    return {s: root / s for s in ("training", "validation") if (root / s / "ep_start_end_ids.npy").exists()}


def recordings(folder):
    """Sorted recordings [(start, end)] (inclusive) and each one's scene letter (scene_info.npy; D
    where a split has none, as CALVIN's validation)."""
    rows = np.load(folder / "ep_start_end_ids.npy")
    eps = sorted((int(s), int(e)) for s, e in rows)
    si = folder / "scene_info.npy"
    info = np.load(si, allow_pickle=True).item() if si.exists() else {}
    scenes = []
    for s, e in eps:
        hit = [k[-1] for k, (a, b) in info.items() if a <= s <= b]
        scenes.append(hit[0] if hit else "D")
    return eps, scenes


def annotations(folder):
    """[(start, end) as [start, end), instruction, task, embedding]] in file order."""
    p = folder / "lang_annotations" / "auto_lang_ann.npy"
    if not p.exists():
        return []
    a = np.load(p, allow_pickle=True).item()
    emb = np.asarray(a["language"]["emb"], dtype=np.float32)
    emb = emb.reshape(len(emb), -1)
    return [((int(s), int(e)), a["language"]["ann"][i], a["language"]["task"][i], emb[i])
            for i, (s, e) in enumerate(a["info"]["indx"])]


def reference(folder, layout, max_steps=1000):
    """The split's RLDS episodes as numpy sees them: metadata and, per step, its frame id and
    language annotation (index into annotations(), or None). Recordings are cut into episodes of at
    most max_steps (--rlds-max-steps)."""
    recs, scenes = recordings(folder)
    anns = annotations(folder)
    rec_of = lambda f: next(k for k, (s, e) in enumerate(recs) if s <= f <= e)
    eps = []
    if layout == "annotations":
        for i, ((s, e), _, task, _) in enumerate(anns):
            eps.append(dict(first=s, last=e - 1, scene=scenes[rec_of(s)], task=task, annotation=i,
                            language=[i] * (e - s)))
    else:
        for k, (s, e) in enumerate(recs):
            lang = [None] * (e - s + 1)
            # the latest-starting annotation covering a frame (ties: the later one in the file)
            for i in sorted(range(len(anns)), key=lambda i: (anns[i][0][0], i)):
                (a, b) = anns[i][0]
                if rec_of(a) != k:
                    continue
                for f in range(max(a, s), min(b, e + 1)):
                    lang[f - s] = i
            for c in range(s, e + 1, max_steps):
                last = min(c + max_steps - 1, e)
                eps.append(dict(first=c, last=last, scene=scenes[k], task="", annotation=-1,
                                language=lang[c - s:last - s + 1]))
    return eps, anns


def npz(folder, f):
    z = np.load(folder / f"episode_{f:07d}.npz")
    return {k: z[k] for k in ("rgb_static", "rgb_gripper", "robot_obs", "scene_obs", "actions", "rel_actions")}


def load(out, split):
    b = tfds.builder_from_directory(str(out / BUILDER))
    return b, list(tfds.as_numpy(b.as_dataset(split=split, shuffle_files=False)))


# ---- the tests ----

@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("name", DATASETS)
def test_every_step_equals_the_npz(converted, name, layout):
    check_steps(converted(name, layout), name, layout)


@pytest.mark.parametrize("name", ["mini_D", "sim_sample"])
def test_recordings_are_cut_at_max_steps(converted, name):
    out = converted(name, "recordings", "--rlds-max-steps", "30")
    check_steps(out, name, "recordings", 30)
    b = tfds.builder_from_directory(str(out / BUILDER))
    assert max(len(e["steps"]) for e in tfds.as_numpy(b.as_dataset(split="train"))) == 30


def check_steps(out, name, layout, max_steps=1000):
    for calvin_split, folder in splits(dataset_path(name)).items():
        want, anns = reference(folder, layout, max_steps)
        b, got = load(out, TFDS_SPLIT[calvin_split])
        assert b.info.splits[TFDS_SPLIT[calvin_split]].num_examples == len(want)
        assert len(got) == len(want)
        for ep, w in zip(got, want):
            m = ep["episode_metadata"]
            assert (int(m["first_frame"]), int(m["last_frame"])) == (w["first"], w["last"])
            assert m["split"].decode() == calvin_split
            assert m["scene"].decode() == w["scene"]
            assert m["task"].decode() == w["task"]
            assert int(m["annotation"]) == w["annotation"]
            steps = ep["steps"]
            n = w["last"] - w["first"] + 1
            assert len(steps) == n
            for i, st in enumerate(steps):
                z = npz(folder, w["first"] + i)
                o = st["observation"]
                np.testing.assert_array_equal(o["rgb_static"], z["rgb_static"])
                np.testing.assert_array_equal(o["rgb_gripper"], z["rgb_gripper"])
                for got_v, key in [(o["state"], "robot_obs"), (o["scene_obs"], "scene_obs"),
                                   (st["action"], "rel_actions"), (st["abs_action"], "actions")]:
                    assert got_v.dtype == np.float32
                    assert got_v.tobytes() == z[key].astype(np.float32).tobytes(), key
                a = w["language"][i]
                assert st["language_instruction"].decode() == ("" if a is None else anns[a][1])
                emb = np.zeros(384, np.float32) if a is None else anns[a][3]
                assert st["language_embedding"].tobytes() == emb.tobytes()
                last = i == n - 1
                terminal = last and layout == "annotations"
                assert (bool(st["is_first"]), bool(st["is_last"]), bool(st["is_terminal"])) == (i == 0, last, terminal)
                assert st["reward"] == (1.0 if terminal else 0.0)
                assert st["discount"] == 1.0


@pytest.mark.parametrize("name", DATASETS)
def test_shard_lengths_add_up_and_files_are_tfds_named(converted, name, tmp_path):
    # small files: several per split
    out = converted(name, "annotations", "--rlds-shard-mb", "0.5")
    info = json.loads((out / BUILDER / "dataset_info.json").read_text())
    assert info["name"] == "calvin" and info["version"] == "1.0.0" and info["fileFormat"] == "tfrecord"
    b = tfds.builder_from_directory(str(out / BUILDER))
    for calvin_split, folder in splits(dataset_path(name)).items():
        split = TFDS_SPLIT[calvin_split]
        want, _ = reference(folder, "annotations")
        s = next(s for s in info["splits"] if s["name"] == split)
        lengths = [int(x) for x in s["shardLengths"]]
        assert sum(lengths) == len(want)
        files = sorted((out / BUILDER).glob(f"calvin-{split}.tfrecord-*"))
        assert [f.name for f in files] == [f"calvin-{split}.tfrecord-{i:05d}-of-{len(lengths):05d}"
                                           for i in range(len(lengths))]
        assert int(s["numBytes"]) == sum(f.stat().st_size for f in files)
        # each file holds its shardLength of records (TensorFlow's reader checks every CRC)
        for f, n in zip(files, lengths):
            assert sum(1 for _ in tf.data.TFRecordDataset(str(f))) == n
        assert b.info.splits[split].shard_lengths == lengths
        if name == "mini_D" and split == "train":
            assert len(lengths) > 1, "--rlds-shard-mb 0.5 should roll mini_D's training files"
        # the same episodes as with one file
        got = [(int(e["episode_metadata"]["first_frame"]), int(e["episode_metadata"]["annotation"]))
               for e in tfds.as_numpy(b.as_dataset(split=split, shuffle_files=False))]
        assert got == [(w["first"], w["annotation"]) for w in want]


def expected_features(emb_dim=384, image_format="png"):
    """The features as TFDS itself describes them (docs/rlds.md's table, as a FeaturesDict)."""
    F = tfds.features
    vec = lambda n, doc=None: F.Tensor(shape=(n,), dtype=np.float32, doc=doc)
    return F.FeaturesDict({
        "steps": F.Dataset({
            "observation": F.FeaturesDict({
                "rgb_static": F.Image(shape=(200, 200, 3), dtype=np.uint8, encoding_format=image_format),
                "rgb_gripper": F.Image(shape=(84, 84, 3), dtype=np.uint8, encoding_format=image_format),
                "state": vec(15),
                "scene_obs": vec(24),
            }),
            "action": vec(7),
            "abs_action": vec(7),
            "language_instruction": F.Text(),
            "language_embedding": vec(emb_dim),
            "reward": F.Scalar(dtype=np.float32),
            "discount": F.Scalar(dtype=np.float32),
            "is_first": F.Scalar(dtype=np.bool_),
            "is_last": F.Scalar(dtype=np.bool_),
            "is_terminal": F.Scalar(dtype=np.bool_),
        }),
        "episode_metadata": F.FeaturesDict({
            "split": F.Text(), "scene": F.Text(), "task": F.Text(),
            "first_frame": F.Scalar(dtype=np.int64), "last_frame": F.Scalar(dtype=np.int64),
            "annotation": F.Scalar(dtype=np.int64),
        }),
    })


def strip_docs(v):
    if isinstance(v, dict):
        return {k: strip_docs(x) for k, x in v.items() if k != "description"}
    return v


def test_features_json_is_tfdss_own(converted):
    out = converted("mini_D")
    got = json.loads((out / BUILDER / "features.json").read_text())
    want = json_format.MessageToDict(expected_features().to_proto())
    assert strip_docs(got) == strip_docs(want)
    # and TFDS reads it back (with every description) into the same features
    f = tfds.features.FeatureConnector.from_config(str(out / BUILDER))
    assert strip_docs(json_format.MessageToDict(f.to_proto())) == strip_docs(want)
    assert "rlds" in (out / BUILDER).parts


def numpy_statistics(root, layout):
    """OpenVLA's statistics over every split's steps, computed by numpy in float64 of the float32
    values."""
    act, prop, n_eps = [], [], 0
    for folder in splits(root).values():
        want, _ = reference(folder, layout)
        for w in want:
            n_eps += 1
            for f in range(w["first"], w["last"] + 1):
                z = npz(folder, f)
                act.append(z["rel_actions"].astype(np.float32))
                prop.append(z["robot_obs"].astype(np.float32))
    out = {"num_transitions": len(act), "num_trajectories": n_eps}
    for k, x in [("action", np.array(act, np.float64)), ("proprio", np.array(prop, np.float64))]:
        out[k] = dict(mean=x.mean(0), std=x.std(0), max=x.max(0), min=x.min(0),
                      q01=np.quantile(x, 0.01, axis=0), q99=np.quantile(x, 0.99, axis=0))
    return out


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("name", DATASETS)
def test_statistics_are_numpys(converted, name, layout):
    out = converted(name, layout)
    got = json.loads((out / BUILDER / "dataset_statistics.json").read_text())
    want = numpy_statistics(dataset_path(name), layout)
    assert got["num_transitions"] == want["num_transitions"]
    assert got["num_trajectories"] == want["num_trajectories"]
    for k in ("action", "proprio"):
        assert sorted(got[k]) == ["max", "mean", "min", "q01", "q99", "std"]
        for s in ("max", "min", "q01", "q99"):
            assert got[k][s] == want[k][s].tolist(), (k, s)
        # exact sums here, numpy's pairwise ones there
        np.testing.assert_allclose(got[k]["mean"], want[k]["mean"], rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(got[k]["std"], want[k]["std"], rtol=1e-12, atol=1e-15)


def builder_bytes(out):
    root = out / BUILDER
    return {p.name: p.read_bytes() for p in sorted(root.iterdir())}


def test_from_a_zip_equals_from_the_folder(converted, tmp_path):
    src = dataset_path("mini_D")
    zp = tmp_path / "mini_D.zip"
    with zipfile.ZipFile(zp, "w", zipfile.ZIP_DEFLATED) as z:
        for p in sorted(src.rglob("*")):
            if p.is_file():
                z.write(p, Path("mini_D") / p.relative_to(src))
    out = tmp_path / "zip"
    tool("convert", zp, "--out", out, "--to", "rlds", "--quiet")
    assert builder_bytes(out) == builder_bytes(converted("mini_D"))


@pytest.mark.parametrize("shards", [3, 7])
@pytest.mark.parametrize("layout", LAYOUTS)
def test_shards_merged_equal_the_single_run(converted, tmp_path, shards, layout):
    src = dataset_path("mini_D")
    for i in range(shards):
        tool("convert", src, "--out", tmp_path / "shards", "--to", "rlds", "--rlds-episodes", layout,
             "--num-shards", shards, "--shard-index", i, "--quiet")
    tool("merge", tmp_path / "shards", "--out", tmp_path / "merged", "--quiet")
    single = converted("mini_D", layout)
    got, want = builder_bytes(tmp_path / "merged"), builder_bytes(single)
    for f in ("features.json", "dataset_statistics.json"):
        assert got[f] == want[f], f
    gi = json.loads(got["dataset_info.json"])
    wi = json.loads(want["dataset_info.json"])
    for g, w in zip(gi["splits"], wi["splits"]):
        assert sum(map(int, g["shardLengths"])) == sum(map(int, w["shardLengths"]))
    # the merged files renumbered over each split, and the same episodes, byte for byte
    for split in ("train", "val"):
        names = sorted(n for n in got if n.startswith(f"calvin-{split}."))
        s = next(s for s in gi["splits"] if s["name"] == split)
        assert names == [f"calvin-{split}.tfrecord-{i:05d}-of-{len(names):05d}" for i in range(len(names))]
        assert len(names) == len(s["shardLengths"])
        records = lambda files: [r.numpy() for f in files for r in tf.data.TFRecordDataset(f)]
        m = records([str(tmp_path / "merged" / BUILDER / n) for n in names])
        w = records(sorted(str(p) for p in (single / BUILDER).glob(f"calvin-{split}.*")))
        assert m == w
    b, eps = load(tmp_path / "merged", "train")
    assert len(eps) == sum(map(int, gi["splits"][0]["shardLengths"]))
    assert not [p for p in (tmp_path / "merged" / BUILDER).iterdir() if p.name.startswith("calvin_shard")]


def test_bad_input_is_an_error_naming_the_file_and_leaves_no_out(tmp_path):
    import shutil
    src = tmp_path / "mini_D"
    shutil.copytree(dataset_path("mini_D"), src)
    bad = src / "training" / "episode_0000080.npz"
    bad.write_bytes(bad.read_bytes()[: bad.stat().st_size // 2])
    r = tool("convert", src, "--out", tmp_path / "out", "--to", "rlds", "--quiet", check=False)
    assert r.returncode != 0 and "episode_0000080.npz" in r.stderr, r.stderr
    assert "panicked" not in r.stderr
    assert not (tmp_path / "out").exists()
    # a source without camera frames (our Parquet) is refused before OUT is made
    tool("convert", dataset_path("mini_D"), "--out", tmp_path / "pq", "--to", "parquet", "--quiet")
    r = tool("convert", tmp_path / "pq" / "parquet", "--out", tmp_path / "out2", "--to", "rlds", check=False)
    assert r.returncode != 0 and "holds no camera frames" in r.stderr, r.stderr
    assert not (tmp_path / "out2").exists()


def test_a_merge_missing_a_shard_is_an_error_and_writes_nothing(tmp_path):
    for i in (0, 2):
        tool("convert", dataset_path("mini_D"), "--out", tmp_path / "shards", "--to", "rlds",
             "--num-shards", 3, "--shard-index", i, "--quiet")
    r = tool("merge", tmp_path / "shards", "--out", tmp_path / "merged", check=False)
    assert r.returncode != 0 and "1" in r.stderr, r.stderr
    assert not (tmp_path / "merged").exists() or not any((tmp_path / "merged").iterdir())


def test_benchmark_smoke():
    """bench/rlds.py --smoke: calvin-tool and the TFDS GeneratorBasedBuilder baseline both write
    mini_D's validation split, and TFDS reads the same steps from both (nothing timed)."""
    import subprocess
    import sys
    env = dict(os.environ)
    p = subprocess.run([sys.executable, str(Path(__file__).resolve().parents[2] / "bench" / "rlds.py"), "--smoke"],
                       capture_output=True, text=True, env=env)
    assert p.returncode == 0, p.stderr[-3000:]
    want, _ = reference(dataset_path("mini_D") / "validation", "annotations")
    steps = sum(w["last"] - w["first"] + 1 for w in want)
    assert f"the same {steps} steps" in p.stderr, p.stderr[-3000:]


@pytest.mark.parametrize("level", ["balanced", "high"])
def test_every_png_level_decodes_to_the_same_pixels(converted, level):
    fast = converted("mini_D")
    other = converted("mini_D", "annotations", "--rlds-png", level)
    a, b = load(fast, "val")[1], load(other, "val")[1]
    assert len(a) == len(b) > 0
    for x, y in zip(a, b):
        for u, v in zip(x["steps"], y["steps"]):
            for k in ("rgb_static", "rgb_gripper"):
                np.testing.assert_array_equal(u["observation"][k], v["observation"][k])
    # a different encoding (smaller files), not the same bytes
    size = lambda out: sum(p.stat().st_size for p in (out / BUILDER).glob("calvin-val.*"))  # noqa: E731
    assert size(other) < size(fast)


def test_a_slurm_array_task_takes_its_shard_from_the_environment(converted, tmp_path):
    """Inside a Slurm array (tasks 1-3), no flags: SLURM_ARRAY_TASK_ID - MIN of COUNT."""
    for task in (1, 2, 3):
        tool("convert", dataset_path("mini_D"), "--out", tmp_path / "shards", "--to", "rlds", "--quiet",
             env={"SLURM_ARRAY_TASK_ID": str(task), "SLURM_ARRAY_TASK_MIN": "1", "SLURM_ARRAY_TASK_COUNT": "3"})
    assert sorted(p.name for p in (tmp_path / "shards").iterdir() if p.is_dir()) == [
        f"shard-{i:04d}-of-0003" for i in range(3)]
    tool("merge", tmp_path / "shards", "--out", tmp_path / "merged", "--quiet")
    single = converted("mini_D")
    for split in ("train", "val"):
        records = lambda root: [r.numpy() for f in sorted((root / BUILDER).glob(f"calvin-{split}.*"))  # noqa: E731
                                for r in tf.data.TFRecordDataset(str(f))]
        assert records(tmp_path / "merged") == records(single)
    assert builder_bytes(tmp_path / "merged")["dataset_statistics.json"] == builder_bytes(single)["dataset_statistics.json"]


@pytest.mark.parametrize("name", ["mini_D", "sim_sample"])
def test_jpeg_images_are_as_close_as_tensorflows_own_jpeg(converted, name):
    """--rlds-image-format jpeg: TFDS's Image feature with encoding_format="jpeg"; each decoded
    image is within TensorFlow's own encode_jpeg (quality 95, TFDS's) error of the npz's pixels, and
    everything else is the PNG output's."""
    out = converted(name, "annotations", "--rlds-image-format", "jpeg")
    got = json.loads((out / BUILDER / "features.json").read_text())
    assert strip_docs(got) == strip_docs(json_format.MessageToDict(expected_features(image_format="jpeg").to_proto()))
    png = converted(name)
    folder = splits(dataset_path(name))["validation"]
    a, b = load(out, "val")[1], load(png, "val")[1]
    assert len(a) == len(b) > 0
    worst = 0.0
    for x, y in zip(a, b):
        assert int(x["episode_metadata"]["first_frame"]) == int(y["episode_metadata"]["first_frame"])
        for i, (u, v) in enumerate(zip(x["steps"], y["steps"])):
            for k in ("action", "abs_action", "language_instruction", "is_last", "reward"):
                assert np.array_equal(u[k], v[k]), k
            assert np.array_equal(u["observation"]["state"], v["observation"]["state"])
            z = npz(folder, int(x["episode_metadata"]["first_frame"]) + i)
            for k in ("rgb_static", "rgb_gripper"):
                img = u["observation"][k]
                assert img.shape == z[k].shape and img.dtype == np.uint8
                ours = np.abs(img.astype(int) - z[k]).mean()
                tf_img = tf.io.decode_jpeg(tf.io.encode_jpeg(z[k], quality=95)).numpy()
                theirs = np.abs(tf_img.astype(int) - z[k]).mean()
                assert ours <= 1.15 * theirs + 0.1, (k, ours, theirs)
                worst = max(worst, ours)
    assert worst > 0  # lossy: not the PNG's pixels
