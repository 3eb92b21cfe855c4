#!/usr/bin/env python3
"""Training-side benchmark: DataLoader throughput over calvin-tool's windows against a loader that
reads CALVIN's npz per frame (as the published CALVIN loaders do), and the reference model's
training step time. Needs torch (run it with the training venv, tests/training/run.sh makes it):

    .venv-training/bin/python bench/loader.py [--frames 6000] [--write docs/BENCHMARKS.md]
    .venv-training/bin/python bench/loader.py --smoke    # fixtures/mini_D: both loaders agree; nothing timed

Data: bench/make_data.py (CALVIN-sized npz with real renders of the simulator sample, ~245 KB a
frame), then `calvin-tool windows --features rso` (labeled 64-frame windows, unlabeled 1024-frame
windows every 64 frames) and `calvin-tool stats`. Both loaders yield the same float32 RSO tensors
(the baseline: np.load of the npz of every frame of every window, robot_obs and scene_obs, scene D
whose slots are in colour order); `--smoke` checks they are equal. Each configuration runs in its
own process under GNU time (peak RSS, torch's import included), timed from the loader's start to its
last batch of 32 (windows cycle when the data has fewer than the batches need).
"""
import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, os.path.join(ROOT, "python"))
BEGIN, END = "<!-- loader:begin (written by bench/loader.py) -->", "<!-- loader:end -->"
GNU_TIME = "/usr/bin/time"


class NpzWindows:
    """The baseline: every frame of a window from its own npz (np.load, then the needed keys)."""

    def __init__(self, data, out, split, kind):
        ix = np.load(os.path.join(out, "windows", split, f"{kind}_index.npy"))
        self.dir = os.path.join(data, split)
        first, last, pad = ix[:, 3], ix[:, 4], ix[:, 5]
        length = np.load(os.path.join(out, "windows", split, f"{kind}.npy"), mmap_mode="r").shape[1]
        self.frames = []
        for f, l, p in zip(first, last, pad):
            ids = list(range(int(f), int(l) + 1))
            ids = [ids[0]] * int(p) + ids if kind == "labeled" else ids + [ids[-1]] * int(p)
            assert len(ids) == length
            self.frames.append(ids)
        labels = os.path.join(out, "windows", split, "labeled_labels.npy")
        self.labels = np.load(labels) if kind == "labeled" else np.full(len(ix), -1)

    def __len__(self):
        return len(self.frames)

    def __getitem__(self, i):
        rows = []
        for f in self.frames[i]:
            with np.load(os.path.join(self.dir, f"episode_{f:07d}.npz")) as z:
                rows.append(np.concatenate([z["robot_obs"], z["scene_obs"]]))
        return np.stack(rows).astype(np.float32), np.int64(self.labels[i]), {"window": i}


def dataset(which, data, out, kind, n=None):
    """The training windows; with `n`, n items cycling over them (a small dataset, measured long)."""
    from calvin_tool.data import Windows
    ours = Windows(out, "training", kind)
    ids = None if n is None else np.resize(np.arange(len(ours)), n)
    if which == "ours":
        return ours if ids is None else Windows(out, "training", kind, ids=ids)
    base = NpzWindows(data, out, "training", kind)
    if ids is not None:
        base.frames, base.labels = [base.frames[i] for i in ids], base.labels[ids]
    return base


def one(a):
    """A single configuration, in this process: windows/s over --batches after one warm-up batch."""
    import torch
    from calvin_tool.torch import loader
    torch.set_num_threads(1)
    ds = dataset(a.one, a.data, a.out, a.kind, 32 * a.batches)
    # From the loader's start (worker start-up and the first batch included: with prefetching,
    # a warm-up batch would hide the first timed ones) to its last batch.
    n, t0 = 0, time.perf_counter()
    for x, _, _ in loader(ds, batch_size=32, shuffle=True, num_workers=a.workers, seed=0):
        n += len(x)
    dt = time.perf_counter() - t0
    print(json.dumps({"windows": n, "seconds": dt}))


def run_one(args):
    with tempfile.NamedTemporaryFile("r") as rss:
        cmd = [sys.executable, __file__, *map(str, args)]
        full = [GNU_TIME, "-f", "%M", "-o", rss.name] + cmd if os.access(GNU_TIME, os.X_OK) else cmd
        p = subprocess.run(full, capture_output=True, text=True)
        if p.returncode != 0:
            raise SystemExit(f"loader.py: {' '.join(cmd)} failed:\n{p.stderr[-3000:]}")
        r = json.loads(p.stdout.strip().splitlines()[-1])
        text = rss.read().split()
        r["rss_mib"] = int(text[-1]) / 1024 if text else 0
    return r


def step_time(config, window, batch, steps=2):
    """Seconds per optimizer step of the reference model (CPU), after one warm-up step."""
    import torch
    from calvin_tool.blind_robot.train import CONFIGS
    from calvin_tool.blind_robot.model import StateEmbedder, next_state_loss
    torch.manual_seed(0)
    mc = dict(CONFIGS[config]["model"], window=window)
    model = StateEmbedder(36, **mc)
    opt = torch.optim.AdamW(model.parameters(), lr=4e-4, weight_decay=0.01)
    x = torch.randn(batch, window, 36)
    times = []
    for _ in range(steps + 1):
        t0 = time.perf_counter()
        loss = next_state_loss(model, x)
        opt.zero_grad()
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    return float(np.median(times[1:])), sum(p.numel() for p in model.parameters())


