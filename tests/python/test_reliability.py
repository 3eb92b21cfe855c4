"""Reliability (docs/reliability.md): no hang, no panic, no giant allocation, no partial or corrupt
output, on hostile input and under faults (kills, signals, a full disk, two runs into one OUT).

Every case runs the real binary on a copy of a numpy-written fixture, broken the way real use
breaks it, with a timeout and an address-space cap, and compares OUT byte for byte before and after.
"""

import hashlib
import json
import os
import random
import resource
import shutil
import signal
import subprocess
import time
import zipfile
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from mcap.reader import make_reader

from conftest import FIXTURES, tool_path

EXE = str(tool_path())
MINI = FIXTURES / "mini_D"
AS_CAP = 2 << 30  # address space per run: a giant allocation fails instead of eating the machine
RSS_MAX_KB = 1 << 20  # 1 GiB


class Run:
    def __init__(self, rc, out, err, rss_kb, secs, timed_out):
        self.rc, self.out, self.err, self.rss_kb, self.secs, self.timed_out = rc, out, err, rss_kb, secs, timed_out


def _cap():
    resource.setrlimit(resource.RLIMIT_AS, (AS_CAP, AS_CAP))


def run(*args, timeout=30, cwd=None):
    """Run calvin-tool; its own peak RSS comes from wait4 (not the test process's children total)."""
    t0 = time.monotonic()
    p = subprocess.Popen([EXE, *map(str, args)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         preexec_fn=_cap, cwd=cwd)
    # Drain pipes in the background so a chatty run cannot block on a full pipe.
    import threading
    bufs = {"out": b"", "err": b""}

    def drain(stream, key):
        bufs[key] = stream.read()

    ts = [threading.Thread(target=drain, args=(p.stdout, "out")), threading.Thread(target=drain, args=(p.stderr, "err"))]
    for t in ts:
        t.start()
    timed_out = False
    while True:
        pid, status, ru = os.wait4(p.pid, os.WNOHANG)
        if pid:
            break
        if time.monotonic() - t0 > timeout:
            timed_out = True
            p.kill()
            pid, status, ru = os.wait4(p.pid, 0)
            break
        time.sleep(0.005)
    p.returncode = os.waitstatus_to_exitcode(status)
    for t in ts:
        t.join()
    return Run(p.returncode, bufs["out"].decode(errors="replace"), bufs["err"].decode(errors="replace"),
               ru.ru_maxrss, time.monotonic() - t0, timed_out)


def tree(out: Path, lock=False):
    """Every file below OUT (the lock file aside unless `lock`) with its hash: the state a failed
    run must keep."""
    if not out.exists():
        return None
    got = {}
    for p in sorted(out.rglob("*")):
        if p.is_file() and (lock or p.name != ".calvin-tool.lock"):
            got[str(p.relative_to(out))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return got


def staging_left(out: Path):
    return [p.name for p in out.parent.iterdir() if "calvin-tool-staging" in p.name]


def assert_clean_failure(r, out, before, what):
    assert not r.timed_out, f"{what}: hang ({r.secs:.1f} s)\n{r.err}"
    assert r.rc in (1, 2), f"{what}: exit {r.rc}\n{r.err}"
    assert "panicked" not in r.err and "internal error" not in r.err, f"{what}: {r.err}"
    assert r.err.startswith("error: ") or "error:" in r.err, f"{what}: {r.err}"
    assert tree(out) == before, f"{what}: OUT changed by a failed run"
    assert not staging_left(out), f"{what}: staging left: {staging_left(out)}"


def assert_valid_output(out: Path):
    """A manifest whose every file exists with its stated size; MCAP CRCs good; Parquet readable."""
    m = json.loads((out / "manifest.json").read_text())
    assert m["files"], m
    for f in m["files"]:
        p = out / f["path"]
        assert p.stat().st_size == f["bytes"], f
        if p.suffix == ".mcap":
            with open(p, "rb") as fh:
                n = sum(1 for _ in make_reader(fh, validate_crcs=True).iter_messages())
            assert n > 0
        elif p.suffix == ".parquet":
            assert pq.read_metadata(p).num_rows == f["rows"]


@pytest.fixture
def data(tmp_path):
    d = tmp_path / "ds"
    shutil.copytree(MINI, d)
    return d


def first_frames(ds: Path):
    """(split, first frame id) of every recording, from ep_start_end_ids.npy."""
    for split in ("training", "validation"):
        for s, e in np.load(ds / split / "ep_start_end_ids.npy"):
            yield split, int(s), int(e)


def frame(ds, split, i):
    return ds / split / f"episode_{i:07d}.npz"


# --- the deadlock: a bad frame at or near a recording's start --------------------------------

def test_truncated_or_missing_frame_near_a_recording_start_is_an_error_not_a_hang(data, tmp_path):
    cases = 0
    for split, s, _ in first_frames(data):
        for k in (0, 1, 2):
            f = frame(data, split, s + k)
            keep = f.read_bytes()
            for how in ("truncate", "remove"):
                if how == "truncate":
                    f.write_bytes(keep[:1000])
                else:
                    f.unlink()
                out = tmp_path / f"out-{split}-{s}-{k}-{how}"
                r = run("convert", data, "--out", out, timeout=20)
                assert_clean_failure(r, out, None, f"{f.name} {how}")
                assert f.name in r.err, r.err
                assert ("missing frame file" if how == "remove" else "not a readable npz") in r.err, r.err
                f.write_bytes(keep)
                cases += 1
    assert cases == 5 * 3 * 2


# --- lying episode ranges --------------------------------------------------------------------

@pytest.mark.parametrize("end", [2**63 - 1, 2**40, 5 * 10**7])
def test_a_huge_episode_end_is_a_quick_clear_error(data, tmp_path, end):
    # validation: scene D throughout and no scene_info.npy, so the range itself is what's wrong
    p = data / "validation" / "ep_start_end_ids.npy"
    ids = np.load(p)
    last = int(np.argmax(ids[:, 0]))
    ids[last, 1] = end
    np.save(p, ids)
    start = int(ids[last, 0])
    for cmd in (["convert"], ["convert", "--to", "parquet"], ["windows"], ["stats"]):
        out = tmp_path / ("out-" + "-".join(cmd[1:]) + cmd[0])
        r = run(*cmd, data, "--out", out, timeout=5)
        assert_clean_failure(r, out, None, f"{cmd} end={end}")
        assert r.secs < 5 and r.rss_kb < 500 * 1024, (cmd, r.secs, r.rss_kb)
        assert "missing frame file (and the" in r.err and f"through episode_{end:07d}.npz" in r.err, r.err
    r = run("validate", data, "--quiet", timeout=5)
    assert r.rc == 1 and r.secs < 5 and r.rss_kb < 500 * 1024, (r.rc, r.secs, r.rss_kb, r.err)
    assert len(r.out.splitlines()) < 20, r.out[:2000]
    first_missing = start + 70  # the validation recording [190, 259] has its 70 files
    assert f"episode_{first_missing:07d}.npz: missing frame file (and the {end - first_missing} frames after it" in r.out, r.out
    r = run("info", data, "--json", timeout=5)
    assert r.rc == 0 and "panicked" not in r.err, r.err
    assert r.rss_kb < 500 * 1024


# --- two runs into one OUT -------------------------------------------------------------------

def lock_pid(out: Path):
    """The pid holding the flock on OUT's lock file, from Linux's /proc/locks (the file is empty)."""
    try:
        st = (out / ".calvin-tool.lock").stat()
        text = Path("/proc/locks").read_text()
    except OSError:
        return 0
    want = (os.major(st.st_dev), os.minor(st.st_dev), st.st_ino)
    for line in text.splitlines():
        f = line.split()
        if len(f) > 5 and f[1] == "FLOCK":
            maj, mn, ino = f[5].split(":")
            if (int(maj, 16), int(mn, 16), int(ino)) == want:
                return int(f[4])
    return 0


def start(*args):
    return subprocess.Popen([EXE, *map(str, args)], stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def wait_for_lock(p, out, deadline=10):
    t0 = time.monotonic()
    while lock_pid(out) != p.pid:
        assert p.poll() is None, f"run ended before taking the lock: {p.communicate()[1]}"
        assert time.monotonic() - t0 < deadline
        time.sleep(0.001)


def start_held(flag, *args):
    """A run that stages its output, then holds OUT's lock until `flag` exists (the fault hook
    CALVIN_TOOL_FAULT=wait:FILE): live and locked for as long as the test needs, no sleeps."""
    env = dict(os.environ, CALVIN_TOOL_FAULT=f"wait:{flag}")
    return subprocess.Popen([EXE, *map(str, args)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)


def test_ten_concurrent_pairs_one_wins_the_other_gets_the_lock_error(tmp_path):
    out = tmp_path / "out"
    for trial in range(10):
        flag = tmp_path / f"go{trial}"
        a = start_held(flag, "convert", MINI, "--out", out, "--force", "--tactile", "--quiet")
        wait_for_lock(a, out)
        b = start("convert", MINI, "--out", out, "--force", "--tactile", "--quiet")
        eb = b.communicate(timeout=60)[1].decode()
        assert a.poll() is None, "a finished before b tried the lock"
        flag.touch()
        ea = a.communicate(timeout=60)[1].decode()
        assert a.returncode == 0, ea
        assert b.returncode == 2, (trial, eb)
        assert f"another calvin-tool is writing OUT (pid {a.pid})" in eb, eb
        assert_valid_output(out)
        assert not staging_left(out)


# --- kills and signals -----------------------------------------------------------------------

def good_output(tmp_path, name="out"):
    out = tmp_path / name
    r = run("convert", MINI, "--out", out, "--tactile", "--quiet")
    assert r.rc == 0, r.err
    return out


def test_sigkill_mid_run_leaves_the_old_output_and_a_rerun_equals_a_clean_run(tmp_path):
    out = good_output(tmp_path)
    before = tree(out)
    # Held at its commit (the output staged, OUT locked): the kill lands on a live run.
    p = start_held(tmp_path / "never", "convert", MINI, "--out", out, "--force", "--tactile", "--quiet")
    wait_for_lock(p, out)
    t0 = time.monotonic()
    while not staging_left(out):
        assert p.poll() is None and time.monotonic() - t0 < 30
        time.sleep(0.005)
    p.kill()
    p.wait()
    assert p.returncode == -signal.SIGKILL, "the run was not alive when it was killed"
    assert tree(out) == before
    r = run("convert", MINI, "--out", out, "--force", "--tactile", "--quiet")
    assert r.rc == 0, r.err
    assert tree(out) == before, "a rerun after a kill differs from a clean run"
    assert not staging_left(out), "the next run removes a killed run's staging folder"


@pytest.mark.parametrize("sig,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_sigint_and_sigterm_clean_up_and_exit_128_plus_signal(tmp_path, sig, code):
    out = good_output(tmp_path)
    before = tree(out)
    p = start("convert", MINI, "--out", out, "--force", "--tactile", "--quiet")
    wait_for_lock(p, out)
    p.send_signal(sig)
    err = p.communicate(timeout=20)[1].decode()
    assert p.returncode == code, err
    assert f"interrupted by {signal.Signals(sig).name}" in err, err
    assert tree(out) == before
    assert not staging_left(out)
    # and into a fresh OUT: nothing at all is left
    fresh = tmp_path / "fresh"
    p = start("convert", MINI, "--out", fresh, "--tactile", "--quiet")
    wait_for_lock(p, fresh)
    p.send_signal(sig)
    p.communicate(timeout=20)
    assert p.returncode == code and not fresh.exists() and not staging_left(fresh)


def ffmpegs_under(path):
    """Live ffmpeg processes whose command line names a path below `path`."""
    found = []
    for c in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            cmd = c.read_bytes().decode(errors="replace")
        except OSError:
            continue
        if "ffmpeg" in cmd and str(path) in cmd:
            found.append(c.parent.name)
    return found


def test_sigint_during_a_video_export_stops_ffmpeg_and_leaves_nothing(tmp_path):
    if not shutil.which("ffmpeg"):
        pytest.skip("ffmpeg not on PATH (.ci/run installs Debian's ffmpeg)")
    out = tmp_path / "fresh"
    # AV1 at a slow preset: many seconds of encoding for mini_D, so the signal lands mid-episode
    p = start("convert", MINI, "--out", out, "--to", "lerobot", "--video-preset", "6", "--quiet")
    wait_for_lock(p, out)
    # The signal lands while an encoder runs: wait for an ffmpeg writing under tmp_path.
    t0 = time.monotonic()
    while not ffmpegs_under(tmp_path):
        assert p.poll() is None, "finished before any encoder started"
        assert time.monotonic() - t0 < 60
        time.sleep(0.01)
    p.send_signal(signal.SIGINT)
    err = p.communicate(timeout=20)[1].decode()
    assert p.returncode == 130 and "interrupted by SIGINT" in err, err
    assert "stopped by force" not in err, "stopped by the 5 s fallback, not by the run itself"
    assert not out.exists() and not staging_left(out)
    # no ffmpeg left behind writing into the staging folder
    left = []
    for c in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            if str(tmp_path) in c.read_bytes().decode(errors="replace"):
                left.append(c.parent.name)
        except OSError:
            pass
    assert not left, f"processes still writing under {tmp_path}: {left}"


def test_outputs_are_byte_identical_across_reruns_and_thread_counts(tmp_path):
    trees = {}
    for threads in ("1", "2", "3", "16", "2"):
        out = tmp_path / f"t{threads}-{len(trees)}"
        env = dict(os.environ, RAYON_NUM_THREADS=threads)
        p = subprocess.run([EXE, "convert", MINI, "--out", out, "--tactile", "--quiet"], env=env,
                           capture_output=True, text=True)
        assert p.returncode == 0, p.stderr
        for args, sub in ((["windows", "--unlabeled-len", "32", "--stride", "16"], "w"), (["stats"], "s"),
                          (["convert", "--to", "lerobot", "--images", "none"], "l")):
            p = subprocess.run([EXE, args[0], MINI, "--out", out / sub, *args[1:], "--quiet"], env=env,
                               capture_output=True, text=True)
            assert p.returncode == 0, p.stderr
        t = tree(out, lock=True)
        assert ".calvin-tool.lock" in t and "l/.calvin-tool.lock" in t
        # the manifest names its source and nothing that varies: compare every file, lock included
        trees[f"{threads}-{len(trees)}"] = t
    first = next(iter(trees.values()))
    assert len(first) > 20
    for k, t in trees.items():
        assert t == first, f"RAYON_NUM_THREADS={k} differs"


# --- a full disk -----------------------------------------------------------------------------

@pytest.fixture
def small_disk(tmp_path):
    mnt = tmp_path / "small"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=200k", "tmpfs", str(mnt)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here (needs root): {r.stderr.strip()}")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], check=False)


LEROBOT_LOSSLESS = ["--video-codec", "libx264rgb", "--video-crf", "0", "--video-pix-fmt", "rgb24"]
FULL_DISK_RUNS = {
    "parquet": ["--to", "parquet"],
    "mcap": ["--to", "mcap"],
    "lerobot": ["--to", "lerobot", "--images", "none"],
    # ffmpeg itself meets the full disk: its failure is ours, naming the mp4
    "lerobot-videos": ["--to", "lerobot", *LEROBOT_LOSSLESS],
}


@pytest.mark.parametrize("to", list(FULL_DISK_RUNS))
def test_a_full_disk_says_no_space_and_leaves_nothing(small_disk, to):
    if to == "lerobot-videos" and not shutil.which("ffmpeg"):
        pytest.skip("ffmpeg not on PATH (.ci/run installs Debian's ffmpeg)")
    out = small_disk / "out"
    r = run("convert", MINI, "--out", out, *FULL_DISK_RUNS[to], "--quiet", timeout=30)
    assert_clean_failure(r, out, None, f"ENOSPC {to}")
    assert "No space left on device" in r.err, r.err
    assert str(small_disk) in r.err, r.err  # names the file on the full disk
    assert not out.exists()
    assert list(small_disk.iterdir()) == []


# --- --force over a good output --------------------------------------------------------------

def test_force_with_a_corrupt_frame_keeps_the_good_output(data, tmp_path):
    out = tmp_path / "out"
    r = run("convert", data, "--out", out, "--quiet")
    assert r.rc == 0, r.err
    mine = out / "parquet" / "my_notes.txt"
    mine.write_text("a user's file inside parquet/")
    before = tree(out)
    f = frame(data, "training", 120)
    f.write_bytes(f.read_bytes()[:-300])
    r = run("convert", data, "--out", out, "--force", "--quiet")
    assert_clean_failure(r, out, before, "--force with a corrupt frame")
    assert "episode_0000120.npz" in r.err
    # a successful --force replaces calvin-tool's files only
    shutil.copy(MINI / "training" / "episode_0000120.npz", f)
    r = run("convert", data, "--out", out, "--force", "--to", "parquet", "--quiet")
    assert r.rc == 0, r.err
    assert mine.read_text().startswith("a user's file")
    # --force replaces the targets the run writes (issue 26): the earlier MCAP stays, still listed
    assert {k for k in tree(out) if k.startswith("mcap/")} == {k for k in before if k.startswith("mcap/")}
    assert json.loads((out / "manifest.json").read_text())["kept_from_earlier_run"]["outputs"] == ["mcap"]
    assert_valid_output(out)


def test_force_never_replaces_the_dataset_it_reads(tmp_path):
    out = good_output(tmp_path)
    before = tree(out)
    r = run("convert", out / "mcap", "--out", out, "--to", "parquet", "--images", "none", "--force")
    assert r.rc == 2 and "is part of OUT's own convert output" in r.err, r.err
    assert tree(out) == before
    # into another OUT it is fine
    r = run("convert", out / "mcap", "--out", tmp_path / "other", "--to", "parquet", "--quiet")
    assert r.rc == 0, r.err


def test_without_force_an_earlier_output_is_refused_by_every_command(tmp_path):
    out = tmp_path / "out"
    for args in (["convert", MINI], ["windows", MINI, "--unlabeled-len", "32"], ["stats", MINI],
                 ["split", MINI, "--n", "1", "--allow-short"]):
        r = run(*args, "--out", out, "--quiet")
        assert r.rc == 0, (args, r.err)
        before = tree(out)
        r = run(*args, "--out", out)
        assert r.rc == 2 and "use --force" in r.err, (args, r.err)
        assert tree(out) == before
        r = run(*args, "--out", out, "--force")
        assert r.rc == 0, (args, r.err)


# --- side files ------------------------------------------------------------------------------

@pytest.mark.parametrize("text", [b"robot_obs: [1, 2\n", b"\xff\xfe\x00garbage", b"scene_obs:\n  mean: 3\n"])
def test_an_unparseable_statistics_yaml_is_reported_by_validate_and_warned_by_convert(data, tmp_path, text):
    (data / "training" / "statistics.yaml").write_bytes(text)
    r = run("validate", data, "--quiet")
    assert r.rc == 1, r.err
    assert "training/statistics.yaml: not CALVIN's statistics structure" in r.out, r.out
    out = tmp_path / "out"
    r = run("convert", data, "--out", out, "--to", "parquet")
    assert r.rc == 0, r.err
    assert "warning: " in r.err and "statistics.yaml" in r.err, r.err


# --- --skip-bad ------------------------------------------------------------------------------

def test_skip_bad_cuts_recordings_around_bad_frames_and_reports_them(data, tmp_path):
    f = frame(data, "training", 100)
    f.write_bytes(f.read_bytes()[:2000])
    frame(data, "training", 300).unlink()
    r = run("convert", data, "--out", tmp_path / "strict", "--to", "parquet")
    assert r.rc == 2 and "episode_0000300.npz: missing frame file" in r.err, r.err

    out = tmp_path / "out"
    r = run("convert", data, "--out", out, "--skip-bad", "--quiet")
    assert r.rc == 0, r.err
    assert "--skip-bad left out" in r.err
    probs = json.loads((out / "problems.json").read_text())
    bad = {(p["first_frame"], p["last_frame"]) for p in probs["problems"] if p["kind"] == "frames"}
    assert bad == {(100, 100), (300, 300)}, probs
    assert probs["frames_left_out"] == 2
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["problems"] == probs["problems"]
    frames = pq.read_table(out / "parquet" / "frames" / "split=training").to_pydict()
    assert 100 not in frames["frame"] and 300 not in frames["frame"]
    assert len(frames["frame"]) == 200 - 2
    eps = pq.read_table(out / "parquet" / "episodes.parquet").to_pydict()
    spans = sorted((a, b) for a, b, s in zip(eps["first_frame"], eps["last_frame"], eps["split"]) if s == "training")
    assert spans == [(70, 99), (101, 149), (150, 189), (260, 299), (301, 339)], spans
    # Every diff restarts at a cut: the first frame of each new episode has zero scene diffs.
    anns = pq.read_table(out / "parquet" / "annotations.parquet").to_pydict()
    for s, e in zip(anns["first_frame"], anns["last_frame"]):
        assert not (s <= 100 <= e or s <= 300 <= e), (s, e)
    assert_valid_output(out)

    w = tmp_path / "w"
    r = run("windows", data, "--out", w, "--skip-bad", "--unlabeled-len", "16", "--stride", "8", "--quiet")
    assert r.rc == 0, r.err
    for kind in ("labeled", "unlabeled"):
        idx = pq.read_table(w / "windows" / "training" / f"{kind}_index.parquet").to_pydict()
        assert idx["first_frame"], kind
        for a, b in zip(idx["first_frame"], idx["last_frame"]):
            assert not (a <= 100 <= b or a <= 300 <= b), (kind, a, b)
    assert json.loads((w / "windows" / "problems.json").read_text())["frames_left_out"] == 2

    s = tmp_path / "s"
    r = run("stats", data, "--out", s, "--skip-bad", "--quiet")
    assert r.rc == 0, r.err
    st = json.loads((s / "stats.json").read_text())
    assert st["frames"] == 198 and st["columns"]["tcp_pos_x"]["count"] == 198


# --- mutation fuzzing of the whole binary ----------------------------------------------------

# Every side file of mini_D (training and validation).
SIDE = ["ep_start_end_ids.npy", "ep_lens.npy", "scene_info.npy", "statistics.yaml",
        "lang_annotations/auto_lang_ann.npy", "lang_clip_ViTB32/auto_lang_ann.npy"]
VAL_SIDE = ["ep_start_end_ids.npy", "ep_lens.npy", "statistics.yaml", "lang_annotations/auto_lang_ann.npy",
            "lang_annotations/embeddings.npy", "lang_clip_ViTB32/auto_lang_ann.npy"]


def mutate_bytes(rng, data: bytes, lo=0, hi=None):
    b = bytearray(data)
    hi = len(b) if hi is None else min(hi, len(b))
    how = rng.choice(["flip", "flip", "byte", "truncate", "zero", "insert", "int"])
    if hi <= lo:
        return bytes(b[: rng.randrange(len(b) + 1)])
    if how == "flip":
        for _ in range(rng.randint(1, 4)):
            k = rng.randrange(lo, hi)
            b[k] ^= 1 << rng.randrange(8)
    elif how == "byte":
        b[rng.randrange(lo, hi)] = rng.choice([0, 0xFF, 0x7F, 0x80, rng.randrange(256)])
    elif how == "truncate":
        del b[rng.randrange(lo, hi):]
    elif how == "zero":
        k = rng.randrange(lo, hi)
        b[k:k + rng.randint(1, 64)] = bytes(len(b[k:k + 64]))[: len(b[k:k + rng.randint(1, 64)])]
    elif how == "insert":
        k = rng.randrange(lo, hi)
        b[k:k] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 16)))
    else:  # a field set to an extreme little-endian integer
        k = rng.randrange(lo, max(lo + 1, hi - 8))
        v = rng.choice([0, 1, 2**31 - 1, 2**32 - 1, 2**63 - 1, 2**64 - 1])
        b[k:k + 8] = v.to_bytes(8, "little")[: len(b[k:k + 8])]
    return bytes(b)


