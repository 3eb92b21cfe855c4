"""`calvin-tool convert` Parquet, read by pyarrow and polars, equals numpy's reading of the npz
and side files value for value."""

import json

import numpy as np
import polars as pl
import pyarrow.dataset as pads
import pyarrow.parquet as pq

import calvin_numpy as cn


def ro_so_names():
    """The field contract as checked in (generated from src/schema.rs)."""
    return json.load(open(cn.FIXTURES.parent / "schemas" / "fields.json"))


def test_frames_equal_numpy_value_for_value(converted, dataset):
    out = converted(dataset.name if dataset.name in ("mini_D", "mini_ABC") else "sim_sample")
    f = ro_so_names()
    ro = [x["name"] for x in f["ro"]]
    so = [x["name"] for x in f["so"]]
    act = [x["name"] for x in f["action"]]
    rel = [x["name"] for x in f["rel_action"]]
    diff = [x["name"] for x in f["scene_diff_raw"]]
    sdiff = [x["name"] for x in f["scene_diff"]]
    for split, folder in cn.splits(dataset).items():
        t = pq.read_table(out / "parquet" / "frames" / f"split={split}")
        df = pl.read_parquet(out / "parquet" / "frames" / f"split={split}" / "*.parquet")
        assert df.shape == (t.num_rows, t.num_columns)
        eps, scenes = cn.episodes(folder)
        frames = [fr for a, b in eps for fr in range(a, b + 1)]
        assert t.column("frame").to_pylist() == frames
        assert df["frame"].to_list() == frames
        assert t.column("episode").to_pylist() == [i for i, (a, b) in enumerate(eps) for _ in range(a, b + 1)]
        assert t.column("scene").to_pylist() == [sc for (a, b), sc in zip(eps, scenes) for _ in range(a, b + 1)]
        assert t.column("timestamp").to_pylist() == [fr / 30 for fr in frames]
        for name in ro + so + act + rel + diff + sdiff:
            assert t.schema.field(name).type == "double", name
        ref_ro, ref_so, ref_act, ref_rel, ref_d, ref_s = [], [], [], [], [], []
        for (a, b), sc in zip(eps, scenes):
            rows = [cn.frame(folder, fr) for fr in range(a, b + 1)]
            ref_ro += [r["robot_obs"] for r in rows]
            s = [cn.so(r["scene_obs"], sc) for r in rows]
            ref_so += s
            ref_act += [r["actions"] for r in rows]
            ref_rel += [r["rel_actions"] for r in rows]
            d, sd = cn.scene_diff(s)
            ref_d += list(d)
            ref_s += list(sd)
        for names, ref in [(ro, ref_ro), (so, ref_so), (act, ref_act), (rel, ref_rel), (diff, ref_d), (sdiff, ref_s)]:
            got = np.stack([t.column(n).to_numpy() for n in names], 1)
            assert got.tobytes() == np.array(ref, dtype=np.float64).tobytes(), names[0]
            got_pl = df.select(names).to_numpy()
            assert got_pl.tobytes() == got.tobytes()


def test_episode_and_annotation_tables_equal_the_side_files(converted, dataset):
    out = converted(dataset.name if dataset.name in ("mini_D", "mini_ABC") else "sim_sample")
    eps_t = pl.read_parquet(out / "parquet" / "episodes.parquet")
    ann_t = pl.read_parquet(out / "parquet" / "annotations.parquet")
    names = cn.tasks()
    want_eps, want_ann = [], []
    for split, folder in cn.splits(dataset).items():
        eps, scenes = cn.episodes(folder)
        want_eps += [(split, i, sc, a, b, b - a + 1) for i, ((a, b), sc) in enumerate(zip(eps, scenes))]
        lang = cn.load_obj(folder / "lang_annotations" / "auto_lang_ann.npy")
        for i, ((s, e), task, text) in enumerate(zip(lang["info"]["indx"], lang["language"]["task"], lang["language"]["ann"])):
            ep = [k for k, (a, b) in enumerate(eps) if a <= s and e - 1 <= b]
            want_ann.append((split, "lang_annotations", i, task, names.index(task), text, int(s), int(e), int(s), int(e) - 1, ep[0],
                             lang["language"]["emb"][i, 0].tobytes()))
    assert [tuple(r) for r in eps_t.iter_rows()] == want_eps
    got = [tuple(r[:-1]) + (np.array(r[-1], dtype=np.float32).tobytes(),) for r in ann_t.iter_rows()]
    assert got == want_ann
    dim = lang["language"]["emb"].shape[2]
    assert ann_t.schema["embedding"] == pl.Array(pl.Float32, dim)

    emb_path = cn.splits(dataset).get("validation")
    if emb_path is not None and (emb_path / "lang_annotations" / "embeddings.npy").exists():
        te = pl.read_parquet(out / "parquet" / "task_embeddings.parquet")
        ref = cn.load_obj(emb_path / "lang_annotations" / "embeddings.npy")
        want = [(t, names.index(t), k, str(v["ann"][k]), v["emb"][k, 0].tobytes()) for t, v in ref.items() for k in range(len(v["ann"]))]
        got = [(r[1], r[2], r[3], r[4], np.array(r[5], dtype=np.float32).tobytes()) for r in te.iter_rows()]
        assert got == want


