"""calvin-tool's MCAP, read by the tools users use: the Python `mcap` reader with CRC validation, and
`rerun mcap convert` (rerun-sdk), asserted from the .rrd it writes. No viewer or server is started."""

import json
import shutil
import subprocess
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap_ros2.decoder import DecoderFactory

import calvin_numpy as cn

RERUN = shutil.which("rerun") or str(Path(__file__).resolve().parents[2] / ".venv" / "bin" / "rerun")


def test_python_mcap_reader_validates_every_file(converted, dataset):
    out = converted(dataset.name if dataset.name in ("mini_D", "mini_ABC") else "sim_sample")
    files = sorted((out / "mcap").rglob("*.mcap"))
    want = cn.splits(dataset)
    assert len(files) == sum(len(cn.episodes(f)[0]) for f in want.values())
    for path in files:
        with open(path, "rb") as f:
            records = list(StreamReader(f, validate_crcs=True).records)  # chunk and data-section CRCs
        assert records
        with open(path, "rb") as f:
            r = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
            s = r.get_summary()
            meta = {m.name: m.metadata for m in r.iter_metadata()}
            rec = meta["calvin.recording"]
            folder = want[rec["split"]]
            first, last = int(rec["first_frame"]), int(rec["last_frame"])
            n = last - first + 1
            counts = {c.topic: s.statistics.channel_message_counts.get(cid, 0) for cid, c in s.channels.items()}
            for topic in ("/robot_obs", "/scene_obs", "/actions", "/rel_actions", "/tf", "/rgb_static", "/depth_static"):
                assert counts[topic] == n, (path.name, topic)
            got = 0
            for schema, channel, message, ros in r.iter_decoded_messages(topics=["/robot_obs", "/scene_obs"]):
                ref = cn.frame(folder, message.sequence)
                if channel.topic == "/robot_obs":
                    assert list(ros.name)[:3] == ["tcp_pos_x", "tcp_pos_y", "tcp_pos_z"]
                    assert np.array(ros.position).tobytes() == ref["robot_obs"].tobytes()
                else:
                    assert np.array(ros.position).tobytes() == cn.so(ref["scene_obs"], rec["scene"]).tobytes()
                assert message.log_time == message.publish_time == message.sequence * 10**9 // 30
                got += 1
            assert got == 2 * n
            assert s.statistics.message_count == sum(1 for _ in r.iter_messages())
            yaml_att = [a for a in r.iter_attachments() if a.name == "statistics.yaml"]
            if (folder / "statistics.yaml").exists():
                assert yaml_att[0].data == (folder / "statistics.yaml").read_bytes()


def rrd_columns(path):
    """entity path -> column name -> list of values, over all chunks of an .rrd."""
    from rerun.chunk import RrdReader

    cols = defaultdict(lambda: defaultdict(list))
    for ch in RrdReader(str(path)).stream():
        b = ch.to_record_batch()
        for name in b.schema.names:
            col = b.column(name)
            if pa.types.is_timestamp(col.type) or pa.types.is_duration(col.type):
                col = col.cast(pa.int64())
            cols[ch.entity_path][name].extend(col.to_pylist())
    return cols


