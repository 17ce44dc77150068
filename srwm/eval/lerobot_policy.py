"""A LeRobot policy under srwm-eval: Candidate 0 of a checkpoint `lerobot-train` wrote (issue 25 item 4).

A run config's checkpoint path may be a `lerobot-train` output (its ``checkpoints/last``), a checkpoint step
dir or a ``pretrained_model`` dir whose ``config.json`` is LeRobot's (``"type": "diffusion"``, ``"act"``, ...)
rather than srwm's. `LeRobotModel` stands in for a WorldModel inside ``eval.rollout`` the way
``eval.replay`` does, so everything else is the evaluator's own: the env and its reset, the wait steps, the
renderer and the dataset's image orientation, the safety layer and gripper mode, success read by LIBERO's
``_check_success``, the records, logs and tables. What the policy adds:

- **Inputs.** At each replan the policy sees what `lerobot-train` fed it from the srwm build: each camera as
  ``observation.images.<image|image2>`` (float in [0, 1], (1, n_obs, 3, S, S), the stored orientation) and
  ``observation.state`` (1, n_obs, 8), its ``n_obs_steps`` frames one dataset frame (``stride`` control
  steps) apart, the frames before step 0 repeating frame 0 (as LeRobot's own observation queue fills), and
  the task language as ``task``. Its saved pre- / post-processors normalise them and un-normalise actions.
- **Actions.** ``predict_action_chunk`` gives ``n_action_steps`` actions at the dataset's fps; each is held
  for the ``stride = 20 / fps`` control steps of its frame (an srwm build stores a frame's first control
  action as ``action``), and the replan executes all of them: the policy's own cadence
  (``prefix_steps = n_action_steps * stride``), not the run's ``decision.prefix_steps``, which is SR-WM's.
- **Noise.** The chunk is drawn under ``torch.manual_seed`` of the replan's recorded candidate-0 seed (forked
  RNG), so a diffusion policy's rollouts rerun bit for bit.

Only ``candidate0``: a LeRobot policy has no world model to score, select or repair candidates with.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from srwm.records.checkpoint import CONFIG_NAME, FORMAT, CheckpointError, resolve_pretrained

VARIANT_PREFIX = "lerobot_"  # records' variant: lerobot_diffusion, lerobot_act, ...


def lerobot_config(path: str | Path) -> tuple[Path, dict, dict] | None:
    """(pretrained_model dir, its LeRobot config.json, selection info) when `path` is a LeRobot policy
    checkpoint; None for an srwm checkpoint (its own format) or a path that is neither."""
    try:
        pdir, selection = resolve_pretrained(path)
    except CheckpointError:
        return None
    try:
        meta = json.loads((pdir / CONFIG_NAME).read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if meta.get("format") == FORMAT or "type" not in meta:
        return None
    return pdir, meta, selection


def training_fps(pdir: Path) -> int:
    """The fps of the dataset `lerobot-train` trained on: its ``train_config.json``'s ``dataset.root``."""
    tc = pdir / "train_config.json"
    try:
        root = json.loads(tc.read_text())["dataset"]["root"]
        return int(json.loads((Path(root) / "meta" / "info.json").read_text())["fps"])
    except (OSError, KeyError, TypeError, ValueError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{tc}: cannot read the training dataset's fps through dataset.root ({e}); "
                              "give the run config's checkpoint entry `fps = <the build's fps>`") from None


