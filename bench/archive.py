#!/usr/bin/env python3
"""Archive benchmark (issue 24): calvin-tool reading CALVIN's zip as downloaded, against reading the
extracted folder, against `unzip -p` (the inflate floor), and the user's whole path ("unzip, then
convert" against "convert the zip"), on the same data in the same run.

    .venv/bin/python bench/archive.py [--frames 6000] [--runs 3] [--write docs/BENCHMARKS.md]
    .venv/bin/python bench/archive.py --smoke    # fixtures/mini_D: every command runs and agrees; nothing timed

Data: bench/make_data.py (CALVIN-sized npz with real renders of the simulator sample, ~245 KB a
frame) under /tmp/calvin-bench-<frames>, zipped by Debian's Info-ZIP as a release is made
(`zip -r`, deflated) and stored (`zip -0 -r`). Each command is one whole process, median of --runs
after a warm-up (page cache warm: the times are CPU, not disk), peak RSS from GNU time.
"""
import argparse
import datetime
import hashlib
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
from run import run_once  # noqa: E402  (GNU time: seconds and peak RSS of one process)

BEGIN, END = "<!-- archive:begin (written by bench/archive.py) -->", "<!-- archive:end -->"
TOOL = os.path.join(ROOT, "target", "release", "calvin-tool")


def sh(cmd):
    return ["bash", "-c", "set -o pipefail; " + cmd]


def timed(cmd, runs):
    run_once(cmd)
    got = [run_once(cmd) for _ in range(runs)]
    return statistics.median(t for t, _ in got), max(r for _, r in got)


