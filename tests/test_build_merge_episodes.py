"""The merge reads each part's meta/episodes with ``build_merge.read_episodes`` (pyarrow, in memory) instead of
LeRobot's ``load_episodes`` (HF's parquet builder over every stats column): the same rows, columns and features,
on a small real LeRobot v3 dataset (no simulator, no video)."""

from __future__ import annotations

import numpy as np


def _dataset(root):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {"observation.state": {"dtype": "float32", "shape": (8,), "names": None},
                "action": {"dtype": "float32", "shape": (7,), "names": None},
                "label.predicate": {"dtype": "float32", "shape": (2, 3), "names": None}}
    ds = LeRobotDataset.create("srwm/episodes_test", fps=10, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for ep, n in enumerate((3, 5)):
        for _ in range(n):
            ds.add_frame({"observation.state": rng.random(8, dtype=np.float32), "action": rng.random(7, dtype=np.float32),
                          "label.predicate": rng.random((2, 3), dtype=np.float32), "task": f"task {ep}"})
        ds.save_episode()
    ds.finalize()
    return root


def test_read_episodes_equals_lerobots_load_episodes(tmp_path):
    from lerobot.datasets.io_utils import load_episodes

    from srwm.datasets.build_merge import read_episodes

    root = _dataset(tmp_path / "ds")
    ours, theirs = read_episodes(root), load_episodes(root)
    assert ours.features == theirs.features and ours.column_names == theirs.column_names
    assert not any(c.startswith("stats/") for c in ours.column_names) and "dataset_to_index" in ours.column_names
    assert ours.to_list() == theirs.to_list() and len(ours) == 2
    assert ours[1]["length"] == 5 and ours[1]["tasks"] == ["task 1"]