def zip_regions(data: bytes, path: Path):
    """Byte ranges of the zip structure numpy wrote: local headers, member data, central directory."""
    out = []
    with zipfile.ZipFile(path) as z:
        infos = z.infolist()
        for i in infos:
            h = i.header_offset
            out.append(("local header", h, h + 30 + len(i.filename) + 20))
            out.append(("data " + i.filename, h + 30 + len(i.filename) + 20, h + 30 + len(i.filename) + 20 + i.compress_size))
        cd = data.rfind(b"PK\x01\x02", 0, len(data))
        first_cd = min((data.find(b"PK\x01\x02"),), default=cd)
        out.append(("central directory", first_cd, len(data) - 22))
        out.append(("end records", max(0, len(data) - 120), len(data)))
    return out


def mutate_npy_member(rng, path: Path):
    """Re-zip an npz with one member's npy header or payload mutated (numpy wrote the rest)."""
    z = np.load(path)
    members = {k: z[k] for k in z.files}
    victim = rng.choice(sorted(members))
    import io
    buf = io.BytesIO()
    np.lib.format.write_array(buf, members[victim])
    raw = buf.getvalue()
    hlen = 10 + int.from_bytes(raw[8:10], "little")
    raw = mutate_bytes(rng, raw, 0, hlen) if rng.random() < 0.7 else mutate_bytes(rng, raw, hlen)
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zo:
        for k, v in members.items():
            if k == victim:
                zo.writestr(k + ".npy", raw)
            else:
                b = io.BytesIO()
                np.lib.format.write_array(b, v)
                zo.writestr(k + ".npy", b.getvalue())
    return f"npy member {victim}"


