"""The phase machine: an event-driven reading of the phase of every frame (pure numpy, no simulator).

Phases (`srwm.vocab.PHASES`): approach, grasp, transport, align, release, complete; interact /
transition for fixture leaves and for the container a relation leaf needs open. `phase_fsm`
reads them in one offline pass (rules in its docstring); `LEGAL_TRANSITIONS` / `is_legal`
say which changes are legal. `srwm.labeling.events` builds the labels on it and re-exports
every name here. `sig` is an `events.EpisodeSignals`, `cfg` an `events.EventConfig`: read by
attribute only, so this module does not import events (which imports it).
"""

from __future__ import annotations

import numpy as np

from srwm.labeling.taskspec import FIXTURE_KINDS, TaskSpec
from srwm.vocab import PHASES

APPROACH, GRASP, TRANSPORT, ALIGN, RELEASE, COMPLETE, INTERACT, TRANSITION = range(len(PHASES))

# from-phase -> phases it may go to next (staying is always legal).
LEGAL_TRANSITIONS: dict[int, frozenset[int]] = {
    APPROACH: frozenset({GRASP, INTERACT, TRANSITION}),
    GRASP: frozenset({TRANSPORT, ALIGN, APPROACH}),  # -> approach: grasp lost, regrasp
    TRANSPORT: frozenset({ALIGN, APPROACH}),  # -> approach: dropped
    ALIGN: frozenset({TRANSPORT, RELEASE, APPROACH}),
    RELEASE: frozenset({APPROACH, ALIGN, COMPLETE, INTERACT}),  # next leaf, or predicate lost while held
    COMPLETE: frozenset({APPROACH, INTERACT}),  # a required predicate was violated after completion
    INTERACT: frozenset({TRANSITION, APPROACH, RELEASE}),
    TRANSITION: frozenset({INTERACT, APPROACH, RELEASE}),
}


# Fixture kinds whose moving part must open before something goes in (a stove's cook region is no container).
CONTAINER_KINDS = frozenset({"drawer", "microwave", "door"})
# Phases that keep the robot on its leaf: the active leaf changes only once its phase leaves them.
_ENGAGED = frozenset({GRASP, TRANSPORT, ALIGN, RELEASE, INTERACT, TRANSITION})


def is_legal(a: int, b: int) -> bool:
    return a == b or b in LEGAL_TRANSITIONS[a]


def _run_length(x: np.ndarray) -> np.ndarray:
    """(T, ...) bool -> length of the run of True ending at each t."""
    out = np.zeros(x.shape, dtype=np.int64)
    run = np.zeros(x.shape[1:], dtype=np.int64)
    for t in range(x.shape[0]):
        run = np.where(x[t], run + 1, 0)
        out[t] = run
    return out


def _next_contact(touch: np.ndarray) -> np.ndarray:
    """(T, L) bool -> (T, L) frame of the next contact at or after t (T + 1 if none)."""
    T, L = touch.shape
    nxt = np.full((T, L), T + 1, dtype=np.int64)
    last = np.full(L, T + 1, dtype=np.int64)
    for t in range(T - 1, -1, -1):
        last = np.where(touch[t], t, last)
        nxt[t] = last
    return nxt


def _candidate_leaf(t: int, touch, sat, nxt, last_est: int) -> int:
    """The leaf the robot works on at t, offline (may look ahead): the unsatisfied leaf
    whose target the gripper touches; else the unsatisfied leaf touched next; else the
    first unsatisfied leaf; else `last_est` (all hold)."""
    unsat = np.flatnonzero(~sat[t])
    touching = [i for i in np.flatnonzero(touch[t]) if not sat[t, i]]
    if touching:
        return int(touching[0])
    if len(unsat):
        future = nxt[t, unsat]
        return int(unsat[np.argmin(future)]) if (future <= sat.shape[0]).any() else int(unsat[0])
    return last_est


def _moving(x: np.ndarray, eps: float) -> np.ndarray:
    """(T, ...) -> (T, ...) bool: |x[t] - x[t-1]| > eps (False at t = 0 and where nan)."""
    out = np.zeros(x.shape, dtype=bool)
    with np.errstate(invalid="ignore"):
        out[1:] = np.abs(np.diff(x, axis=0)) > eps
    return out


