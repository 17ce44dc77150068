"""``make_srwm_pre_post_processors``: LeRobot's standard policy pipelines with the checkpoint's statistics.

Pre: rename -> batch dim -> device -> normalise (``observation.state`` and ``action`` by mean / std,
images as they are). Post: un-normalise the action -> cpu. Without ``dataset_stats`` the statistics
are the ones the checkpoint carries (``config.json: norm_stats``), with the std floored exactly as
the model floors it (``srwm.model.world_model.MIN_STD``), so the pipeline's mean / std equal the
model's own normalisation buffers; ``SrwmPolicy`` converts between the two exactly.

LeRobot loads a pretrained policy's pipelines from ``policy_preprocessor.json`` /
``policy_postprocessor.json`` in its ``pretrained_model`` folder. srwm-train does not write them;
``write_processors(path)`` does (``SrwmPolicy.from_pretrained`` calls it when they are missing,
``srwm-lerobot-export`` on request). They are derived from ``config.json`` alone, and srwm's own
loader reads only ``config.json`` and ``model.safetensors``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from lerobot.processor import PolicyAction, PolicyProcessorPipeline
from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines
from lerobot.utils.constants import POLICY_POSTPROCESSOR_DEFAULT_NAME, POLICY_PREPROCESSOR_DEFAULT_NAME

from .configuration_srwm import ACTION_KEY, STATE_KEY, SrwmConfig

#: the model's std floor (srwm.model.world_model.MIN_STD); checked against it in SrwmPolicy
MIN_STD = 1e-2


def checkpoint_stats(config: SrwmConfig) -> dict[str, dict[str, np.ndarray]]:
    """The checkpoint's ``norm_stats`` -> {key: {mean, std}} as the model applies them (std floored)."""
    out = {}
    for key in (STATE_KEY, ACTION_KEY):
        st = (config.norm_stats or {}).get(key)
        if not st or "mean" not in st or "std" not in st:
            raise ValueError(f"checkpoint config has no norm_stats[{key!r}] mean / std (has {sorted(config.norm_stats or {})})")
        out[key] = {"mean": np.asarray(st["mean"], np.float32),
                    "std": np.maximum(np.asarray(st["std"], np.float32), np.float32(MIN_STD))}
    return out


def make_srwm_pre_post_processors(
    config: SrwmConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """LeRobot's default step order (rename, batch, device, normalise | unnormalise, cpu); statistics:
    ``dataset_stats`` when given (a fresh policy on a dataset), else the checkpoint's."""
    if dataset_stats is None:
        stats = checkpoint_stats(config)
    else:  # floor the std as the model does, so the pipeline and the model's buffers normalise alike
        stats = {k: dict(v) for k, v in dataset_stats.items()}
        for k in (STATE_KEY, ACTION_KEY):
            if k in stats and "std" in stats[k]:
                std = stats[k]["std"]
                std = std.detach().cpu().numpy() if isinstance(std, torch.Tensor) else np.asarray(std)
                stats[k]["std"] = np.maximum(std.astype(np.float32), np.float32(MIN_STD))
    s = make_default_policy_processor_steps(config, stats)
    return make_policy_processor_pipelines(
        input_steps=[s.rename_observations, s.add_batch_dim, s.to_device, s.normalize],
        output_steps=[s.unnormalize, s.to_cpu],
    )


def processor_files(path: str | Path) -> list[Path]:
    p = Path(path)
    return [p / f"{POLICY_PREPROCESSOR_DEFAULT_NAME}.json", p / f"{POLICY_POSTPROCESSOR_DEFAULT_NAME}.json"]


def write_processors(path: str | Path, config: SrwmConfig | None = None) -> list[Path]:
    """Write the pipelines of the checkpoint at ``path`` (a ``pretrained_model`` folder) beside its
    ``config.json``, the way LeRobot's trainer saves them; -> the files written."""
    path = Path(path)
    if config is None:
        from lerobot.configs.policies import PreTrainedConfig

        config = PreTrainedConfig.from_pretrained(path)
        if not isinstance(config, SrwmConfig):
            raise ValueError(f"{path}/config.json is a {config.type!r} policy, not srwm")
    pre, post = make_srwm_pre_post_processors(config)
    pre.save_pretrained(path)
    post.save_pretrained(path)
    return processor_files(path)


__all__ = ["make_srwm_pre_post_processors", "checkpoint_stats", "write_processors", "processor_files", "MIN_STD"]
