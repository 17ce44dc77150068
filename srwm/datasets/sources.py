"""Demonstration sources as the dataset builder sees them.

A `Source` is given a live env (already built for the task), the TaskSpec, the
episode's official init state and its `EpisodeJob` (seed, index, demo reference); it
steps or restores the env and yields `SourceEpisode`s: the control actions, the
flattened simulator state before each action and after the last, whether the task
succeeded, the pool, and optionally provenance windows. The builder renders and labels
from the states afterwards, so a source never renders.

    expert     the privileged-state scripted expert, optionally with seeded action noise
    hdf5       stored LIBERO / robomimic demos: the stored states are restored, not the
               actions re-simulated (T stored states -> T - 1 actions between them)
    deviation  expert prefix -> injected deviation -> re-planned repair suffix, one
               rollout cut into windows with pools expert / deviation / repair
    policy_rollout
               a trained policy until the hand-over -> the expert re-planned from the reached
               state, cut into windows with pools deviation / repair; the policy is injected
               (`PolicyRolloutSource.policy`: `srwm.eval.handover.PolicyDriver`, which the
               command line passes down), since the rollout code lives in a layer above this one

Sources here are thin adapters over `srwm.labeling.sources` (scripted expert, HDF5
replay, deviations); the adapters only add the common interface.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterator, Protocol

import numpy as np

from srwm.labeling.sim.env import unwrap_env
from srwm.labeling.sim.scene import ReplayCapture, as_stored
from srwm.labeling.taskspec import TaskSpec
from srwm.vocab import GRIPPER_OPEN as OPEN


class SourceUnavailable(ValueError):
    """A source the build cannot run as called (e.g. policy rollouts without a policy driver)."""


@dataclass
class SourceWindow:
    """A provenance window of a source episode: control steps [start, end)."""

    pool: str
    source_episode: str
    start: int
    end: int
    info: dict = field(default_factory=dict)


@dataclass
class SourceEpisode:
    actions: np.ndarray  # (T, 7) float64, as executed
    states: np.ndarray  # (T + 1, S) float64
    success: bool
    pool: str  # "expert" | "hdf5" | "deviation" (the rollout's; windows carry their own)
    info: dict = field(default_factory=dict)
    windows: list[SourceWindow] | None = None  # None: one window, the whole episode
    # (T + 1, 2) the gripper controller's own state beside each sim state (robosuite's
    # Panda gripper ramps its command 0.01 per step, kept outside MuJoCo's state): what
    # executing from a stored state needs to reproduce it. None: not recorded (HDF5).
    gripper: np.ndarray | None = None
    # the rest of what a replay needs (`srwm.labeling.sim.scene`): the model-side scene of
    # the episode's reset (XML, body poses) and, beside each sim state, the controller
    # state (T + 1, CTRL_DIM) and MuJoCo's warm start (T + 1, nv). None: not recorded.
    scene: dict | None = None
    ctrl: np.ndarray | None = None
    warmstart: np.ndarray | None = None

    @property
    def length(self) -> int:
        return len(self.actions)


class Source(Protocol):
    name: str

    def episodes(self, env, spec: TaskSpec, init_state: np.ndarray, job) -> Iterator[SourceEpisode]: ...


def place(env, init_state, job) -> dict:
    """Start the episode of `job`: a sampled placement under its seed, or an official init
    state after a reset seeded with the episode seed (the reset places the fixtures).
    Returns the scene (model XML, body poses) the episode runs in."""
    from srwm.labeling.sim.env import reset_to, sample_placement
    from srwm.labeling.sim.scene import capture_scene

    if getattr(job, "placement", "official") == "sampled":
        sample_placement(env, job.placement_seed)
    else:
        reset_to(env, init_state, reset=True, seed=job.seed)
    return capture_scene(env)


class _ExecutedActions(ReplayCapture):
    """Env proxy for the expert: adds seeded Gaussian noise to each action it executes and
    keeps what was executed (the expert stays closed loop and corrects the noise), with
    the gripper controller state before each action."""

    def __init__(self, env, noise: float, rng: np.random.Generator):
        super().__init__(env)
        self._noise, self._rng = noise, rng
        self.executed: list[np.ndarray] = []
        self.gripper: list[np.ndarray] = []

    def capture(self) -> np.ndarray:
        c = super().capture()
        self.gripper.append(c[:2].copy())
        return c

    def step(self, action):
        a = np.asarray(action, dtype=np.float64).copy()
        if self._noise > 0:
            a[:6] = np.clip(a[:6] + self._rng.normal(0, self._noise, 6), -1, 1)
        a = as_stored(a)
        self.executed.append(a)
        self.capture()
        return self._env.step(a)


def release_tail(env, n: int) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """Open the gripper in place for n // 2 steps, then lift for the rest.

    The scripted expert stops `post_success_steps` after LIBERO reports success, and a
    placed object counts as placed while still gripped, so a pick-and-place episode ends
    with the gripper closed: the release the labels' release / complete phases describe
    never happens. The tail is what the expert's own place skill does next.
    Returns (actions, states after each action, (controller state, warm start) after each).
    """
    from srwm.labeling.sim.env import flat_state

    from srwm.labeling.sim.scene import capture_replay

    acts, states, reps = [], [], []
    for i in range(n):
        a = np.zeros(7)
        a[6] = OPEN
        if i >= n // 2:
            a[2] = 0.3  # upward, 1.5 cm per step at most (OSC_POSE output_max 0.05 m)
        a = as_stored(a)
        env.step(a)
        acts.append(a)
        states.append(flat_state(env))
        reps.append(capture_replay(env))
    return acts, states, reps


def _with_tail(env, actions, states, ctrl, warm, n: int):
    """(actions, states, ctrl, warm start, whether a tail was added). A tail that undoes the
    success is left off: some LIBERO regions count an object as placed only while it is held
    (the desk caddy's compartment box starts 3 mm above its floor), as the official demos end.
    So a successful episode stays successful with or without its tail."""
    from srwm.labeling.sim.scene import restore_state

    if n <= 0 or not len(actions) or actions[-1, 6] <= 0:
        return actions, states, ctrl, warm, False
    was = _success(env)
    ta, ts, tr = release_tail(env, n)
    if was and not _success(env):
        restore_state(env, states[-1], ctrl[-1], warm[-1])
        return actions, states, ctrl, warm, False
    return (np.r_[actions, np.array(ta)], np.r_[states, np.array(ts)], np.r_[ctrl, np.array([c for c, _ in tr])],
            np.r_[warm, np.array([w for _, w in tr])], True)


def _success(env) -> bool:
    inner = unwrap_env(env)
    return bool(inner._check_success())


@dataclass
class ExpertSource:
    """The privileged-state scripted expert (`srwm.labeling.sources.expert`)."""

    max_steps: int = 600
    action_noise: float = 0.0
    release_tail: int = 20
    name: str = "expert"
    expert: dict = field(default_factory=dict)  # ExpertConfig overrides (the manifest's [expert])

    def episodes(self, env, spec, init_state, job):
        from srwm.labeling.sources.expert import ExpertConfig, run_expert

        scene = place(env, init_state, job)
        proxy = _ExecutedActions(env, self.action_noise, np.random.default_rng(job.seed))
        ep = run_expert(proxy, spec, config=ExpertConfig.from_dict(self.expert), max_steps=self.max_steps)
        actions = np.asarray(proxy.executed, dtype=np.float64).reshape(-1, 7)
        states = np.asarray(ep.states, dtype=np.float64)
        proxy.capture()
        ctrl, warm = np.array(proxy.ctrl), np.array(proxy.warm)
        tail = False
        if ep.success:
            actions, states, ctrl, warm, tail = _with_tail(env, actions, states, ctrl, warm, self.release_tail)
        yield SourceEpisode(actions=actions, states=states, success=bool(ep.success),
                            pool="expert", gripper=ctrl[:, :2].copy(), scene=scene, ctrl=ctrl, warmstart=warm,
                            info={"log": list(ep.log), "release_tail": tail, "expert_success": bool(ep.success)})


@dataclass
class HDF5Source:
    """Stored demos: `job.demo = (path, demo name)`. The stored states are restored one by
    one (the actions are not re-simulated); labels see exactly what was recorded."""

    name: str = "hdf5"

    def episodes(self, env, spec, init_state, job):
        from srwm.labeling.sim.env import set_state
        from srwm.labeling.sources.hdf5 import DemoFormatError, read_demo_file

        path, demo = job.demo
        f = read_demo_file(path, load_obs=False)
        ep = next((e for e in f.episodes if e.name == demo), None)
        if ep is None:
            raise DemoFormatError(path, f"data/{demo}", "missing demo group")
        inner = unwrap_env(env)
        S = inner.sim.get_state().flatten().shape[0]
        if ep.states.shape[1] != S:
            raise DemoFormatError(path, f"data/{demo}/states",
                                  f"{ep.states.shape[1]} columns, the env of {spec.bddl_path} has {S}")
        if ep.length < 2:
            raise DemoFormatError(path, f"data/{demo}", f"{ep.length} frame(s): nothing to replay")
        from srwm.labeling.sim.scene import body_poses_from_xml, capture_scene, set_model_scene

        env.seed(job.seed)
        env.reset()
        # the demo's own scene when it stored its model XML (LIBERO / robomimic demos do),
        # else the seeded reset's: the scene its states are labeled in, stored with them
        xml = ep.attrs.get("model_file")
        xml = xml.decode() if isinstance(xml, bytes) else xml
        scene = body_poses_from_xml(env, str(xml)) if xml else capture_scene(env)
        set_model_scene(env, scene["body_pos"], scene["body_quat"])
        set_state(env, ep.states[-1])
        attrs = {k: v for k, v in ep.attrs.items()  # the model XML lives in the scene file, not the records
                 if isinstance(v, (str, int, float, bool)) and k != "model_file"}
        yield SourceEpisode(actions=ep.actions[:-1].copy(), states=ep.states.copy(), success=_success(env),
                            pool=str(ep.attrs.get("pool", "hdf5")), scene=scene,
                            info={"file": str(path), "demo": demo, "attrs": attrs,
                                  "source_episode": str(ep.attrs.get("source_episode", f"{path}:{demo}"))})


def _windowed(env, ep, release_tail: int):
    """A windowed rollout (``run_deviation``'s or ``run_handover``'s: actions, states, ctrl, warmstart,
    success, windows) -> (actions, states, ctrl, warm, tail, SourceWindows), with the release tail added to a
    success; the tail belongs to the repair suffix, so a repair window runs to the end."""
    actions, states, tail = np.asarray(ep.actions, np.float64), np.asarray(ep.states, np.float64), False
    ctrl, warm = np.asarray(ep.ctrl, np.float64), np.asarray(ep.warmstart, np.float64)
    if ep.success:
        actions, states, ctrl, warm, tail = _with_tail(env, actions, states, ctrl, warm, release_tail)
    T = len(actions)
    windows = [SourceWindow(w.pool, w.source_episode, w.start, T if w.pool == "repair" else w.end,
                            info=dict(violation_frame=w.violation_frame, suffix_start=w.suffix_start))
               for w in ep.windows]
    return actions, states, ctrl, warm, tail, windows


@dataclass
class DeviationSource:
    """`srwm.labeling.sources.deviation.run_deviation` from the official init state; the
    deviation kind cycles through `kinds` by episode index. Windows keep their pools."""

    kinds: tuple[str, ...]
    start: int = 40
    duration: int = 20
    scale: float = 0.5
    repair_prefix: int = 10
    max_steps: int = 1200
    release_tail: int = 20
    name: str = "deviation"
    expert: dict = field(default_factory=dict)  # ExpertConfig overrides (the manifest's [expert])

    def episodes(self, env, spec, init_state, job):
        from srwm.labeling.sources.deviation import Deviation, run_deviation
        from srwm.labeling.sources.expert import ExpertConfig

        scene = place(env, init_state, job)
        kind = self.kinds[getattr(job, "variant", job.index) % len(self.kinds)]
        dev = Deviation(kind, start=self.start, duration=self.duration, scale=self.scale)
        where = f"seed{job.placement_seed}" if job.placement == "sampled" else f"init{job.init_index}"
        src = f"episode{job.index}/{where}/rng{job.seed}/{kind}"
        ep = run_deviation(env, spec, dev, source_episode=src, rng=np.random.default_rng(job.seed),
                           config=ExpertConfig.from_dict(self.expert), max_steps=self.max_steps,
                           repair_prefix=self.repair_prefix)
        actions, states, ctrl, warm, tail, windows = _windowed(env, ep, self.release_tail)
        yield SourceEpisode(actions=actions, states=states, success=bool(ep.success),
                            pool="deviation", windows=windows, gripper=ctrl[:, :2].copy(), scene=scene, ctrl=ctrl,
                            warmstart=warm,
                            info={"deviation": dict(kind=kind, start=dev.start, duration=dev.duration,
                                                    scale=dev.scale),
                                  "violation": ep.violation, "violation_frame": int(ep.violation_frame),
                                  "dev_start": int(ep.dev_start), "dev_end": int(ep.dev_end),
                                  "source_episode": src, "release_tail": tail, "log": list(ep.log)})


@dataclass
class PolicyRolloutSource:
    """`srwm.labeling.sources.handover.run_handover` from the episode's sampled placement: `policy` drives
    until the hand-over, the scripted expert finishes. `policy(env, spec, task, job, max_steps, stop)`
    -> dict (`success`, ...) is injected by the caller of the build (the policy loop is `srwm.eval`'s);
    `task` is the episode's TaskJob (suite, task id, benchmark language: what the policy is told)."""

    policy: object
    task: object = None
    handover_step: int = 0
    handover_on: tuple[str, ...] = ()
    stall_steps: int = 40
    phase_backward_steps: int = 10
    wrong_contact_steps: int = 5
    repair_prefix: int = 10
    max_steps: int = 600
    release_tail: int = 20
    name: str = "policy_rollout"
    expert: dict = field(default_factory=dict)

    def episodes(self, env, spec, init_state, job):
        from srwm.labeling.sources.expert import ExpertConfig
        from srwm.labeling.sources.handover import run_handover

        scene = place(env, init_state, job)
        src = f"episode{job.index}/seed{job.placement_seed}/rng{job.seed}/policy"
        drive = lambda e, n, stop: self.policy(e, spec, self.task, job, n, stop)  # noqa: E731
        ep = run_handover(env, spec, drive, handover_step=self.handover_step, triggers=self.handover_on,
                          stall_steps=self.stall_steps, backward_steps=self.phase_backward_steps,
                          wrong_steps=self.wrong_contact_steps, max_steps=self.max_steps,
                          config=ExpertConfig.from_dict(self.expert), repair_prefix=self.repair_prefix,
                          source_episode=src)
        actions, states, ctrl, warm, tail, windows = _windowed(env, ep, self.release_tail)
        handover = dict(step=int(ep.handover), reason=ep.reason, onset=ep.onset, policy_success=bool(ep.policy_success),
                        recovered=bool(ep.success and not ep.policy_success), failure=ep.failure)
        yield SourceEpisode(actions=actions, states=states, success=bool(ep.success), pool="policy_rollout",
                            windows=windows, gripper=ctrl[:, :2].copy(), scene=scene, ctrl=ctrl, warmstart=warm,
                            info={"handover": handover, "policy": ep.policy_info, "source_episode": src,
                                  "release_tail": tail, "failure": ep.failure, "log": list(ep.log)})


def make_source(manifest, source: str | None = None, policy=None, task=None) -> Source:
    """The adapter of `source` (default the manifest's own source) with the manifest's settings. `policy`:
    the injected policy driver of `policy_rollout` (`srwm.eval.handover.PolicyDriver`); `task`: the TaskJob
    the adapter runs in (what the policy is told)."""
    e = manifest.episodes
    source = source or manifest.source
    if source == "expert":
        return ExpertSource(max_steps=e.max_steps, action_noise=e.action_noise, release_tail=e.release_tail,
                            expert=dict(manifest.expert))
    if source == "hdf5":
        return HDF5Source()
    if source == "deviation":
        d = manifest.deviation
        return DeviationSource(kinds=d.kinds, start=d.start, duration=d.duration, scale=d.scale,
                               repair_prefix=d.repair_prefix, max_steps=e.max_steps, release_tail=e.release_tail,
                               expert=dict(manifest.expert))
    if source == "policy_rollout":
        if policy is None:
            raise SourceUnavailable(f"{manifest.path}: source 'policy_rollout' needs a policy driver: build it with "
                                    "`srwm-label build` (which passes srwm.eval's) or pass policy= to build_dataset")
        p = manifest.policy_rollout
        return PolicyRolloutSource(policy, task, handover_step=p.handover_step, handover_on=p.handover_on,
                                   stall_steps=p.stall_steps, phase_backward_steps=p.phase_backward_steps,
                                   wrong_contact_steps=p.wrong_contact_steps, repair_prefix=p.repair_prefix,
                                   max_steps=e.max_steps,
                                   release_tail=e.release_tail, expert=dict(manifest.expert))
    # load_manifest already rejects unknown sources; this is SOURCES and make_source out of sync
    raise ValueError(f"{manifest.path}: source {manifest.source!r} has no adapter")


__all__ = ["SourceEpisode", "SourceWindow", "Source", "ExpertSource", "HDF5Source", "DeviationSource",
           "PolicyRolloutSource", "SourceUnavailable", "make_source", "place", "release_tail"]
