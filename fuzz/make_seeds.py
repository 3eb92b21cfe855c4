"""Seed corpora for the fuzz targets, from the numpy-written fixtures and a real convert of
mini_D (fuzz/corpus/<target>/, not committed). Usage: python3 fuzz/make_seeds.py CALVIN_TOOL"""
import shutil
import struct
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
FIX = HERE.parent / "fixtures"
tool = sys.argv[1]
corpus = HERE / "corpus"
shutil.rmtree(corpus, ignore_errors=True)


def put(target, name, data):
    d = corpus / target
    d.mkdir(parents=True, exist_ok=True)
    (d / name).write_bytes(data)


n = 0
for npz in sorted(FIX.rglob("episode_*.npz"))[::7]:
    n += 1
    data = npz.read_bytes()
    put("npz", f"{n}-{npz.name}", data)
    try:
        with zipfile.ZipFile(npz) as z:
            for m in z.namelist():
                put("npy", f"{n}-{m}", z.read(m)[:4096])
    except zipfile.BadZipFile:
        pass
for side in sorted(FIX.rglob("*.npy")):
    name = "-".join(side.relative_to(FIX).parts)
    data = side.read_bytes()
    if len(data) < 1 << 20:
        put("side_files", name, data)
        hl = 10 + int.from_bytes(data[8:10], "little") if data[:6] == b"\x93NUMPY" else 0
        if b"'|O'" in data[:hl]:
            put("pickle", name, data[hl:])
for y in sorted(FIX.rglob("statistics.yaml"))[:4]:
    put("statistics_yaml", "-".join(y.relative_to(FIX).parts), y.read_bytes())

with tempfile.TemporaryDirectory() as t:
    out = Path(t) / "out"
    subprocess.run([tool, "convert", str(FIX / "mini_D"), "--out", str(out), "--images", "none", "--quiet"], check=True)
    for m in sorted(out.rglob("*.mcap")):
        put("mcap_source", m.name, m.read_bytes())
    eps = (out / "parquet" / "episodes.parquet").read_bytes()
    for part in sorted((out / "parquet" / "frames").rglob("*.parquet")):
        put("parquet_source", part.parent.name, struct.pack("<I", len(eps)) + eps + part.read_bytes())
    # A sharded windows run: the .npy tables `merge` reads from each shard.
    shards = Path(t) / "shards"
    for i in range(2):
        subprocess.run([tool, "windows", str(FIX / "mini_D"), "--out", str(shards), "--num-shards", "2",
                        "--shard-index", str(i), "--unlabeled-len", "32", "--stride", "32", "--quiet"], check=True)
    for npy in sorted(shards.rglob("*.npy")):
        if npy.stat().st_size < 1 << 20:
            put("merge_npy", "-".join(npy.relative_to(shards).parts), npy.read_bytes())
# Small CALVIN archives (a split's side files and three frames) as Python's zipfile writes them:
# deflated, stored, forced zip64, to an unseekable stream (data descriptors), and truncated.
import io


class Unseekable(io.RawIOBase):
    def __init__(self):
        self.buf = bytearray()

    def writable(self):
        return True

    def write(self, b):
        self.buf += b
        return len(b)


split = FIX / "mini_D" / "validation"
members = [split / "ep_start_end_ids.npy", split / "ep_lens.npy"] + sorted(split.glob("episode_*.npz"))[:3]
for kind in ("deflated", "stored", "zip64", "stream"):
    sink = Unseekable() if kind == "stream" else io.BytesIO()
    method = zipfile.ZIP_STORED if kind == "stored" else zipfile.ZIP_DEFLATED
    with zipfile.ZipFile(sink, "w", method) as z:
        for p in members:
            with z.open(f"task_D_D/validation/{p.name}", "w", force_zip64=kind == "zip64") as w:
                w.write(p.read_bytes())
    data = bytes(sink.buf) if kind == "stream" else sink.getvalue()
    for target in ("zip_archive", "zip_stream"):
        put(target, f"{kind}.zip", data)
        put(target, f"{kind}-cut.zip", data[: len(data) * 2 // 3])
# Every earlier finding is a seed too: the smoke run replays them under AddressSanitizer.
for reg in sorted((HERE / "regressions").glob("*/*")):
    put(reg.parent.name, "regression-" + reg.name, reg.read_bytes())
for d in sorted(corpus.iterdir()):
    print(f"{d.name}: {len(list(d.iterdir()))} seeds", file=sys.stderr)

# A server's answers to range requests (source::http): Content-Range, Content-Type, then a
# multipart/byteranges body as nginx writes it (and as tests/python/range_server.py does).
b = "00000000000000000036"
body = (f"\r\n--{b}\r\nContent-Type: application/zip\r\nContent-Range: bytes 0-3/100\r\n\r\n").encode() + b"PK\x03\x04" + \
    (f"\r\n--{b}\r\nContent-Range: bytes 96-99/100\r\n\r\n").encode() + b"\0\0\0\0" + f"\r\n--{b}--\r\n".encode()
put("http_range", "multipart", f"bytes 0-99/100\nmultipart/byteranges; boundary={b}\n".encode() + body)
put("http_range", "single", b"bytes 1000-1999/*\napplication/zip\n")