def _gap_events(sig, cfg):
    """-> (widen, opens, narrowed) (T,) bool from the finger gap, or Nones without gripper_qpos.
    widen: the gap grows at t; opens: it grows at t or within `open_lookahead` frames (the
    pads let go of a held object as the grip relaxes, before the gap visibly widens);
    narrowed: it shrank within the last `regrasp_window` frames."""
    if sig.gripper_qpos is None:
        return None, None, None
    q = np.asarray(sig.gripper_qpos, dtype=np.float64)
    d = np.diff(q[:, 0] - q[:, 1], prepend=q[0, 0] - q[0, 1])
    widen = d > cfg.open_eps
    opens = widen.copy()
    for k in range(1, cfg.open_lookahead + 1):
        opens[:-k] |= widen[k:]
    narrowed = _run_length(~(d < -cfg.open_eps)) < cfg.regrasp_window
    return widen, opens, narrowed


def _near_goal(sig, touch, sat, widen, cfg) -> np.ndarray:
    """(T, L) bool: the target is within `align_radius` (xy) of its goal entity, or of the spot
    where it next comes to rest once let go of (looking ahead). LIBERO regions are wider than
    the radius (a stove's cook region holds two pots), so the goal's centre alone would read a
    whole placement as transport. A resting spot counts where the leaf holds, or where it was
    set down: the gap widened within `rest_after_open` frames and it rests less than
    `fall_height` below where the gripper last touched it (dropped from high up: no spot)."""
    T, L = sig.T, sig.L
    pos = sig.target_pos
    speed = np.zeros((T, L))
    speed[1:] = np.linalg.norm(np.diff(pos, axis=0), axis=-1)
    rest = ~touch & (speed < cfg.rest_speed)
    if widen is None:
        rest &= sat
    else:
        z_touch, cur = np.full((T, L), np.inf), np.full(L, np.inf)
        for t in range(T):
            cur = np.where(touch[t], pos[t, :, 2], cur)
            z_touch[t] = cur
        set_down = (_run_length(~widen) <= cfg.rest_after_open)[:, None] & (pos[..., 2] > z_touch - cfg.fall_height)
        rest &= sat | set_down
    place = np.full((T, L, 2), np.nan)
    cur = np.full((L, 2), np.nan)
    for t in range(T - 1, -1, -1):
        cur = np.where(rest[t][:, None], pos[t, :, :2], cur)
        place[t] = cur
    with np.errstate(invalid="ignore"):
        return (np.linalg.norm(pos[..., :2] - sig.goal_pos[..., :2], axis=-1) < cfg.align_radius) | \
            (np.linalg.norm(pos[..., :2] - place, axis=-1) < cfg.align_radius)


def _beside_runs(mv: np.ndarray, eef: np.ndarray, radius: float) -> np.ndarray:
    """(T,) bool: frames next to each run of `mv` where the gripper stays within `radius` of
    where it was when the run started (before it) or ended (after it)."""
    T = len(mv)
    out = np.zeros(T, dtype=bool)
    starts = np.flatnonzero(mv & ~np.r_[False, mv[:-1]])
    ends = np.flatnonzero(mv & ~np.r_[mv[1:], False])
    for s, e in zip(starts, ends):
        for rng, ref in ((range(s - 1, -1, -1), s), (range(e + 1, T), e)):
            for k in rng:
                if mv[k] or np.linalg.norm(eef[k] - eef[ref]) >= radius:
                    break
                out[k] = True
    return out


