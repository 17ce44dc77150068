"""Rollout deviations and repair windows (paper appendix, "Data Pools and Dynamic Resampling").

`run_deviation` rolls the scripted expert, injects one deviation at a chosen step,
detects the violation with LIBERO's own predicates plus the finger-pad grasp test,
then lets a freshly constructed expert re-plan from the deviated state (the corrective
suffix). The episode is cut into provenance-tagged windows:

    expert     frames [0, dev_start)                       the valid prefix
    deviation  frames [dev_start, dev_end)                 the injected off-demo actions
    repair     frames [repair_start, end)                  a valid prefix tail, the violation
                                                           frame, and the corrective suffix

Every window records its pool and the source episode id. Frames index `states`
(the state before each action); `states` has one more row than `actions`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from srwm.labeling.sim.env import unwrap_env
from srwm.labeling.sources.expert import OPEN, Expert, ExpertConfig
from srwm.labeling.taskspec import TaskSpec

DEVIATION_KINDS = ("noise", "early_release", "detour", "pause")
POOLS = ("expert", "deviation", "repair")


@dataclass
class Deviation:
    kind: str  # one of DEVIATION_KINDS
    start: int = 40  # expert steps before the deviation (early_release: earliest step)
    duration: int = 20
    scale: float = 0.5  # noise std (action units)
    distractor: str | None = None  # detour target (default: nearest non-goal object)

    def __post_init__(self):
        if self.kind not in DEVIATION_KINDS:
            raise ValueError(f"unknown deviation kind {self.kind!r}; expected one of {DEVIATION_KINDS}")


@dataclass
class Window:
    pool: str  # "expert" | "deviation" | "repair"
    source_episode: str
    start: int  # first frame (inclusive)
    end: int  # last frame (exclusive); actions[start:end] belong to the window
    violation_frame: int | None = None
    suffix_start: int | None = None  # repair: frame where the re-planned expert takes over


@dataclass
class DeviationEpisode:
    source_episode: str
    deviation: Deviation
    actions: np.ndarray  # (T, 7)
    states: np.ndarray  # (T+1, S)
    gripper_state: np.ndarray  # (T+1, 2) robosuite gripper controller state (not in the sim state)
    ctrl: np.ndarray  # (T+1, CTRL_DIM) controller state beside each state (srwm.labeling.sim.scene)
    warmstart: np.ndarray  # (T+1, nv) MuJoCo's solver warm start beside each state
    dev_start: int
    dev_end: int
    violation_frame: int
    violation: str  # "grasp_lost" | "leaf_undone" | "off_demo"
    success: bool
    windows: list[Window] = field(default_factory=list)
    log: list[str] = field(default_factory=list)

    def window(self, pool: str) -> Window:
        return next(w for w in self.windows if w.pool == pool)


def _gripper(env):
    inner = unwrap_env(env)
    return inner.robots[0].gripper


def restore(env, state: np.ndarray, gripper_state: np.ndarray | None = None) -> None:
    """Restore a stored frame: MuJoCo state plus the gripper controller's own state."""
    inner = unwrap_env(env)
    inner.sim.set_state_from_flattened(np.asarray(state, dtype=np.float64))
    inner.sim.forward()
    if gripper_state is not None:
        _gripper(env).current_action = np.array(gripper_state, dtype=np.float64)


def _snapshot(env):
    """(sim state, (controller state, warm start)) before the next action."""
    from srwm.labeling.sim.scene import capture_replay

    inner = unwrap_env(env)
    return inner.sim.get_state().flatten().copy(), capture_replay(env)


def _distractor(ex: Expert, spec: TaskSpec, name: str | None) -> str | None:
    if name is not None:
        return name
    involved = {a for lf in spec.goal_leaves for a in lf.args}
    cands = [o for o in spec.objects if o not in involved and o in ex.inner.obj_body_id]
    if not cands:
        return None
    eef = ex.eef_pos()
    return min(cands, key=lambda o: np.linalg.norm(ex.obj_pos(o)[:2] - eef[:2]))


