"""calvin-tool's training outputs as numpy datasets: memory-mapped, read as they are on disk.

    Windows(out, split="training", kind="labeled")   windows' tensors: (x [T, F] float32, label, row)
    FewShot(out, n=1, seed=0).ids                    split's N-shot window ids (for Windows(ids=...))
    Frames(out, split).windows(length, stride)       windows of any length drawn from frames.npy
    Frames(out, split).labeled(length)               windows ending where each annotation ends

`out` is the OUT folder of `calvin-tool windows` (and `stats`, `split`). Nothing here needs more
than numpy: the index rows come from `<kind>_index.npy`, the frames from `frames.npy`, both written
by `windows` beside the tensors. Datasets open their memmaps lazily in the process that reads them
(a DataLoader worker opens its own) and pickle without them. docs/training.md.
"""

import json
import os
from pathlib import Path

import numpy as np

__all__ = ["Windows", "FewShot", "Frames", "FrameWindows", "OutputError", "NORMALIZE", "EPS"]

#: Added to the scale so that a constant feature stays 0 (LeRobot's convention).
EPS = 1e-8
NORMALIZE = (None, "mean_std", "q01_q99")
#: The thesis's 36-feature input, by the group names of features.json.
THESIS = ("tcp", "rel_action6", "scene_diff")


class OutputError(ValueError):
    """A calvin-tool output is missing, or does not fit the rest: says which file and what to run."""


class ArgumentError(ValueError):
    """An argument of the caller's is not one these readers take (not a problem of the files)."""


# What a hostile or damaged output can make numpy, json and indexing raise.
_DAMAGE = (IndexError, KeyError, TypeError, ValueError, RecursionError, AttributeError, OverflowError,
           MemoryError, OSError)


def _reads(what):
    """Constructors that read an output: whatever its files make go wrong is an OutputError naming
    the output (and the file being read, where known), never a raw IndexError or RecursionError.
    The caller's own mistakes (ArgumentError) pass through."""
    import functools

    def wrap(init):
        @functools.wraps(init)
        def guarded(self, out, *args, **kw):
            self._reading = None
            try:
                init(self, out, *args, **kw)
            except (OutputError, ArgumentError):
                raise
            except _DAMAGE as e:
                seen = f", reading {self._reading}" if self._reading else ""
                raise OutputError(f"{Path(out) / what}: not a readable calvin-tool output ({type(e).__name__}"
                                  f"{seen}: {e}); rerun the calvin-tool command that wrote it") from None
        return guarded
    return wrap


def _load_json(path, fix):
    path = Path(path)
    if not path.is_file():
        raise OutputError(f"{path}: not found; {fix}")
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError, RecursionError) as e:
        raise OutputError(f"{path}: unreadable ({type(e).__name__}: {e}); {fix}") from None
    if not isinstance(doc, dict):
        raise OutputError(f"{path}: holds a JSON {type(doc).__name__}, not the object calvin-tool writes; {fix}")
    return doc


def _load_npy(owner, path):
    """np.load of an index or label file (never a pickle), the file noted for errors."""
    owner._reading = path
    return np.load(path, allow_pickle=False)


def _windows_doc(out):
    fix = f"run `calvin-tool windows DATASET --out {out}` first"
    doc = _load_json(Path(out) / "windows" / "features.json", fix)
    for key in ("features", "index_columns", "split_fingerprints", "group_columns", "tasks"):
        if key not in doc:
            raise OutputError(
                f"{Path(out) / 'windows' / 'features.json'}: has no {key!r}: written by an older "
                f"calvin-tool; {fix} with this version")
    return doc


def _columns(doc, features, path):
    """Indices into the stored feature axis for `features`: names, group names of features.json
    (ro, so, rso, tcp, ...), or "thesis" (its 36-feature set). None: every stored feature."""
    names = [f["name"] for f in doc["features"]]
    if features is None:
        return list(range(len(names)))
    if isinstance(features, str):
        features = [features]
    sets = {k.lower(): v for k, v in doc["group_columns"].items()}
    sets["thesis"] = [c for g in THESIS for c in sets[g]]
    pos = {n: i for i, n in enumerate(names)}
    cols = []
    for item in features:
        if item in pos:
            cols.append(pos[item])
            continue
        key = str(item).lower()
        if key not in sets:
            raise OutputError(
                f"{path}: no feature or group {item!r}; the stored features are {', '.join(names)} "
                f"and the groups {', '.join(sorted(sets))}")
        missing = [c for c in sets[key] if c not in pos]
        if missing:
            raise OutputError(
                f"{path}: group {item!r} needs {', '.join(missing[:4])}{' ...' if len(missing) > 4 else ''}, "
                f"which these windows do not hold (written with --features {','.join(doc.get('groups', []))}); "
                f"rerun `calvin-tool windows` with --features {key if key != 'thesis' else ','.join(THESIS)}")
        cols.extend(pos[c] for c in sets[key])
    return cols


