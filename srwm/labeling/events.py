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
  complete; interact / transition for fixture leaves), validated against
  `LEGAL_TRANSITIONS`; frames next to a phase change are masked.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

from srwm.labeling.taskspec import TaskSpec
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
    release_window: int = 5  # frames off the target after opening before a release ends
    boundary_radius: int = 1  # frames on each side of a phase change that are masked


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

    @staticmethod
    def stack(frames: list) -> "EpisodeSignals":
        names = [f.name for f in fields(EpisodeSignals)]
        return EpisodeSignals(**{n: np.stack([getattr(fr, n) for fr in frames]) for n in names})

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
    first unsatisfied leaf; else the last one established."""
    unsat = np.flatnonzero(~sat[t])
    touching = [i for i in np.flatnonzero(touch[t]) if not sat[t, i]]
    if touching:
        return int(touching[0])
    if len(unsat):
        future = nxt[t, unsat]
        return int(unsat[np.argmin(future)]) if (future <= sat.shape[0]).any() else int(unsat[0])
    return last_est


def phase_fsm(sig: EpisodeSignals, spec: TaskSpec, sat, conj, grasp, grasp_m, cfg: EventConfig):
    """Event-driven phase reading, one pass over the episode.

    conj: (T,) bool, the goal tree on `sat` (computed once by the caller).
    -> phase (T,) int, defined (T,) bool (inputs of the reading were defined), active (T,) int.

    Relation leaf: approach until a stable grasp; grasp until the target has moved
    `lift_delta`; transport; align once within `align_radius` of the goal (a regrasp there,
    after carrying, stays align); release from
    the moment the grasp ends near the goal (or the predicate holds while grasped) until
    the gripper has been off the target for `release_window` frames; complete once the
    whole goal has held for `complete_window` frames. A release that leaves the leaf
    false goes back to approach. Fixture leaf: approach, interact (touching the part),
    transition (its joint moving), release once the desired state holds.
    """
    T = sig.T
    touch = sig.contact & sig.contact_valid
    nxt = _next_contact(touch)
    complete = _run_length(conj) >= cfg.complete_window
    phase = np.zeros(T, dtype=np.int64)
    defined = np.ones(T, dtype=bool)
    active = np.zeros(T, dtype=np.int64)
    grasp_pos, last_est, off_target, carried = None, 0, 0, False
    prev_phase, prev_leaf = APPROACH, -1
    for t in range(T):
        if t and (newly := np.flatnonzero(sat[t] & ~sat[t - 1])).size:
            last_est = int(newly[-1])
        releasing = prev_phase == RELEASE and prev_leaf >= 0 and off_target < cfg.release_window
        l = prev_leaf if releasing else _candidate_leaf(t, touch, sat, nxt, last_est)
        if l != prev_leaf:
            grasp_pos, off_target, carried = None, 0, False
        leaf = spec.goal_leaves[l]
        off_target = 0 if touch[t, l] else off_target + 1
        if complete[t]:
            ph = COMPLETE
        elif leaf.kind == "fixture":
            dq = abs(sig.fixture_joint[t, l] - sig.fixture_joint[t - 1, l]) if t else 0.0
            if sat[t, l]:
                ph = RELEASE
            elif dq > cfg.joint_eps:
                ph = TRANSITION
            else:
                ph = INTERACT if touch[t, l] else APPROACH
        elif not grasp_m[t, l]:
            ph, defined[t] = prev_phase, False  # ambiguous contact: keep the reading, masked
        elif grasp[t, l]:
            if grasp_pos is None:
                grasp_pos = sig.target_pos[t, l].copy()
            near = bool(np.isfinite(sig.goal_pos[t, l]).all()) and \
                np.linalg.norm(sig.target_pos[t, l, :2] - sig.goal_pos[t, l, :2]) < cfg.align_radius
            moved = np.linalg.norm(sig.target_pos[t, l] - grasp_pos) > cfg.lift_delta
            carried |= bool(moved)
            if sat[t, l]:
                ph = RELEASE
            elif near and carried:  # a regrasp near the goal after carrying is still aligning
                ph = ALIGN
            else:
                ph = TRANSPORT if moved else GRASP
        else:
            grasp_pos = None
            if prev_phase in (ALIGN, RELEASE) and prev_leaf == l and off_target < cfg.release_window:
                ph = RELEASE
            elif sat[t, l]:
                ph = RELEASE  # established without a grasp (pushed, knocked): approach->release is flagged
            else:
                ph = APPROACH
        phase[t], active[t] = ph, l
        prev_phase, prev_leaf = ph, l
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
        active_leaf=active,
        contact=sig.contact[idx, active] & contact_m[idx, active],
        contact_mask=contact_m[idx, active],
        grasp=grasp[idx, active],
        grasp_mask=grasp_m[idx, active],
        contact_leaf=sig.contact & contact_m,
        contact_leaf_mask=contact_m,
        grasp_leaf=grasp,
        grasp_leaf_mask=grasp_m,
        predicate=sat,
        predicate_mask=pmask,
        establish=est,
        establish_mask=est_m,
        preserve=pres,
        preserve_mask=pres_m,
        conjunction=conj & conj_m,
        conjunction_mask=conj_m,
        phase=phase,
        phase_mask=phase_m,
        phase_valid=valid,
        phase_valid_mask=valid_m,
        fixture_state=np.where(fx_m, fx, 0).astype(np.int64),
        fixture_state_mask=fx_m,
        fixture_joint=np.nan_to_num(sig.fixture_joint, nan=0.0),
        fixture_joint_mask=fj_m,
    )
