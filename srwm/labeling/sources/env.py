"""Building and resetting LIBERO environments for the demonstration sources.

The only place in `labeling/sources` that constructs a simulator. Cameras are off
unless asked for: the expert and the bench need physics only.
"""

from __future__ import annotations

import os

import numpy as np

SETTLE_STEPS = 10  # LIBERO's own evaluation runs a few no-op steps after set_init_state
NOOP = np.array([0, 0, 0, 0, 0, 0, -1.0])


def task_bddl(suite: str, task_id: int) -> tuple[str, object]:
    """(bddl path, LIBERO task object) of task `task_id` of `suite`."""
    from libero.libero import benchmark, get_libero_path

    s = benchmark.get_benchmark_dict()[suite]()
    task = s.get_task(task_id)
    path = os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file)
    return path, task


def task_init_states(suite: str, task_id: int) -> np.ndarray:
    from libero.libero import benchmark

    return benchmark.get_benchmark_dict()[suite]().get_task_init_states(task_id)


def make_env(bddl_path: str, *, cameras: bool = False, camera_size: int = 64, horizon: int = 2000):
    """A LIBERO ControlEnv (OSC_POSE, 20 Hz). Without cameras no renderer is created."""
    from libero.libero.envs import OffScreenRenderEnv
    from libero.libero.envs.env_wrapper import ControlEnv

    if cameras:
        return OffScreenRenderEnv(
            bddl_file_name=bddl_path, camera_heights=camera_size, camera_widths=camera_size,
            horizon=horizon,
        )
    return ControlEnv(
        bddl_file_name=bddl_path, has_renderer=False, has_offscreen_renderer=False,
        use_camera_obs=False, horizon=horizon, ignore_done=True,
    )


def reset_to(env, init_state: np.ndarray | None = None, settle: int = SETTLE_STEPS):
    """Reset, optionally load an init state, and run `settle` no-op steps. Returns obs."""
    env.reset()
    if init_state is not None:
        env.set_init_state(np.asarray(init_state, dtype=np.float64))
    obs = None
    for _ in range(settle):
        obs, _, _, _ = env.step(NOOP)
    return obs
