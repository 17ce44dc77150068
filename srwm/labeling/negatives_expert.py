"""Negatives the scripted expert drives (issue 23): real kinematics, a different outcome.

    wrong_target   around a gripper-close onset (the hand about to grasp the leaf's target): the
                   expert's own chunk toward another object of the scene -- one of the target's
                   category where the scene has one (the second black bowl), else the uninvolved
                   object nearest the hand
    wrong_goal     around the carry's turn (the grasped target lifted, about to be carried to its goal):
                   the expert's chunk carrying it toward another object of the scene instead

Each chunk comes from an `Expert` built on the stored state at the anchor (the episode's own scene
and controller state) for a one-leaf task whose target or goal is swapped. Its slew-limit memory is
set to the executed past action, so the chunk leaves the past as smoothly as the expert's own
motion does: the kinematic scorer (``labeling.kinematic``) has no seam to read, and telling the pair
apart needs to know which object is the task's. The expert's first wait-for-rest is skipped (a
carried object is moving at the anchor). The negative is then executed and labelled for the real
task like every other type (``negatives.make_task_negatives``).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from srwm.labeling.sim.env import unwrap_env
from srwm.labeling.sim.scene import as_stored as stored, restore_state
from srwm.labeling.sources.expert import Expert, ExpertConfig
from srwm.labeling.sources.expert.errors import LeafFailed
from srwm.labeling.taskspec import GoalNode, TaskSpec

EXPERT_TYPES = ("wrong_target", "wrong_goal")
MIN_ACTION_DIFF = 1e-3  # a chunk that equals the positive's is no negative


def restore_anchor(env, ep: dict, a: int) -> None:
    """The stored state of step ``a`` with its controller state (older caches: the gripper ramp)."""
    ctrl = ep["ctrl"][a] if ep.get("ctrl") is not None else None
    warm = ep["warm"][a] if ep.get("warm") is not None else None
    restore_state(env, ep["states"][a], ctrl, warm)
    if ctrl is None and ep.get("gripper") is not None:
        unwrap_env(env).robots[0].gripper.current_action = np.array(ep["gripper"][a], dtype=np.float64)


def drive_expert(env, ex: Expert, steps: int, keep: int, as_stored: bool = False):
    """Step `env` with the expert's actions for at most `steps` control steps (until it is done) ->
    (the first `keep` actions, the simulator state after each of them, steps run, failure or None).
    `as_stored`: execute each action as a float32 table stores it, so that executing the stored chunk again
    reproduces the states exactly."""
    out, states, n = [], [], 0
    try:
        while n < steps:
            act = np.array(ex.act(), dtype=np.float64)
            if ex.done:
                break
            if as_stored:
                act = stored(act)
            env.step(act)
            n += 1
            if len(out) < keep:
                out.append(act)
                states.append(unwrap_env(env).sim.get_state().flatten().copy())
    except LeafFailed as e:
        return out, states, n, f"LeafFailed: {e}"
    return out, states, n, None


def _swap(spec: TaskSpec, leaf_i: int, kind: str, ex: Expert, rng) -> tuple[TaskSpec, dict] | None:
    """A one-leaf spec whose target (wrong_target) or goal (wrong_goal) is another object, or None."""
    leaf = spec.goal_leaves[leaf_i]
    if leaf.kind != "relation":
        return None
    owner = spec.regions[leaf.goal].target if leaf.goal in spec.regions else leaf.goal
    involved = {leaf.target, owner} | {a for lf in spec.goal_leaves for a in lf.args}
    others = [o for o in spec.objects if o not in involved and o in ex.inner.obj_body_id]
    if not others:
        return None
    if kind == "wrong_target":
        same = [o for o in others if spec.objects[o] == spec.objects[leaf.target]]
        eef = ex.eef_pos()
        new = min(same or others, key=lambda o: float(np.linalg.norm(ex.obj_pos(o)[:2] - eef[:2])))
        swapped = dataclasses.replace(leaf, index=0, target=new, args=(new,) + tuple(leaf.args[1:]))
        params = {"leaf": leaf_i, "target": leaf.target, "wrong_target": new}
    else:
        new = str(rng.choice(others))
        swapped = dataclasses.replace(leaf, index=0, predicate="on", goal=new, args=(leaf.target, new))
        params = {"leaf": leaf_i, "goal": leaf.goal, "wrong_goal": new}
    return dataclasses.replace(spec, goal_leaves=(swapped,), goal=GoalNode("leaf", leaf=0)), params


def expert_negative(env, spec: TaskSpec, ep: dict, kind: str, hit, H: int, rng,
                    config: ExpertConfig | None = None):
    """-> (anchor, negative actions (H, 7), params) or None when this anchor admits none.

    ``hit``: (event step, anchor step) -- a closing onset for wrong_target, the carry's turn for
    wrong_goal -- as ``negatives`` places it; ``ep`` as in ``make_task_negatives``. Leaves the env at
    the expert chunk's last state: the caller restores before executing.
    """
    if kind not in EXPERT_TYPES:
        raise ValueError(f"unknown expert negative type {kind!r}")
    if hit is None:
        return None
    event, a = hit
    acts = ep["actions"]
    restore_anchor(env, ep, a)
    cfg = dataclasses.replace(config or ExpertConfig(), settle_max_steps=0)
    probe = Expert(env, spec, cfg)
    # the relation leaf whose target is nearest the hand: the one being grasped, or carried
    rel = [i for i, lf in enumerate(spec.goal_leaves) if lf.kind == "relation" and lf.target in probe.inner.obj_body_id]
    if not rel:
        return None
    leaf_i = min(rel, key=lambda i: float(np.linalg.norm(probe.obj_pos(spec.goal_leaves[i].target) - probe.eef_pos())))
    got = _swap(spec, leaf_i, kind, probe, rng)
    if got is None:
        return None
    swapped, params = got
    ex = Expert(env, swapped, cfg)
    ex.prev = np.array(acts[a - 1] if a > 0 else ex.prev, dtype=np.float64)
    out, _, _, failure = drive_expert(env, ex, H, H)
    if failure is not None or len(out) < H:
        return None
    neg = np.stack(out)
    if np.abs(neg - acts[a:a + H]).max() < MIN_ACTION_DIFF:
        return None
    return a, neg, {**params, "event_step": int(event)}


__all__ = ["EXPERT_TYPES", "expert_negative", "restore_anchor", "drive_expert"]
