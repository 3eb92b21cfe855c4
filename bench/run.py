#!/usr/bin/env python3
"""Benchmark runner: calvin-tool against its Python baselines and the npz lower bound, on the same data in
the same run. Each command is timed as a whole process (fork to exit), median of --runs runs after one
warm-up run (which also warms the page cache), with its peak RSS from GNU time.

    .venv/bin/python bench/run.py [--frames 20000] [--scale-frames 80000] [--runs 5]
                                  [--write docs/BENCHMARKS.md]
    .venv/bin/python bench/run.py --smoke      # tiny: checks every command runs and agrees, times nothing

Data is made by bench/make_data.py under --data-root (default /tmp/calvin-bench-<frames>) if absent.
Disk: the default run writes about 5 GB (20,000 frames of npz with real renders, kept for the next
run, and every command's output in a temporary folder, removed at the end); it scales with --frames.
Binaries: target/release (built here, or by `cargo test --release` for --smoke).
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
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
BEGIN, END = "<!-- bench:begin (written by bench/run.py) -->", "<!-- bench:end -->"
CMP_BEGIN, CMP_END = "<!-- compare:begin (written by bench/run.py --compare) -->", "<!-- compare:end -->"


GNU_TIME = "/usr/bin/time"


def run_once(cmd, env=None):
    """(seconds, peak RSS in MiB) of one whole process; raises with its stderr if it fails.

    The peak RSS comes from GNU time (Debian's `time`), which forks the command itself: a child forked
    from this Python process would report Python's own RSS as its floor (Linux carries the pre-exec
    high-water mark into ru_maxrss). Without GNU time it is reported as 0. Its fork+wait adds ~1 ms."""
    use_time = os.access(GNU_TIME, os.X_OK)
    with tempfile.TemporaryFile() as err, tempfile.NamedTemporaryFile("r") as rss:
        full = [GNU_TIME, "-f", "%M", "-o", rss.name] + cmd if use_time else cmd
        t0 = time.perf_counter()
        p = subprocess.run(full, stdout=subprocess.DEVNULL, stderr=err, env=env)
        dt = time.perf_counter() - t0
        if p.returncode != 0:
            err.seek(0)
            raise SystemExit(f"bench: {' '.join(cmd)} failed ({p.returncode}):\n{err.read().decode()[-2000:]}")
        kb = int(rss.read().split()[-1]) if use_time else 0
    return dt, kb / 1024


class Bench:
    def __init__(self, a, data, work):
        self.a, self.data, self.work = a, data, work
        self.rows = []  # (section, label, frames, seconds, rss, ratio_to, note)
        prof = "release"  # `cargo test --release` (tests/run.sh) builds both
        self.tool = os.path.join(ROOT, "target", prof, "calvin-tool")
        self.floor = os.path.join(ROOT, "target", prof, "examples", "npz_floor")
        self.py = sys.executable

    def time(self, label, cmd, clean=(), runs=None, warmup=True):
        runs = 1 if self.a.smoke else (runs or self.a.runs)
        times, rss = [], 0.0
        for k in range(runs + (1 if warmup and not self.a.smoke else 0)):
            for c in clean:
                shutil.rmtree(c, ignore_errors=True) if os.path.isdir(c) else (os.path.exists(c) and os.remove(c))
            dt, r = run_once(cmd)
            if k > 0 or not warmup or self.a.smoke:
                times.append(dt)
            rss = max(rss, r)
        med = statistics.median(times)
        print(f"  {label:<58} {med:8.3f} s  (runs {', '.join(f'{t:.3f}' for t in times)})  {rss:7.1f} MiB", flush=True)
        return med, rss

    def side_by_side(self, entries):
        """Time a section's commands round by round, each once a round, so that every ratio in
        the section compares runs made minutes apart under the same machine state, not blocks of
        runs made one command after another: this shared machine's speed drifts by up to ~30 %
        within an hour, and a block-by-block ratio took the drift in (the state-only ratio to
        its bound read 1.08x and 1.85x with the same code). Round 0 is the warm-up of every
        entry that has one; an entry without one (a slow Python baseline) runs from round 1.

        entries: (label, row label, cmd, {clean, runs, warmup, drop}); returns [(row label, (median
        seconds, peak RSS MiB))] in entry order."""
        plan = []
        for label, row, cmd, kw in entries:
            runs = 1 if self.a.smoke else (kw.get("runs") or self.a.runs)
            warm = kw.get("warmup", True) and not self.a.smoke
            plan.append((label, row, cmd, kw.get("clean", ()), range(0 if warm else 1, runs + 1), [],
                         kw.get("drop", False) and not self.a.smoke))
        for k in range(max(p[4].stop for p in plan)):
            for label, row, cmd, clean, rounds, times, drop in plan:
                if k not in rounds:
                    continue
                for c in clean:
                    shutil.rmtree(c, ignore_errors=True) if os.path.isdir(c) else (os.path.exists(c) and os.remove(c))
                dt, r = run_once(cmd)
                times.append((k, dt, r))
                # An output nothing reads later is dropped at once, and its pages with it: three
                # 2.9 GB MCAP outputs kept to the next round beside the 4.7 GB folder and its
                # 4.6 GB zip pushed part of the zip out of the page cache (3.6 of its 4.6 GB
                # were left after 2026-12-25's run 9), and the zip's runs read the rest from disk.
                if drop:
                    for c in clean:
                        shutil.rmtree(c, ignore_errors=True) if os.path.isdir(c) else (os.path.exists(c) and os.remove(c))
        out = []
        for label, row, _, _, _, times, _ in plan:
            kept = [dt for k, dt, _ in times if k > 0 or self.a.smoke]
            med, rss = statistics.median(kept), max(r for _, _, r in times)
            print(f"  {label:<58} {med:8.3f} s  (runs {', '.join(f'{t:.3f}' for t in kept)})  {rss:7.1f} MiB",
                  flush=True)
            out.append((row, (med, rss)))
        return out


def publish(lines, path, begin, end):
    """Print a result section; with a path (BENCHMARKS.md), put it between its markers `begin` and `end`."""
    text = "\n".join(lines)
    print(text)
    if not path:
        return
    path = path if os.path.isabs(path) else os.path.join(ROOT, path)
    doc = open(path).read()
    if begin not in doc:
        raise SystemExit(f"bench: {path} has no {begin} marker")
    i, j = doc.index(begin), doc.index(end)
    open(path, "w").write(doc[:i + len(begin)] + "\n" + text + "\n" + doc[j:])
    print(f"wrote {path}")


def frames_of(data):
    import numpy as np
    eps = np.load(os.path.join(data, "training", "ep_start_end_ids.npy"))
    return int((eps[:, 1] - eps[:, 0] + 1).sum())


def ensure_data(path, frames, episode_len):
    if not os.path.isfile(os.path.join(path, "training", "ep_start_end_ids.npy")):
        subprocess.run([sys.executable, os.path.join(HERE, "make_data.py"), path, "--frames", str(frames),
                        "--episode-len", str(episode_len)], check=True)
    if frames_of(path) != frames:
        raise SystemExit(f"bench: {path} holds {frames_of(path)} frames, not {frames}; remove it or pick --data-root")


def machine():
    cpu = next((line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")), "?")
    mem = next((int(line.split()[1]) for line in open("/proc/meminfo") if line.startswith("MemTotal")), 0) / 2**20
    rustc = subprocess.run(["rustc", "-V"], capture_output=True, text=True).stdout.strip()
    import mcap
    import numpy
    import pyarrow
    return (f"{os.cpu_count()} cores ({cpu}), {mem:.0f} GiB RAM, Linux {platform.release()}; {rustc}; "
            f"Python {platform.python_version()}, numpy {numpy.__version__}, pyarrow {pyarrow.__version__}, "
            f"mcap {mcap.__version__}")


def check_outputs(b, frames):
    """Smoke: the outputs are real and agree (row counts, every MCAP channel and count)."""
    import pyarrow.parquet as pq
    from mcap.reader import make_reader
    t = pq.read_table(os.path.join(b.work, "pq", "parquet", "frames", "split=training"))
    assert t.num_rows == frames, (t.num_rows, frames)
    base = pq.read_table(os.path.join(b.work, "baseline.parquet"))
    assert base.num_rows == frames

    def counts(folder):
        out = {}
        for root, _, files in os.walk(folder):
            for f in files:
                if f.endswith(".mcap"):
                    with open(os.path.join(root, f), "rb") as fh:
                        s = make_reader(fh, validate_crcs=True).get_summary()
                        for cid, n in s.statistics.channel_message_counts.items():
                            topic = s.channels[cid].topic
                            out[topic] = out.get(topic, 0) + n
        return out

    ours, theirs = counts(os.path.join(b.work, "mcap_all")), counts(os.path.join(b.work, "base_mcap_all"))
    # The baseline writes the same channels (less our annotation topics, which this data has no use for).
    for topic, n in theirs.items():
        assert ours.get(topic) == n, (topic, ours.get(topic), n)
    assert ours["/tactile/rgb_1"] == frames and ours["/robot_obs"] == frames, ours
    st = json.load(open(os.path.join(b.work, "stats", "stats.json")))
    bs = json.load(open(os.path.join(b.work, "base_stats.json")))
    common = set(bs["columns"]) & set(st["columns"])
    assert len(common) >= 100, sorted(common)
    for name in common:
        v = bs["columns"][name]
        assert abs(st["columns"][name]["mean"] - v["mean"]) <= 1e-12 * max(1, abs(v["mean"])), name
        assert st["columns"][name]["q50"] == v["q50"], name
    print("  smoke: outputs read back and agree (Parquet rows, MCAP channels and counts, stats)")


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=20000)
    p.add_argument("--episode-len", type=int, default=5000)
    p.add_argument("--scale-frames", type=int, default=0, help="also measure peak RSS on this many frames")
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--baseline-runs", type=int, default=3, help="runs of the slow Python baselines")
    p.add_argument("--data-root", default="/tmp")
    p.add_argument("--write", help="put the tables into this markdown file, between the bench markers")
    p.add_argument("--smoke", action="store_true")
    p.add_argument("--compare", metavar="BIN", help="time only calvin-tool's commands, this binary against "
                   "target/release's, interleaved on the same data (a refactor's check)")
    a = p.parse_args()
    if a.smoke:
        a.frames, a.episode_len, a.scale_frames = 120, 60, 0
        sample = os.environ.get("CALVIN_SIM_SAMPLE") or os.path.join(ROOT, "..", "shared", "data", "calvin_sim_sample")
        if not os.path.isdir(sample):
            if os.environ.get("CALVIN_SIM_SAMPLE"):
                raise SystemExit(f"bench: CALVIN_SIM_SAMPLE={sample} is not a folder")
            print("bench smoke: skipped, no calvin_sim_sample beside the checkout (set CALVIN_SIM_SAMPLE)")
            return
    else:
        # ~250 KB a frame: the npz data set (~200 KB, kept for the next run) plus the outputs
        have_data = os.path.isdir(os.path.join(a.data_root, f"calvin-bench-{a.frames}"))
        need = a.frames * (50_000 if have_data else 250_000)
        free = shutil.disk_usage(a.data_root).free
        print(f"bench: writes about {need / 1e9:.1f} GB ({a.frames} frames) under {a.data_root} and "
              f"{tempfile.gettempdir()}; {free / 1e9:.1f} GB free", file=sys.stderr)
        if free < need:
            raise SystemExit(f"bench: {a.data_root} has {free / 1e9:.1f} GB free, the run needs about "
                             f"{need / 1e9:.1f} GB: pass --frames N (e.g. {a.frames * free // need // 1000 * 1000}) "
                             "or --data-root on a bigger disk")
        extra = [] if a.compare else ["--example", "npz_floor", "--features", "zip-bound"]
        subprocess.run(["cargo", "build", "--release", "--locked", "--quiet", "--bin", "calvin-tool", *extra],
                       cwd=ROOT, check=True)
    work = tempfile.mkdtemp(prefix="calvin-bench-out-")
    data = (tempfile.mkdtemp(prefix="calvin-bench-smoke-") if a.smoke
            else os.path.join(a.data_root, f"calvin-bench-{a.frames}"))
    try:
        ensure_data(data, a.frames, a.episode_len)
        b = Bench(a, data, work)
        if a.compare:
            return publish(compare(b, data, a), a.write, CMP_BEGIN, CMP_END)
        results = measure(b, data, a.frames)
        if a.smoke:
            check_outputs(b, a.frames)
            return
        scale = None
        if a.scale_frames:
            big = os.path.join(a.data_root, f"calvin-bench-{a.scale_frames}")
            ensure_data(big, a.scale_frames, a.episode_len)
            scale = measure_scale(b, big, a.scale_frames)
        text = report(results, scale, a)
        print(text)
        if a.write:
            path = os.path.join(ROOT, a.write) if not os.path.isabs(a.write) else a.write
            doc = open(path).read()
            i, j = doc.index(BEGIN), doc.index(END)
            with open(path, "w") as f:
                f.write(doc[:i + len(BEGIN)] + "\n" + text + "\n" + doc[j:])
            print(f"wrote {path}")
    finally:
        shutil.rmtree(work, ignore_errors=True)
        if a.smoke:
            shutil.rmtree(data, ignore_errors=True)


def compare(b, data, a):
    """calvin-tool's commands with two binaries, median of --runs each, the two interleaved run by
    run so that both see the same page cache and machine state."""
    w = b.work
    cmds = [
        ("convert --to parquet (state only)", ["convert", data, "--to", "parquet", "--force", "--quiet", "--out", f"{w}/pq"]),
        ("convert --to mcap --tactile (every member)", ["convert", data, "--to", "mcap", "--tactile", "--force",
                                                        "--quiet", "--out", f"{w}/mcap"]),
        ("windows (36 features, labeled + unlabeled)", ["windows", data, "--force", "--quiet", "--out", f"{w}/win"]),
        ("stats --calvin-yaml", ["stats", data, "--calvin-yaml", "--force", "--quiet", "--out", f"{w}/st"]),
    ]
    lines = [f"Measured {datetime.date.today()} on {machine()}; {a.frames} frames (bench/make_data.py), "
             f"median of {a.runs} runs each after a warm-up, before and after interleaved.", "",
             "| command | before | after | after / before |", "|---|---:|---:|---:|"]
    for label, cmd in cmds:
        times = {"before": [], "after": []}
        for k in range(a.runs + 1):
            for side, tool in (("before", a.compare), ("after", b.tool)):
                dt, _ = run_once([tool] + cmd)
                if k > 0:
                    times[side].append(dt)
        mb, ma = statistics.median(times["before"]), statistics.median(times["after"])
        print(f"  {label:<48} before {mb:.3f} s  after {ma:.3f} s  ({ma / mb:.3f})", flush=True)
        lines.append(f"| `{label}` | {mb:.3f} s | {ma:.3f} s | {ma / mb:.2f} |")
    return lines


def measure(b, data, n):
    w, tr = b.work, os.path.join(data, "training")
    conv = [b.tool, "convert", data, "--force", "--quiet"]
    r = {"frames": n}
    print(f"{n} frames in {data}")
    print("state only: frames table (side by side, round by round)")
    # A state-only run is ~0.3 s, where this machine's run-to-run spread is +-15 %: three times
    # the rounds (a second each) for a steadier median.
    quick = {"runs": 3 * b.a.runs}
    state = [
        ("calvin-tool convert --to parquet", "calvin-tool `convert --to parquet`",
         conv + ["--to", "parquet", "--out", f"{w}/pq"], quick),
        ("python baseline_parquet.py", "Python: `np.load` 4 vectors/frame + pyarrow",
         [b.py, f"{HERE}/baseline_parquet.py", tr, f"{w}/baseline.parquet"], {"runs": b.a.baseline_runs}),
        ("npz_floor state", "lower bound: open + inflate 4 vectors", [b.floor, tr, "state"], quick),
    ]
    # The generic-reader bound needs the floor built with `--features zip-bound` (full runs only:
    # the smoke run uses what `cargo test --release` built).
    if not b.a.smoke:
        state.append(("npz_floor state --zip-crate", "lower bound via the `zip` crate",
                      [b.floor, tr, "state", "--zip-crate"], quick))
    r["state"] = b.side_by_side(state)
    print("full: every member to MCAP (--tactile; side by side, round by round)")
    full = [
        ("calvin-tool convert --to mcap --tactile", "calvin-tool `convert --to mcap --tactile`",
         conv + ["--to", "mcap", "--tactile", "--out", f"{w}/mcap_all"], {"clean": [f"{w}/mcap_all"], "runs": 3, "drop": True}),
        ("python baseline_mcap.py --tactile", "Python: `np.load` every member + `mcap` writer",
         [b.py, f"{HERE}/baseline_mcap.py", tr, f"{w}/base_mcap_all", "--tactile"],
         {"clean": [f"{w}/base_mcap_all"], "runs": b.a.baseline_runs, "warmup": False, "drop": True}),
        ("npz_floor all", "lower bound: open + inflate all 10 members", [b.floor, tr, "all"], {"runs": 3}),
    ]
    if not b.a.smoke:
        full.append(("npz_floor all --zip-crate", "lower bound via the `zip` crate",
                     [b.floor, tr, "all", "--zip-crate"], {"runs": 3}))
        # CALVIN as it is released: the same folder in a `zip -r` (Info-ZIP's deflate over the
        # npz), kept beside the data for the next run.
        zp = release_zip(data)
        full.append(("calvin-tool convert ZIP --to mcap --tactile", "calvin-tool, from the release zip (`zip -r`)",
                     [b.tool, "convert", zp, "--force", "--quiet", "--to", "mcap", "--tactile", "--out", f"{w}/mcap_zip"],
                     {"clean": [f"{w}/mcap_zip"], "runs": 3, "drop": True}))
    r["full"] = b.side_by_side(full)
    shutil.rmtree(f"{w}/mcap_zip", ignore_errors=True)
    if not b.a.smoke:  # the smoke check reads them; here they only take disk (2 x 3 GB at 20k)
        shutil.rmtree(f"{w}/mcap_all", ignore_errors=True)
        shutil.rmtree(f"{w}/base_mcap_all", ignore_errors=True)
    print("cameras: default MCAP (state + 2 RGB + 2 depth; side by side, round by round)")
    r["cameras"] = b.side_by_side([
        ("calvin-tool convert --to mcap", "calvin-tool `convert --to mcap`",
         conv + ["--to", "mcap", "--out", f"{w}/mcap"], {"clean": [f"{w}/mcap"], "runs": 3, "drop": True}),
        ("python baseline_mcap.py", "Python: `np.load` 8 members + `mcap` writer",
         [b.py, f"{HERE}/baseline_mcap.py", tr, f"{w}/base_mcap"],
         {"clean": [f"{w}/base_mcap"], "runs": b.a.baseline_runs, "warmup": False, "drop": True}),
        ("npz_floor images", "lower bound: open + inflate 8 members", [b.floor, tr, "images"], {"runs": 3}),
    ])
    shutil.rmtree(f"{w}/base_mcap", ignore_errors=True)
    shutil.rmtree(f"{w}/mcap", ignore_errors=True)
    print("derived: on the Parquet output")
    pq = f"{w}/pq"
    # The smoke run's 60-frame recordings hold no 1024-frame window and no annotation: empty
    # tensors are an error unless asked for.
    win = ["--unlabeled-len", "32", "--stride", "32", "--allow-empty"] if b.a.smoke else []
    r["derived"] = [
        ("calvin-tool `stats`", b.time("calvin-tool stats", [b.tool, "stats", pq, "--out", f"{w}/stats", "--quiet", "--force"])),
        ("Python: pyarrow + numpy stats", b.time("python baseline_stats.py",
         [b.py, f"{HERE}/baseline_stats.py", f"{pq}/parquet/frames/split=training", f"{w}/base_stats.json"],
         runs=b.a.baseline_runs)),
        ("calvin-tool `windows` (labeled 64 + unlabeled 1024)", b.time("calvin-tool windows",
         [b.tool, "windows", pq, "--out", f"{w}/win", "--quiet", *win], clean=[f"{w}/win"])),
        ("calvin-tool `windows` from the npz", b.time("calvin-tool windows (npz)",
         [b.tool, "windows", data, "--out", f"{w}/win2", "--quiet", *win], clean=[f"{w}/win2"])),
    ]
    return r


def release_zip(data):
    """`zip -r` of the data folder, as CALVIN's downloads are made, made once beside it."""
    zp = data.rstrip("/") + ".zip"
    if not os.path.exists(zp):
        print(f"  zip -r {zp} (once)", flush=True)
        tmp = zp + ".partial.zip"
        if os.path.exists(tmp):
            os.remove(tmp)
        subprocess.run(["zip", "-r", "-q", tmp, os.path.basename(data)], cwd=os.path.dirname(data), check=True)
        os.replace(tmp, zp)
    return zp


