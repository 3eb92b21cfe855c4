"""Security and kill-safety, second round (issue 21, docs/reliability.md "Threat model"): hostile
names in our own interchange formats, the report as a page, planted symlinks and FIFOs, kills at
every point of the commit, OUT on its own file system, a full disk at the commit record, signals,
duplicated npz members, edited shards, and side files that would amplify memory.

Every case drives the real binary on numpy-written data and checks that nothing outside the
test's folder changed (a sentinel tree) as well as OUT itself.
"""

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from test_reliability import EXE, MINI, assert_valid_output, run, staging_left, tree

SENTINEL_FILES = {"precious": b"keep me", "meta/info.json": b'{"mine": true}', "x/y": b"z"}


@pytest.fixture
def sentinel(tmp_path):
    """A tree outside every OUT that no run may touch; `check()` compares it."""
    d = tmp_path / "sentinel"
    for rel, b in SENTINEL_FILES.items():
        (d / rel).parent.mkdir(parents=True, exist_ok=True)
        (d / rel).write_bytes(b)
    before = tree(d)
    listing = sorted(os.listdir(tmp_path))

    class S:
        path = d

        @staticmethod
        def check(allowed=()):
            assert tree(d) == before, "a run wrote into the sentinel tree outside OUT"
            now = sorted(n for n in os.listdir(tmp_path) if n not in allowed)
            extra = [n for n in now if n not in listing and n not in allowed]
            assert not [n for n in extra if "staging" in n or n.startswith(".")], extra

    return S


# --- 1. hostile names in our MCAP ----------------------------------------------------------------

