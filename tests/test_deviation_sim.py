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
