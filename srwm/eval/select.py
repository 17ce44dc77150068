"""Checkpoint selection the paper's way: eligible checkpoints ranked by closed-loop validation success.

The appendix algorithm "Stage-aware training with checkpoint acceptance" keeps a checkpoint
only when it passes the registered shuffle margin and semantic floors, and ranks the
eligible ones by success on a short closed-loop validation set. Training judges eligibility
(``RUN/acceptance.json``); this module runs the closed loop, after training, because the
trainer does not import the evaluator:

    srwm-eval select data_manifests/runs/<name>_select.toml

The run config registers the validation set: ``placement = "sampled"``, ``placement_split =
"val"``, its placement seeds, tasks, seeds and rules (Candidate 0 by default), and one
``[[checkpoints]]`` entry per training run directory. Every eligible checkpoint still on disk
(``keep_every`` in the train config keeps a registered subset) is evaluated; the best success
rate wins, ties broken by the lower validation FM error, then the earlier step. The training
run's ``selection.json`` then names that step, ``selected_by = "closed_loop_validation"``, the
rollouts it used (run directory, record keys, run-config hash) and every candidate's rate.
A config on official test inits is refused.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

from srwm.atomic import atomic_write_text
from srwm.records import outcomes as R
from srwm.eval.protocol import CheckpointEntry, RunConfig, RunConfigError

SELECTED_BY = "closed_loop_validation"


def eligible_steps(train_run: Path) -> dict[int, dict]:
    """step -> its acceptance verdict, for the eligible checkpoints that still exist on disk."""
    path = train_run / "acceptance.json"
    try:
        verdicts = json.loads(path.read_text())["verdicts"]
    except FileNotFoundError:
        raise RunConfigError(f"{train_run}: no acceptance.json (not a finished srwm-train run?)") from None
    out = {}
    for v in verdicts:
        pm = train_run / "checkpoints" / f"{int(v['step']):06d}" / "pretrained_model"
        if v["eligible"] and pm.is_dir():
            out[int(v["step"])] = v
    return out


def select(cfg: RunConfig, out: Path, workers: int = 1, resume: bool = False, checkpoints=None) -> dict[str, dict]:
    """Evaluate every eligible checkpoint of each registered training run on the validation
    placements and write each run's ``selection.json``; -> {run name: selection}. `checkpoints`:
    only these registered run names now (one finished run before the other), each such stage in its own
    `out` (the checkpoints it expands to make its own run config)."""
    from srwm.eval.parallel import evaluate

    if not cfg.sampled or cfg.placement_split != "val":
        raise RunConfigError(f"{cfg.path}: checkpoint selection runs on sampled validation placements "
                             "(placement = 'sampled', placement_split = 'val'), never on test inits")
    if len(cfg.decision.rules) != 1:
        raise RunConfigError(f"{cfg.path}: selection ranks by one registered rule, got {list(cfg.decision.rules)}")
    out = Path(out)
    _, names = cfg.stage(checkpoints=checkpoints)
    entries, runs = [], {}
    for ck in (c for c in cfg.checkpoints if c.name in names):
        run = Path(cfg.resolve(ck.path))
        steps = {s: v for s, v in eligible_steps(run).items() if s >= ck.min_step}
        if not steps:
            raise RunConfigError(f"{run}: no eligible checkpoint at step >= {ck.min_step} on disk to select from")
        runs[ck.name] = (run, steps)
        entries += [CheckpointEntry(f"{ck.name}@{s:06d}", str(run / "checkpoints" / f"{s:06d}" / "pretrained_model"))
                    for s in sorted(steps)]
    expanded = dataclasses.replace(cfg, checkpoints=tuple(entries))
    evaluate(expanded, out, workers=workers, resume=resume)
    rows = R.read_rollouts(sorted((out / "rollouts").glob(f"*{R.ROLLOUTS_SUFFIX}")))
    by_sha: dict[str, list] = {}
    for r in rows:
        by_sha.setdefault(r.checkpoint_sha256, []).append(r)
    from srwm.eval.policy import weights_sha256  # records name checkpoints by their weights' hash

    result = {}
    for name, (run, steps) in runs.items():
        cands = {}
        for s, verdict in steps.items():
            sha = weights_sha256(str(run / "checkpoints" / f"{s:06d}" / "pretrained_model"))
            mine = by_sha.get(sha, [])
            if not mine:
                raise RunConfigError(f"{out}: no validation rollout of {name} step {s}")
            fm = verdict["metrics"].get("fm_action_error")
            cands[s] = dict(success=sum(r.success for r in mine) / len(mine), n=len(mine),
                            fm_action_error=fm if fm is not None and math.isfinite(fm) else None,
                            checkpoint_sha256=sha)
        best = min(cands, key=lambda s: (-cands[s]["success"], cands[s]["fm_action_error"] or math.inf, s))
        acc = json.loads((run / "acceptance.json").read_text()).get("acceptance", {})
        sel = dict(step=best, split="val", selected_by=SELECTED_BY, value=cands[best]["success"],
                   tie_break="lower fm_action_error, then the earlier step", acceptance=acc,
                   n_eligible=len(steps), min_step=ck.min_step, candidates={str(s): c for s, c in sorted(cands.items())},
                   validation=dict(run_dir=str(out), run_config=cfg.path, run_config_sha256=cfg.hash(),
                                   tasks=list(cfg.tasks), placement_seeds=list(cfg.placement_seeds),
                                   seeds=list(cfg.seeds), rules=list(cfg.decision.rules),
                                   rollout_keys=sorted(p.name[:-len(R.ROLLOUTS_SUFFIX)]
                                                       for p in (out / "rollouts").glob(f"{name}@*{R.ROLLOUTS_SUFFIX}"))))
        atomic_write_text(run / "selection.json", json.dumps(sel, indent=2) + "\n")
        result[name] = sel
    return result


__all__ = ["select", "eligible_steps", "SELECTED_BY"]
