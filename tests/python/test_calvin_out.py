"""`convert --to calvin`: CALVIN's own layout written back, whole or selected (docs/calvin-out.md).

Every expectation is computed here from the source with numpy, independently of calvin-tool:
the frames kept, the runs of kept frames, scene_info, the annotations kept, each member's values,
and (without re-compression) each member's stored size and CRC-32.
"""

import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest

from conftest import dataset_path

pl = pytest.importorskip("polars")

STATE = ["actions", "rel_actions", "robot_obs", "scene_obs"]


def load_obj(p: Path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy 2 must load our pickles without a deprecation warning
        return np.load(p, allow_pickle=True).item()


def same(a, b, where="") -> None:
    """Equal values of equal types, recursively (dict order included)."""
    assert type(a) is type(b), f"{where}: {type(a).__name__} != {type(b).__name__}"
    if isinstance(a, dict):
        assert list(a) == list(b), f"{where}: keys {list(a)} != {list(b)}"
        for k in a:
            same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), f"{where}: {len(a)} != {len(b)} items"
        for i, (x, y) in enumerate(zip(a, b)):
            same(x, y, f"{where}[{i}]")
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape, f"{where}: {a.dtype}{a.shape} != {b.dtype}{b.shape}"
        assert np.array_equal(a, b), where
    else:
        assert a == b, f"{where}: {a!r} != {b!r}"


def splits_of(root: Path):
    return [s for s in ("training", "validation") if (root / s / "ep_start_end_ids.npy").is_file()]


def episodes(split: Path):
    """Sorted inclusive (start, end) with each episode's scene letter."""
    rows = sorted(map(tuple, np.load(split / "ep_start_end_ids.npy").tolist()))
    si = split / "scene_info.npy"
    info = load_obj(si) if si.is_file() else {}
    out = []
    for a, b in rows:
        scene = next((k[-1] for k, (x, y) in info.items() if x <= a <= y), "D")
        out.append((a, b, scene))
    return out


def expected(split: Path, frames="all", scenes=None, lang="lang_annotations"):
    """What a selection keeps of one split: runs, scenes kept, annotations kept per folder."""
    eps = [e for e in episodes(split) if scenes is None or e[2] in scenes]
    keep = set()
    ann_ranges = []
    if frames == "annotated" and (split / lang / "auto_lang_ann.npy").is_file():
        for s, e in load_obj(split / lang / "auto_lang_ann.npy")["info"]["indx"]:
            ep = next((x for x in episodes(split) if x[0] <= s <= x[1]), None)
            if ep:
                ann_ranges.append((int(s), min(int(e), ep[1])))
    for a, b, _ in eps:
        for f in range(a, b + 1):
            if frames == "all" or any(s <= f <= e for s, e in ann_ranges):
                keep.add(f)
    runs = []
    for f in sorted(keep):
        ep = next(x for x in eps if x[0] <= f <= x[1])
        if runs and runs[-1][1] == f - 1 and ep[0] <= runs[-1][0]:
            runs[-1][1] = f
        else:
            runs.append([f, f])
    kept_scenes = {x[2] for x in eps if any(x[0] <= f <= x[1] for f in keep)}
    anns = {}
    for d in sorted(split.glob("lang_*/auto_lang_ann.npy")):
        kept = []
        for i, (s, e) in enumerate(load_obj(d)["info"]["indx"]):
            ep = next((x for x in episodes(split) if x[0] <= s <= x[1]), None)
            if ep and all(f in keep for f in range(int(s), min(int(e), ep[1]) + 1)):
                kept.append(i)
        anns[d.parent.name] = kept
    return sorted(keep), runs, kept_scenes, anns


