"""The generator a run evaluates: a trained checkpoint (contract 3) or a fresh `cpu` model.

``load_generator(path)`` returns what the rollout needs whatever the source: the model
in eval mode, its config, variant, instruction vocabulary, the training normalisation
statistics and an ``info`` dict with the checkpoint's sha256 and how it was selected.
``random:<variant>[:<config>]`` builds a freshly initialised model (seeded) for
pipeline checks and benches; its records say so (``checkpoint_sha256`` =
``random-init:<variant>:<config>:<seed>``, selection split ``None``). ``replay:<dataset dir>``
executes a built dataset's own actions through the evaluator's path (``eval.replay``); a checkpoint
`lerobot-train` wrote (LeRobot's Diffusion Policy, ACT, ...) runs as Candidate 0 of that policy
(``eval.lerobot_policy``).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Callable


@dataclass
class Generator:
    model: object  # srwm.model.world_model.WorldModel, eval mode
    config: object  # ModelConfig
    variant: str
    vocabulary: object  # InstructionVocabulary
    norm_stats: dict | None
    info: dict = field(default_factory=dict)
    replay: object | None = None  # eval.replay.ReplayModel: told each rollout's start and every replan's step
    #: told each rollout's (suite, task, language, placement seed) before its first replan: a LeRobot policy
    #: reads the task's language as its `task` input (``eval.lerobot_policy.LeRobotModel.begin``)
    on_rollout: Callable[[str, int, str, int | None], None] | None = None

    def begin_rollout(self, suite: str, task: int, language: str, placement_seed: int | None) -> None:
        """A rollout starts (``eval.rollout.run_rollout``, before its wait steps): tell the hooks."""
        if self.replay is not None:  # a dataset replay: the episode built under this placement
            self.replay.begin(suite, task, placement_seed)
        if self.on_rollout is not None:
            self.on_rollout(suite, task, language, placement_seed)

    @property
    def sha256(self) -> str:
        return str(self.info.get("checkpoint_sha256") or self.info.get("sha256") or "")

    @property
    def prefix_steps(self) -> int | None:
        """Control steps a replan executes when the generator fixes them (a LeRobot policy's
        n_action_steps x stride); None = the run's decision.prefix_steps."""
        p = self.info.get("prefix_steps")
        return None if p is None else int(p)

    @property
    def selection_split(self) -> str | None:
        sel = self.info.get("selection") or self.info.get("selected_on") or {}
        if isinstance(sel, dict):
            return sel.get("split")
        return sel if isinstance(sel, str) else None


def random_generator(variant: str = "srwm", config: str = "cpu", seed: int = 0) -> Generator:
    import torch

    from srwm.model.factory import build_model

    torch.manual_seed(seed)
    model = build_model(config, variant).eval()
    from srwm.datasets.windows import libero_vocabulary

    vocab = libero_vocabulary()  # the one train and eval share (contract 2)
    if len(vocab) > model.config.instruction.vocab_size:
        raise ValueError(f"benchmark vocabulary has {len(vocab)} words, config {config!r} only "
                         f"{model.config.instruction.vocab_size}")
    tag = f"random-init:{variant}:{config}:{seed}"
    return Generator(model, model.config, variant, vocab, None,
                     {"checkpoint_sha256": tag, "selection": {"split": None}, "source": tag})


def load_generator(path: str, device: str = "cpu", cameras: tuple[str, ...] = ("agentview", "robot0_eye_in_hand"),
                   fps: int = 0) -> Generator:
    """A run config's checkpoint path -> Generator (see module docstring). `cameras` (the run's) and `fps`
    (0 = its training dataset's) are read for a LeRobot policy checkpoint only (``eval.lerobot_policy``)."""
    if path.startswith("replay:"):
        from srwm.datasets.windows import libero_vocabulary
        from srwm.eval.replay import open_replay

        model, cfg, size, tag = open_replay(path.split(":", 1)[1])
        return Generator(model, cfg, "replay", libero_vocabulary(), None,
                         {"checkpoint_sha256": tag, "selection": {"split": None}, "source": tag, "image_size": size},
                         replay=model)
    if path.startswith("random:"):
        parts = path.split(":")[1:]
        variant = parts[0] if parts and parts[0] else "srwm"
        config = parts[1] if len(parts) > 1 else "cpu"
        seed = int(parts[2]) if len(parts) > 2 else 0
        return random_generator(variant, config, seed)
    from srwm.eval.lerobot_policy import lerobot_config, open_lerobot

    found = lerobot_config(path)
    if found is not None:  # lerobot-train's output: Candidate 0 of that policy
        from srwm.datasets.windows import libero_vocabulary

        pdir, _, selection = found
        model, cfg, variant, info = open_lerobot(pdir, selection, cameras, fps, device)
        return Generator(model, cfg, variant, libero_vocabulary(), None, info, on_rollout=model.begin)
    from srwm.model.pretrained import load_policy  # contract 3

    lp = load_policy(path)
    if lp.info.get("blind_images"):
        raise ValueError(f"{path}: trained with blind_images (every image zeroed): a ranking baseline, "
                         "not a policy for closed-loop evaluation")
    model = lp.model.to(device).eval()
    info = dict(lp.info or {})
    if not (info.get("checkpoint_sha256") or info.get("sha256")):
        info["checkpoint_sha256"] = weights_sha256(path)
    return Generator(model, lp.config, lp.variant, lp.vocabulary, lp.norm_stats, info)


def weights_sha256(path: str) -> str:
    """sha256 of a checkpoint's weights: a `model.safetensors` file, or every one under a folder (one in a
    `pretrained_model` dir: then the same hash the checkpoint's records carry)."""
    from pathlib import Path

    p = Path(path)
    files = sorted(p.rglob("model.safetensors")) if p.is_dir() else [p]
    h = hashlib.sha256()
    for f in files:
        h.update(f.read_bytes())
    return h.hexdigest()


__all__ = ["Generator", "random_generator", "load_generator", "weights_sha256"]
