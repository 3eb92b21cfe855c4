#!/usr/bin/env python3
"""MCAP chunk compression: write time, file size and read-back time per `--mcap-compression` choice.

    .venv/bin/python bench/compression.py [--frames 5000] [--runs 3] [--baseline OLD_BINARY]
                                          [--write docs/BENCHMARKS.md]

The same data as bench/run.py (bench/make_data.py: CALVIN-sized frames with the simulator sample's
real renders), `convert --to mcap` with the default cameras (state + 2 RGB + 2 depth). Write: median of
--runs after a warm-up; read back: `convert OUT/mcap --to parquet --images none` (our MCAP source
inflating every chunk). `--baseline` times another calvin-tool binary's default the same way (issue
13 measured the 3D scene's cost against the previous commit's build).
"""
import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import run as bench  # noqa: E402

BEGIN, END = "<!-- compression:begin (written by bench/compression.py) -->", "<!-- compression:end -->"
CHOICES = [
    ("zstd, default: level 1 with an 8 MiB window and a 2^17 hash table", []),
    ("zstd, level 3 (the default before 2026-12-24)", ["--mcap-zstd-level", "3"]),
    ("zstd, level 1", ["--mcap-zstd-level", "1"]),
    ("zstd, level 9", ["--mcap-zstd-level", "9"]),
    ("lz4", ["--mcap-compression", "lz4"]),
    ("none", ["--mcap-compression", "none"]),
]


def size(path):
    return sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(path) for f in fs
               if f.endswith(".mcap"))


def timed(cmd, runs, clean):
    times = []
    for i in range(runs + 1):
        shutil.rmtree(clean, ignore_errors=True)
        t, _ = bench.run_once(cmd)
        if i:  # the first run warms the page cache
            times.append(t)
    return statistics.median(times)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=5000)
    p.add_argument("--episode-len", type=int, default=5000)
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--data-root", default="/tmp")
    p.add_argument("--baseline", help="another calvin-tool binary whose default MCAP to time too")
    p.add_argument("--baseline-label", default="previous build", help="its row's name in the table")
    p.add_argument("--write")
    a = p.parse_args()
    tool = os.path.join(bench.ROOT, "target", "release", "calvin-tool")
    data = os.path.join(a.data_root, f"calvin-bench-{a.frames}")
    bench.ensure_data(data, a.frames, a.episode_len)
    work = tempfile.mkdtemp(prefix="calvin-bench-comp-")
    rows = []
    try:
        binaries = [(label, tool, flags) for label, flags in CHOICES]
        if a.baseline:
            binaries.insert(1, (a.baseline_label, a.baseline, []))
        for label, exe, flags in binaries:
            out = f"{work}/o"
            w = timed([exe, "convert", data, "--to", "mcap", "--quiet", "--force", "--out", out, *flags], a.runs, out)
            shutil.rmtree(out, ignore_errors=True)
            bench.run_once([exe, "convert", data, "--to", "mcap", "--quiet", "--force", "--out", out, *flags])
            n = size(out)
            r = timed([tool, "convert", f"{out}/mcap", "--to", "parquet", "--quiet", "--out", f"{work}/back"],
                      a.runs, f"{work}/back")
            rows.append((label, w, n, r))
            print(f"{label:45s} write {w:7.3f} s  {n / 2**20:8.1f} MiB  read {r:6.3f} s", flush=True)
            shutil.rmtree(out, ignore_errors=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    base = rows[0]
    lines = [f"{a.frames:,} frames (bench/make_data.py, real renders), `convert --to mcap` (cameras), median of "
             f"{a.runs} after a warm-up; read = `convert OUT/mcap --to parquet`. Rerun: "
             f"`.venv/bin/python bench/compression.py --write docs/BENCHMARKS.md`.", "",
             "| MCAP chunks | write | frames/s | size | bytes/frame | read back | vs default: write, size |",
             "|:---|---:|---:|---:|---:|---:|---:|"]
    for label, w, n, r in rows:
        lines.append(f"| {label} | {w:.3f} s | {a.frames / w:,.0f} | {n / 2**20:,.1f} MiB | {n / a.frames:,.0f} | "
                     f"{r:.3f} s | {w / base[1]:.2f}x, {n / base[2]:.2f}x |")
    bench.publish(lines, a.write, BEGIN, END)


if __name__ == "__main__":
    main()
