#!/usr/bin/env python3
"""The Python baseline for `calvin-tool convert --to mcap`: what a user's own script does to get the same
recordings. Per frame, `np.load` the npz and read every member the channels need (all ten with --tactile),
encode the same channels as calvin-tool (four sensor_msgs/JointState vectors in CDR, /tf FrameTransforms,
RawImage cameras, depth as sensor_msgs/Image, the 3D scene: block VoxelGrids, TCP marker and path
PointClouds, CameraCalibrations) and write them with the Python `mcap` writer (zstd chunks), one file per
recording. Single process, like most scripts. (Intrinsics and block sizes are placeholders: the
bytes per message, not their values, are what the timing needs.)

    python3 bench/baseline_mcap.py DATASET/training OUT_DIR [--tactile]
"""
import json
import math
import os
import sys

import numpy as np
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.VoxelGrid_pb2 import VoxelGrid
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set
from mcap_ros2._dynamic import serialize_dynamic

HERE = os.path.dirname(os.path.abspath(__file__))
SCHEMAS = os.path.join(HERE, "..", "schemas", "mcap")
CAMERAS = [("/rgb_static", "rgb_static", "static_camera", "rgb8", 3),
           ("/rgb_gripper", "rgb_gripper", "gripper_camera", "rgb8", 3),
           ("/depth_static", "depth_static", "static_camera", "32FC1", 4),
           ("/depth_gripper", "depth_gripper", "gripper_camera", "32FC1", 4)]
SLOTS_D = ("red", "blue", "pink")  # scene D's block slots, by colour


def quat(r, p, y):
    cr, sr, cp, sp, cy, sy = math.cos(r / 2), math.sin(r / 2), math.cos(p / 2), math.sin(p / 2), math.cos(y / 2), math.sin(y / 2)
    return (sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy, cr * cp * cy + sr * sp * sy)


