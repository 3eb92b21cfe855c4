"""The 3D scene (issue 13): blocks, TCP marker and path, and both cameras, drawn by Rerun from the
same MCAP Foxglove reads. Asserted on the .rrd that `rerun mcap convert` writes, with the values
from numpy and the sizes and camera settings from CALVIN's own config files (fixtures/calvin)."""

import re
import subprocess
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

import calvin_numpy as cn
from conftest import FIXTURES, dataset_path
from test_mcap import RERUN, rrd_columns

CALVIN = FIXTURES / "calvin"
COLOURS = ["red", "blue", "pink"]
pytestmark = pytest.mark.skipif(not Path(RERUN).exists(), reason="rerun CLI (pip rerun-sdk) not installed")


def block_sizes(scene):
    """colour -> box size, from the scene's movable_objects and their URDFs."""
    conf = yaml.safe_load((CALVIN / "scenes" / f"calvin_scene_{scene}.yaml").read_text())
    out = {}
    for name, obj in conf["objects"]["movable_objects"].items():
        urdf = (CALVIN / obj["file"]).read_text()
        out[name.split("_")[1]] = [float(x) for x in re.search(r'<box size="([^"]+)"', urdf).group(1).split()]
    return out


def camera(name):
    c = yaml.safe_load((CALVIN / f"camera_{name}.yaml").read_text())
    f = (c["height"] / 2) / np.tan(np.radians(c["fov"]) / 2)
    return c, np.array([[f, 0, (c["width"] - 1) / 2], [0, f, (c["height"] - 1) / 2], [0, 0, 1]])


def first(v):
    while isinstance(v, list) and len(v) == 1:
        v = v[0]
    return v


