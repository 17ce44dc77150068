"""The vocabulary every stage shares, defined once (DESIGN §2: imports run down to here).

Phases, roles, the per-task leaf capacity and the gripper command convention are
read by the labeler, the dataset schema, the model and the evaluator alike; a
second copy anywhere else is a bug waiting to diverge.
"""

from __future__ import annotations

#: Event-driven phases, in label-id order (DESIGN §5).
PHASES: tuple[str, ...] = ("approach", "grasp", "transport", "align", "release", "complete", "interact", "transition")

#: The five non-exchangeable predictive state components, in order (paper §4).
ROLES: tuple[str, ...] = ("gripper", "target", "goal", "relation", "phase")

#: Goal leaves per task that every per-leaf label and head has room for (LIBERO's most is 3).
MAX_LEAVES = 4

#: LIBERO's OSC_POSE control rate (Hz).
CONTROL_HZ = 20

#: robosuite's gripper command: -1 opens, +1 closes.
GRIPPER_OPEN = -1.0
GRIPPER_CLOSE = 1.0

__all__ = ["PHASES", "ROLES", "MAX_LEAVES", "CONTROL_HZ", "GRIPPER_OPEN", "GRIPPER_CLOSE"]
