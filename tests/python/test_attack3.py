"""Reliability and security, third round (issue 32, docs/reliability.md): archives and streams that
a few megabytes make exhaust memory or CPU, merges that would put a symlink or a tensor numpy
cannot load into OUT, frame-name twins, a non-UTF-8 OUT, conflicting digests, STORED frames'
outer CRC, and the smaller findings.

Every hostile input is made from numpy-written fixtures with Python's zipfile (or numpy), then
bent the way an attacker would (patched bytes, rehashed manifests), and each case fails on the
code before the fix: a bound exceeded, a clean exit where an error is due, or a panic.
"""

import io
import json
import os
import shutil
import struct
import subprocess
import sys
import time
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pytest
import xxhash

from test_reliability import EXE, MINI, run, tree


# Peak RSS through a small launcher: a child forked from the test's own (large) Python would
# count the parent's pages in its ru_maxrss, and so would one it execs through vfork.
LAUNCHER = """
import os, sys
pid = os.fork()
if pid == 0:
    os.execv(sys.argv[1], sys.argv[1:])
_, status, ru = os.wait4(pid, 0)
os.write(2, b"\\nRSS_KB=%d\\n" % ru.ru_maxrss)
code = os.waitstatus_to_exitcode(status)
os._exit(code if code >= 0 else 128 - code)
"""


def measured(*args, stdin=None, timeout=120):
    """calvin-tool (stdin from the file `stdin`); (rc, stdout, stderr, its peak RSS in KiB)."""
    with open(stdin or os.devnull, "rb") as f:
        p = subprocess.run([sys.executable, "-S", "-I", "-c", LAUNCHER, EXE, *map(str, args)], stdin=f,
                           capture_output=True, timeout=timeout)
    err = p.stderr.decode()
    err, _, rss = err.rpartition("\nRSS_KB=")
    return p.returncode, p.stdout.decode(), err, int(rss)


def run_stdin(data_path: Path, *args, timeout=120):
    return measured(*args, stdin=data_path, timeout=timeout)


