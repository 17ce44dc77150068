"""Stage-aware semantic selector (eq. semantic-score), predictive uncertainty u_k, earliest violation j_k.

Kept apart from the world model (a planning cost, stable-worldmodel style): it
reads only the semantic head outputs of K candidate rollouts, so every
variant and baseline shares it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from einops import rearrange
from torch import nn

from .config import PHASES, HeadsConfig

CARRY_PHASES = ("transport", "align")


def _binary_entropy(p: torch.Tensor) -> torch.Tensor:
    p = p.clamp(1e-6, 1 - 1e-6)
    return -(p * p.log() + (1 - p) * (1 - p).log()) / math.log(2.0)


def _leaf_weights(leaf_mask: torch.Tensor | None, like: torch.Tensor) -> torch.Tensor:
    """(..., L) leaf mask (or None = every leaf real) -> float weights broadcast to ``like`` (..., M, L)."""
    if leaf_mask is None:
        return torch.ones_like(like)
    return leaf_mask[..., None, :].to(like.dtype).expand_as(like)


def _as_candidate_mask(leaf_mask: torch.Tensor | None, heads: dict[str, torch.Tensor]) -> torch.Tensor | None:
    """A per-sample leaf mask (B, L) for heads (B, K, M, L) -> (B, 1, L); other shapes pass through."""
    if leaf_mask is None:
        return None
    leaf_mask = leaf_mask.bool()
    if leaf_mask.dim() == heads["establish"].dim() - 1:
        return leaf_mask
    if leaf_mask.dim() == heads["establish"].dim() - 2:
        return leaf_mask[:, None]
    raise ValueError(f"leaf_mask {tuple(leaf_mask.shape)} does not fit heads {tuple(heads['establish'].shape)}")


def predictive_uncertainty(heads: dict[str, torch.Tensor], leaf_mask: torch.Tensor | None = None) -> torch.Tensor:
    """u_k: mean normalised entropy of the predicted semantics over boundaries 1..J: (..., M, ...) -> (...), in [0, 1].

    leaf_mask (..., L) bool: per-leaf heads (establish, preserve, fixture_state) are
    averaged over the task's real goal leaves only, so padded leaf slots (whose
    outputs nothing supervises) cannot make a candidate look uncertain.
    The paper names u_k "predictive uncertainty" without a formula; this is the
    single-pass choice (no ensemble or sampling), so scoring costs one rollout per candidate.
    """
    parts, weights = [], []
    for key in ("contact", "grasp", "conjunction"):
        e = _binary_entropy(torch.sigmoid(heads[key][..., 1:])).unsqueeze(-1)
        parts.append(e)
        weights.append(torch.ones_like(e))
    for key in ("establish", "preserve", "fixture_state"):
        e = _binary_entropy(torch.sigmoid(heads[key][..., 1:, :]))
        parts.append(e)
        weights.append(_leaf_weights(leaf_mask, e))
    e = _binary_entropy(torch.sigmoid(heads["phase_valid"])).unsqueeze(-1)
    parts.append(e)
    weights.append(torch.ones_like(e))
    logp = heads["phase"][..., 1:, :].log_softmax(-1)
    ent = (-(logp.exp() * logp).sum(-1) / math.log(logp.shape[-1])).unsqueeze(-1)
    parts.append(ent)
    weights.append(torch.ones_like(ent))
    p, w = torch.cat(parts, dim=-1), torch.cat(weights, dim=-1)
    return (p * w).sum(dim=(-1, -2)) / w.sum(dim=(-1, -2)).clamp_min(1.0)


def earliest_violation(
    heads: dict[str, torch.Tensor],
    threshold: float = 0.5,
    leaf_mask: torch.Tensor | None = None,
    phases: tuple[str, ...] = PHASES,
) -> torch.Tensor:
    """0-based index of the first segment whose end boundary shows a violation; J where none.

    Label semantics (``srwm.labeling.events``): ``establish`` is the false -> true *event*,
    ``preserve`` is "still holds", defined once a leaf was established; ``fixture_state``
    is per goal leaf, 1 = open / on. A boundary j >= 1 is violated by

    * phase: an invalid phase transition into j;
    * preservation: a leaf held at j-1 (just established, or already preserved) that is
      not preserved at j; this also catches predicates held long before the chunk;
    * contact / grasp: the grasp lost between j-1 and j while carrying (transport or
      align at j-1) without entering release at j;
    * fixture: a leaf's fixture state flips between j-1 and j without that flip
      establishing the leaf (closing a drawer is progress for a "close" leaf and a
      violation for an "open" leaf).

    heads: logits with boundary axis M = J + 1 at dim -1 (scalars) / -2 (vectors);
    leaf_mask: (..., L) bool (real goal leaves; fixture slots follow the leaves). Returns (...) int64.
    """
    t = threshold
    inval = torch.sigmoid(heads["phase_valid"]) < t  # (..., J)
    est = torch.sigmoid(heads["establish"]) >= t  # (..., M, L)
    pres = torch.sigmoid(heads["preserve"]) >= t
    held_prev = est[..., :-1, :] | pres[..., :-1, :]
    undone = held_prev & ~pres[..., 1:, :]  # (..., J, L)
    fix = torch.sigmoid(heads["fixture_state"]) >= t  # (..., M, L): F = L, see ModelConfig
    fix_flip = (fix[..., :-1, :] != fix[..., 1:, :]) & ~est[..., 1:, :]
    if leaf_mask is not None:
        lm = leaf_mask[..., None, :].bool()
        undone = undone & lm
        fix_flip = fix_flip & lm
    grasp = torch.sigmoid(heads["grasp"]) >= t
    phase = heads["phase"].argmax(-1)  # (..., M)
    carrying = torch.zeros_like(phase, dtype=torch.bool)
    for c in (phases.index(p) for p in CARRY_PHASES if p in phases):
        carrying |= phase == c
    releasing = phase == phases.index("release") if "release" in phases else torch.zeros_like(carrying)
    dropped = grasp[..., :-1] & ~grasp[..., 1:] & carrying[..., :-1] & ~releasing[..., 1:]
    bad = inval | undone.any(-1) | dropped | fix_flip.any(-1)  # (..., J)
    j = bad.shape[-1]
    idx = torch.arange(j, device=bad.device).expand_as(bad)
    return torch.where(bad, idx, torch.full_like(idx, j)).min(-1).values


@dataclass
class Selection:
    scores: torch.Tensor  # (B, K)
    uncertainty: torch.Tensor  # (B, K) u_k
    violation_segment: torch.Tensor  # (B, K) j_k in [0, J]; J = no predicted violation
    best: torch.Tensor  # (B,) argmax_k score


class StageAwareSelector(nn.Module):
    """MLP over [stage_t, stage_{t+H}, phase_t, phase_{t+H}, p_contact, p_grasp, p_establish,
    p_preserve, p_conjunction, p_fixture, p_phase_valid (all per boundary), u_k] -> S_k.

    eq. (semantic-score) reads z^phase_t and its prediction at t+H; the stage vectors
    are a learned projection of the heads' phase readout of Z_t / Z_{t+H}, so the
    baselines without a phase role get the same selector. Added to eq. (semantic-score):
    grasp (the appendix: "contact/grasp confidence"), conjunction and phase validity
    (the other outputs of the predicate and phase heads).

    heads: dict of (B, K, M, ...) logits (M = J + 1) -> scores (B, K).
    """

    def __init__(self, cfg: HeadsConfig, num_segments: int, max_leaves: int, max_fixtures: int, num_phases: int):
        super().__init__()
        self.threshold = cfg.violation_threshold
        j = num_segments
        dim_in = 2 * cfg.stage_dim + 2 * num_phases + j * (2 + 2 * max_leaves + 1 + max_fixtures + 1) + 1
        self.mlp = nn.Sequential(
            nn.LayerNorm(dim_in),
            nn.Linear(dim_in, cfg.selector_hidden),
            nn.GELU(),
            nn.Linear(cfg.selector_hidden, cfg.selector_hidden),
            nn.GELU(),
            nn.Linear(cfg.selector_hidden, 1),
        )

    def features(self, heads: dict[str, torch.Tensor], uncertainty: torch.Tensor, leaf_mask: torch.Tensor | None = None) -> torch.Tensor:
        """leaf_mask (..., L) bool: per-leaf probabilities of padded leaves are set to 0, so the
        score never reads outputs of leaf slots the task does not have."""
        sig = torch.sigmoid
        phase = heads["phase"].softmax(-1)

        def leaf(key):
            p = sig(heads[key][..., 1:, :])
            return rearrange(p * _leaf_weights(leaf_mask, p), "... m l -> ... (m l)")

        parts = [
            heads["stage"][..., 0, :],
            heads["stage"][..., -1, :],
            phase[..., 0, :],
            phase[..., -1, :],
            sig(heads["contact"][..., 1:]),
            sig(heads["grasp"][..., 1:]),
            leaf("establish"),
            leaf("preserve"),
            sig(heads["conjunction"][..., 1:]),
            leaf("fixture_state"),
            sig(heads["phase_valid"]),
            uncertainty[..., None],
        ]
        return torch.cat(parts, dim=-1)

    def forward(self, heads: dict[str, torch.Tensor], leaf_mask: torch.Tensor | None = None) -> torch.Tensor:
        """heads (B, K, M, ...), leaf_mask (B, L) or (B, K, L) bool -> scores (B, K)."""
        lm = _as_candidate_mask(leaf_mask, heads)
        return self.mlp(self.features(heads, predictive_uncertainty(heads, lm), lm))[..., 0]

    def select(self, heads: dict[str, torch.Tensor], leaf_mask: torch.Tensor | None = None) -> Selection:
        """heads (B, K, M, ...), leaf_mask (B, L) bool (real goal leaves; None = all) -> Selection."""
        lm = _as_candidate_mask(leaf_mask, heads)
        u = predictive_uncertainty(heads, lm)
        scores = self.mlp(self.features(heads, u, lm))[..., 0]
        j = earliest_violation(heads, self.threshold, lm)
        return Selection(scores=scores, uncertainty=u, violation_segment=j, best=scores.argmax(-1))