def rrd_of(mcap, tmp_path):
    rrd = tmp_path / (mcap.stem + ".rrd")
    p = subprocess.run([RERUN, "mcap", "convert", "--application-id", "calvin", str(mcap), "-o", str(rrd)],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    return rrd_columns(rrd)


@pytest.mark.parametrize("name,episode", [("mini_D", "episode_0000070_0000149"), ("mini_ABC", "episode_0000100_0000149"),
                                          ("mini_ABC", "episode_0000150_0000199")])
def test_rerun_draws_blocks_path_tcp_and_cameras_under_world(converted, tmp_path, name, episode):
    out = converted(name)
    cols = rrd_of(out / "mcap" / "training" / f"{episode}.mcap", tmp_path)
    folder = FIXTURES / name / "training"
    a, b = (int(x) for x in episode.split("_")[1:])
    frames = [{**cn.frame(folder, f), "frame": f} for f in range(a, b + 1)]
    eps, scenes = cn.episodes(folder)
    scene = [sc for (s, e), sc in zip(eps, scenes) if s <= a <= e][0]

    # blocks: one voxel each, in its own frame, sized from the URDF, in its colour, centred
    sizes = block_sizes(scene)
    for k, c in enumerate(COLOURS):
        e = cols[f"/scene/{c}_block"]
        assert first(e["CoordinateFrame:frame"]) == f"{c}_block"
        size = np.array(first(e["VoxelGridMap:voxel_size"]))
        assert np.allclose(size, sizes[c], atol=1e-7), (c, size, sizes[c])
        assert np.allclose(first(e["VoxelGridMap:translation"]), -size / 2, atol=1e-7)
        rgba = first(e["VoxelGridMap:colors"]).to_bytes(4, "big")
        assert rgba[3] == 255 and max(range(3), key=lambda i: rgba[i]) == (0 if c != "blue" else 2)
        if c == "pink":
            assert rgba[2] > 150 and rgba[0] > 200

    # the TCP path: every frame's position, once, in world
    path = cols["/scene/tcp_path"]
    assert first(path["CoordinateFrame:frame"]) == "world" and len(path["Points3D:positions"]) == 1
    want = np.array([f["robot_obs"][:3] for f in frames], dtype=np.float32)
    assert np.array(path["Points3D:positions"][0], dtype=np.float32).tobytes() == want.tobytes()

    # the TCP marker: axis triad in frame tcp (x red, y green, z blue)
    tcp = cols["/scene/tcp"]
    assert first(tcp["CoordinateFrame:frame"]) == "tcp"
    pts, rgb = np.array(tcp["Points3D:positions"][0]), tcp["Points3D:colors"][0]
    for axis in range(3):
        on = [i for i, p in enumerate(pts) if p[axis] > 0]
        assert len(on) == 10 and all(rgb[i].to_bytes(4, "big")[axis] == 255 for i in on)

    # block and TCP transforms equal the frame's state (float32 in Rerun)
    tf = cols["/tf"]
    rows = list(zip(tf["message_log_time"], tf["Transform3D:child_frame"], tf["Transform3D:parent_frame"],
                    tf["Transform3D:translation"]))
    by = {}
    for t, child, parent, tr in rows:
        by[(round(t * 30 / 10**9), first(child))] = (first(parent), np.array(tr).reshape(-1))
    for f in frames:
        so = cn.so(f["scene_obs"], scene)
        for k, c in enumerate(COLOURS):
            parent, tr = by[(int(f["frame"]), f"{c}_block")]
            assert parent == "world" and np.allclose(tr, so[6 + 6 * k:9 + 6 * k], atol=1e-6)
        assert np.allclose(by[(int(f["frame"]), "tcp")][1], f["robot_obs"][:3], atol=1e-6)

    # cameras: Pinholes with CALVIN's intrinsics, images on their image planes
    for cam, topic, image in (("static", "/static_camera/calibration", "/rgb_static"),
                              ("gripper", "/gripper_camera/calibration", "/rgb_gripper")):
        conf, k = camera(cam)
        p = cols[topic]
        assert first(p["Pinhole:parent_frame"]) == f"{cam}_camera"
        assert first(p["Pinhole:child_frame"]) == f"{cam}_camera_image_plane"
        assert np.allclose(np.array(first(p["Pinhole:image_from_camera"])).reshape(3, 3).T, k, rtol=1e-6)
        assert first(p["Pinhole:resolution"]) == [conf["width"], conf["height"]]
        assert {first(v) for v in cols[image]["CoordinateFrame:frame"]} == {f"{cam}_camera_image_plane"}

    # depth: a DepthImage under each camera's pinhole (drawn as depth, back-projected in 3D),
    # metres as float32, equal to the npz
    for cam, topic, key in (("static", "/depth_static", "depth_static"), ("gripper", "/depth_gripper", "depth_gripper")):
        d = cols[topic]
        assert {first(v) for v in d["CoordinateFrame:frame"]} == {f"{cam}_camera_image_plane"}
        assert len(d["DepthImage:buffer"]) == len(frames)
        times = [round(t * 30 / 10**9) for t in d["message_log_time"]]
        got = dict(zip(times, d["DepthImage:buffer"]))[a]
        ref = np.load(folder / f"episode_{a:07d}.npz")[key]
        assert np.array(got, dtype=np.uint8).reshape(-1).tobytes() == ref.astype("<f4").tobytes()

    # one tree: every frame any entity uses reaches world through transforms and pinholes
    parent = {}
    for _, child, par, _ in rows:
        parent[first(child)] = first(par)
    for e in cols.values():
        for c, p in zip(e.get("Pinhole:child_frame", []), e.get("Pinhole:parent_frame", [])):
            parent[first(c)] = first(p)
    used = {first(v) for e in cols.values() for v in e.get("CoordinateFrame:frame", []) if v}
    assert {"tcp", "red_block", "static_camera_image_plane", "gripper_camera_image_plane", "world"} <= used
    for fr in used:
        seen = [fr]
        while seen[-1] != "world":
            assert seen[-1] in parent, f"frame {fr} does not reach world: {seen}"
            seen.append(parent[seen[-1]])
            assert len(seen) < 10


def quat_matrix(q):
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def test_the_static_camera_in_the_mcap_reprojects_blocks_onto_their_pixels(tool, tmp_path):
    """CALVIN's own renders: the block's position, through our CameraCalibration and the
    world -> static_camera transform read back from the MCAP, lands on the block's pixels."""
    sample = dataset_path("sim_sample")
    tool("convert", sample, "--out", tmp_path, "--to", "mcap", "--splits", "training", "--quiet")
    mcap = sorted((tmp_path / "mcap" / "training").glob("*.mcap"))[0]
    K, T = None, None
    with open(mcap, "rb") as f:
        r = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        for _, ch, _, m in r.iter_decoded_messages(topics=["/static_camera/calibration", "/tf"]):
            if ch.topic == "/static_camera/calibration":
                K = np.array(m.K).reshape(3, 3)
                assert m.frame_id == "static_camera" and (m.width, m.height) == (200, 200)
            elif T is None:
                t = [x for x in m.transforms if x.child_frame_id == "static_camera"][0]
                assert t.parent_frame_id == "world"
                T = (np.array([t.translation.x, t.translation.y, t.translation.z]),
                     quat_matrix([t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w]))
    assert K is not None and T is not None
    conf, k = camera("static")
    assert np.allclose(K, k) and np.allclose(T[0], conf["look_from"], rtol=0, atol=1e-12)
    # the optical axis points from look_from to look_at (calvin_env's computeViewMatrix)
    f = np.subtract(conf["look_at"], conf["look_from"])
    assert np.allclose(T[1][:, 2], f / np.linalg.norm(f), atol=1e-12)
    folder = sample / "training"
    checked, errors = 0, []
    for f in cn.episodes(folder)[0][0][0] + np.arange(0, 120, 6):
        z = cn.frame(folder, int(f))
        img = np.load(folder / f"episode_{int(f):07d}.npz")["rgb_static"].astype(int)
        so = cn.so(z["scene_obs"], "D")
        red = (img[..., 0] > 150) & (img[..., 1] < 60) & (img[..., 2] < 60)
        if red.sum() < 50:  # hidden by the arm
            continue
        cam = T[1].T @ (so[6:9] - T[0])  # world -> optical frame
        u, v, w = K @ cam
        ys, xs = np.nonzero(red)
        err = np.hypot(u / w - xs.mean(), v / w - ys.mean())
        assert err < 3.0, (f, u / w, v / w, xs.mean(), ys.mean())
        errors.append(err)
        checked += 1
    assert checked >= 5
    print(f"reprojection error over {checked} frames: max {max(errors):.2f} px, mean {np.mean(errors):.2f} px")


def test_one_command_opens_a_recording_with_our_layout(converted, tmp_path):
    """docs/calvin_blueprint.py EPISODE.mcap --rrd: Rerun's own MCAP importer and our blueprint in one
    file (without --rrd the same call spawns the viewer)."""
    import sys
    mcap = converted("mini_D") / "mcap" / "training" / "episode_0000070_0000149.mcap"
    rrd = tmp_path / "laid_out.rrd"
    script = Path(__file__).resolve().parents[2] / "docs" / "calvin_blueprint.py"
    p = subprocess.run([sys.executable, str(script), str(mcap), "--rrd", str(rrd)], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    cols = rrd_columns(rrd)
    # the recording: the same entities `rerun mcap convert` gives
    assert "VoxelGridMap:voxel_size" in cols["/scene/red_block"]
    assert any(k.startswith("/rgb_static") for k in cols)
    printed = subprocess.run([RERUN, "rrd", "print", str(rrd)], capture_output=True, text=True).stdout
    # the layout: a blueprint store of application "calvin" with our eight views
    assert re.search(r"Blueprint,\s*\"calvin\"", printed), printed[:2000]
    views = set(re.findall(r"/view/([0-9a-f-]{36})\b", printed))
    assert len(views) == 8, views