def fuzz_one(rng, ds: Path):
    """Break one file of `ds` in place; returns (path, what) for the report."""
    kind = rng.choice(["npz", "npz", "npz", "npy", "side", "side"])
    if kind == "side":
        split = rng.choice(["training", "validation"])
        name = rng.choice(SIDE if split == "training" else VAL_SIDE)
        p = ds / split / name
        p.write_bytes(mutate_bytes(rng, p.read_bytes()))
        return p, f"side file {split}/{name}"
    split, s, e = rng.choice(list(first_frames(ds)))
    i = rng.choice([s, s + 1, rng.randint(s, e), e])
    p = frame(ds, split, i)
    if kind == "npy":
        return p, mutate_npy_member(rng, p)
    data = p.read_bytes()
    name, lo, hi = rng.choice(zip_regions(data, p))
    p.write_bytes(mutate_bytes(rng, data, lo, hi))
    return p, f"npz {name}"


FUZZ_RUNS = int(os.environ.get("CALVIN_FUZZ_RUNS", "160"))


def test_mutation_fuzz_of_the_whole_binary(tmp_path):
    """Seeded: each run breaks one file of a fresh copy of mini_D and runs convert (MCAP + Parquet)
    into a fresh OUT or over a good one with --force (validate on every third, report over an
    earlier report on every fourth, a state-only LeRobot export on every fourth). Asserts 0
    hangs, 0 panics, 0 runs above 1 GiB, and that a failed run leaves exactly the previous output."""
    rng = random.Random(int(os.environ.get("CALVIN_FUZZ_SEED", "20261215")))
    good = good_output(tmp_path, "good")
    good_tree = tree(good)
    stats = {"ok": 0, "failed": 0}
    worst_rss = 0
    for k in range(FUZZ_RUNS):
        ds = tmp_path / f"ds{k}"
        shutil.copytree(MINI, ds)
        path, what = fuzz_one(rng, ds)
        label = f"run {k}: {what} ({path.name})"
        if k % 2:
            out = tmp_path / f"over{k}"
            shutil.copytree(good, out)
            args = ["--force"]
        else:
            out = tmp_path / f"fresh{k}"
            args = []
        before = tree(out)
        r = run("convert", ds, "--out", out, "--quiet", *args, timeout=30)
        worst_rss = max(worst_rss, r.rss_kb)
        assert not r.timed_out, f"{label}: hang\n{r.err}"
        assert r.rss_kb < RSS_MAX_KB, f"{label}: {r.rss_kb} KiB"
        assert "panicked" not in r.err and "internal error" not in r.err, f"{label}: {r.err}"
        if r.rc == 0:
            stats["ok"] += 1
            assert_valid_output(out)
        else:
            stats["failed"] += 1
            assert_clean_failure(r, out, before, label)
        if k % 3 == 0:
            v = run("validate", ds, "--quiet", timeout=30)
            assert not v.timed_out and v.rc in (0, 1, 2) and "panicked" not in v.err, f"{label}: validate {v.rc}\n{v.err}"
            assert v.rss_kb < RSS_MAX_KB
        if k % 4 == 1:
            # report over an earlier report: it completes, or fails cleanly with the old page kept
            page = tmp_path / f"report{k}" / "report.html"
            page.parent.mkdir()
            page.write_text("an earlier report")
            rep = run("report", ds, "--out", page, "--force", "--quiet", timeout=30)
            assert not rep.timed_out and rep.rss_kb < RSS_MAX_KB, f"{label}: report"
            assert "panicked" not in rep.err and "internal error" not in rep.err, f"{label}: {rep.err}"
            if rep.rc == 0:
                assert page.read_text().startswith("<!DOCTYPE html>"), label
            else:
                assert rep.rc == 2 and rep.err.startswith("error: "), f"{label}: report {rep.rc}\n{rep.err}"
                assert page.read_text() == "an earlier report", label
            assert os.listdir(page.parent) == ["report.html"], f"{label}: {os.listdir(page.parent)}"
            shutil.rmtree(page.parent)
        if k % 4 == 3:
            # the LeRobot export (state only: no ffmpeg needed): complete datasets, or nothing at all
            lr = tmp_path / f"lerobot{k}"
            le = run("convert", ds, "--out", lr, "--to", "lerobot", "--images", "none", "--quiet", timeout=30)
            assert not le.timed_out and le.rss_kb < RSS_MAX_KB, f"{label}: lerobot"
            assert "panicked" not in le.err and "internal error" not in le.err, f"{label}: {le.err}"
            if le.rc == 0:
                for split in json.loads((lr / "manifest.json").read_text())["splits"]:
                    info = json.loads((lr / "lerobot" / split / "meta" / "info.json").read_text())
                    assert info["total_frames"] == sum(pq.read_metadata(f).num_rows for f in
                                                       (lr / "lerobot" / split / "data").glob("*/*.parquet"))
            else:
                assert le.rc == 2 and le.err.startswith("error: "), f"{label}: lerobot {le.rc}\n{le.err}"
                assert not lr.exists() or os.listdir(lr) == [], f"{label}: {os.listdir(lr)}"
            shutil.rmtree(lr, ignore_errors=True)
        shutil.rmtree(ds)
        shutil.rmtree(out, ignore_errors=True)
    assert tree(good) == good_tree
    # The mutations must mostly break something, or the test proves little.
    assert stats["failed"] >= FUZZ_RUNS // 3, stats
    print(f"mutation fuzz: {FUZZ_RUNS} runs, {stats}, worst RSS {worst_rss // 1024} MiB")