def check_output(src: Path, out: Path, keys=None, frames="all", scenes=None):
    """OUT/calvin against the source, split by split."""
    got_splits = sorted(p.name for p in (out / "calvin").iterdir())
    want_splits = []
    for name in splits_of(src):
        s, o = src / name, out / "calvin" / name
        keep, runs, kept_scenes, anns = expected(s, frames, scenes)
        if not keep:
            assert not o.exists(), f"{name} keeps nothing but was written"
            continue
        want_splits.append(name)
        files = sorted(int(p.stem.split("_")[1]) for p in o.glob("episode_*.npz"))
        assert files == keep, name
        for f in keep:
            a, b = s / f"episode_{f:07d}.npz", o / f"episode_{f:07d}.npz"
            with np.load(a) as x, np.load(b) as y:
                want = [k for k in x.files if keys is None or k in keys]
                assert y.files == want, f"{b}: members {y.files}, expected {want} (source order)"
                for k in want:
                    assert x[k].dtype == y[k].dtype and np.array_equal(x[k], y[k]), f"{b}:{k}"
            if keys is None:
                assert a.read_bytes() == b.read_bytes(), f"{b}: a whole frame is copied as it is"
            else:  # stored as the source stores it: same method, compressed size and CRC-32
                with zipfile.ZipFile(a) as za, zipfile.ZipFile(b) as zb:
                    for i in zb.infolist():
                        j = za.getinfo(i.filename)
                        assert (i.compress_type, i.compress_size, i.CRC) == (j.compress_type, j.compress_size, j.CRC)
        ids = np.load(o / "ep_start_end_ids.npy")
        lens = np.load(o / "ep_lens.npy")
        if frames == "all" and scenes is None:
            same(ids, np.load(s / "ep_start_end_ids.npy"), "ep_start_end_ids")
            same(lens, np.load(s / "ep_lens.npy"), "ep_lens")
        else:
            assert ids.dtype == np.int64 and sorted(map(list, ids.tolist())) == runs, name
            assert lens.dtype == np.int64 and lens.tolist() == [b - a + 1 for a, b in ids.tolist()]
        if (s / "scene_info.npy").is_file():
            si = load_obj(s / "scene_info.npy")
            same(load_obj(o / "scene_info.npy"), {k: v for k, v in si.items() if k[-1] in kept_scenes}, "scene_info")
        else:
            assert not (o / "scene_info.npy").exists()
        for folder, kept in anns.items():
            full = load_obj(s / folder / "auto_lang_ann.npy")
            n = len(full["info"]["indx"])
            want = {
                top: {k: ([v[i] for i in kept] if isinstance(v, list) and len(v) == n else
                          v[kept] if isinstance(v, np.ndarray) and len(v) == n else v)
                      for k, v in d.items()}
                for top, d in full.items()
            }
            same(load_obj(o / folder / "auto_lang_ann.npy"), want, f"{name}/{folder}")
            if (s / folder / "embeddings.npy").is_file():
                assert (o / folder / "embeddings.npy").read_bytes() == (s / folder / "embeddings.npy").read_bytes()
        for f in ["statistics.yaml", *[p.relative_to(s).as_posix() for p in (s / ".hydra").rglob("*") if p.is_file()]]:
            if (s / f).is_file():
                assert (o / f).read_bytes() == (s / f).read_bytes(), f
    assert got_splits == want_splits


def files_of(root: Path):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def make_zip(src: Path, dest: Path, method) -> Path:
    with zipfile.ZipFile(dest, "w", method) as z:
        for p in sorted(src.rglob("*")):
            if p.is_file():
                z.write(p, f"{src.name}/{p.relative_to(src).as_posix()}")
    return dest


@pytest.mark.parametrize("name", ["mini_D", "mini_ABC", "sim_sample"])
def test_whole_copy_equals_the_source(tool, tmp_path, name):
    src = dataset_path(name)
    tool("convert", src, "--out", tmp_path, "--to", "calvin", "--quiet")
    check_output(src, tmp_path)
    assert tool("validate", tmp_path / "calvin", "--quiet", check=False).returncode == 0


@pytest.mark.parametrize("name", ["mini_D", "sim_sample"])
@pytest.mark.parametrize("method", [zipfile.ZIP_DEFLATED, zipfile.ZIP_STORED])
def test_from_a_zip_equals_from_the_folder(tool, tmp_path, name, method):
    src = dataset_path(name)
    zp = make_zip(src, tmp_path / f"{name}.zip", method)
    for extra in [[], ["--keys", "rgb_static,actions,robot_obs,scene_obs,rel_actions", "--frames", "annotated"]]:
        a, b = tmp_path / f"dir{len(extra)}", tmp_path / f"zip{len(extra)}"
        tool("convert", src, "--out", a, "--to", "calvin", "--quiet", *extra)
        tool("convert", zp, "--out", b, "--to", "calvin", "--quiet", *extra)
        fa, fb = files_of(a / "calvin"), files_of(b / "calvin")
        assert fa.keys() == fb.keys()
        assert all(fa[k] == fb[k] for k in fa), [k for k in fa if fa[k] != fb[k]]


