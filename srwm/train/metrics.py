"""Validation metrics (appendix "Primary Metrics"), masked labels excluded before aggregation.

* RankAcc = mean 1[S(A+) > S(A-)], ShuffleGap = mean S(A+) - S(A-) over registered pairs
  (``mask.negative`` = 1: real negatives whose executed outcome differs from the positive); per
  negative type too, beside the model-free kinematic scorer's RankAcc on the same pairs
  (``labeling.kinematic``: 1 / 0.5 / 0 per pair; near 0.5 = the type needs more than kinematics).
  A pair is (window chunk, slot) but for a reversed type (near_miss, ``ranking_pairs``): there the
  slot holds the positive (the scripted expert's chunk) and the window's chunk (the policy's) the negative;
* binding accuracy: the role's most-attended patch (at t) lies inside the task-defined
  target / goal footprint (``target_patch`` / ``goal_patch`` > 0), over defined labels;
* role error: mean Euclidean distance (normalised image coordinates) between the role's
  bound centre and the labelled target / goal centre, over defined views;
* relation AUROC: per relation head (establish, preserve) the AUROC of its predicted
  probability against its valid labels (Mann-Whitney form, ``scipy.stats.rankdata``, ties
  averaged), then the mean over the heads where both classes occur. Pooling the two heads
  would reward a constant "preserved = likely, established = unlikely" guess, since the
  heads' base rates differ;
* phase macro-F1 over valid phase labels at the boundaries, macro over the phases present
  in the labels;
* FM action error: mean squared error (normalised action units) of one FM sample with a
  fixed seed against the expert chunk, over rows whose chunk is a positive (``mask.action``).

Undefined metrics (no valid label, one class only for AUROC) are None, never 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from einops import rearrange
from scipy.stats import rankdata

from srwm.datasets.schema import NEGATIVE_TYPES
from srwm.datasets.window_labels import REVERSED_TYPES
from srwm.model.config import PHASES

_REVERSED = tuple(NEGATIVE_TYPES.index(t) for t in REVERSED_TYPES)


def reversed_slots(negative_type: torch.Tensor | None) -> torch.Tensor | None:
    """negative_type (B, Nn) -> (B, Nn) bool, True where the slot's pair is reversed (the slot holds the
    positive, the window's chunk is the negative: ``windows.REVERSED_TYPES``); None where no slot is."""
    if negative_type is None or not negative_type.numel():
        return None
    rev = torch.zeros_like(negative_type, dtype=torch.bool)
    for i in _REVERSED:
        rev |= negative_type == i
    return rev if bool(rev.any()) else None


def ranking_pairs(score_pos: torch.Tensor, score_neg: torch.Tensor, negative_type: torch.Tensor | None = None):
    """The selector's scores of the window's chunk (B,) and of the slots (B, Nn) -> per slot the score of
    its pair's positive and of its negative, (B, Nn) each: (window, slot), or (slot, window) where the slot's
    type is reversed (near_miss: the slot is the expert's chunk, the window's chunk the policy's)."""
    sp = score_pos[:, None].expand_as(score_neg)
    rev = reversed_slots(negative_type)
    if rev is None:
        return sp, score_neg
    return torch.where(rev, score_neg, sp), torch.where(rev, sp, score_neg)


