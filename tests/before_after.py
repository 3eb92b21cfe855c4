#!/usr/bin/env python3
"""Before/after check for a refactor: two calvin-tool binaries run every output family on the same
inputs, and every file they write must be byte-identical.

    python3 tests/before_after.py BEFORE_BIN AFTER_BIN [--sample DIR] [--work DIR] [--only NAME]

Each binary runs in its own working folder with the same relative OUT names, so that paths written
into outputs are equal; the datasets are given by absolute path. Fields that embed a time or a
machine-specific value are normalised before comparing: the list is NORMALISE below (today: none
is needed; a field that must be added there is named in the report). Families: Parquet; MCAP with
each compression, with --tactile and --images none; LeRobot in both episode layouts, with and
without videos; sharded convert/windows/stats and their merge; --to calvin whole and a
--keys/--frames subset; --skip-bad on a copy of mini_D with a
truncated frame; windows, stats (--calvin-yaml), split; all on fixtures/mini_D and the simulator
sample. `--mcap-decoded` is for a change of MCAP chunk compression (issue 38's zstd window): an
MCAP file that differs must then hold the same records decoded (header, schemas, channels, every
message's channel, times, sequence and bytes, attachments, metadata, statistics; not the chunks'
compressed bytes, their offsets or CRCs), and a manifest.json may differ only in the sizes and
digests of those files. Build BEFORE from the old commit (e.g. `git worktree add /tmp/old OLD && cargo build
--release --manifest-path /tmp/old/Cargo.toml`), AFTER from the new.
"""
import argparse
import filecmp
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SAMPLE = Path(os.environ.get("CALVIN_SIM_SAMPLE", REPO.parent / "shared" / "data" / "calvin_sim_sample"))
# (file name pattern, what it embeds): fields that may differ between two correct runs.
NORMALISE = []


def cases(mini, sample, bad):
    """(name, [argv, ...]): the commands of one case, run in order into the case's folder."""
    c = []
    for name, data in (("D", mini), ("sim", sample)):
        if data is None:
            continue
        c += [
            (f"{name}-parquet", [["convert", data, "--to", "parquet", "--out", "out"]]),
            (f"{name}-mcap-zstd", [["convert", data, "--to", "mcap", "--out", "out"]]),
            (f"{name}-mcap-lz4", [["convert", data, "--to", "mcap", "--mcap-compression", "lz4", "--out", "out"]]),
            (f"{name}-mcap-none", [["convert", data, "--to", "mcap", "--mcap-compression", "none", "--out", "out"]]),
            (f"{name}-mcap-tactile-slices", [["convert", data, "--to", "mcap", "--tactile", "--mcap-max-frames", "16",
                                              "--out", "out"]]),
            (f"{name}-mcap-state", [["convert", data, "--to", "mcap,parquet", "--images", "none", "--out", "out"]]),
            (f"{name}-lerobot-annotations-video", [["convert", data, "--to", "lerobot", "--video-codec", "libx264rgb",
                                                    "--video-pix-fmt", "rgb24", "--video-crf", "0", "--out", "out"]]),
            (f"{name}-lerobot-recordings-state", [["convert", data, "--to", "lerobot", "--lerobot-episodes",
                                                   "recordings", "--images", "none", "--out", "out"]]),
            (f"{name}-lerobot-annotations-state", [["convert", data, "--to", "lerobot", "--images", "none",
                                                    "--out", "out"]]),
            (f"{name}-calvin", [["convert", data, "--to", "calvin", "--out", "whole"],
                                ["convert", data, "--to", "calvin", "--keys", "rgb_static,actions,robot_obs,scene_obs",
                                 "--frames", "annotated", "--out", "subset"]]),
            (f"{name}-training", [["windows", data, "--out", "out", "--unlabeled-len", "32", "--stride", "16"],
                                  ["stats", data, "--out", "out", "--calvin-yaml"],
                                  ["split", data, "--out", "out", "--n", "1", "--n", "2", "--allow-short"]]),
            (f"{name}-shards", [cmd for i in range(3) for cmd in (
                ["convert", data, "--to", "parquet,mcap", "--mcap-max-frames", "20", "--num-shards", "3",
                 "--shard-index", str(i), "--out", "shards"],
                ["windows", data, "--unlabeled-len", "16", "--stride", "8", "--num-shards", "3", "--shard-index",
                 str(i), "--out", "shards"],
                ["stats", data, "--calvin-yaml", "--num-shards", "3", "--shard-index", str(i), "--out", "shards"],
            )] + [["merge", "shards", "--out", "merged"]]),
        ]
    c.append(("D-lerobot-av1", [["convert", mini, "--to", "lerobot", "--out", "out"]]))
    c.append(("bad-skip", [["convert", bad, "--to", "parquet,mcap", "--skip-bad", "--out", "out"],
                           ["windows", bad, "--skip-bad", "--unlabeled-len", "16", "--stride", "16", "--out", "out"],
                           ["stats", bad, "--skip-bad", "--out", "out"]]))
    return c


