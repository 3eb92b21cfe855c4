#!/usr/bin/env python3
"""HTTP benchmark (issue 36): two targets straight from a zip's URL against downloading the zip
first (curl, and aria2c -x16), on a local server throttled as CALVIN's users see theirs.

    .venv/bin/python bench/http_remote.py [--frames 20000] [--throttle-kib 600] [--latency-ms 50] [--write docs/BENCHMARKS.md]
    .venv/bin/python bench/http_remote.py --smoke    # fixtures/mini_D, no throttle: every way agrees; nothing timed

Targets: the state tables (`convert --to parquet`) and an annotated training subset (`convert --to
calvin --frames annotated --keys` the state vectors and both RGB cameras).

Data: bench/make_data.py (CALVIN-sized npz, ~245 KB a frame) under /tmp/calvin-bench-<frames>,
zipped by Info-ZIP as a release is (`zip -r`, deflated). The servers are tests/python/range_server.py
on 127.0.0.1: `--throttle-kib` per connection, `--latency-ms` before every answer. Each way is
one cold run (an empty cache, a fresh download): the times are the network's, which a second run
would not pay. Every output is checked equal (file bytes) to the same command's on the local zip.

The curl download (one connection: archive size / throttle, ~2 h for 20,000 frames) runs from the
start against a server of its own while the other ways run one after another against the first, so
the whole benchmark takes about as long as curl alone. Each server counts only its own bytes; the
throttle is per connection, so the two do not share a bandwidth, only the machine's two cores.

Named http_remote.py, not http.py: a script in bench/ has bench/ first on sys.path, and a
bench/http.py would shadow the standard library's `http` package (bench/loader.py broke on it).
"""
import argparse
import datetime
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
# This file's folder first on the path would make `http` this script, not the standard library's.
sys.path = [q for q in sys.path if os.path.abspath(q or ".") != HERE]
sys.path.insert(0, os.path.join(ROOT, "tests", "python"))
from range_server import Server  # noqa: E402

BEGIN, END = "<!-- http:begin (written by bench/http_remote.py) -->", "<!-- http:end -->"
# CALVIN_TOOL: a copy of the binary, so that a build during this long run does not change it.
TOOL = os.environ.get("CALVIN_TOOL") or os.path.join(ROOT, "target", "release", "calvin-tool")


def timed(cmd):
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        raise SystemExit(f"bench: {' '.join(cmd)} failed ({p.returncode}):\n{p.stderr[-2000:]}")
    return time.perf_counter() - t0


def files_of(root):
    return sorted(os.path.relpath(os.path.join(d, f), root) for d, _, fs in os.walk(root) for f in fs)


def same_tree(a, b, suffix=""):
    """Every file under a (ending in suffix) is under b with the same bytes, and no other."""
    fa = [f for f in files_of(a) if f.endswith(suffix)]
    fb = [f for f in files_of(b) if f.endswith(suffix)]
    assert fa == fb and fa, (a, b, fa[:5], fb[:5])
    for f in fa:
        if os.path.basename(f) == "manifest.json":
            # It names its source: the zip's path or URL. Everything else in it must agree.
            ma, mb = (json.load(open(os.path.join(r, f))) for r in (a, b))
            ma.pop("source"), mb.pop("source")
            assert ma == mb, f"{b}/{f}"
            continue
        with open(os.path.join(a, f), "rb") as x, open(os.path.join(b, f), "rb") as y:
            while True:
                p, q = x.read(1 << 20), y.read(1 << 20)
                assert p == q, f"{b}/{f} differs from {a}/{f}"
                if not p:
                    break