def auroc(scores: np.ndarray, labels: np.ndarray) -> float | None:
    """Area under the ROC curve of ``scores`` for binary ``labels``; None if a class is absent."""
    labels = np.asarray(labels).astype(bool)
    n_pos, n_neg = int(labels.sum()), int((~labels).sum())
    if n_pos == 0 or n_neg == 0:
        return None
    r = rankdata(np.asarray(scores, dtype=np.float64))
    return float((r[labels].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def macro_f1(pred: np.ndarray, true: np.ndarray, num_classes: int) -> float | None:
    """Macro-F1 over the classes present in ``true``; None when there is no label."""
    pred, true = np.asarray(pred), np.asarray(true)
    if true.size == 0:
        return None
    f1 = []
    for c in range(num_classes):
        if not (true == c).any():
            continue
        tp = int(((pred == c) & (true == c)).sum())
        fp = int(((pred == c) & (true != c)).sum())
        fn = int(((pred != c) & (true == c)).sum())
        f1.append(2 * tp / max(2 * tp + fp + fn, 1))
    return float(np.mean(f1))


@dataclass
class MetricAccumulator:
    """Collects per-batch evidence; ``result()`` -> the ValidationRecord metric fields + extras."""

    role_names: tuple | None = None
    num_phases: int = len(PHASES)
    pos: list = field(default_factory=list)
    neg: list = field(default_factory=list)
    pair_type: list = field(default_factory=list)  # per pair: index into schema.NEGATIVE_TYPES (-1 unknown)
    pair_kin: list = field(default_factory=list)  # per pair: the kinematic scorer's 1 / 0.5 / 0
    bind_hits: list = field(default_factory=list)
    role_err: list = field(default_factory=list)
    rel_p: dict = field(default_factory=dict)
    rel_y: dict = field(default_factory=dict)
    ph_pred: list = field(default_factory=list)
    ph_true: list = field(default_factory=list)
    fm_err: list = field(default_factory=list)
    losses: dict = field(default_factory=dict)
    n_windows: int = 0
    episodes: set = field(default_factory=set)

    @torch.no_grad()
    def add(self, out: dict, labels: dict, fm_sample: torch.Tensor | None, fm_target: torch.Tensor | None,
            episodes=(), terms: dict | None = None, kinematic: torch.Tensor | None = None) -> None:
        """kinematic: (B, Nn) the kinematic scorer's preference for each slot's pair's positive over its negative
        (``ranking_pairs``' orientation)."""
        b = out["score_pos"].shape[0]
        self.n_windows += b
        self.episodes.update(episodes)
        # ranking pairs
        if out["score_neg"].numel() and "mask.negative" in labels:
            m = labels["mask.negative"].bool()
            types = labels.get("negative_type")
            sp, sn = ranking_pairs(out["score_pos"], out["score_neg"], types)
            self.pos.append(sp[m].float().cpu())
            self.neg.append(sn[m].float().cpu())
            self.pair_type.append((types[m] if types is not None else torch.full((int(m.sum()),), -1)).long().cpu())
            self.pair_kin.append((kinematic[m] if kinematic is not None else torch.full((int(m.sum()),), float("nan"))).float().cpu())
        # binding and role error at t
        if self.role_names is not None and "role_patch_attention" in out:
            for r in ("target", "goal"):
                if r not in self.role_names or f"{r}_patch" not in labels:
                    continue
                i = self.role_names.index(r)
                att = out["role_patch_attention"][:, i]
                dist = labels[f"{r}_patch"]
                ok = labels.get(f"mask.{r}_patch", torch.ones(b, device=att.device)).bool()
                hit = dist.gather(1, att.argmax(-1, keepdim=True))[:, 0] > 0
                self.bind_hits.append(hit[ok].float().cpu())
                if f"{r}_center" in labels:
                    g = rearrange(out["role_geometry"][:, i], "b (v c) -> b v c", c=5)[..., :2]
                    err = (g.float() - labels[f"{r}_center"].float()).norm(dim=-1)  # (B, V)
                    cm = labels.get(f"mask.{r}_center", torch.ones_like(err)).bool()
                    if cm.dim() == 1:
                        cm = cm[:, None].expand_as(err)
                    self.role_err.append(err[cm].cpu())
        # relation AUROC over valid establish / preserve labels at boundaries 1..J
        h = out["heads"]
        for key in ("establish", "preserve"):
            if key in labels:
                m = labels.get(f"mask.{key}", torch.ones_like(labels[key])).bool()
                self.rel_p.setdefault(key, []).append(torch.sigmoid(h[key][:, 1:].float())[m].cpu())
                self.rel_y.setdefault(key, []).append(labels[key][m].float().cpu())
        if "phase" in labels:
            m = labels.get("mask.phase", torch.ones_like(labels["phase"])).bool()
            self.ph_pred.append(h["phase"][:, 1:].argmax(-1)[m].cpu())
            self.ph_true.append(labels["phase"].long()[m].cpu())
        if fm_sample is not None and fm_target is not None:
            rows = labels["mask.action"].bool().all(-1) if "mask.action" in labels else torch.ones(b, dtype=torch.bool)
            err = (fm_sample.float() - fm_target.float()).square().mean(dim=(-1, -2))
            self.fm_err.append(err[rows.to(err.device)].cpu())
        for k, v in (terms or {}).items():
            self.losses.setdefault(k, []).append(float(v))

    def result(self) -> dict:
        cat = lambda xs: torch.cat(xs).numpy() if xs else np.zeros(0)  # noqa: E731
        pos, neg = cat(self.pos), cat(self.neg)
        bind, rerr = cat(self.bind_hits), cat(self.role_err)
        per_head = {k: auroc(cat(self.rel_p[k]), cat(self.rel_y[k])) for k in self.rel_p}
        defined = [v for v in per_head.values() if v is not None]
        fm = cat(self.fm_err)
        types, kin = cat(self.pair_type), cat(self.pair_kin)
        by_type, kin_by_type, gap_by_type, n_by_type = {}, {}, {}, {}
        for i, name in enumerate(NEGATIVE_TYPES):
            sel = types == i
            if sel.any():
                by_type[name] = float((pos[sel] > neg[sel]).mean())
                gap_by_type[name] = float((pos[sel] - neg[sel]).mean())
                n_by_type[name] = int(sel.sum())
                k = kin[sel]
                kin_by_type[name] = float(np.nanmean(k)) if np.isfinite(k).any() else None
        return {
            "rank_acc": float((pos > neg).mean()) if pos.size else None,
            "rank_acc_by_type": by_type,
            "kinematic_rank_acc": float(np.nanmean(kin)) if kin.size and np.isfinite(kin).any() else None,
            "kinematic_rank_acc_by_type": kin_by_type,
            "shuffle_gap": float((pos - neg).mean()) if pos.size else None,
            "shuffle_gap_by_type": gap_by_type,
            "n_pairs_by_type": n_by_type,
            "binding_acc": float(bind.mean()) if bind.size else None,
            "role_error": float(rerr.mean()) if rerr.size else None,
            "relation_auroc": float(np.mean(defined)) if defined else None,
            **{f"relation_auroc_{k}": v for k, v in per_head.items()},
            "phase_macro_f1": macro_f1(cat(self.ph_pred), cat(self.ph_true), self.num_phases),
            "fm_action_error": float(fm.mean()) if fm.size else None,
            "n_windows": self.n_windows,
            "n_pairs": int(pos.size),
            "n_episodes": len(self.episodes),
            "losses": {k: float(np.mean(v)) for k, v in self.losses.items()},
        }