def _normalizer(out, doc, names, normalize, stats):
    """(mode, shift, scale) with float64 vectors, or None (see _apply)."""
    if normalize not in NORMALIZE:
        raise ArgumentError(f"normalize must be one of {NORMALIZE}, not {normalize!r}")
    if normalize is None:
        return None
    fpath = Path(out) / "windows" / "features.json"
    if doc.get("normalized"):
        raise OutputError(
            f"{fpath}: these windows were normalized by `calvin-tool windows --normalize` already; "
            f"pass normalize=None, or rerun windows without --normalize")
    spath = Path(stats) if stats is not None else Path(out) / "stats.json"
    s = _load_json(spath, f"normalize={normalize!r} needs the training split's stats: run "
                          f"`calvin-tool stats DATASET --out {Path(out)}` (or pass stats=PATH)")
    split = s.get("split")
    want = doc["split_fingerprints"].get(split)
    if s.get("split_fingerprint") is None:
        raise OutputError(f"{spath}: has no split_fingerprint (an older calvin-tool); rerun `calvin-tool stats`")
    if want != s["split_fingerprint"]:
        raise OutputError(
            f"{spath}: computed on another dataset than {fpath} (split {split!r}: fingerprint "
            f"{s['split_fingerprint']} there, {want} for the windows; stats from {s.get('source')}, "
            f"windows from {doc.get('source')}); rerun `calvin-tool stats` on the windows' dataset")
    for key in ("scene_diff", "block_order"):
        if s.get(key) != doc.get(key):
            raise OutputError(
                f"{spath}: {key} {s.get(key)!r} differs from the windows' {doc.get(key)!r} ({fpath}); "
                f"rerun `calvin-tool stats --{key.replace('_', '-')} {doc.get(key)}`")
    cols = s.get("columns", {})
    absent = [n for n in names if n not in cols]
    if absent:
        raise OutputError(f"{spath}: no statistics for {', '.join(absent[:4])} (another feature set); "
                          f"rerun `calvin-tool stats` with this calvin-tool")
    if normalize == "mean_std":
        shift = np.array([cols[n]["mean"] for n in names], np.float64)
        scale = np.array([cols[n]["std"] for n in names], np.float64) + EPS
    else:
        q = [(cols[n]["q01"], cols[n]["q99"]) for n in names]
        if any(v is None for pair in q for v in pair):
            raise OutputError(f"{spath}: has no quantiles (a merged run without values?); rerun `calvin-tool stats`")
        shift = np.array([a for a, _ in q], np.float64)
        scale = np.array([b for _, b in q], np.float64) - shift + EPS
    return normalize, shift, scale


def _apply(x, norm):
    """float32 [.., F] -> float32, computed in float64 and rounded once: exactly numpy's
    ((x - mean) / (std + 1e-8)).astype(np.float32), or (2 * (x - q01) / (q99 - q01 + 1e-8) - 1),
    on stats.json's float64 numbers."""
    if norm is None:
        return x
    mode, shift, scale = norm
    if mode == "mean_std":
        return ((x.astype(np.float64) - shift) / scale).astype(np.float32)
    return (2 * (x.astype(np.float64) - shift) / scale - 1).astype(np.float32)


class _Memmaps:
    """Arrays opened on first use in each process (a forked or spawned worker opens its own)."""

    def __init__(self, paths):
        self._paths = dict(paths)
        self._open = None
        self._pid = None

    def __getitem__(self, key):
        if self._pid != os.getpid():
            self._open, self._pid = {}, os.getpid()
        a = self._open.get(key)
        if a is None:
            a = self._open[key] = np.load(self._paths[key], mmap_mode="r")
        return a

    def __getstate__(self):
        return {"_paths": self._paths, "_open": None, "_pid": None}


def _npy_shape(path, fix):
    path = Path(path)
    if not path.is_file():
        raise OutputError(f"{path}: not found; {fix}")
    try:
        a = np.load(path, mmap_mode="r")  # maps the file; reads only the header
    except (OSError, ValueError) as e:
        raise OutputError(f"{path}: unreadable ({e}); {fix}") from None
    return a.shape, a.dtype


