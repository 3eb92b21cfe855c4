"""The CALVIN reader agrees with numpy: `info --json` and every state value, bit for bit."""

import json

import numpy as np

import calvin_numpy as cn
from conftest import dump


def test_info_json_agrees_with_numpy(tool, dataset):
    doc = json.loads(tool("info", dataset, "--json").stdout)
    assert doc["format"] == "calvin-tool info 1"
    want = cn.splits(dataset)
    assert [s["name"] for s in doc["splits"]] == list(want)
    names = cn.tasks()
    for s in doc["splits"]:
        folder = want[s["name"]]
        rows = np.load(folder / "ep_start_end_ids.npy")
        assert rows.dtype == np.int64
        assert s["episode_rows"] == rows.tolist()  # as stored, unsorted
        eps, scenes = cn.episodes(folder)
        assert [(e["first_frame"], e["last_frame"]) for e in s["episode_list"]] == eps
        assert [e["length"] for e in s["episode_list"]] == [b - a + 1 for a, b in eps]
        assert [e["scene"] for e in s["episode_list"]] == scenes
        assert s["frames"] == sum(b - a + 1 for a, b in eps)
        assert s["ep_lens"] == np.atleast_1d(np.load(folder / "ep_lens.npy")).tolist()
        files = sorted(int(p.name[8:15]) for p in folder.glob("episode_*.npz"))
        assert s["npz_files"] == len(files)
        assert s["stray_frames"] == [f for f in files if not any(a <= f <= b for a, b in eps)]
        assert s["gaps"] == [[eps[i][1] + 1, eps[i + 1][0] - 1] for i in range(len(eps) - 1) if eps[i + 1][0] > eps[i][1] + 1]
        if (folder / "scene_info.npy").exists():
            si = cn.load_obj(folder / "scene_info.npy")
            assert [(x["scene"], x["first_frame"], x["last_frame"]) for x in s["scene_info"]] == \
                [(k[-1], int(a), int(b)) for k, (a, b) in si.items()]
        # annotations per task in CALVIN's order, and the embedding width, per language folder
        folders = sorted(p.parent.name for p in folder.glob("lang_*/auto_lang_ann.npy"))
        assert sorted(l["name"] for l in s["lang_folders"]) == folders
        for l in s["lang_folders"]:
            ann = cn.load_obj(folder / l["name"] / "auto_lang_ann.npy")
            assert l["annotations"] == len(ann["info"]["indx"])
            assert l["embedding_dim"] == ann["language"]["emb"].shape[2]
            assert [t["task"] for t in l["tasks"]] == names
            assert [t["annotations"] for t in l["tasks"]] == [ann["language"]["task"].count(n) for n in names]
            emb_path = folder / l["name"] / "embeddings.npy"
            if emb_path.exists():
                e = cn.load_obj(emb_path)
                assert l["task_embeddings"] == {"embedding_dim": next(iter(e.values()))["emb"].shape[2],
                                                "tasks": len(e), "rows": sum(len(v["ann"]) for v in e.values())}
            else:
                assert l["task_embeddings"] is None
        # npz keys with dtype and shape, from the first frame of the first episode
        z = np.load(folder / s["npz"]["file"])
        assert s["npz"]["file"] == f"episode_{eps[0][0]:07d}.npz"
        assert [(k["key"], k["dtype"], tuple(k["shape"])) for k in s["npz"]["keys"]] == \
            [(k, z[k].dtype.str, z[k].shape) for k in z.files]
        assert s["problems"] == []


def test_every_state_value_equals_numpy_bit_for_bit(tool, dataset):
    rows = dump(tool, dataset)
    want = cn.splits(dataset)
    n = 0
    for split, folder in want.items():
        eps, scenes = cn.episodes(folder)
        got = [r for r in rows if r["split"] == split]
        assert [r["frame"] for r in got] == [f for a, b in eps for f in range(a, b + 1)]
        scene_of = {f: sc for (a, b), sc in zip(eps, scenes) for f in range(a, b + 1)}
        for r in got:
            ref = cn.frame(folder, r["frame"])
            for key in ("robot_obs", "scene_obs", "actions", "rel_actions"):
                assert ref[key].dtype == np.float64
                # JSON floats are shortest round-trip text: compare the bytes of the f64s
                assert np.array(r[key], dtype=np.float64).tobytes() == ref[key].tobytes(), (r["frame"], key)
            assert r["scene"] == scene_of[r["frame"]]
            assert np.array(r["so"]).tobytes() == cn.so(ref["scene_obs"], r["scene"]).tobytes()
            n += 1
    assert n == sum(b - a + 1 for f in want.values() for a, b in cn.episodes(f)[0])


def test_abc_red_block_follows_calvins_slot_per_scene(tool):
    folder = cn.FIXTURES / "mini_ABC" / "training"
    rows = dump(tool, folder.parent)
    seen = set()
    for r in rows:
        slot = cn.slot_colours(r["scene"]).index("red")
        raw = cn.frame(folder, r["frame"])["scene_obs"]
        red = raw[6 + 6 * slot:12 + 6 * slot]
        assert np.array(r["so"][6:12]).tobytes() == red.tobytes()  # SO red_block_* = red's slot
        seen.add((r["scene"], slot))
    # the three scenes put red in different slots: B slot 0, C slot 1, A slot 2
    assert seen == {("B", 0), ("C", 1), ("A", 2)}


def test_raw_block_order_keeps_calvins_slots(tool):
    rows = dump(tool, cn.FIXTURES / "mini_ABC", "--block-order", "raw")
    assert all(r["so"] == r["scene_obs"] for r in rows)


def test_a_calvin_sized_annotation_file_reads(tool, tmp_path):
    """task_ABCD_D has ~23k annotations; every indx value is an np.int64 pickled against one memoized
    dtype, and task names and instructions are memo references to shared strings. An output budget of
    4x the input refused such a file at 624 annotations; this one has 25,000."""
    import shutil
    import sys
    sys.path.insert(0, str(cn.FIXTURES))
    import make_fixtures as mf
    folder = tmp_path / "training"
    shutil.copytree(cn.FIXTURES / "mini_D" / "training", folder)
    eps, _ = cn.episodes(folder)
    names = mf.tasks()
    instructions = {t: t.replace("_", " ") for t in names}
    anns = []
    for k in range(25000):
        a, b = eps[k % len(eps)]
        s = a + k % (b - a - 8)
        task = names[k % len(names)]
        anns.append((s, s + 8, task, instructions[task]))
    mf.save_lang(str(folder / "lang_annotations"), anns, np.random.default_rng(1), 16)
    doc = json.loads(tool("info", folder, "--json").stdout)
    (l,) = [l for l in doc["splits"][0]["lang_folders"] if l["name"] == "lang_annotations"]
    assert l["annotations"] == 25000
    assert [t["annotations"] for t in l["tasks"]] == [sum(1 for x in anns if x[2] == n) for n in names]
    assert doc["splits"][0]["problems"] == []
