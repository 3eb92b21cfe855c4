"""Pretraining, probes and few-shot probes (the functions behind `python -m calvin_tool.blind_robot`)."""


import json
import math
import time
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from ..data import FewShot, Frames, OutputError, Windows
from .model import Classifier, LSTMBaseline, MLPBaseline, StateEmbedder, next_state_loss, pool

CLASSES = 34

#: The thesis's chapter-2 State Embedder (blind-robot.md) and a CPU-sized one for smoke runs.
CONFIGS = {
    "thesis": {
        "model": {"d_model": 512, "layers": 8, "heads": 8, "window": 1024, "ffn_ratio": 4, "kernel": 3,
                  "dropout": 0.0},
        "pretrain": {"batch": 32, "lr": 4e-4, "weight_decay": 0.01, "epochs": 300},
        "probe": {"batch": 32, "lr": 1e-3, "weight_decay": 0.0, "epochs": 100, "pooling": "max"},
    },
    "tiny": {
        "model": {"d_model": 32, "layers": 2, "heads": 2, "window": 64, "ffn_ratio": 4, "kernel": 3,
                  "dropout": 0.0},
        "pretrain": {"batch": 32, "lr": 3e-3, "weight_decay": 0.01, "epochs": 300},
        "probe": {"batch": 32, "lr": 1e-2, "weight_decay": 0.0, "epochs": 150, "pooling": "max"},
    },
}


def load_config(name):
    """A named config, or a JSON file with the same sections (missing keys from `thesis`)."""
    if name in CONFIGS:
        return json.loads(json.dumps(CONFIGS[name]))
    path = Path(name)
    if not path.is_file():
        raise OutputError(f"{path}: no such config (named ones: {', '.join(CONFIGS)})")
    user = json.loads(path.read_text())
    cfg = json.loads(json.dumps(CONFIGS["thesis"]))
    for section, values in user.items():
        if section not in cfg:
            raise OutputError(f"{path}: unknown section {section!r} (model, pretrain, probe)")
        cfg[section].update(values)
    return cfg


