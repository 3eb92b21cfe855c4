#!/usr/bin/env python3
"""`convert --to calvin` benchmark (issue 35): the whole copy and a `--keys` subset, from the folder
and from a deflated zip (`zip -r`, as a release is made), beside `cp -r` and `unzip`, on the same
data in the same run. Every output is checked: the whole copy's files equal the source's bytes; the
zip's outputs equal the folder's.

    .venv/bin/python bench/calvin_out.py [--frames 4000] [--runs 3] [--write docs/BENCHMARKS.md]
    .venv/bin/python bench/calvin_out.py --smoke    # fixtures/mini_D: every command runs and agrees

Data: bench/make_data.py (CALVIN-sized npz with real renders of the simulator sample, ~245 KB a
frame) under /tmp/calvin-bench-<frames>. Each command is one whole process (its output folder
removed first, inside the timed command for every row alike), median of --runs after a warm-up,
page cache warm; peak RSS from GNU time. `cp -r` and `unzip` do not fsync; calvin-tool does unless
CALVIN_TOOL_FSYNC=0: each is shown without (beside the plain tool) and with (beside the tool then
`sync`).
"""
import argparse
import datetime
import os
import platform
import shutil
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
from archive import sh, timed  # noqa: E402

BEGIN, END = "<!-- calvin-out:begin (written by bench/calvin_out.py) -->", "<!-- calvin-out:end -->"
TOOL = os.path.join(ROOT, "target", "release", "calvin-tool")
# What a language-conditioned policy on lang_rgb_static_gripper_rel_act reads.
KEYS = "rgb_static,rgb_gripper,robot_obs,rel_actions,scene_obs"


def files(root):
    return {os.path.relpath(os.path.join(d, f), root): os.path.join(d, f)
            for d, _, fs in os.walk(root) for f in fs}


def same_files(a, b):
    fa, fb = files(a), files(b)
    assert fa.keys() == fb.keys(), sorted(set(fa) ^ set(fb))[:5]
    for k in fa:
        with open(fa[k], "rb") as x, open(fb[k], "rb") as y:
            assert x.read() == y.read(), k


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=4000)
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
            subprocess.run([sys.executable, os.path.join(HERE, "make_data.py"), data, "--frames", str(a.frames),
                            "--episode-len", "1000"], check=True)
    work = tempfile.mkdtemp(prefix="calvin-out-bench-")
    try:
        parent, name = os.path.dirname(os.path.abspath(data)), os.path.basename(data)
        zd = os.path.join(work, "deflated.zip")
        subprocess.run(["zip", "-r", "-q", zd, name], cwd=parent, check=True)
        o = lambda n: os.path.join(work, n)  # noqa: E731
        conv = lambda src, out, *x, env="": sh(  # noqa: E731
            f"rm -rf {o(out)} && {env}{TOOL} convert {src} --out {o(out)} --to calvin -q {' '.join(x)}")
        nf = "CALVIN_TOOL_FSYNC=0 "
        cases = [
            ("whole", "`cp -r` the folder", sh(f"rm -rf {o('cp')} && cp -r {data} {o('cp')}")),
            ("whole", "`--to calvin` from the folder (no fsync)", conv(data, "w-dir", env=nf)),
            ("whole", "`cp -r` the folder, then `sync`", sh(f"rm -rf {o('cp')} && cp -r {data} {o('cp')} && sync")),
            ("whole", "`--to calvin` from the folder (fsync, the default)", conv(data, "w-dir1")),
            ("whole", "`unzip` the deflated zip", sh(f"rm -rf {o('uz')} && unzip -q {zd} -d {o('uz')}")),
            ("whole", "`--to calvin` from the deflated zip (no fsync)", conv(zd, "w-zip", env=nf)),
            ("keys", "`unzip` the deflated zip (all of it)", sh(f"rm -rf {o('uz2')} && unzip -q {zd} -d {o('uz2')}")),
            ("keys", "`--to calvin --keys` from the deflated zip (no fsync)", conv(zd, "k-zip", "--keys", KEYS, env=nf)),
            ("keys", "`unzip` the deflated zip, then `sync`", sh(f"rm -rf {o('uz2')} && unzip -q {zd} -d {o('uz2')} && sync")),
            ("keys", "`--to calvin --keys` from the deflated zip (fsync, the default)", conv(zd, "k-zip1", "--keys", KEYS)),
            ("keys", "`--to calvin --keys` from the folder (no fsync)", conv(data, "k-dir", "--keys", KEYS, env=nf)),
            ("keys", "`--to calvin --keys --frames annotated` from the deflated zip (no fsync)",
             conv(zd, "ka-zip", "--keys", KEYS, "--frames", "annotated", env=nf)),
        ]
        rows = []
        for sec, label, cmd in cases:
            if runs == 0:
                subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
                t, rss = 0.0, 0.0
            else:
                t, rss = timed(cmd, runs)
            rows.append((sec, label, t, rss))
            print(f"{sec:6} {label:70} {t:8.2f} s {rss:7.0f} MiB", file=sys.stderr)
        # The outputs: the whole copy is the source's files; the zip gives what the folder gives.
        w = o("w-dir") + "/calvin/training"
        for rel, path in files(w).items():
            with open(path, "rb") as x, open(os.path.join(data, "training", rel), "rb") as y:
                assert x.read() == y.read(), rel
        same_files(o("w-dir") + "/calvin", o("w-zip") + "/calvin")
        same_files(o("k-dir") + "/calvin", o("k-zip") + "/calvin")
        sizes = {k: sum(os.path.getsize(p) for p in files(o(d) + "/calvin").values())
                 for k, d in (("whole", "w-dir"), ("keys", "k-dir"), ("annotated", "ka-zip"))}
        if a.smoke:
            print("bench/calvin_out.py --smoke: every command ran; outputs from the zip equal the folder's",
                  file=sys.stderr)
            return
        table = render(rows, a, os.path.getsize(zd), sizes)
        print(table)
        if a.write:
            doc = open(a.write).read()
            if BEGIN in doc:
                pre, rest = doc.split(BEGIN, 1)
                doc = pre + BEGIN + "\n" + table + END + rest.split(END, 1)[1]
            else:
                doc += "\n" + BEGIN + "\n" + table + END + "\n"
            open(a.write, "w").write(doc)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def render(rows, a, zip_size, sizes):
    lines = [f"Measured {datetime.date.today()} on {platform.machine()}, {os.cpu_count()} cores, "
             f"{a.frames:,} frames (~245 KB each; `zip -r` {zip_size / 1e9:.2f} GB; whole copy "
             f"{sizes['whole'] / 1e9:.2f} GB, `--keys {KEYS}` {sizes['keys'] / 1e9:.2f} GB, with "
             f"`--frames annotated` {sizes['annotated'] / 1e9:.2f} GB), median of {a.runs} warm runs, by "
             "`bench/calvin_out.py`.", ""]
    heads = {"whole": "Whole copy (ratio to `cp -r`)", "keys": "A `--keys` subset (ratio to `unzip`)"}
    for sec, head in heads.items():
        sel = [r for r in rows if r[0] == sec]
        base = sel[0][2]
        lines += [f"**{head}**", "", "| | s | frames/s | peak RSS | ratio |", "|---|---:|---:|---:|---:|"]
        for _, label, t, rss in sel:
            lines.append(f"| {label} | {t:.2f} | {a.frames / t:,.0f} | {rss:.0f} MiB | {t / base:.2f}x |")
        lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
