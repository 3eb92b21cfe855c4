#!/usr/bin/env python3
"""`convert --to lerobot` with videos: frames/s with 1 and 2 segment encoders (`--jobs`), a sharded run
and its merge, and from them the wall time of task_ABCD_D as a 64-task Slurm array.

    .venv/bin/python bench/lerobot_shards.py [--frames 3000] [--write docs/BENCHMARKS.md]

Data: bench/make_data.py (CALVIN-sized frames with the simulator sample's real renders, recordings of
300 frames). LeRobot's default encoding (AV1 `libsvtav1` preset 12, crf 30), the recordings layout (every
frame encoded once), segments of 256 frames (one recording each, so that 4 shards have units to share),
one run each (minutes of encoding). The shards run one after another here; on a cluster they run side by
side, so a task's time is its share of the frames at the measured rate.
"""
import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import run as bench  # noqa: E402

BEGIN, END = "<!-- lerobot-shards:begin (written by bench/lerobot_shards.py) -->", "<!-- lerobot-shards:end -->"
# task_ABCD_D (../shared/reference/calvin-format.md): frames of its recordings, and its training
# annotations (64-frame windows) for the annotations layout.
ABCD_FRAMES = 2_307_122
ABCD_ANNOTATION_FRAMES = 22_966 * 64
# Its longest recording: a shard of the recordings layout holds whole recordings.
ABCD_LONGEST = 44_087
TASKS = 64


def videos_bytes(out):
    return sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(out) for f in fs if f.endswith(".mp4"))


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=3000)
    p.add_argument("--shards", type=int, default=4)
    p.add_argument("--data-root", default="/tmp")
    p.add_argument("--write")
    a = p.parse_args()
    if not shutil.which("ffmpeg"):
        raise SystemExit("bench/lerobot_shards.py: ffmpeg not on PATH (apt-get install ffmpeg)")
    tool = os.path.join(bench.ROOT, "target", "release", "calvin-tool")
    work = tempfile.mkdtemp(prefix="calvin-bench-lrshards-")
    n = a.frames
    try:
        data = os.path.join(a.data_root, f"calvin-bench-{n}-300")
        bench.ensure_data(data, n, 300)
        base = [tool, "convert", data, "--quiet", "--to", "lerobot", "--lerobot-episodes", "recordings",
                "--lerobot-segment-frames", "256"]
        rows = {}
        for jobs in ("1", "2"):
            out = f"{work}/j{jobs}"
            t, m = bench.run_once(base + ["--out", out, "--jobs", jobs])
            rows[jobs] = (t, m, videos_bytes(out))
            print(f"--jobs {jobs}: {t:.1f} s {n / t:.0f} frames/s {m:.0f} MiB", flush=True)
        shard_t = []
        for i in range(a.shards):
            t, _ = bench.run_once(base + ["--out", f"{work}/sh", "--num-shards", str(a.shards),
                                          "--shard-index", str(i), "--jobs", "2"])
            shard_t.append(t)
        tm, mm = bench.run_once([tool, "merge", f"{work}/sh", "--out", f"{work}/merged", "--quiet"])
        merged_bytes = videos_bytes(f"{work}/merged")
        same = json.load(open(f"{work}/merged/lerobot/training/meta/stats.json")) == \
            json.load(open(f"{work}/j2/lerobot/training/meta/stats.json"))
        print(f"shards {shard_t}, merge {tm:.2f} s, stats equal {same}", flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    t1, t2 = rows["1"][0], rows["2"][0]
    rate = n / t2
    per_byte = tm / max(merged_bytes, 1)
    kb = rows["2"][2] / n / 1024
    lines = [
        f"{n:,} frames (bench/make_data.py: the simulator sample's renders, recordings of 300 frames), "
        "`--lerobot-episodes recordings`, LeRobot's default AV1 (`libsvtav1` preset 12, crf 30), segments of "
        "256 frames (a recording each), 2 cores, one run each. Rerun: `.venv/bin/python "
        "bench/lerobot_shards.py --write docs/BENCHMARKS.md`.",
        "",
        "| run | time | frames/s | peak RSS | ratio |",
        "|---|---:|---:|---:|---:|",
        f"| `--jobs 1` (one segment at a time: one ffmpeg per camera) | {t1:.1f} s | {n / t1:,.0f} | "
        f"{rows['1'][1]:.0f} MiB | 1.00x |",
        f"| `--jobs 2` (two segments at once) | {t2:.1f} s | {n / t2:,.0f} | {rows['2'][1]:.0f} MiB | "
        f"{t2 / t1:.2f}x |",
        f"| {a.shards} shards (`--jobs 2`), run one after another (each: "
        f"{', '.join(f'{t:.1f} s' for t in shard_t)}) | {sum(shard_t):.1f} s | "
        f"{n / sum(shard_t):,.0f} | | {sum(shard_t) / t1:.2f}x |",
        f"| `merge` of the {a.shards} shards | {tm:.2f} s | {n / tm:,.0f} | {mm:.0f} MiB | |",
        "",
        f"The merged stats.json {'equals' if same else 'DIFFERS from'} the single run's. Videos: "
        f"{kb:.1f} KB a frame for both cameras; the merge joins them at {merged_bytes / tm / 2**20:.0f} MB/s "
        "(stream copy), plus the Parquet and statistics.",
        "",
        f"**task_ABCD_D as a {TASKS}-task array** (estimated from the rate above, {rate:,.0f} frames/s on 2 "
        "cores; encoders scale with cores, so a task with C cores runs at about C/2 times that):",
        "",
        "| layout | frames | per task | task, 2 cores | task, 8 cores | merge (one job) |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, frames in (("recordings", ABCD_FRAMES), ("annotations (default)", ABCD_ANNOTATION_FRAMES)):
        # whole recordings per shard: the longest one bounds a task; segments of 1,024 frames balance
        per = max(frames / TASKS, ABCD_LONGEST) if name == "recordings" else frames / TASKS
        merge = per_byte * frames * kb * 1024
        lines.append(f"| {name} | {frames:,} | {per:,.0f} | {per / rate / 60:.0f} min | "
                     f"{per / (rate * 4) / 60:.0f} min | {merge / 60:.1f} min |")
    single = ABCD_FRAMES / rate / 3600
    lines += ["", f"One 2-core run of the recordings layout: {single:.1f} h. A shard of the recordings layout holds "
              f"whole recordings, so its {TASKS}-task array is bounded by the longest ({ABCD_LONGEST:,} frames); the "
              "annotations layout's segments of 1,024 frames share evenly. The array's wall time is one task's plus "
              "the merge, when the cluster runs the tasks side by side."]
    bench.publish(lines, a.write, BEGIN, END)


if __name__ == "__main__":
    main()
