"""Hard negatives: counterfactual action chunks from a positive episode (paper §4.6, DESIGN §6).

Each type is anchored on the event it is meant to break, with the H-step chunk placed
so that it covers the event (H and J in 20 Hz control steps, the manifest's `[negatives]
chunk / segments`; anchors are frame-aligned):

    segment_shuffle          the chunk's J segments in a random non-identity order, the chunk
                             around an establishment (a fixture transition or the target
                             entering its goal region), else around a grasp onset
    reversed_approach_grasp  the chunk around the gripper-close onset with its grasp part
                             moved before its approach part (close first, then reach)
    cross_trajectory         around an establishment (else anywhere): the chunk of another
                             trajectory of the same task (the same one, >= H steps away, when
                             the task has one) whose net translation differs most from the
                             positive's among a few drawn candidates (it leaves the goal path)
    release_timing           the gripper-open onset inside the chunk moved by delta steps,
                             |delta| >= one segment so a boundary sees the change
    wrong_target, wrong_goal the scripted expert's own chunk from the anchor's state toward another
                             object (at a grasp), or carrying the target toward another object (at
                             the carry's turn from the lift)
                             (``negatives_expert``): real kinematics, a different outcome
    near_miss                source "policy_rollout" only (``negatives_nearmiss``): in an episode handed over on
                             a violation (dropped, leaf_undone, stalled), at the start of the policy's last
                             executed model chunk before the violation's onset, the policy's own executed chunk
                             (it led to the violation); its positive is the scripted expert's chunk from the
                             same stored state, kept only where that expert goes on to finish the task. At most
                             one per such episode (anchors_per_episode > 0 does not multiply it); the row lies
                             in the episode's deviation window, and its positive is ``positive_actions``, not the
                             dataset's own chunk at the anchor (which is the policy's, the negative): the training
                             windows read the pair reversed (``srwm.datasets.window_labels.REVERSED_TYPES``)

With ``[negatives] match_kinematics`` (off in builds registered before it), no type keeps the kinematic
seam a model-free scorer reads (``srwm.labeling.kinematic``): segment_shuffle reorders the arm's
segments and keeps the gripper command at its own time (a shuffled gripper adds switches no expert
makes); cross_trajectory takes the most different candidate whose ends can be joined; every negative
then follows the executed past with no step larger than the positive's largest (a seam becomes a
short ramp), and has its total variation brought to the positive's (``match_kinematics``, its figures in params["kinematics"]).

Negatives keep the positive's units (raw LIBERO OSC deltas). Each negative and its
positive are *executed* from the stored state at the anchor in the episode's own scene
and controller state (`srwm.labeling.sim.scene`); a positive whose re-execution misses
the stored state at the chunk's end by more than `REPLAY_TOL` (max abs qpos) marks the
row `dropped` (the build counts and drops it: its outcome could not be trusted). near_miss checks both
chunks: the negative (the stored policy steps) against the stored state, the positive against the state
the expert reached when it made the chunk.

Columns of `negatives.parquet` (one row per negative; what the trainer reads):

    episode_index, type, anchor_frame, anchor_step, source_anchor_step, stride, chunk (H),
    segments (J), boundaries [J] (control steps after the anchor), params (JSON),
    actions [H*7], positive_actions [H*7], executed, replay_error
    neg_<k>, neg_<k>_mask, pos_<k>, pos_<k>_mask  executed outcome labels at the J boundaries,
        k in contact, grasp, conjunction, phase, phase_valid ([J]) and predicate, establish,
        preserve, fixture_state, fixture_joint ([J * MAX_LEAVES], row-major (J, L)).
        Transition labels (establish, phase_valid) cover the control steps since the
        previous boundary (the anchor for the first), as the dataset's frames do.
    neg_goal_dist, pos_goal_dist  [J * MAX_LEAVES] target-to-goal distance (m) of relation
        leaves at each boundary (0 where none)
    same_outcome   the negative's executed outcome equals the positive's at every boundary:
                   contact, grasp, predicate truth, fixture state (where both defined) and
                   the target's distance to its goal within DIST_TOL (recorded truth)
    outcome_diff   which of those differ ("" when same_outcome)
    neg_success, pos_success   conjunction at the last boundary

Why one module of this size: construction, execution and outcome comparison of a negative share
its anchor, its boundaries and its stored state; they change together when a type is added.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from srwm.atomic import atomic_path
from srwm.labeling.events import EpisodeSignals, label_episode
from srwm.labeling.kinematic import match_kinematics
from srwm.labeling.negatives_expert import EXPERT_TYPES, expert_negative
from srwm.labeling.negatives_nearmiss import NEAR_MISS, near_miss
from srwm.labeling.sim.env import NOOP_ACTION, unwrap_env
from srwm.labeling.sim.scene import REPLAY_TOL, restore_state, set_model_scene
from srwm.labeling.sim.signals import SignalReader
from srwm.labeling.taskspec import TaskSpec
from srwm.timebase import CONTROL_HZ, TimeBase
from srwm.vocab import MAX_LEAVES, PHASES

GRIP = 6
DIST_TOL = 0.01  # m: a target displacement toward / away from its goal that counts as a change
JOINT_TOL = 0.01  # m / rad: a fixture joint change that counts
N_CROSS_CANDIDATES = 8
OUTCOME_SCALAR = ("contact", "grasp", "conjunction", "phase", "phase_valid")
OUTCOME_LEAF = ("predicate", "establish", "preserve", "fixture_state", "fixture_joint")
_AGG = {"establish": np.any, "phase_valid": np.all}


def _onsets(actions: np.ndarray, closing: bool) -> np.ndarray:
    g = actions[:, GRIP]
    if closing:
        hit = (g[:-1] <= 0) & (g[1:] > 0)
    else:
        hit = (g[:-1] > 0) & (g[1:] <= 0)
    return np.flatnonzero(hit) + 1


def _establish_steps(ep: dict) -> np.ndarray:
    """Control steps where a goal leaf becomes satisfied (a fixture transition, the target
    entering its goal region)."""
    sat = ep.get("signals", {}).get("satisfied")
    if sat is None or len(sat) < 2:
        return np.zeros(0, int)
    rise = (~sat[:-1]) & sat[1:]
    return np.unique(np.nonzero(rise)[0] + 1)


def _phase_onsets(spec: TaskSpec, ep: dict, phase: str) -> np.ndarray:
    """Control steps where the event-driven phase (``labeling.phases``) becomes ``phase``."""
    sig = ep.get("signals")
    if not sig:
        return np.zeros(0, int)
    ph = label_episode(spec, EpisodeSignals(**{k: v for k, v in sig.items() if k != "predicate_mask"})).arrays()["phase"]
    hit = (ph[1:] == PHASES.index(phase)) & (ph[:-1] != PHASES.index(phase))
    return np.flatnonzero(hit) + 1


def _carry_turns(spec: TaskSpec, ep: dict) -> np.ndarray:
    """Per transport onset, the first control step after it whose commanded motion is more horizontal
    than vertical: where the lift ends and the carry toward the goal begins."""
    acts = ep["actions"]
    out = []
    for s in _phase_onsets(spec, ep, "transport"):
        a = acts[s:]
        turn = np.flatnonzero(np.linalg.norm(a[:, :2], axis=1) > np.abs(a[:, 2]))
        if len(turn):
            out.append(s + int(turn[0]))
    return np.array(out, int)


def _anchor_near(event: int, H: int, T: int, stride: int, rng, offset: int | None = None) -> int | None:
    """A frame-aligned anchor a with a < event < a + H - 1 and a + H <= T, the event as near
    `offset` steps into the chunk as the grid allows (any admissible anchor when None)."""
    lo, hi = max(0, event - H + 2), min(event - 1, T - H)
    cand = [a for a in range(lo, hi + 1) if a % stride == 0]
    if not cand:
        return None
    if offset is not None:
        best = min(abs(event - a - offset) for a in cand)
        cand = [a for a in cand if abs(event - a - offset) <= best + stride]
    return int(rng.choice(cand))


def _event_anchor(events, T: int, H: int, stride: int, rng, offset: int | None = None):
    """A random event and a chunk anchor around it, or None."""
    if not len(events):
        return None
    order = rng.permutation(len(events))
    for i in order:
        a = _anchor_near(int(events[i]), H, T, stride, rng, offset)
        if a is not None:
            return int(events[i]), a
    return None


def _onset_anchor(acts, closing: bool, H: int, stride: int, rng, offset: int | None = None):
    """A random gripper closing (or opening) onset and a chunk anchor around it, or None."""
    return _event_anchor(_onsets(acts, closing=closing), len(acts), H, stride, rng, offset)


def _perturb(kind: str, ep: dict, others: list[dict], a: int, H: int, J: int, stride: int, rng, fit=None):
    """-> (anchor, negative actions (H, 7), params) or None when this episode admits none.
    `a` is the fallback anchor of types that do not need their event. ``fit(anchor, chunk) -> (chunk,
    info)`` (``[negatives] match_kinematics``) makes each negative kinematically like its positive; its
    info goes into params["kinematics"]."""
    got = _construct(kind, ep, others, a, H, J, stride, rng, fit)
    if got is None or fit is None:
        return got
    a, neg, params = got
    if kind == "segment_shuffle":  # the arm's segments reordered, the gripper at its own time
        neg[:, GRIP] = ep["actions"][a:a + H, GRIP]
    neg, info = fit(a, neg)
    return a, neg, {**params, "kinematics": info}


def _construct(kind: str, ep: dict, others: list[dict], a: int, H: int, J: int, stride: int, rng, fit=None):
    """The raw negative of ``_perturb``; ``fit`` only steers which cross-trajectory candidate is taken."""
    acts = ep["actions"]
    T = len(acts)
    seg = max(1, H // J)
    if kind == "segment_shuffle":
        if J < 2:
            return None
        hit = _event_anchor(_establish_steps(ep), T, H, stride, rng, H // 2) or \
            _onset_anchor(acts, True, H, stride, rng, H // 4)
        event = None
        if hit is not None:
            event, a = hit
        segs = np.array_split(np.arange(H), J)
        perm = np.arange(J)
        while (perm == np.arange(J)).all():
            perm = rng.permutation(J)
        order = np.concatenate([segs[i] for i in perm])
        return a, acts[a:a + H][order], {"permutation": perm.tolist(), "event_step": event}
    if kind == "reversed_approach_grasp":
        hit = _onset_anchor(acts, True, H, stride, rng, H // 4)
        if hit is None:
            return None
        g, a = hit
        neg = np.concatenate([acts[g:a + H], acts[a:g]])
        return a, neg, {"grasp_onset": g}
    if kind == "release_timing":
        hit = _onset_anchor(acts, False, H, stride, rng, H // 2)
        if hit is None:
            return None
        r, a = hit
        span = [d for d in range(-(H // 2), H // 2 + 1) if abs(d) >= max(2, seg) and a <= r + d < a + H]
        if not span:
            span = [d for d in range(-(H // 2), H // 2 + 1) if abs(d) >= 2 and a <= r + d < a + H]
        if not span:
            return None
        d = int(rng.choice(span))
        neg = acts[a:a + H].copy()
        src = np.clip(np.arange(a, a + H) - d, 0, T - 1)
        neg[:, GRIP] = acts[src, GRIP]
        return a, neg, {"release_onset": r, "delta": d}
    if kind == "cross_trajectory":
        hit = _event_anchor(_establish_steps(ep), T, H, stride, rng, H // 2)
        event = None
        if hit is not None:
            event, a = hit
        if a + H > T:
            return None
        # another trajectory's chunk, inside its valid windows (never injected deviation steps)
        pool = [(o, st) for o in others if len(st := _valid_starts(o, H))]
        cands = []
        for _ in range(N_CROSS_CANDIDATES):
            if pool:
                o, st = pool[int(rng.integers(len(pool)))]
                ao = int(rng.choice(st))
            else:  # single trajectory: the same one, far enough away
                o = ep
                far = [s for s in range(0, T - H + 1) if abs(s - a) >= H]
                if not far:
                    return None
                ao = int(rng.choice(far))
            cands.append((o, ao))
        net = acts[a:a + H, :3].sum(0)
        cands.sort(key=lambda c: -float(np.linalg.norm(c[0]["actions"][c[1]:c[1] + H, :3].sum(0) - net)))
        o, ao = cands[0]
        if fit is not None:  # the most different candidate whose ends a matched chunk can join
            o, ao = next((c for c in cands if fit(a, c[0]["actions"][c[1]:c[1] + H].copy())[1]["how"] != "unreachable"),
                         cands[0])
        return a, o["actions"][ao:ao + H].copy(), {"source_episode": o["index"], "source_step": ao,
                                                    "event_step": event}
    raise ValueError(f"unknown negative type {kind!r}")


def _expert_perturb(env, spec: TaskSpec, ep: dict, kind: str, H: int, stride: int, rng, config, fit=None):
    """``_perturb`` for the expert-driven types: the chunk around a closing onset (wrong_target) or an
    establishment (wrong_goal), as the expert makes it from the stored state there."""
    acts = ep["actions"]
    # early in the chunk: the grasp (the positive has closed on the target by its end), or the carry's turn from
    # the lift toward the goal (the positive turns there too; at the establishment it moves slowly and a carry
    # re-planned elsewhere is a kinematic seam; at the transport onset both chunks only lift: the same outcome)
    events = _onsets(acts, closing=True) if kind == "wrong_target" else _carry_turns(spec, ep)
    hit = _event_anchor(events, len(acts), H, stride, rng, H // 4)
    got = expert_negative(env, spec, ep, kind, hit, H, rng, config)
    if got is None or fit is None:
        return got
    a, neg, params = got
    neg, info = fit(a, neg)
    return a, neg, {**params, "kinematics": info}


def _valid_starts(ep: dict, H: int) -> np.ndarray:
    """Steps s where [s, s + H) lies inside one of the episode's valid windows."""
    T = len(ep["actions"])
    wins = ep.get("windows")
    wins = [(0, 0, T)] if wins is None else wins
    return np.unique(np.concatenate([np.arange(st, en - H + 1) for _, st, en in wins if en - st >= H]
                                    or [np.zeros(0, int)])).astype(int)


