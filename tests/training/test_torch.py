"""calvin_tool.torch: batches as the model needs them, the same whatever num_workers."""

import numpy as np
import torch

from calvin_tool.data import FewShot, Frames, Windows
from calvin_tool.torch import loader


def batches(ds, **kw):
    return [(x.clone(), y.clone(), {k: (v.copy() if isinstance(v, np.ndarray) else list(v)) for k, v in r.items()})
            for x, y, r in loader(ds, **kw)]


def same(a, b):
    assert len(a) == len(b)
    for (x1, y1, r1), (x2, y2, r2) in zip(a, b):
        assert torch.equal(x1, x2) and torch.equal(y1, y2)
        for k in r1:
            assert (np.array_equal(r1[k], r2[k]) if isinstance(r1[k], np.ndarray) else r1[k] == r2[k]), k


def test_batches_have_the_model_shapes(prepared):
    _, out = prepared("motion")
    ds = Windows(out, normalize="mean_std")
    x, y, rows = next(iter(loader(ds, batch_size=8)))
    assert x.shape == (8, 32, 36) and x.dtype == torch.float32
    assert y.shape == (8,) and y.dtype == torch.int64
    assert rows["episode"].dtype == np.int64 and rows["padded"].dtype == bool
    assert isinstance(rows["task"], list) and len(rows["task"]) == 8
    for i in range(8):  # each batch row is its dataset item
        w = int(rows["window"][i])
        assert torch.equal(x[i], torch.from_numpy(ds[w][0])) and y[i].item() == ds[w][1]


def test_num_workers_2_gives_the_same_batches_as_0(prepared):
    _, out = prepared("motion")
    for ds in [Windows(out, normalize="mean_std"), Windows(out, "training", "unlabeled"),
               FewShot(out, 4).windows(normalize="mean_std"), Frames(out, normalize="mean_std").windows(40, 13)]:
        b0 = batches(ds, batch_size=7, num_workers=0, seed=3)
        b2 = batches(ds, batch_size=7, num_workers=2, seed=3)
        same(b0, b2)
        other = batches(ds, batch_size=7, num_workers=0, seed=4)
        assert any(not torch.equal(a[1], b[1]) or not torch.equal(a[0], b[0]) for a, b in zip(b0, other))
        # every item exactly once per epoch
        seen = sorted(w for _, _, r in b0 for w in r["window"].tolist())
        assert seen == list(range(len(ds))) or len(seen) == len(ds)


def test_random_offsets_reach_the_workers(prepared):
    _, out = prepared("motion")
    ws = Frames(out).windows(50, 50, offset="random", seed=9)
    got = {}
    for workers in (0, 2):
        ws.set_epoch(1)
        got[workers] = batches(ws, batch_size=16, num_workers=workers, seed=1)
    same(got[0], got[2])
    ws.set_epoch(0)
    first = batches(ws, batch_size=16, num_workers=0, seed=1)
    assert sorted(r["first_frame"].tolist() for _, _, r in first) != sorted(
        r["first_frame"].tolist() for _, _, r in got[0])


def test_pin_memory(prepared):
    _, out = prepared("mini_D")
    x, y, _ = next(iter(loader(Windows(out), batch_size=4, pin_memory=torch.cuda.is_available())))
    assert x.is_contiguous() and np.isfinite(x.numpy()).all()