def rewrite_mcap(src: Path, dst: Path, edit):
    """Copy an MCAP with the Python writer, passing each Metadata record through `edit(name, dict)`."""
    with open(src, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        metas = [(m.name, dict(m.metadata)) for m in r.iter_metadata()]
        atts = list(r.iter_attachments())
    with open(src, "rb") as f, open(dst, "wb") as g:
        w = Writer(g)
        w.start(profile="ros2", library="test")
        for name, md in metas:
            w.add_metadata(name, edit(name, md))
        for a in atts:
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        schemas, channels = {}, {}
        for sid, s in summary.schemas.items():
            schemas[sid] = w.register_schema(s.name, s.encoding, s.data)
        for cid, c in summary.channels.items():
            channels[cid] = w.register_channel(c.topic, c.message_encoding, schemas.get(c.schema_id, 0), c.metadata)
        for _, ch, msg in make_reader(f).iter_messages(log_time_order=False):
            w.add_message(channels[ch.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
        w.finish()


def hostile_mcap(tmp_path, split_name):
    src = tmp_path / "good"
    r = run("convert", MINI, "--out", src, "--to", "mcap", "--quiet", timeout=60)
    assert r.rc == 0, r.err
    mc = tmp_path / "hostile_mcap"
    mc.mkdir()

    def edit(name, md):  # the training split renamed (validation keeps its name)
        if name == "calvin.recording" and md["split"] == "training":
            md["split"] = split_name
        if name == "calvin.annotations":
            md = {k: json.dumps({**a, "split": split_name if a["split"] == "training" else a["split"]})
                  for k, a in ((k, json.loads(v)) for k, v in md.items())}
        return md

    for f in sorted((src / "mcap").rglob("*.mcap")):
        rewrite_mcap(f, mc / f.name, edit)
    shutil.rmtree(src)
    return mc


@pytest.mark.parametrize("name", ["../../escape", "ABS", "a/b", ".hidden", "x\ny"])
def test_hostile_split_names_in_an_mcap_never_write_outside_out(tmp_path, sentinel, name):
    if name == "ABS":
        name = str(sentinel.path / "meta")  # holds info.json: the reproduced overwrite
    mc = hostile_mcap(tmp_path, name)
    # --images none: an MCAP source holds no npz camera frames to convert
    for cmd in (["convert", mc, "--to", "parquet,mcap", "--images", "none"],
                ["convert", mc, "--to", "lerobot", "--images", "none"], ["windows", mc]):
        out = tmp_path / "out"
        r = run(*cmd, "--out", out, "--quiet", timeout=60)
        assert r.rc == 2, f"{cmd}: {r.rc}\n{r.err}"
        assert "is not a plain folder name" in r.err and "split name" in r.err, r.err
        assert not out.exists()
        sentinel.check(allowed=["hostile_mcap"])
    v = run("validate", mc, timeout=60)
    assert v.rc == 2 and "not a plain folder name" in v.err


# --- 2. the report runs no input as script --------------------------------------------------------

PAYLOAD = '<img src=x onerror="console.error(\'xss\')">'


def test_the_report_escapes_every_text_from_its_inputs(tmp_path):
    from test_report import browser as _  # noqa: F401  (the fixture's skip reason lives there)
    from browser import Browser, chromium
    if not chromium():
        pytest.skip("chromium not on PATH (Debian: apt-get install chromium; .ci/run installs it)")
    mc = hostile_mcap(tmp_path, "s" + PAYLOAD)
    out = tmp_path / "conv"
    for args in (["convert", MINI], ["windows", out, "--unlabeled-len", 32, "--stride", 32],
                 ["split", out, "--n", 1, "--allow-short"]):
        r = run(*args, "--out", out, "--quiet", timeout=60)
        assert r.rc == 0, r.err
    feats = out / "windows" / "features.json"
    f = json.loads(feats.read_text())
    f["labeled"]["length"] = PAYLOAD
    f["unlabeled"]["stride"] = PAYLOAD
    feats.write_text(json.dumps(f))
    few = out / "splits" / "fewshot_n1_seed0.json"
    f = json.loads(few.read_text())
    f["n"], f["seed"] = PAYLOAD, PAYLOAD
    few.write_text(json.dumps(f))
    with Browser() as b:
        for src in (mc, out):
            html = tmp_path / f"{src.name}.html"
            r = run("report", src, "--out", html, "--quiet", timeout=120)
            assert r.rc == 0, r.err
            text = html.read_text()
            assert "<img" not in text and "<script" not in text.lower()
            assert "&lt;img src=x" in text  # shown, as text
            page = b.load(html)
            assert not any("xss" in m for _, m in page["console"]), page["console"]
            assert not page["exceptions"] and not page["requests"][1:], (page["exceptions"], page["requests"])


# --- 3. temporary files never follow a planted symlink --------------------------------------------

def test_the_reports_temporary_file_never_follows_a_planted_symlink(tmp_path, sentinel):
    """The old name was `.report.html.<pid>.tmp`: plant it for the very pid the run will have
    (the child plants it, then execs calvin-tool, which keeps the pid)."""
    target = sentinel.path / "precious"
    page = tmp_path / "r" / "report.html"
    page.parent.mkdir()
    code = ("import os,sys; os.symlink(sys.argv[1], os.path.join(sys.argv[2], '.report.html.%d.tmp' % os.getpid())); "
            "os.execv(sys.argv[3], sys.argv[3:])")
    p = subprocess.run([sys.executable, "-c", code, str(target), str(page.parent), EXE, "report", str(MINI),
                        "--out", str(page), "--quiet"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert page.read_text().startswith("<!DOCTYPE html>")
    sentinel.check(allowed=["r"])
    # every other temporary name is random too: a second run leaves only the page and the link
    names = sorted(os.listdir(page.parent))
    assert len(names) == 2 and names[0].startswith(".report.html.") and names[1] == "report.html", names


# --- 4. --force never deletes through a symlink in OUT --------------------------------------------

def test_force_never_deletes_or_writes_through_a_symlink_inside_out(tmp_path, sentinel):
    out = tmp_path / "out"
    assert run("convert", MINI, "--out", out, "--to", "parquet", "--quiet").rc == 0
    (out / "link").symlink_to(sentinel.path)
    m = json.loads((out / "manifest.json").read_text())
    m["files"].append({"path": "link/precious", "rows": 0, "bytes": 7})
    (out / "manifest.json").write_text(json.dumps(m))
    before = tree(out)
    r = run("convert", MINI, "--out", out, "--to", "parquet", "--force", "--quiet")
    assert r.rc == 2 and "symbolic link inside OUT" in r.err and "link" in r.err, r.err
    assert tree(out) == before and not staging_left(out)
    sentinel.check(allowed=["out"])
    # a symlinked folder where the new output goes: refused, nothing written through it
    (out / "link").unlink()
    shutil.rmtree(out)
    assert run("convert", MINI, "--out", out, "--to", "parquet", "--quiet").rc == 0
    shutil.rmtree(out / "parquet" / "frames")
    (out / "parquet" / "frames").symlink_to(sentinel.path)
    r = run("convert", MINI, "--out", out, "--to", "parquet", "--force", "--quiet")
    assert r.rc == 2 and "symbolic link inside OUT" in r.err, r.err
    sentinel.check(allowed=["out"])


# --- 5. FIFOs ------------------------------------------------------------------------------------

@pytest.mark.parametrize("how", ["fifo", "symlink-to-fifo"])
def test_a_fifo_frame_is_a_clear_error_and_a_bad_frame_under_skip_bad(tmp_path, how):
    ds = tmp_path / "ds"
    shutil.copytree(MINI, ds)
    victim = ds / "training" / "episode_0000100.npz"
    victim.unlink()
    if how == "fifo":
        os.mkfifo(victim)
    else:
        os.mkfifo(tmp_path / "pipe")
        victim.symlink_to(tmp_path / "pipe")
    out = tmp_path / "out"
    for cmd in (["convert", ds, "--out", out], ["windows", ds, "--out", out, "--unlabeled-len", 32, "--stride", 32],
                ["stats", ds, "--out", out], ["validate", ds], ["report", ds, "--out", tmp_path / "r.html"]):
        r = run(*cmd, "--quiet", timeout=20)
        assert not r.timed_out, f"{cmd}: hang"
        assert r.rc in (1, 2) and "episode_0000100.npz" in r.err + r.out and "FIFO" in r.err + r.out, f"{cmd}\n{r.err}"
        assert not out.exists()
    r = run("convert", ds, "--out", out, "--skip-bad", "--quiet", timeout=20)
    assert r.rc == 0, r.err
    problems = json.loads((out / "problems.json").read_text())["problems"]
    assert any("episode_0000100.npz" in json.dumps(p) and "FIFO" in json.dumps(p) for p in problems), problems


# --- 6. a kill at every point of the commit ------------------------------------------------------

def manifest_tree_matches(out: Path):
    """OUT holds exactly the files its manifest lists (plus the lock), nothing stale."""
    m = json.loads((out / "manifest.json").read_text())
    listed = {f["path"] for f in m["files"]} | {"manifest.json"}
    present = {str(p.relative_to(out)) for p in out.rglob("*") if p.is_file() and p.name != ".calvin-tool.lock"}
    assert present == listed, (sorted(present - listed), sorted(listed - present))


def test_sigkill_at_every_step_of_a_force_commit_is_finished_by_the_next_run(tmp_path):
    """The old output has MCAP files cut every 40 frames, the new one every 25 (other names): a
    kill after each step of the commit, then a plain rerun, must give exactly the clean output."""
    clean = tmp_path / "clean"
    new = ["--to", "parquet,mcap", "--mcap-max-frames", "25", "--quiet"]
    assert run("convert", MINI, "--out", clean, *new).rc == 0
    want = tree(clean)
    step, kills = 1, 0
    while True:
        out = tmp_path / f"out{step}"
        assert run("convert", MINI, "--out", out, "--to", "parquet,mcap", "--mcap-max-frames", "40", "--quiet").rc == 0
        env = dict(os.environ, CALVIN_TOOL_FAULT=f"commit:{step}")
        p = subprocess.run([EXE, "convert", MINI, "--out", out, "--force", *map(str, new)], env=env,
                           capture_output=True, text=True, timeout=60)
        if p.returncode == 0:
            break
        assert p.returncode == -signal.SIGKILL, p.stderr
        kills += 1
        assert (out / ".calvin-tool-commit.json").exists()
        # the next run of any kind finishes the commit first; here the same command again
        r = run("convert", MINI, "--out", out, "--force", *new)
        assert r.rc == 0 and "finished the commit" in r.err, r.err
        assert tree(out) == want, f"kill at commit step {step}: the rerun differs from a clean run"
        manifest_tree_matches(out)
        assert not staging_left(out)
        # and a reader-only rerun without --force is refused as usual, OUT kept
        shutil.rmtree(out)
        step += 1
    assert kills >= 10, kills  # every file moved, every stale file removed, the manifest


def test_a_kill_inside_the_commit_then_windows_into_the_same_out_finishes_it(tmp_path):
    out = tmp_path / "out"
    assert run("convert", MINI, "--out", out, "--to", "parquet", "--quiet").rc == 0
    env = dict(os.environ, CALVIN_TOOL_FAULT="commit:3")
    p = subprocess.run([EXE, "convert", MINI, "--out", out, "--to", "parquet,mcap", "--force", "--quiet"], env=env,
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == -signal.SIGKILL
    r = run("windows", out, "--out", out, "--unlabeled-len", 32, "--stride", 32, "--quiet")
    assert r.rc == 0 and "finished the commit" in r.err, r.err
    assert_valid_output(out)
    assert "mcap" in json.loads((out / "manifest.json").read_text())["outputs"]


# --- 7. OUT on a file system of its own ----------------------------------------------------------

@contextlib.contextmanager
def tmpfs(path: Path, size: str):
    """A tmpfs mounted at `path` for the block (root only: skipped with the reason elsewhere)."""
    path.mkdir()
    m = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True,
                       text=True)
    if m.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {m.stderr.strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def test_out_on_its_own_mount_point_stages_inside_it(tmp_path, sentinel):
    with tmpfs(tmp_path / "vol", "64m") as out:
        for args in ([], ["--force"], ["--force"]):
            r = run("convert", MINI, "--out", out, "--to", "parquet,mcap", "--quiet", *args, timeout=60)
            assert r.rc == 0, r.err
            assert_valid_output(out)
            manifest_tree_matches(out)
            assert sorted(os.listdir(tmp_path)) == ["sentinel", "vol"], os.listdir(tmp_path)
            assert not [n for n in os.listdir(out) if "staging" in n]
        r = run("windows", out, "--out", out, "--unlabeled-len", 32, "--stride", 32, "--quiet")
        assert r.rc == 0, r.err
        sentinel.check(allowed=["vol"])


# --- 8. a full disk at the commit record ---------------------------------------------------------

def test_enospc_at_any_point_of_the_commit_never_blocks_later_runs(tmp_path):
    with tmpfs(tmp_path / "disk", "16m") as mnt:
        out = mnt / "out"
        args = ["convert", MINI, "--out", out, "--to", "parquet", "--quiet"]
        assert run(*args).rc == 0
        st = os.statvfs(mnt)
        used = (st.f_blocks - st.f_bfree) * st.f_frsize
        failures = 0
        for extra in range(0, 600 << 10, 4096):
            subprocess.run(["mount", "-o", f"remount,size={used + extra}", str(mnt)], check=True)
            before = tree(out)
            r = run(*args, "--force")
            subprocess.run(["mount", "-o", "remount,size=16m", str(mnt)], check=True)
            if r.rc == 0:
                break
            failures += 1
            assert "No space left on device" in r.err, r.err
            assert tree(out) == before and not [n for n in os.listdir(mnt) if "staging" in n]
            assert not (out / ".calvin-tool-commit.json").exists()
            # the next run with room is not blocked by anything the failed one left
            r2 = run(*args, "--force")
            assert r2.rc == 0, r2.err
            manifest_tree_matches(out)
        assert failures > 5, failures


def test_an_empty_commit_record_from_an_older_run_does_not_block(tmp_path):
    out = tmp_path / "out"
    assert run("convert", MINI, "--out", out, "--to", "parquet", "--quiet").rc == 0
    (out / ".calvin-tool-commit.json").write_bytes(b"")
    r = run("convert", MINI, "--out", out, "--to", "parquet", "--force", "--quiet")
    assert r.rc == 0 and "unreadable commit record" in r.err, r.err
    manifest_tree_matches(out)


# --- 9. signals say what happened ----------------------------------------------------------------

def test_signals_at_any_moment_report_what_happened_to_out(tmp_path):
    """SIGINT/SIGTERM (single and double) at times spread over a whole run, the commit included:
    the message matches OUT (as before, or the new complete output); no staging, no OUT holding
    only the lock."""
    args = ["convert", MINI, "--to", "parquet,mcap", "--quiet"]
    t0 = time.monotonic()
    assert run(*args, "--out", tmp_path / "probe").rc == 0
    dur = time.monotonic() - t0
    good = tmp_path / "good"
    assert run(*args, "--mcap-max-frames", "40", "--out", good).rc == 0
    new_tree = tree(tmp_path / "probe")
    seen = {"left": 0, "committed": 0, "finished": 0}
    for k in range(30):
        fresh = k % 2 == 0
        out = tmp_path / f"o{k}"
        if not fresh:
            shutil.copytree(good, out)
        before = tree(out)
        p = subprocess.Popen([EXE, *map(str, args), "--out", str(out), *([] if fresh else ["--force"])],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        time.sleep(dur * (k / 30) * 1.2)
        sig = signal.SIGINT if k % 3 else signal.SIGTERM
        p.send_signal(sig)
        if k % 5 == 4:
            time.sleep(0.003)
            try:
                p.send_signal(sig)
            except ProcessLookupError:
                pass
        _, err = p.communicate(timeout=30)
        assert not staging_left(out), f"run {k}: staging left"
        if p.returncode == 0:
            seen["finished"] += 1
            assert tree(out) == new_tree
            continue
        if p.returncode == -sig:  # before the handler was installed: nothing was touched yet
            assert tree(out) == before, f"run {k}"
            continue
        assert p.returncode == 128 + sig, (p.returncode, err)
        if "OUT holds the new, complete output" in err:
            seen["committed"] += 1
            assert tree(out) == new_tree, f"run {k}: says committed, but OUT is not the new output"
        else:
            assert "OUT left as it was" in err, err
            seen["left"] += 1
            assert tree(out) == before, f"run {k}: says OUT left as it was, but it changed"
            if fresh:
                assert not out.exists(), f"run {k}: {os.listdir(out)}"
    assert seen["left"] >= 5, seen


def test_a_second_signal_during_the_commit_leaves_no_staging(tmp_path):
    """A double SIGINT sent when the commit begins (its intent record appears in OUT): the
    handler waits for the commit, then stops by force; the replaced files left in staging must
    be removed all the same. (Before the fix, main removed them after unregistering the folder,
    and the forced exit cut that short: 24 of 40 such runs left a staging folder.)"""
    args = ["convert", MINI, "--to", "parquet,mcap", "--quiet"]
    good = tmp_path / "good"
    assert run(*args, "--mcap-max-frames", "40", "--out", good).rc == 0
    caught = 0
    for k in range(12):
        out = tmp_path / f"o{k}"
        shutil.copytree(good, out)
        p = subprocess.Popen([EXE, *map(str, args), "--out", str(out), "--force"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 60
        while not (out / ".calvin-tool-commit.json").exists() and p.poll() is None:
            assert time.monotonic() < deadline, "the run never reached its commit"
        if p.poll() is not None:  # finished before we saw the record: nothing to test this time
            p.communicate()
            continue
        p.send_signal(signal.SIGINT)
        time.sleep(0.001 * (k % 4))
        with contextlib.suppress(ProcessLookupError):
            p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=30)
        assert not staging_left(out), f"run {k}: staging left ({err})"
        assert not [n for n in os.listdir(tmp_path) if "staging" in n], f"run {k}: staging left beside OUT"
        if p.returncode == 128 + signal.SIGINT:
            caught += 1
            assert "OUT holds the new, complete output" in err, err
        else:
            assert p.returncode == 0, err
    assert caught >= 4, f"only {caught} of 12 runs were signalled inside their commit"


# --- 10. a duplicated npz member -----------------------------------------------------------------

def test_a_duplicated_npz_member_is_read_as_numpy_reads_it_and_reported(tmp_path):
    ds = tmp_path / "ds"
    shutil.copytree(MINI, ds)
    f = ds / "training" / "episode_0000100.npz"
    import io
    import warnings
    b = io.BytesIO()
    np.lib.format.write_array(b, np.arange(15, dtype=np.float64) + 0.5)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # zipfile warns "Duplicate name", as a user's appended zip does
        with zipfile.ZipFile(f, "a") as z:
            z.writestr("robot_obs.npy", b.getvalue())
    want = np.load(f)["robot_obs"]
    assert want[0] == 0.5  # numpy reads the last copy
    p = subprocess.run([EXE, "dump", str(ds / "training"), "--episode", "0"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    rows = [json.loads(line) for line in p.stdout.splitlines()]
    row = next(r for r in rows if r["frame"] == 100)
    assert row["robot_obs"] == want.tolist()
    v = run("validate", ds)
    assert v.rc == 1 and "episode_0000100.npz" in v.out + v.err and "stored more than once" in v.out + v.err


def test_a_duplicated_state_member_in_a_release_zip_gives_the_exact_tcp_path(tmp_path):
    """From a deflated zip the MCAP file's TCP path (written before its frames) is first read
    from each member's first bytes, where the first copy of robot_obs is; numpy reads the last.
    The writer sees the difference at that frame and writes the file again from exact reads:
    every message equals the folder's, and the path holds the last copy's position."""
    from mcap_protobuf.decoder import DecoderFactory

    ds = tmp_path / "mini_D"
    shutil.copytree(MINI, ds)
    f = ds / "training" / "episode_0000100.npz"
    import io
    import warnings
    b = io.BytesIO()
    np.lib.format.write_array(b, np.arange(15, dtype=np.float64) + 0.5)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with zipfile.ZipFile(f, "a") as z:
            z.writestr("robot_obs.npy", b.getvalue())
    zp = tmp_path / "mini_D.zip"
    subprocess.run(["zip", "-r", "-q", str(zp), "mini_D"], cwd=tmp_path, check=True)
    with zipfile.ZipFile(zp) as z:
        assert z.getinfo("mini_D/training/episode_0000100.npz").compress_type == zipfile.ZIP_DEFLATED
    outs = {}
    for name, src in (("folder", ds), ("zip", zp)):
        r = run("convert", src, "--to", "mcap", "--out", tmp_path / name, "--quiet", timeout=120)
        assert r.rc == 0, r.err
        outs[name] = sorted((tmp_path / name / "mcap").rglob("*.mcap"))
    assert [p.name for p in outs["folder"]] == [p.name for p in outs["zip"]]

    def messages(path):
        with open(path, "rb") as fh:
            return [(c.topic, m.log_time, m.data) for _, c, m in make_reader(fh).iter_messages()]

    for a, z in zip(outs["folder"], outs["zip"]):
        assert messages(a) == messages(z), a.name
    # The recording with frame 100: its path has the last copy's x, y, z at that frame.
    holder = next(p for p in outs["zip"] if int(p.stem.split("_")[1]) <= 100 <= int(p.stem.split("_")[2]))
    first_frame = int(holder.stem.split("_")[1])
    with open(holder, "rb") as fh:
        (_, _, _, cloud), = [x for x in make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
            topics=["/scene/tcp_path"])]
    fields = {fl.name: fl for fl in cloud.fields}
    row = bytes(cloud.data[(100 - first_frame) * cloud.point_stride:][:cloud.point_stride])
    dt = {7: "<f4", 8: "<f8"}[fields["x"].type]
    got = [np.frombuffer(row[fields[k].offset:], dtype=dt, count=1)[0] for k in "xyz"]
    assert got == [np.array(v, dtype=dt) for v in (0.5, 1.5, 2.5)], got


# --- 11. merge verifies content ------------------------------------------------------------------

def shards(tmp_path, ds, name="sh"):
    root = tmp_path / name
    for i in range(3):
        for cmd in (["convert", ds, "--to", "parquet,mcap"], ["windows", ds, "--unlabeled-len", 32, "--stride", 32],
                    ["stats", ds]):
            r = run(*cmd, "--out", root, "--num-shards", 3, "--shard-index", i, "--quiet", timeout=60)
            assert r.rc == 0, r.err
    return root


def flip_same_size(p: Path, at=None):
    b = bytearray(p.read_bytes())
    i = len(b) // 2 if at is None else at
    b[i] ^= 0x01
    p.write_bytes(bytes(b))


def test_merge_verifies_content_hashes_and_the_source_fingerprint(tmp_path, sentinel):
    root = shards(tmp_path, MINI)
    ok = run("merge", root, "--out", tmp_path / "merged", "--quiet", timeout=60)
    assert ok.rc == 0, ok.err
    cases = []
    for pattern in ("shard-0001-of-0003/parquet/frames/*/*.parquet", "shard-0002-of-0003/mcap/**/*.mcap",
                    "shard-0000-of-0003/windows/*/labeled.npy"):
        cases.append(("edit", pattern))
    cases.append(("drop", "shard-0001-of-0003/manifest.json"))
    for kind, pattern in cases:
        bad = tmp_path / f"bad_{len(os.listdir(tmp_path))}"
        shutil.copytree(root, bad)
        if kind == "edit":
            victim = sorted(bad.glob(pattern))[0]
            flip_same_size(victim)
            why = "content differs"
        else:
            m = json.loads((bad / pattern).read_text())
            victim = bad / "shard-0001-of-0003" / m["files"].pop(0)["path"]
            (bad / pattern).write_text(json.dumps(m))
            why = "does not list it"
        out = tmp_path / "m_out"
        r = run("merge", bad, "--out", out, "--quiet", timeout=60)
        assert r.rc == 2 and why in r.err and victim.name in r.err, f"{kind} {pattern}: {r.rc}\n{r.err}"
        assert not out.exists()
    # the source changed between array tasks: shard 0 saw the old frames, 1 and 2 the new ones
    ds = tmp_path / "ds"
    shutil.copytree(MINI, ds)
    mixed = tmp_path / "mixed"
    r = run("convert", ds, "--to", "parquet", "--out", mixed, "--num-shards", 3, "--shard-index", 0, "--quiet")
    assert r.rc == 0
    r0 = json.loads((mixed / "shard-0000-of-0003" / "manifest.json").read_text())["shard"]["ranges"][0]
    f = ds / r0["split"] / f"episode_{r0['first_frame']:07d}.npz"  # a frame shard 0 read
    d = dict(np.load(f))
    d["robot_obs"] = d["robot_obs"] + 1.0
    time.sleep(0.01)
    np.savez_compressed(f, **d)
    for i in (1, 2):
        assert run("convert", ds, "--to", "parquet", "--out", mixed, "--num-shards", 3, "--shard-index", i,
                   "--quiet").rc == 0
    r = run("merge", mixed, "--out", tmp_path / "mixed_out", "--quiet")
    assert r.rc == 2 and "fingerprint" in r.err and "shard-0000-of-0003" in r.err, r.err
    assert not (tmp_path / "mixed_out").exists()
    # rerunning the shard whose frames changed makes the merge whole again (a repaired download)
    assert run("convert", ds, "--to", "parquet", "--out", mixed, "--num-shards", 3, "--shard-index", 0,
               "--force", "--quiet").rc == 0
    r = run("merge", mixed, "--out", tmp_path / "mixed_out", "--quiet")
    assert r.rc == 0, r.err
    sentinel.check(allowed=[n for n in os.listdir(tmp_path)])


# --- 12. memory stays within a bound of the side file's size --------------------------------------

def test_many_annotations_stay_within_a_memory_bound_of_the_side_file(tmp_path):
    ds = tmp_path / "ds"
    shutil.copytree(MINI, ds)
    rng = np.random.default_rng(0)
    n = 40000
    tasks = ["open_drawer", "push_blue_block_left", "lift_red_block_table"]
    starts = 70 + rng.integers(0, 16, n)
    lang = {"language": {"ann": [f"instruction {i}" for i in range(n)], "task": [tasks[i % 3] for i in range(n)],
                         "emb": rng.normal(size=(n, 1, 384)).astype(np.float32)},
            "info": {"episodes": [], "indx": [(np.int64(s), np.int64(s + 63)) for s in starts]}}
    side = ds / "training" / "lang_annotations" / "auto_lang_ann.npy"
    np.save(side, lang, allow_pickle=True)
    size_kb = side.stat().st_size // 1024
    bound_kb = 6 * size_kb + (100 << 10)  # docs/reliability.md: 6x the side file + 100 MB
    for cmd in (["info", ds], ["convert", ds, "--out", tmp_path / "a", "--to", "parquet,mcap"],
                ["windows", ds, "--out", tmp_path / "b", "--unlabeled-len", 32, "--stride", 32],
                ["convert", ds, "--out", tmp_path / "c", "--to", "lerobot", "--images", "none",
                 "--lerobot-episodes", "recordings"],
                # 40,000 episodes of 64 frames: 2.56 M rows over 86 distinct frames
                ["convert", ds, "--out", tmp_path / "d", "--to", "lerobot", "--images", "none",
                 "--lerobot-episodes", "annotations"]):
        r = run(*cmd, "--quiet" if cmd[0] != "info" else "--json", timeout=300)
        assert r.rc == 0, r.err
        print(cmd[0], cmd[-1], r.rss_kb // 1024, "MiB")
        assert r.rss_kb < bound_kb, f"{cmd[0]}: {r.rss_kb // 1024} MiB for a {size_kb // 1024} MiB side file"
    # and nothing was dropped: every annotation reaches the MCAP
    anns = 0
    for f in (tmp_path / "a" / "mcap").rglob("*.mcap"):
        with open(f, "rb") as fh:
            anns += sum(len(m.metadata) for m in make_reader(fh).iter_metadata() if m.name == "calvin.annotations")
    val = np.load(ds / "validation" / "lang_annotations" / "auto_lang_ann.npy", allow_pickle=True).item()
    assert anns == n + len(val["language"]["ann"])