def _execute(env, reader: SignalReader, state: np.ndarray, actions: np.ndarray, ctrl=None, warm=None):
    """Run `actions` from a stored state (with its controller state and warm start)."""
    restore_state(env, state, ctrl, warm)
    frames, states = [], []
    for act in actions:
        env.step(act)
        frames.append(reader.read())
        states.append(np.asarray(reader.env.sim.get_state().flatten()))
    return frames, np.array(states)


def _goal_dist(sig: EpisodeSignals, idx: np.ndarray) -> np.ndarray:
    d = np.linalg.norm(sig.target_pos[idx] - sig.goal_pos[idx], axis=-1)
    return np.nan_to_num(d, nan=0.0)


def _outcome(spec, prefix: dict, frames, a: int, bounds: list[int]) -> dict:
    """Labels of the stored prefix [0, a] + executed steps, at the J boundaries."""
    new = EpisodeSignals.stack(frames)
    sig = EpisodeSignals(**{k: np.concatenate([prefix[k][: a + 1], getattr(new, k)])
                            for k in prefix if k != "predicate_mask"})
    lab = label_episode(spec, sig).arrays()
    idx = np.array([a + b for b in bounds])
    prev = np.r_[a, idx[:-1]]
    out = {}
    for k in OUTCOME_SCALAR + OUTCOME_LEAF:
        v, m = lab[k], lab.get(f"{k}_mask", np.ones_like(lab[k], bool))
        if k in _AGG:
            out[k] = np.stack([_AGG[k](v[p + 1:i + 1], axis=0) for p, i in zip(prev, idx)])
            out[f"{k}_mask"] = np.stack([m[p + 1:i + 1].all(0) for p, i in zip(prev, idx)])
        else:
            out[k], out[f"{k}_mask"] = v[idx], m[idx]
        dt = np.int64 if k in ("phase", "fixture_state") else np.float32
        out[k] = out[k].astype(dt)
        out[f"{k}_mask"] = out[f"{k}_mask"].astype(np.float32)
    out["goal_dist"] = _goal_dist(sig, idx).astype(np.float32)
    return out


