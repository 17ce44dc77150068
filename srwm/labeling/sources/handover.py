"""Policy rollouts handed over to the scripted expert (paper appendix, "Data Pools and Dynamic Resampling":
rollout deviations "after model errors" and repair windows with a corrective suffix).

`run_handover` lets a trained policy drive the env from where it stands (an injected `policy` callable:
the closed-loop rollout code lives in `srwm.eval`, a layer above this one) until the hand-over: after
`handover_step` control steps, or as soon as a `HandoverTrigger` sees a violation in the labeler's signals,
or when the policy solves the task. A freshly constructed expert then re-plans from the reached state
(`Expert` re-reads which leaves hold, what is in the hand and the fixtures) and finishes the task. Windows,
cut the way `deviation.run_deviation` cuts them:

    deviation  frames [0, handover)                         the policy's own steps
    repair     frames [handover - repair_prefix, end)       the policy's last steps (context), the hand-over
                                                            (`suffix_start`) and the expert's continuation

Every executed action is stored as float32 and executed as stored, and the controller state and MuJoCo's
warm start are kept beside every state, so the episode replays exactly like the expert's.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from srwm.labeling.handover import HandoverTrigger, object_roles
from srwm.labeling.sim.env import unwrap_env
from srwm.labeling.sim.scene import ReplayCapture, as_stored
from srwm.labeling.sources.deviation import Window
from srwm.labeling.sources.expert import Expert, ExpertConfig
from srwm.labeling.sources.expert.errors import LeafFailed
from srwm.labeling.taskspec import TaskSpec


@dataclass
class HandoverEpisode:
    source_episode: str
    actions: np.ndarray  # (T, 7)
    states: np.ndarray  # (T + 1, S)
    ctrl: np.ndarray  # (T + 1, CTRL_DIM)
    warmstart: np.ndarray  # (T + 1, nv)
    handover: int  # control steps the policy drove (= the repair window's suffix_start)
    reason: str  # "step" | a HANDOVER_TRIGGERS violation | "policy_success" | "policy_stopped"
    policy_success: bool  # the policy solved the task before the hand-over
    success: bool  # the task is solved at the end (by the policy or the expert)
    failure: str | None  # why the expert did not finish (None when it did)
    policy_info: dict = field(default_factory=dict)
    onset: int | None = None  # a violation hand-over: the step its condition began (`HandoverTrigger.onset`)
    windows: list[Window] = field(default_factory=list)
    log: list[str] = field(default_factory=list)


class Recorder(ReplayCapture):
    """Env proxy that executes each action as stored (float32), keeps it with the state, controller state
    and warm start before it, and feeds the labeler's signals after it to the hand-over trigger."""

    def __init__(self, env, reader=None, trigger: HandoverTrigger | None = None):
        super().__init__(env)
        self._reader, self.trigger = reader, trigger
        self.actions: list[np.ndarray] = []
        self.states: list[np.ndarray] = []

    def snapshot(self) -> None:
        self.states.append(unwrap_env(self._env).sim.get_state().flatten().copy())
        self.capture()

    def step(self, action):
        self.snapshot()
        a = as_stored(action)
        out = self._env.step(a)
        self.actions.append(a)
        if self.trigger is not None and self.trigger.reason is None:
            self.trigger.update(self._reader.read())
        return out


def movable_leaves(spec: TaskSpec, env) -> np.ndarray:
    """(L,) the relation leaves whose target is an object a hand carries."""
    bodies = unwrap_env(env).obj_body_id
    return np.array([lf.kind == "relation" and lf.target in bodies for lf in spec.goal_leaves], bool)


def leaf_prerequisites(spec: TaskSpec) -> np.ndarray:
    """(L, L) bool: `[i, j]`, goal leaf i waits for leaf j (the expert planner's `dependencies`: a container
    opened before something goes in, an object in before its container is shut, a stack bottom up); none
    where the planner has no skill for a leaf."""
    from srwm.labeling.sources.expert.planner import dependencies, steps_of

    out = np.zeros((spec.n_leaves, spec.n_leaves), bool)
    try:
        steps = steps_of(spec)  # one step per goal leaf, in leaf order
    except LeafFailed:
        return out
    for i, js in dependencies(spec, steps).items():
        out[i, sorted(js)] = True
    return out