class Windows:
    """Windows written by `calvin-tool windows`: items `(x [T, F] float32, label int64 or -1, row)`.

    `row` is a dict of the window's index (window, split, episode, scene, first_frame,
    last_frame, padded, pad_frames, task_id, task, annotation; -1 / "" where unlabeled).
    """

    @_reads("windows")
    def __init__(self, out, split="training", kind="labeled", features=None, normalize=None,
                 ids=None, stats=None):
        if kind not in ("labeled", "unlabeled"):
            raise ArgumentError(f"kind must be 'labeled' or 'unlabeled', not {kind!r}")
        self.out, self.split, self.kind = Path(out), split, kind
        self.doc = doc = _windows_doc(out)
        base = self.out / "windows" / split
        fix = f"run `calvin-tool windows DATASET --out {self.out}` (split {split!r})"
        if split not in doc["split_fingerprints"]:
            raise OutputError(f"{self.out / 'windows' / 'features.json'}: no split {split!r} "
                              f"(it has {', '.join(doc['split_fingerprints'])})")
        tensor = base / f"{kind}.npy"
        shape, dtype = _npy_shape(tensor, fix)
        if dtype != np.float32 or len(shape) != 3 or shape[2] != len(doc["features"]):
            raise OutputError(f"{tensor}: is {dtype} {shape}, not float32 [N, T, {len(doc['features'])}] "
                              f"as features.json says; rerun `calvin-tool windows`")
        self.length = shape[1]
        index_path = base / f"{kind}_index.npy"
        index = _load_npy(self, index_path) if index_path.is_file() else None
        if index is None or index.shape != (shape[0], len(doc["index_columns"])):
            raise OutputError(f"{index_path}: missing or not [{shape[0]}, {len(doc['index_columns'])}]; {fix}")
        labels_path = base / "labeled_labels.npy"
        if kind == "labeled":
            labels = _load_npy(self, labels_path)
            if labels.shape != (shape[0],):
                raise OutputError(f"{labels_path}: {labels.shape[0]} labels for {shape[0]} windows; {fix}")
        else:
            labels = np.full(shape[0], -1, np.int64)
        self._cols = _columns(doc, features, self.out / "windows" / "features.json")
        self.features = [doc["features"][c]["name"] for c in self._cols]
        self._all = self._cols == list(range(len(doc["features"])))
        self._norm = _normalizer(out, doc, self.features, normalize, stats)
        self.normalize = normalize
        if ids is None:
            ids = np.arange(shape[0], dtype=np.int64)
        else:
            ids = np.asarray(ids, dtype=np.int64).reshape(-1)
            bad = ids[(ids < 0) | (ids >= shape[0])]
            if bad.size:
                raise OutputError(
                    f"{tensor}: window id {int(bad[0])} is beyond its {shape[0]} windows: the ids were "
                    f"drawn from other windows; rerun `calvin-tool split` after `calvin-tool windows`")
        self.ids = ids
        self.index = index[ids]
        self.labels = labels[ids].astype(np.int64)
        self._cols_index = {c: i for i, c in enumerate(doc["index_columns"])}
        self._arrays = _Memmaps({"x": tensor})

    def __len__(self):
        return len(self.ids)

    def window(self, i):
        """The float32 [T, F] tensor of item i (selected features, normalized)."""
        x = self._arrays["x"][self.ids[i]]
        x = np.array(x) if self._all else x[:, self._cols]
        return _apply(x, self._norm)

    def row(self, i):
        r = self.index[i]
        c = self._cols_index
        tid = int(r[c["task_id"]])
        scene = int(r[c["scene"]])
        return {
            "window": int(r[c["window"]]), "split": self.split, "episode": int(r[c["episode"]]),
            "scene": "ABCD"[scene] if 0 <= scene < 4 else "", "first_frame": int(r[c["first_frame"]]),
            "last_frame": int(r[c["last_frame"]]), "padded": bool(r[c["pad_frames"]] > 0),
            "pad_frames": int(r[c["pad_frames"]]), "task_id": tid,
            "task": self.doc["tasks"][tid] if tid >= 0 else "", "annotation": int(r[c["annotation"]]),
        }

    def __getitem__(self, i):
        if not -len(self) <= i < len(self):
            raise IndexError(i)
        i = i % len(self)
        return self.window(i), np.int64(self.labels[i]), self.row(i)

    def __repr__(self):
        return (f"Windows({str(self.out)!r}, split={self.split!r}, kind={self.kind!r}: {len(self)} x "
                f"[{self.length}, {len(self.features)}], normalize={self.normalize!r})")