SELECTIONS = [
    (["--keys", "rgb_static,actions,rel_actions,robot_obs,scene_obs", "--frames", "annotated"],
     dict(keys=["rgb_static", "actions", "rel_actions", "robot_obs", "scene_obs"], frames="annotated")),
    (["--scenes", "A,C"], dict(scenes={"A", "C"})),
    (["--scenes", "C", "--frames", "annotated", "--keys", "robot_obs,scene_obs,actions,rel_actions,depth_gripper"],
     dict(scenes={"C"}, frames="annotated", keys=["robot_obs", "scene_obs", "actions", "rel_actions", "depth_gripper"])),
    (["--keys", "rgb_gripper,rel_actions,robot_obs,scene_obs,actions", "--frames", "annotated", "--scenes", "D"],
     dict(keys=["rgb_gripper", "rel_actions", "robot_obs", "scene_obs", "actions"], frames="annotated", scenes={"D"})),
]


def parquet_rows(tool, src: Path, out: Path):
    tool("convert", src, "--out", out, "--to", "parquet", "--quiet")
    df = pl.read_parquet(out / "parquet" / "frames" / "**" / "*.parquet", hive_partitioning=False)
    cols = [c for c in df.columns if c != "episode" and not c.startswith(("diff_", "sdiff_"))]
    return df.select(cols).sort(["split", "frame"])


@pytest.mark.parametrize("name", ["mini_ABC", "sim_sample", "mini_D"])
@pytest.mark.parametrize("sel", range(len(SELECTIONS)))
def test_selections(tool, tmp_path, name, sel):
    src = dataset_path(name)
    args, want = SELECTIONS[sel]
    present = {e[2] for s in splits_of(src) for e in episodes(src / s)}
    out = tmp_path / "out"
    p = tool("convert", src, "--out", out, "--to", "calvin", "--quiet", *args, check=False)
    if not want.get("scenes", set()) <= present:
        missing = sorted(want["scenes"] - present)
        assert p.returncode != 0 and f"scene {', '.join(missing)} is not in the data" in p.stderr, p.stderr
        assert not out.exists(), "a refused selection leaves no OUT"
        return
    assert p.returncode == 0, p.stderr
    check_output(src, out, **want)
    v = tool("validate", out / "calvin", check=False)
    assert v.returncode == 0, v.stdout + v.stderr
    # The output converts like any dataset: the source's rows for the kept frames.
    got = parquet_rows(tool, out / "calvin", tmp_path / "pq_out")
    full = parquet_rows(tool, src, tmp_path / "pq_src")
    kept = [(s, f) for s in splits_of(src) for f in expected(src / s, want.get("frames", "all"), want.get("scenes"))[0]]
    want_rows = full.join(pl.DataFrame(kept, schema=["split", "frame"], orient="row"), on=["split", "frame"], how="semi")
    assert got.equals(want_rows)


def test_unknown_key_names_it_and_the_members(tool, tmp_path):
    out = tmp_path / "out"
    p = tool("convert", dataset_path("mini_D"), "--out", out, "--to", "calvin", "--keys", "robot_obs,rgb_statik",
             check=False)
    assert p.returncode != 0
    with np.load(dataset_path("mini_D") / "training" / "episode_0000070.npz") as z:
        members = z.files
    assert "rgb_statik" in p.stderr and ", ".join(members) in p.stderr, p.stderr
    assert not out.exists()


def test_empty_selection_is_an_error_unless_allowed(tool, tmp_path):
    # mini_ABC with its only annotations in scene B: --scenes A --frames annotated keeps nothing.
    import shutil
    src = tmp_path / "abc"
    shutil.copytree(dataset_path("mini_ABC"), src)
    f = src / "training" / "lang_annotations" / "auto_lang_ann.npy"
    d = load_obj(f)
    keep = [i for i, (s, _) in enumerate(d["info"]["indx"]) if s < 100]
    assert keep, "mini_ABC has an annotation in scene B"
    d["language"] = {k: ([v[i] for i in keep] if isinstance(v, list) else v[keep]) for k, v in d["language"].items()}
    d["info"]["indx"] = [d["info"]["indx"][i] for i in keep]
    np.save(f, d, allow_pickle=True)
    out = tmp_path / "out"
    p = tool("convert", src, "--out", out, "--to", "calvin", "--scenes", "A", "--frames", "annotated", check=False)
    assert p.returncode != 0 and "keeps no frame" in p.stderr and "--scenes A" in p.stderr, p.stderr
    assert not out.exists()
    tool("convert", src, "--out", out, "--to", "calvin", "--scenes", "A", "--frames", "annotated", "--allow-empty",
         "--quiet")
    assert not (out / "calvin").exists() or not any((out / "calvin").iterdir())
    assert (out / "manifest.json").is_file()


