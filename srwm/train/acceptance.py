"""Checkpoint acceptance (appendix algorithm "Stage-aware training with checkpoint acceptance").

Each validated checkpoint is judged against the thresholds registered in the train
config BEFORE training (``AcceptanceConfig``): eligible only when the shuffled-action
margin passes and no semantic metric has collapsed. With ``kinematic_near_chance`` the margin
and RankAcc are read on the negative types a model-free kinematic scorer cannot separate, and
the model must beat that scorer there (issue 23). The best eligible checkpoint is
chosen on validation data only: by the closed-loop validation hook when configured,
else by ``select_metric``; a tie breaks on the lower FM action error. A checkpoint whose
FM action error has grown past ``max_fm_growth`` x the lowest seen so far (a diverging
action head) is not eligible, whatever its ranking metrics say. Ineligible checkpoints
are kept for diagnostics and are never selected. The decision log is ``RUN/acceptance.json``; the selection is
``RUN/selection.json`` (what ``load_policy(run_dir)`` loads).
"""

from __future__ import annotations

import importlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from srwm.records.checkpoint import SELECTION_NAME
from .config import AcceptanceConfig, with_defaults

from srwm.atomic import atomic_write_text


SEMANTIC = ("binding_acc", "relation_auroc", "phase_macro_f1")


@dataclass
class Verdict:
    step: int
    eligible: bool
    reasons: list
    metrics: dict
    closed_loop: float | None = None

    def to_dict(self) -> dict:
        return {"step": self.step, "eligible": self.eligible, "reasons": self.reasons, "metrics": self.metrics,
                "closed_loop": self.closed_loop}


def load_hook(spec: str | None):
    """"module:function" -> callable, or None."""
    if not spec:
        return None
    mod, _, fn = spec.partition(":")
    if not fn:
        raise ValueError(f"closed_loop_hook {spec!r} must be 'module:function'")
    return getattr(importlib.import_module(mod), fn)