class LeRobotModel:
    """Stands in for a WorldModel in `eval.rollout`: encode = the policy's batch, generate = its chunk."""

    def __init__(self, policy, preprocessor, postprocessor, cameras: tuple[str, ...], stride: int):
        from srwm.datasets.schema import CAMERA_KEYS

        self.policy, self.pre, self.post, self.stride = policy, preprocessor, postprocessor, stride
        cfg = policy.config
        self.n_obs = int(getattr(cfg, "n_obs_steps", 1))
        self.n_action = int(cfg.n_action_steps)
        keys = [f"observation.images.{CAMERA_KEYS[c]}" for c in cameras]
        want = list(getattr(cfg, "image_features", {}) or {})
        missing = [k for k in want if k not in keys]
        if missing:
            raise CheckpointError(f"the policy reads {missing}, the run renders {keys} (protocol.cameras)")
        self.image_keys = [(v, k) for v, k in enumerate(keys) if k in want]
        self.language = ""

    def eval(self):
        return self

    def begin(self, suite: str, task: int, language: str, placement_seed: int | None) -> None:
        """A rollout starts (``Generator.on_rollout``): its task's language is the policy's `task` input."""
        self.language = language

    def encode(self, inputs):
        """ModelInputs (images (1, T, V, 3, S, S) uint8, state (1, T, 8); T = n_obs_steps) -> the policy's
        batch, normalised by its preprocessor."""
        import torch

        images = inputs.images.float() / 255.0 if inputs.images.dtype == torch.uint8 else inputs.images.float()
        batch = {k: images[:, :, v] for v, k in self.image_keys}
        batch["observation.state"] = inputs.state.float()
        if self.n_obs == 1:  # single-frame policies (ACT) take (B, ...) without a time axis
            batch = {k: t[:, -1] for k, t in batch.items()}
        batch["task"] = [self.language]
        return self.pre(batch)

    def chunk(self, batch, seed: int) -> np.ndarray:
        """(n_action_steps * stride, 7) control actions: the policy's chunk, each action held `stride` steps."""
        import torch

        self.policy.reset()  # empty queues: predict_action_chunk reads the batch we give it
        with torch.random.fork_rng(), torch.no_grad():
            torch.manual_seed(int(seed) % (2**63))
            actions = self.policy.predict_action_chunk(dict(batch))  # (1, n, 7) normalised
        actions = self.post(actions)[0, : self.n_action].detach().cpu().numpy().astype(np.float64)
        return np.repeat(actions, self.stride, axis=0)

    def generate(self, enc, num_candidates: int = 1, steps=None, seeds=None, prefix=None, prefix_mask=None,
                 noise_scale=1.0):
        import torch

        seeds = [0] * num_candidates if seeds is None else [int(s) for s in seeds[0].tolist()]
        return torch.from_numpy(np.stack([self.chunk(enc, s) for s in seeds]))[None]

    def repair(self, *a, **k):
        raise ValueError("a LeRobot policy has no suffix repair: only the candidate0 rule")

    def score(self, enc, actions, leaf_mask=None):
        from srwm.eval.replay import unscored

        return unscored(actions.shape[1], self.n_action)


def open_lerobot(pdir: Path, selection: dict, cameras: tuple[str, ...], fps: int = 0, device: str = "cpu"):
    """A LeRobot checkpoint's pretrained_model dir and selection info (``lerobot_config``) -> (LeRobotModel, a
    `cpu` config carrying its observation settings, the records' variant, info); ``eval.policy.load_generator``
    wraps them in a Generator."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies import make_pre_post_processors
    from lerobot.policies.factory import get_policy_class

    from srwm.confio import sha256_file
    from srwm.model.config import cpu_config
    from srwm.records.checkpoint import WEIGHTS_NAME
    from srwm.timebase import CONTROL_HZ, TimeBase

    fps = int(fps) or training_fps(pdir)
    if fps <= 0 or CONTROL_HZ % fps:
        raise CheckpointError(f"{pdir}: dataset fps {fps} does not divide LIBERO's {CONTROL_HZ} Hz control rate")
    stride = CONTROL_HZ // fps
    pcfg = PreTrainedConfig.from_pretrained(str(pdir))
    pcfg.device = device
    if getattr(pcfg, "temporal_ensemble_coeff", None) is not None:
        raise CheckpointError(f"{pdir / CONFIG_NAME}: temporal_ensemble_coeff is set; srwm-eval executes whole "
                              "chunks (run ACT with n_action_steps > 1 and no temporal ensembling)")
    policy = get_policy_class(pcfg.type).from_pretrained(str(pdir), config=pcfg).eval()
    pre, post = make_pre_post_processors(policy_cfg=pcfg, pretrained_path=str(pdir),
                                         preprocessor_overrides={"device_processor": {"device": device}})
    model = LeRobotModel(policy, pre, post, tuple(cameras), stride)
    size = None
    for k, ft in (pcfg.input_features or {}).items():
        if k.startswith("observation.images."):
            size = int(ft.shape[-1])
    if size is None:
        raise CheckpointError(f"{pdir / CONFIG_NAME}: the policy reads no camera")
    cfg = cpu_config()  # only its observation settings are read (image size, history, tokens)
    cfg.history = model.n_obs
    cfg.backbone.image_size = size
    # history frames one dataset frame apart; a replan executes the policy's n_action_steps frames
    cfg.time_base = TimeBase(model.n_action * stride, model.n_action)
    info = {"checkpoint_sha256": sha256_file(pdir / WEIGHTS_NAME), "selection": {"split": None, **selection},
            "source": f"lerobot:{pdir}", "image_size": size, "policy_type": pcfg.type, "fps": fps,
            "prefix_steps": model.n_action * stride, "path": str(pdir)}
    return model, cfg, f"{VARIANT_PREFIX}{pcfg.type}", info


__all__ = ["LeRobotModel", "open_lerobot", "lerobot_config", "training_fps", "VARIANT_PREFIX"]