def frames_table(out: Path):
    """Every frames Parquet file of a convert's OUT, in file order (their columns as stored)."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    return pa.concat_tables([pq.read_table(f) for f in sorted((out / "parquet" / "frames").rglob("*.parquet"))])


def zip_of(src: Path, dst: Path, method=zipfile.ZIP_DEFLATED, extra=None, top="task_D_D"):
    """A CALVIN-style archive of `src` (as zipfile writes one); `extra(z)` adds members after it."""
    with zipfile.ZipFile(dst, "w", method) as z:
        for p in sorted(src.rglob("*")):
            if p.is_file():
                z.write(p, f"{top}/{p.relative_to(src)}")
        if extra:
            extra(z)
    return dst


def zeros_member(z: zipfile.ZipFile, name: str, nbytes: int, npy_shape=None):
    """A member of `nbytes` zero bytes (an npy of zeros when `npy_shape`), written in pieces."""
    with z.open(name, "w", force_zip64=nbytes > (1 << 31)) as w:
        if npy_shape is not None:
            h = io.BytesIO()
            np.lib.format.write_array_header_1_0(h, {"descr": "<i8", "fortran_order": False, "shape": npy_shape})
            w.write(h.getvalue())
        chunk = bytes(1 << 20)
        left = nbytes
        while left > 0:
            w.write(chunk[: min(left, len(chunk))])
            left -= len(chunk)


# --- 1. a stream's side files count against --stream-memory-mb -----------------------------------

def test_a_streams_side_files_stay_within_the_memory_limit(tmp_path):
    # 40 side-file-named members of 16 MiB of zeros: 640 MiB held, from a ~1 MB stream.
    junk = zip_of(MINI, tmp_path / "junk.zip", extra=lambda z: [
        zeros_member(z, f"junk{i}/ep_lens.npy", 16 << 20) for i in range(40)])
    assert junk.stat().st_size < 4 << 20
    # Without OUT there is nowhere to spill: a clear error, within the bound.
    rc, out, err, rss = run_stdin(junk, "info", "-", "--json", "--stream-memory-mb", 64)
    assert rc == 2 and "raise the limit" in err, err
    assert rss < (64 + 200) << 10, f"{rss >> 10} MiB"
    # With OUT what is past M/2 is spilled beside it: the same tables as the plain archive's,
    # within M + the stated constant (docs/reliability.md: one side file in flight, the process).
    plain = zip_of(MINI, tmp_path / "plain.zip")
    rc, _, err, _ = run_stdin(plain, "convert", "-", "--to", "parquet", "--out", tmp_path / "a", "--quiet")
    assert rc == 0, err
    rc, _, err, rss = run_stdin(junk, "convert", "-", "--to", "parquet", "--out", tmp_path / "b", "--quiet",
                                "--stream-memory-mb", 64)
    assert rc == 0, err
    assert rss < (64 + 200) << 10, f"{rss >> 10} MiB"
    assert frames_table(tmp_path / "a").equals(frames_table(tmp_path / "b"))
    rc, out, err, _ = run_stdin(plain, "info", "-", "--json")
    doc = json.loads(out)
    # members that no CALVIN split uses are read past: nothing of them is kept
    other = zip_of(MINI, tmp_path / "other.zip", extra=lambda z: [
        zeros_member(z, f"junk/x{i}.npy", 16 << 20) for i in range(40)])
    rc, out2, err, rss = run_stdin(other, "info", "-", "--json", "--stream-memory-mb", 64)
    assert rc == 0, err
    assert rss < (64 + 200) << 10, f"{rss >> 10} MiB"
    assert json.loads(out2)["splits"] == doc["splits"]
    # more side files than any CALVIN dataset has: refused, naming the limit
    many = zip_of(MINI, tmp_path / "many.zip", extra=lambda z: [
        z.writestr(f"j{i}/statistics.yaml", "a: 1\n") for i in range(70)])
    rc, _, err, _ = run_stdin(many, "info", "-", "--json")
    assert rc == 2 and "more than 64 CALVIN side files" in err, err


# --- 4. a stream's index does not grow with what it does not keep --------------------------------

def test_a_streams_index_stays_bounded_whatever_it_holds(tmp_path):
    plain = zip_of(MINI, tmp_path / "plain.zip")
    rc, out, err, base = run_stdin(plain, "info", "-", "--json")
    assert rc == 0, err
    want = json.loads(out)["splits"]
    # 60,000 empty members with 1,000-character names: 60 MB of names (kept whole before)
    names = zip_of(MINI, tmp_path / "names.zip", extra=lambda z: [
        z.writestr(f"junk/{i:06d}-" + "n" * 993, b"") for i in range(60_000)])
    rc, out, err, rss = run_stdin(names, "info", "-", "--json")
    assert rc == 0, err
    assert json.loads(out)["splits"] == want and json.loads(out)["archive"]["members"] > 60_000
    assert rss - base < 16 << 10, f"+{(rss - base) >> 10} MiB"
    # 300,000 tiny frames that do not decode (their error texts were kept once a frame): the
    # index they need (16 bytes each) counts against the limit, and past it is a clear error
    broken = zip_of(MINI, tmp_path / "broken.zip", extra=lambda z: [
        z.writestr(f"task_D_D/training/episode_{1_000_000 + i:07d}.npz", b"garbage!") for i in range(300_000)])
    out = tmp_path / "out"
    rc, _, err, rss = run_stdin(broken, "convert", "-", "--to", "parquet", "--out", out, "--stream-memory-mb", 0)
    assert rc == 2 and "past its share of --stream-memory-mb" in err, err
    assert not out.exists()
    rc, out, err, rss = run_stdin(broken, "info", "-", "--json", "--stream-memory-mb", 16)
    assert rc == 0, err


# --- 2. a side file is bounded by the frames present ---------------------------------------------

def test_a_lying_episode_table_is_refused_before_allocating(tmp_path):
    ds = tmp_path / "ds"
    shutil.copytree(MINI, ds)
    (ds / "training" / "ep_start_end_ids.npy").unlink()
    rows = 20_000_000  # 320 MB of zeros: 3 copies of it were allocated before
    z = zip_of(ds, tmp_path / "bomb.zip", extra=lambda z: zeros_member(
        z, "task_D_D/training/ep_start_end_ids.npy", rows * 16, npy_shape=(rows, 2)))
    assert z.stat().st_size < 2 << 20
    for cmd in (["info", z, "--json"], ["validate", z, "--quiet"],
                ["convert", z, "--out", tmp_path / "out", "--to", "parquet", "--quiet"]):
        rc, _, err, rss = measured(*cmd, timeout=60)
        assert rc in (1, 2) and "ep_start_end_ids.npy" in err and "cannot be CALVIN's" in err, err
        assert rss < 100 << 10, f"{cmd[0]}: {rss >> 10} MiB"
    assert not (tmp_path / "out").exists()


# --- 3. overlapping members and local/central name mismatches ------------------------------------

def central_entries(b: bytes):
    """(eocd offset, central directory offset, [raw entries]) of a zipfile-written archive."""
    e = b.rindex(b"PK\x05\x06")
    count, size, off = struct.unpack("<HII", b[e + 10:e + 20])
    out, p = [], off
    for _ in range(count):
        n, x, c = struct.unpack("<HHH", b[p + 28:p + 34])
        out.append(bytearray(b[p:p + 46 + n + x + c]))
        p += 46 + n + x + c
    return e, off, out


def with_central(b: bytes, entries) -> bytes:
    e, off, _ = central_entries(b)
    cd = b"".join(entries)
    eocd = bytearray(b[e:])
    struct.pack_into("<HHII", eocd, 8, len(entries), len(entries), len(cd), off)
    return b[:off] + cd + bytes(eocd)


def test_entries_sharing_one_member_are_refused_at_once(tmp_path):
    z = zip_of(MINI, tmp_path / "a.zip")
    b = z.read_bytes()
    _, _, entries = central_entries(b)
    victim = next(e for e in entries if b"episode_0000070.npz" in e)
    clones = []
    for i in range(400):  # 400 more frames that all inflate frame 70's bytes
        c = bytearray(victim)
        name = f"task_D_D/training/episode_{9_000_000 + i:07d}.npz".encode()
        n = struct.unpack("<H", c[28:30])[0]
        assert len(name) == n
        c[46:46 + n] = name
        clones.append(bytes(c))
    bomb = tmp_path / "bomb.zip"
    bomb.write_bytes(with_central(b, [bytes(e) for e in entries] + clones))
    for cmd in (["validate", bomb, "--quiet"], ["info", bomb, "--json"]):
        r = run(*cmd, timeout=30)
        assert r.rc == 2 and "overlap" in r.err and "share data" in r.err, r.err
        assert r.secs < 5


def test_a_central_name_that_its_local_header_does_not_have_is_refused(tmp_path):
    z = zip_of(MINI, tmp_path / "a.zip")
    b = z.read_bytes()
    _, _, entries = central_entries(b)
    for e in entries:  # the directory swaps frames 70 and 71 (their local headers do not)
        for a, b_ in ((b"episode_0000070.npz", b"episode_0000071.npz"), (b"episode_0000071.npz", b"episode_0000070.npz")):
            if e.endswith(a) or a in bytes(e[46:]):
                e[46:] = bytes(e[46:]).replace(a, b_)
                break
    bad = tmp_path / "renamed.zip"
    bad.write_bytes(with_central(b, [bytes(e) for e in entries]))
    with zipfile.ZipFile(bad) as zf, pytest.raises(zipfile.BadZipFile):
        zf.read("task_D_D/training/episode_0000071.npz")
    r = run("validate", bad, timeout=30)
    text = r.out + r.err
    assert r.rc == 1 and "episode_0000071.npz" in text and "episode_0000070.npz" in text and "differ" in text, text
    r = run("convert", bad, "--out", tmp_path / "out", "--to", "parquet", "--quiet")
    assert r.rc == 2 and "differ" in r.err, r.err
    assert not (tmp_path / "out").exists()


# --- 5. merge: no symlink from a shard reaches OUT -----------------------------------------------

def shard_run(tmp_path, *cmd, n=2, name="sh"):
    root = tmp_path / name
    for i in range(n):
        r = run(*cmd, "--out", root, "--num-shards", n, "--shard-index", i, "--quiet", timeout=60)
        assert r.rc == 0, r.err
    return root


def rehash(shard: Path, rel: str, manifest: str):
    """An attacker's edit: the manifest made to agree with the changed file (size and xxh3)."""
    m = json.loads((shard / manifest).read_text())
    data = (shard / rel).read_bytes()
    for f in m["files"]:
        if f["path"] == rel:
            f["bytes"] = len(data)
            f["xxh3"] = xxhash.xxh3_64_hexdigest(data)
    (shard / manifest).write_text(json.dumps(m))