# --- hostile inputs: names, JSON side outputs, shard manifests, symlinks, FIFOs, duplicates -------

HOSTILE_NAMES = ["../../sentinel", "/SENTINEL", "a/../../b", "..", ".", "", "x\x00y", "s<script>x</script>",
                 "../sentinel/meta"]


def hostile_one(rng, tmp_path, sentinel, mcap_src, conv):
    """One hostile case: returns (dataset or OUT to run on, commands, what)."""
    import test_security as ts
    kind = rng.choice(["mcap-name", "json", "shard", "symlink-ds", "fifo-ds", "symlink-out", "dup"])
    name = rng.choice(HOSTILE_NAMES).replace("/SENTINEL", str(sentinel)).replace("SENTINEL", str(sentinel))
    work = tmp_path / f"case{rng.random():.12f}"
    work.mkdir()
    out = work / "out"
    if kind == "mcap-name":
        mc = work / "mc"
        mc.mkdir()
        key = rng.choice(["split", "lang_folder"])

        def edit(n, md):
            if n == "calvin.recording" and key in md:
                md[key] = name
            if n == "calvin.annotations":
                md = {k: json.dumps({**json.loads(v), key: name}) for k, v in md.items()}
            return md
        for f in sorted(mcap_src.rglob("*.mcap")):
            ts.rewrite_mcap(f, mc / f.name, edit)
        return [["convert", mc, "--out", out, "--to", "parquet,mcap"], ["windows", mc, "--out", out],
                ["convert", mc, "--out", out, "--to", "lerobot", "--images", "none"], ["report", mc, "--out", work / "r.html"]], \
            f"MCAP {key} {name!r}"
    if kind == "json":
        c = work / "conv"
        shutil.copytree(conv, c)
        f = rng.choice([c / "windows" / "features.json", c / "splits" / "fewshot_n1_seed0.json", c / "manifest.json"])
        doc = json.loads(f.read_text())
        k = rng.choice(list(doc))
        doc[k] = rng.choice([name, {"x": name}, [name], 2 ** 70, -1, None])
        f.write_text(json.dumps(doc))
        return [["report", c, "--out", work / "r.html"], ["split", c, "--out", c, "--n", 1, "--allow-short", "--force"],
                ["convert", MINI, "--out", c, "--force"]], f"JSON {f.name}[{k}]"
    if kind == "shard":
        sh = work / "sh"
        for i in range(2):
            assert run("convert", MINI, "--out", sh, "--num-shards", 2, "--shard-index", i, "--quiet").rc == 0
        m = sh / "shard-0001-of-0002" / "manifest.json"
        doc = json.loads(m.read_text())
        f = rng.choice(doc["files"])
        f[rng.choice(["path", "bytes", "xxh3"])] = rng.choice([name, "../../precious", 0, "0" * 16])
        m.write_text(json.dumps(doc))
        return [["merge", sh, "--out", out]], f"shard manifest entry -> {name!r}"
    ds = work / "ds"
    shutil.copytree(MINI, ds)
    if kind in ("symlink-ds", "fifo-ds"):
        victim = ds / "training" / f"episode_{rng.randint(70, 149):07d}.npz"
        victim.unlink()
        if kind == "fifo-ds":
            os.mkfifo(victim)
        else:
            victim.symlink_to(rng.choice([sentinel / "precious", sentinel, "/dev/zero", work / "nowhere"]))
        return [["convert", ds, "--out", out], ["convert", ds, "--out", out, "--skip-bad"], ["validate", ds]], kind
    if kind == "symlink-out":
        assert run("convert", ds, "--out", out, "--quiet").rc == 0
        target = rng.choice(["parquet", "parquet/frames", "mcap", "manifest.json"])
        p = out / target
        shutil.rmtree(p) if p.is_dir() else p.unlink()
        p.symlink_to(sentinel)
        return [["convert", ds, "--out", out, "--force"]], f"symlink OUT/{target}"
    victim = ds / "training" / f"episode_{rng.randint(70, 149):07d}.npz"
    import io
    import warnings
    b = io.BytesIO()
    np.lib.format.write_array(b, np.zeros(rng.choice([15, 3, 24])))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with zipfile.ZipFile(victim, "a") as z:
            z.writestr(rng.choice(["robot_obs.npy", "scene_obs.npy", "rel_actions.npy"]), b.getvalue())
    return [["convert", ds, "--out", out], ["validate", ds]], "duplicated npz member"


