"""`srwm-label inspect`: what a built dataset holds, read from its plain files."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np

from srwm.datasets import schema
from srwm.labeling.kinematic import rank_acc_by_type
from srwm.timebase import TimeBase


def _load(root: Path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    meta = json.loads((root / "meta" / "srwm.json").read_text())
    return LeRobotDataset(meta["repo_id"], root=root), meta


def summary(root: str | Path) -> str:
    import pyarrow.parquet as pq

    root = Path(root)
    ds, meta = _load(root)
    hf = schema.frame_columns(ds.hf_dataset)
    eps = [json.loads(l) for l in (root / "meta" / "srwm_episodes.jsonl").read_text().splitlines()]
    n_leaves = {e["dataset_episode"]: len(e["taskspec"]["goal_leaves"]) for e in eps}
    ep_idx = np.asarray(hf["episode_index"])
    lines = [f"dataset   {root}  ({meta['repo_id']}, schema {meta['label_schema_version']}, "
             f"manifest {meta['manifest']} {meta['manifest_hash'][:12]})",
             f"episodes  {ds.num_episodes}   frames {ds.num_frames}   fps {ds.fps}   "
             f"cameras {', '.join(f'{k}={v}' for k, v in meta['cameras'].items())}",
             "tasks"]
    for ti, t in ds.meta.tasks.iterrows() if hasattr(ds.meta.tasks, "iterrows") else []:
        mine = [e for e in eps if e["language"] == ti]
        ok = sum(1 for e in mine if e["success"])
        # the dataset's own task index first, then the benchmark's (suite, task id) it came from
        src = sorted({f"{e['suite']} {e['task_id']}" for e in mine})
        lines.append(f"  [{t['task_index']}] ({', '.join(src)}) {ti}   episodes {len(mine)}, success {ok}/{len(mine)}")
    lines.append("coverage  (fraction of frames with mask 1; per-leaf labels over real leaves)")
    leaf_ok = np.zeros((len(ep_idx), schema.MAX_LEAVES), bool)
    for e, L in n_leaves.items():
        leaf_ok[ep_idx == e, :L] = True
    for k in [c for c in hf if c.startswith("mask.")]:
        v = np.asarray(hf[k], dtype=np.float32)
        if v.ndim == 2 and v.shape[1] == schema.MAX_LEAVES:
            cov = v[leaf_ok].mean() if leaf_ok.any() else 0.0
        else:
            cov = v.mean()
        lines.append(f"  {k[5:]:<24} {cov:6.3f}")
    ph = np.asarray(hf["label.phase"]).reshape(-1)
    pm = np.asarray(hf["mask.phase"]).reshape(-1) > 0
    cnt = Counter(ph[pm].tolist())
    lines.append(f"phases    (defined frames {pm.sum()}/{len(pm)})")
    for i, name in enumerate(schema.PHASES):
        if cnt.get(i):
            lines.append(f"  {name:<12} {cnt[i]:6d}")
    splits = meta.get("splits") or {}
    if splits:
        lines.append("splits    " + "   ".join(f"{k} {v}" for k, v in splits.items())
                     + f"   (placement {meta.get('placement')}; test inits kept apart: {len(meta.get('test_inits', []))})")
    b = meta.get("build") or {}
    if b:
        lines.append(f"sources   {b.get('source_episodes', 0)} source episodes, "
                     f"{b.get('failed_source_episodes', 0)} failed (dropped), {b.get('retries', 0)} retries "
                     f"({b.get('retried_then_succeeded', 0)} retried then succeeded)")
        for reason in b.get("failure_reasons", [])[:5]:
            lines.append(f"  failure: {reason[:110]}")
        for t in b.get("failed_by_task", []):
            lines.append(f"  {t['suite']} task {t['task_id']}: {t['failed']}/{t['of']} source episodes dropped"
                         f" ({'; '.join(t['reasons'])[:80]})  {t['language']}")
    for t in (b or {}).get("handovers_by_task", []):
        why = ", ".join(f"{k} {v}" for k, v in t["by_reason"].items()) or "-"
        lines.append(f"handover  {t['suite']} task {t['task_id']}: {t['attempts']} policy rollouts, {t['handovers']} "
                     f"handed over ({why}), {t['recovered']} recovered by the expert, {t['policy_solved']} solved by "
                     f"the policy, {t['failed']} failed (not kept); {t['kept']}/{t['episodes']} episodes kept")
        for reason in t["failure_reasons"][:3]:
            lines.append(f"  failure: {reason[:110]}")
    fx = np.asarray(hf["mask.fixture_state"], np.float32) if "mask.fixture_state" in hf else None
    fleaf = np.zeros_like(leaf_ok)
    for e in eps:
        for i, lf in enumerate(e["taskspec"]["goal_leaves"]):
            if lf.get("fixture"):
                fleaf[ep_idx == e["dataset_episode"], i] = True
    if fx is not None and fleaf.any():
        st = np.asarray(hf["label.fixture_state"])[fleaf & (fx > 0)]
        rest = np.asarray(hf["label.fixture_rest"], np.float32)[fleaf] if "label.fixture_rest" in hf \
            else np.zeros(1)
        lines.append(f"fixture   state coverage on fixture leaves {fx[fleaf].mean():.3f}; open/on {int((st == 1).sum())}, "
                     f"closed/off {int((st == 0).sum())} ({int((rest > 0).sum())} by the rest tolerance "
                     f"{meta.get('fixture_rest_tol')})")
    neg_p = root / "negatives.parquet"
    if neg_p.exists():
        t = pq.read_table(neg_p)
        rows = t.to_pylist()
        dropped = (b.get("negatives") or {}).get("dropped_replay", {})
        tb, _ = TimeBase.of_dataset(root, meta)
        lines.append(f"negatives {len(rows)}   (H {tb.chunk}, J {tb.segments} control steps; "
                     f"dropped for replay error > {meta.get('replay_tol')}: {sum(dropped.values())})")
        by = Counter(r["type"] for r in rows)
        # the kinematic shortcut baseline (labeling.kinematic): near 0.5 = kinematics alone cannot tell the pair apart
        sub = np.asarray(hf["action.substeps"], np.float64)
        kin = rank_acc_by_type(rows, {e: sub[ep_idx == e].reshape(-1, sub.shape[-1]) for e in set(ep_idx.tolist())})
        for k in [t for t in schema.NEGATIVE_TYPES if t in schema.DEFAULT_NEGATIVE_TYPES or t in by]:
            ex = [r for r in rows if r["type"] == k and r.get("executed")]
            diff = sum(1 for r in ex if r.get("same_outcome") is False)
            frac = f"{diff / len(ex):.2f}" if ex else "-"
            ka = f"{kin[k][0]:.2f}" if k in kin else "-"
            lines.append(f"  {k:<24} {by.get(k, 0):5d}   outcome differs {diff}/{len(ex)} = {frac}   "
                         f"same outcome as positive: {len(ex) - diff}   dropped {dropped.get(k, 0)}   "
                         f"kinematic RankAcc {ka}")
        if "near_miss" in _negative_types(root):
            lines += _near_miss_lines(eps, rows, tb.chunk, int(meta["stride"]), dropped.get("near_miss", 0))
    return "\n".join(lines)


def _negative_types(root: Path) -> list[str]:
    """The build manifest's `[negatives] types` (its provenance attachment); [] where it cannot be read."""
    from srwm.datasets.provenance import read_provenance

    try:
        m = json.loads(read_provenance(root / "provenance.mcap")["attachments"]["manifest.json"])
        return list((m.get("negatives") or {}).get("types") or [])
    except (OSError, KeyError, ValueError):
        return []