class FewShot:
    """The N-shot training set `calvin-tool split --n N --seed S` drew: `.ids` for Windows(ids=...)."""

    @_reads("splits")
    def __init__(self, out, n, seed=0):
        path = Path(out) / "splits" / f"fewshot_n{n}_seed{seed}.json"
        doc = _load_json(path, f"run `calvin-tool split DATASET --out {out} --n {n} --seed {seed}`")
        self.path, self.n, self.seed, self.doc = path, n, seed, doc
        self.split = doc.get("split", "training")
        self.ids = np.asarray(doc["window_ids"], dtype=np.int64)
        self.tasks = [w["task"] for w in doc["windows"]]
        self.short_tasks = doc.get("short_tasks", [])
        # The windows these ids index: refuse a split drawn from other windows.
        fdoc = _windows_doc(out)
        have = fdoc["counts"].get(self.split, {}).get("labeled")
        fix = "rerun `calvin-tool split` after `calvin-tool windows`"
        if have is not None and self.ids.size and int(self.ids.max()) >= have:
            raise OutputError(
                f"{path}: window id {int(self.ids.max())} is beyond the {have} labeled {self.split} windows "
                f"of {Path(out) / 'windows'}; {fix}")
        # Within range is not enough: each id must be the window of the annotation it was drawn for.
        index_path = Path(out) / "windows" / self.split / "labeled_index.npy"
        if index_path.is_file() and self.ids.size:
            index = _load_npy(self, index_path)
            col = fdoc["index_columns"].index("annotation")
            for w in doc["windows"]:
                if int(index[w["window_id"], col]) != w["annotation"]:
                    raise OutputError(
                        f"{path}: window {w['window_id']} is annotation {w['annotation']} here but "
                        f"{int(index[w['window_id'], col])} in {index_path}: the split was drawn from "
                        f"other windows; {fix}")

    def windows(self, **kw):
        """Windows(out, split, "labeled", ids=self.ids, **kw)."""
        return Windows(self.path.parent.parent, self.split, "labeled", ids=self.ids, **kw)

    def __len__(self):
        return len(self.ids)

    def __repr__(self):
        return f"FewShot(n={self.n}, seed={self.seed}: {len(self)} windows)"


class Frames:
    """Every frame of a split's recordings (`frames.npy`, features as the windows have them), from
    which windows of any length are drawn on the fly, never across a recording."""

    @_reads("windows")
    def __init__(self, out, split="training", features=None, normalize=None, stats=None):
        self.out, self.split = Path(out), split
        self.doc = doc = _windows_doc(out)
        base = self.out / "windows" / split
        fix = f"run `calvin-tool windows DATASET --out {self.out}` (it writes frames.npy)"
        shape, dtype = _npy_shape(base / "frames.npy", fix)
        if dtype != np.float32 or len(shape) != 2 or shape[1] != len(doc["features"]):
            raise OutputError(f"{base / 'frames.npy'}: is {dtype} {shape}, not float32 [n, {len(doc['features'])}]; {fix}")
        ix = _load_npy(self, base / "frames_index.npy") if (base / "frames_index.npy").is_file() else None
        if ix is None or ix.shape != (shape[0], 2):
            raise OutputError(f"{base / 'frames_index.npy'}: missing or not [{shape[0]}, 2]; {fix}")
        self.frame_ids = ix[:, 1]
        self.episode_of_row = ix[:, 0]
        # Recordings as runs of rows: (episode, first frame id, first row, length).
        cut = np.flatnonzero(np.diff(ix[:, 0]) != 0) + 1
        starts = np.concatenate([[0], cut]).astype(np.int64) if len(ix) else np.zeros(0, np.int64)
        ends = np.concatenate([cut, [len(ix)]]).astype(np.int64) if len(ix) else np.zeros(0, np.int64)
        self.episodes = np.stack([ix[starts, 0], ix[starts, 1], starts, ends - starts], 1) if len(ix) \
            else np.zeros((0, 4), np.int64)
        if len(ix) and np.any(np.diff(ix[:, 1])[np.diff(ix[:, 0]) == 0] != 1):
            raise OutputError(f"{base / 'frames_index.npy'}: frames of a recording are not consecutive; {fix}")
        self._row_of_episode = {int(e): k for k, e in enumerate(self.episodes[:, 0])}
        self._cols = _columns(doc, features, self.out / "windows" / "features.json")
        self.features = [doc["features"][c]["name"] for c in self._cols]
        self._all = self._cols == list(range(len(doc["features"])))
        self._norm = _normalizer(out, doc, self.features, normalize, stats)
        self.normalize = normalize
        self._arrays = _Memmaps({"x": base / "frames.npy"})

    def __len__(self):
        return len(self.frame_ids)

    def rows(self, rows):
        """float32 [len(rows), F]: the given rows of frames.npy (selected features, normalized)."""
        x = self._arrays["x"][rows]
        x = np.array(x) if self._all else x[:, self._cols]
        return _apply(x, self._norm)

    def windows(self, length, stride=None, offset=0, seed=0, keep_tail=False):
        """Windows of `length` frames every `stride` (default: length) frames of each recording,
        starting `offset` frames in; `offset="random"` draws a start offset in [0, stride) per
        recording and epoch from (seed, epoch), never so far in that a recording long enough for
        a window gives none: call `.set_epoch(e)` before each epoch."""
        return FrameWindows(self, length, stride or length, offset, seed, keep_tail)

    def labeled(self, length=None):
        """One window per labeled window of `windows` (one per annotation), `length` frames
        (default: the labeled length of features.json) ending where the annotation ends; padded at
        a recording's start by repeating its first frame. With the windows' length, each equals
        the `windows` tensor of the same annotation."""
        return LabeledFrameWindows(self, length or self.doc["labeled"]["length"])


