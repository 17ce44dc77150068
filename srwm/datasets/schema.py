"""The dataset schema: feature names, shapes and dtypes, versioned (DESIGN §5).

One place fixes what `datasets.writer` writes and what `datasets.windows` / the trainer
read. Change anything here -> bump `SCHEMA_VERSION`.

Conventions
- Observations follow LeRobot's LIBERO names: `observation.images.image` (agentview),
  `observation.images.image2` (wrist), `observation.state` (8), `action` (7).
  Images are stored rotated by 180 degrees from robosuite's raw OpenGL render, the
  orientation of LeRobot's LIBERO datasets (its env processor applies the same flip).
- `action` is the control action issued at the frame's control step; the dataset fps
  may be below LIBERO's 20 Hz control rate, so `action.substeps` holds all
  `stride = 20 / fps` control actions up to the next frame: replaying them from
  `observation.sim_state` reproduces the episode exactly.
- `mask.action` (1 = the frame's actions may be part of a positive chunk) has no label twin.
- Every `label.X` has a `mask.X` of the same shape (1 = defined). Per-leaf labels have
  `MAX_LEAVES` columns; columns past the task's leaf count are masked.
- Image-space coordinates are continuous pixels of the stored image: (x = column,
  y = row), origin at the top-left corner; boxes are (x0, y0, x1, y1). Binding
  features are keyed by the simulator camera name (`label.target_center.agentview`),
  not the LeRobot image key: LeRobot treats any feature whose name contains "image"
  as a picture when it aggregates statistics across episodes.
"""

from __future__ import annotations

from srwm.vocab import CONTROL_HZ, MAX_LEAVES, PHASES

SCHEMA_VERSION = "1.2"  # 1.1: binding targets keyed by simulator camera name; 1.2: scenes, fixture
# rest flag, mask.action, sampled placements and splits
STATE_DIM = 8
ACTION_DIM = 7

# simulator camera -> LeRobot LIBERO image key
CAMERA_KEYS = {"agentview": "image", "robot0_eye_in_hand": "image2"}
SOURCES = ("expert", "hdf5", "deviation", "policy_rollout")

# Negative types (labeling.negatives; its docstring's table): the constructed four, the expert-driven
# wrong_target / wrong_goal (labeling.negatives_expert), and near_miss (labeling.negatives_nearmiss: the
# policy's own chunk where a policy_rollout episode diverged, beside the expert's from the same state; only
# with source "policy_rollout"). Appended only: a type's index is the training windows' negative_type
NEGATIVE_TYPES = ("segment_shuffle", "reversed_approach_grasp", "cross_trajectory", "release_timing",
                  "wrong_target", "wrong_goal", "near_miss")
#: the types a manifest builds when it names none: the constructed four (builds registered before the
#: expert-driven types keep their hashes; those are asked for by name)
DEFAULT_NEGATIVE_TYPES = NEGATIVE_TYPES[:4]

# name -> (dtype, per-leaf?) for the event labels of labeling.events.EpisodeLabels
_SCALAR_LABELS = {
    "active_leaf": "int64", "contact": "float32", "grasp": "float32", "conjunction": "float32",
    "phase": "int64", "phase_valid": "float32",
}
_LEAF_LABELS = {
    "contact_leaf": "float32", "grasp_leaf": "float32", "predicate": "float32",
    "establish": "float32", "preserve": "float32", "fixture_state": "int64", "fixture_joint": "float32",
}
EVENT_LABELS = {**{k: (v, False) for k, v in _SCALAR_LABELS.items()},
                **{k: (v, True) for k, v in _LEAF_LABELS.items()}}


