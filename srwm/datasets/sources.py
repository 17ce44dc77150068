"""Demonstration sources as the dataset builder sees them.

A `Source` is given a live env (already built for the task), the TaskSpec, one init
state and a seed; it steps the env and yields `SourceEpisode`s: the executed control
actions, the flattened simulator state before each action and after the last, whether
the task succeeded, and the pool the episode belongs to. The builder renders and labels
from the states afterwards, so a source never renders.

Sources here are thin adapters over `srwm.labeling.sources` (issue 3's scripted expert,
HDF5 replay, deviations); the adapters only add the common interface.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterator, Protocol

import numpy as np

from srwm.labeling.taskspec import TaskSpec


@dataclass
class SourceEpisode:
    actions: np.ndarray  # (T, 7) float64, as executed
    states: np.ndarray  # (T + 1, S) float64
    success: bool
    pool: str  # "expert" | "hdf5" | "deviation" | "repair"
    info: dict = field(default_factory=dict)

    @property
    def length(self) -> int:
        return len(self.actions)


class Source(Protocol):
    name: str

    def episodes(self, env, spec: TaskSpec, init_state: np.ndarray, seed: int) -> Iterator[SourceEpisode]: ...


class _ExecutedActions:
    """Env proxy for the expert: adds seeded Gaussian noise to each action it executes and
    keeps what was executed (the expert stays closed loop and corrects the noise)."""

    def __init__(self, env, noise: float, rng: np.random.Generator):
        self._env, self._noise, self._rng = env, noise, rng
        self.executed: list[np.ndarray] = []

    def __getattr__(self, name):
        return getattr(self._env, name)

    def step(self, action):
        a = np.asarray(action, dtype=np.float64).copy()
        if self._noise > 0:
            a[:6] = np.clip(a[:6] + self._rng.normal(0, self._noise, 6), -1, 1)
        self.executed.append(a)
        return self._env.step(a)


@dataclass
class ExpertSource:
    """The privileged-state scripted expert (`srwm.labeling.sources.expert`)."""

    max_steps: int = 600
    action_noise: float = 0.0
    name: str = "expert"

    def episodes(self, env, spec, init_state, seed):
        from srwm.labeling.sim.env import reset_to
        from srwm.labeling.sources.expert import run_expert

        env.reset()
        reset_to(env, init_state)
        proxy = _ExecutedActions(env, self.action_noise, np.random.default_rng(seed))
        ep = run_expert(proxy, spec, max_steps=self.max_steps)
        actions = np.asarray(proxy.executed, dtype=np.float64).reshape(-1, 7)
        yield SourceEpisode(actions=actions, states=np.asarray(ep.states, dtype=np.float64),
                            success=bool(ep.success), pool="expert", info={"log": list(ep.log)})


def make_source(manifest) -> Source:
    if manifest.source == "expert":
        return ExpertSource(max_steps=manifest.episodes.max_steps, action_noise=manifest.episodes.action_noise)
    # hdf5 replay and deviation / repair windows come from issue 3's sources; until those
    # modules exist the builder says so rather than substituting anything
    raise NotImplementedError(
        f"{manifest.path}: source {manifest.source!r} is not available yet "
        "(needs srwm.labeling.sources.hdf5 / deviation from issue 3)")


__all__ = ["SourceEpisode", "Source", "ExpertSource", "make_source"]