def container_signals(spec: TaskSpec, sig, sat, touch, cfg):
    """Work on the articulated part holding an `in` leaf's goal region (the drawer a bowl goes
    into), credited to that leaf while it is unsatisfied: opening the drawer `In drawer` needs
    is that leaf's interaction, not its approach.

    -> c_touch, c_move (T, L) bool (on such leaves), own (T, L) bool: False where touching a
    `close` leaf's part serves such a leaf instead (the object is not in yet).
    Sources, in order: a `close` goal leaf on the same part (its contact and joint); the
    optional `goal_contact` / `goal_joint`; else the goal site, which rides on a drawer: it
    moving (target untouched) is the transition, the frames beside that where the gripper stays
    within `interact_radius` of where the motion starts / ends are the interaction. A door
    whose region does not move with it needs one of the first two.
    """
    T, L = sig.T, sig.L
    c_touch, c_move = np.zeros((T, L), dtype=bool), np.zeros((T, L), dtype=bool)
    own = np.ones((T, L), dtype=bool)
    leaves = spec.goal_leaves
    for r, lf in enumerate(leaves):
        region = spec.regions.get(lf.goal) if lf.predicate == "in" else None
        if region is None or region.kind != "fixture_site" or \
                FIXTURE_KINDS.get(spec.fixtures.get(region.target, "")) not in CONTAINER_KINDS:
            continue
        unsat = ~sat[:, r]
        same = [f for f, o in enumerate(leaves) if o.kind == "fixture" and o.fixture is not None
                and o.fixture.entity in (lf.goal, region.target)]
        if same:
            if leaves[same[0]].predicate != "close":
                continue  # an explicit open leaf: the opening is its own work
            f = same[0]
            c_touch[:, r] = touch[:, f] & unsat
            c_move[:, r] = _moving(sig.fixture_joint[:, f], cfg.joint_eps) & unsat
            own[:, f] = ~unsat
        elif sig.goal_contact is not None and sig.goal_joint is not None:
            c_touch[:, r] = sig.goal_contact[:, r].astype(bool) & unsat
            c_move[:, r] = _moving(sig.goal_joint[:, r], cfg.joint_eps) & unsat
        else:
            step = np.zeros(T)
            step[1:] = np.nan_to_num(np.linalg.norm(np.diff(sig.goal_pos[:, r], axis=0), axis=-1))
            mv = (step > cfg.goal_move_eps) & ~touch[:, r]  # carried along with the held target: not the part
            c_move[:, r] = mv & unsat
            c_touch[:, r] = _beside_runs(mv, sig.eef_pos, cfg.interact_radius) & unsat
    return c_touch, c_move, own


