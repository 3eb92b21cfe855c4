#!/usr/bin/env python3
"""`calvin-tool report`: runtime, peak RSS, bytes read and page size, side by side with `stats`.

    .venv/bin/python bench/report.py [--frames 20000 --frames 80000] [--runs 3] [--write docs/BENCHMARKS.md]

The data is bench/run.py's (bench/make_data.py: CALVIN-sized frames, about 245 KB each on disk with
the simulator sample's real renders; one training split of scene D). The baseline is `stats` over the
same split, which reads the same four state members of every frame and computes the exact statistics
of all 70 columns: the issue asks the report to cost about that. Times are the median of --runs after a
warm-up (page cache warm); "read" is the bytes the process read through read/pread (Linux rchar,
taken from a parent shell's /proc/PID/io, which adds reaped children's counts), against the npz
files' total size: it shows that only the state members are read, never the images.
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

BEGIN, END = "<!-- report:begin (written by bench/report.py) -->", "<!-- report:end -->"


def rchar(cmd):
    """Bytes `cmd` read (rchar), via a shell that reaps it: the shell's own reads are subtracted."""
    def shell(c):
        p = subprocess.run(["bash", "-c", '"$@" >/dev/null 2>&1; cat /proc/$$/io', "_", *c],
                           capture_output=True, text=True, check=True)
        return int(next(line for line in p.stdout.splitlines() if line.startswith("rchar:")).split()[1])
    return shell(cmd) - shell(["true"])


def npz_bytes(data):
    return sum(e.stat().st_size for d, _, _ in os.walk(data) for e in os.scandir(d)
               if e.name.endswith(".npz"))


def timed(cmd, runs):
    times, rss = [], []
    for i in range(runs + 1):
        t, r = bench.run_once(cmd)
        if i:  # the first run warms the page cache
            times.append(t)
            rss.append(r)
    return statistics.median(times), max(rss)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, action="append")
    p.add_argument("--episode-len", type=int, default=5000)
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--data-root", default="/tmp")
    p.add_argument("--write")
    a = p.parse_args()
    sizes = a.frames or [20000, 80000]
    tool = os.path.join(bench.ROOT, "target", "release", "calvin-tool")
    work = tempfile.mkdtemp(prefix="calvin-bench-report-")
    rows = []
    try:
        for n in sizes:
            data = os.path.join(a.data_root, f"calvin-bench-{n}")
            bench.ensure_data(data, n, a.episode_len)
            disk = npz_bytes(data)
            stats = [tool, "stats", data, "--out", f"{work}/s", "--force", "--quiet"]
            report = [tool, "report", data, "--out", f"{work}/r.html", "--force", "--quiet"]
            ts, ms = timed(stats, a.runs)
            tr, mr = timed(report, a.runs)
            rs, rr = rchar(stats), rchar(report)
            page = os.path.getsize(f"{work}/r.html")
            rows.append((n, disk, ts, ms, rs, tr, mr, rr, page))
            print(f"{n:7,d} frames: stats {ts:.3f} s {ms:.0f} MiB, report {tr:.3f} s {mr:.0f} MiB, "
                  f"page {page / 1024:.0f} KB, read {rr / 2**20:.1f} of {disk / 2**20:.0f} MiB", flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    lines = [f"bench/make_data.py data (one training split, scene D, real renders), median of {a.runs} after a "
             f"warm-up. Rerun: `.venv/bin/python bench/report.py --write docs/BENCHMARKS.md`.", "",
             "| frames | npz on disk | `stats` (baseline) | `report` | frames/s | report / stats | peak RSS: stats, report "
             "| bytes read: stats, report (of the npz) | page size |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for n, disk, ts, ms, rs, tr, mr, rr, page in rows:
        lines.append(f"| {n:,} | {disk / 2**30:.2f} GiB | {ts:.3f} s | {tr:.3f} s | {n / tr:,.0f} | {tr / ts:.2f}x | "
                     f"{ms:.0f} MiB, {mr:.0f} MiB | {rs / 2**20:.1f} MiB, {rr / 2**20:.1f} MiB ({rr / disk:.2%}) | "
                     f"{page / 1024:,.0f} KB |")
    bench.publish(lines, a.write, BEGIN, END)


if __name__ == "__main__":
    main()