def prepare(a):
    tool = shutil.which("calvin-tool") or os.path.join(ROOT, "target", "release", "calvin-tool")
    if a.smoke:
        data = os.path.join(ROOT, "fixtures", "mini_D")
        unl = ["--unlabeled-len", "32", "--stride", "8"]
    else:
        data = os.path.join(a.work, f"data-{a.frames}")
        if not os.path.isdir(data):
            subprocess.run([sys.executable, os.path.join(HERE, "make_data.py"), data, "--frames", str(a.frames),
                            "--episode-len", str(a.frames // 2)], check=True)
        unl = ["--unlabeled-len", "1024", "--stride", "64"]
    out = os.path.join(a.work, "out")
    subprocess.run([tool, "windows", data, "--out", out, "--features", "rso", "--splits", "training", "--force",
                    "-q", *unl], check=True)
    return data, out


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=6000)
    p.add_argument("--batches", type=int, default=500, help="timed batches of calvin_tool.data")
    p.add_argument("--npz-batches", type=int, default=6,
                   help="timed batches of the npz baseline, labeled (unlabeled: 2, ~1 min each)")
    p.add_argument("--work", default=None)
    p.add_argument("--write", default=None)
    p.add_argument("--smoke", action="store_true")
    p.add_argument("--one", choices=["ours", "npz"], help=argparse.SUPPRESS)
    p.add_argument("--kind", default="labeled", help=argparse.SUPPRESS)
    p.add_argument("--workers", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--data", help=argparse.SUPPRESS)
    p.add_argument("--out", help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.one:
        return one(a)
    a.work = a.work or os.path.join(tempfile.gettempdir(), "calvin-bench-loader")
    os.makedirs(a.work, exist_ok=True)
    data, out = prepare(a)
    if a.smoke:
        # the two loaders give the same tensors, and each configuration runs
        for kind in ("labeled", "unlabeled"):
            ours, base = dataset("ours", data, out, kind), dataset("npz", data, out, kind)
            assert len(ours) == len(base) > 0
            for i in range(len(ours)):
                assert ours[i][0].tobytes() == base[i][0].tobytes() and ours[i][1] == base[i][1], (kind, i)
            for which in ("ours", "npz"):
                run_one(["--one", which, "--kind", kind, "--workers", 2, "--data", data, "--out", out,
                         "--batches", 1])
        step_time("tiny", 64, 4, steps=1)
        print("loader.py --smoke: both loaders agree on every window; every configuration ran")
        return
    rows = []
    for kind, length in (("labeled", 64), ("unlabeled", 1024)):
        for workers in (0, 2):
            r = {}
            for which in ("ours", "npz"):
                b = a.batches if which == "ours" else (a.npz_batches if length == 64 else 2)
                r[which] = run_one(["--one", which, "--kind", kind, "--workers", workers, "--data", data,
                                    "--out", out, "--batches", b])
                print(kind, workers, which, r[which], file=sys.stderr)
            rows.append((kind, length, workers, r))
    steps = [("tiny", 64, 32), ("thesis", 64, 32), ("thesis", 1024, 2)]
    st = []
    for cfg, window, batch in steps:
        s, params = step_time(cfg, window, batch)
        st.append((cfg, window, batch, s, params))
        print("step", cfg, window, batch, s, file=sys.stderr)
    import torch
    lines = [f"Measured {time.strftime('%Y-%m-%d')} on {platform.machine()}, {os.cpu_count()} cores, torch "
             f"{torch.__version__} (CPU), {a.frames} CALVIN-sized frames (bench/make_data.py, two recordings), RSO "
             f"windows (39 features), batch 32, page cache warm, timed from the loader's start to its last batch "
             f"({a.batches} batches ours, {a.npz_batches} / 2 labeled / unlabeled for the npz loader). "
             f"`.venv-training/bin/python bench/loader.py --write docs/BENCHMARKS.md` reruns it.",
             "", "| windows | workers | calvin_tool.data windows/s | npz per frame windows/s | ratio | peak RSS ours / npz |",
             "|---|---:|---:|---:|---:|---:|"]
    for kind, length, workers, r in rows:
        o = r["ours"]["windows"] / r["ours"]["seconds"]
        n = r["npz"]["windows"] / r["npz"]["seconds"]
        lines.append(f"| {kind} {length} frames | {workers} | {o:,.0f} | {n:,.1f} | {o / n:,.0f}x | "
                     f"{r['ours']['rss_mib']:.0f} / {r['npz']['rss_mib']:.0f} MiB |")
    lines += ["", "| reference model (CPU) | window | batch | parameters | s / step | windows/s it trains on |",
              "|---|---:|---:|---:|---:|---:|"]
    for cfg, window, batch, s, params in st:
        lines.append(f"| {cfg} | {window} | {batch} | {params:,} | {s:.3f} | {batch / s:,.1f} |")
    text = "\n".join(lines)
    print(text)
    if a.write:
        doc = open(a.write).read()
        i, j = doc.index(BEGIN), doc.index(END)
        with open(a.write, "w") as f:
            f.write(doc[:i + len(BEGIN)] + "\n" + text + "\n" + doc[j:])


if __name__ == "__main__":
    main()