def main():
    folder, out = sys.argv[1], sys.argv[2]
    tactile = "--tactile" in sys.argv[3:]
    os.makedirs(out, exist_ok=True)
    topics = json.load(open(os.path.join(SCHEMAS, "topics.json")))
    js_text = open(os.path.join(SCHEMAS, "sensor_msgs_JointState.msg")).read()
    encode_js = serialize_dynamic("sensor_msgs/msg/JointState", js_text)["sensor_msgs/msg/JointState"]
    img_text = open(os.path.join(SCHEMAS, "sensor_msgs_Image.msg")).read()
    encode_img = serialize_dynamic("sensor_msgs/msg/Image", img_text)["sensor_msgs/msg/Image"]
    vectors = [(v["topic"], v["name"]) for v in topics["vectors"]]
    members = dict(zip(["/robot_obs", "/scene_obs", "/actions", "/rel_actions"],
                       ["robot_obs", "scene_obs", "actions", "rel_actions"]))
    eps = sorted(map(tuple, np.load(f"{folder}/ep_start_end_ids.npy").tolist()))
    for a, b in eps:
        with open(os.path.join(out, f"episode_{a:07d}_{b:07d}.mcap"), "wb") as f:
            w = Writer(f, chunk_size=8 << 20, compression=CompressionType.ZSTD)
            w.start(profile="", library="python baseline")
            w.add_metadata("calvin.recording", {"first_frame": str(a), "last_frame": str(b)})
            js = w.register_schema("sensor_msgs/msg/JointState", "ros2msg", js_text.encode())
            ros_img = w.register_schema("sensor_msgs/msg/Image", "ros2msg", img_text.encode())
            proto = {c: w.register_schema(c.DESCRIPTOR.full_name, "protobuf",
                                          build_file_descriptor_set(c).SerializeToString())
                     for c in (FrameTransforms, Log, RawImage, VoxelGrid, PointCloud, CameraCalibration)}
            ch = {t: w.register_channel(t, "cdr", js) for t, _ in vectors}
            ch["/tf"] = w.register_channel("/tf", "protobuf", proto[FrameTransforms])
            scene = [(f"/scene/{c}_block", VoxelGrid) for c in SLOTS_D] + [
                ("/scene/tcp", PointCloud), ("/scene/tcp_path", PointCloud),
                ("/static_camera/calibration", CameraCalibration), ("/gripper_camera/calibration", CameraCalibration)]
            for t, cls in scene:
                ch[t] = w.register_channel(t, "protobuf", proto[cls])
            cams = CAMERAS + ([("/tactile/rgb_0", "rgb_tactile", "tactile_0", "rgb8", 3),
                               ("/tactile/rgb_1", "rgb_tactile", "tactile_1", "rgb8", 3),
                               ("/tactile/depth_0", "depth_tactile", "tactile_0", "32FC1", 4),
                               ("/tactile/depth_1", "depth_tactile", "tactile_1", "32FC1", 4)] if tactile else [])
            for t, *_ in cams:
                ch[t] = (w.register_channel(t, "cdr", ros_img) if t.startswith("/depth_")
                         else w.register_channel(t, "protobuf", proto[RawImage]))
            # the TCP path goes out at the first frame: a first pass over the state, as calvin-tool does
            path = np.array([np.load(f"{folder}/episode_{fr:07d}.npz")["robot_obs"][:3] for fr in range(a, b + 1)],
                            dtype=np.float32)
            for fr in range(a, b + 1):
                ns = fr * 10**9 // 30
                sec, nsec = divmod(ns, 10**9)
                z = np.load(f"{folder}/episode_{fr:07d}.npz")
                data = {k: z[k] for k in z.files if tactile or "tactile" not in k}
                stamp = {"sec": sec, "nanosec": nsec}
                for t, names in vectors:
                    msg = {"header": {"stamp": stamp, "frame_id": ""}, "name": names,
                           "position": data[members[t]].astype(np.float64).tolist(), "velocity": [], "effort": []}
                    w.add_message(ch[t], ns, encode_js(msg), ns, sequence=fr)
                tf = FrameTransforms()
                ro, so = data["robot_obs"], data["scene_obs"]
                cams_tf = [("static_camera", np.array([2.87, -2.17, 2.56, 0.0, 0.0, 0.0])), ("gripper_camera", np.zeros(6))]
                for child, p in [("tcp", ro[:6])] + [(f"{c}_block", so[6 + 6 * k:12 + 6 * k]) for k, c in enumerate(SLOTS_D)] + cams_tf:
                    t = tf.transforms.add()
                    t.timestamp.FromNanoseconds(ns)
                    t.parent_frame_id, t.child_frame_id = "world", child
                    t.translation.x, t.translation.y, t.translation.z = map(float, p[:3])
                    t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w = quat(*map(float, p[3:6]))
                w.add_message(ch["/tf"], ns, tf.SerializeToString(), ns, sequence=fr)
                if fr == a:
                    for t, cls in scene:
                        m = cls(frame_id=t.split("/")[-1])
                        if cls is PointCloud:
                            pts = path if t.endswith("path") else np.zeros((31, 3), np.float32)
                            m.point_stride = 12
                            m.data = pts.tobytes()
                        elif cls is CameraCalibration:
                            m.width = m.height = 200
                            m.K.extend([1143.0, 0, 99.5, 0, 1143.0, 99.5, 0, 0, 1])
                        else:
                            m.row_count = m.column_count = 1
                            m.data = bytes([230, 25, 25, 255])
                        m.timestamp.FromNanoseconds(ns)
                        w.add_message(ch[t], ns, m.SerializeToString(), ns)
                for t, key, frame_id, enc, bpp in cams:
                    arr = data[key]
                    if key.endswith("tactile"):
                        half = arr.shape[2] // 2
                        arr = arr[:, :, :half] if t.endswith("0") else arr[:, :, half:]
                    if t.startswith("/depth_"):
                        msg = {"header": {"stamp": stamp, "frame_id": frame_id}, "height": arr.shape[0],
                               "width": arr.shape[1], "encoding": enc, "is_bigendian": 0, "step": arr.shape[1] * bpp,
                               "data": np.ascontiguousarray(arr).tobytes()}
                        w.add_message(ch[t], ns, encode_img(msg), ns, sequence=fr)
                        continue
                    img = RawImage(frame_id=frame_id, width=arr.shape[1], height=arr.shape[0], encoding=enc,
                                   step=arr.shape[1] * bpp, data=np.ascontiguousarray(arr).tobytes())
                    img.timestamp.FromNanoseconds(ns)
                    w.add_message(ch[t], ns, img.SerializeToString(), ns, sequence=fr)
            w.finish()


if __name__ == "__main__":
    main()