@pytest.mark.parametrize("relative", [False, True])
def test_a_symlink_in_a_shard_never_reaches_out(tmp_path, relative):
    root = shard_run(tmp_path, "convert", MINI, "--to", "parquet")
    shard = root / "shard-0001-of-0002"
    victim = sorted(shard.glob("parquet/frames/*/*.parquet"))[0]
    outside = tmp_path / "outside.parquet"
    shutil.copy(victim, outside)  # the same bytes: the content hash passes
    victim.unlink()
    victim.symlink_to(os.path.relpath(outside, victim.parent) if relative else outside)
    out = tmp_path / "merged"
    r = run("merge", root, "--out", out, "--quiet", timeout=60)
    assert r.rc == 2 and "symlink" in r.err and victim.name in r.err, r.err
    assert not out.exists()
    # a folder on the way that is a link is refused the same way
    victim.unlink()
    shutil.copy(outside, victim)
    frames = shard / "parquet" / "frames"
    real = tmp_path / "real_frames"
    shutil.move(frames, real)
    frames.symlink_to(real)
    r = run("merge", root, "--out", out, "--quiet", timeout=60)
    assert r.rc == 2 and "symlink" in r.err, r.err
    assert not out.exists()


# --- 6. merge: the tensors it writes are ones numpy loads ----------------------------------------