@dataclass
class Acceptance:
    cfg: AcceptanceConfig
    verdicts: list = field(default_factory=list)
    split: str = "val"  # the split the judged metrics come from (recorded with the selection)

    def judge(self, step: int, metrics: dict, pretrained_dir: Path | None = None) -> Verdict:
        """Judge the checkpoint of ``step`` from its validation ``metrics`` (ValidationRecord fields)."""
        c = self.cfg
        reasons = []
        metrics = dict(metrics)
        gap, acc = metrics.get("shuffle_gap"), metrics.get("rank_acc")
        if c.kinematic_near_chance is not None:
            gap, acc, reasons = self._near_chance(metrics)
        if gap is None:
            if not reasons:
                reasons.append("no registered positive/negative pair in validation: shuffle margin unknown")
        elif gap < c.min_shuffle_gap:
            reasons.append(f"shuffle_gap {gap:.4f} < registered {c.min_shuffle_gap}")
        if acc is not None and acc < c.min_rank_acc:
            reasons.append(f"rank_acc {acc:.4f} < registered {c.min_rank_acc}")
        for name in SEMANTIC:
            v = metrics.get(name)
            if v is None:
                continue  # undefined for this variant / data (e.g. no roles): not a collapse
            floor = c.floor.get(name)
            if floor is not None and v < floor:
                reasons.append(f"{name} {v:.4f} below floor {floor}")
            best = max((p.metrics.get(name) for p in self.verdicts if p.metrics.get(name) is not None), default=None)
            if best is not None and v < (1 - c.max_relative_drop) * best:
                reasons.append(f"{name} collapsed: {v:.4f} < (1 - {c.max_relative_drop}) x best {best:.4f}")
        reasons += self._fm_reasons(metrics.get("fm_action_error"))
        verdict = Verdict(step, not reasons, reasons, metrics)
        hook = load_hook(c.closed_loop_hook)
        if verdict.eligible and hook is not None and pretrained_dir is not None:
            verdict.closed_loop = float(hook(Path(pretrained_dir), step))
        self.verdicts.append(verdict)
        return verdict

    def _near_chance(self, metrics: dict) -> tuple:
        """(gap, rank_acc, reasons) pooled over the negative types where the kinematic scorer is near chance.

        Pooled pair-weighted from the per-type figures of ``metrics`` (``MetricAccumulator.result``),
        which gains ``acceptance_types`` / ``acceptance_rank_acc`` / ``acceptance_shuffle_gap`` /
        ``acceptance_kinematic_rank_acc`` so that the decision log shows what was read.
        """
        c = self.cfg
        kin, n = metrics.get("kinematic_rank_acc_by_type") or {}, metrics.get("n_pairs_by_type") or {}
        types = sorted(t for t, k in kin.items() if k is not None and k <= c.kinematic_near_chance and n.get(t))
        metrics["acceptance_types"] = types
        if not types:
            return None, None, [f"no negative type where the kinematic scorer is near chance (RankAcc <= "
                                f"{c.kinematic_near_chance}; by type {kin}): the ranking is not measured beyond "
                                f"the shortcut"]
        w = {t: n[t] / sum(n[t] for t in types) for t in types}
        pooled = lambda d: sum(w[t] * d[t] for t in types)  # noqa: E731
        acc, gap = pooled(metrics["rank_acc_by_type"]), pooled(metrics["shuffle_gap_by_type"])
        k = pooled(kin)
        metrics.update(acceptance_rank_acc=acc, acceptance_shuffle_gap=gap, acceptance_kinematic_rank_acc=k)
        reasons = []
        if acc < k + c.min_margin_over_kinematic:
            reasons.append(f"rank_acc {acc:.4f} on the near-chance types {types} does not beat the kinematic "
                           f"scorer's {k:.4f} by the registered {c.min_margin_over_kinematic}: the shortcut explains it")
        return gap, acc, reasons

    def _fm_reasons(self, fm) -> list:
        """FM-divergence check against the lowest finite FM error of the earlier verdicts."""
        growth = self.cfg.max_fm_growth
        if growth is None or fm is None:
            return []
        if not math.isfinite(fm):
            return [f"fm_action_error {fm} is not finite"]
        seen = [p.metrics.get("fm_action_error") for p in self.verdicts]
        best = min((x for x in seen if x is not None and math.isfinite(x)), default=None)
        if best is not None and fm > growth * best:
            return [f"fm_action_error diverged: {fm:.4g} > {growth} x best {best:.4g}"]
        return []

    def selected(self) -> Verdict | None:
        """The best eligible checkpoint (ties: the lower FM action error, then the earlier one)."""
        eligible = [v for v in self.verdicts if v.eligible]
        if not eligible:
            return None
        if self.cfg.closed_loop_hook:
            key = lambda v: (v.closed_loop if v.closed_loop is not None else float("-inf"))  # noqa: E731
        else:
            key = lambda v: (v.metrics.get(self.cfg.select_metric) if v.metrics.get(self.cfg.select_metric) is not None  # noqa: E731
                             else float("-inf"))
        def fm(v):
            x = v.metrics.get("fm_action_error")
            return x if x is not None and math.isfinite(x) else float("inf")

        best = eligible[0]
        for v in eligible[1:]:
            if key(v) > key(best) or (key(v) == key(best) and fm(v) < fm(best)):
                best = v
        return best

    def selection_info(self) -> dict:
        sel = self.selected()
        by = "closed_loop_hook" if self.cfg.closed_loop_hook else self.cfg.select_metric
        return {
            "step": None if sel is None else sel.step,
            "split": self.split,
            "selected_by": by,
            "tie_break": "lower fm_action_error, then the earlier step",
            "value": None if sel is None else (sel.closed_loop if self.cfg.closed_loop_hook else sel.metrics.get(by)),
            "acceptance_sha256": self.cfg.sha256(),
            "acceptance": self.cfg.to_dict(),
            "n_eligible": sum(v.eligible for v in self.verdicts),
            "n_judged": len(self.verdicts),
        }

    # ---- persistence ---------------------------------------------------------------------------
    def write(self, run_dir: Path) -> None:
        run_dir = Path(run_dir)
        _atomic_json(run_dir / "acceptance.json", {"acceptance": self.cfg.to_dict(),
                                                    "verdicts": [v.to_dict() for v in self.verdicts]})
        _atomic_json(run_dir / SELECTION_NAME, self.selection_info())

    @classmethod
    def read(cls, run_dir: Path, cfg: AcceptanceConfig) -> "Acceptance":
        path = Path(run_dir) / "acceptance.json"
        acc = cls(cfg)
        if path.is_file():
            d = json.loads(path.read_text())
            # thresholds added after the run was written read as their defaults (e.g. max_fm_growth)
            if with_defaults(d["acceptance"], AcceptanceConfig().to_dict()) != cfg.to_dict():
                raise ValueError(f"{path}: the acceptance thresholds registered for this run differ from the train "
                                 f"config's ({d['acceptance']} vs {cfg.to_dict()}); they cannot change mid-run")
            acc.verdicts = [Verdict(**v) for v in d["verdicts"]]
        return acc


def _atomic_json(path: Path, obj) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")