HOSTILE_RUNS = int(os.environ.get("CALVIN_HOSTILE_RUNS", "40"))


def test_hostile_mutation_fuzz_never_touches_anything_outside_out(tmp_path):
    """Seeded: hostile names in MCAP metadata, JSON side outputs and shard manifests, symlinks and
    FIFOs in DATASET and OUT, duplicated npz members. After every run: no hang, no panic, a clean
    exit, and the sentinel tree beside the cases (which the hostile names aim at) unchanged."""
    rng = random.Random(int(os.environ.get("CALVIN_FUZZ_SEED", "20261215")))
    sentinel = tmp_path / "sentinel"
    (sentinel / "meta").mkdir(parents=True)
    (sentinel / "precious").write_text("keep")
    (sentinel / "meta" / "info.json").write_text("{}")
    want = tree(sentinel)
    base = tmp_path / "base"
    assert run("convert", MINI, "--out", base, "--quiet").rc == 0
    conv = tmp_path / "conv"
    assert run("convert", MINI, "--out", conv, "--quiet").rc == 0
    assert run("windows", conv, "--out", conv, "--unlabeled-len", 32, "--stride", 32, "--quiet").rc == 0
    assert run("split", conv, "--out", conv, "--n", 1, "--allow-short", "--quiet").rc == 0
    outcomes = {}
    for k in range(HOSTILE_RUNS):
        cmds, what = hostile_one(rng, tmp_path, sentinel, base / "mcap", conv)
        for cmd in cmds:
            if cmd[0] in ("windows",):
                cmd = [*cmd, "--unlabeled-len", 32, "--stride", 32]
            r = run(*cmd, "--quiet", timeout=30)
            label = f"run {k}: {what}: {cmd[0]}"
            assert not r.timed_out, f"{label}: hang"
            assert "panicked" not in r.err and "internal error" not in r.err, f"{label}: {r.err}"
            assert r.rc in (0, 1, 2), f"{label}: exit {r.rc}\n{r.err}"
            assert r.rc != 2 or "error:" in r.err, f"{label}: {r.err}"  # validate's 1: problems listed
            assert tree(sentinel) == want, f"{label}: wrote outside OUT"
            outcomes[r.rc] = outcomes.get(r.rc, 0) + 1
    leftovers = [n for n in os.listdir(tmp_path) if "staging" in n]
    assert not leftovers, leftovers
    assert outcomes.get(2, 0) >= HOSTILE_RUNS // 4, outcomes
    print(f"hostile fuzz: {HOSTILE_RUNS} cases, exit codes {outcomes}")