def npy_bytes(arr=None, header=None):
    h = io.BytesIO()
    if header is not None:
        np.lib.format.write_array_header_1_0(h, header)
        return h.getvalue()
    np.save(h, arr)
    return h.getvalue()


def test_merge_refuses_shard_tensors_that_would_not_load(tmp_path):
    root = shard_run(tmp_path, "windows", MINI, "--unlabeled-len", 32, "--stride", 32)
    good = tmp_path / "good"
    assert run("merge", root, "--out", good, "--quiet", timeout=60).rc == 0
    single = tmp_path / "single"
    assert run("windows", MINI, "--out", single, "--unlabeled-len", 32, "--stride", 32, "--quiet").rc == 0
    # the merged manifest lists its files in the single run's order (byte for byte the same file)
    assert (good / "windows" / "features.json").read_bytes() != b""
    mf = lambda d: [f["path"] for f in json.loads((d / "windows" / "features.json").read_text())["files"]]
    assert mf(good) == mf(single)
    lab = np.load(root / "shard-0001-of-0002" / "windows" / "training" / "labeled.npy")
    cases = {
        # a shape whose product wraps a u64: no data behind it
        "wrap": npy_bytes(header={"descr": "<f4", "fortran_order": False, "shape": (lab.shape[0], 2 ** 61, 8)}),
        # another window length than the other shard's
        "length": npy_bytes(np.zeros((lab.shape[0], lab.shape[1] + 1, lab.shape[2]), lab.dtype)),
        # another feature width
        "width": npy_bytes(np.zeros((lab.shape[0], lab.shape[1], lab.shape[2] - 1), lab.dtype)),
        # another dtype
        "dtype": npy_bytes(lab.astype(np.float64)),
    }
    for what, data in cases.items():
        bad = tmp_path / f"bad_{what}"
        shutil.copytree(root, bad)
        shard = bad / "shard-0001-of-0002"
        (shard / "windows" / "training" / "labeled.npy").write_bytes(data)
        rehash(shard, "windows/training/labeled.npy", "windows/features.json")
        out = tmp_path / f"out_{what}"
        r = run("merge", bad, "--out", out, "--quiet", timeout=60)
        assert r.rc == 2 and "labeled.npy" in r.err, f"{what}: {r.rc} {r.err}"
        assert not out.exists(), what
    # a windows index naming episodes the split does not have, and frames of another shard
    bad = tmp_path / "bad_index"
    shutil.copytree(root, bad)
    shard = bad / "shard-0001-of-0002"
    fi = np.load(shard / "windows" / "training" / "frames_index.npy")
    fi[:, 1] += 100_000
    np.save(shard / "windows" / "training" / "frames_index.npy", fi)
    rehash(shard, "windows/training/frames_index.npy", "windows/features.json")
    r = run("merge", bad, "--out", tmp_path / "out_index", "--quiet", timeout=60)
    assert r.rc == 2 and "frames_index.npy" in r.err and "not among this shard's frames" in r.err, r.err
    bad = tmp_path / "bad_episodes"
    shutil.copytree(root, bad)
    shard = bad / "shard-0001-of-0002"
    li = np.load(shard / "windows" / "training" / "labeled_index.npy")
    li[:, 1] = 10_000
    np.save(shard / "windows" / "training" / "labeled_index.npy", li)
    rehash(shard, "windows/training/labeled_index.npy", "windows/features.json")
    r = run("merge", bad, "--out", tmp_path / "out_ep", "--quiet", timeout=60)
    assert r.rc == 2 and "labeled_index" in r.err and "disagree" in r.err, r.err