def test_selection_flags_need_to_calvin(tool, tmp_path):
    p = tool("convert", dataset_path("mini_D"), "--out", tmp_path / "o", "--to", "parquet", "--keys", "robot_obs",
             check=False)
    assert p.returncode != 0 and "--to calvin" in p.stderr
    assert not (tmp_path / "o").exists()


def test_missing_member_names_the_keys_to_add(tool, tmp_path):
    out = tmp_path / "out"
    tool("convert", dataset_path("mini_D"), "--out", out, "--to", "calvin", "--keys", "robot_obs,scene_obs,actions",
         "--quiet")
    p = tool("convert", out / "calvin", "--out", tmp_path / "pq", "--to", "parquet", check=False)
    assert p.returncode != 0 and "rel_actions" in p.stderr and "--keys" in p.stderr, p.stderr
    # validate: the same subset in every frame is valid; a frame lacking one more member is not.
    assert tool("validate", out / "calvin", check=False).returncode == 0
    f = out / "calvin" / "training" / "episode_0000070.npz"
    with np.load(f) as z:
        kept = {k: z[k] for k in z.files if k != "actions"}
    f.unlink()
    np.savez_compressed(f, **kept)
    p = tool("validate", out / "calvin", check=False)
    assert p.returncode == 1 and "episode_0000070.npz: missing member actions.npy" in p.stdout, p.stdout