def compare_outcomes(po: dict, no: dict) -> list[str]:
    """What a chunk changed: the outcome components that differ at some boundary."""
    diff = []
    for k in ("contact", "grasp", "predicate", "fixture_state"):
        m = (po[f"{k}_mask"] > 0) & (no[f"{k}_mask"] > 0)
        if (po[k][m] != no[k][m]).any():
            diff.append(k)
    fj = (po["fixture_joint_mask"] > 0) & (no["fixture_joint_mask"] > 0)
    if (np.abs(po["fixture_joint"][fj] - no["fixture_joint"][fj]) > JOINT_TOL).any():
        diff.append("fixture_joint")
    rel = (po["goal_dist"] > 0) & (no["goal_dist"] > 0)
    if (np.abs(po["goal_dist"][rel] - no["goal_dist"][rel]) > DIST_TOL).any():
        diff.append("goal_distance")
    return diff


def _window_of(windows, a: int, H: int):
    """The first window (index, start, end) holding the whole chunk [a, a + H)."""
    return next((w for w in windows if w[1] <= a and a + H <= w[2]), None)


def make_task_negatives(env, spec: TaskSpec, episodes: list[dict], cfg, stride: int, seed: int,
                        max_leaves: int = MAX_LEAVES, reader: SignalReader | None = None,
                        expert_config=None, max_steps: int = 600) -> list[dict]:
    """Negatives of every episode of one task.

    episodes: dicts with index, seed, states (T+1, S), actions (T, 7), signals (the
    EpisodeSignals fields at control rate, T+1 rows), optionally scene (body_pos,
    body_quat of the episode's model), ctrl (T+1, CTRL_DIM) and warm (T+1, nv) replay
    state (`srwm.labeling.sim.scene`; older caches: gripper (T+1, 2)), and windows
    [(window index, start step, end step)] where anchors may lie (default: the whole
    episode, window 0); a chunk must lie inside one window. cfg: manifest NegativeConfig.
    expert_config: the manifest's ExpertConfig, for the expert-driven types; max_steps: the episodes'
    step limit (near_miss: the expert from the anchor must finish within it). near_miss reads an episode's
    ``near_miss`` entry (``negatives_nearmiss.NearMissRecord``; None or absent: no policy rollout).
    """
    H, J = cfg.chunk, cfg.segments
    bounds = TimeBase(H, J, CONTROL_HZ, stride).boundaries()
    reader = reader or SignalReader(env, spec)
    L = spec.n_leaves
    rows = []
    for ep in episodes:
        T = len(ep["actions"])
        windows = ep.get("windows")
        windows = [(0, 0, T)] if windows is None else windows
        frames_ok = [f * stride for f in range(T // stride + 1)
                     if f * stride + H <= T and _window_of(windows, f * stride, H)]
        if ep.get("scene") is not None:  # execute in this episode's own scene
            set_model_scene(env, ep["scene"]["body_pos"], ep["scene"]["body_quat"])
        if NEAR_MISS in cfg.types and ep.get("near_miss") is not None:  # its anchor lies in the policy's part
            rows += _near_miss_rows(env, spec, ep, cfg, stride, bounds, reader, L, max_leaves, expert_config,
                                    max_steps)
        if not frames_ok:
            continue
        others = [o for o in episodes if o is not ep]
        for ti, kind in enumerate(cfg.types):
            if kind == NEAR_MISS:
                continue
            rng = np.random.default_rng([seed, ep["index"], ti])
            seen = set()
            fit = None
            if cfg.match_kinematics:
                def fit(a, neg, acts=ep["actions"], rng=rng):
                    return match_kinematics(neg, acts[a:a + H], acts[a - 1] if a > 0 else NOOP_ACTION, rng)
            for n in range(cfg.anchors_per_episode):
                a0 = int(rng.choice(frames_ok))
                if kind in EXPERT_TYPES:  # its anchor is drawn anew each time: one that admits none is skipped
                    got = _expert_perturb(env, spec, ep, kind, H, stride, rng, expert_config, fit)
                    if got is None:
                        continue
                else:
                    got = _perturb(kind, ep, others, a0, H, J, stride, rng, fit)
                if got is None:
                    break
                a, neg, params = got
                win = _window_of(windows, a, H)
                if win is None or a % stride or (a, json.dumps(params)) in seen:
                    continue  # outside the valid windows, or a duplicate of a negative made already
                seen.add((a, json.dumps(params)))
                pos = ep["actions"][a:a + H]
                row = dict(episode=int(ep["index"]), window=int(win[0]), type=kind, anchor_step=int(a),
                           anchor_frame=int(a // stride), stride=int(stride),
                           chunk=H, segments=J, boundaries=bounds, params=json.dumps(params),
                           actions=neg.astype(np.float32).reshape(-1).tolist(),
                           positive_actions=pos.astype(np.float32).reshape(-1).tolist(), executed=bool(cfg.execute))
                if cfg.execute:
                    _execute_pair(env, reader, spec, ep, a, pos, neg, ep["states"][a + H], None, row, bounds, L,
                                  max_leaves)
                rows.append(row)
    return rows


def _execute_pair(env, reader, spec, ep: dict, a: int, pos, neg, pos_end, neg_end, row: dict, bounds, L: int,
                  max_leaves: int) -> None:
    """Execute the positive and the negative from the stored state at ``a`` and store their outcomes in ``row``.
    ``pos_end`` / ``neg_end``: the state each chunk must replay to (None: not checked); the largest miss (max
    abs qpos) is ``replay_error``, and above ``REPLAY_TOL`` the row is ``dropped`` (its outcome could not be
    trusted)."""
    c = ep["ctrl"][a] if ep.get("ctrl") is not None else None
    w = ep["warm"][a] if ep.get("warm") is not None else None
    nq = reader.env.sim.model.nq
    runs, err = {}, 0.0
    for tag, acts, end in (("pos", pos, pos_end), ("neg", neg, neg_end)):
        if c is None and ep.get("gripper") is not None:  # older caches: the gripper ramp only
            _set_gripper(env, ep["gripper"][a])
        runs[tag], states = _execute(env, reader, ep["states"][a], acts, c, w)
        if end is not None:  # how exactly a stored state replays: qpos of the executed chunk vs stored
            err = max(err, float(np.abs(states[-1][1:1 + nq] - np.asarray(end)[1:1 + nq]).max()))
            row["replay_error"] = err
            if err > REPLAY_TOL:
                row["dropped"] = f"replay_error {err:.2e} > {REPLAY_TOL:g}"
                return
    po = _outcome(spec, ep["signals"], runs["pos"], a, bounds)
    no = _outcome(spec, ep["signals"], runs["neg"], a, bounds)
    for tag, o in (("pos", po), ("neg", no)):
        for k, v in o.items():
            row[f"{tag}_{k}"] = _pad(v, L, max_leaves).reshape(-1).tolist()
    diff = compare_outcomes(po, no)
    row["same_outcome"] = not diff
    row["outcome_diff"] = ",".join(diff)
    row["neg_success"] = bool(no["conjunction"][-1] > 0)
    row["pos_success"] = bool(po["conjunction"][-1] > 0)


def _near_miss_rows(env, spec, ep: dict, cfg, stride: int, bounds, reader, L: int, max_leaves: int, expert_config,
                    max_steps: int) -> list[dict]:
    """The near_miss row of one policy_rollout episode (``negatives_nearmiss``; none where its hand-over is no
    violation, no anchor fits, or the expert from the anchor does not finish): the policy's executed chunk must
    replay to the stored state, the expert's to the state it reached."""
    H, J = cfg.chunk, cfg.segments
    got, _why = near_miss(env, spec, ep, ep["near_miss"], H, stride, expert_config, max_steps)
    if got is None:
        return []
    a, neg, pos, pos_end, params = got
    row = dict(episode=int(ep["index"]), window=int(ep["near_miss"].window), type=NEAR_MISS, anchor_step=int(a),
               anchor_frame=int(a // stride), stride=int(stride), chunk=H, segments=J, boundaries=bounds,
               params=json.dumps(params), actions=neg.astype(np.float32).reshape(-1).tolist(),
               positive_actions=pos.astype(np.float32).reshape(-1).tolist(), executed=bool(cfg.execute))
    if cfg.execute:
        _execute_pair(env, reader, spec, ep, a, pos, neg, pos_end, ep["states"][a + H], row, bounds, L, max_leaves)
    return [row]


def _set_gripper(env, g) -> None:
    inner = unwrap_env(env)
    inner.robots[0].gripper.current_action = np.array(g, dtype=np.float64)


def _pad(v: np.ndarray, L: int, max_leaves: int) -> np.ndarray:
    if v.ndim == 2 and v.shape[1] == L:
        out = np.zeros((v.shape[0], max_leaves), v.dtype)
        out[:, :L] = v
        return out
    return v


def write_table(rows: list[dict], path: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pylist(rows) if rows else pa.table({"episode": pa.array([], pa.int64()),
                                                              "type": pa.array([], pa.string())})
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)


def merge_tables(paths, episode_map: dict, out: Path) -> dict:
    """Concatenate per-task tables, mapping (builder episode, window) to the dataset episode
    and making anchors relative to it; rows marked `dropped` (replay error) are left out.

    episode_map: (builder episode, window index) -> (dataset episode, its first frame in
    the source episode). `source_anchor_step` keeps the step in the source rollout.
    -> counts: {"kept": n, "dropped_replay": {type: n}, "executed": {type: n},
    "outcome_differs": {type: n}}."""
    import pyarrow.parquet as pq

    rows = []
    counts = {"kept": 0, "dropped_replay": {}, "executed": {}, "outcome_differs": {}}
    for p in paths:
        for r in pq.read_table(p).to_pylist():
            got = episode_map.get((r["episode"], r.get("window", 0)))
            if got is None:
                continue
            if r.get("dropped"):
                counts["dropped_replay"][r["type"]] = counts["dropped_replay"].get(r["type"], 0) + 1
                continue
            de, fs = got
            rel = {k: v for k, v in r.items() if k not in ("episode", "dropped")}
            rel["source_anchor_step"] = r["anchor_step"]
            rel["anchor_frame"] = r["anchor_frame"] - fs
            if fs:
                rel["anchor_step"] = r["anchor_step"] - fs * r["stride"]
            rows.append({"episode_index": de, **rel})
            if r.get("executed"):
                counts["executed"][r["type"]] = counts["executed"].get(r["type"], 0) + 1
                if r.get("same_outcome") is False:
                    counts["outcome_differs"][r["type"]] = counts["outcome_differs"].get(r["type"], 0) + 1
    write_table(rows, out)
    counts["kept"] = len(rows)
    return counts


__all__ = ["make_task_negatives", "compare_outcomes", "write_table", "merge_tables", "OUTCOME_SCALAR", "OUTCOME_LEAF",
           "DIST_TOL"]