def test_merge_refuses_a_lerobot_data_file_of_another_split(tmp_path):
    root = shard_run(tmp_path, "convert", MINI, "--to", "lerobot", "--images", "none")
    assert run("merge", root, "--out", tmp_path / "good", "--quiet", timeout=60).rc == 0
    shard = root / "shard-0000-of-0002"
    rel = "lerobot/training/data/chunk-000/file-000.parquet"
    other = shard / "lerobot/validation/data/chunk-000/file-000.parquet"
    import pyarrow.parquet as pq
    rows = pq.read_metadata(other).num_rows
    shutil.copy(other, shard / rel)
    rehash(shard, rel, "manifest.json")
    m = json.loads((shard / "manifest.json").read_text())
    for f in m["files"]:  # the attacker makes the row count agree too
        if f["path"] == rel:
            f["rows"] = rows
    (shard / "manifest.json").write_text(json.dumps(m))
    out = tmp_path / "merged"
    r = run("merge", root, "--out", out, "--quiet", timeout=60)
    assert r.rc == 2 and "file-000.parquet" in r.err and "not this shard's data" in r.err, r.err
    assert not out.exists()


# --- 7. frame-name twins --------------------------------------------------------------------------

def test_frame_name_twins_are_stray_files_as_in_the_extracted_folder(tmp_path):
    twin = np.load(MINI / "training" / "episode_0000072.npz")
    buf = io.BytesIO()
    np.savez_compressed(buf, **{k: twin[k] for k in twin.files})

    def add(z):
        z.writestr("task_D_D/training/episode_71.npz", buf.getvalue())
        z.writestr("task_D_D/training/episode_00000071.npz", buf.getvalue())

    z = zip_of(MINI, tmp_path / "twins.zip", extra=add)
    out_zip, out_dir = tmp_path / "from_zip", tmp_path / "from_dir"
    assert run("convert", z, "--out", out_zip, "--to", "parquet", "--quiet").rc == 0
    ext = tmp_path / "ext"
    with zipfile.ZipFile(z) as zf:
        zf.extractall(ext)
    assert run("convert", ext / "task_D_D", "--out", out_dir, "--to", "parquet", "--quiet").rc == 0
    import pyarrow.compute as pc
    a, b = frames_table(out_zip), frames_table(out_dir)
    assert a.equals(b)
    row = a.filter(pc.equal(a.column("frame"), 71))
    want = np.load(MINI / "training" / "episode_0000071.npz")["robot_obs"]
    assert row.num_rows == 1 and row.column("tcp_pos_x")[0].as_py() == want[0] != twin["robot_obs"][0]


# --- 8. OUT below a folder whose name is not UTF-8 -----------------------------------------------

def test_out_under_a_non_utf8_folder_is_a_clear_error_not_a_panic(tmp_path):
    odd = Path(os.fsdecode(bytes(tmp_path) + b"/caf\xe9"))
    odd.mkdir()
    for cmd in (["convert", MINI, "--to", "parquet"], ["stats", MINI],
                ["windows", MINI, "--unlabeled-len", 32, "--stride", 32]):
        r = run(*cmd, "--out", odd / "out", "--quiet", timeout=60)
        assert r.rc == 2 and "UTF-8" in r.err and "internal error" not in r.err, r.err
        assert not (odd / "out").exists()
    assert os.listdir(odd) == []