STATE = ["--to", "parquet"]
SUBSET = ["--to", "calvin", "--frames", "annotated",
          "--keys", "actions,rel_actions,robot_obs,scene_obs,rgb_static,rgb_gripper"]


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=20000)
    p.add_argument("--throttle-kib", type=int, default=600)
    p.add_argument("--latency-ms", type=int, default=50)
    p.add_argument("--no-aria2", action="store_true", help="leave out the aria2c row")
    p.add_argument("--write")
    p.add_argument("--smoke", action="store_true")
    a = p.parse_args()
    if not os.path.exists(TOOL):
        subprocess.run(["cargo", "build", "--release", "--quiet"], cwd=ROOT, check=True)
    if a.smoke:
        data = os.path.join(ROOT, "fixtures", "mini_D")
    else:
        data = f"/tmp/calvin-bench-{a.frames}"
        if not os.path.isdir(data):
            subprocess.run([sys.executable, os.path.join(HERE, "make_data.py"), data, "--frames", str(a.frames)],
                           check=True)
    aria2 = shutil.which("aria2c") if not a.no_aria2 else None
    if not a.no_aria2 and not aria2 and not a.smoke:
        raise SystemExit("bench: aria2c not on PATH (Debian's aria2), or --no-aria2")
    work = tempfile.mkdtemp(prefix="calvin-http-bench-")
    try:
        parent, name = os.path.dirname(os.path.abspath(data)), os.path.basename(data)
        zp = os.path.join(work, f"{name}.zip")
        subprocess.run(["zip", "-r", "-q", zp, name], cwd=parent, check=True)
        size = os.path.getsize(zp)
        o = lambda n: os.path.join(work, n)  # noqa: E731
        targets = (("state", STATE), ("subset", SUBSET))
        for t, args in targets:
            timed([TOOL, "convert", zp, *args, "--out", o(f"ref-{t}"), "-q"])
        subset_frames = sum(1 for f in files_of(o("ref-subset")) if f.endswith(".npz"))
        subset_bytes = subset_member_bytes(zp, o("ref-subset"))
        rows = {t: [] for t, _ in targets}

        def check(t, out):
            same_tree(o(f"ref-{t}"), out)
            shutil.rmtree(out)

        def convert_local(label, zip_path, t0_dl, fetched):
            for t, args in targets:
                out = o(f"{label}-{t}")
                rows[t].append((label, t0_dl + timed([TOOL, "convert", zip_path, *args, "--out", out, "-q"]), fetched))
                check(t, out)

        with Server(zp) as srv, Server(zp) as slow:
            for s in (srv, slow):
                if not a.smoke:
                    s.knobs.throttle = a.throttle_kib << 10
                    s.knobs.latency = a.latency_ms / 1000
            dl = o("curl.zip")
            curl_t0 = time.perf_counter()
            curl = subprocess.Popen(["curl", "-sf", "-o", dl, slow.url])
            for t, args, label, extra in (("state", STATE, "convert URL --state-prefix", ["--state-prefix"]),
                                          ("subset", SUBSET, "convert URL", [])):
                b0 = srv.stats.bytes
                out = o(f"url-{t}")
                took = timed([TOOL, "convert", srv.url, *args, "--out", out, "-q", "--cache", o(f"cache-{t}"), *extra])
                rows[t].append((label, took, srv.stats.bytes - b0))
                check(t, out)
                shutil.rmtree(o(f"cache-{t}"))
            if aria2:
                b0 = srv.stats.bytes
                took = timed([aria2, "-q", "-x16", "-s16", "--file-allocation=none", "-d", work, "-o", "aria.zip", srv.url])
                convert_local("aria2c -x16 -s16, then convert", o("aria.zip"), took, srv.stats.bytes - b0)
                os.remove(o("aria.zip"))
            if curl.wait() != 0:
                raise SystemExit(f"bench: curl {slow.url} failed ({curl.returncode})")
            took = time.perf_counter() - curl_t0
            convert_local("curl, then convert", dl, took, slow.stats.bytes)
            os.remove(dl)
        if a.smoke:
            print(f"bench/http_remote.py --smoke: {sum(map(len, rows.values()))} ways agree on 2 targets")
            return
        lines = [
            f"Measured {datetime.date.today()} on {platform.machine()}, {os.cpu_count()} cores, "
            f"{a.frames:,} frames (`zip -r` {size / 1e9:.2f} GB), local servers throttled to "
            f"{a.throttle_kib} KiB/s per connection with {a.latency_ms} ms before every answer, one cold run "
            "each (an empty `--cache`, a fresh download), by `bench/http_remote.py`. "
            "Default `--connections` (8). \"then convert\" adds the convert of the downloaded zip; "
            "curl's download ran alongside the others (its own server, its own connection).",
            "",
        ]
        for t, what in (("state", "the state tables (`convert --to parquet`)"),
                        ("subset", f"an annotated subset (`{' '.join(SUBSET)}`): {subset_frames:,} frames, "
                                   f"{subset_bytes / 1e9:.2f} GB of compressed members")):
            base = next(tm for label, tm, _ in rows[t] if label.startswith("curl"))
            lines += [f"Target: {what}.", "", "| way | s | fetched | share of the archive | sooner than curl |",
                      "|---|---:|---:|---:|---:|"]
            for label, tm, n in rows[t]:
                lines.append(f"| {label} | {tm:.1f} | {n / 1e6:.1f} MB | {100 * n / size:.1f} % | {base / tm:.1f}x |")
            lines.append("")
        text = "\n".join(lines).rstrip()
        print(text)
        if a.write:
            doc = open(a.write).read()
            if BEGIN in doc:
                pre, rest = doc.split(BEGIN, 1)
                doc = pre + BEGIN + "\n" + text + "\n" + END + rest.split(END, 1)[1]
            else:
                doc += f"\n## CALVIN from its server (issue 36)\n\n{BEGIN}\n{text}\n{END}\n"
            open(a.write, "w").write(doc)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def subset_member_bytes(zp, subset):
    """The compressed bytes, in the zip, of the frames the subset kept: what fetching them must cost."""
    import zipfile
    kept = {os.path.basename(f) for f in files_of(subset) if f.endswith(".npz")}
    with zipfile.ZipFile(zp) as z:
        return sum(i.compress_size for i in z.infolist() if os.path.basename(i.filename) in kept)


if __name__ == "__main__":
    main()
