#!/usr/bin/env python3
"""`convert --to lerobot`: state-only throughput against `convert --to parquet` on the same frames, and
the cost per frame of video encoding against the npz inflate.

    .venv/bin/python bench/lerobot.py [--frames 20000] [--video-frames 5000] [--runs 3] [--write docs/BENCHMARKS.md]

Data: bench/make_data.py (CALVIN-sized frames with the simulator sample's real renders, one training split
of scene D, recordings of 5,000 frames, 64-frame annotation windows). State only: median of --runs after
a warm-up (page cache warm); the baseline is `convert --to parquet`, which reads the same four state
members of every frame. The recordings layout writes every frame once, as Parquet does; the annotations
layout writes each annotation window's frames (the sum of window lengths). Videos: one run each (minutes
of encoding), ffmpeg from PATH; "encode" is the video run's time minus the state-only run's on the same
frames, against the lower bound for reading every member of every frame (bench/npz_floor.rs `all`).
"""
import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import run as bench  # noqa: E402

BEGIN, END = "<!-- lerobot:begin (written by bench/lerobot.py) -->", "<!-- lerobot:end -->"
CODECS = [
    ("AV1 `libsvtav1` crf 30 yuv420p g 2 (LeRobot's default)", []),
    ("H.264 `libx264` crf 23 yuv420p g 2", ["--video-codec", "libx264", "--video-crf", "23"]),
    ("lossless `libx264rgb` crf 0 rgb24 g 2", ["--video-codec", "libx264rgb", "--video-crf", "0",
                                              "--video-pix-fmt", "rgb24"]),
]


def timed(cmd, runs):
    times, rss = [], []
    for i in range(runs + 1):
        t, r = bench.run_once(cmd)
        if i:
            times.append(t)
            rss.append(r)
    return statistics.median(times), max(rss)


def written_frames(out):
    return json.load(open(os.path.join(out, "lerobot", "training", "meta", "info.json")))["total_frames"]


def du(path):
    return sum(e.stat().st_size for d, _, _ in os.walk(path) for e in os.scandir(d) if e.is_file())


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=20000)
    p.add_argument("--video-frames", type=int, default=5000)
    p.add_argument("--episode-len", type=int, default=5000)
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--data-root", default="/tmp")
    p.add_argument("--write")
    a = p.parse_args()
    if not shutil.which("ffmpeg"):
        raise SystemExit("bench/lerobot.py: ffmpeg not on PATH (apt-get install ffmpeg)")
    tool = os.path.join(bench.ROOT, "target", "release", "calvin-tool")
    floor = os.path.join(bench.ROOT, "target", "release", "examples", "npz_floor")
    if not os.access(floor, os.X_OK):
        subprocess.run(["cargo", "build", "--release", "--example", "npz_floor"], cwd=bench.ROOT, check=True)
    work = tempfile.mkdtemp(prefix="calvin-bench-lerobot-")
    lines = []
    try:
        data = os.path.join(a.data_root, f"calvin-bench-{a.frames}")
        bench.ensure_data(data, a.frames, a.episode_len)
        base = [tool, "convert", data, "--force", "--quiet"]
        tp, mp = timed(base + ["--out", f"{work}/p", "--to", "parquet"], a.runs)
        rows = [("`convert --to parquet` (baseline)", a.frames, tp, mp, None)]
        for layout in ("recordings", "annotations"):
            out = f"{work}/{layout}"
            t, m = timed(base + ["--out", out, "--to", "lerobot", "--images", "none",
                                 "--lerobot-episodes", layout], a.runs)
            rows.append((f"`--to lerobot --images none --lerobot-episodes {layout}`", written_frames(out), t, m,
                         t / tp))
        for r in rows:
            print(f"{r[0]}: {r[1]:,} frames {r[2]:.3f} s {r[3]:.0f} MiB", flush=True)
        lines += [f"State only, {a.frames:,} frames (bench/make_data.py, one training split, scene D), median of "
                  f"{a.runs} after a warm-up. Rerun: `.venv/bin/python bench/lerobot.py --write docs/BENCHMARKS.md`.",
                  "", "| command | frames written | time | frames/s | peak RSS | time / parquet's |",
                  "|---|---:|---:|---:|---:|---:|"]
        for name, n, t, m, ratio in rows:
            lines.append(f"| {name} | {n:,} | {t:.3f} s | {n / t:,.0f} | {m:.0f} MiB | "
                         f"{'1.00x' if ratio is None else f'{ratio:.2f}x'} |")

        vdata = os.path.join(a.data_root, f"calvin-bench-{a.video_frames}")
        bench.ensure_data(vdata, a.video_frames, a.episode_len)
        vn = a.video_frames
        vbase = [tool, "convert", vdata, "--force", "--quiet", "--to", "lerobot", "--lerobot-episodes", "recordings"]
        ts, _ = timed(vbase + ["--out", f"{work}/vs", "--images", "none"], a.runs)
        tf, _ = timed([floor, os.path.join(vdata, "training"), "all"], 1)
        print(f"videos: state-only {ts:.2f} s, npz floor (all members) {tf:.2f} s", flush=True)
        lines += ["", f"With videos, {vn:,} frames, `--lerobot-episodes recordings`, two cameras (200x200 and 84x84), "
                  f"one run each; ffmpeg {ffmpeg_version()} (Debian), 2 cores. Encoding per frame = (video run - "
                  f"state-only run {ts:.2f} s) / frames; the npz inflate is the lower bound for reading every member "
                  f"of a frame (`npz_floor all`: {1000 * tf / vn:.2f} ms/frame).", "",
                  "| codec (`--video-*`) | time | frames/s | encoding per frame | encoding / npz inflate | video bytes "
                  "per frame | peak RSS |", "|---|---:|---:|---:|---:|---:|---:|"]
        for name, flags in CODECS:
            out = f"{work}/v"
            t, m = bench.run_once(vbase + ["--out", out, *flags])
            size = du(os.path.join(out, "lerobot", "training", "videos"))
            enc = (t - ts) / vn
            print(f"{name}: {t:.1f} s, {size / vn / 1024:.1f} KB/frame", flush=True)
            lines.append(f"| {name} | {t:.1f} s | {vn / t:,.0f} | {1000 * enc:.2f} ms | {enc / (tf / vn):.1f}x | "
                         f"{size / vn / 1024:.1f} KB | {m:.0f} MiB |")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    bench.publish(lines, a.write, BEGIN, END)


def ffmpeg_version():
    out = subprocess.run(["ffmpeg", "-version"], capture_output=True, text=True).stdout.split()
    return out[2] if len(out) > 2 else "?"


if __name__ == "__main__":
    main()
