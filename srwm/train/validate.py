"""One validation pass over held-out windows: the appendix metrics, a ValidationRecord row.

Runs under a forked RNG with a fixed seed, so validating never changes the training
run's random stream (exact resume) and two validations of one checkpoint agree.
"""

from __future__ import annotations

import dataclasses

import torch

from srwm.labeling.kinematic import prefers_positive_batch
from srwm.model.flow_matching import default_seeds
from srwm.model.losses import srwm_objective

from .metrics import MetricAccumulator, ranking_pairs, reversed_slots


def float_outputs(obj):
    """Cast every floating tensor of a (nested) model output to float32 (losses outside autocast)."""
    if torch.is_tensor(obj):
        return obj.float() if obj.is_floating_point() else obj
    if isinstance(obj, dict):
        return {k: float_outputs(v) for k, v in obj.items()}
    return obj


def batch_inputs(batch, blind: bool = False):
    """ModelInputs of a WindowBatch with the task's leaf mask attached; `blind` zeroes every image
    (history and future frames): the shortcut baseline of issue 23, the same variant without vision."""
    lm = batch.labels.get("leaf_mask")
    inputs = dataclasses.replace(batch.inputs, leaf_mask=None if lm is None else lm.bool())
    if blind:
        inputs = dataclasses.replace(inputs, images=torch.zeros_like(inputs.images),
                                     future_images=None if inputs.future_images is None
                                     else torch.zeros_like(inputs.future_images))
    return inputs


def apply_action_mask(out: dict, labels: dict) -> dict:
    """Rows / steps that are not an expert positive (deviation windows, a repair window's prefix)
    contribute no flow-matching target (``mask.action`` (B, H), from the windows)."""
    m = labels.get("mask.action")
    if m is not None:
        out["fm_act_mask"] = out["fm_act_mask"] * m.to(out["fm_act_mask"].dtype)
        out["fm_suffix_mask"] = out["fm_suffix_mask"] * m.to(out["fm_suffix_mask"].dtype)
    return out


def ranking_view(out: dict, labels: dict) -> tuple[dict, dict]:
    """``srwm_objective``'s ranking term on the right pairs. Where a slot's pair is reversed (near_miss:
    the slot holds the scripted expert's chunk, the window's chunk is the policy's), the hinge is
    max(0, m - S(slot) + S(window)): the outputs and labels come back as one pair per (window, slot) --
    ``score_pos`` (B*Nn,), ``score_neg`` (B*Nn, 1), ``mask.negative`` (B*Nn, 1), the same masked mean
    over the same pairs. A batch without a reversed slot comes back as it was (the same objects)."""
    types = labels.get("negative_type")
    if reversed_slots(types) is None or "mask.negative" not in labels:
        return out, labels
    pos, neg = ranking_pairs(out["score_pos"], out["score_neg"], types)
    return ({**out, "score_pos": pos.reshape(-1), "score_neg": neg.reshape(-1, 1)},
            {**labels, "mask.negative": labels["mask.negative"].reshape(-1, 1)})


def kinematic_preferences(inputs, labels: dict) -> torch.Tensor | None:
    """The kinematic shortcut on the same pairs as the model (``metrics.ranking_pairs``), in raw action units
    after the last executed action: (B, Nn) its 1 / 0.5 / 0 preference for each slot's pair's positive -- the
    window's chunk, or the slot where the pair is reversed (near_miss: the expert's chunk in the slot)."""
    if inputs.negative_actions is None or inputs.past_actions is None:
        return None
    kin = prefers_positive_batch(inputs.actions.float(), inputs.negative_actions.float(),
                                 inputs.past_actions[:, -1, -1].float())
    rev = reversed_slots(labels.get("negative_type"))
    return kin if rev is None else torch.where(rev, 1.0 - kin, kin)


@torch.no_grad()
def validate(model, loader, weights, device, autocast, seed: int = 0, max_windows: int | None = None,
             blind: bool = False) -> dict:
    """model: the unwrapped WorldModel; loader yields WindowBatch (images zeroed when `blind`).
    -> metric dict (see metrics.py)."""
    was_training = model.training
    model.eval()
    acc = MetricAccumulator(getattr(model, "role_names", None), model.config.num_phases)
    devices = [device] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices):
        torch.manual_seed(seed)
        seen = 0
        for batch in loader:
            if max_windows is not None and seen >= max_windows:
                break
            batch = batch.to(device)
            inputs = batch_inputs(batch, blind)
            with autocast():
                out = model(inputs, repair_prob=0.0)
                enc = model.encode(inputs)
                b = inputs.batch_size
                sample = model.generate(enc, 1, seeds=default_seeds(b, 1, base_seed=seed + seen))[:, 0]
            out = apply_action_mask(float_outputs(out), batch.labels)
            _, terms = srwm_objective(*ranking_view(out, batch.labels), weights, getattr(model, "role_names", None))
            norm = model.normalize_actions
            eps = [f"{d}/{e}" for d, e in zip(batch.meta["dataset"], batch.meta["episode_index"])]
            acc.add(out, batch.labels, norm(sample.float()), norm(inputs.actions.float()), eps,
                    {k: float(v) for k, v in terms.items()}, kinematic=kinematic_preferences(inputs, batch.labels))
            seen += b
    model.train(was_training)
    return acc.result()
