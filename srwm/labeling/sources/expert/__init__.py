"""Privileged-state scripted expert for LIBERO tasks (issue 3, taken apart in issue 10).

The expert reads object poses, sites and joints straight from the MuJoCo simulator (the
model never does) and emits LIBERO's 7-D OSC_POSE delta actions. What to do comes from the
TaskSpec alone: every goal leaf is turned into a skill by its predicate and the kind of its
receptacle, never by task name or language.

    config.py     ExpertConfig: every tuned constant, with a provenance hash
    planner.py    TaskSpec -> ordered skill steps (pure; no simulator)
    core.py       Expert (runs the plan), run_expert, solve_task, load_spec
    scene.py      scene queries: point clouds, rays, what is held, cruise heights
    control.py    hand frames, moves, holds, the bounded smooth action filter
    fixtures.py   which joint opens what, joint goals for open / closed / on / off
    skills/       one module per skill: grasp, place, lay_down, push, side_entry,
                  pick_place, drawer, hinge, knob, fixture
    errors.py     LeafFailed: the one exception a skill failure or unsupported leaf raises

Motion is demonstrator-like: approach above, descend, grasp, lift to a cruise height that
clears the scene, transport, align, lower, release, retreat.
"""

from srwm.labeling.sources.expert.config import (  # noqa: F401
    CLOSE,
    GRIPPER_MAX_OPENING,
    OPEN,
    POS_SCALE,
    ROT_SCALE,
    ExpertConfig,
)
from srwm.labeling.sources.expert.control import axis_angle as _axis_angle  # noqa: F401
from srwm.labeling.sources.expert.control import rot as _rot  # noqa: F401
from srwm.labeling.sources.expert.control import rotz as _rotz  # noqa: F401
from srwm.labeling.sources.expert.control import wrap as _wrap  # noqa: F401
from srwm.labeling.sources.expert.core import Episode, Expert, load_spec, run_expert, solve_task  # noqa: F401
from srwm.labeling.sources.expert.errors import ExpertFailure, LeafFailed  # noqa: F401
from srwm.labeling.sources.expert.planner import Step, plan_order  # noqa: F401

__all__ = [
    "CLOSE", "OPEN", "POS_SCALE", "ROT_SCALE", "GRIPPER_MAX_OPENING", "ExpertConfig", "Expert", "Episode",
    "run_expert", "solve_task", "load_spec", "LeafFailed", "ExpertFailure", "Step", "plan_order",
]