def make_trigger(spec: TaskSpec, env, reader, triggers: tuple[str, ...], stall_steps: int = 40,
                 backward_steps: int = 10, wrong_steps: int = 5) -> HandoverTrigger:
    """The `HandoverTrigger` of `triggers` on this task and scene (`reader`: the `SignalReader` it reads)."""
    target, goal = object_roles(spec, reader.objects)
    return HandoverTrigger(tuple(triggers), movable_leaves(spec, env), stall_steps=stall_steps,
                           backward_steps=backward_steps, wrong_steps=wrong_steps, spec=spec, object_target=target,
                           object_goal=goal, before=leaf_prerequisites(spec))


def run_handover(env, spec: TaskSpec, policy: Callable, *, handover_step: int = 0, triggers: tuple[str, ...] = (),
                 stall_steps: int = 40, backward_steps: int = 10, wrong_steps: int = 5, max_steps: int = 600,
                 config: ExpertConfig | None = None, repair_prefix: int = 10, source_episode: str = "ep0",
                 reader=None) -> HandoverEpisode:
    """Policy from the env's current state until the hand-over, then the expert (module docstring).

    `policy(env, max_steps, stop) -> dict` drives `env` (steps it through `env.step`) for at most
    `max_steps` control steps, checking `stop()` after each, and returns what it reports about itself
    (`success` at least). `reader`: the labeler's `SignalReader` on `env` (made here when None).
    `stall_steps`, `backward_steps`, `wrong_steps`: the `HandoverTrigger`'s (`labeling.handover`)."""
    from srwm.labeling.sim.signals import SignalReader

    if reader is None and triggers:
        reader = SignalReader(env, spec)
    trigger = make_trigger(spec, env, reader, triggers, stall_steps, backward_steps, wrong_steps) \
        if triggers else None
    rec = Recorder(env, reader, trigger)
    limit = handover_step if handover_step > 0 else max_steps - 1
    limit = min(limit, max_steps - 1)
    stop = lambda: (trigger is not None and trigger.reason is not None) or len(rec.actions) >= limit  # noqa: E731
    info = dict(policy(rec, limit, stop) or {})
    H = len(rec.actions)
    inner = unwrap_env(env)
    policy_success = bool(inner._check_success())
    onset = None
    if trigger is not None and trigger.reason is not None:
        reason, onset = trigger.reason, trigger.onset
    elif policy_success:
        reason = "policy_success"
    elif H >= limit:
        reason = "step"
    else:
        reason = "policy_stopped"
    log = [f"policy drove {H} steps; hand-over: {reason}"]

    # the expert, constructed on the reached state; its slew limit starts from the policy's last action
    rec.trigger = None
    failure = None
    ex = Expert(env, spec, config)
    if rec.actions:
        ex.prev = np.clip(rec.actions[-1].copy(), -1, 1)
    try:
        while len(rec.actions) < max_steps:
            a = ex.act()
            if ex.done:
                break
            rec.step(a)
        else:
            if not ex.success():
                failure = f"step limit: {max_steps} steps without success (at {ex.current and ex.current.describe()})"
    except LeafFailed as e:
        failure = f"LeafFailed: {e}"
    rec.snapshot()
    success = bool(inner._check_success())
    if not success and failure is None:
        failure = ex.failure or "expert stopped without success"
    log += ["-- expert from the reached state --"] + ex.log
    T = len(rec.actions)
    windows = [Window("deviation", source_episode, 0, H, violation_frame=H),
               Window("repair", source_episode, max(0, H - repair_prefix), T, violation_frame=H, suffix_start=H)]
    return HandoverEpisode(source_episode, np.array(rec.actions).reshape(-1, 7), np.array(rec.states),
                           np.array(rec.ctrl), np.array(rec.warm), H, reason, policy_success, success,
                           None if success else failure, info, onset, windows, log)


__all__ = ["HandoverEpisode", "Recorder", "leaf_prerequisites", "make_trigger", "movable_leaves", "run_handover"]
