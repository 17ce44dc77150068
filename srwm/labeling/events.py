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
  and frames that admit two readings are masked (rules in `phase_fsm`, phases.py).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

# The phase machine and its vocabulary live in phases.py (which imports nothing from here);
# re-exported so every caller keeps reading them from `srwm.labeling.events`.
from srwm.labeling.phases import (  # noqa: F401
    _ENGAGED, ALIGN, APPROACH, COMPLETE, CONTAINER_KINDS, GRASP, INTERACT, LEGAL_TRANSITIONS, RELEASE, TRANSITION,
    TRANSPORT, _beside_runs, _candidate_leaf, _gap_events, _moving, _near_goal, _next_contact, _run_length,
    container_signals, is_legal, phase_fsm,
)
from srwm.labeling.taskspec import FIXTURE_KINDS, TaskSpec  # noqa: F401
from srwm.vocab import PHASES  # noqa: F401  (rollout_demo reads PHASES from here)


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