def _near_miss_lines(eps: list[dict], rows: list[dict], H: int, stride: int, dropped: int) -> list[str]:
    """Per task: how many policy rollouts got a near_miss row, and why the others did not (``near_miss_census``)."""
    from srwm.labeling.negatives_nearmiss import NO_NEAR_MISS, near_miss_census

    out = []
    for t in near_miss_census(eps, rows, H, stride):
        why = ", ".join(f"{k} {t[k]}" for k in NO_NEAR_MISS if t[k]) or "-"
        out.append(f"near_miss {t['suite']} task {t['task_id']}: {t['near_miss']}/{t['episodes']} policy rollouts with "
                   f"a near_miss row; without: {why}  {t['language']}")
    if out and dropped:
        out.append(f"  near_miss rows dropped for replay error (all tasks): {dropped}")
    return out


def plot_episode(root: str | Path, episode: int, out: str | Path, n_strip: int = 8) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    root = Path(root)
    ds, meta = _load(root)
    hf = schema.frame_columns(ds.hf_dataset)
    ep_idx = np.asarray(hf["episode_index"])
    rows = np.flatnonzero(ep_idx == episode)
    if not len(rows):
        raise ValueError(f"{root}: no episode {episode} (has {ds.num_episodes})")
    eps = [json.loads(l) for l in (root / "meta" / "srwm_episodes.jsonl").read_text().splitlines()]
    info = next(e for e in eps if e["dataset_episode"] == episode)
    L = len(info["taskspec"]["goal_leaves"])
    col = lambda k: np.asarray(hf[k])[rows]
    picks = np.linspace(0, len(rows) - 1, n_strip).round().astype(int)
    cam = "observation.images.image"
    fig = plt.figure(figsize=(12, 9))
    gs = fig.add_gridspec(6, n_strip, height_ratios=[1.3, 1, 1, 1, 1, 1])
    for j, p in enumerate(picks):
        ax = fig.add_subplot(gs[0, j])
        img = ds[int(rows[p])][cam].numpy().transpose(1, 2, 0)
        ax.imshow(img)
        ax.set_title(f"t={p}", fontsize=8)
        ax.axis("off")
    t = np.arange(len(rows))

    def timeline(r, keys, title):
        ax = fig.add_subplot(gs[r, :])
        for k, lab in keys:
            v, m = col(f"label.{k}"), col(f"mask.{k}")
            v = v.reshape(len(rows), -1).astype(float)
            m = m.reshape(len(rows), -1)
            for i in range(min(v.shape[1], L if v.shape[1] == schema.MAX_LEAVES else v.shape[1])):
                y = np.where(m[:, i] > 0, v[:, i], np.nan)
                ax.step(t, y, where="post", label=f"{lab}{i if v.shape[1] > 1 else ''}")
        ax.set_ylabel(title, fontsize=8)
        ax.legend(fontsize=7, loc="upper left", ncol=4)
        return ax

    timeline(1, [("contact", "contact"), ("grasp", "grasp")], "contact / grasp")
    timeline(2, [("predicate", "pred")], "predicates")
    timeline(3, [("establish", "est"), ("preserve", "pres")], "establish / preserve")
    ax = timeline(4, [("phase", "phase")], "phase")
    ax.set_yticks(range(len(schema.PHASES)), schema.PHASES, fontsize=7)
    ax = timeline(5, [("fixture_state", "fx"), ("conjunction", "conj")], "fixture / conj")
    ax.set_xlabel("frame")
    fig.suptitle(f"episode {episode}: {info['language']} ({'success' if info['success'] else 'failure'})",
                 fontsize=10)
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=80)
    plt.close(fig)
    return out
