"""The model-free kinematic scorer: the shortcut baseline beside every ranking figure (DESIGN §6).

A hard negative is meant to differ from its positive in outcome, not in how its actions move
("retain realistic kinematics", "limiting trivial cues"). This scorer sees no image and no
model: it prefers the chunk whose actions change least, counting the step from the last
executed action, so a negative type it ranks correctly far above chance (0.5) is separable by
kinematics alone, and a ranking figure on that type says nothing about a world model.

    score(chunk, prev) = - sum_t |a_t - a_{t-1}|_1,  a_{-1} = prev      chunk (H, A), prev (A,)

A pair counts 1 when the positive scores higher, 0.5 on a tie, 0 when the negative does;
RankAcc is the mean over pairs, the same convention as the model's validation RankAcc.

``match_kinematics`` takes that cue away from a constructed negative before it is executed: it follows
the negative from the executed past with no step larger than the positive's largest (so the first
action is continuous and a seam becomes a short ramp), then brings its total variation to the positive's
(times a small random factor, so that neither is systematically the smoother) along a one-parameter
path: toward the straight ramp between its ends to smooth it, or adding the positive's own step-to-step
jitter to roughen it. Only the arm dimensions move; the gripper command is kept as constructed (its
timing is what some types change). The negative is executed after this, so its stored outcome is the
outcome of the chunk the model is trained on.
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


ARM = slice(0, 6)  # the OSC pose deltas; index 6 is the gripper


def _ramp(start: np.ndarray, end: np.ndarray, n: int) -> np.ndarray:
    """n steps from just after ``start`` to ``end``: (n, D), linear."""
    w = (np.arange(1, n + 1) / n)[:, None]
    return start[None] * (1 - w) + end[None] * w


def _rate_limit(x: np.ndarray, prev: np.ndarray, limit: np.ndarray) -> np.ndarray:
    """Arm chunk x (H, D) followed from ``prev`` (D,) with no step larger than ``limit`` (D,): a seam
    becomes a ramp that catches up with x over as many steps as it needs."""
    y = np.empty_like(x)
    last = prev
    for i in range(len(x)):
        last = last + np.clip(x[i] - last, -limit, limit)
        y[i] = last
    return y


def _bisect(below, lo: float, hi: float, iters: int) -> float:
    """The crossing in [lo, hi] of a predicate true below it and false above (``below(lo)`` true)."""
    for _ in range(iters):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if below(mid) else (lo, mid)
    return (lo + hi) / 2


def match_kinematics(neg: np.ndarray, pos: np.ndarray, prev: np.ndarray, rng: np.random.Generator,
                     spread: float = 0.1, iters: int = 40) -> tuple[np.ndarray, dict]:
    """A constructed negative chunk (H, A) made kinematically like its positive (H, A), both following the
    last executed action ``prev`` (A,) -> (the negative, {tv_pos, tv_before, tv_after, target, how, t}).

    Target: total_variation(out, prev) = total_variation(pos, prev) * exp(spread * N(0, 1)). ``how`` is
    "smooth" (t in [0, 1] toward the ramp), "roughen" (t >= 0 times the positive's jitter), or
    "unreachable" (the gripper's own changes already exceed the target: the negative is left smoothest).
    """
    neg = np.asarray(neg, np.float64).copy()
    pos = np.asarray(pos, np.float64)
    prev = np.asarray(prev, np.float64)
    tv_pos, tv_before = total_variation(pos, prev), total_variation(neg, prev)
    target = tv_pos * float(np.exp(spread * rng.standard_normal()))
    arm_pos = np.concatenate([prev[None, ARM], pos[:, ARM]])
    limit = np.abs(np.diff(arm_pos, axis=0)).max(axis=0)
    arm = _rate_limit(neg[:, ARM], prev[ARM], limit)
    ramp = _ramp(prev[ARM], arm[-1], len(arm))
    # the positive's own step-to-step jitter: its deviation from a 3-step moving average (edges kept)
    kernel = np.ones(3) / 3
    smooth_pos = np.stack([np.convolve(np.pad(pos[:, d], 1, mode="edge"), kernel, "valid") for d in range(pos[:, ARM].shape[1])], 1)
    jitter = pos[:, ARM] - smooth_pos
    if not np.abs(jitter).sum() > 1e-9:  # a perfectly smooth positive: alternate by its largest step instead
        jitter = np.outer((-1.0) ** np.arange(len(pos)), limit / 2)
    jitter[0] = 0.0  # the first action stays continuous with the executed past

    def with_arm(a):
        out = neg.copy()
        out[:, ARM] = a
        return out

    def tv(a):
        return total_variation(with_arm(a), prev)

    if tv(arm) >= target:  # tv(ramp + t (arm - ramp)) rises with t from the smoothest chunk
        if tv(ramp) > target:
            how, t = "unreachable", 0.0
        else:
            how, t = "smooth", _bisect(lambda t: tv(ramp + t * (arm - ramp)) < target, 0.0, 1.0, iters)
        out = with_arm(ramp + t * (arm - ramp))
    else:
        hi = 1.0
        while tv(arm + hi * jitter) < target and hi < 1e3:
            hi *= 2
        how, t = "roughen", _bisect(lambda t: tv(arm + t * jitter) < target, 0.0, hi, iters)
        out = with_arm(arm + t * jitter)
    info = {"tv_pos": tv_pos, "tv_before": tv_before, "tv_after": total_variation(out, prev),
            "target": target, "how": how, "t": float(t)}
    return out, info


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


__all__ = ["total_variation", "prefers_positive", "prefers_positive_batch", "match_kinematics", "rank_acc_by_type"]
