"""PyTorch loading of calvin_tool.data datasets (`pip install calvin-tool[torch]`).

    from calvin_tool.data import Windows
    from calvin_tool.torch import loader
    for x, y, rows in loader(Windows("OUT", normalize="mean_std"), batch_size=32):
        ...  # x [B, T, F] float32, y [B] int64 (tensors); rows: dict of [B] numpy arrays / lists of str

Batches depend on the seed only: the sampler's order comes from a torch.Generator seeded with
`seed` in the main process, and every item is a pure function of its index, so `num_workers`
changes speed, never the batches. Workers open their own memmaps (calvin_tool.data._Memmaps).
"""

import numpy as np
import torch
from torch.utils.data import DataLoader

__all__ = ["loader", "collate"]


def collate(items):
    """(x, label, row) items -> (x [B, T, F] float32 tensor, label [B] int64 tensor, rows). Row
    fields that are numbers become [B] numpy arrays (int64, bool), strings stay lists: a worker
    hands each tensor over in its own shared-memory segment, which costs more than the row fields'
    few bytes pickled (measured, bench/loader.py: 2 workers, 64-frame windows: 6.9 -> 3.4 ms a batch)."""
    x = torch.from_numpy(np.stack([it[0] for it in items]))
    y = torch.from_numpy(np.asarray([it[1] for it in items], dtype=np.int64))
    rows = {}
    for k in items[0][2]:
        vals = [it[2][k] for it in items]
        if isinstance(vals[0], (bool, np.bool_)):
            rows[k] = np.asarray(vals, dtype=bool)
        elif isinstance(vals[0], (int, np.integer)):
            rows[k] = np.asarray(vals, dtype=np.int64)
        else:
            rows[k] = vals
    return x, y, rows


def loader(dataset, batch_size=32, shuffle=True, num_workers=0, seed=0, drop_last=False,
           pin_memory=False, **kw):
    """A DataLoader over a calvin_tool.data dataset: the same batches for one seed whatever
    num_workers; pin_memory=True pins them for a fast copy to the GPU."""
    g = torch.Generator()
    g.manual_seed(int(seed))
    return DataLoader(dataset, batch_size=batch_size, shuffle=shuffle, num_workers=num_workers,
                      generator=g, collate_fn=collate, drop_last=drop_last, pin_memory=pin_memory,
                      persistent_workers=False, **kw)