def test_truncated_zip_with_skip_bad_gives_the_complete_frames(tool, tmp_path):
    """A download cut short: side files first (as they arrive), then the frames; --skip-bad writes the
    frames that arrived whole, exactly as from the folder a user would extract from it."""
    src = dataset_path("mini_D")
    files = sorted((p for p in src.rglob("*") if p.is_file()), key=lambda p: (p.suffix == ".npz", p.as_posix()))
    zp = tmp_path / "mini_D.zip"
    with zipfile.ZipFile(zp, "w", zipfile.ZIP_DEFLATED) as z:
        for p in files:
            z.write(p, f"mini_D/{p.relative_to(src).as_posix()}")
    with zipfile.ZipFile(zp) as z:
        infos = z.infolist()
    frames = [i for i in infos if i.filename.endswith(".npz")]
    cut_at = frames[len(frames) // 3].header_offset + 40  # inside a frame of training
    part = tmp_path / "part.zip"
    part.write_bytes(zp.read_bytes()[:cut_at])
    out = tmp_path / "strict"
    p = tool("convert", part, "--out", out, "--to", "calvin", check=False)
    assert p.returncode != 0 and "--skip-bad" in p.stderr and not out.exists()
    # The folder extracted from the members that arrived whole.
    ref_src = tmp_path / "extracted"
    with zipfile.ZipFile(zp) as z:
        for i in infos:
            if i.header_offset + 30 + len(i.filename.encode()) + i.compress_size <= cut_at:
                z.extract(i, ref_src)
    for keys in [[], ["--keys", "robot_obs,scene_obs,rgb_static"]]:
        got, ref = tmp_path / f"got{len(keys)}", tmp_path / f"ref{len(keys)}"
        tool("convert", part, "--out", got, "--to", "calvin", "--skip-bad", "--quiet", *keys)
        tool("convert", ref_src / "mini_D", "--out", ref, "--to", "calvin", "--skip-bad", "--quiet", *keys)
        fg, fr = files_of(got / "calvin"), files_of(ref / "calvin")
        assert fg.keys() == fr.keys() and all(fg[k] == fr[k] for k in fg)
        arrived = sorted(int(Path(i.filename).stem.split("_")[1]) for i in frames
                         if i.header_offset + 30 + len(i.filename.encode()) + i.compress_size <= cut_at)
        written = sorted(int(Path(k).stem.split("_")[1]) for k in fg if k.endswith(".npz"))
        in_episodes = [f for f in arrived if any(a <= f <= b for a, b in np.load(src / "training" / "ep_start_end_ids.npy"))]
        assert written == in_episodes and written
        ids = np.load(got / "calvin" / "training" / "ep_start_end_ids.npy").tolist()
        assert sum(b - a + 1 for a, b in ids) == len(written)
        assert tool("validate", got / "calvin", check=False).returncode == 0


STATE_KEYS = "robot_obs,scene_obs,actions,rel_actions"


def plain(v):
    """A loaded side-file value with OmegaConf's ListConfig (CALVIN's embeddings.npy) as a list."""
    if isinstance(v, dict):
        return {k: plain(x) for k, x in v.items()}
    if type(v).__name__ == "ListConfig":
        return [plain(x) for x in v]
    if isinstance(v, (list, tuple)):
        return type(v)(plain(x) for x in v)
    return v


def scene_of(split: Path):
    """Each episode's scene, by its (start, end)."""
    return {(a, b): sc for a, b, sc in episodes(split)}


def decoded_run(tool, kind, src: Path, tmp_path: Path, out: Path, *args):
    """`convert --to calvin` from our MCAP or Parquet of `src`, or from its zip through a pipe."""
    import subprocess
    from conftest import tool_path
    if kind == "pipe":
        zp = make_zip(src, tmp_path / f"{src.name}.zip", zipfile.ZIP_DEFLATED)
        with open(zp, "rb") as f:
            return subprocess.run([str(tool_path()), "convert", "-", "--out", str(out), "--to", "calvin", *args],
                                  stdin=f, capture_output=True, text=True, timeout=120)
    conv = tmp_path / "converted"
    if not (conv / kind).is_dir():
        tool("convert", src, "--out", conv, "--to", kind, "--quiet")
    return tool("convert", conv / kind, "--out", out, "--to", "calvin", *args, check=False)


@pytest.mark.parametrize("name", ["mini_D", "mini_ABC"])
@pytest.mark.parametrize("kind", ["mcap", "parquet", "pipe"])
@pytest.mark.parametrize("frames", ["all", "annotated"])
def test_decoded_sources_give_the_state_members(tool, tmp_path, name, kind, frames):
    """Our MCAP, our Parquet and a pipe hold the state vectors: --to calvin writes those, with
    the side files rebuilt from what the source keeps; every value equals the folder's run."""
    src = dataset_path(name)
    args = ["--keys", STATE_KEYS, "--frames", frames, "--quiet"]
    want, got = tmp_path / "want", tmp_path / "got"
    tool("convert", src, "--out", want, "--to", "calvin", *args)
    p = decoded_run(tool, kind, src, tmp_path, got, *args)
    assert p.returncode == 0, p.stderr
    w, g = want / "calvin", got / "calvin"
    assert sorted(x.name for x in g.iterdir()) == sorted(x.name for x in w.iterdir())
    for split in sorted(x.name for x in w.iterdir()):
        a, b = w / split, g / split
        frames_a = sorted(x.name for x in a.glob("episode_*.npz"))
        assert frames_a == sorted(x.name for x in b.glob("episode_*.npz")) and frames_a
        for f in frames_a:
            with np.load(a / f) as x, np.load(b / f) as y:
                assert y.files == x.files == STATE, f"{split}/{f}: members {y.files}"
                for k in x.files:
                    assert x[k].dtype == y[k].dtype == np.float64 and np.array_equal(x[k], y[k]), f"{f}:{k}"
        # Episodes: our MCAP and Parquet keep them sorted by first frame (CALVIN's file may not be).
        ids_a, ids_b = np.load(a / "ep_start_end_ids.npy"), np.load(b / "ep_start_end_ids.npy")
        assert ids_b.dtype == np.int64 and sorted(ids_b.tolist()) == sorted(ids_a.tolist())
        lens_b = np.load(b / "ep_lens.npy")
        assert lens_b.dtype == np.int64 and lens_b.tolist() == [e - s + 1 for s, e in ids_b.tolist()]
        # scene_info: every kept episode in the same scene as in the folder's run.
        assert (b / "scene_info.npy").is_file() == (a / "scene_info.npy").is_file()
        if (a / "scene_info.npy").is_file():
            assert scene_of(b) == scene_of(a)
        folders = ["lang_annotations"] if kind != "pipe" else sorted(x.name for x in a.glob("lang_*"))
        assert sorted(x.name for x in b.glob("lang_*")) == folders  # MCAP/Parquet keep --lang-folder's
        for folder in folders:
            for side in ["auto_lang_ann.npy", "embeddings.npy"]:
                assert (b / folder / side).is_file() == (a / folder / side).is_file(), f"{folder}/{side}"
                if (a / folder / side).is_file():
                    same(plain(load_obj(b / folder / side)), plain(load_obj(a / folder / side)), f"{split}/{folder}/{side}")
        if kind != "parquet" and (a / "statistics.yaml").is_file():  # Parquet does not keep it
            assert (b / "statistics.yaml").read_bytes() == (a / "statistics.yaml").read_bytes()
        if kind == "pipe":  # the side files arrive as they are: copied or rewritten as from the folder
            assert files_of(b).keys() == files_of(a).keys()
    v = tool("validate", g, check=False)
    assert v.returncode == 0, v.stdout + v.stderr


@pytest.mark.parametrize("kind", ["parquet", "pipe"])
def test_decoded_sources_refuse_members_they_lack(tool, tmp_path, kind):
    src = dataset_path("mini_D")
    for args, named in [([], "every member"), (["--keys", "robot_obs,rgb_static"], "rgb_static")]:
        out = tmp_path / "o"
        p = decoded_run(tool, kind, src, tmp_path, out, *args)
        what = "our Parquet" if kind == "parquet" else "an archive read from a pipe"
        if kind == "pipe" and not args:  # refused before the stream is read: what it lacks, named
            named = "also needs rgb_static"
        assert p.returncode != 0 and what in p.stderr and named in p.stderr, p.stderr
        assert f"--keys {','.join(['actions', 'rel_actions', 'robot_obs', 'scene_obs'])}" in p.stderr, p.stderr
        assert not out.exists(), "a refused run leaves no OUT"


@pytest.mark.parametrize("n", [2, 3])
@pytest.mark.parametrize("args", [[], ["--keys", "robot_obs,scene_obs,rgb_gripper", "--frames", "annotated"]])
def test_merged_shards_equal_the_single_run(tool, tmp_path, n, args):
    import json
    src = dataset_path("mini_D")
    single = tmp_path / "single"
    tool("convert", src, "--out", single, "--to", "calvin", "--quiet", *args)
    shards = tmp_path / "shards"
    for i in range(n):
        tool("convert", src, "--out", shards, "--to", "calvin", "--quiet", "--num-shards", n, "--shard-index", i, *args)
    per_shard = [sorted((shards / f"shard-{i:04d}-of-{n:04d}" / "calvin").rglob("*.npz")) for i in range(n)]
    assert all(per_shard) and sum(map(len, per_shard)) == len(list((single / "calvin").rglob("*.npz")))
    tool("merge", shards, "--out", tmp_path / "merged")
    a, b = files_of(single / "calvin"), files_of(tmp_path / "merged" / "calvin")
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a)
    ma = json.loads((single / "manifest.json").read_text())
    mb = json.loads((tmp_path / "merged" / "manifest.json").read_text())
    assert ma["files"] == mb["files"] and ma["calvin"] == mb["calvin"]


