"""CALVIN's own loader (calvin_agent's DiskDataset, ../shared/calvin/loader/) reads what
`convert --to calvin` writes: the `lang` dataset over an annotated subset equals the one over its
source (same length, same lookup, every item equal), and the `vis` dataset over the subset reads
every window with the source's values. Needs torch and omegaconf (tests/training/run.sh installs
them); pyhash, whose wheel no longer builds, is replaced by an FNV-1 32 module."""

import os
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from conftest import FIXTURES, REPO, SIM_SAMPLE, run_tool

LOADER = Path(os.environ.get("CALVIN_LOADER", REPO.parent / "shared" / "calvin" / "loader"))
if not (LOADER / "calvin_agent" / "datasets" / "disk_dataset.py").is_file():
    pytest.skip(f"CALVIN's loader not found at {LOADER} (set CALVIN_LOADER); it ships with the team's "
                "shared/ folder, not with this repository", allow_module_level=True)
torch = pytest.importorskip("torch", reason="CALVIN's loader needs torch (tests/training/run.sh installs it)")
OmegaConf = pytest.importorskip("omegaconf", reason="CALVIN's loader needs omegaconf").OmegaConf

# The keys lang_rgb_static_gripper_rel_act reads, and scene_obs, which _load_episode always adds.
KEYS = "rgb_static,rgb_gripper,robot_obs,rel_actions,scene_obs"


def fnv1_32():
    """pyhash.fnv1_32(): FNV-1, 32 bit, over the string's UTF-8 bytes."""
    def h(s):
        v = 0x811C9DC5
        for b in str(s).encode():
            v = (v * 0x01000193) & 0xFFFFFFFF
            v ^= b
        return v
    return h


def test_fnv1_32_shim_matches_the_reference_values():
    # FNV-1 32 test vectors (Fowler/Noll/Vo): "" -> 0x811c9dc5, "a" -> 0x050c5d7e, "foobar" -> 0x31f0b262
    h = fnv1_32()
    assert (h(""), h("a"), h("foobar")) == (0x811C9DC5, 0x050C5D7E, 0x31F0B262)


@pytest.fixture(scope="module")
def disk_dataset():
    sys.modules.setdefault("pyhash", types.SimpleNamespace(fnv1_32=fnv1_32))
    sys.path.insert(0, str(LOADER))
    from calvin_agent.datasets.disk_dataset import DiskDataset
    conf = LOADER / "conf"
    obs = OmegaConf.load(conf / "observation_space" / "lang_rgb_static_gripper_rel_act.yaml")
    proprio = OmegaConf.load(conf / "proprioception_dims" / "robot_full.yaml")

    def build(split_dir: Path, key: str):
        return DiskDataset(datasets_dir=split_dir, obs_space=obs, proprio_state=proprio, key=key,
                           lang_folder="lang_annotations", num_workers=0, min_window_size=16, max_window_size=32,
                           pad=True, skip_frames=1, save_format="npz")

    return build


def equal(a, b, where=""):
    assert type(a) is type(b), where
    if isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            equal(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            equal(x, y, f"{where}[{i}]")
    elif isinstance(a, torch.Tensor):
        assert a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b), where
    elif isinstance(a, np.ndarray):
        assert np.array_equal(a, b), where
    else:
        assert a == b, where


def sources():
    out = [FIXTURES / "mini_D", FIXTURES / "mini_ABC"]
    if SIM_SAMPLE.is_dir():
        out.append(SIM_SAMPLE)
    return out


@pytest.mark.parametrize("src", sources(), ids=lambda p: p.name)
def test_calvins_loader_reads_the_annotated_subset(tmp_path, disk_dataset, src):
    run_tool("convert", src, "--out", tmp_path, "--to", "calvin", "--keys", KEYS, "--frames", "annotated", "--quiet")
    splits = [s for s in ("training", "validation") if (src / s / "lang_annotations").is_dir()]
    assert splits
    items = 0
    for split in splits:
        sub, full = tmp_path / "calvin" / split, src / split
        # Far fewer frames than the source when annotations leave frames out.
        assert len(list(sub.glob("*.npz"))) <= len(list(full.glob("*.npz")))
        a, b = disk_dataset(sub, "lang"), disk_dataset(full, "lang")
        assert len(a) == len(b) > 0
        assert np.array_equal(a.episode_lookup, b.episode_lookup) and a.lang_lookup == b.lang_lookup
        assert np.array_equal(a.lang_ann, b.lang_ann)
        for i in range(len(a)):
            np.random.seed(i)  # training draws window sizes at random: the same draw for both
            x = a[i]
            np.random.seed(i)
            equal(x, b[i], f"{split} lang item {i}")
            items += 1
        # vis over the subset: its episodes are the runs of kept frames; each window it reads
        # equals the source's frames (the source dataset made to read the subset's lookup).
        v, w = disk_dataset(sub, "vis"), disk_dataset(full, "vis")
        w.episode_lookup = v.episode_lookup
        assert len(v) > 0
        for i in range(len(v)):
            np.random.seed(i)
            x = v[i]
            np.random.seed(i)
            equal(x, w[i], f"{split} vis item {i}")
            items += 1
    assert items > 0
