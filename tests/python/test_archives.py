"""CALVIN straight from the download (issue 24): zip archives read in place, truncated ones, a
stream from a pipe and through curl, and `verify`.

Archives are made as users get them: by Debian's Info-ZIP (`zip -r`, as a release is made, and
`zip -0 -r`), and by Python's zipfile (deflated, forced zip64, members shuffled; and written to a
pipe, which gives data descriptors). Every command's output from an archive must equal its output
from the extracted folder; only the recorded source path may differ.
"""

import hashlib
import json
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from conftest import FIXTURES, dataset_path, tool_path

if shutil.which("zip") is None:
    pytest.skip("Info-ZIP's zip not installed (apt-get install zip unzip curl, as .ci/run does)",
                allow_module_level=True)

ARCHIVES = ["infozip", "infozip_stored", "python_zip64_shuffled"]
# How outputs name an archive read from a pipe (its top folder follows).
STDIN = ["<stdin>/mini_D", "<stdin>/calvin_sim_sample"]


def make_archive(src: Path, dest: Path, kind: str) -> Path:
    """`src` (a CALVIN folder) zipped as `kind`, its folder name as the archive's top folder."""
    if kind.startswith("infozip"):
        level = ["-0"] if kind == "infozip_stored" else []
        subprocess.run(["zip", "-r", "-q", *level, str(dest), src.name], cwd=src.parent, check=True)
        return dest
    files = sorted(p for p in src.rglob("*") if p.is_file())
    random.Random(7).shuffle(files)
    with zipfile.ZipFile(dest, "w", zipfile.ZIP_DEFLATED) as z:
        for p in files:
            name = f"{src.name}/{p.relative_to(src).as_posix()}"
            with z.open(zipfile.ZipInfo(name, date_time=(2023, 1, 1, 0, 0, 0)), "w", force_zip64=True) as w:
                w.write(p.read_bytes())
    return dest


@pytest.fixture(scope="module")
def archives(tmp_path_factory):
    cache = {}

    def get(name, kind):
        if (name, kind) not in cache:
            d = tmp_path_factory.mktemp(f"zip-{name}-{kind}")
            cache[(name, kind)] = make_archive(dataset_path(name), d / f"{name}.zip", kind)
        return cache[(name, kind)]

    return get


def files_of(root: Path):
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())


def without_source(v):
    """A JSON document with its recorded source path (the one thing that differs) removed, and
    the byte counts of MCAP and JSON files (which hold that path)."""
    if isinstance(v, dict):
        if str(v.get("path", "")).endswith((".mcap", ".json")):
            v = {k: x for k, x in v.items() if k != "bytes"}
        return {k: without_source(x) for k, x in v.items() if k not in ("source", "root", "archive")}
    if isinstance(v, list):
        return [without_source(x) for x in v]
    return v


def normalized_json(raw: bytes, subs):
    text = raw.decode()
    for s in sorted(subs, key=len, reverse=True):
        text = text.replace(s, "SRC")
    return without_source(json.loads(text))


def source_names(src: Path):
    """How outputs may name a DATASET: as given and resolved (a folder in an archive: the
    archive's path and the folder in it)."""
    if src.suffix == ".zip":
        with zipfile.ZipFile(src) as z:
            top = z.infolist()[0].filename.split("/")[0]
        return [f"{src}/{top}", f"{src.resolve()}/{top}", str(src), str(src.resolve())]
    return [str(src), str(src.resolve())]


def mcap_content(path: Path):
    """Every message (topic, times, bytes) and every metadata record but the source path."""
    with open(path, "rb") as f:
        r = make_reader(f, validate_crcs=True)
        msgs = [(c.topic, m.log_time, m.publish_time, m.data) for _, c, m in r.iter_messages()]
        meta = []
        for rec in r.iter_metadata():
            md = dict(rec.metadata)
            md.pop("source", None)
            meta.append((rec.name, sorted(md.items())))
        atts = [(a.name, a.data) for a in r.iter_attachments()]
    return msgs, meta, atts