@pytest.mark.skipif(not Path(RERUN).exists(), reason="rerun CLI (pip rerun-sdk) not installed")
def test_rerun_converts_an_episode_with_transforms_images_text_and_values(converted, tmp_path):
    out = converted("mini_D")
    mcap = out / "mcap" / "training" / "episode_0000070_0000149.mcap"
    rrd = tmp_path / "ep.rrd"
    p = subprocess.run([RERUN, "mcap", "convert", "--application-id", "calvin", str(mcap), "-o", str(rrd)],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    p = subprocess.run([RERUN, "rrd", "verify", str(rrd)], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    cols = rrd_columns(rrd)
    folder = cn.FIXTURES / "mini_D" / "training"
    frames = list(range(70, 150))

    # robot observation values: Scalars with our field names, one row per frame, equal to numpy
    ro = cols["/robot_obs/position"]
    assert ro["SeriesLines:names"][0][:2] == ["tcp_pos_x", "tcp_pos_y"]
    times = ro["message_log_time"]
    assert sorted(times) == [f * 10**9 // 30 for f in frames]
    by_time = dict(zip(times, ro["Scalars:scalars"]))
    for f in frames:
        assert np.array(by_time[f * 10**9 // 30]).tobytes() == cn.frame(folder, f)["robot_obs"].tobytes()

    # TCP transform: Transform3D world -> tcp, translation = robot_obs[0:3]
    tf = cols["/tf"]
    tcp = [(t, tr) for t, child, tr in zip(tf["message_log_time"], tf["Transform3D:child_frame"], tf["Transform3D:translation"])
           if child == ["tcp"] or child == "tcp"]
    assert len(tcp) == len(frames)
    for t, tr in tcp:
        f = round(t * 30 / 10**9)
        tr = np.array(tr).reshape(-1)
        assert np.allclose(tr, cn.frame(folder, f)["robot_obs"][:3], rtol=0, atol=1e-6)  # Rerun stores f32

    # static camera: an Image per frame whose buffer is the npz's rgb_static
    img = cols["/rgb_static"]
    assert len(img["Image:buffer"]) == len(frames)
    first = dict(zip(img["message_log_time"], img["Image:buffer"]))[70 * 10**9 // 30]
    ref = np.load(folder / "episode_0000070.npz")["rgb_static"]
    assert np.array(first, dtype=np.uint8).reshape(-1).tobytes() == ref.tobytes()

    # language: a TextLog at each annotation's first frame
    lang = cn.load_obj(folder / "lang_annotations" / "auto_lang_ann.npy")
    texts = cols["/language"]["TextLog:text"]
    texts = [t[0] if isinstance(t, list) else t for t in texts]
    want = [(int(s), task, ann) for (s, e), task, ann in zip(lang["info"]["indx"], lang["language"]["task"], lang["language"]["ann"])
            if 70 <= s <= 149]
    assert len(texts) == len(want) >= 3
    for (s, task, ann), text in zip(sorted(want), texts):
        assert task in text and ann in text


@pytest.mark.parametrize("flags,window", [([], 8 << 20), (["--mcap-zstd-level", "3"], 2 << 20)])
def test_zstd_chunks_have_the_chunk_as_window_and_decode_exactly(tool, tmp_path, flags, window):
    """docs/mcap.md "Compression": the default's zstd frames declare the whole 8 MiB chunk as their
    window, an explicit level keeps zstd's own (level 3: 2 MiB), and every chunk decodes with a stock
    zstd (zstandard's libzstd, not ours) to the bytes the MCAP reader checks against the chunk's CRC.
    The default (level 1, 2^17 hash table) is smaller than level 1 on the sim sample's renders."""
    import zlib
    import zstandard
    from mcap.records import Chunk
    from conftest import dataset_path

    def chunks(out):
        for path in sorted((out / "mcap").rglob("*.mcap")):
            with open(path, "rb") as f:
                yield from (r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk))

    src = dataset_path("sim_sample")
    tool("convert", src, "--out", tmp_path / "a", "--to", "mcap", "--quiet", *flags)
    got = list(chunks(tmp_path / "a"))
    assert got and {c.compression for c in got} == {"zstd"}
    for c in got:
        assert zstandard.get_frame_parameters(c.data).window_size == window
        data = zstandard.ZstdDecompressor().decompress(c.data, max_output_size=c.uncompressed_size)
        assert len(data) == c.uncompressed_size and zlib.crc32(data) == c.uncompressed_crc
    if not flags:
        tool("convert", src, "--out", tmp_path / "l1", "--to", "mcap", "--quiet", "--mcap-zstd-level", "1")
        size = lambda out: sum(len(c.data) for c in chunks(out))  # noqa: E731
        assert size(tmp_path / "a") < size(tmp_path / "l1")


@pytest.mark.parametrize("flags,want", [(["--mcap-compression", "lz4"], "lz4"), (["--mcap-compression", "none"], ""),
                                        (["--mcap-zstd-level", "19"], "zstd")])
def test_mcap_compression_choices_read_back_exactly(tool, tmp_path, flags, want):
    import pyarrow.parquet as pq
    from mcap.records import Chunk

    d = cn.FIXTURES / "mini_D"
    tool("convert", d, "--out", tmp_path / "a", "--to", "mcap", "--quiet", *flags)
    files = sorted((tmp_path / "a" / "mcap").rglob("*.mcap"))
    assert len(files) == 5
    for path in files:
        with open(path, "rb") as f:
            assert list(StreamReader(f, validate_crcs=True).records)  # decompressed, CRCs checked
        with open(path, "rb") as f:
            chunks = [r for r in StreamReader(f, validate_crcs=True, emit_chunks=True).records if isinstance(r, Chunk)]
        assert chunks and {c.compression for c in chunks} == {want}, path.name
    # our MCAP source reads every choice back into the npz path's exact Parquet rows
    tool("convert", tmp_path / "a" / "mcap", "--out", tmp_path / "b", "--to", "parquet", "--quiet")
    tool("convert", d, "--out", tmp_path / "c", "--to", "parquet", "--quiet")
    for split in ("training", "validation"):
        b = pq.read_table(tmp_path / "b" / "parquet" / "frames" / f"split={split}")
        c = pq.read_table(tmp_path / "c" / "parquet" / "frames" / f"split={split}")
        assert b.num_rows == c.num_rows > 0 and b.equals(c), split


def test_tactile_planes_are_the_npz_halves_pixel_for_pixel(tool, tmp_path):
    """--tactile splits CALVIN's (H, W, 6) rgb_tactile and (H, W, 2) depth_tactile into one
    RawImage per sensor: each must be its half of numpy's array, byte for byte, every frame."""
    from mcap_protobuf.decoder import DecoderFactory

    d = cn.FIXTURES / "mini_D"
    tool("convert", d, "--out", tmp_path / "o", "--to", "mcap", "--tactile", "--quiet")
    topics = {"/tactile/rgb_0": ("rgb_tactile", slice(0, 3)), "/tactile/rgb_1": ("rgb_tactile", slice(3, 6)),
              "/tactile/depth_0": ("depth_tactile", slice(0, 1)), "/tactile/depth_1": ("depth_tactile", slice(1, 2))}
    seen = 0
    for path in sorted((tmp_path / "o" / "mcap").rglob("*.mcap")):
        split = path.parent.name
        with open(path, "rb") as f:
            for _, ch, msg, img in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                    topics=list(topics)):
                key, half = topics[ch.topic]
                frame = round(msg.log_time * 30 / 10**9)
                want = np.ascontiguousarray(np.load(d / split / f"episode_{frame:07d}.npz")[key][..., half])
                h, w = want.shape[:2]
                assert (img.height, img.width, img.step) == (h, w, w * want.shape[2] * want.itemsize), ch.topic
                assert img.encoding == ("rgb8" if key == "rgb_tactile" else "32FC1")
                assert bytes(img.data) == want.tobytes(), (ch.topic, frame)
                seen += 1
    assert seen == 4 * 340  # four planes of every frame of both splits