def measure_scale(b, big, n):
    print(f"peak RSS at {n} frames (one run each, after a warm-up run)")
    w = b.work
    out = []
    for label, args, clean in [
        ("`convert --to parquet`", ["--to", "parquet", "--out", f"{w}/big_pq"], f"{w}/big_pq"),
        ("`convert --to mcap --tactile`", ["--to", "mcap", "--tactile", "--out", f"{w}/big_mcap"], f"{w}/big_mcap"),
    ]:
        t, rss = b.time(f"{n}: calvin-tool convert {args[1]}", [b.tool, "convert", big, "--force", "--quiet"] + args,
                        clean=[clean], runs=1)
        shutil.rmtree(clean, ignore_errors=True)
        out.append((label, n, t, rss))
    # Each after a warm-up, as at --frames: peak RSS follows how far the reading gets ahead of
    # the writers, so a cold read beside warm ones would measure the disk, not the growth in N.
    t, rss = b.time(f"{n}: npz_floor all", [b.floor, os.path.join(big, "training"), "all"], runs=1)
    out.append(("lower bound, all members", n, t, rss))
    return out


def report(r, scale, a):
    n = r["frames"]
    fps = lambda t: f"{n / t:,.0f}"  # noqa: E731
    lines = [f"Measured {datetime.date.today().isoformat()} by `.venv/bin/python bench/run.py --frames {a.frames}"
             f"{f' --scale-frames {a.scale_frames}' if a.scale_frames else ''} --runs {a.runs}"
             f" --write docs/BENCHMARKS.md` on: {machine()}.", "",
             f"{n:,} frames; times are the median of {a.runs} runs (state only: {3 * a.runs}; Python baselines: "
             f"{a.baseline_runs}; MCAP and "
             "lower bounds of full and cameras: 3) after a warm-up run, warm page cache. A section's commands run "
             "side by side: round by round, each once a round, so its ratios compare runs made under the same "
             "machine state. Ratios: the baseline's time "
             "over calvin-tool's (higher is better for us), and calvin-tool's time over the lower bound's "
             "(1.0 is the floor).", ""]
    for key, title in (("state", "State only (Parquet)"), ("full", "Full: every member to MCAP"),
                       ("cameras", "Cameras: the default MCAP")):
        rows = r[key]
        ours = rows[0][1][0]
        lines += [f"### {title}", "", "| command | time | frames/s | peak RSS | ratio |", "|:---|---:|---:|---:|---:|"]
        for label, (t, rss) in rows:
            if label.startswith("calvin-tool, from"):
                ratio = f"zip / folder = **{t / ours:.2f}x**"
            elif label.startswith("calvin-tool"):
                ratio = "1.00"
            elif label.startswith("Python"):
                ratio = f"baseline / calvin-tool = **{t / ours:.1f}x**"
            else:
                ratio = f"calvin-tool / bound = **{ours / t:.2f}x**"
            lines.append(f"| {label} | {t:.3f} s | {fps(t)} | {rss:.0f} MiB | {ratio} |")
        lines.append("")
    rows = r["derived"]
    lines += ["### Derived outputs (from the Parquet output)", "", "| command | time | frames/s | peak RSS | ratio |",
              "|:---|---:|---:|---:|---:|"]
    st = rows[0][1][0]
    for label, (t, rss) in rows:
        ratio = f"baseline / calvin-tool = **{t / st:.1f}x**" if label.startswith("Python") else ""
        lines.append(f"| {label} | {t:.3f} s | {fps(t)} | {rss:.0f} MiB | {ratio} |")
    lines.append("")
    st, fu = r["state"], r["full"]
    row = {label: t for label, (t, _) in st + fu}
    zip_t = row.get("calvin-tool, from the release zip (`zip -r`)")
    checks = [
        ("state-only convert vs its Python baseline", st[1][1][0] / st[0][1][0], ">=", 40),
        ("state-only convert vs its lower bound", st[0][1][0] / st[2][1][0], "<=", 1.3),
        ("full convert vs its Python baseline", fu[1][1][0] / fu[0][1][0], ">=", 5),
        ("full convert vs its lower bound", fu[0][1][0] / fu[2][1][0], "<=", 2),
    ]
    if zip_t:
        checks.append(("full convert from the release zip vs the folder", zip_t / fu[0][1][0], "<=", 1.25))
    lines += ["### Against the targets (issue 38)", "", "| target | measured | |", "|:---|---:|:---|"]
    for label, v, op, t in checks:
        ok = v >= t if op == ">=" else v <= t
        lines.append(f"| {label} {op} {t}x | {v:.2f}x | {'met' if ok else '**missed**'} |")
    lines.append("")
    if scale:
        small = {r["state"][0][0]: r["state"][0][1], r["full"][0][0]: r["full"][0][1]}
        lines += [f"### Peak RSS as the data grows ({n:,} vs {scale[0][1]:,} frames)", "",
                  f"| command | RSS at {n:,} | RSS at {scale[0][1]:,} | larger / smaller (flat: <= 1.3) "
                  f"| time at {scale[0][1]:,} | frames/s |",
                  "|:---|---:|---:|---:|---:|---:|"]
        small_rss = [small.get(f"calvin-tool {lbl}", (0, 0))[1] for lbl, *_ in scale[:2]] + [r["full"][2][1][1]]
        for (label, m, t, rss), srss in zip(scale, small_rss):
            k = max(rss, srss) / max(min(rss, srss), 1e-9)
            lines.append(f"| {label} | {srss:.0f} MiB | {rss:.0f} MiB | {k:.2f}x | {t:.2f} s | {m / t:,.0f} |")
        lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