def same_tree(a, b):
    """Two convert outputs hold the same Parquet bytes."""
    fa = sorted(os.path.relpath(os.path.join(d, f), a) for d, _, fs in os.walk(a) for f in fs)
    fb = sorted(os.path.relpath(os.path.join(d, f), b) for d, _, fs in os.walk(b) for f in fs)
    assert fa == fb, (fa, fb)
    for f in fa:
        if f.endswith(".parquet"):
            with open(os.path.join(a, f), "rb") as x, open(os.path.join(b, f), "rb") as y:
                assert x.read() == y.read(), f


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=6000)
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--write")
    p.add_argument("--smoke", action="store_true")
    a = p.parse_args()
    if not os.path.exists(TOOL):
        subprocess.run(["cargo", "build", "--release", "--quiet"], cwd=ROOT, check=True)
    if a.smoke:
        data, runs = os.path.join(ROOT, "fixtures", "mini_D"), 0
    else:
        data, runs = f"/tmp/calvin-bench-{a.frames}", a.runs
        if not os.path.isdir(data):
            subprocess.run([sys.executable, os.path.join(HERE, "make_data.py"), data, "--frames", str(a.frames)],
                           check=True)
    work = tempfile.mkdtemp(prefix="calvin-archive-bench-")
    try:
        parent, name = os.path.dirname(os.path.abspath(data)), os.path.basename(data)
        zd, zs = os.path.join(work, "deflated.zip"), os.path.join(work, "stored.zip")
        subprocess.run(["zip", "-r", "-q", zd, name], cwd=parent, check=True)
        subprocess.run(["zip", "-0", "-r", "-q", zs, name], cwd=parent, check=True)
        o = lambda n: os.path.join(work, n)  # noqa: E731
        cases = [
            # (section, label, command, output to compare with the folder's)
            ("state", "folder (extracted)", [TOOL, "convert", data, "--to", "parquet", "--out", o("p-dir"), "-q", "--force"], "p-dir"),
            ("state", "zip, deflated (`zip -r`)", [TOOL, "convert", zd, "--to", "parquet", "--out", o("p-zd"), "-q", "--force"], "p-zd"),
            ("state", "zip, stored (`zip -0 -r`)", [TOOL, "convert", zs, "--to", "parquet", "--out", o("p-zs"), "-q", "--force"], "p-zs"),
            ("full", "folder (extracted)", [TOOL, "convert", data, "--to", "mcap", "--out", o("m-dir"), "-q", "--force"], None),
            ("full", "zip, deflated (`zip -r`)", [TOOL, "convert", zd, "--to", "mcap", "--out", o("m-zd"), "-q", "--force"], None),
            ("full", "zip, stored (`zip -0 -r`)", [TOOL, "convert", zs, "--to", "mcap", "--out", o("m-zs"), "-q", "--force"], None),
            ("stream", "`unzip -p deflated.zip > /dev/null` (inflate floor)", sh(f"unzip -p {zd} > /dev/null"), None),
            ("stream", "`cat deflated.zip | calvin-tool convert - --to parquet`",
             sh(f"cat {zd} | {TOOL} convert - --to parquet --out {o('p-pipe')} -q --force"), "p-pipe"),
            ("stream", "`cat stored.zip | calvin-tool convert - --to parquet`",
             sh(f"cat {zs} | {TOOL} convert - --to parquet --out {o('p-pipe0')} -q --force"), "p-pipe0"),
            ("path", "unzip, then convert the folder",
             sh(f"rm -rf {o('x')} && unzip -q {zd} -d {o('x')} && {TOOL} convert {o('x')}/{name} --to parquet "
                f"--out {o('p-x')} -q --force"), "p-x"),
            ("path", "convert the zip", [TOOL, "convert", zd, "--to", "parquet", "--out", o("p-zd2"), "-q", "--force"], "p-zd2"),
            ("info", "`info` on the folder", [TOOL, "info", data], None),
            ("info", "`info` on the zip (central directory and side files only)", [TOOL, "info", zd], None),
        ]
        rows = []
        for sec, label, cmd, out in cases:
            if runs == 0:
                subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
                t, rss = 0.0, 0.0
            else:
                t, rss = timed(cmd, runs)
            rows.append((sec, label, t, rss))
            if out and out != "p-dir":
                same_tree(o("p-dir"), o(out))
            print(f"{sec:7} {label:70} {t:8.2f} s {rss:7.0f} MiB", file=sys.stderr)
        if a.smoke:
            print("bench/archive.py --smoke: every command ran; outputs from zip, stored zip, pipe and "
                  "unzip-then-convert equal the folder's", file=sys.stderr)
            return
        sizes = {k: os.path.getsize(v) for k, v in (("deflated", zd), ("stored", zs))}
        table = render(rows, a, sizes, data)
        print(table)
        if a.write:
            doc = open(a.write).read()
            if BEGIN in doc:
                pre, rest = doc.split(BEGIN, 1)
                post = rest.split(END, 1)[1]
                doc = pre + BEGIN + "\n" + table + END + post
            else:
                doc += "\n" + BEGIN + "\n" + table + END + "\n"
            open(a.write, "w").write(doc)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def render(rows, a, sizes, data):
    base = {}
    lines = [f"Measured {datetime.date.today()} on {platform.machine()}, {os.cpu_count()} cores, "
             f"{a.frames:,} frames (~245 KB each; `zip -r` {sizes['deflated'] / 1e9:.2f} GB, "
             f"`zip -0 -r` {sizes['stored'] / 1e9:.2f} GB), median of {a.runs} warm runs, by "
             "`bench/archive.py`.", ""]
    heads = {"state": "State only: `convert --to parquet` (the four state vectors of each frame)",
             "full": "Full: `convert --to mcap` (every camera, depth)",
             "stream": "From a pipe, against the inflate floor",
             "path": "The user's whole path (from the downloaded zip to Parquet)",
             "info": "`info`"}
    for sec in heads:
        lines += [f"**{heads[sec]}**", "", "| | s | frames/s | peak RSS | ratio |", "|---|---:|---:|---:|---:|"]
        for s, label, t, rss in rows:
            if s != sec:
                continue
            base.setdefault(sec, t)
            fps = f"{a.frames / t:,.0f}" if sec != "info" else ""
            cell = label.replace("|", "\\|")  # a shell pipe inside a Markdown table cell
            lines.append(f"| {cell} | {t:.2f} | {fps} | {rss:.0f} MiB | {t / base[sec]:.2f}x |")
        lines.append("")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