def assert_same_output(a: Path, b: Path, subs=()):
    """Two OUT folders: the same files; each byte-identical but for the recorded source
    (`subs`: the ways the two DATASETs may be named)."""
    assert files_of(a) == files_of(b)
    for rel in files_of(a):
        x, y = (a / rel).read_bytes(), (b / rel).read_bytes()
        if x == y:
            continue
        if rel.endswith(".json"):
            assert normalized_json(x, [*subs, str(a)]) == normalized_json(y, [*subs, str(b)]), rel
        elif rel.endswith(".mcap"):
            assert mcap_content(a / rel) == mcap_content(b / rel), rel
        else:
            raise AssertionError(f"{rel} differs")


def run_all(tool, src, out: Path, lerobot=True):
    """The commands that read a dataset, each into its own folder under `out`."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "info.json").write_text(tool("info", src, "--json").stdout)
    v = tool("validate", src, "-q")
    (out / "validate.txt").write_text(v.stdout + v.stderr)
    tool("convert", src, "--to", "parquet,mcap", "--out", out / "convert", "-q")
    tool("windows", src, "--unlabeled-len", "32", "--labeled-len", "16", "--out", out / "windows", "-q")
    tool("stats", src, "--calvin-yaml", "--out", out / "stats", "-q")
    tool("split", src, "--n", "1", "--allow-short", "--out", out / "split", "-q")
    tool("report", src, "--out", out / "report" / "report.html", "-q")
    if lerobot:
        tool("convert", src, "--to", "lerobot", "--video-codec", "libx264rgb", "--video-crf", "0",
             "--video-pix-fmt", "rgb24", "--out", out / "lerobot", "-q")
    else:
        tool("convert", src, "--to", "lerobot", "--images", "none", "--out", out / "lerobot", "-q")
    (out / "dump.jsonl").write_text(tool("dump", src, "--split", "validation", "--episode", "0").stdout)


def normalized_report(p: Path, subs):
    text = p.read_text()
    for s in sorted(subs, key=len, reverse=True):
        text = text.replace(s, "SRC")
    return text


@pytest.mark.parametrize("kind", ARCHIVES)
@pytest.mark.parametrize("name", ["mini_D", "sim_sample"])
def test_every_command_from_an_archive_equals_the_folder(tool, tmp_path, archives, name, kind):
    src = dataset_path(name)
    zp = archives(name, kind)
    lerobot = shutil.which("ffmpeg") is not None and kind == "infozip"
    run_all(tool, src, tmp_path / "dir", lerobot)
    run_all(tool, zp, tmp_path / "zip", lerobot)
    subs = source_names(src) + source_names(zp)
    for d in ["convert", "windows", "stats", "split", "lerobot"]:
        assert_same_output(tmp_path / "dir" / d, tmp_path / "zip" / d, subs)
    assert normalized_report(tmp_path / "dir" / "validate.txt", subs) == \
        normalized_report(tmp_path / "zip" / "validate.txt", subs)
    assert (tmp_path / "zip" / "dump.jsonl").read_text() == (tmp_path / "dir" / "dump.jsonl").read_text()
    assert (tmp_path / "zip" / "stats" / "statistics.yaml").read_bytes() == \
        (tmp_path / "dir" / "stats" / "statistics.yaml").read_bytes()
    info_dir = json.loads((tmp_path / "dir" / "info.json").read_text())
    info_zip = json.loads((tmp_path / "zip" / "info.json").read_text())
    assert normalized_json((tmp_path / "dir" / "info.json").read_bytes(), subs) == \
        normalized_json((tmp_path / "zip" / "info.json").read_bytes(), subs)
    assert info_zip["archive"]["kind"] == "zip" and info_zip["archive"]["truncated"] is None
    assert info_zip["archive"]["members"] == len(zipfile.ZipFile(zp).infolist())
    # The report's numbers: the page is the same once the dataset's path is taken out.
    zroot = info_zip["root"]
    assert normalized_report(tmp_path / "dir" / "report" / "report.html", subs) == \
        normalized_report(tmp_path / "zip" / "report" / "report.html", subs)


def state_outputs(tool, src, out: Path, *extra, stdin=None):
    """convert --to parquet, windows and stats from `src` (- reads `stdin`)."""
    exe = str(tool_path())
    for args in (["convert", "--to", "parquet"], ["windows", "--unlabeled-len", "32", "--labeled-len", "16"],
                 ["stats", "--calvin-yaml"]):
        sub = out / args[0]
        cmd = [exe, args[0], str(src), *args[1:], "--out", str(sub), "-q", *extra]
        if callable(stdin):
            with stdin() as f:
                p = subprocess.run(cmd, stdin=f, capture_output=True)
        else:
            p = subprocess.run(cmd, input=stdin, capture_output=True)
        assert p.returncode == 0, p.stderr.decode()


@pytest.mark.parametrize("name", ["mini_D", "sim_sample"])
def test_a_stream_through_a_pipe_equals_the_folder(tool, tmp_path, archives, name):
    src = dataset_path(name)
    state_outputs(tool, src, tmp_path / "dir")
    # Info-ZIP as released, read from a pipe; and --stream-memory-mb 0: every row spilled.
    for kind, extra in (("infozip", []), ("python_zip64_shuffled", ["--stream-memory-mb", "0"])):
        zp = archives(name, kind)
        state_outputs(tool, "-", tmp_path / kind, *extra, stdin=lambda: open(zp, "rb"))
        for d in ("convert", "windows", "stats"):
            assert_same_output(tmp_path / "dir" / d, tmp_path / kind / d, source_names(src) + STDIN)
    # Written to a pipe by zip itself and by Python's zipfile: data descriptors, sizes unknown.
    for kind in ("zip-stdout", "python-stdout"):
        if kind == "zip-stdout":
            prod = subprocess.run(["zip", "-r", "-q", "-", src.name], cwd=src.parent, capture_output=True,
                                  check=True).stdout
        else:
            script = ("import sys, zipfile, pathlib\n"
                      "src = pathlib.Path(sys.argv[1])\n"
                      "with zipfile.ZipFile(sys.stdout.buffer, 'w', zipfile.ZIP_DEFLATED) as z:\n"
                      "    for p in sorted(src.rglob('*'), reverse=True):\n"
                      "        if p.is_file(): z.write(p, f'{src.name}/{p.relative_to(src).as_posix()}')\n")
            prod = subprocess.run([sys.executable, "-c", script, str(src)], capture_output=True, check=True).stdout
        # Python writing to an unseekable stream sets bit 3 (a data descriptor) on every member.
        state_outputs(tool, "-", tmp_path / kind, stdin=prod)
        for d in ("convert", "windows", "stats"):
            assert_same_output(tmp_path / "dir" / d, tmp_path / kind / d, source_names(src) + STDIN)


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_stream_through_curl_from_a_local_server(tool, tmp_path, archives):
    if shutil.which("curl") is None:
        pytest.skip("curl not installed (apt-get install curl, as .ci/run does)")
    zp = archives("mini_D", "infozip")
    digest = hashlib.sha256(zp.read_bytes()).hexdigest()
    port = free_port()
    server = subprocess.Popen([sys.executable, "-m", "http.server", str(port), "--bind", "127.0.0.1",
                               "--directory", str(zp.parent)], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    try:
        url = f"http://127.0.0.1:{port}/{zp.name}"
        for _ in range(100):
            if subprocess.run(["curl", "-sfI", url], capture_output=True).returncode == 0:
                break
            time.sleep(0.05)
        exe = str(tool_path())
        out = tmp_path / "curl"
        p = subprocess.run(f"curl -sf {url} | {exe} convert - --to parquet --out {out} -q --sha256 {digest}",
                           shell=True, capture_output=True, text=True)
        assert p.returncode == 0, p.stderr
        ref = tmp_path / "ref"
        tool("convert", FIXTURES / "mini_D", "--to", "parquet", "--out", ref, "-q")
        assert_same_output(ref, out, source_names(FIXTURES / "mini_D") + STDIN)
        # A wrong digest: the run fails and writes nothing.
        bad = tmp_path / "bad"
        p = subprocess.run(f"curl -sf {url} | {exe} convert - --to parquet --out {bad} -q --sha256 {'0' * 64}",
                           shell=True, capture_output=True, text=True)
        assert p.returncode == 2 and "SHA-256 mismatch" in p.stderr and digest in p.stderr, p.stderr
        assert not bad.exists()
    finally:
        server.send_signal(signal.SIGTERM)
        server.wait(timeout=10)


def test_outputs_that_need_images_say_they_need_a_seekable_archive(tmp_path, archives):
    zp = archives("mini_D", "infozip")
    exe = str(tool_path())
    with open(zp, "rb") as f:
        p = subprocess.run([exe, "convert", "-", "--to", "mcap", "--out", str(tmp_path / "o")], stdin=f,
                           capture_output=True, text=True)
    assert p.returncode == 2 and "seekable" in p.stderr and "--images none" in p.stderr, p.stderr
    assert not (tmp_path / "o").exists()
    # State-only MCAP and LeRobot from the pipe equal the folder's.
    subs = source_names(FIXTURES / "mini_D") + STDIN
    for to in ("mcap", "lerobot"):
        with open(zp, "rb") as f:
            p = subprocess.run([exe, "convert", "-", "--to", to, "--images", "none", "--out", str(tmp_path / to)],
                               stdin=f, capture_output=True, text=True)
        assert p.returncode == 0, p.stderr
        ref = tmp_path / f"ref-{to}"
        subprocess.run([exe, "convert", str(FIXTURES / "mini_D"), "--to", to, "--images", "none", "--out", str(ref),
                        "-q"], check=True)
        assert_same_output(ref, tmp_path / to, subs)
    # validate reads the state vectors from the pipe.
    with open(zp, "rb") as f:
        p = subprocess.run([exe, "validate", "-"], stdin=f, capture_output=True, text=True)
    assert p.returncode == 0 and "340 frames" in p.stdout + p.stderr, p.stdout + p.stderr


# --- truncated archives ----------------------------------------------------------------------


def complete_members(zp: Path, cut: int):
    """Members of `zp` whose local record ends at or before byte `cut` (from its central
    directory, as Python reads it): what a truncated copy holds whole."""
    out = []
    with zipfile.ZipFile(zp) as z, open(zp, "rb") as f:
        for info in z.infolist():
            f.seek(info.header_offset + 26)
            n, x = np.frombuffer(f.read(4), "<u2")
            end = info.header_offset + 30 + int(n) + int(x) + info.compress_size
            if end <= cut:
                out.append(info)
    return out


def expected_folder(zp: Path, cut: int, dest: Path) -> Path:
    """The folder a user would have extracted from the complete members of a truncated archive,
    with what calvin-tool does about missing side files written the way CALVIN writes them: a
    split without ep_start_end_ids.npy gets its runs of consecutive frames (numpy), a training
    split without scene_info.npy is left out."""
    with zipfile.ZipFile(zp) as z:
        for info in complete_members(zp, cut):
            z.extract(info, dest)
    root = dest / "mini_D"
    for split in ("training", "validation"):
        d = root / split
        if not d.is_dir():
            continue
        frames = sorted(int(p.stem.split("_")[1]) for p in d.glob("episode_*.npz"))
        if not frames and not (d / "ep_start_end_ids.npy").exists():
            shutil.rmtree(d)
            continue
        if not (d / "ep_start_end_ids.npy").exists():
            runs = []
            for f in frames:
                if runs and runs[-1][1] + 1 == f:
                    runs[-1][1] = f
                else:
                    runs.append([f, f])
            np.save(d / "ep_start_end_ids.npy", np.array(runs, dtype=np.int64).reshape(-1, 2))
        if split == "training" and not (d / "scene_info.npy").exists():
            shutil.rmtree(d)
    return root


def cut_copy(zp: Path, cut: int, dest: Path) -> Path:
    dest.write_bytes(zp.read_bytes()[:cut])
    return dest


def truncation_offsets(zp: Path):
    data = zp.read_bytes()
    with zipfile.ZipFile(zp) as z:
        infos = z.infolist()
    cd = data.rfind(b"PK\x01\x02", 0, len(data))
    cd_start = data.find(b"PK\x01\x02")
    rng = random.Random(24)
    cuts = sorted(rng.sample(range(100, cd_start), 20))
    boundary = infos[len(infos) // 2].header_offset  # exactly where a member begins
    inside_cd = (cd_start + cd) // 2
    return cuts, boundary, inside_cd


def test_truncated_archives_skip_bad_equals_the_complete_frames(tool, tmp_path, archives):
    zp = archives("mini_D", "infozip")
    cuts, boundary, inside_cd = truncation_offsets(zp)
    exe = str(tool_path())
    for i, cut in enumerate(cuts + [boundary, inside_cd]):
        case = tmp_path / f"cut{i}"
        case.mkdir()
        part = cut_copy(zp, cut, case / "mini_D.zip")
        # Without --skip-bad: a clear error naming where it ends and --skip-bad; no OUT.
        p = subprocess.run([exe, "convert", str(part), "--to", "parquet", "--out", str(case / "strict"), "-q"],
                           capture_output=True, text=True, timeout=60)
        assert p.returncode == 2, p.stderr
        assert "truncated" in p.stderr and "--skip-bad" in p.stderr and "byte" in p.stderr, p.stderr
        assert not (case / "strict").exists()
        want = expected_folder(zp, cut, case / "extracted")
        if not want.exists() or not any(want.iterdir()):
            p = subprocess.run([exe, "convert", str(part), "--to", "parquet", "--out", str(case / "got"), "-q",
                                "--skip-bad"], capture_output=True, text=True, timeout=60)
            assert p.returncode == 2 and "panicked" not in p.stderr, p.stderr
            continue
        got = case / "got"
        p = subprocess.run([exe, "convert", str(part), "--to", "parquet", "--out", str(got), "-q", "--skip-bad"],
                           capture_output=True, text=True, timeout=60)
        assert p.returncode == 0, (cut, p.stderr)
        ref = case / "ref"
        tool("convert", want, "--to", "parquet", "--out", ref, "-q", "--skip-bad")
        for rel in files_of(ref / "parquet"):
            assert (ref / "parquet" / rel).read_bytes() == (got / "parquet" / rel).read_bytes(), (cut, rel)
        assert files_of(ref / "parquet") == files_of(got / "parquet"), cut
        problems = json.loads((got / "problems.json").read_text())["problems"]
        assert problems[0]["kind"] == "archive" and f"byte" in problems[0]["reason"], problems[0]
        # The same bytes through a pipe give the same output.
        if i % 5 == 0:
            piped = case / "piped"
            with open(part, "rb") as f:
                p = subprocess.run([exe, "convert", "-", "--to", "parquet", "--out", str(piped), "-q", "--skip-bad"],
                                   stdin=f, capture_output=True, text=True, timeout=60)
            assert p.returncode == 0, p.stderr
            for rel in files_of(ref / "parquet"):
                assert (ref / "parquet" / rel).read_bytes() == (piped / "parquet" / rel).read_bytes(), (cut, rel)


def test_truncated_archive_error_names_offset_and_missing_frames(tool, tmp_path):
    """Side files first, then frames in order (as a sorted `zip` would store them), cut inside a
    training frame: the error names the byte, the first missing frame and --skip-bad."""
    src = FIXTURES / "mini_D"
    files = sorted((p for p in src.rglob("*") if p.is_file()), key=lambda p: (p.suffix == ".npz", str(p)))
    zp = tmp_path / "sorted.zip"
    with zipfile.ZipFile(zp, "w", zipfile.ZIP_DEFLATED) as z:
        for p in files:
            z.write(p, f"mini_D/{p.relative_to(src).as_posix()}")
    with zipfile.ZipFile(zp) as z:
        victim = [i for i in z.infolist() if i.filename.endswith("training/episode_0000120.npz")][0]
    cut = victim.header_offset + 40
    part = cut_copy(zp, cut, tmp_path / "mini_D.zip")
    p = tool("convert", part, "--to", "parquet", "--out", tmp_path / "o", "-q", check=False)
    assert p.returncode == 2 and not (tmp_path / "o").exists()
    assert f"byte {victim.header_offset}" in p.stderr, p.stderr
    assert "frames of its recordings missing (first episode_0000120.npz" in p.stderr, p.stderr
    assert "--skip-bad" in p.stderr
    info = json.loads(tool("info", part, "--json").stdout)
    assert info["archive"]["truncated"]["bytes"] == cut
    assert info["archive"]["truncated"]["complete_bytes"] == victim.header_offset
    assert info["archive"]["central_directory"] is False
    human = tool("info", part).stdout
    assert f"TRUNCATED: the archive ends" in human and "--skip-bad" in human, human
    # With --skip-bad: frames 70..119 of the first recording, nothing after.
    tool("convert", part, "--to", "parquet", "--out", tmp_path / "ok", "-q", "--skip-bad")
    import pyarrow.parquet as pq
    parts = sorted((tmp_path / "ok" / "parquet" / "frames" / "split=training").glob("*.parquet"))
    frames = [f for p in parts for f in pq.read_table(p).column("frame").to_pylist()]
    assert sorted(frames) == list(range(70, 120))


def test_truncated_archive_memory_is_bounded_and_nothing_hangs(tmp_path, archives):
    """A lying local header (a 4 GiB member) at the cut: refused, bounded memory, no hang."""
    import resource
    zp = archives("mini_D", "infozip_stored")
    data = bytearray(zp.read_bytes())
    with zipfile.ZipFile(zp) as z:
        info = z.infolist()[5]
    # compressed and uncompressed size of member 5's local header: 0xFFFFFFF0, then cut.
    at = info.header_offset
    data[at + 18:at + 26] = (0xFFFFFFF0).to_bytes(4, "little") * 2
    bad = tmp_path / "mini_D.zip"
    bad.write_bytes(bytes(data[: at + 4096]))
    exe = str(tool_path())
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    for args in (["info", str(bad)], ["convert", str(bad), "--to", "parquet", "--out", str(tmp_path / "o"), "-q",
                                       "--skip-bad"]):
        p = subprocess.run([exe, *args], capture_output=True, text=True, timeout=60)
        assert "panicked" not in p.stderr and "internal error" not in p.stderr, p.stderr
    with open(bad, "rb") as f:
        p = subprocess.run([exe, "convert", "-", "--to", "parquet", "--out", str(tmp_path / "p"), "-q",
                            "--skip-bad"], stdin=f, capture_output=True, text=True, timeout=60)
    assert "panicked" not in p.stderr and "internal error" not in p.stderr, p.stderr
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    assert max(peak, before) < 400 * 1024, f"peak RSS {peak} KiB"


def test_missing_scene_info_leaves_the_split_out_unless_scene_is_named(tool, tmp_path):
    """A truncated archive whose training scene_info.npy did not arrive: the split is left out
    (and said) with --skip-bad, or read as the scene --scene names."""
    src = FIXTURES / "mini_D"
    zp = tmp_path / "late.zip"
    names = sorted(p for p in src.rglob("*") if p.is_file())
    # scene_info.npy last, then cut inside it: every other member is complete.
    names.sort(key=lambda p: p.name == "scene_info.npy")
    with zipfile.ZipFile(zp, "w", zipfile.ZIP_STORED) as z:
        for p in names:
            z.write(p, f"mini_D/{p.relative_to(src).as_posix()}")
    with zipfile.ZipFile(zp) as z:
        si = [i for i in z.infolist() if i.filename.endswith("scene_info.npy")][0]
    part = cut_copy(zp, si.header_offset + 10, tmp_path / "mini_D.zip")
    out = tmp_path / "o"
    tool("convert", part, "--to", "parquet", "--out", out, "-q", "--skip-bad")
    problems = json.loads((out / "problems.json").read_text())["problems"]
    assert any("scene_info.npy" in p["file"] and "--scene" in p["reason"] for p in problems), problems
    assert not (out / "parquet" / "frames" / "split=training").exists()
    assert (out / "parquet" / "frames" / "split=validation").exists()
    named = tmp_path / "named"
    tool("convert", part, "--to", "parquet", "--out", named, "-q", "--skip-bad", "--scene", "D")
    ref = tmp_path / "ref"
    tool("convert", src, "--to", "parquet", "--out", ref, "-q")
    for rel in files_of(ref / "parquet"):
        assert (ref / "parquet" / rel).read_bytes() == (named / "parquet" / rel).read_bytes(), rel


# --- verify ----------------------------------------------------------------------------------


def test_verify(tool, tmp_path, archives):
    zp = archives("mini_D", "infozip_stored")
    d = tmp_path / "dl"
    d.mkdir()
    good = d / "task_D_D.zip"
    shutil.copy(zp, good)
    digest = hashlib.sha256(good.read_bytes()).hexdigest()
    (d / "sha256sum.txt").write_text(f"{digest}  task_D_D.zip\n{'1' * 64}  task_ABC_D.zip\n")
    p = tool("verify", good, "-q")
    assert p.returncode == 0 and "SHA-256 OK" in p.stdout and "structure OK" in p.stdout, p.stdout
    # The download folder itself is a DATASET: the one zip in it (beside its sha256sum.txt).
    assert json.loads(tool("info", d, "--json").stdout)["archive"]["path"] == str(good)
    # A flipped byte inside a member's data: the CRC failure names the member.
    with zipfile.ZipFile(good) as z:
        victim = [i for i in z.infolist() if i.filename.endswith("episode_0000100.npz")][0]
    data = bytearray(good.read_bytes())
    at = victim.header_offset + 30 + len(victim.filename.encode()) + len(victim.extra) + 500
    data[at] ^= 0x40
    flipped = d / "flipped" / "task_D_D.zip"
    flipped.parent.mkdir()
    flipped.write_bytes(bytes(data))
    p = tool("verify", flipped, "--sha256sum", d / "sha256sum.txt", "-q", check=False)
    assert p.returncode == 1, p.stdout
    assert "episode_0000100.npz" in p.stdout and "CRC-32" in p.stdout, p.stdout
    assert "MISMATCH" in p.stdout
    # A wrong checksum: non-zero, naming the archive.
    (d / "sha256sum.txt").write_text(f"{'2' * 64}  task_D_D.zip\n")
    p = tool("verify", good, "-q", check=False)
    assert p.returncode == 1 and str(good) in p.stdout and "MISMATCH" in p.stdout, p.stdout
    # Two zips in one folder: which one is meant is asked, not guessed.
    shutil.copy(zp, d / "task_ABC_D.zip")
    p = tool("info", d, check=False)
    assert p.returncode == 2 and "holds 2 zip archives" in p.stderr and "task_ABC_D.zip" in p.stderr, p.stderr
    # Truncated: non-zero, saying so.
    cut = d / "cut" / "task_D_D.zip"
    cut.parent.mkdir()
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    p = tool("verify", cut, "-q", check=False)
    assert p.returncode == 1 and "TRUNCATED" in p.stdout, p.stdout
