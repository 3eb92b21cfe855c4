"""The reference blind-robot backend's CPU smoke run (tiny config) on the motion fixture, whose task
labels are the direction the TCP moves in."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from calvin_tool import blind_robot as br
from calvin_tool.data import Windows

STEPS = 300


@pytest.fixture(scope="module")
def pretrained(prepared, tmp_path_factory):
    _, out = prepared("motion")
    run = tmp_path_factory.mktemp("run")
    p = subprocess.run([sys.executable, "-m", "calvin_tool.blind_robot", "pretrain", "--out", out, "--config", "tiny",
                        "--steps", str(STEPS), "--seed", "0", "--run", run], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    return out, run


def test_pretraining_loss_falls(pretrained):
    _, run = pretrained
    doc = json.loads((run / "pretrain.json").read_text())
    loss = doc["loss"]
    assert len(loss) == STEPS and doc["device"] in ("cpu", "cuda")
    k = STEPS // 10
    first, last = np.mean(loss[:k]), np.mean(loss[-k:])
    assert last < first / 2, (first, last)


def test_two_runs_with_one_seed_give_identical_losses(pretrained, tmp_path):
    out, _ = pretrained
    a, model = br.pretrain(out, tmp_path / "a", "tiny", 25, seed=1, log=None, return_model=True)
    b = br.pretrain(out, tmp_path / "b", "tiny", 25, seed=1, log=None)
    assert a["loss"] == b["loss"]
    c = br.pretrain(out, tmp_path / "c", "tiny", 25, seed=2, log=None)
    assert c["loss"] != a["loss"]
    # the checkpoint reloads to identical outputs
    loaded, ck = br.load_encoder(tmp_path / "a")
    x = torch.from_numpy(np.stack([Windows(out, normalize="mean_std")[i][0] for i in range(4)]))
    with torch.no_grad():
        assert torch.equal(model(x), loaded(x)) and torch.equal(model.encode(x), loaded.encode(x))
    assert ck["features"] == a["features"]


def test_linear_probe_learns_the_tasks_and_not_shuffled_labels(pretrained):
    out, run = pretrained
    p = subprocess.run([sys.executable, "-m", "calvin_tool.blind_robot", "probe", "--out", out, "--config", "tiny",
                        "--run", run], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    doc = json.loads((run / "probe.json").read_text())
    assert doc["val_windows"] == 72 and doc["val_accuracy"] >= 0.9, doc
    control = br.probe(out, run, "tiny", shuffle_labels=True)
    assert control["chance"] == 0.25 and control["val_accuracy"] <= 0.45, control


def test_fewshot_probes_on_the_n_shot_splits(pretrained):
    out, run = pretrained
    p = subprocess.run([sys.executable, "-m", "calvin_tool.blind_robot", "fewshot", "--out", out, "--config", "tiny",
                        "--run", run], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    doc = json.loads((run / "fewshot.json").read_text())
    assert set(doc["val_accuracy"]) == {"1", "2", "4"}
    by_n = {r["n"]: r for r in doc["results"]}
    assert [by_n[n]["train_windows"] for n in (1, 2, 4)] == [4, 8, 16]  # 4 tasks present, N each
    assert all(0 <= a <= 1 for a in doc["val_accuracy"].values())
    assert doc["val_accuracy"]["4"] > 0.25  # better than chance with 4 windows a task


def test_baseline_from_scratch(pretrained):
    out, run = pretrained
    doc = br.probe(out, run, "tiny", encoder="lstm")
    assert doc["val_accuracy"] >= 0.9


def test_clear_errors(prepared, tmp_path):
    _, out = prepared("mini_D")
    p = subprocess.run([sys.executable, "-m", "calvin_tool.blind_robot", "probe", "--out", out, "--run", tmp_path],
                       capture_output=True, text=True)
    assert p.returncode == 2 and "encoder.pt: not found" in p.stderr and "pretrain" in p.stderr
    p = subprocess.run([sys.executable, "-m", "calvin_tool.blind_robot", "pretrain", "--out", out, "--run", tmp_path,
                        "--config", "thesis", "--steps", "1"], capture_output=True, text=True)
    assert p.returncode == 2 and "no training recording is as long as the config's window 1024" in p.stderr


def test_probe_and_fewshot_take_steps(pretrained, tmp_path):
    """--steps bounds a probe's time as it bounds pretraining: the optimizer steps taken."""
    out, run = pretrained
    for cmd, extra in (("probe", []), ("fewshot", ["--n", "1", "--n", "2"])):
        p = subprocess.run([sys.executable, "-m", "calvin_tool.blind_robot", cmd, "--out", out, "--config", "tiny",
                            "--run", run, "--steps", "7", *extra], capture_output=True, text=True)
        assert p.returncode == 0, p.stderr
    doc = json.loads((run / "probe.json").read_text())
    assert doc["steps"] == 7 and doc["config"]["steps"] == 7
    few = json.loads((run / "fewshot.json").read_text())
    assert [r["steps"] for r in few["results"]] == [7, 7]
    # without it, the config's epochs: many more steps
    full = br.probe(out, run, "tiny")
    assert full["steps"] > 7
    # a baseline too
    base = br.probe(out, tmp_path, "tiny", encoder="mlp", steps=3)
    assert base["steps"] == 3
    p = subprocess.run([sys.executable, "-m", "calvin_tool.blind_robot", "probe", "--out", out, "--run", run,
                        "--steps", "0"], capture_output=True, text=True)
    assert p.returncode == 2 and "--steps 0" in p.stderr, p.stderr
