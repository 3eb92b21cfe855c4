"""Reference readings of a CALVIN folder with numpy alone: what calvin-tool must agree with."""

import functools
from pathlib import Path

import numpy as np
import yaml

FIXTURES = Path(__file__).resolve().parents[2] / "fixtures"


def tasks():
    """CALVIN task names in enumeration order, from CALVIN's own yaml."""
    doc = yaml.safe_load(open(FIXTURES / "calvin" / "new_playtable_tasks.yaml"))
    return list(doc["tasks"].keys())


@functools.lru_cache(maxsize=None)
def slot_colours(scene):
    """Colour of each scene_obs block slot: the scene yaml's movable_objects order."""
    doc = yaml.safe_load(open(FIXTURES / "calvin" / "scenes" / f"calvin_scene_{scene}.yaml"))
    return [name.split("_")[1] for name in doc["objects"]["movable_objects"]]


def splits(root):
    root = Path(root)
    if (root / "ep_start_end_ids.npy").exists():
        return {root.name if root.name in ("training", "validation") else "training": root}
    return {s: root / s for s in ("training", "validation") if (root / s / "ep_start_end_ids.npy").exists()}


def load_obj(path):
    return np.load(path, allow_pickle=True).item()


def episodes(folder):
    """Sorted episodes [(start, end)] (inclusive) and each one's scene letter."""
    rows = np.load(folder / "ep_start_end_ids.npy")
    eps = sorted((int(s), int(e)) for s, e in rows)
    si = folder / "scene_info.npy"
    scenes = []
    info = load_obj(si) if si.exists() else {}
    for s, e in eps:
        hit = [k[-1] for k, (a, b) in info.items() if a <= s <= b]
        scenes.append(hit[0] if hit else "D")
    return eps, scenes


def frame(folder, fid):
    z = np.load(folder / f"episode_{fid:07d}.npz")
    return {k: z[k] for k in ("robot_obs", "scene_obs", "actions", "rel_actions")}


def so(scene_obs, scene):
    """SO in colour order (red, blue, pink) from CALVIN's per-scene slots."""
    out = scene_obs.copy()
    for slot, colour in enumerate(slot_colours(scene)):
        c = ["red", "blue", "pink"].index(colour)
        out[6 + 6 * c:12 + 6 * c] = scene_obs[6 + 6 * slot:12 + 6 * slot]
    return out


ANGLES = [9, 10, 11, 15, 16, 17, 21, 22, 23]
BINARY = [4, 5]


def wrap(d):
    w = np.remainder(d + np.pi, 2 * np.pi) - np.pi
    return np.where(w == -np.pi, np.pi, w)


def scene_diff(so_rows):
    """Backward raw and scaled diffs of consecutive SO rows of one episode (first row 0)."""
    so_rows = np.asarray(so_rows, dtype=np.float64)
    d = np.zeros_like(so_rows)
    d[1:] = so_rows[1:] - so_rows[:-1]
    d[:, ANGLES] = wrap(d[:, ANGLES])
    s = np.clip(d, -0.02, 0.02) / 0.02
    s[:, ANGLES] = np.clip(d[:, ANGLES], -0.05, 0.05) / 0.05
    s[:, BINARY] = d[:, BINARY]
    return d, s
