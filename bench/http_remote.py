#!/usr/bin/env python3
"""HTTP benchmark (issue 36): the state tables straight from a zip's URL against "download with
curl, then convert", on a local server throttled as CALVIN's users see theirs.

    .venv/bin/python bench/http_remote.py [--frames 300] [--throttle-kib 600] [--latency-ms 50] [--write docs/BENCHMARKS.md]
    .venv/bin/python bench/http_remote.py --smoke    # fixtures/mini_D, no throttle: every way agrees; nothing timed

Data: bench/make_data.py (CALVIN-sized npz, ~245 KB a frame) under /tmp/calvin-bench-<frames>,
zipped by Info-ZIP as a release is (`zip -r`, deflated). The server is tests/python/range_server.py
on 127.0.0.1: `--throttle-kib` per connection, `--latency-ms` before every answer. Each way is
one cold run (an empty cache, a fresh download): the times are the network's, which a second run
would not pay. Every output is checked equal (Parquet bytes) to the local zip's.

Named http_remote.py, not http.py: a script in bench/ has bench/ first on sys.path, and a
bench/http.py would shadow the standard library's `http` package (bench/loader.py broke on it).
"""
import argparse
import datetime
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
TOOL = os.path.join(ROOT, "target", "release", "calvin-tool")


def timed(cmd):
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        raise SystemExit(f"bench: {' '.join(cmd)} failed ({p.returncode}):\n{p.stderr[-2000:]}")
    return time.perf_counter() - t0


def same_parquet(a, b):
    fa = sorted(os.path.relpath(os.path.join(d, f), a) for d, _, fs in os.walk(a) for f in fs if f.endswith(".parquet"))
    fb = sorted(os.path.relpath(os.path.join(d, f), b) for d, _, fs in os.walk(b) for f in fs if f.endswith(".parquet"))
    assert fa == fb and fa, (fa, fb)
    for f in fa:
        with open(os.path.join(a, f), "rb") as x, open(os.path.join(b, f), "rb") as y:
            assert x.read() == y.read(), f


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=300)
    p.add_argument("--throttle-kib", type=int, default=600)
    p.add_argument("--latency-ms", type=int, default=50)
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
    work = tempfile.mkdtemp(prefix="calvin-http-bench-")
    try:
        parent, name = os.path.dirname(os.path.abspath(data)), os.path.basename(data)
        zp = os.path.join(work, f"{name}.zip")
        subprocess.run(["zip", "-r", "-q", zp, name], cwd=parent, check=True)
        size = os.path.getsize(zp)
        o = lambda n: os.path.join(work, n)  # noqa: E731
        timed([TOOL, "convert", zp, "--to", "parquet", "--out", o("ref"), "-q"])
        rows = []
        with Server(zp) as srv:
            if not a.smoke:
                srv.knobs.throttle = a.throttle_kib << 10
                srv.knobs.latency = a.latency_ms / 1000
            for label, extra in (("convert URL --state-prefix", ["--state-prefix"]), ("convert URL", [])):
                b0 = srv.stats.bytes
                t = timed([TOOL, "convert", srv.url, "--to", "parquet", "--out", o(label), "-q",
                           "--cache", o(f"cache-{len(rows)}"), *extra])
                rows.append((label, t, srv.stats.bytes - b0))
                same_parquet(o("ref"), o(label))
            b0 = srv.stats.bytes
            dl = os.path.join(work, "dl.zip")
            t = timed(["curl", "-sf", "-o", dl, srv.url])
            t += timed([TOOL, "convert", dl, "--to", "parquet", "--out", o("curl"), "-q"])
            rows.append(("curl, then convert the zip", t, srv.stats.bytes - b0))
            same_parquet(o("ref"), o("curl"))
            if shutil.which("aria2c"):
                b0 = srv.stats.bytes
                t = timed(["aria2c", "-q", "-x16", "-s16", "-d", work, "-o", "aria.zip", srv.url])
                t += timed([TOOL, "convert", os.path.join(work, "aria.zip"), "--to", "parquet", "--out", o("aria"), "-q"])
                rows.append(("aria2c -x16, then convert the zip", t, srv.stats.bytes - b0))
                same_parquet(o("ref"), o("aria"))
        if a.smoke:
            print(f"bench/http_remote.py --smoke: {len(rows)} ways agree")
            return
        base = rows[2][1]
        lines = [
            f"Measured {datetime.date.today()} on {platform.machine()}, {os.cpu_count()} cores, "
            f"{a.frames:,} frames (`zip -r` {size / 1e6:.0f} MB), local server throttled to "
            f"{a.throttle_kib} KiB/s per connection with {a.latency_ms} ms before every answer, one cold run "
            "each, by `bench/http_remote.py`. Target: the state tables (`convert --to parquet`).",
            "",
            "| | s | fetched | share of the archive | sooner than curl |",
            "|---|---:|---:|---:|---:|",
        ]
        for label, t, n in rows:
            lines.append(f"| {label} | {t:.1f} | {n / 1e6:.1f} MB | {100 * n / size:.1f} % | {base / t:.1f}x |")
        text = "\n".join(lines)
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


if __name__ == "__main__":
    main()
