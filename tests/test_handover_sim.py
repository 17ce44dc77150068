"""`run_handover` in the real simulator with a scripted stand-in for the policy (no checkpoint): it grasps and
lifts the target, then opens the hand in mid-air. The labeler's own signals see the drop, the rollout is handed
over there, and the expert re-plans from the fallen object and finishes; with too few steps left it cannot, and
the episode says why."""

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")


def _dropper(spec, target):
    """A "policy" that carries `target` 6 cm up with the expert's actions, then lets go in place."""
    from srwm.labeling.sources.expert import Expert
    from srwm.vocab import GRIPPER_OPEN

    def drive(env, max_steps, stop):
        ex = Expert(env, spec)
        z0, lifted, n = ex.obj_pos(target)[2], False, 0
        while n < max_steps and not stop():
            if not lifted:
                a = ex.act()
                lifted = ex.holding(target) and ex.obj_pos(target)[2] > z0 + 0.06
            else:
                a = np.r_[np.zeros(6), GRIPPER_OPEN]
            env.step(a)
            n += 1
        return {"success": False, "lifted": bool(lifted)}

    return drive


def _object_task0():
    """libero_object task 0: (its TaskSpec, its one goal leaf, a fresh env of it); the caller closes the env."""
    from srwm.labeling.sources.env import make_env, task_bddl
    from srwm.labeling.sources.expert import load_spec

    path, _ = task_bddl("libero_object", 0)
    spec = load_spec(path)
    (leaf,) = spec.goal_leaves
    return spec, leaf, make_env(path)


@pytest.mark.sim
def test_a_drop_hands_over_and_the_expert_recovers_or_says_why_not():
    from srwm.labeling.sim.env import sample_placement
    from srwm.labeling.sources.handover import run_handover

    spec, leaf, env = _object_task0()
    try:
        sample_placement(env, 0)
        ep = run_handover(env, spec, _dropper(spec, leaf.target), handover_step=250, triggers=("dropped", "stalled"),
                          max_steps=600, source_episode="t")
        assert ep.reason == "dropped" and ep.policy_info["lifted"], (ep.reason, ep.log[:3])
        H = ep.handover
        assert 0 < H < 250 and not ep.policy_success
        assert np.all(ep.actions[H - 4:H, 6] == -1.0)  # the hand was open for the steps before the hand-over
        assert ep.success and ep.failure is None, ep.log[-5:]
        dev, rep = ep.windows
        assert (dev.pool, dev.start, dev.end) == ("deviation", 0, H)
        assert (rep.pool, rep.suffix_start, rep.end, rep.start) == ("repair", H, len(ep.actions), H - 10)
        assert len(ep.states) == len(ep.ctrl) == len(ep.warmstart) == len(ep.actions) + 1
        assert ep.actions.dtype == np.float64 and np.array_equal(ep.actions, ep.actions.astype(np.float32))

        sample_placement(env, 0)
        short = run_handover(env, spec, _dropper(spec, leaf.target), handover_step=250, triggers=("dropped",),
                             max_steps=H + 30, source_episode="t")
        assert short.handover == H  # the same placement, the same policy: the same hand-over
        assert not short.success and short.failure.startswith("step limit: "), short.failure
    finally:
        env.close()


def _expert_on(spec, target=None):
    """A "policy" that is the scripted expert, on the task (`target` None) or on the task with its one leaf's
    target swapped for `target` (it grasps that object and carries it to the leaf's goal); it records, after
    every step, whether both finger pads touch each of the task's objects (the labeler's `object_pads`)."""
    import dataclasses

    from srwm.labeling.sim.signals import SignalReader
    from srwm.labeling.sources.expert import Expert
    from srwm.labeling.taskspec import GoalNode

    if target is not None:
        (leaf,) = spec.goal_leaves
        leaf = dataclasses.replace(leaf, target=target, args=(target,) + tuple(leaf.args[1:]))
        spec = dataclasses.replace(spec, goal_leaves=(leaf,), goal=GoalNode("leaf", leaf=0))
    pads = []

    def drive(env, max_steps, stop):
        ex, reader = Expert(env, spec), SignalReader(env, spec)
        while len(pads) < max_steps and not stop():
            a = ex.act()
            if ex.done:
                break
            env.step(a)
            pads.append(dict(zip(reader.objects, reader.read().object_pads)))
        return {"success": bool(ex.success())}

    return drive, pads


@pytest.mark.sim
@pytest.mark.timeout(1800)  # about 18 CPU s; a niced run beside a 2-core build took 16 min of wall clock
def test_a_wrong_object_grasp_fires_wrong_contact_and_the_expert_itself_fires_neither_new_trigger():
    from srwm.labeling.sim.env import sample_placement
    from srwm.labeling.sources.handover import run_handover

    spec, leaf, env = _object_task0()
    try:
        # the expert as the policy: a clean pick and place, with all five triggers watching, fires none
        sample_placement(env, 0)
        drive, _ = _expert_on(spec)
        ep = run_handover(env, spec, drive, triggers=("dropped", "leaf_undone", "phase_backward", "wrong_contact"),
                          max_steps=400, source_episode="t")
        assert ep.reason == "policy_success" and ep.onset is None, (ep.reason, ep.log[:3])

        # the same placement, the expert on the nearest other object: both pads on it hand over
        sample_placement(env, 0)
        inner = env.env if hasattr(env, "env") else env
        goal = spec.regions[leaf.goal].target if leaf.goal in spec.regions else leaf.goal
        eef = inner.sim.data.site_xpos[inner.robots[0].eef_site_id]
        other = min((o for o in spec.objects if o not in (leaf.target, goal) and o in inner.obj_body_id),
                    key=lambda o: float(np.linalg.norm(inner.sim.data.xpos[inner.obj_body_id[o]][:2] - eef[:2])))
        drive, pads = _expert_on(spec, other)
        ep = run_handover(env, spec, drive, triggers=("dropped", "stalled", "phase_backward", "wrong_contact"),
                          max_steps=600, source_episode="t")
        assert ep.reason == "wrong_contact", (ep.reason, other, ep.log[:3])
        on = [p[other] for p in pads]
        first = on.index(True) + 1  # the first step both pads touched it
        assert ep.onset == first and ep.handover == first + 4 and all(on[first - 1:first + 4]), (ep.onset, on)
        assert not any(p[leaf.target] for p in pads)  # the target itself was never touched
        assert ep.success and ep.failure is None, ep.log[-5:]  # the expert sets it down and does the task
    finally:
        env.close()
