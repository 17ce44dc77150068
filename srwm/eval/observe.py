"""What the model observes in closed loop, and nothing else.

`Observer` renders both cameras exactly as the dataset builder stores them (the
labeler's `FrameRenderer`: same env factory, same render settings, rotated 180
degrees), reads proprioception as `observation.state`, and keeps the history
frames one segment (`segment_len` control steps) apart, as the training windows
do. `model_inputs` turns a history into `ModelInputs` through `prepare_images`,
with the benchmark task language as the instruction. Simulator predicates, poses
and masks never enter, except oracle / corrupted segmentation masks when the run
registers that mask condition (then as `proposals`, the model's mask-prior input).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np


@dataclass
class Observation:
    step: int  # control step after the wait steps
    images: np.ndarray  # (V, S, S, 3) uint8, dataset orientation
    state: np.ndarray  # (8,) float32 observation.state
    masks: np.ndarray | None = None  # (V, Pn, Hm, Wm) float32 mask proposals (oracle / corrupt only)
    stale: bool = False


class Observer:
    """Renders observations of `env` (an env from `make_build_env`) with the dataset's renderer."""

    def __init__(self, env, spec, cameras, render_size: int, mask_condition: str = "none",
                 mask_size: int = 16, max_proposals: int = 8, corruption: float = 0.3, seed: int = 0):
        from srwm.labeling.sim.render import FrameRenderer
        from srwm.vocab import MAX_LEAVES

        self.renderer = FrameRenderer(env, spec, cameras, render_size, MAX_LEAVES)
        self.env, self.cameras, self.size = env, list(cameras), render_size
        self.mask_condition, self.mask_size, self.max_proposals = mask_condition, mask_size, max_proposals
        self.corruption = corruption
        self.rng = np.random.default_rng(seed)
        self.render_seconds = 0.0
        self.renders = 0
        self._last: tuple[bytes, np.ndarray] | None = None
        self._entity_geoms = self._object_geoms(spec) if mask_condition != "none" else None

    def observe(self, step: int) -> Observation:
        t0 = time.perf_counter()
        # after mj_step the kinematics (xpos, site_xpos) still belong to the pre-step qpos; the
        # dataset renders restored states after mj_forward, so recompute them the same way
        # (mj_forward derives quantities only: the next step's physics is unchanged)
        self.renderer.sim.forward()
        imgs = np.stack([self.renderer.render(c) for c in self.cameras])
        state = self.renderer.robot_state()
        masks = self._masks() if self._entity_geoms is not None else None
        self.render_seconds += time.perf_counter() - t0
        self.renders += 1
        # stale: the pictures did not change although the scene moved (qpos by more than 0.1 mm / mrad)
        qpos = np.array(self.renderer._d.qpos, dtype=np.float64)
        key = (imgs.tobytes(), qpos)
        stale = (self._last is not None and key[0] == self._last[0]
                 and float(np.abs(qpos - self._last[1]).max()) > 1e-4)
        self._last = key
        return Observation(step, imgs, state, masks, stale)

    # --- registered mask conditions ------------------------------------------------------------
    def _object_geoms(self, spec) -> list[np.ndarray]:
        m = self.renderer._m
        inner = self.env.env
        roots = [inner.obj_body_id[n] for n in spec.entity_names() if n in inner.obj_body_id][: self.max_proposals]
        owner = {}
        for b in range(m.nbody):
            a = b
            while a > 0 and a not in roots:
                a = int(m.body_parentid[a])
            owner[b] = a if a in roots else -1
        gb = np.asarray(m.geom_bodyid)
        return [np.flatnonzero([owner[int(b)] == r for b in gb]) for r in roots]

    def _masks(self) -> np.ndarray:
        import cv2

        out = np.zeros((len(self.cameras), self.max_proposals, self.mask_size, self.mask_size), np.float32)
        for v, cam in enumerate(self.cameras):
            seg = self.renderer.sim.render(width=self.size, height=self.size, camera_name=cam, segmentation=True)
            seg = np.ascontiguousarray(seg[::-1, ::-1])
            geom = np.where(seg[..., 0] == 5, seg[..., 1], -1)  # mjOBJ_GEOM
            for p, ids in enumerate(self._entity_geoms):
                mk = np.isin(geom, ids).astype(np.float32)
                mk = cv2.resize(mk, (self.mask_size, self.mask_size), interpolation=cv2.INTER_AREA)
                out[v, p] = (mk > 0.25).astype(np.float32)
        if self.mask_condition == "corrupt":  # flip pixels of the real proposals only (padding stays absent)
            n = len(self._entity_geoms)
            flip = self.rng.random(out[:, :n].shape) < self.corruption
            out[:, :n] = np.where(flip, 1.0 - out[:, :n], out[:, :n])
        return out


