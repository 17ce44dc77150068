"""A sampled placement depends on its seed alone, also in a soft-reset env (the dataset builder's).

LIBERO places an object that starts on / in a fixture's region at the fixture's sampled pose plus the
region site's position read from the simulator, which is right only while the fixture sits where a freshly
loaded model has it. A soft reset (hard_reset=False) keeps the previous placement's fixture pose, so the
offset doubled: in libero_spatial task 7 the bowl "on the stove" started off the table and the
libero_spatial_train build dropped every placement of the task.

A hard reset (hard_reset=True, the physics env of the expert bench) had the opposite problem: every reset
re-appended the task's fixture-state samplers to a list LIBERO never clears, so an official init state's
fixtures moved from one episode to the next in one env.
"""

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

pytestmark = pytest.mark.sim


def test_soft_reset_placement_equals_a_fresh_models():
    from libero.libero.envs.env_wrapper import ControlEnv

    from srwm.labeling.sim.env import flat_state, sample_placement, task_ref

    ref = task_ref("libero_spatial", 7)  # "pick up the black bowl on the stove ..."
    kw = dict(bddl_file_name=ref.bddl_path, has_renderer=False, has_offscreen_renderer=False,
              use_camera_obs=False, ignore_done=True)
    soft, hard = ControlEnv(hard_reset=False, **kw), ControlEnv(hard_reset=True, **kw)
    try:
        sample_placement(soft, 1)  # another layout first: the fixtures move
        sample_placement(soft, 0)
        sample_placement(hard, 0)
        np.testing.assert_array_equal(flat_state(soft), flat_state(hard))
        inner = soft.env
        bowl = inner.sim.data.body_xpos[inner.obj_body_id["akita_black_bowl_1"]]
        cook = inner.sim.data.get_site_xpos("flat_stove_1_cook_region")
        assert np.linalg.norm(bowl[:2] - cook[:2]) < 0.03 and bowl[2] > 0.85  # on the stove, on the table
    finally:
        soft.close()
        hard.close()


def test_a_hard_reset_env_gives_an_init_state_the_same_scene_in_every_episode():
    """libero_spatial task 4 starts with the cabinet's top drawer shut: one fixture-state sampler. Before
    `reset_to` cleared LIBERO's list of them, reset k drew k + 1 samples first, and the cabinet and the
    stove landed up to 1.3 cm apart between the episodes of one env."""
    from libero.libero.envs.env_wrapper import ControlEnv

    from srwm.labeling.sim.env import flat_state, load_init_states, reset_to, task_ref

    ref = task_ref("libero_spatial", 4)
    kw = dict(bddl_file_name=ref.bddl_path, has_renderer=False, has_offscreen_renderer=False,
              use_camera_obs=False, ignore_done=True)
    init = load_init_states(ref)[11]
    soft, hard = ControlEnv(hard_reset=False, **kw), ControlEnv(hard_reset=True, **kw)
    try:
        scenes = []
        for _ in range(3):
            reset_to(hard, init, settle=2, reset=True)
            scenes.append((hard.env.sim.model.body_pos.copy(), flat_state(hard)))
            assert len(hard.env.object_property_initializers) == 1
        reset_to(soft, init, settle=2, reset=True)
        for body_pos, state in scenes:
            np.testing.assert_array_equal(body_pos, soft.env.sim.model.body_pos)
            np.testing.assert_array_equal(state, flat_state(soft))
    finally:
        soft.close()
        hard.close()
