"""The `replay` generator: a built dataset's own actions, executed through exactly the evaluator's path.

A run config's checkpoint path ``replay:<dataset dir>`` (placement = "sampled", the build's
placement seeds) starts each rollout where the episode built under that seed started, and at
every replan "generates" the K = 1 chunk of that episode's stored ``action.substeps`` from the
current control step (no-ops past its end). Everything else is the evaluator's: the env
wrapper and reset, the wait steps, the replanning cadence and executed prefix, the safety
layer and the gripper mode, success read by LIBERO's ``_check_success``. On a training build
it must succeed wherever the episode's source did; a miss is a bug between the builder's and
the evaluator's action paths, not a model error. No network, no image reaches it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from srwm.labeling.sim.env import NOOP_ACTION
from srwm.model.selector import Selection

HEAD_KEYS = ("establish", "preserve", "grasp", "contact", "conjunction", "phase_valid")


class ReplayError(ValueError):
    pass


@dataclass(frozen=True)
class ReplayEpisode:
    dataset_episode: int
    suite: str
    task: int
    placement_seed: int
    success: bool  # the source episode's own outcome at build time
    actions: np.ndarray  # (N, 7) float64 the stored 20 Hz control actions, in order


def read_episodes(root: Path) -> dict[tuple[str, int, int], ReplayEpisode]:
    """(suite, task id, placement seed) -> the expert-pool episode built under it (one per key).

    Only episodes whose window starts at the rollout's frame 0 are replayable from a placement."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from srwm.datasets.schema import frame_columns
    from srwm.datasets.window_meta import read_meta

    meta = read_meta(root)
    tasks = {}
    tpath = root / "meta" / "srwm_tasks.jsonl"
    if not tpath.exists():
        raise ReplayError(f"{root}: no meta/srwm_tasks.jsonl (not an srwm-label dataset?)")
    for line in tpath.read_text().splitlines():
        if line.strip():
            t = json.loads(line)
            tasks[int(t["task_index"])] = (t["suite"], int(t["task_id"]))
    ds = LeRobotDataset(meta["srwm"].get("repo_id", root.name), root=root)
    cols = frame_columns(ds.hf_dataset, ["episode_index", "action.substeps"])
    ep_of_row, sub = np.asarray(cols["episode_index"]).reshape(-1), np.asarray(cols["action.substeps"], np.float64)
    out = {}
    for r in meta["episodes"]:
        if r.get("pool") != "expert" or r.get("placement") != "sampled" or r.get("placement_seed") is None:
            continue
        if int((r.get("window") or {}).get("frame_start", 0)) != 0:
            continue
        e = int(r["dataset_episode"])
        suite, task = tasks[int(r["task_index"])]
        key = (suite, task, int(r["placement_seed"]))
        acts = sub[ep_of_row == e].reshape(-1, sub.shape[-1])
        out[key] = ReplayEpisode(e, suite, task, key[2], bool(r.get("success", True)), acts)
    if not out:
        raise ReplayError(f"{root}: no expert episode from a sampled placement to replay")
    return out


class ReplayModel:
    """Stands in for a WorldModel in `eval.rollout`: encode / generate / score / repair of one replan."""

    def __init__(self, root: Path, chunk_len: int, num_segments: int):
        self.root, self.H, self.J = Path(root), chunk_len, num_segments
        self.episodes = read_episodes(self.root)
        self.actions: np.ndarray | None = None
        self.t = 0

    # --- the rollout's hooks ------------------------------------------------------------------
    def begin(self, suite: str, task: int, placement_seed: int | None) -> None:
        if placement_seed is None:
            raise ReplayError("a replay starts from the dataset episode's own sampled placement "
                              "(run config placement = 'sampled'), not from an official init")
        ep = self.episodes.get((suite, task, int(placement_seed)))
        if ep is None:
            have = sorted(s for (su, t, s) in self.episodes if (su, t) == (suite, task))
            raise ReplayError(f"{self.root}: no expert episode of {suite} task {task} under placement seed "
                              f"{placement_seed} (seeds built: {have})")
        self.actions, self.t = ep.actions, 0

    def seek(self, t: int) -> None:
        self.t = int(t)

    # --- the WorldModel calls the rollout makes -------------------------------------------------
    def eval(self):
        return self

    def encode(self, inputs):
        return None

    def chunk(self) -> np.ndarray:
        """(H, 7) the stored actions from the current step, no-ops past the episode's end."""
        a = self.actions[self.t:self.t + self.H]
        if len(a) < self.H:
            a = np.concatenate([a, np.repeat(NOOP_ACTION[None], self.H - len(a), 0)])
        return a

    def generate(self, enc, num_candidates: int = 1, steps=None, seeds=None, prefix=None, prefix_mask=None, noise_scale=1.0):
        return torch.from_numpy(self.chunk())[None, None].expand(1, num_candidates, -1, -1).clone()

    def repair(self, enc, chunk, violation_segment, num_candidates: int = 1, steps=None, seeds=None, noise_scale=1.0):
        return self.generate(enc, num_candidates)

    def score(self, enc, actions, leaf_mask=None):
        return unscored(actions.shape[1], self.J)


def unscored(k: int, J: int):
    """What a stand-in with no world model "scores" its k candidates: (Selection with score 0 and no predicted
    violation (J), heads of zeros, None), the shapes the rollout's log reads."""
    z = torch.zeros(1, k)
    sel = Selection(z, z.clone(), torch.full((1, k), J, dtype=torch.long), torch.zeros(1, dtype=torch.long))
    heads = {key: torch.zeros(1, k, J) for key in HEAD_KEYS}
    heads["phase"] = torch.zeros(1, k, J, 1)
    return sel, heads, None


def open_replay(root: str) -> tuple[ReplayModel, object, int, str]:
    """`replay:<dataset dir>` -> (the model that replays it, a `cpu` config carrying the dataset's H and J,
    the stored image size to render at, the records' tag); ``eval.policy`` wraps them in a Generator."""
    from srwm.datasets.window_meta import read_meta
    from srwm.timebase import TimeBase
    from srwm.model.config import cpu_config

    path = Path(root)
    if not (path / "meta").is_dir():
        raise ReplayError(f"replay:{root}: not a built dataset (no meta/)")
    meta = read_meta(path)
    tb, _ = TimeBase.of_dataset(path, meta["srwm"])
    H, J = tb.chunk, tb.segments
    cfg = cpu_config()  # only its observation settings are read (image size, history, tokens)
    cfg.time_base = TimeBase(H, J)  # a model's time base counts control steps (stride 1)
    size = int(meta["info"]["features"]["observation.images.image"]["shape"][1])  # render as it was stored
    return ReplayModel(path, H, J), cfg, size, f"replay:{path.resolve()}"


__all__ = ["ReplayModel", "ReplayEpisode", "ReplayError", "read_episodes", "open_replay", "unscored"]