class History:
    """The last T observations, one segment apart, and the actions executed between them."""

    def __init__(self, frames: int, segment_len: int):
        self.T, self.seg = frames, segment_len
        self.obs: dict[int, Observation] = {}
        self.actions: dict[int, np.ndarray] = {}  # control step -> executed action (7,)

    def needed_steps(self, t: int) -> list[int]:
        """Steps whose observations a replan at step t reads: t - seg * (T-1), ..., t."""
        return [t - self.seg * i for i in range(self.T - 1, -1, -1)]

    def add_obs(self, o: Observation) -> None:
        self.obs[o.step] = o

    def add_action(self, step: int, a: np.ndarray) -> None:
        self.actions[step] = np.asarray(a, dtype=np.float32)

    def window(self, t: int) -> tuple[list[Observation], np.ndarray]:
        """-> T observations (oldest first; steps before the first rendered one repeat it) and
        past actions (T-1, seg, 7) between them (no-op where nothing was executed)."""
        from srwm.labeling.sim.env import NOOP_ACTION

        steps = self.needed_steps(t)
        first = min(self.obs)
        obs = [self.obs[max(s, first)] for s in steps]
        past = np.zeros((self.T - 1, self.seg, 7), np.float32)
        for i, s in enumerate(steps[:-1]):
            for j in range(self.seg):
                past[i, j] = self.actions.get(s + j, NOOP_ACTION)
        # drop what no later replan can read
        keep = min(steps)
        self.obs = {k: v for k, v in self.obs.items() if k >= keep or k == first}
        self.actions = {k: v for k, v in self.actions.items() if k >= keep}
        return obs, past


def model_inputs(obs: list[Observation], past_actions: np.ndarray, instruction: str, vocabulary, config,
                 n_leaves: int):
    """T observations -> ModelInputs with B = 1 (images (1, T, V, 3, S, S) uint8, state (1, T, 8)).

    ``leaf_mask`` (1, L) marks the task's real goal leaves: task structure read from the
    BDDL goal, like the instruction (the training windows pass the same), not simulator state."""
    import torch

    from srwm.inputs import ModelInputs, prepare_images

    size = config.backbone.image_size
    images = prepare_images(np.stack([o.images for o in obs]), size)[None]
    state = torch.from_numpy(np.stack([o.state for o in obs]).astype(np.float32))[None]
    ids, mask = vocabulary.encode([instruction], config.instruction.max_tokens)
    inp = ModelInputs(images=images, state=state, instruction_ids=ids, instruction_mask=mask,
                      past_actions=torch.from_numpy(past_actions)[None],
                      leaf_mask=(torch.arange(config.max_leaves) < n_leaves)[None])
    if obs[-1].masks is not None:
        props = torch.from_numpy(np.stack([o.masks for o in obs]))[None]  # (1, T, V, Pn, Hm, Wm)
        inp.proposals = props
        inp.proposal_mask = props.flatten(-2).amax(-1) > 0
    return inp


__all__ = ["Observation", "Observer", "History", "model_inputs"]
