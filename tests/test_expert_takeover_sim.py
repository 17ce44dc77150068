"""The scripted expert taking over a state someone else reached with an object in the hand (issue 22 item 2):
a held object that no pending leaf wants is set down on the table before the plan; a held object whose leaf
comes later in the plan is carried on to its goal first. The states are reached by an expert told another
goal (one leaf, its target swapped), then a fresh expert with the real task takes over."""

import dataclasses
import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")


def _one_leaf(spec, leaf, target):
    from srwm.labeling.taskspec import GoalNode

    lf = dataclasses.replace(leaf, index=0, target=target, args=(target,) + tuple(leaf.args[1:]))
    return dataclasses.replace(spec, goal_leaves=(lf,), goal=GoalNode("leaf", leaf=0))


def _hold_lifted(env, spec, name, max_steps=300):
    """Roll an expert of `spec` until it holds `name` 5 cm above where it lay; -> its last action."""
    from srwm.labeling.sources.expert import Expert

    ex = Expert(env, spec)
    z0 = ex.obj_pos(name)[2]
    for _ in range(max_steps):
        a = ex.act()
        env.step(a)
        if ex.holding(name) and ex.obj_pos(name)[2] > z0 + 0.05:
            return a
    raise AssertionError(f"{name} never held and lifted: {ex.log[-3:]}")


def _take_over(env, spec, last, max_steps=700, watch=()):
    """A fresh expert of the real task from here; -> (expert, first step each watched leaf held)."""
    from srwm.labeling.sources.expert import Expert

    ex = Expert(env, spec)
    ex.prev = np.array(last, dtype=np.float64)
    first = {}
    for t in range(max_steps):
        a = ex.act()
        if ex.done:
            break
        env.step(a)
        for i in watch:
            if i not in first and ex.leaf_true(spec.goal_leaves[i]):
                first[i] = t
    return ex, first


@pytest.mark.sim
def test_an_object_no_leaf_wants_is_set_down_before_the_plan():
    from srwm.labeling.sim.env import sample_placement
    from srwm.labeling.sources.env import make_env, task_bddl
    from srwm.labeling.sources.expert import load_spec

    path, _ = task_bddl("libero_object", 0)
    spec = load_spec(path)
    env = make_env(path)
    try:
        sample_placement(env, 0)
        (leaf,) = spec.goal_leaves
        involved = set(leaf.args) | {spec.regions[leaf.goal].target}
        inner = env.env
        other = min((o for o in spec.objects if o not in involved and o in inner.obj_body_id),
                    key=lambda o: float(np.linalg.norm(inner.sim.data.body_xpos[inner.obj_body_id[o]][:2]
                                                       - inner.sim.data.body_xpos[inner.obj_body_id[leaf.target]][:2])))
        last = _hold_lifted(env, _one_leaf(spec, leaf, other), other)
        ex, _ = _take_over(env, spec, last)
        assert any(line.startswith(f"set down {other}") for line in ex.log), ex.log[:5]
        assert ex.success(), ex.log[-5:]
        assert not ex.holding(other) and not ex.leaf_true(_one_leaf(spec, leaf, other).goal_leaves[0])
    finally:
        env.close()


@pytest.mark.sim
def test_a_held_object_whose_leaf_comes_later_is_carried_on_first():
    from srwm.labeling.sim.env import sample_placement
    from srwm.labeling.sources.env import make_env, task_bddl
    from srwm.labeling.sources.expert import load_spec
    from srwm.labeling.sources.expert.planner import plan_order

    path, _ = task_bddl("libero_10", 0)  # both the alphabet soup and the tomato sauce in the basket
    spec = load_spec(path)
    order = [st.leaf.index for st in plan_order(spec) if st.leaf is not None]
    later = order[-1]
    env = make_env(path)
    try:
        sample_placement(env, 0)
        lf = spec.goal_leaves[later]
        last = _hold_lifted(env, _one_leaf(spec, lf, lf.target), lf.target)
        ex, first = _take_over(env, spec, last, max_steps=900, watch=range(spec.n_leaves))
        assert any(line.startswith(f"holding {lf.target}: carried on") for line in ex.log), ex.log[:5]
        assert not any(line.startswith("set down") for line in ex.log)
        assert ex.success(), ex.log[-5:]
        assert first[later] < first[order[0]], first  # the held one went in first
    finally:
        env.close()