def device_of(name):
    if name in (None, "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def seed_all(seed):
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    torch.use_deterministic_algorithms(True, warn_only=True)


def _batches(x, y, batch, gen):
    """Minibatch index arrays of one epoch, shuffled by `gen`."""
    order = torch.randperm(len(x), generator=gen)
    return [order[i:i + batch] for i in range(0, len(x), batch)]


def pretrain(out, run, config="tiny", steps=None, seed=0, device="auto", log=print, return_model=False):
    cfg = load_config(config)
    mc, pc = cfg["model"], cfg["pretrain"]
    seed_all(seed)
    dev = device_of(device)
    frames = Frames(out, "training", normalize="mean_std")
    data = frames.windows(mc["window"], mc["window"], offset="random", seed=seed)
    if len(data) == 0:
        longest = int(frames.episodes[:, 3].max()) if len(frames.episodes) else 0
        raise OutputError(f"{Path(out) / 'windows' / 'training' / 'frames.npy'}: no training recording is as "
                          f"long as the config's window {mc['window']} (the longest has {longest} frames); "
                          f"use a config with a smaller model.window")
    model = StateEmbedder(len(frames.features), **mc).to(dev)
    opt = torch.optim.AdamW(model.parameters(), lr=pc["lr"], weight_decay=pc["weight_decay"])
    per_epoch = math.ceil(len(data) / pc["batch"])
    steps = int(steps) if steps is not None else pc["epochs"] * per_epoch
    from ..torch import loader

    losses, step, epoch, t0 = [], 0, 0, time.perf_counter()
    step_time = []
    while step < steps:
        data.set_epoch(epoch)
        for x, _, _ in loader(data, batch_size=pc["batch"], shuffle=True, seed=seed * 1_000_003 + epoch):
            if step >= steps:
                break
            t = time.perf_counter()
            loss = next_state_loss(model, x.to(dev))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
            step_time.append(time.perf_counter() - t)
            step += 1
            if log and (step % max(1, steps // 10) == 0 or step == steps):
                log(f"pretrain step {step}/{steps}: loss {losses[-1]:.5f}")
        epoch += 1
    run = Path(run)
    run.mkdir(parents=True, exist_ok=True)
    torch.save({"model": model.state_dict(), "config": mc, "features": frames.features,
                "split_fingerprint": frames.doc["split_fingerprints"]["training"], "seed": seed},
               run / "encoder.pt")
    doc = {"config": cfg, "config_name": str(config), "seed": seed, "device": str(dev), "steps": steps,
           "epochs": epoch, "windows_per_epoch": len(data), "parameters": sum(p.numel() for p in model.parameters()),
           "features": frames.features, "loss": losses, "seconds": time.perf_counter() - t0,
           "step_seconds_median": float(np.median(step_time)) if step_time else None}
    (run / "pretrain.json").write_text(json.dumps(doc, indent=1))
    return (doc, model.eval()) if return_model else doc


def load_encoder(run, device="cpu"):
    path = Path(run) / "encoder.pt"
    if not path.is_file():
        raise OutputError(f"{path}: not found; run `python -m calvin_tool.blind_robot pretrain --run {run}` first")
    ck = torch.load(path, map_location=device, weights_only=True)
    model = StateEmbedder(len(ck["features"]), **ck["config"]).to(device)
    model.load_state_dict(ck["model"])
    model.eval()
    return model, ck


@torch.no_grad()
def _embed(encoder, ds, pooling, dev, batch=64):
    outs = []
    for i in range(0, len(ds), batch):
        x = torch.from_numpy(np.stack([ds.window(j) for j in range(i, min(i + batch, len(ds)))]))
        outs.append(pool(encoder.encode(x.to(dev)), pooling).cpu())
    return torch.cat(outs) if outs else torch.zeros(0, encoder.width)


def _steps(x, y, pc, gen):
    """The probe's batches: the config's epochs, cut at `pc["steps"]` optimizer steps when set
    (`--steps`: a bound on a probe's time). Counts the steps taken in `pc["steps_taken"]`."""
    limit = pc.get("steps")
    pc["steps_taken"] = 0
    for _ in range(pc["epochs"]):
        for idx in _batches(x, y, pc["batch"], gen):
            if limit is not None and pc["steps_taken"] >= limit:
                return
            pc["steps_taken"] += 1
            yield idx


def _fit_linear(z, y, val_z, val_y, pc, seed, dev):
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    lin = torch.nn.Linear(z.shape[1], CLASSES).to(dev)
    opt = torch.optim.AdamW(lin.parameters(), lr=pc["lr"], weight_decay=pc["weight_decay"])
    z, y = z.to(dev), y.to(dev)
    for idx in _steps(z, y, pc, gen):
        loss = F.cross_entropy(lin(z[idx]), y[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    with torch.no_grad():
        acc = lambda zz, yy: float((lin(zz.to(dev)).argmax(1).cpu() == yy).float().mean()) if len(yy) else None
        return acc(z.cpu(), y.cpu()), acc(val_z, val_y)


def _fit_baseline(kind, train, val, mc, pc, seed, dev):
    """A classifier trained end to end from scratch on the labeled windows (the thesis's baselines)."""
    torch.manual_seed(seed)
    nf = len(train.features)
    enc = {"mlp": MLPBaseline, "lstm": LSTMBaseline, "transformer": StateEmbedder}[kind]
    model = Classifier(enc(nf, **mc) if kind == "transformer" else enc(nf, d_model=mc["d_model"]), CLASSES,
                       pc["pooling"]).to(dev)
    opt = torch.optim.AdamW(model.parameters(), lr=pc["lr"], weight_decay=pc["weight_decay"])
    x = torch.from_numpy(np.stack([train.window(i) for i in range(len(train))]))
    y = torch.from_numpy(train.labels)
    gen = torch.Generator().manual_seed(seed)
    for idx in _steps(x, y, pc, gen):
        loss = F.cross_entropy(model(x[idx].to(dev)), y[idx].to(dev))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    model.eval()
    with torch.no_grad():
        vx = torch.from_numpy(np.stack([val.window(i) for i in range(len(val))]))
        tr = float((model(x.to(dev)).argmax(1).cpu() == y).float().mean())
        va = float((model(vx.to(dev)).argmax(1).cpu() == torch.from_numpy(val.labels)).float().mean())
    return tr, va


def _probe(out, run, config, seed, device, ids, shuffle_labels, encoder, steps=None):
    cfg = load_config(config)
    pc = dict(cfg["probe"])
    if steps is not None:
        if int(steps) < 1:
            raise OutputError(f"--steps {steps}: give at least 1 optimizer step")
        pc["steps"] = int(steps)
    seed_all(seed)
    dev = device_of(device)
    train = Windows(out, "training", "labeled", normalize="mean_std", ids=ids)
    val = Windows(out, "validation", "labeled", normalize="mean_std")
    if len(val) == 0:
        raise OutputError(f"{Path(out) / 'windows' / 'validation' / 'labeled.npy'}: no validation windows to evaluate on")
    y = torch.from_numpy(train.labels.copy())
    if shuffle_labels:  # the control: labels no longer a function of the windows
        y = y[torch.randperm(len(y), generator=torch.Generator().manual_seed(seed + 1))]
    if encoder == "pretrained":
        model, ck = load_encoder(run, dev)
        if ck["features"] != train.features:
            raise OutputError(f"{Path(run) / 'encoder.pt'}: pretrained on features {ck['features'][:3]}... but "
                              f"{Path(out) / 'windows'} holds {train.features[:3]}...; pretrain again on these windows")
        z, vz = _embed(model, train, pc["pooling"], dev), _embed(model, val, pc["pooling"], dev)
        tr, va = _fit_linear(z, y, vz, torch.from_numpy(val.labels), pc, seed, dev)
    else:
        if shuffle_labels:
            train.labels = y.numpy()
        tr, va = _fit_baseline(encoder, train, val, cfg["model"], pc, seed, dev)
    return {"encoder": encoder, "train_windows": len(train), "val_windows": len(val), "train_accuracy": tr,
            "val_accuracy": va, "shuffled_labels": bool(shuffle_labels), "seed": seed,
            "steps": pc.pop("steps_taken", 0), "config": pc,
            "chance": 1.0 / max(1, len(set(val.labels.tolist())))}


def probe(out, run, config="tiny", seed=0, device="auto", shuffle_labels=False, encoder="pretrained", steps=None):
    doc = _probe(out, run, config, seed, device, None, shuffle_labels, encoder, steps)
    Path(run).mkdir(parents=True, exist_ok=True)
    name = "probe.json" if encoder == "pretrained" and not shuffle_labels else \
        f"probe_{encoder}{'_shuffled' if shuffle_labels else ''}.json"
    (Path(run) / name).write_text(json.dumps(doc, indent=1))
    return doc


def fewshot(out, run, config="tiny", seed=0, device="auto", ns=(1, 2, 4), split_seeds=(0,),
            encoder="pretrained", steps=None):
    results = []
    for n in ns:
        for s in split_seeds:
            shot = FewShot(out, n, s)
            r = _probe(out, run, config, seed, device, shot.ids, False, encoder, steps)
            results.append(dict(r, n=n, split_seed=s, short_tasks=shot.short_tasks))
    acc = {str(n): float(np.mean([r["val_accuracy"] for r in results if r["n"] == n])) for n in ns}
    doc = {"encoder": encoder, "val_accuracy": acc, "results": results}
    Path(run).mkdir(parents=True, exist_ok=True)
    (Path(run) / ("fewshot.json" if encoder == "pretrained" else f"fewshot_{encoder}.json")).write_text(
        json.dumps(doc, indent=1))
    return doc