def test_the_output_zipped_reads_as_the_folder(tool, tmp_path):
    src = dataset_path("mini_ABC")
    out = tmp_path / "out"
    tool("convert", src, "--out", out, "--to", "calvin", "--quiet", "--keys", "robot_obs,scene_obs,actions,rel_actions",
         "--scenes", "A,C")
    zp = make_zip(out / "calvin", tmp_path / "calvin.zip", zipfile.ZIP_DEFLATED)
    assert tool("validate", zp, "--quiet", check=False).returncode == 0
    a = parquet_rows(tool, out / "calvin", tmp_path / "pa")
    b = parquet_rows(tool, zp, tmp_path / "pb")
    assert a.equals(b) and a.height == 100
    info = tool("info", zp).stdout
    assert "robot_obs" in info and "rgb_static" not in info, info


def test_validate_a_subset_with_an_unreadable_frame_names_only_that_frame(tool, tmp_path):
    out = tmp_path / "out"
    tool("convert", dataset_path("mini_D"), "--out", out, "--to", "calvin", "--keys", "robot_obs,scene_obs", "--quiet")
    f = out / "calvin" / "training" / "episode_0000071.npz"
    f.write_bytes(f.read_bytes()[:40])
    p = tool("validate", out / "calvin", check=False)
    assert p.returncode == 1 and p.stdout.strip().splitlines() and all(
        "episode_0000071.npz" in line for line in p.stdout.strip().splitlines()), p.stdout


def test_commands_given_out_read_its_calvin_folder(tool, tmp_path):
    out = tmp_path / "out"
    tool("convert", dataset_path("mini_D"), "--out", out, "--to", "calvin", "--quiet", "--frames", "annotated")
    assert tool("validate", out, "--quiet", check=False).returncode == 0
    a = tool("dump", out).stdout
    assert a == tool("dump", out / "calvin").stdout and a.count("\n") == len(list((out / "calvin").rglob("*.npz")))
