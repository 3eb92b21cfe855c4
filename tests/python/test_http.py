"""DATASET as an http:// URL of a zip (issue 36): read with range requests from a local server
(tests/python/range_server.py, 127.0.0.1, started and stopped here) that counts the bytes it
sends and the requests in flight, and misbehaves on demand. Every output from the URL must
equal the output from the same zip on disk; the byte shares and faults are checked against
the server's own counts.
"""

import json
import shutil
import subprocess
import zipfile
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from conftest import dataset_path, tool_path
from range_server import Server
from test_archives import (assert_same_output, make_archive, normalized_json, normalized_report,
                           run_all, source_names)


@pytest.fixture(autouse=True)
def own_cache(tmp_path, monkeypatch):
    """Every run's default cache under the test's folder, never the user's."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))


@pytest.fixture(scope="module")
def zips(tmp_path_factory):
    made = {}

    def get(name, kind="infozip"):
        if (name, kind) not in made:
            d = tmp_path_factory.mktemp(f"http-{name}-{kind}")
            made[(name, kind)] = make_archive(dataset_path(name), d / f"{name}.zip", kind)
        return made[(name, kind)]

    return get


def serve(zp: Path, tmp_path: Path) -> Server:
    """A server of a copy of `zp` (a test may change the file)."""
    d = tmp_path / f"srv-{zp.stem}"
    d.mkdir(exist_ok=True)
    copy = d / zp.name
    shutil.copyfile(zp, copy)
    return Server(copy)


def run(*args):
    return subprocess.run([str(tool_path()), *map(str, args)], capture_output=True, text=True)


def url_names(url):
    return [url + "/" + Path(url).stem, url]


@pytest.mark.parametrize("kind", ["infozip", "python_zip64_shuffled", "infozip_stored"])
def test_every_command_from_a_url_equals_the_zip_on_disk(tool, tmp_path, zips, kind):
    zp = zips("mini_D", kind)
    lerobot = shutil.which("ffmpeg") is not None and kind == "infozip"
    run_all(tool, zp, tmp_path / "zip", lerobot)
    with serve(zp, tmp_path) as srv:
        run_all(tool, srv.url, tmp_path / "url", lerobot)
        size = zp.stat().st_size
        # Each byte once: the cache serves every second read (an MCAP's state, then image pass).
        assert srv.stats.bytes <= 1.05 * size, (srv.stats, size)
    subs = source_names(zp) + url_names(srv.url)
    for d in ["convert", "windows", "stats", "split", "lerobot"]:
        assert_same_output(tmp_path / "zip" / d, tmp_path / "url" / d, subs)
    for f in ["validate.txt", "report/report.html"]:
        assert normalized_report(tmp_path / "zip" / f, subs) == normalized_report(tmp_path / "url" / f, subs)
    assert (tmp_path / "zip" / "dump.jsonl").read_text() == (tmp_path / "url" / "dump.jsonl").read_text()
    info_zip = normalized_json((tmp_path / "zip" / "info.json").read_bytes(), subs)
    info_url = normalized_json((tmp_path / "url" / "info.json").read_bytes(), subs)
    assert info_url == info_zip
    # The Parquet holds real rows, read from the URL.
    parts = sorted((tmp_path / "url" / "convert" / "parquet" / "frames").rglob("*.parquet"))
    assert sum(pq.ParquetFile(p).metadata.num_rows for p in parts) == 340


def test_info_fetches_a_small_share_and_requests_overlap(tmp_path, zips):
    """`info` reads the end records, the central directory and the side files; with 30 ms per
    request, a conversion keeps several requests in flight."""
    zp = zips("sim_sample")
    size = zp.stat().st_size
    with serve(zp, tmp_path) as srv:
        p = run("info", srv.url, "--json", "--cache", tmp_path / "c1")
        assert p.returncode == 0, p.stderr
        info = json.loads(p.stdout)
        assert info["archive"]["members"] == len(zipfile.ZipFile(zp).infolist())
        share = srv.stats.bytes / size
        assert share < 0.05, (srv.stats, size)
        srv.knobs.latency = 0.03
        srv.stats.max_in_flight = 0
        p = run("convert", srv.url, "--to", "parquet", "--out", tmp_path / "out", "-q",
                "--cache", tmp_path / "c2")
        assert p.returncode == 0, p.stderr
        assert srv.stats.max_in_flight >= 4, srv.stats
    ref = tmp_path / "ref"
    assert run("convert", zp, "--to", "parquet", "--out", ref, "-q").returncode == 0
    assert_same_output(ref, tmp_path / "out", source_names(zp) + url_names(srv.url))


@pytest.mark.parametrize("multirange", [True, False])
def test_state_prefix_reads_a_few_percent_and_the_same_tables(tmp_path, zips, multirange):
    """CALVIN-sized frames (the simulator sample, deflated as a release is): the state tables
    from the first bytes of each frame; in multi-range requests where the server answers them
    (one request per frame where it does not)."""
    zp = zips("sim_sample")
    size = zp.stat().st_size
    frames = sum(1 for n in zipfile.ZipFile(zp).namelist() if n.endswith(".npz"))
    ref = tmp_path / "ref"
    assert run("convert", zp, "--to", "parquet", "--out", ref, "-q").returncode == 0
    with serve(zp, tmp_path) as srv:
        srv.knobs.multirange = multirange
        p = run("convert", srv.url, "--to", "parquet", "--state-prefix", "--out", tmp_path / "out", "-q")
        assert p.returncode == 0, p.stderr
        share = srv.stats.bytes / size
    assert share < 0.03, (srv.stats, size)
    if multirange:
        assert srv.stats.multi_requests > 0 and srv.stats.requests < frames / 2, (srv.stats, frames)
    else:
        assert srv.stats.multi_requests == 0 and srv.stats.requests >= frames, (srv.stats, frames)
    assert_same_output(ref, tmp_path / "out", source_names(zp) + url_names(srv.url))


def test_state_prefix_falls_back_to_the_whole_member(tmp_path):
    """Frames whose npz holds its images first (numpy-written, another writer's order): the state
    members are not in the prefix, so each member is read whole, and the tables are the same."""
    import numpy as np
    src = dataset_path("mini_D")
    root = tmp_path / "mini_D"
    shutil.copytree(src, root)
    rng = np.random.default_rng(36)
    moved = sorted(root.rglob("episode_*.npz"))[::3]
    for f in moved:
        with np.load(f) as z:
            d = {k: z[k] for k in z.files}
        # A camera image that does not compress, first: the state members lie ~120 KB in.
        d["rgb_static"] = rng.integers(0, 256, d["rgb_static"].shape, dtype=np.uint8)
        order = sorted(d, key=lambda k: (not k.startswith(("rgb", "depth")), k))
        np.savez_compressed(f, **{k: d[k] for k in order})
    zp = make_archive(root, tmp_path / "mini_D.zip", "infozip")
    ref = tmp_path / "ref"
    assert run("convert", zp, "--to", "parquet", "--out", ref, "-q").returncode == 0
    with serve(zp, tmp_path) as srv:
        p = run("convert", srv.url, "--to", "parquet", "--state-prefix", "--out", tmp_path / "out", "-q")
        assert p.returncode == 0, p.stderr
    # Those frames were read whole (their noise alone is 120 KB each).
    assert srv.stats.bytes > len(moved) * 120_000, (srv.stats, len(moved))
    assert_same_output(ref, tmp_path / "out", source_names(zp) + url_names(srv.url))


def test_a_killed_run_resumes_from_its_cache(tmp_path, zips):
    zp = zips("mini_D")
    size = zp.stat().st_size
    ref = tmp_path / "ref"
    assert run("convert", zp, "--to", "parquet,mcap", "--out", ref, "-q").returncode == 0
    with serve(zp, tmp_path) as srv:
        srv.knobs.throttle = 600 << 10
        cmd = [str(tool_path()), "convert", srv.url, "--to", "parquet,mcap", "--out", str(tmp_path / "out"),
               "-q", "--connections", "2"]
        p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        import time
        while srv.stats.bytes < size // 2 and p.poll() is None:
            time.sleep(0.01)
        p.kill()
        p.wait()
        first = srv.stats.bytes
        assert first < size, "the run ended before it was killed"
        # SIGKILL leaves the run's staging folder (docs/reliability.md), no output in OUT.
        assert not (tmp_path / "out" / "manifest.json").exists()
        srv.knobs.throttle = 0
        p = subprocess.run(cmd, capture_output=True, text=True)
        assert p.returncode == 0, p.stderr
        total = srv.stats.bytes
    assert total <= 1.35 * size, (first, total, size)
    assert_same_output(ref, tmp_path / "out", source_names(zp) + url_names(srv.url))


def faulty(tmp_path, zp, knob, value, *extra, out="out"):
    with serve(zp, tmp_path) as srv:
        setattr(srv.knobs, knob, value)
        p = run("convert", srv.url, "--to", "parquet", "--out", tmp_path / out, "-q", *extra)
    return srv, p


@pytest.mark.parametrize("knob,value", [("fail_first", 3), ("cut_first", 3)])
def test_transient_faults_are_retried_to_the_same_output(tmp_path, zips, knob, value):
    zp = zips("mini_D")
    ref = tmp_path / "ref"
    assert run("convert", zp, "--to", "parquet", "--out", ref, "-q").returncode == 0
    if knob == "cut_first":
        # Bodies cut after 1000 bytes: the rest is asked again from where each stopped.
        with serve(zp, tmp_path) as srv:
            srv.knobs.cut_after = 1000
            srv.knobs.cut_first = value
            p = run("convert", srv.url, "--to", "parquet", "--out", tmp_path / "out", "-q")
    else:
        srv, p = faulty(tmp_path, zp, knob, value)
    assert p.returncode == 0, p.stderr
    assert_same_output(ref, tmp_path / "out", source_names(zp) + url_names(srv.url))


@pytest.mark.parametrize("knob,value,says", [
    ("missing", True, "HTTP 404 Not Found"),
    ("ignore_range", True, "ignores Range requests"),
    ("fail_first", 1000, "HTTP 503 Service Unavailable (6 attempts)"),
    ("change_after", 300_000, "changed on the server during the run"),
])
def test_faults_that_cannot_be_retried_fail_naming_the_url(tmp_path, zips, knob, value, says):
    zp = zips("mini_D")
    srv, p = faulty(tmp_path, zp, knob, value)
    assert p.returncode != 0 and says in p.stderr and srv.url in p.stderr, p.stderr
    assert "panicked" not in p.stderr
    assert not (tmp_path / "out").exists(), "nothing written on failure"


def test_redirects_are_followed(tmp_path, zips):
    zp = zips("mini_D")
    with serve(zp, tmp_path) as srv:
        srv.knobs.redirect = "/old/mini_D.zip"
        old = srv.url.replace("/mini_D.zip", "/old/mini_D.zip")
        p = run("info", old, "--json")
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["archive"]["members"] == len(zipfile.ZipFile(zp).infolist())


def one_annotation(src: Path, dest: Path) -> Path:
    """`src`'s training split with only its shortest language annotation (auto_lang_ann.npy
    rewritten by numpy): an annotated subset that is a fraction of the frames (CALVIN's is a
    third)."""
    import numpy as np
    shutil.copytree(src, dest, ignore=lambda d, names: ["validation"] if Path(d) == src else [])
    for f in dest.glob("*/lang_annotations/auto_lang_ann.npy"):
        d = np.load(f, allow_pickle=True).item()
        i = min(range(len(d["info"]["indx"])), key=lambda k: int(d["info"]["indx"][k][1] - d["info"]["indx"][k][0]))
        d["language"] = {k: v[i:i + 1] for k, v in d["language"].items()}
        d["info"]["indx"] = d["info"]["indx"][i:i + 1]
        np.save(f, d, allow_pickle=True)
    return dest


@pytest.mark.parametrize("name", ["mini_D", "sim_sample"])
def test_to_calvin_and_rlds_from_a_url_equal_the_zip(tool, tmp_path, zips, name):
    """The newer outputs from a URL: `--to calvin` whole and as an annotated `--keys` subset, and
    `--to rlds`, equal to the zip's. On CALVIN-sized frames (the simulator sample with one
    annotation kept) the subset fetches little more than its frames' members (<= 1.1x their
    compressed bytes + 5 % of the archive), announced ahead.
    (mini_D's 3 KB frames lie closer than the reader's 64 KiB gap: their ranges merge with the
    frames between them, so its share says little.)"""
    import sys
    sys.path.insert(0, str(Path(__file__).parent))
    from test_calvin_out import expected
    if name == "sim_sample":
        src = one_annotation(dataset_path(name), tmp_path / "src" / "calvin_sim_sample")
        zp = make_archive(src, tmp_path / "sim.zip", "infozip")
    else:
        src, zp = dataset_path(name), zips(name)
    keys = "rgb_static,actions,rel_actions,robot_obs,scene_obs"
    cases = [("whole", ["--to", "calvin"]),
             ("subset", ["--to", "calvin", "--keys", keys, "--frames", "annotated"]),
             ("rlds", ["--to", "rlds"])]
    for what, args in cases:
        tool("convert", zp, "--out", tmp_path / "zip" / what, *args, "--quiet")
    for what, args in cases:
        with serve(zp, tmp_path) as srv:
            p = run("convert", srv.url, "--out", tmp_path / "url" / what, *args, "--quiet")
            assert p.returncode == 0, p.stderr
            stats = srv.stats
        assert_same_output(tmp_path / "zip" / what, tmp_path / "url" / what, source_names(zp) + url_names(srv.url))
        if what == "subset" and name == "sim_sample":
            kept = {(s, f) for s in ("training", "validation") if (src / s / "ep_start_end_ids.npy").is_file()
                    for f in expected(src / s, "annotated")[0]}
            with zipfile.ZipFile(zp) as z:
                members = [i for i in z.infolist() if i.filename.endswith(".npz")]
                frames = sum(i.compress_size + 30 + len(i.filename) for i in members
                             if (i.filename.split("/")[-2], int(i.filename[-11:-4])) in kept)
            size = zp.stat().st_size
            assert 0 < len(kept) < 0.6 * len(members), (len(kept), len(members))
            assert stats.bytes <= 1.1 * frames + 0.05 * size, (stats, frames, size)
            # announced ahead: about a request a frame (each ~240 KB), not the 4 a frame of reading
            # its members one at a time (276 here before `--to calvin` announced its windows)
            assert stats.requests <= 1.1 * len(kept) + 10, (stats, len(kept))
