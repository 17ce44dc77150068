"""Label an episode from a live env (frame by frame) or from stored simulator states."""

from __future__ import annotations

import numpy as np

from srwm.labeling.events import EpisodeLabels, EpisodeSignals, EventConfig, label_episode
from srwm.labeling.sim.env import flat_state, set_state
from srwm.labeling.sim.signals import FrameSignals, SignalReader
from srwm.labeling.taskspec import TaskSpec


class EpisodeRecorder:
    """Collects per-frame signals and flattened states while a source steps the env."""

    def __init__(self, env, spec: TaskSpec):
        self.env, self.spec = env, spec
        self.reader = SignalReader(env, spec)
        self.frames: list[FrameSignals] = []
        self.states: list[np.ndarray] = []

    def record(self) -> FrameSignals:
        fr = self.reader.read()
        self.frames.append(fr)
        self.states.append(flat_state(self.env))
        return fr

    def signals(self) -> EpisodeSignals:
        return EpisodeSignals.stack(self.frames)

    def labels(self, cfg: EventConfig | None = None) -> EpisodeLabels:
        return label_episode(self.spec, self.signals(), cfg)


def label_states(env, spec: TaskSpec, states: np.ndarray, cfg: EventConfig | None = None,
                 reader: SignalReader | None = None) -> tuple[EpisodeSignals, EpisodeLabels]:
    """Labels of stored states (T, state_dim): set state, forward, read signals, events."""
    reader = reader or SignalReader(env, spec)
    frames = []
    for s in states:
        set_state(env, s)
        frames.append(reader.read())
    sig = EpisodeSignals.stack(frames)
    return sig, label_episode(spec, sig, cfg)