def run(binary, argv, cwd):
    p = subprocess.run([binary, *map(str, argv), "--quiet"] if argv[0] != "merge" else [binary, *map(str, argv)],
                       cwd=cwd, capture_output=True, text=True)
    return p.returncode, p.stderr


def mcap_records(path):
    """An MCAP file's content as records, decoded: what a reader sees whatever the compression."""
    from mcap.records import (Attachment, Channel, Header, Message, Metadata, Schema, Statistics)
    from mcap.stream_reader import StreamReader

    channels, out = {}, []
    with open(path, "rb") as f:
        for r in StreamReader(f, validate_crcs=True).records:
            if isinstance(r, Channel):
                channels[r.id] = r.topic
            if isinstance(r, Message):
                out.append(("message", channels[r.channel_id], r.log_time, r.publish_time, r.sequence, bytes(r.data)))
            elif isinstance(r, (Header, Schema, Channel, Attachment, Metadata, Statistics)):
                out.append((type(r).__name__, repr(r)))
    return out


def same_decoded(bd, ad, f, differing):
    """With --mcap-decoded: an MCAP file's records, or a manifest with the sizes and digests of the
    `differing` MCAPs taken out, are the same on both sides."""
    if f.endswith(".mcap"):
        return mcap_records(bd / f) == mcap_records(ad / f)
    if f.endswith("manifest.json"):
        import json

        def strip(root):
            m = json.loads((root / f).read_text())
            base = Path(f).parent
            for e in m.get("files", []):
                if str(base / e["path"]) in differing:
                    e.pop("bytes", None)
                    e.pop("xxh3", None)  # a shard's digest of the file, for merge
            return m
        return strip(bd) == strip(ad)
    return False


def tree(root):
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file() and p.name != ".calvin-tool.lock")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("before")
    ap.add_argument("after")
    ap.add_argument("--sample", default=str(SAMPLE))
    ap.add_argument("--work", default=None)
    ap.add_argument("--only", default=None, help="run the cases whose name contains this")
    ap.add_argument("--mcap-decoded", action="store_true",
                    help="MCAP files may differ in their compressed bytes if their records decode the same")
    a = ap.parse_args()
    work = Path(a.work or tempfile.mkdtemp(prefix="calvin-before-after-"))
    mini = REPO / "fixtures" / "mini_D"
    sample = Path(a.sample) if Path(a.sample).is_dir() else None
    if sample is None:
        print(f"before_after: no simulator sample at {a.sample}: its cases are skipped", file=sys.stderr)
    bad = work / "bad_D"
    if not bad.exists():
        shutil.copytree(mini, bad)
        f = bad / "training" / "episode_0000100.npz"
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])  # a truncated download
    failures, compared = [], 0
    for name, cmds in cases(mini, sample, bad):
        if a.only and a.only not in name:
            continue
        roots = {}
        for side, binary in (("before", a.before), ("after", a.after)):
            d = work / name / side
            shutil.rmtree(d, ignore_errors=True)
            d.mkdir(parents=True)
            codes = [run(os.path.abspath(binary), cmd, d) for cmd in cmds]
            roots[side] = (d, codes)
        (bd, bc), (ad, ac) = roots["before"], roots["after"]
        if [c for c, _ in bc] != [c for c, _ in ac]:
            failures.append(f"{name}: exit codes {[c for c, _ in bc]} before, {[c for c, _ in ac]} after")
            continue
        bad_exit = [(cmd, err) for cmd, (c, err) in zip(cmds, bc) if c != 0]
        if bad_exit:
            failures.append(f"{name}: {bad_exit[0][0][0]} failed on both sides: {bad_exit[0][1][-400:]}")
            continue
        tb, ta = tree(bd), tree(ad)
        if tb != ta:
            failures.append(f"{name}: files differ: only before {sorted(set(tb) - set(ta))[:5]}, "
                            f"only after {sorted(set(ta) - set(tb))[:5]}")
            continue
        diff = [f for f in tb if not filecmp.cmp(bd / f, ad / f, shallow=False)]
        compared += len(tb)
        decoded = []
        if a.mcap_decoded:
            mcaps = {f for f in diff if f.endswith(".mcap")}
            decoded = [f for f in diff if same_decoded(bd, ad, f, mcaps)]
            diff = [f for f in diff if f not in decoded]
        if diff:
            failures.append(f"{name}: {len(diff)} of {len(tb)} files differ: {diff[:6]}")
        elif decoded:
            print(f"{name}: {len(tb) - len(decoded)} files byte-identical, {len(decoded)} decode the same")
        else:
            print(f"{name}: {len(tb)} files byte-identical")
    if failures:
        print("\n".join(["before_after: DIFFERENT"] + failures))
        return 1
    print(f"before_after: all {compared} files {'the same' if a.mcap_decoded else 'byte-identical'} (work folder {work})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
