"""When a policy rollout is handed over to the scripted expert (pure logic: no simulator).

A `HandoverTrigger` reads the labeler's own per-step signals (`labeling.sim.signals.FrameSignals`: finger
pads on each leaf's target and on each of the task's objects, LIBERO's predicate per leaf, the target's and
the hand's position) after every control step the policy executes, and names the first violation it sees:

    dropped         a leaf's target that was carried (both finger pads on it, lifted `lift` above where it was
                    grasped) has been out of the hand for `drop_steps` steps while its leaf does not hold
    leaf_undone     a goal leaf that held has not held for `undone_steps` steps
    stalled         for `stall_steps` steps the hand moved less than `stall_dist` and no grasp or leaf changed
    phase_backward  the labeler's phase of a pick-and-place leaf has gone back to an earlier phase of its plan
                    (approach < grasp < transport < align < release < complete) and stayed below the phase it
                    left for `backward_steps` steps, on the same active leaf, where neither `dropped`'s nor
                    `leaf_undone`'s condition explains it (below)
    wrong_contact   both finger pads have touched one of the task's objects for `wrong_steps` steps running,
                    where, at the first of those steps, that object was no role of a leaf that was due: not
                    the target nor the goal of a leaf that did not hold and whose prerequisites held

phase_backward reads the phase exactly as the labeler does (`events.label_episode`'s `phase_fsm` with its
`EventConfig`, stable grasps and goal conjunction) on the frames seen so far, recomputed after every step:
the offline reading looks a few frames ahead (a fall, a gripper that opens), so a frame's phase is final only
once later frames are in, and the trigger judges the reading of the whole prefix (cost: one labeler pass per
step, quadratic in the policy's steps; about 9 CPU s over 600 steps). The regression is the earliest frame
from which every phase of the active leaf stays below the phase of the frame before it; it lasts until the
reading climbs back to that phase or the active leaf changes. A container's interact / transition (the
drawer an `in` leaf needs open) is no step of that line and ends a regression, as does a fixture leaf:
its reading follows contact with the part (interact while touching), so letting go of a drawer to take it
again is part of a plan, and its state lost after it held is `leaf_undone`. Disjoint from the others: a
regression during which its leaf's target was out of the hand after being carried, its leaf not holding
(`dropped`'s condition), or its leaf had held and no longer did (`leaf_undone`'s), is theirs and never
fires `phase_backward`, asked for or not (ask for all three to hand over on any). What is left for it: a
grasp let go of or lost before the target was carried `lift` up (grasp or a short transport back to
approach, e.g. a grasp lost as the policy starts to lift), a target carried away from its goal while still
held (align back to transport), a release the hand closes on again away from where its leaf holds. The
labeler reads a target let go of where it lies as set down there (release: its resting spot is "near"), so
such a regression begins where that release ends (release back to approach), or at the regrasp.

wrong_contact needs `object_pads` (the reader's `objects`) and the roles of each object: `object_target`,
`object_goal` (O, L) (`object_roles`) and `before` (L, L), the leaves each leaf waits for (the expert
planner's `dependencies`: a container opened before something goes in, a stack built bottom up). Both pads
is the labeler's raw input of a stable grasp; `wrong_steps` at the labeler's `grasp_window` (5) asks for a
grasp as long as the labeler's (its follow test aside). A grasp that began on a due role keeps going when
its leaf comes to hold (the release after a placement), and the fixtures (a drawer, a knob) are no objects.

Only the triggers asked for are reported (and the two that need more than the first three's signals are
computed only when asked); a step-based hand-over (`handover_step`) is the caller's count. Beside the step a
violation fires at, the trigger keeps its `onset`: the step its condition began (the first step out of the
hand, the first step the leaf no longer held, the last step of progress before the stall, the first step of
the phase regression, the first step of the wrong contact), where the rollout diverged from success (a
`near_miss` negative is anchored there).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from srwm.labeling.events import EpisodeSignals, EventConfig, stable_grasp
from srwm.labeling.phases import ALIGN, APPROACH, COMPLETE, GRASP, RELEASE, TRANSPORT, phase_fsm
from srwm.labeling.taskspec import TaskSpec

HANDOVER_TRIGGERS = ("dropped", "leaf_undone", "stalled", "phase_backward", "wrong_contact")

#: the plan of a pick-and-place leaf, in order: phase -> its rank (phase_backward)
PLAN_RANK = {APPROACH: 0, GRASP: 1, TRANSPORT: 2, ALIGN: 3, RELEASE: 4, COMPLETE: 5}


def object_roles(spec: TaskSpec, objects) -> tuple[np.ndarray, np.ndarray]:
    """-> object_target, object_goal (O, L) bool: object `objects[o]` is leaf l's target / its goal (the
    receptacle, or the object a goal region belongs to)."""
    owner = lambda g: spec.regions[g].target if g in spec.regions else g  # noqa: E731
    target = np.array([[lf.target == o for lf in spec.goal_leaves] for o in objects], bool).reshape(-1, spec.n_leaves)
    goal = np.array([[lf.kind == "relation" and owner(lf.goal) == o for lf in spec.goal_leaves] for o in objects],
                    bool).reshape(-1, spec.n_leaves)
    return target, goal


@dataclass
class HandoverTrigger:
    """`update(signals)` after each executed step -> the violation first seen (then kept), else None.

    `movable`: (L,) which leaves' targets are objects a hand carries (relation leaves); the others (a
    drawer, a knob) are not "dropped" when let go. `phase_backward` needs `spec` (and the labeler's
    `events` settings); `wrong_contact` needs `object_target`, `object_goal` (O, L) and optionally `before`
    (L, L): `before[i, j]`, leaf i waits for leaf j (module docstring)."""

    triggers: tuple[str, ...]
    movable: np.ndarray
    stall_steps: int = 40
    stall_dist: float = 0.01
    lift: float = 0.03
    drop_steps: int = 5
    undone_steps: int = 3
    backward_steps: int = 10
    wrong_steps: int = 5
    spec: TaskSpec | None = None
    events: EventConfig = field(default_factory=EventConfig)
    object_target: np.ndarray | None = None
    object_goal: np.ndarray | None = None
    before: np.ndarray | None = None
    reason: str | None = None
    step: int | None = None  # steps seen when `reason` fired
    onset: int | None = None  # steps seen when the fired violation's condition began (<= step)
    _n: int = 0
    _grasp_z: dict = field(default_factory=dict)  # leaf -> target z when the grasp began
    _carried: set = field(default_factory=set)  # leaves whose target was carried
    _out: dict = field(default_factory=dict)  # leaf -> steps out of the hand since it was carried
    _held_once: set = field(default_factory=set)  # leaves that held at some step
    _false: dict = field(default_factory=dict)  # leaf -> steps false since it held
    _anchor: tuple | None = None  # (step, eef position, held, predicate) of the last progress
    _frames: list = field(default_factory=list)  # phase_backward: every step's signals
    _conj: list = field(default_factory=list)  # phase_backward: the goal tree on each step's truth
    _theirs: list = field(default_factory=list)  # phase_backward: (L,) dropped's / leaf_undone's condition per step
    _touch: dict = field(default_factory=dict)  # wrong_contact: object -> (first step of its contact, wrong then)

    def __post_init__(self):
        unknown = [t for t in self.triggers if t not in HANDOVER_TRIGGERS]
        if unknown:
            raise ValueError(f"unknown hand-over trigger {unknown[0]!r} (known: {HANDOVER_TRIGGERS})")
        self.movable = np.asarray(self.movable, bool)
        if "phase_backward" in self.triggers and self.spec is None:
            raise ValueError("hand-over trigger 'phase_backward' reads the labeler's phase: it needs the TaskSpec")
        if "wrong_contact" in self.triggers:
            if self.object_target is None or self.object_goal is None:
                raise ValueError("hand-over trigger 'wrong_contact' needs each object's roles "
                                 "(object_target, object_goal: `object_roles`)")
            self.object_target = np.asarray(self.object_target, bool)
            self.object_goal = np.asarray(self.object_goal, bool)
            L = self.object_target.shape[1]
            self.before = np.zeros((L, L), bool) if self.before is None else np.asarray(self.before, bool)
        if min(self.backward_steps, self.wrong_steps) < 1:
            raise ValueError("backward_steps and wrong_steps must be >= 1")

    def update(self, sig) -> str | None:
        """One step's signals (`pad_left`, `pad_right`, `predicate`: (L,) bool; `target_pos`: (L, 3);
        `eef_pos`: (3,); phase_backward: every field `events.EpisodeSignals` stacks; wrong_contact:
        `object_pads` (O,))."""
        self._n += 1
        held = np.asarray(sig.pad_left, bool) & np.asarray(sig.pad_right, bool)
        pred = np.asarray(sig.predicate, bool)
        z = np.asarray(sig.target_pos, np.float64)[:, 2]
        found = []  # (violation, the step its condition began)
        for i in np.flatnonzero(self.movable):
            i = int(i)
            if held[i]:
                self._grasp_z.setdefault(i, float(z[i]))
                self._out.pop(i, None)
                if z[i] > self._grasp_z[i] + self.lift:
                    self._carried.add(i)
            else:
                self._grasp_z.pop(i, None)
                if i in self._carried:
                    self._out[i] = self._out.get(i, 0) + 1
                    if pred[i]:  # let go where it belongs: a place, not a drop
                        self._carried.discard(i)
                        self._out.pop(i)
                    elif self._out[i] >= self.drop_steps:
                        found.append(("dropped", self._n - self._out[i] + 1))
        for i in range(len(pred)):
            if pred[i]:
                self._held_once.add(i)
                self._false.pop(i, None)
            elif i in self._held_once:
                self._false[i] = self._false.get(i, 0) + 1
                if self._false[i] >= self.undone_steps:
                    found.append(("leaf_undone", self._n - self._false[i] + 1))
        eef = np.asarray(sig.eef_pos, np.float64)
        a = self._anchor
        if a is None or np.linalg.norm(eef - a[1]) > self.stall_dist or not np.array_equal(held, a[2]) \
                or not np.array_equal(pred, a[3]):
            self._anchor = (self._n, eef.copy(), held.copy(), pred.copy())
        elif self._n - a[0] >= self.stall_steps:
            found.append(("stalled", a[0]))
        if "phase_backward" in self.triggers:
            theirs = np.zeros(len(pred), bool)  # dropped's / leaf_undone's condition on each leaf at this step
            theirs[list(self._out)] = True
            theirs[[i for i in self._held_once if not pred[i]]] = True
            onset = self._backward(sig, theirs)
            if onset is not None:
                found.append(("phase_backward", onset))
        if "wrong_contact" in self.triggers:
            onset = self._wrong_contact(sig, pred)
            if onset is not None:
                found.append(("wrong_contact", onset))
        asked = [f for f in found if f[0] in self.triggers]
        if asked and self.reason is None:
            (self.reason, self.onset), self.step = asked[0], self._n
        return self.reason

    def phases(self) -> tuple[np.ndarray, np.ndarray]:
        """The labeler's reading of the steps seen so far -> phase, active leaf (n,) int: `label_episode`'s
        own steps (its stable grasp, goal tree and `phase_fsm` on the same signals and settings)."""
        sig = EpisodeSignals.stack(self._frames)
        sat = sig.satisfied.astype(bool)
        if sig.predicate_mask is not None:
            sat = sat & sig.predicate_mask.astype(bool)
        grasp, grasp_m = stable_grasp(sig, self.events)
        phase, _, active = phase_fsm(sig, self.spec, sat, np.array(self._conj, bool), grasp, grasp_m, self.events)
        return phase, active

    def _backward(self, sig, theirs: np.ndarray) -> int | None:
        """The onset of a phase regression of `backward_steps` or more steps that is not theirs, else None."""
        self._frames.append(sig)
        sat = np.asarray(sig.satisfied, bool)
        if getattr(sig, "predicate_mask", None) is not None:
            sat = sat & np.asarray(sig.predicate_mask, bool)
        self._conj.append(self.spec.goal.evaluate(list(sat)))
        self._theirs.append(theirs)
        n = len(self._frames)
        if n <= self.backward_steps:
            return None
        phase, active = self.phases()
        pick = np.array([lf.kind != "fixture" for lf in self.spec.goal_leaves], bool)
        rank = np.array([PLAN_RANK.get(int(p), np.inf) if pick[a] else np.inf for p, a in zip(phase, active)])
        other = np.flatnonzero(active != active[-1])
        first = int(other[-1]) + 1 if other.size else 0  # the last run of one active leaf starts here
        stay = np.maximum.accumulate(rank[::-1])[::-1]  # stay[k]: the highest rank from frame k to now
        theirs = np.logical_or.accumulate(np.array(self._theirs)[::-1, active[-1]])[::-1]  # from frame k to now
        s = np.arange(first + 1, n - self.backward_steps + 1)  # a regression at s: frames s..n-1 below s-1
        hit = s[np.isfinite(rank[s - 1]) & (stay[s] < rank[s - 1]) & ~theirs[s]]
        return int(hit[0]) + 1 if hit.size else None  # frames are steps 1..n

    def _wrong_contact(self, sig, pred: np.ndarray) -> int | None:
        """The onset of a both-pad contact of `wrong_steps` or more steps that began off every due role."""
        pads = getattr(sig, "object_pads", None)
        if pads is None:
            raise ValueError("hand-over trigger 'wrong_contact' reads FrameSignals.object_pads: none in this step's "
                             "signals")
        pads = np.asarray(pads, bool)
        if pads.shape != self.object_target.shape[:1]:
            raise ValueError(f"object_pads {pads.shape} does not match the {len(self.object_target)} objects' roles")
        unsat = ~pred
        due = unsat & ~(self.before & unsat[None, :]).any(axis=1)  # not holding, and nothing left to wait for
        if not due.any():
            due = unsat  # a cycle of prerequisites: every leaf left
        allowed = (self.object_target[:, due] | self.object_goal[:, due]).any(axis=1)
        hit = None
        for o in range(len(pads)):
            if not pads[o]:
                self._touch.pop(o, None)
                continue
            start, wrong = self._touch.setdefault(o, (self._n, not allowed[o]))
            if wrong and self._n - start + 1 >= self.wrong_steps and (hit is None or start < hit):
                hit = start
        return hit


__all__ = ["HANDOVER_TRIGGERS", "PLAN_RANK", "HandoverTrigger", "object_roles"]