class FrameWindows:
    """Unlabeled windows drawn from Frames: items `(x [T, F] float32, -1, row)`."""

    def __init__(self, frames, length, stride, offset, seed, keep_tail):
        if length <= 0 or stride <= 0:
            raise ArgumentError("length and stride must be positive")
        if offset != "random" and (not isinstance(offset, (int, np.integer)) or offset < 0):
            raise ArgumentError("offset must be a non-negative int or 'random'")
        self.frames, self.length, self.stride = frames, int(length), int(stride)
        self.offset, self.seed, self.keep_tail = offset, seed, keep_tail
        self.set_epoch(0)

    def set_epoch(self, epoch):
        """The windows of one epoch (the same for one (seed, epoch) in every process)."""
        self.epoch = epoch
        eps = self.frames.episodes
        if self.offset == "random":
            # in [0, stride), and never so far in that a recording long enough for a window loses it
            room = np.maximum(np.minimum(self.stride, eps[:, 3] - self.length + 1), 1)
            offs = np.random.default_rng([int(self.seed), int(epoch)]).integers(0, room)
        else:
            offs = np.full(len(eps), int(self.offset))
        starts = []  # (episode row k, first row of the window, pad frames)
        for k, (_, _, row0, n) in enumerate(eps):
            off = int(offs[k])
            full = (n - off - self.length) // self.stride + 1 if n - off >= self.length else 0
            for j in range(full):
                starts.append((k, row0 + off + j * self.stride, 0))
            covered = off + (full - 1) * self.stride + self.length if full else off
            if self.keep_tail and covered < n:
                s = row0 + off + full * self.stride
                starts.append((k, s, s + self.length - (row0 + n)))
        self._starts = np.array(starts, dtype=np.int64).reshape(-1, 3)

    def __len__(self):
        return len(self._starts)

    def __getitem__(self, i):
        k, s, pad = (int(v) for v in self._starts[i])
        ep, _, row0, n = (int(v) for v in self.frames.episodes[k])
        rows = np.minimum(np.arange(s, s + self.length), row0 + n - 1)  # the tail repeats the last frame
        fids = self.frames.frame_ids
        row = {"episode": ep, "first_frame": int(fids[s]), "last_frame": int(fids[rows[-1]]),
               "pad_frames": pad, "window": int(i)}
        return self.frames.rows(rows), np.int64(-1), row


class LabeledFrameWindows:
    """Labeled windows drawn from Frames: items `(x [T, F] float32, task id, row)`."""

    def __init__(self, frames, length):
        self.frames, self.length = frames, int(length)
        w = Windows(frames.out, frames.split, "labeled")
        self.index, self.labels, self._w = w.index, w.labels, w

    def __len__(self):
        return len(self.index)

    def __getitem__(self, i):
        row = self._w.row(i)
        k = self.frames._row_of_episode[row["episode"]]
        ep, first_id, row0, _ = (int(v) for v in self.frames.episodes[k])
        last = row0 + row["last_frame"] - first_id
        rows = np.maximum(np.arange(last - self.length + 1, last + 1), row0)  # pad with the first frame
        row = dict(row, first_frame=int(self.frames.frame_ids[rows[0]]),
                   pad_frames=int(np.sum(np.arange(last - self.length + 1, last + 1) < row0)))
        row["padded"] = row["pad_frames"] > 0
        return self.frames.rows(rows), np.int64(self.labels[i]), row