def run_deviation(env, spec: TaskSpec, dev: Deviation, *, source_episode: str = "ep0",
                  rng: np.random.Generator | None = None, config: ExpertConfig | None = None,
                  max_steps: int = 1200, repair_prefix: int = 10) -> DeviationEpisode:
    """Expert prefix -> injected deviation -> violation detection -> re-planned suffix."""
    rng = rng or np.random.default_rng(0)
    ex = Expert(env, spec, config)
    actions, states, reps, log = [], [], [], []

    def step(a):
        s, r = _snapshot(env)
        states.append(s)
        reps.append(r)
        # executed as stored (float32): a replay of the stored actions is then exact
        a = np.asarray(a, dtype=np.float32).astype(np.float64)
        env.step(a)
        actions.append(a)

    # the objects a relation leaf moves (an open / close / turn-on leaf's target is a fixture region, not
    # something held)
    movable = [lf.target for lf in spec.goal_leaves if lf.kind == "relation" and lf.target in ex.inner.obj_body_id]
    held = movable[0] if movable else None

    def holding_any():
        for name in movable:
            if ex.holding(name):
                return name
        return None

    # ---- valid prefix
    t = 0
    while t < max_steps:
        if dev.kind == "early_release" and movable:  # else: open the gripper at `start` like the others
            h = holding_any()
            if t >= dev.start and h is not None and _carrying(ex, h):
                held = h
                break
        elif t >= dev.start:
            break
        a = ex.act()
        if ex.done:
            break
        step(a)
        t += 1
    dev_start = len(actions)
    truth_before = [ex.leaf_true(lf) for lf in spec.goal_leaves]
    holding_before = held is not None and ex.holding(held)

    # ---- deviation
    violation, violation_frame = None, None
    target = None
    if dev.kind == "detour":
        d = _distractor(ex, spec, dev.distractor)
        if d is not None:
            p = ex.obj_pos(d)
            target = np.array([p[0], p[1], max(ex.shape(d).top + 0.06, ex.eef_pos()[2] - 0.05)])
    for k in range(dev.duration):
        if dev.kind == "noise":
            a = ex._action(ex.eef_pos(), None, ex._prev[6], ex.cfg.v_fine)
            a = a.copy()
            a[:6] = np.clip(a[:6] + rng.normal(0, dev.scale, 6) * np.array([1, 1, 1, 0.3, 0.3, 0.3]), -1, 1)
        elif dev.kind == "early_release":
            a = ex._action(ex.eef_pos(), None, OPEN, ex.cfg.v_fine)
        elif dev.kind == "detour":
            a = ex._action(target if target is not None else ex.eef_pos(), None, ex._prev[6], ex.cfg.v_max)
        else:  # pause
            a = ex._action(ex.eef_pos(), None, ex._prev[6], ex.cfg.v_fine)
        step(a)
        v = _violation(ex, spec, truth_before, held, holding_before)
        if v is not None and violation is None:
            violation, violation_frame = v, len(actions)  # the state after this action
    dev_end = len(actions)
    # let a dropped object come to rest before judging: keep still a few steps
    if violation is None:
        for _ in range(8):
            step(ex._action(ex.eef_pos(), None, ex._prev[6], ex.cfg.v_fine))
            v = _violation(ex, spec, truth_before, held, holding_before)
            if v is not None:
                violation, violation_frame = v, len(actions)
                break
    if violation is None:
        violation, violation_frame = "off_demo", dev_end
    log.append(f"deviation {dev.kind} frames [{dev_start}, {dev_end}), violation {violation} at {violation_frame}")

    # ---- corrective suffix: a fresh expert re-planned from the deviated state
    suffix_start = len(actions)
    rex = Expert(env, spec, config)
    rex._prev = ex._prev.copy()
    while len(actions) < max_steps:
        a = rex.act()
        if rex.done:
            break
        step(a)
    s, r = _snapshot(env)
    states.append(s)
    reps.append(r)
    success = rex.success()
    log += ex.log + ["-- replan --"] + rex.log
    T = len(actions)
    windows = [
        Window("expert", source_episode, 0, dev_start),
        Window("deviation", source_episode, dev_start, dev_end, violation_frame=violation_frame),
        Window("repair", source_episode, max(0, min(violation_frame, dev_start) - repair_prefix)
               if violation != "off_demo" else max(0, dev_start - repair_prefix), T,
               violation_frame=violation_frame, suffix_start=suffix_start),
    ]
    return DeviationEpisode(
        source_episode=source_episode, deviation=dev, actions=np.array(actions).reshape(-1, 7),
        states=np.array(states), gripper_state=np.array([c[:2] for c, _ in reps]),
        ctrl=np.array([c for c, _ in reps]), warmstart=np.array([w for _, w in reps]), dev_start=dev_start, dev_end=dev_end,
        violation_frame=violation_frame, violation=violation, success=success, windows=windows, log=log,
    )


def _carrying(ex: Expert, name: str) -> bool:
    """Held and lifted clear of where it was grasped (the transport phase)."""
    return ex.holding(name) and ex.shape(name).bottom > _support_height(ex, name) + 0.03


def _support_height(ex: Expert, name: str) -> float:
    tbl = [n for n in ex.inner.fixtures_dict if "table" in n]
    if tbl:
        return float(ex.cloud(ex.body_id(tbl[0]))[:, 2].max())
    return 0.0


def _violation(ex: Expert, spec: TaskSpec, truth_before, held, holding_before) -> str | None:
    """A grasp lost while carrying, or a goal leaf that held and no longer does."""
    if holding_before and held is not None and not ex.holding(held):
        return "grasp_lost"
    for lf, was in zip(spec.goal_leaves, truth_before):
        if was and not ex.leaf_true(lf):
            return "leaf_undone"
    return None


def replay_suffix(env, ep: DeviationEpisode) -> bool:
    """Execute the stored corrective suffix open loop from the stored deviated state."""
    inner = unwrap_env(env)
    w = ep.window("repair")
    restore(env, ep.states[w.suffix_start], ep.gripper_state[w.suffix_start])
    for a in ep.actions[w.suffix_start:]:
        env.step(a)
    return bool(inner._check_success())


__all__ = ["Deviation", "Window", "DeviationEpisode", "run_deviation", "replay_suffix", "restore",
           "DEVIATION_KINDS", "POOLS"]
