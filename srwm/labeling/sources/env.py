"""The demonstration sources' view of `labeling.sim.env`: physics-only envs by default,
a reset before every init state, tasks addressed as (suite, index)."""

from __future__ import annotations

import numpy as np

from srwm.labeling.sim.env import NOOP_ACTION as NOOP  # noqa: F401  (re-exported)
from srwm.labeling.sim.env import SETTLE_STEPS, TaskRef, load_init_states, task_ref
from srwm.labeling.sim.env import make_env as _make_env
from srwm.labeling.sim.env import reset_to as _reset_to


def task_bddl(suite: str, task_id: int) -> tuple[str, TaskRef]:
    """(bddl path, TaskRef with .language) of task `task_id` of `suite`."""
    ref = task_ref(suite, task_id)
    return ref.bddl_path, ref


def task_init_states(suite: str, task_id: int) -> np.ndarray:
    return load_init_states(task_ref(suite, task_id))


def make_env(bddl_path: str, *, cameras: bool = False, camera_size: int = 64, horizon: int = 2000):
    """Without cameras no renderer is created."""
    return _make_env(bddl_path, camera_size=camera_size, render=cameras, horizon=horizon)


def reset_to(env, init_state: np.ndarray | None = None, settle: int = SETTLE_STEPS):
    """Reset, optionally load an init state, and run `settle` no-op steps. Returns obs."""
    return _reset_to(env, init_state, settle, reset=True)
