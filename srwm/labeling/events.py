"""Event labels from per-frame signals (pure numpy, no simulator).

Input is an `EpisodeSignals` (per-frame signals stacked over T frames, L goal leaves);
output is `EpisodeLabels`: every label with its mask (1 = defined). Undefined is
never turned into a negative: a frame whose reading is ambiguous gets mask 0.

Rules (paper appendix "Label Construction", "Phase Construction", "Preservation"):
- stable grasp: both finger pads touch the target for >= `grasp_window` frames and
  the target follows the gripper over that window; contact shorter than the window
  is transient and masked.
- establish[t, l]: leaf l goes false -> true between t-1 and t (defined for t >= 1).
- preserve[t, l]: leaf l still holds at t; defined only once l was established at or
  before t-1 (leaves true from the first frame count as established at frame 0).
- conjunction[t]: the goal tree holds on the per-leaf truth at t.
- phase: event-driven FSM reading (approach, grasp, transport, align, release,
  complete; interact / transition for fixture leaves and for the container a relation
  leaf needs open), validated against `LEGAL_TRANSITIONS`; frames next to a phase change
  and frames that admit two readings are masked (rules in `phase_fsm`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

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


@dataclass
class EventConfig:
    grasp_window: int = 5  # frames of two-pad contact before a grasp counts as stable
    follow_tol: float = 0.01  # m: drift of target relative to the gripper allowed over the window
    lift_delta: float = 0.02  # m: target displacement from its grasp position that starts transport
    align_radius: float = 0.06  # m: target-goal xy distance that counts as "near the goal"
    joint_eps: float = 1e-3  # joint change per frame that counts as a state transition
    complete_window: int = 5  # frames all required predicates must hold before "complete"
    release_window: int = 5  # frames off the target, gripper done opening, before a release ends
    boundary_radius: int = 1  # frames on each side of a phase change that are masked
    open_eps: float = 3e-4  # m per frame the finger gap widens when the gripper opens (hold jitter ~1e-4)
    open_lookahead: int = 2  # frames: contact breaks as the grip relaxes, a frame or two before the gap widens
    regrasp_window: int = 15  # frames: a grasp during a release is a regrasp only if the gap narrowed this recently
    fall_height: float = 0.03  # m a target let go of sinks below where it was last held, and away from the hand: it fell
    fall_window: int = 4  # frames ahead to look for that fall (3 cm of free fall take 2)
    hold_window: int = 10  # frames a grasp may read lost (pads slipping) before it counts as lost
    rest_speed: float = 1e-3  # m per frame: a target moving slower is at rest
    rest_after_open: int = 20  # frames after the gap last widened in which a resting target was set down
    goal_move_eps: float = 5e-4  # m per frame a container's goal site moves when its drawer / door moves
    interact_radius: float = 0.015  # m: gripper kept this close to where a container's motion starts / ends


@dataclass
class EpisodeSignals:
    """Per-frame signals stacked over T frames (shapes as FrameSignals with a leading T)."""

    contact: np.ndarray  # (T, L) bool
    contact_valid: np.ndarray  # (T, L) bool
    pad_left: np.ndarray  # (T, L) bool
    pad_right: np.ndarray  # (T, L) bool
    satisfied: np.ndarray  # (T, L) bool: leaf predicate == desired truth
    target_pos: np.ndarray  # (T, L, 3)
    goal_pos: np.ndarray  # (T, L, 3), nan for fixture leaves
    fixture_joint: np.ndarray  # (T, L), nan where no fixture
    fixture_state: np.ndarray  # (T, L) int8: 1 / 0 / -1 unknown / -2 not a fixture leaf
    eef_pos: np.ndarray  # (T, 3)
    predicate_mask: np.ndarray | None = None  # (T, L) bool, False for unsupported leaves
    # Optional; None where a source does not carry them (the fallbacks are in phase_fsm).
    gripper_qpos: np.ndarray | None = None  # (T, 2) finger joints, gap = q[:, 0] - q[:, 1]
    goal_contact: np.ndarray | None = None  # (T, L) bool: gripper on the moving part holding the leaf's goal region
    goal_joint: np.ndarray | None = None  # (T, L) that part's joint value, nan where the goal has none
    fixture_rest: np.ndarray | None = None  # (T, L) bool: fixture_state closed / off only by the rest tolerance

    @staticmethod
    def stack(frames: list) -> "EpisodeSignals":
        """Stack FrameSignals; an optional field missing from any frame stays None."""
        out = {}
        for f in fields(EpisodeSignals):
            vals = [getattr(fr, f.name, None) for fr in frames]
            out[f.name] = None if any(v is None for v in vals) else np.stack(vals)
        return EpisodeSignals(**out)

    @property
    def T(self) -> int:
        return self.satisfied.shape[0]

    @property
    def L(self) -> int:
        return self.satisfied.shape[1]


@dataclass
class EpisodeLabels:
    """Labels (and their masks) of one episode. T frames, L leaves."""

    active_leaf: np.ndarray  # (T,) int
    contact: np.ndarray  # (T,) contact with the active leaf's target
    contact_mask: np.ndarray
    grasp: np.ndarray  # (T,) stable grasp of the active leaf's target
    grasp_mask: np.ndarray
    contact_leaf: np.ndarray  # (T, L)
    contact_leaf_mask: np.ndarray
    grasp_leaf: np.ndarray  # (T, L)
    grasp_leaf_mask: np.ndarray
    predicate: np.ndarray  # (T, L) leaf holds (== desired)
    predicate_mask: np.ndarray
    establish: np.ndarray  # (T, L)
    establish_mask: np.ndarray
    preserve: np.ndarray  # (T, L)
    preserve_mask: np.ndarray
    conjunction: np.ndarray  # (T,)
    conjunction_mask: np.ndarray
    phase: np.ndarray  # (T,) int index into PHASES
    phase_mask: np.ndarray
    phase_valid: np.ndarray  # (T,) the transition phase[t-1] -> phase[t] is legal
    phase_valid_mask: np.ndarray
    fixture_state: np.ndarray  # (T, L) int 1 = open/on, 0 = closed/off
    fixture_state_mask: np.ndarray
    fixture_joint: np.ndarray  # (T, L) float
    fixture_joint_mask: np.ndarray
    extra: dict = field(default_factory=dict)

    def arrays(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "extra"}


def _run_length(x: np.ndarray) -> np.ndarray:
    """(T, ...) bool -> length of the run of True ending at each t."""
    out = np.zeros(x.shape, dtype=np.int64)
    run = np.zeros(x.shape[1:], dtype=np.int64)
    for t in range(x.shape[0]):
        run = np.where(x[t], run + 1, 0)
        out[t] = run
    return out


def stable_grasp(sig: EpisodeSignals, cfg: EventConfig) -> tuple[np.ndarray, np.ndarray]:
    """-> grasp (T, L) bool, mask (T, L) bool."""
    w = cfg.grasp_window
    touching = sig.contact & sig.contact_valid
    both = sig.pad_left & sig.pad_right & touching
    run_both = _run_length(both)
    run_touch = _run_length(touching)
    rel = sig.target_pos - sig.eef_pos[:, None, :]  # (T, L, 3)
    lag = rel[np.maximum(np.arange(len(rel)) - (w - 1), 0)]  # rel at the window's first frame
    follows = np.linalg.norm(rel - lag, axis=-1) < cfg.follow_tol
    grasp = (run_both >= w) & follows
    # Defined: no contact at all (clearly not grasped), or contact long enough to judge.
    mask = ~touching | (run_touch >= w)
    mask &= sig.contact_valid | ~sig.contact
    return grasp & mask, mask


def establishment(sat: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """sat, mask: (T, L) -> establish, establish_mask, preserve, preserve_mask (all (T, L))."""
    T = sat.shape[0]
    est = np.zeros_like(sat)
    est_m = np.zeros_like(mask)
    est[1:] = ~sat[:-1] & sat[1:]
    est_m[1:] = mask[:-1] & mask[1:]
    # established at or before t: first frame's truth counts as established at 0
    ever = np.zeros_like(sat)
    acc = sat[0] & mask[0]
    ever[0] = acc
    for t in range(1, T):
        acc = acc | (est[t] & est_m[t])
        ever[t] = acc
    pres_m = np.zeros_like(mask)
    pres_m[1:] = ever[:-1] & mask[1:]
    return est & est_m, est_m, sat & pres_m, pres_m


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


def _gap_events(sig: EpisodeSignals, cfg: EventConfig):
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


def _near_goal(sig: EpisodeSignals, touch, sat, widen, cfg: EventConfig) -> np.ndarray:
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


def container_signals(spec: TaskSpec, sig: EpisodeSignals, sat, touch, cfg: EventConfig):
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


def phase_fsm(sig: EpisodeSignals, spec: TaskSpec, sat, conj, grasp, grasp_m, cfg: EventConfig):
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
    T, L = sig.T, sig.L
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


def label_episode(spec: TaskSpec, sig: EpisodeSignals, cfg: EventConfig | None = None) -> EpisodeLabels:
    cfg = cfg or EventConfig()
    T, L = sig.T, sig.L
    idx = np.arange(T)
    sat = sig.satisfied.astype(bool)
    pmask = np.ones((T, L), dtype=bool) if sig.predicate_mask is None else sig.predicate_mask.astype(bool)
    sat = sat & pmask

    grasp, grasp_m = stable_grasp(sig, cfg)
    est, est_m, pres, pres_m = establishment(sat, pmask)
    conj = np.array([spec.goal.evaluate(list(sat[t])) for t in range(T)])
    conj_m = pmask.all(axis=1)

    phase, defined, active = phase_fsm(sig, spec, sat, conj, grasp, grasp_m, cfg)
    change = np.zeros(T, dtype=bool)
    change[1:] = phase[1:] != phase[:-1]
    near_change = np.zeros(T, dtype=bool)
    for r in range(cfg.boundary_radius + 1):
        near_change[: T - r] |= change[r:]
        near_change[r:] |= change[: T - r]
    phase_m = defined & ~near_change & conj_m
    valid = np.ones(T, dtype=bool)
    valid[1:] = [is_legal(a, b) for a, b in zip(phase[:-1], phase[1:])]
    valid_m = np.zeros(T, dtype=bool)
    valid_m[1:] = defined[1:] & defined[:-1]

    fx = sig.fixture_state
    fx_m = fx >= 0
    fj_m = np.isfinite(sig.fixture_joint)
    contact_m = sig.contact_valid.astype(bool)
    return EpisodeLabels(
        active_leaf=active, contact=sig.contact[idx, active] & contact_m[idx, active],
        contact_mask=contact_m[idx, active], grasp=grasp[idx, active], grasp_mask=grasp_m[idx, active],
        contact_leaf=sig.contact & contact_m, contact_leaf_mask=contact_m, grasp_leaf=grasp, grasp_leaf_mask=grasp_m,
        predicate=sat, predicate_mask=pmask, establish=est, establish_mask=est_m, preserve=pres, preserve_mask=pres_m,
        conjunction=conj & conj_m, conjunction_mask=conj_m,
        phase=phase, phase_mask=phase_m, phase_valid=valid, phase_valid_mask=valid_m,
        fixture_state=np.where(fx_m, fx, 0).astype(np.int64), fixture_state_mask=fx_m,
        fixture_joint=np.nan_to_num(sig.fixture_joint, nan=0.0), fixture_joint_mask=fj_m,
    )
