"""When a policy rollout is handed over to the scripted expert (pure logic: no simulator).

A `HandoverTrigger` reads the labeler's own per-step signals (`labeling.sim.signals.FrameSignals`: finger
pads on each leaf's target, LIBERO's predicate per leaf, the target's and the hand's position) after every
control step the policy executes, and names the first violation it sees:

    dropped      a leaf's target that was carried (both finger pads on it, lifted `lift` above where it was
                 grasped) has been out of the hand for `drop_steps` steps while its leaf does not hold
    leaf_undone  a goal leaf that held has not held for `undone_steps` steps
    stalled      for `stall_steps` steps the hand moved less than `stall_dist` and no grasp or leaf changed

Only the triggers asked for are reported; a step-based hand-over (`handover_step`) is the caller's count.
Beside the step a violation fires at, the trigger keeps its `onset`: the step its condition began (the
first step out of the hand, the first step the leaf no longer held, the last step of progress before the
stall), where the rollout diverged from success (a `near_miss` negative is anchored there).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

HANDOVER_TRIGGERS = ("dropped", "leaf_undone", "stalled")


@dataclass
class HandoverTrigger:
    """`update(signals)` after each executed step -> the violation first seen (then kept), else None.

    `movable`: (L,) which leaves' targets are objects a hand carries (relation leaves); the others (a
    drawer, a knob) are not "dropped" when let go."""

    triggers: tuple[str, ...]
    movable: np.ndarray
    stall_steps: int = 40
    stall_dist: float = 0.01
    lift: float = 0.03
    drop_steps: int = 5
    undone_steps: int = 3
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

    def __post_init__(self):
        unknown = [t for t in self.triggers if t not in HANDOVER_TRIGGERS]
        if unknown:
            raise ValueError(f"unknown hand-over trigger {unknown[0]!r} (known: {HANDOVER_TRIGGERS})")
        self.movable = np.asarray(self.movable, bool)

    def update(self, sig) -> str | None:
        """One step's signals (`pad_left`, `pad_right`, `predicate`: (L,) bool; `target_pos`: (L, 3);
        `eef_pos`: (3,))."""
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
        asked = [f for f in found if f[0] in self.triggers]
        if asked and self.reason is None:
            (self.reason, self.onset), self.step = asked[0], self._n
        return self.reason


__all__ = ["HANDOVER_TRIGGERS", "HandoverTrigger"]
