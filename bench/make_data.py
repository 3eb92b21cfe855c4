#!/usr/bin/env python3
"""A CALVIN-shaped benchmark dataset, written by numpy (np.savez_compressed, as calvin_env does).

State vectors come from the fixture generator's motion model (fixtures/make_fixtures.py); every image
member is a real render of ../shared/data/calvin_sim_sample, cycled, so inflating and compressing them
costs what it costs on CALVIN (about 245 KB a frame on disk). One training split of several
recordings, scene D, with a 64-frame language annotation every 128 frames.

    python3 bench/make_data.py OUT [--frames 20000] [--episode-len 5000] [--sample DIR] [--jobs 2]
"""
import argparse
import glob
import os
import sys
from multiprocessing import Pool

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "fixtures"))
import make_fixtures as mf  # noqa: E402

IMAGE_KEYS = ("rgb_static", "rgb_gripper", "rgb_tactile", "depth_static", "depth_gripper", "depth_tactile")
DEFAULT_SAMPLE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "shared", "data",
                              "calvin_sim_sample")


def load_renders(sample):
    files = sorted(glob.glob(os.path.join(sample, "*", "episode_*.npz")))
    if not files:
        sys.exit(f"make_data.py: no episode_*.npz under {sample} (set --sample or CALVIN_SIM_SAMPLE)")
    out = []
    for f in files:
        with np.load(f) as z:
            out.append({k: z[k] for k in IMAGE_KEYS})
    return out


_renders = None


def write_episode(job):
    global _renders
    train, sample, index, start, end, lo, hi = job
    if _renders is None:
        _renders = load_renders(sample)
    # The whole recording from its own seed, so a piece's motion is what the full one would be.
    rec = mf.Recorder(1000 + index)
    for frame, robot, so, act, rel, _ in rec.frames(start, end, "D"):
        if not lo <= frame <= hi:
            continue
        img = _renders[frame % len(_renders)]
        np.savez_compressed(os.path.join(train, f"episode_{frame:07d}.npz"), actions=act, rel_actions=rel,
                            robot_obs=robot, scene_obs=so, **img)
    return hi - lo + 1


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out")
    p.add_argument("--frames", type=int, default=20000)
    p.add_argument("--episode-len", type=int, default=5000)
    p.add_argument("--sample", default=os.environ.get("CALVIN_SIM_SAMPLE", DEFAULT_SAMPLE))
    p.add_argument("--jobs", type=int, default=os.cpu_count())
    a = p.parse_args()
    train = os.path.join(a.out, "training")
    os.makedirs(train, exist_ok=True)
    load_renders(a.sample)  # fail early, before any worker starts
    eps = [(s, min(s + a.episode_len, a.frames) - 1) for s in range(0, a.frames, a.episode_len)]
    # Pieces of 1000 frames in parallel, so both cores stay busy however few the episodes.
    pieces = [(train, a.sample, i, s, e, lo, min(lo + 999, e))
              for i, (s, e) in enumerate(eps) for lo in range(s, e + 1, 1000)]
    with Pool(a.jobs) as pool:
        done = sum(pool.imap_unordered(write_episode, pieces))
    rows = np.array(eps, dtype=np.int64)
    np.save(os.path.join(train, "ep_start_end_ids.npy"), rows)
    np.save(os.path.join(train, "ep_lens.npy"), rows[:, 1] - rows[:, 0] + 1)
    mf.save_object(os.path.join(train, "scene_info.npy"), {"calvin_scene_D": [0, a.frames - 1]})
    rng = np.random.default_rng(0)
    tasks = mf.tasks()
    anns = []
    for s, e in eps:
        for t in range(s, e - 63, 128):
            task = tasks[len(anns) % len(tasks)]
            anns.append((t, t + 64, task, task.replace("_", " ")))
    mf.save_lang(os.path.join(train, "lang_annotations"), anns, rng, 384)
    print(f"wrote {done} frames in {len(eps)} episodes, {len(anns)} annotations to {a.out}")


if __name__ == "__main__":
    main()
