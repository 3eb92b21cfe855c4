#!/usr/bin/env python3
"""The numpy + pyarrow baseline: what a CALVIN user's own script does to get the same frames table.
Per frame, `np.load` the npz and read only the four state arrays (NpzFile is lazy, like calvin-tool);
build RO/SO/actions/diff columns; write one zstd Parquet file. Single process, like most scripts.

    python3 bench/baseline_parquet.py DATASET/training OUT.parquet
"""
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq


def main():
    folder, out = sys.argv[1], sys.argv[2]
    eps = sorted(map(tuple, np.load(f"{folder}/ep_start_end_ids.npy").tolist()))
    cols = {k: [] for k in ("frame", "episode", "robot_obs", "scene_obs", "actions", "rel_actions", "diff")}
    for i, (a, b) in enumerate(eps):
        prev = None
        for f in range(a, b + 1):
            z = np.load(f"{folder}/episode_{f:07d}.npz")
            so = z["scene_obs"]
            d = np.zeros(24) if prev is None else so - prev
            prev = so
            for k, v in (("robot_obs", z["robot_obs"]), ("scene_obs", so), ("actions", z["actions"]),
                         ("rel_actions", z["rel_actions"]), ("diff", d)):
                cols[k].append(v)
            cols["frame"].append(f)
            cols["episode"].append(i)
    arrays, names = [pa.array(cols["frame"]), pa.array(cols["episode"])], ["frame", "episode"]
    for k in ("robot_obs", "scene_obs", "actions", "rel_actions", "diff"):
        m = np.stack(cols[k])
        for j in range(m.shape[1]):
            arrays.append(pa.array(m[:, j]))
            names.append(f"{k}_{j}")
    pq.write_table(pa.Table.from_arrays(arrays, names=names), out, compression="zstd")


if __name__ == "__main__":
    main()
