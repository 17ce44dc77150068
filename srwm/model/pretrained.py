"""A trained policy from a checkpoint: the model built from its validated ``config.json`` and loaded
with its weights (the files themselves: ``srwm.records.checkpoint``, contract 3)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch
from safetensors.torch import load_file

from srwm.confio import sha256_file
from srwm.inputs import InstructionVocabulary
from srwm.records.checkpoint import CONFIG_NAME, WEIGHTS_NAME, CheckpointError, read_pretrained

from .config import ModelConfig
from .factory import build_model
from .world_model import WorldModel


@dataclass
class LoadedPolicy:
    model: WorldModel  # eval mode, on the requested device, norm stats loaded
    config: ModelConfig
    variant: str
    vocabulary: InstructionVocabulary
    norm_stats: dict
    info: dict = field(default_factory=dict)  # sha256, data_manifest_hashes, selection, step, path


def load_policy(path: str | Path, device: str | torch.device = "cpu") -> LoadedPolicy:
    """Load a policy for evaluation: model (eval mode) + config, variant, vocabulary, norm stats, info."""
    pdir, meta, selection = read_pretrained(path)
    cfg_path = pdir / CONFIG_NAME
    try:
        config = ModelConfig.from_dict(meta["model_config"], str(cfg_path))
    except (TypeError, ValueError) as e:
        raise CheckpointError(str(e)) from None
    model = build_model(config, meta["variant"])
    weights = pdir / WEIGHTS_NAME
    sd = load_file(str(weights))
    try:
        missing, unexpected = model.load_state_dict(sd, strict=False)
    except RuntimeError as e:
        raise CheckpointError(f"{weights}: does not match the {meta['variant']} model of {cfg_path}: {e}") from None
    if missing or unexpected:
        raise CheckpointError(f"{weights}: does not match the {meta['variant']} model "
                              f"(missing {missing[:5]}, unexpected {unexpected[:5]})")
    vocab = InstructionVocabulary(tuple(meta["vocabulary"]))
    try:
        vocab.check_fits(config.instruction)
    except ValueError as e:
        raise CheckpointError(f"{cfg_path}: {e}") from None
    model.to(device).eval()
    info = {
        "path": str(pdir),
        "checkpoint_sha256": sha256_file(weights),
        "data_manifest_hashes": meta.get("data_manifest_hashes", {}),
        "selection": selection,
        "step": meta.get("step"),
        "train_config_sha256": meta.get("train_config_sha256"),
        "blind_images": bool((meta.get("train_config") or {}).get("blind_images", False)),
    }
    return LoadedPolicy(model, config, meta["variant"], vocab, meta["norm_stats"], info)
