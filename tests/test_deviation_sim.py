"""A deviation episode yields a repair window whose stored suffix, replayed from the
stored deviated state, ends in success."""

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.mark.sim
def test_early_release_repair_window():
    from srwm.labeling.sources.deviation import Deviation, replay_suffix, run_deviation
    from srwm.labeling.sources.env import make_env, reset_to, task_bddl, task_init_states
    from srwm.labeling.sources.expert import load_spec

    path, _ = task_bddl("libero_object", 1)
    spec = load_spec(path)
    env = make_env(path)
    try:
        reset_to(env, task_init_states("libero_object", 1)[0])
        ep = run_deviation(env, spec, Deviation("early_release", start=30, duration=15),
                           source_episode="libero_object/1/init0")
        assert ep.violation == "grasp_lost"
        assert ep.dev_start <= ep.violation_frame <= ep.dev_end
        pools = {w.pool for w in ep.windows}
        assert pools == {"expert", "deviation", "repair"}
        assert all(w.source_episode == "libero_object/1/init0" for w in ep.windows)
        rep = ep.window("repair")
        assert rep.start < rep.violation_frame < rep.suffix_start < rep.end
        assert ep.success
        assert replay_suffix(env, ep)
        assert ep.states.shape[0] == ep.actions.shape[0] + 1
        assert np.all(np.abs(ep.actions) <= 1.0 + 1e-9)
    finally:
        env.close()


@pytest.mark.sim
def test_early_release_on_a_task_with_no_object_to_carry():
    """An open-the-drawer task has no relation leaf, so `early_release` opens the gripper at its start
    (on the handle) instead of looking up the drawer region as a held object (the libero_goal_train
    build dropped this rollout with KeyError 'wooden_cabinet_1_middle_region')."""
    from srwm.labeling.sim.env import sample_placement
    from srwm.labeling.sources.deviation import Deviation, run_deviation
    from srwm.labeling.sources.env import make_env, task_bddl
    from srwm.labeling.sources.expert import load_spec

    path, _ = task_bddl("libero_goal", 0)
    spec = load_spec(path)
    assert all(lf.kind != "relation" for lf in spec.goal_leaves)
    env = make_env(path)
    try:
        sample_placement(env, 200)  # the build's deviation seed
        ep = run_deviation(env, spec, Deviation("early_release", start=40, duration=20),
                           source_episode="libero_goal/0/seed200", max_steps=800)
        assert ep.dev_start == 40 and ep.dev_end == 60
        assert np.all(ep.actions[40:60, 6] == -1.0)  # the gripper opened during the deviation
        assert {w.pool for w in ep.windows} == {"expert", "deviation", "repair"}
        assert ep.success
    finally:
        env.close()