# --- 9. verify: two digests for one archive -------------------------------------------------------

def test_verify_refuses_two_digests_for_one_archive(tmp_path):
    z = zip_of(MINI, tmp_path / "task_D_D.zip")
    import hashlib
    h = hashlib.sha256(z.read_bytes()).hexdigest()
    for lines in ([h, "0" * 64], ["0" * 64, h]):
        (tmp_path / "sha256sum.txt").write_text("".join(f"{x}  task_D_D.zip\n" for x in lines))
        r = run("verify", z, timeout=60)
        assert r.rc == 2 and "lines 1 and 2" in r.err and "two digests" in r.err, r.err
    (tmp_path / "sha256sum.txt").write_text(f"{h}  task_D_D.zip\n{h}  task_D_D.zip\n")
    assert run("verify", z, timeout=60).rc == 0


# --- 10. validate checks a STORED frame's outer CRC-32 --------------------------------------------

def test_validate_finds_a_flipped_byte_in_a_stored_frame(tmp_path):
    z = zip_of(MINI, tmp_path / "stored.zip", method=zipfile.ZIP_STORED)
    b = bytearray(z.read_bytes())
    with zipfile.ZipFile(z) as zf:
        info = zf.getinfo("task_D_D/training/episode_0000075.npz")
    # the modification time in the inner npz's first local header: no inner member's CRC covers
    # it and no reader uses it, but the outer CRC-32 does (zipfile refuses the member)
    start = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra)
    assert bytes(b[start:start + 4]) == b"PK\x03\x04"
    b[start + 10] ^= 0xFF
    bad = tmp_path / "flipped.zip"
    bad.write_bytes(bytes(b))
    with zipfile.ZipFile(bad) as zf, pytest.raises(zipfile.BadZipFile):
        zf.read("task_D_D/training/episode_0000075.npz")
    r = run("validate", bad, timeout=60)
    assert r.rc == 1 and "episode_0000075.npz" in r.out + r.err and "CRC-32" in r.out + r.err, r.out + r.err


# --- smaller findings -----------------------------------------------------------------------------

def test_bytes_appended_after_the_end_record_are_read_as_zipfile_reads_them(tmp_path):
    z = zip_of(MINI, tmp_path / "a.zip")
    g = tmp_path / "g.zip"
    g.write_bytes(z.read_bytes() + b"trailing bytes of a botched upload" * 10)
    with zipfile.ZipFile(g) as zf:
        assert zf.testzip() is None
    a = json.loads(run("info", z, "--json").out)
    r = run("info", g, "--json")
    assert r.rc == 0, r.err
    b = json.loads(r.out)
    strip = lambda d: [{k: v for k, v in s.items() if k != "path"} for s in d["splits"]]
    assert strip(b) == strip(a) and b["archive"]["truncated"] is None


def test_a_multi_disk_zip64_record_is_refused(tmp_path):
    z = zip_of(MINI, tmp_path / "a.zip")
    b = bytearray(z.read_bytes())
    e = b.rindex(b"PK\x05\x06")
    struct.pack_into("<H", b, e + 4, 1)  # "this is disk 1"
    bad = tmp_path / "disk.zip"
    bad.write_bytes(bytes(b))
    r = run("info", bad, "--json")
    assert r.rc == 2 and "multi-disk" in r.err, r.err


def test_a_fifo_as_dataset_or_side_file_is_named_as_such(tmp_path):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    r = run("info", fifo, timeout=10)
    assert r.rc == 2 and "FIFO" in r.err and "DATASET -" in r.err, r.err
    ds = tmp_path / "ds"
    shutil.copytree(MINI, ds)
    (ds / "training" / "statistics.yaml").unlink(missing_ok=True)
    os.mkfifo(ds / "training" / "statistics.yaml")
    r = run("validate", ds, timeout=10)
    assert r.rc == 1 and "statistics.yaml" in r.out + r.err and "FIFO" in r.out + r.err, r.out + r.err
