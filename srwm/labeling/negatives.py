"""Hard negatives: counterfactual action chunks from a positive episode (paper §4.6, DESIGN §6).

For sampled anchor frames of a positive episode, an H-step control chunk is perturbed:

    segment_shuffle          the chunk's J segments in a random non-identity order
    reversed_approach_grasp  the chunk around the gripper-close onset with its grasp part
                             moved before its approach part (close first, then reach)
    cross_trajectory         the chunk of another trajectory of the same task at the same
                             relative progress (the same trajectory, at least H steps
                             away, when the task has only one)
    release_timing           the gripper-open onset inside the chunk moved by delta steps

Negatives keep the positive's units (raw LIBERO OSC deltas, the dataset's `action`
normalisation). Each negative -- and the positive chunk, as the reference -- is
*executed* from the stored simulator state at the anchor; the labels over the stored
prefix + executed steps give its semantic outcome (predicates, contact, grasp, phase,
conjunction) at each of the J segment boundaries, so a "negative" that in fact reaches
the positive's outcome is known (`same_outcome`).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from srwm.labeling.events import EpisodeSignals, label_episode
from srwm.labeling.sim.env import set_state
from srwm.labeling.sim.signals import SignalReader
from srwm.labeling.taskspec import TaskSpec

GRIP = 6


def _onsets(actions: np.ndarray, closing: bool) -> np.ndarray:
    g = actions[:, GRIP]
    if closing:
        hit = (g[:-1] <= 0) & (g[1:] > 0)
    else:
        hit = (g[:-1] > 0) & (g[1:] <= 0)
    return np.flatnonzero(hit) + 1


def _anchor_near(onset: int, H: int, T: int, stride: int, rng) -> int | None:
    """A frame-aligned anchor step a with a < onset < a + H - 1 and a + H <= T."""
    lo, hi = max(0, onset - H + 2), min(onset - 1, T - H)
    cand = [a for a in range(lo, hi + 1) if a % stride == 0]
    return int(rng.choice(cand)) if cand else None


def _onset_anchor(acts, closing: bool, H: int, stride: int, rng) -> tuple[int, int] | None:
    """A random gripper closing (or opening) onset and a chunk anchor around it, or None."""
    ons = _onsets(acts, closing=closing)
    if not len(ons):
        return None
    onset = int(rng.choice(ons))
    a = _anchor_near(onset, H, len(acts), stride, rng)
    return None if a is None else (onset, a)


def _perturb(kind: str, ep: dict, others: list[dict], a: int, H: int, J: int, stride: int, rng):
    """-> (anchor, negative actions (H, 7), params) or None when this episode admits none."""
    acts = ep["actions"]
    T = len(acts)
    if kind == "segment_shuffle":
        if J < 2:
            return None
        segs = np.array_split(np.arange(H), J)
        perm = np.arange(J)
        while (perm == np.arange(J)).all():
            perm = rng.permutation(J)
        order = np.concatenate([segs[i] for i in perm])
        return a, acts[a:a + H][order], {"permutation": perm.tolist()}
    if kind == "reversed_approach_grasp":
        hit = _onset_anchor(acts, True, H, stride, rng)
        if hit is None:
            return None
        g, a = hit
        neg = np.concatenate([acts[g:a + H], acts[a:g]])
        return a, neg, {"grasp_onset": g}
    if kind == "release_timing":
        hit = _onset_anchor(acts, False, H, stride, rng)
        if hit is None:
            return None
        r, a = hit
        span = [d for d in range(-(H // 2), H // 2 + 1) if abs(d) >= 2 and a <= r + d < a + H]
        if not span:
            return None
        d = int(rng.choice(span))
        neg = acts[a:a + H].copy()
        src = np.clip(np.arange(a, a + H) - d, 0, T - 1)
        neg[:, GRIP] = acts[src, GRIP]
        return a, neg, {"release_onset": r, "delta": d}
    if kind == "cross_trajectory":
        pool = [o for o in others if len(o["actions"]) >= H]
        if pool:
            o = pool[int(rng.integers(len(pool)))]
            To = len(o["actions"])
            ao = int(np.clip(round(a / max(T, 1) * To), 0, To - H))
        else:  # single trajectory: the same one, far enough away
            o = ep
            cand = [s for s in range(0, T - H + 1) if abs(s - a) >= H]
            if not cand:
                return None
            ao = int(rng.choice(cand))
        return a, o["actions"][ao:ao + H].copy(), {"source_episode": o["index"], "source_step": ao}
    raise ValueError(f"unknown negative type {kind!r}")


def _execute(env, reader: SignalReader, state: np.ndarray, actions: np.ndarray, gripper=None):
    set_state(env, state)
    if gripper is not None:  # robosuite's gripper controller state lives outside MuJoCo's
        inner = env.env if hasattr(env, "env") else env
        inner.robots[0].gripper.current_action = np.array(gripper, dtype=np.float64)
    frames, states = [], []
    for act in actions:
        env.step(act)
        frames.append(reader.read())
        states.append(np.asarray(reader.env.sim.get_state().flatten()))
    return frames, np.array(states)


def _outcome(spec, prefix: dict, frames, a: int, bounds: list[int]) -> dict:
    new = EpisodeSignals.stack(frames)
    sig = EpisodeSignals(**{k: np.concatenate([prefix[k][: a + 1], getattr(new, k)])
                            for k in prefix if k != "predicate_mask"})
    lab = label_episode(spec, sig)
    idx = np.array([a + b for b in bounds])
    return dict(
        predicate=lab.predicate[idx].astype(np.float32), predicate_mask=lab.predicate_mask[idx].astype(np.float32),
        contact=lab.contact[idx].astype(np.float32), contact_mask=lab.contact_mask[idx].astype(np.float32),
        grasp=lab.grasp[idx].astype(np.float32), grasp_mask=lab.grasp_mask[idx].astype(np.float32),
        phase=lab.phase[idx].astype(np.int64), phase_mask=lab.phase_mask[idx].astype(np.float32),
        conjunction=lab.conjunction[idx].astype(np.float32),
        conjunction_mask=lab.conjunction_mask[idx].astype(np.float32),
    )


def _window_of(windows, a: int, H: int):
    """The first window (index, start, end) holding the whole chunk [a, a + H)."""
    return next((w for w in windows if w[1] <= a and a + H <= w[2]), None)


def make_task_negatives(env, spec: TaskSpec, episodes: list[dict], cfg, stride: int, seed: int,
                        max_leaves: int = 4, reader: SignalReader | None = None) -> list[dict]:
    """Negatives of every episode of one task.

    episodes: dicts with index, seed, states (T+1, S), actions (T, 7), signals (the
    EpisodeSignals fields at control rate, T+1 rows), optionally gripper (T+1, 2)
    controller states (restored with each stored state) and windows [(window
    index, start step, end step)] where anchors may lie (default: the whole episode,
    window 0); a chunk must lie inside one window. cfg: manifest NegativeConfig.
    """
    H, J = cfg.chunk, cfg.segments
    bounds = [int(round(H * (j + 1) / J)) for j in range(J)]
    reader = reader or SignalReader(env, spec)
    L = spec.n_leaves
    rows = []
    for ep in episodes:
        T = len(ep["actions"])
        windows = ep.get("windows")
        windows = [(0, 0, T)] if windows is None else windows
        frames_ok = [f * stride for f in range(T // stride + 1)
                     if f * stride + H <= T and _window_of(windows, f * stride, H)]
        if not frames_ok:
            continue
        others = [o for o in episodes if o is not ep]
        for ti, kind in enumerate(cfg.types):
            rng = np.random.default_rng([seed, ep["index"], ti])
            for n in range(cfg.anchors_per_episode):
                a0 = int(rng.choice(frames_ok))
                got = _perturb(kind, ep, others, a0, H, J, stride, rng)
                if got is None:
                    break
                a, neg, params = got
                win = _window_of(windows, a, H)
                if win is None or a % stride:
                    continue  # the perturbation's own anchor left the valid windows
                pos = ep["actions"][a:a + H]
                row = dict(episode=int(ep["index"]), window=int(win[0]), type=kind, anchor_step=int(a),
                           anchor_frame=int(a // stride), stride=int(stride),
                           chunk=H, segments=J, boundaries=bounds, params=json.dumps(params),
                           actions=neg.astype(np.float32).reshape(-1).tolist(),
                           positive_actions=pos.astype(np.float32).reshape(-1).tolist(), executed=bool(cfg.execute))
                if cfg.execute:
                    g = None if ep.get("gripper") is None else ep["gripper"][a]
                    pf, ps = _execute(env, reader, ep["states"][a], pos, g)
                    nf, _ = _execute(env, reader, ep["states"][a], neg, g)
                    po = _outcome(spec, ep["signals"], pf, a, bounds)
                    no = _outcome(spec, ep["signals"], nf, a, bounds)
                    for k, v in po.items():
                        row[f"pos_{k}"] = _pad(v, L, max_leaves).reshape(-1).tolist()
                    for k, v in no.items():
                        row[f"neg_{k}"] = _pad(v, L, max_leaves).reshape(-1).tolist()
                    m = no["predicate_mask"][-1].astype(bool) & po["predicate_mask"][-1].astype(bool)
                    row["same_outcome"] = bool((no["predicate"][-1][m] == po["predicate"][-1][m]).all())
                    row["neg_success"] = bool(no["conjunction"][-1] > 0)
                    row["pos_success"] = bool(po["conjunction"][-1] > 0)
                    # how exactly a stored state replays: qpos of the executed positive vs stored
                    nq = reader.env.sim.model.nq
                    row["replay_error"] = float(np.abs(ps[-1][1:1 + nq] - ep["states"][a + H][1:1 + nq]).max())
                rows.append(row)
    return rows


def _pad(v: np.ndarray, L: int, max_leaves: int) -> np.ndarray:
    if v.ndim == 2 and v.shape[1] == L:
        out = np.zeros((v.shape[0], max_leaves), v.dtype)
        out[:, :L] = v
        return out
    return v


def write_table(rows: list[dict], path: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    table = pa.Table.from_pylist(rows) if rows else pa.table({"episode": pa.array([], pa.int64()),
                                                              "type": pa.array([], pa.string())})
    pq.write_table(table, tmp)
    tmp.replace(path)


def merge_tables(paths, episode_map: dict, out: Path) -> int:
    """Concatenate per-task tables, mapping (builder episode, window) to the dataset episode
    and making anchors relative to it.

    episode_map: (builder episode, window index) -> (dataset episode, its first frame in
    the source episode). `source_anchor_step` keeps the step in the source rollout."""
    import pyarrow.parquet as pq

    rows = []
    for p in paths:
        for r in pq.read_table(p).to_pylist():
            got = episode_map.get((r["episode"], r.get("window", 0)))
            if got is None:
                continue
            de, fs = got
            rel = {k: v for k, v in r.items() if k != "episode"}
            rel["source_anchor_step"] = r["anchor_step"]
            rel["anchor_frame"] = r["anchor_frame"] - fs
            if fs:
                rel["anchor_step"] = r["anchor_step"] - fs * r["stride"]
            rows.append({"episode_index": de, **rel})
    write_table(rows, out)
    return len(rows)


__all__ = ["make_task_negatives", "write_table", "merge_tables"]
