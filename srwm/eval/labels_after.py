"""Ground truth for every closed-loop decision (beyond the paper).

Each evaluated rollout is labeled afterwards by srwm's own labeler from its stored
simulator states (``recorder.label_states``: the same signals and event logic the
datasets use), so every replan's prediction can be compared with what then
happened over the steps it actually executed. The true violation of a replan is
computed by the selector's own rule (``selector.earliest_violation``) applied to
the true labels at the executed segment boundaries, so predicted and true use one
definition. Outputs: violation precision / recall over replans, establishment
agreement, per-episode timeline PNGs (true semantics vs predicted, chosen
candidate, repairs, fallbacks), and a graded outcome per rollout (contact with /
stable grasp of a goal leaf's target, furthest pick-and-place phase, a leaf
established) summed per (checkpoint, rule): a closed-loop figure that is not
all-zero while success still is.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from srwm.atomic import atomic_write_text
from srwm.timebase import TimeBase
from srwm.vocab import MAX_LEAVES, PHASES

BIG = 20.0  # logit of a certain true label


@dataclass
class ReplanTruth:
    step: int
    executed_segments: int
    predicted: bool  # a violation predicted inside the executed segments
    true: bool  # a violation happened there (same rule on the true labels)
    predicted_establish: bool
    true_establish: bool


def true_heads(labels, t: int, tb: TimeBase, m: int, n_leaves: int) -> dict:
    """True labels of control step t and the m segment ends after it (``tb.segment_ends``) as head-shaped
    logits (batch-free)."""
    import torch

    b = tb.segment_ends(t, m)
    L = MAX_LEAVES

    def leafpad(x):
        out = np.zeros((len(b), L), np.float32)
        out[:, :n_leaves] = x[:, :n_leaves]
        return out

    est = np.stack([labels.establish[max(b[j - 1] + 1, 0): b[j] + 1].any(0) if j else labels.establish[b[0]]
                    for j in range(len(b))]).astype(np.float32)
    pres = labels.preserve[b].astype(np.float32)
    fix = (labels.fixture_state[b] == 1).astype(np.float32)
    pv = np.array([labels.phase_valid[b[j - 1] + 1: b[j] + 1].all() for j in range(1, len(b))], np.float32)
    phase = np.full((len(b), len(PHASES)), -BIG, np.float32)
    phase[np.arange(len(b)), labels.phase[b]] = BIG
    lg = lambda x: torch.from_numpy((2 * np.asarray(x, np.float32) - 1) * BIG)  # noqa: E731
    return {"establish": lg(leafpad(est)), "preserve": lg(leafpad(pres)), "fixture_state": lg(leafpad(fix)),
            "grasp": lg(labels.grasp[b].astype(np.float32)), "phase_valid": lg(pv), "phase": torch.from_numpy(phase)}


def replan_truths(labels, replans: list[dict], tb: TimeBase, n_leaves: int, T: int) -> list[ReplanTruth]:
    import torch

    from srwm.model.selector import earliest_violation

    lm = torch.zeros(MAX_LEAVES, dtype=torch.bool)
    lm[:n_leaves] = True
    out = []
    for rp in replans:
        m = min(rp["executed"], T - 1 - rp["step"]) // tb.segment_len
        if m < 1 or not rp["heads"]:
            continue
        j_true = int(earliest_violation(true_heads(labels, rp["step"], tb, m, n_leaves), leaf_mask=lm))
        j_pred = rp["violation"] if rp["violation"] is not None else 10 ** 6
        est_pred = np.asarray(rp["heads"]["establish"])[1: m + 1, :n_leaves] >= 0.5
        b = tb.segment_ends(rp["step"], m)
        est_true = labels.establish[b[0] + 1: b[-1] + 1, :n_leaves].any()
        out.append(ReplanTruth(rp["step"], m, j_pred < m, j_true < m, bool(est_pred.any()), bool(est_true)))
    return out


def precision_recall(truths: list[ReplanTruth]) -> dict:
    tp = sum(t.predicted and t.true for t in truths)
    fp = sum(t.predicted and not t.true for t in truths)
    fn = sum(t.true and not t.predicted for t in truths)
    est_agree = [t.predicted_establish == t.true_establish for t in truths]
    return dict(replans=len(truths), true_violations=tp + fn, predicted_violations=tp + fp,
                violation_precision=tp / (tp + fp) if tp + fp else None,
                violation_recall=tp / (tp + fn) if tp + fn else None,
                establish_agreement=float(np.mean(est_agree)) if est_agree else None)


#: the pick-and-place phases in the order a successful episode reaches them (interact / transition excluded)
LADDER = PHASES[:6]


@dataclass(frozen=True)
class Graded:
    """How far one rollout got, from its true labels (any time step, goal leaves only)."""

    contact: bool  # the gripper touched a goal leaf's target
    grasp: bool  # a stable grasp of it (both pads, held)
    established: bool  # a goal leaf became true
    furthest_phase: str  # furthest of LADDER reached on a labeled step
    min_eef_target_cm: float  # closest the end effector came to a goal leaf's target
    max_lift_cm: float  # highest a goal leaf's target rose above where it started

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def graded_outcome(labels, n_leaves: int, sig=None) -> Graded:
    """``sig``: the EpisodeSignals the labels came from (distances and lift; nan without it)."""
    def hit(x, m):
        return bool((np.asarray(x)[:, :n_leaves] & np.asarray(m)[:, :n_leaves]).any())

    phases = np.asarray(labels.phase)[np.asarray(labels.phase_mask, bool)]
    on_ladder = phases[phases < len(LADDER)]
    furthest = LADDER[int(on_ladder.max())] if len(on_ladder) else LADDER[0]
    dist = lift = float("nan")
    if sig is not None:
        tp = np.asarray(sig.target_pos, float)[:, :n_leaves]  # (T, L, 3)
        dist = 100.0 * float(np.nanmin(np.linalg.norm(tp - np.asarray(sig.eef_pos, float)[:, None], axis=-1)))
        lift = 100.0 * float(np.nanmax(tp[:, :, 2] - tp[:1, :, 2]))
    return Graded(hit(labels.contact_leaf, labels.contact_leaf_mask), hit(labels.grasp_leaf, labels.grasp_leaf_mask),
                  hit(labels.establish, labels.establish_mask), furthest, dist, lift)


def graded_summary(per_rollout: dict[str, dict]) -> dict[str, dict]:
    """Counts per "<checkpoint> / <rule>" (the job key's first and last parts) of graded rollouts."""
    out: dict[str, dict] = {}
    for key, r in sorted(per_rollout.items()):
        parts = key.split("__")
        g = out.setdefault(f"{parts[0]} / {parts[-1]}", {"n": 0, "success": 0, "contact": 0, "grasp": 0,
                                                        "established": 0, "furthest_phase": {},
                                                        "min_eef_target_cm": [], "max_lift_cm": []})
        g["n"] += 1
        g["min_eef_target_cm"].append(r["min_eef_target_cm"])
        g["max_lift_cm"].append(r["max_lift_cm"])
        for k in ("success", "contact", "grasp", "established"):
            g[k] += int(bool(r[k]))
        fp = g["furthest_phase"]
        fp[r["furthest_phase"]] = fp.get(r["furthest_phase"], 0) + 1
    for g in out.values():  # medians over the group's rollouts
        for k in ("min_eef_target_cm", "max_lift_cm"):
            g[k] = float(np.nanmedian(g[k])) if np.isfinite(g[k]).any() else None
    return out


def plot_timeline(path: Path, labels, replans: list[dict], truths: list[ReplanTruth], title: str, n_leaves: int,
                  tb: TimeBase):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    T = len(labels.phase)
    fig, ax = plt.subplots(4, 1, figsize=(11, 8), sharex=True)
    ax[0].step(range(T), labels.phase, where="post", color="k")
    ax[0].set_yticks(range(len(PHASES)), PHASES, fontsize=6)
    ax[0].set_title(title, fontsize=8)
    ax[0].set_ylabel("true phase", fontsize=7)
    for leaf in range(n_leaves):
        ax[1].plot(labels.predicate[:, leaf] + 0.02 * leaf, label=f"leaf {leaf} holds")
    ax[1].plot(labels.grasp, "--", label="grasp")
    ax[1].legend(fontsize=6, loc="upper left")
    ax[1].set_ylabel("truth", fontsize=7)
    for rp in replans:
        if not rp["heads"]:
            continue
        est = np.asarray(rp["heads"]["establish"])[:, :n_leaves].max(-1)
        pres = np.asarray(rp["heads"]["preserve"])[:, :n_leaves].max(-1)
        xs = tb.segment_ends(rp["step"], len(est) - 1)
        ax[2].plot(xs, est, "b-", lw=0.8)
        ax[2].plot(xs, pres, "g-", lw=0.8)
    ax[2].set_ylabel("pred est(b)/pres(g)", fontsize=7)
    for rp in replans:
        c = "r" if rp["origin"].startswith("fallback") else ("orange" if rp["repaired"] else "k")
        ax[3].axvline(rp["step"], color=c, lw=0.6)
        ax[3].text(rp["step"], 0.8, rp["origin"], fontsize=5, rotation=90)
    for t in truths:
        if t.predicted:
            ax[3].plot(t.step, 0.3, "rv", ms=4)
        if t.true:
            ax[3].plot(t.step, 0.1, "k^", ms=4)
    ax[3].set_ylabel("choice / viol.\n(red v pred, ^ true)", fontsize=7)
    ax[3].set_xlabel("control step")
    fig.subplots_adjust(left=0.12, right=0.98, top=0.95, bottom=0.07, hspace=0.25)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _write_truth(run_dir: Path, per_rollout: dict, all_truths: list, n_logs: int, drawn: int) -> dict:
    summary = precision_recall(all_truths) | {"rollouts": n_logs, "timelines": drawn}
    graded = graded_summary(per_rollout)
    atomic_write_text(run_dir / "ground_truth.json",
                      json.dumps({"summary": summary, "graded": graded, "rollouts": per_rollout}, indent=1))
    return summary | {"graded": graded}


def _done_before(run_dir: Path) -> dict[str, dict]:
    """Rollouts a previous (possibly interrupted) `label_run` already labeled: job key -> its entry."""
    f = run_dir / "ground_truth.json"
    if not f.exists():
        return {}
    try:
        old = json.loads(f.read_text())["rollouts"]
    except (json.JSONDecodeError, KeyError) as e:
        raise ValueError(f"{f}: not a ground-truth file of srwm-eval label ({e}); move it away to relabel") from None
    return {k: v for k, v in old.items() if "truths" in v}


def label_run(run_dir: Path, plots: int = 4, resume: bool = False) -> dict:
    """Label every rollout log of a run directory; write `ground_truth.json` and timeline PNGs.

    The file is rewritten after every task, so ``resume=True`` reuses the rollouts it already holds
    (their replan truths are stored with them) and labels only the rest."""
    from tqdm import tqdm

    from srwm.labeling.bddl import parse_bddl
    from srwm.labeling.fixtures import resolve_fixture_joints
    from srwm.labeling.sim.env import make_env, task_ref
    from srwm.labeling.sim.recorder import label_states
    from srwm.labeling.sim.scene import body_poses, set_model_scene

    run_dir = Path(run_dir)
    # a log being written is ".<key>.npz.<random>.tmp.npz" until its atomic rename (srwm.atomic): never read one
    logs = sorted(f for f in (run_dir / "logs").glob("*.npz") if not f.name.endswith(".tmp.npz"))
    if not logs:
        raise FileNotFoundError(f"{run_dir}: no rollout logs under logs/")
    before = _done_before(run_dir) if resume else {}
    all_truths, per_rollout, drawn = [], {}, 0
    by_task: dict[tuple, list] = {}
    for f in logs:
        if f.stem in before:  # a log's name is its job key
            per_rollout[f.stem] = before[f.stem]
            all_truths += [ReplanTruth(*t) for t in before[f.stem]["truths"]]
            continue
        with np.load(f) as z:
            meta = json.loads(str(z["meta"]))
        by_task.setdefault((meta["suite"], meta["task"]), []).append((f, meta))
    bar = tqdm(total=len(logs), initial=len(per_rollout), desc=f"label {run_dir.name}", unit="rollout")
    for (suite, task), items in sorted(by_task.items()):
        ref = task_ref(suite, task)
        spec = resolve_fixture_joints(parse_bddl(ref.bddl_path))
        env = make_env(ref.bddl_path, render=False)
        own_scene = body_poses(env)
        try:
            for f, meta in items:
                with np.load(f) as z:
                    states, replans = z["states"], json.loads(str(z["replans"]))
                    # the rollout's fixture poses: a reset under another seed than this env's (a
                    # sampled placement) put the cabinet or the stove up to 1.5 cm elsewhere; a log
                    # from before they were stored gets the env's own
                    scene = (z["body_pos"], z["body_quat"]) if "body_pos" in z.files else own_scene
                set_model_scene(env, *scene)
                sig, labels = label_states(env, spec, states)
                tb = TimeBase.of_log(meta, str(f))
                truths = replan_truths(labels, replans, tb, spec.n_leaves, len(states))
                all_truths += truths
                per_rollout[meta["job"]] = (precision_recall(truths) | {"success": meta["success"]}
                                            | graded_outcome(labels, spec.n_leaves, sig).as_dict()
                                            | {"truths": [list(dataclasses.astuple(t)) for t in truths]})
                if drawn < plots:
                    plot_timeline(run_dir / "timelines" / f"{meta['job']}.png", labels, replans, truths,
                                  meta["job"], spec.n_leaves, tb)
                    drawn += 1
                bar.update(1)
        finally:
            env.close()
        _write_truth(run_dir, per_rollout, all_truths, len(logs), drawn)  # a resumable point per task
    bar.close()
    return _write_truth(run_dir, per_rollout, all_truths, len(logs), drawn)


__all__ = ["ReplanTruth", "true_heads", "replan_truths", "precision_recall", "plot_timeline", "label_run", "LADDER",
           "Graded", "graded_outcome", "graded_summary"]