def phase_fsm(sig, spec: TaskSpec, sat, conj, grasp, grasp_m, cfg):
    """Event-driven phase reading, one pass over the episode (offline: may look ahead).

    conj: (T,) bool, the goal tree on `sat` (computed once by the caller).
    -> phase (T,) int, defined (T,) bool (the frame has one reading), active (T,) int.

    Active leaf: kept while its phase is grasp, transport, align, release, interact or
    transition, so a leaf established while its object is still held stays active through
    the release and the retreat; otherwise `_candidate_leaf` (what the gripper works on).
    Relation leaf: approach until a stable grasp; grasp until the target moved `lift_delta`;
    transport; align once within `align_radius` of the goal or of where it is set down
    (`_near_goal`), and while the leaf holds but the gripper has not opened (a stalled
    placement); release from the gripper opening (finger gap widening) after carrying near
    the goal, until the gripper has been off the target `release_window` frames and stopped
    opening (the retreat). A grasp that ends without opening: dropped (-> approach) only if
    the target sinks `fall_height` below where it was last held, away from the gripper;
    otherwise the reading is held and masked for up to `hold_window` frames (pads slipping),
    then the grasp counts as lost. The container an `in` leaf needs open
    (`container_signals`): interact / transition of that leaf. Fixture leaf: approach,
    interact (touching its part), transition (its joint moving), release once the desired
    state holds. Complete: the whole goal has held `complete_window` frames and the last
    release is under way (an object off the gripper `release_window` frames, or released that
    long and the gap no longer widening; a fixture at once).
    Without `gripper_qpos` the end of a grasp near the goal is the release, and frames where
    the leaf holds while grasped read align but are masked (release cannot be told apart).
    """
    T = sig.T
    touch = sig.contact & sig.contact_valid
    c_touch, c_move, own = container_signals(spec, sig, sat, touch, cfg)
    work = (touch & own) | c_touch
    nxt = _next_contact(work)
    complete = _run_length(conj) >= cfg.complete_window
    widen, opens, narrowed = _gap_events(sig, cfg)
    seen = opens is not None
    near = _near_goal(sig, touch, sat, widen, cfg)
    eef = sig.eef_pos
    z, ez = sig.target_pos[..., 2], eef[:, 2]
    moving = _moving(sig.fixture_joint, cfg.joint_eps)
    phase = np.zeros(T, dtype=np.int64)
    defined = np.ones(T, dtype=bool)
    active = np.zeros(T, dtype=np.int64)
    last_est, prev, pl = 0, APPROACH, -1
    grasp_pos, carried, off, lost = None, False, 0, 0
    z_held = sep_held = 0.0
    rel_run = 0  # frames the current release has lasted
    for t in range(T):
        if t and (newly := np.flatnonzero(sat[t] & ~sat[t - 1])).size:
            last_est = int(newly[-1])
        stay = pl >= 0 and prev in _ENGAGED
        if stay and prev == RELEASE:  # done once off the target for a while and no longer opening
            stay = (0 if touch[t, pl] else off + 1) < cfg.release_window or bool(seen and widen[t])
        l = pl if stay else _candidate_leaf(t, work, sat, nxt, pl if pl >= 0 and sat[t, pl] else last_est)
        if l != pl:
            grasp_pos, carried, off, lost = None, False, 0, 0
        ctx = prev if l == pl and (stay or prev not in _ENGAGED) else APPROACH  # the phase l goes on from
        if ctx == APPROACH:
            grasp_pos, carried, lost = None, False, 0
        off = 0 if touch[t, l] else off + 1
        leaf = spec.goal_leaves[l]
        if leaf.kind == "fixture":
            if sat[t, l]:
                ph = RELEASE
            elif moving[t, l]:
                ph = TRANSITION
            else:
                ph = INTERACT if touch[t, l] and own[t, l] else APPROACH
        elif not grasp_m[t, l]:
            ph, defined[t] = ctx, False  # ambiguous contact: keep the reading, masked
        elif grasp[t, l] and not (ctx == RELEASE and seen and not narrowed[t]):  # regrasp: the gap closed again
            lost, z_held, sep_held = 0, z[t, l], ez[t] - z[t, l]
            if grasp_pos is None:
                grasp_pos = sig.target_pos[t, l].copy()
            moved = np.linalg.norm(sig.target_pos[t, l] - grasp_pos) > cfg.lift_delta
            carried |= bool(moved)
            if seen and widen[t] and carried and (near[t, l] or sat[t, l]):  # opening now, pads still on
                ph = RELEASE
            elif sat[t, l]:
                ph, defined[t] = ALIGN, seen  # held in place, not opening (stalled or still lowering)
            elif near[t, l] and carried:  # a regrasp near the goal after carrying is still aligning
                ph = ALIGN
            else:
                ph = TRANSPORT if moved else GRASP
        elif ctx == RELEASE:
            ph = RELEASE
        elif ctx in (GRASP, TRANSPORT, ALIGN):  # the grasp has ended
            lost += 1
            let_go = bool(opens[t]) if seen else True
            if let_go and (ctx == ALIGN or near[t, l] or sat[t, l]):
                ph = RELEASE
            elif ((z[t:t + cfg.fall_window, l] < z_held - cfg.fall_height) &  # sinks, away from the hand
                  (ez[t:t + cfg.fall_window] - z[t:t + cfg.fall_window, l] > sep_held + cfg.fall_height)).any():
                ph = APPROACH  # dropped
            elif seen and let_go:
                ph = APPROACH if ctx == GRASP else RELEASE  # let go before lifting / set down short of the goal
            elif lost <= cfg.hold_window:
                ph, defined[t] = ctx, False  # pads slipping, not let go: two readings
            else:
                ph = APPROACH  # grasp lost
        elif sat[t, l]:
            ph = RELEASE  # established without a grasp (pushed, knocked): approach->release is flagged
        elif c_move[t, l]:
            ph = TRANSITION
        else:
            ph = INTERACT if c_touch[t, l] else APPROACH
        # let go for good: off the object for a while, or the gripper has finished opening (a
        # fixture at once); a placed object still held may yet be lifted off again
        let_go_for_good = leaf.kind == "fixture" or prev == COMPLETE or off >= cfg.release_window or \
            (seen and not widen[t] and rel_run >= cfg.release_window)
        if complete[t] and ph in (RELEASE, COMPLETE) and prev in (RELEASE, COMPLETE) and pl == l and let_go_for_good:
            ph = COMPLETE
        rel_run = rel_run + 1 if ph == RELEASE and prev == RELEASE and pl == l else int(ph == RELEASE)
        phase[t], active[t] = ph, l
        prev, pl = ph, l
    return phase, defined, active
