"""The model-free kinematic scorer: the shortcut baseline beside every ranking figure (DESIGN §6).

A hard negative is meant to differ from its positive in outcome, not in how its actions move
("retain realistic kinematics", "limiting trivial cues"). This scorer sees no image and no
model: it prefers the chunk whose actions change least, counting the step from the last
executed action, so a negative type it ranks correctly far above chance (0.5) is separable by
kinematics alone, and a ranking figure on that type says nothing about a world model.

    score(chunk, prev) = - sum_t |a_t - a_{t-1}|_1,  a_{-1} = prev      chunk (H, A), prev (A,)

A pair counts 1 when the positive scores higher, 0.5 on a tie, 0 when the negative does;
RankAcc is the mean over pairs, the same convention as the model's validation RankAcc.
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np

from srwm.labeling.sim.env import NOOP_ACTION


def total_variation(chunk: np.ndarray, prev: np.ndarray) -> float:
    """chunk (H, A), prev (A,) the last executed action -> sum of L1 action changes."""
    a = np.concatenate([np.asarray(prev, np.float64)[None], np.asarray(chunk, np.float64)])
    return float(np.abs(np.diff(a, axis=0)).sum())


def prefers_positive(pos: np.ndarray, neg: np.ndarray, prev: np.ndarray, tol: float = 1e-9) -> float:
    """1 / 0.5 / 0: the kinematic scorer ranks the positive above / level with / below the negative."""
    d = total_variation(neg, prev) - total_variation(pos, prev)
    return 1.0 if d > tol else 0.0 if d < -tol else 0.5


def prefers_positive_batch(pos, negs, prev):
    """Torch, batched: pos (B, H, A), negs (B, Nn, H, A), prev (B, A) -> (B, Nn) preferences 1 / 0.5 / 0."""
    import torch

    def tv(x, p):  # x (..., H, A), p (..., A)
        return torch.cat([p[..., None, :], x], dim=-2).diff(dim=-2).abs().sum(dim=(-1, -2))

    d = tv(negs, prev[:, None].expand(-1, negs.shape[1], -1)) - tv(pos, prev)[:, None]
    return torch.where(d > 1e-6, 1.0, torch.where(d < -1e-6, 0.0, 0.5))


def rank_acc_by_type(rows: list[dict], substeps_of: dict[int, np.ndarray], action_dim: int = 7) -> dict[str, tuple]:
    """negatives.parquet rows (type, episode_index, anchor_step, actions, positive_actions) and each
    dataset episode's executed actions (N, A) -> {type: (kinematic RankAcc, pairs)}; rows of a type
    never executed still count (the scorer needs no outcome)."""
    acc = defaultdict(list)
    for r in rows:
        acts = substeps_of[int(r["episode_index"])]
        s = int(r["anchor_step"])
        prev = acts[s - 1] if s > 0 else NOOP_ACTION
        pos = np.asarray(r["positive_actions"], np.float64).reshape(-1, action_dim)
        neg = np.asarray(r["actions"], np.float64).reshape(-1, action_dim)
        acc[r["type"]].append(prefers_positive(pos, neg, prev))
    return {k: (float(np.mean(v)), len(v)) for k, v in acc.items()}


__all__ = ["total_variation", "prefers_positive", "prefers_positive_batch", "rank_acc_by_type"]
