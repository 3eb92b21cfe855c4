"""The benchmark's baseline (bench/rlds.py): a TFDS GeneratorBasedBuilder written the way CALVIN's
public RLDS builder is (hyy02/calvin_rlds_builder: one example per language annotation, each step's
npz opened with np.load, TFDS encoding the images to PNG and writing the TFRecords on one core), with
the features of `calvin-tool convert --to rlds` and their flags set right, so that both write the
same dataset. The data folder is $CALVIN_RLDS_BENCH_DATA (a CALVIN root), the splits
$CALVIN_RLDS_BENCH_SPLITS (default training,validation)."""
import os

import numpy as np
import tensorflow_datasets as tfds


class CalvinBaseline(tfds.core.GeneratorBasedBuilder):
    VERSION = tfds.core.Version("1.0.0")
    RELEASE_NOTES = {"1.0.0": "Baseline for bench/rlds.py."}

    def _info(self):
        F = tfds.features
        vec = lambda n: F.Tensor(shape=(n,), dtype=np.float32)  # noqa: E731
        return self.dataset_info_from_configs(features=F.FeaturesDict({
            "steps": F.Dataset({
                "observation": F.FeaturesDict({
                    "rgb_static": F.Image(shape=(200, 200, 3), dtype=np.uint8, encoding_format="png"),
                    "rgb_gripper": F.Image(shape=(84, 84, 3), dtype=np.uint8, encoding_format="png"),
                    "state": vec(15),
                    "scene_obs": vec(24),
                }),
                "action": vec(7),
                "abs_action": vec(7),
                "language_instruction": F.Text(),
                "language_embedding": vec(384),
                "reward": F.Scalar(dtype=np.float32),
                "discount": F.Scalar(dtype=np.float32),
                "is_first": F.Scalar(dtype=np.bool_),
                "is_last": F.Scalar(dtype=np.bool_),
                "is_terminal": F.Scalar(dtype=np.bool_),
            }),
            "episode_metadata": F.FeaturesDict({
                "split": F.Text(), "scene": F.Text(), "task": F.Text(),
                "first_frame": F.Scalar(dtype=np.int64), "last_frame": F.Scalar(dtype=np.int64),
                "annotation": F.Scalar(dtype=np.int64),
            }),
        }))

    def _split_generators(self, dl_manager):
        root = os.environ["CALVIN_RLDS_BENCH_DATA"]
        wanted = os.environ.get("CALVIN_RLDS_BENCH_SPLITS", "training,validation").split(",")
        return {name: self._generate_examples(os.path.join(root, split))
                for split, name in (("training", "train"), ("validation", "val"))
                if split in wanted and os.path.exists(os.path.join(root, split, "lang_annotations", "auto_lang_ann.npy"))}

    def _generate_examples(self, path):
        ann = np.load(os.path.join(path, "lang_annotations", "auto_lang_ann.npy"), allow_pickle=True).item()
        split = os.path.basename(path)
        for i, (start, end) in enumerate(ann["info"]["indx"]):
            emb = np.asarray(ann["language"]["emb"][i], dtype=np.float32).reshape(-1)
            steps = []
            last = int(end) - 1
            for f in range(int(start), last + 1):
                z = np.load(os.path.join(path, f"episode_{f:07d}.npz"))
                steps.append({
                    "observation": {
                        "rgb_static": z["rgb_static"],
                        "rgb_gripper": z["rgb_gripper"],
                        "state": z["robot_obs"].astype(np.float32),
                        "scene_obs": z["scene_obs"].astype(np.float32),
                    },
                    "action": z["rel_actions"].astype(np.float32),
                    "abs_action": z["actions"].astype(np.float32),
                    "language_instruction": ann["language"]["ann"][i],
                    "language_embedding": emb,
                    "reward": float(f == last),
                    "discount": 1.0,
                    "is_first": f == int(start),
                    "is_last": f == last,
                    "is_terminal": f == last,
                })
            yield str(i), {"steps": steps, "episode_metadata": {
                "split": split, "scene": "D", "task": ann["language"]["task"][i],
                "first_frame": int(start), "last_frame": last, "annotation": i}}
