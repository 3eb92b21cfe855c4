#!/usr/bin/env python3
"""RLDS benchmark (issue 37): `calvin-tool convert --to rlds` against a TFDS GeneratorBasedBuilder
written the way CALVIN's public RLDS builder is (bench/rlds_baseline/), on the same data in the same
run; steps (frames) per second and the output's size.

    $CALVIN_RLDS_VENV/bin/python bench/rlds.py [--frames 4000] [--runs 3] [--write docs/BENCHMARKS.md]
    $CALVIN_RLDS_VENV/bin/python bench/rlds.py --smoke    # fixtures/mini_D: both run and agree; nothing timed

Run with the RLDS tests' venv (tests/rlds/run.sh makes it: tensorflow-cpu, tensorflow-datasets).
Data: bench/make_data.py (CALVIN-sized npz with real renders of the simulator sample, a 64-frame
annotation every 128 frames) under /tmp/calvin-bench-<frames>, made with .venv's python. The
baseline is built as `tfds build` builds it, by `builder.download_and_prepare()` (tensorflow-datasets
4.9.10's `tfds build` command imports apache_beam at start-up, which would pull protobuf 6 into a
TensorFlow venv). Each command is one whole process, median of --runs after a warm-up; calvin-tool
fsyncs its output (its default), TFDS does not.
"""
import argparse
import datetime
import json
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

BEGIN, END = "<!-- rlds:begin (written by bench/rlds.py) -->", "<!-- rlds:end -->"
TOOL = os.environ.get("CALVIN_TOOL", os.path.join(ROOT, "target", "release", "calvin-tool"))
BASELINE = ("import sys; sys.path.insert(0, {base!r}); "
            "from calvin_baseline.calvin_baseline_dataset_builder import CalvinBaseline; "
            "CalvinBaseline(data_dir={out!r}).download_and_prepare()")


def timed(cmd, runs, env=None, before=None):
    got = []
    for k in range(runs + 1):  # the first is the warm-up
        if before:
            before()
        r = run_once(cmd, env=env)
        if k:
            got.append(r)
    return statistics.median(t for t, _ in got), max(r for _, r in got)


def size(d):
    return sum(os.path.getsize(os.path.join(p, f)) for p, _, fs in os.walk(d) for f in fs)


def episodes(builder_dir):
    """Every split's episodes as numpy values (TFDS reading the directory)."""
    import tensorflow_datasets as tfds
    b = tfds.builder_from_directory(builder_dir)
    return {s: list(tfds.as_numpy(b.as_dataset(split=s, shuffle_files=False))) for s in sorted(b.info.splits)}