def test_abc_red_block_columns_follow_the_red_block(converted):
    out = converted("mini_ABC")
    t = pl.read_parquet(out / "parquet" / "frames" / "split=training" / "*.parquet")
    folder = cn.FIXTURES / "mini_ABC" / "training"
    cols = ["red_block_pos_x", "red_block_pos_y", "red_block_pos_z", "red_block_euler_x", "red_block_euler_y", "red_block_euler_z"]
    for scene in ("A", "B", "C"):
        rows = t.filter(pl.col("scene") == scene)
        assert rows.height > 0
        slot = cn.slot_colours(scene).index("red")
        for fr, *vals in rows.select(["frame"] + cols).iter_rows():
            raw = cn.frame(folder, fr)["scene_obs"]
            assert np.array(vals).tobytes() == raw[6 + 6 * slot:12 + 6 * slot].tobytes(), (scene, fr)
    # in A and C the red block is not in CALVIN's first slot: the reorder really happened
    a = t.filter(pl.col("scene") == "A").row(0, named=True)
    raw = cn.frame(folder, a["frame"])["scene_obs"]
    assert a["red_block_pos_x"] == raw[18] != raw[6]


def test_hive_partitioned_group_by_scene(converted):
    out = converted("mini_ABC")
    frames = out / "parquet" / "frames"
    got = (pl.scan_parquet(frames, hive_partitioning=True).group_by("scene").agg(pl.len().alias("n"))
           .sort("scene").collect())
    assert got.rows() == [("A", 50), ("B", 100), ("C", 50)]
    ctx = pl.SQLContext({"frames": pl.scan_parquet(frames, hive_partitioning=True)})  # as docs/parquet.md shows
    sql = ctx.execute("SELECT scene, count(*) AS n FROM frames GROUP BY scene ORDER BY scene").collect()
    assert sql.rows() == got.rows()
    ds = pads.dataset(frames, format="parquet", partitioning="hive")
    assert ds.to_table(filter=pads.field("split") == "training").num_rows == 200


def test_field_and_file_metadata(converted):
    out = converted("mini_D")
    f = pq.ParquetFile(out / "parquet" / "frames" / "split=training" / "part-00000.parquet")
    s = f.schema_arrow
    assert s.field("drawer").metadata == {b"unit": b"m", b"source": b"scene_obs[1]"}
    assert s.field("red_block_euler_z").metadata[b"source"] == b"scene_obs[6 + 6*slot(red) + 5]"
    assert s.metadata[b"calvin_tool.schema"] == b"rso"
    assert s.metadata[b"calvin_tool.block_order"].startswith(b"colour")
    rg = f.metadata.row_group(0)
    frame_col = rg.column(s.get_field_index("frame"))
    assert frame_col.compression == "ZSTD" and frame_col.statistics.has_min_max
    assert (frame_col.statistics.min, frame_col.statistics.max) == (70, 339)
    m = json.load(open(out / "manifest.json"))
    assert m["splits"] == ["training", "validation"] and m["schema"] == "rso"
    written = [p for p in out.rglob("*") if p.suffix in (".parquet", ".mcap")]
    assert sorted(x["path"] for x in m["files"]) == sorted(str(p.relative_to(out)) for p in written)
    assert all(x["bytes"] == (out / x["path"]).stat().st_size for x in m["files"])
