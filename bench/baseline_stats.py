#!/usr/bin/env python3
"""The Python baseline for `calvin-tool stats`: read the frames table that `convert` wrote with pyarrow and
compute, for every float column, count, mean, std (ddof 0), min, max and the 1/10/50/90/99 % quantiles
(numpy's default `linear`) with numpy, then write JSON. The same numbers calvin-tool writes.

    python3 bench/baseline_stats.py OUT/parquet/frames/split=training STATS.json
"""
import json
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq


def main():
    t = pq.read_table(sys.argv[1])
    out = {}
    for name, col in zip(t.column_names, t.columns):
        if not pa.types.is_floating(col.type):
            continue
        x = col.to_numpy()
        q = np.quantile(x, [0.01, 0.1, 0.5, 0.9, 0.99])
        out[name] = {"count": int(x.size), "mean": float(x.mean()), "std": float(x.std()), "min": float(x.min()),
                     "max": float(x.max()), **{f"q{int(p * 100):02d}": float(v) for p, v in zip((0.01, 0.1, 0.5, 0.9, 0.99), q)}}
    with open(sys.argv[2], "w") as f:
        json.dump({"frames": t.num_rows, "columns": out}, f)


if __name__ == "__main__":
    main()
