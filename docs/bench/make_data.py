#!/usr/bin/env python3
"""A CALVIN-sized benchmark split: N frames in CALVIN's layout, written by numpy (np.savez_compressed)
with the fixture generator's state model, and images of CALVIN's shapes whose tactile channels are noise
(as in CALVIN's renders), so a frame is ~200-270 KB on disk like the real ones.

    python3 docs/bench/make_data.py DIR [FRAMES]
"""
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "fixtures"))
import make_fixtures as mf  # noqa: E402


def main():
    root, n = sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 4000
    train = os.path.join(root, "training")
    os.makedirs(train, exist_ok=True)
    rec = mf.Recorder(5)
    rng = np.random.default_rng(0)
    eps, start = [], 0
    while start < n:
        end = min(start + 999, n - 1)
        eps.append((start, end))
        for frame, robot, so, act, rel, _ in rec.frames(start, end, "D"):
            img = mf.images(frame, robot)
            img["rgb_tactile"] = rng.integers(0, 256, (160, 120, 6), dtype=np.uint8)
            img["depth_static"] = (4.0 + rng.normal(0, 0.01, (200, 200))).astype(np.float32)
            np.savez_compressed(os.path.join(train, f"episode_{frame:07d}.npz"), actions=act, rel_actions=rel,
                                robot_obs=robot, scene_obs=so, **img)
        start = end + 1
    np.save(os.path.join(train, "ep_start_end_ids.npy"), np.array(eps, dtype=np.int64))
    np.save(os.path.join(train, "ep_lens.npy"), np.array([e - s + 1 for s, e in eps], dtype=np.int64))
    mf.save_object(os.path.join(train, "scene_info.npy"), {"calvin_scene_D": [0, n - 1]})
    mf.save_lang(os.path.join(train, "lang_annotations"), [(10, 74, "open_drawer", "open the drawer")], rng, 384)


if __name__ == "__main__":
    main()
