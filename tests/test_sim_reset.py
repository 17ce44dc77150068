"""A sampled placement depends on its seed alone, also in a soft-reset env (the dataset builder's).

LIBERO places an object that starts on / in a fixture's region at the fixture's sampled pose plus the
region site's position read from the simulator, which is right only while the fixture sits where a freshly
loaded model has it. A soft reset (hard_reset=False) keeps the previous placement's fixture pose, so the
offset doubled: in libero_spatial task 7 the bowl "on the stove" started off the table and the
libero_spatial_train build dropped every placement of the task.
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