def binding_names(cameras: list[str]) -> dict[str, tuple[str, tuple[int, ...], tuple[int, ...]]]:
    """Role-binding label name -> (dtype, label shape, mask shape)."""
    L = MAX_LEAVES
    out = {"target_id": ("int64", (L,), (L,)), "goal_id": ("int64", (L,), (L,))}
    for cam in cameras:
        for role in ("target", "goal"):
            out[f"{role}_center.{cam}"] = ("float32", (L, 2), (L,))
            out[f"{role}_box.{cam}"] = ("float32", (L, 4), (L,))
    return out


def features(cameras: list[str], image_size: int, sim_state_dim: int, stride: int,
             use_videos: bool = True) -> dict[str, dict]:
    """LeRobot `features` dict of a dataset with these cameras and padded sim-state length."""
    f: dict[str, dict] = {}
    img = "video" if use_videos else "image"
    for cam in cameras:
        f[f"observation.images.{CAMERA_KEYS[cam]}"] = {
            "dtype": img, "shape": (image_size, image_size, 3), "names": ["height", "width", "channels"]}
    f["observation.state"] = {"dtype": "float32", "shape": (STATE_DIM,), "names": [
        "eef_x", "eef_y", "eef_z", "eef_ax", "eef_ay", "eef_az", "gripper_q0", "gripper_q1"]}
    f["action"] = {"dtype": "float32", "shape": (ACTION_DIM,), "names": [
        "dx", "dy", "dz", "drx", "dry", "drz", "gripper"]}
    f["action.substeps"] = {"dtype": "float32", "shape": (stride, ACTION_DIM), "names": None}
    f["observation.sim_state"] = {"dtype": "float64", "shape": (sim_state_dim,), "names": None}
    f["observation.sim_state_len"] = {"dtype": "int64", "shape": (1,), "names": None}
    leaf_names = [f"leaf{i}" for i in range(MAX_LEAVES)]
    for name, (dtype, per_leaf) in EVENT_LABELS.items():
        shape = (MAX_LEAVES,) if per_leaf else (1,)
        names = leaf_names if per_leaf else None
        f[f"label.{name}"] = {"dtype": dtype, "shape": shape, "names": names}
        f[f"mask.{name}"] = {"dtype": "float32", "shape": shape, "names": names}
    f["label.phase"]["info"] = {"label_schema_version": SCHEMA_VERSION, "vocabulary": list(PHASES)}
    # 1 = fixture_state reads closed / off only by the rest tolerance (LIBERO's strict test fails
    # at the resting value); the predicate label keeps LIBERO's strict semantics
    f["label.fixture_rest"] = {"dtype": "float32", "shape": (MAX_LEAVES,), "names": leaf_names}
    f["mask.fixture_rest"] = {"dtype": "float32", "shape": (MAX_LEAVES,), "names": leaf_names}
    # 1 = this frame's control actions are valid behaviour a positive chunk may hold; 0 = injected
    # deviation steps, or a repair window's context before its corrective suffix
    f["mask.action"] = {"dtype": "float32", "shape": (1,), "names": None}
    for name, (dtype, shape, mshape) in binding_names(list(cameras)).items():
        f[f"label.{name}"] = {"dtype": dtype, "shape": shape, "names": None}
        f[f"mask.{name}"] = {"dtype": "float32", "shape": mshape, "names": None}
    return f


__all__ = ["SCHEMA_VERSION", "CONTROL_HZ", "MAX_LEAVES", "CAMERA_KEYS", "SOURCES", "NEGATIVE_TYPES", "DEFAULT_NEGATIVE_TYPES",
           "EVENT_LABELS", "PHASES", "features", "binding_names"]


def frame_columns(hf, names=None) -> dict:
    """Columns of a LeRobot frame table (`LeRobotDataset.hf_dataset`) as numpy arrays (N, ...), read in
    one batch. `np.asarray(hf.with_format("numpy")[name])` formats a `datasets` 4 column row by row:
    about 5 s per column of a 10k-frame build, 20x the batch read (the training windows read ~60)."""
    names = list(hf.column_names if names is None else names)
    return dict(hf.select_columns(names).with_format("numpy")[:])