def same_steps(a, b):
    """Two RLDS directories hold the same steps (the baseline's episode order is TFDS's, by key hash)."""
    import numpy as np
    ea, eb = episodes(a), episodes(b)
    assert sorted(ea) == sorted(eb), (sorted(ea), sorted(eb))
    for s in ea:
        key = lambda e: int(e["episode_metadata"]["annotation"])  # noqa: E731
        xa, xb = sorted(ea[s], key=key), sorted(eb[s], key=key)
        assert [key(e) for e in xa] == [key(e) for e in xb]
        for e, f in zip(xa, xb):
            assert len(e["steps"]) == len(f["steps"])
            for u, v in zip(e["steps"], f["steps"]):
                for k in ("action", "abs_action", "language_instruction", "language_embedding", "reward",
                          "is_first", "is_last", "is_terminal"):
                    assert np.array_equal(u[k], v[k]), k
                for k in ("rgb_static", "rgb_gripper", "state", "scene_obs"):
                    assert np.array_equal(u["observation"][k], v["observation"][k]), k
    return sum(len(e["steps"]) for s in ea for e in ea[s])


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=4000)
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--write")
    p.add_argument("--smoke", action="store_true")
    a = p.parse_args()
    if not os.path.exists(TOOL):
        subprocess.run(["cargo", "build", "--release", "--quiet"], cwd=ROOT, check=True)
    splits = ["training", "validation"]
    if a.smoke:
        # mini_D's validation split: a few seconds for the baseline
        data, runs, splits = os.path.join(ROOT, "fixtures", "mini_D"), 0, ["validation"]
    else:
        data, runs = f"/tmp/calvin-bench-{a.frames}", a.runs
        if not os.path.isdir(data):
            subprocess.run([os.path.join(ROOT, ".venv", "bin", "python"), os.path.join(HERE, "make_data.py"), data,
                            "--frames", str(a.frames)], check=True)
    work = tempfile.mkdtemp(prefix="calvin-rlds-bench-")
    try:
        ours, theirs = os.path.join(work, "ours"), os.path.join(work, "tfds")
        sel = ["--splits", ",".join(splits)] if a.smoke else []
        ours_cmd = [TOOL, "convert", data, "--to", "rlds", "--out", ours, "-q", "--force"] + sel
        bal = os.path.join(work, "ours-balanced")
        bal_cmd = [TOOL, "convert", data, "--to", "rlds", "--rlds-png", "balanced", "--out", bal, "-q", "--force"] + sel
        base_cmd = [sys.executable, "-c", BASELINE.format(base=os.path.join(HERE, "rlds_baseline"), out=theirs)]
        env = dict(os.environ, CALVIN_RLDS_BENCH_DATA=data, CALVIN_RLDS_BENCH_SPLITS=",".join(splits),
                   TF_CPP_MIN_LOG_LEVEL="2")
        clear = lambda: shutil.rmtree(theirs, ignore_errors=True)  # noqa: E731  (TFDS skips a built dataset)
        if runs == 0:
            # (the smoke run leaves `balanced` out: tests/rlds checks every PNG level's pixels)
            subprocess.run(ours_cmd, check=True)
            clear()
            subprocess.run(base_cmd, check=True, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            rows = [("ours", 0.0, 0.0), ("tfds", 0.0, 0.0)]
        else:
            rows = [("ours",) + timed(ours_cmd, runs), ("balanced",) + timed(bal_cmd, runs),
                    ("tfds",) + timed(base_cmd, runs, env=env, before=clear)]
        ours_dir = os.path.join(ours, "rlds", "calvin", "1.0.0")
        bal_dir = os.path.join(bal, "rlds", "calvin", "1.0.0")
        theirs_dir = os.path.join(theirs, "calvin_baseline", "1.0.0")
        steps = same_steps(ours_dir, theirs_dir)
        sizes = {"ours": size(ours_dir), "tfds": size(theirs_dir)}
        if runs:
            assert same_steps(bal_dir, theirs_dir) == steps
            sizes["balanced"] = size(bal_dir)
        for label, t, rss in rows:
            print(f"{label:6} {t:8.2f} s {rss:7.0f} MiB {sizes[label] / 1e6:8.1f} MB", file=sys.stderr)
        if a.smoke:
            print(f"bench/rlds.py --smoke: both ran; the same {steps} steps (images, state, actions, language, "
                  "flags) in both", file=sys.stderr)
            return
        stats = json.load(open(os.path.join(ours_dir, "dataset_info.json")))
        table = render(rows, a, sizes, steps, data, stats)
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


def render(rows, a, sizes, steps, data, info):
    src = size(data)
    eps = sum(len(s["shardLengths"]) and sum(map(int, s["shardLengths"])) for s in info["splits"])
    lines = [f"Measured {datetime.date.today()} on {platform.machine()}, {os.cpu_count()} cores, "
             f"{a.frames:,} frames (~245 KB each, {src / 1e9:.2f} GB of npz), {eps} annotation episodes, "
             f"{steps:,} steps, median of {a.runs} warm runs, by `bench/rlds.py`.", "",
             "| | s | steps/s | peak RSS | output | speed-up |", "|---|---:|---:|---:|---:|---:|"]
    t_base = dict((r[0], r[1]) for r in rows)["tfds"]
    names = {"ours": "`calvin-tool convert --to rlds` (`--rlds-png fast`, the default)",
             "balanced": "`calvin-tool convert --to rlds --rlds-png balanced`",
             "tfds": "TFDS `GeneratorBasedBuilder` (bench/rlds_baseline, as CALVIN's public builder)"}
    for label, t, rss in rows:
        lines.append(f"| {names[label]} | {t:.2f} | {steps / t:,.0f} | {rss:.0f} MiB | "
                     f"{sizes[label] / 1e6:,.0f} MB | {t_base / t:.1f}x |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
