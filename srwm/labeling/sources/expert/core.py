"""The `Expert`: a closed-loop scripted expert on a live LIBERO env, and the helpers that
roll it (`run_expert`, `solve_task`).

It is a `Scene` (queries), a `Control` (moves, the action filter) and a `Fixtures` reader;
its plan comes from `planner.plan_order`, and each step runs the skill of its kind
(`skills/`). Every skill re-reads the scene each step, so an expert constructed on any state
-- e.g. after an injected deviation -- re-plans from there: satisfied leaves are skipped and
a held object is carried on.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from srwm.labeling.sources import geometry as geo
from srwm.labeling.sources.expert.config import CLOSE, OPEN, ExpertConfig
from srwm.labeling.sources.expert.control import Control
from srwm.labeling.sources.expert.errors import LeafFailed
from srwm.labeling.sources.expert.fixtures import Fixtures
from srwm.labeling.sources.expert.planner import Step, plan_order
from srwm.labeling.sources.expert.scene import Scene
from srwm.labeling.sources.expert.skills import fixture, pick_place
from srwm.labeling.taskspec import TaskSpec

SKILLS = {
    "pick_place": pick_place.pick_place,
    "open": fixture.open_,
    "close": fixture.actuate,
    "turnon": fixture.actuate,
    "turnoff": fixture.actuate,
}


class Expert(Scene, Control, Fixtures):
    """Closed-loop scripted expert on a live LIBERO env (ControlEnv / OffScreenRenderEnv).

    `act()` returns the next action; `done` turns true `post_success_steps` after the
    task succeeds (or when the plan is exhausted / failed).
    """

    def __init__(self, env, spec: TaskSpec, config: ExpertConfig | None = None):
        self.env = env
        self.inner = env.env if hasattr(env, "env") else env
        self.sim = self.inner.sim
        self.spec = spec
        self.cfg = config or ExpertConfig()
        self.robot = self.inner.robots[0]
        self.log: list[str] = []
        self.steps = self.resolve_implicit(plan_order(spec))
        self.prev = np.zeros(7)
        self.prev[6] = OPEN if self.gripper_opening() > 0.03 else CLOSE
        self.clouds: dict = {}
        self.init_frames()
        self.current: Step | None = None
        self.failed = False
        self._after_success = 0
        self._gen = self._run()
        self.done = False

    def closed_above(self, goal: str):
        """See `skills.pick_place.closed_above`."""
        return pick_place.closed_above(self, goal)

    def step_satisfied(self, st: Step) -> bool:
        if st.leaf is not None:
            return self.leaf_true(st.leaf)
        if st.kind == "open":
            jname, fobj = self.articulation(st.target)
            q = geo.joint_qpos(self.sim, jname)
            return self.fixture_is(st.target, "open") and abs(q - self.q_goal(fobj, "open", q)) < self.cfg.open_tol
        return False

    def wait_still(self):
        """Hold still until objects dropped by the init state have come to rest."""
        for _ in range(self.cfg.settle_max_steps):
            if self.scene_speed() < self.cfg.settle_speed:
                return
            yield from self.hold(1, self.prev[6])

    def _run(self):
        yield from self.wait_still()
        for st in self.steps:
            self.current = st
            for attempt in range(self.cfg.max_attempts):
                try:
                    if self.step_satisfied(st):
                        break
                    self.log.append(f"start {st.describe()} (attempt {attempt + 1})")
                    fn = SKILLS.get(st.kind)
                    if fn is None:
                        raise LeafFailed(f"no skill for {st.kind}")
                    yield from fn(self, st)
                except LeafFailed as e:
                    self.log.append(str(e))
        self.current = None

    def act(self) -> np.ndarray:
        """Next action. After success, `post_success_steps` hold actions, then done -- as LIBERO's
        own demonstrations end, possibly with the object still in the hand: some regions only
        count it as placed while held (the caddy compartment's box starts 3 mm above its floor)."""
        if self.success():
            self._after_success += 1
            if self._after_success > self.cfg.post_success_steps:
                self.done = True
            return self.action(self.eef_pos(), None, self.prev[6], self.cfg.v_fine)
        self._after_success = 0
        try:
            return next(self._gen)
        except StopIteration:
            self.done = True
            self.failed = not self.success()
            return self.action(self.eef_pos(), None, self.prev[6], self.cfg.v_fine)

    def resolve_implicit(self, steps: list[Step]) -> list[Step]:
        """Bind each implicit open to the articulated part in front of its container;
        drop it where the container has none."""
        out = []
        for st in steps:
            if st.implicit and st.kind == "open":
                ent = self.articulated_entity(st.target)
                if ent is None:
                    continue
                if ent != st.target:
                    if any(s.kind == "open" and not s.implicit and s.target == ent for s in steps):
                        continue
                    st = Step(st.kind, st.leaf, ent, st.goal, implicit=True)
            out.append(st)
        return out



@dataclass
class Episode:
    actions: np.ndarray
    states: np.ndarray  # (T+1, S) flattened sim state before each action and after the last
    success: bool
    length: int
    log: list[str] = field(default_factory=list)


def run_expert(env, spec: TaskSpec, *, config: ExpertConfig | None = None, max_steps=None,
               record_states=True, on_step=None) -> Episode:
    """Roll the expert from the env's current state until done or max_steps."""
    ex = Expert(env, spec, config)
    max_steps = max_steps or ex.cfg.max_steps
    actions, states = [], []
    inner = ex.inner
    for t in range(max_steps):
        if record_states:
            states.append(inner.sim.get_state().flatten())
        a = ex.act()
        if ex.done:
            if record_states:
                states.pop()
            break
        env.step(a)
        actions.append(a)
        if on_step is not None:
            on_step(t, a)
    if record_states:
        states.append(inner.sim.get_state().flatten())
    return Episode(
        actions=np.array(actions).reshape(-1, 7), states=np.array(states) if record_states else np.zeros((0,)),
        success=ex.success(), length=len(actions), log=ex.log,
    )


def load_spec(bddl_path: str) -> TaskSpec:
    """Parse a BDDL file and resolve its fixture joints (what the expert plans from)."""
    from srwm.labeling.bddl import parse_bddl
    from srwm.labeling.fixtures import resolve_fixture_joints

    return resolve_fixture_joints(parse_bddl(bddl_path))


def solve_task(suite: str, task_id: int, init: int = 0, *, max_steps: int | None = None,
               cameras: bool = False):
    """Build the env for a suite task, load official init state `init`, run the expert.

    Returns (env, spec, bddl_path, Episode); the caller closes the env.
    """
    from srwm.labeling.sources.env import make_env, reset_to, task_bddl, task_init_states

    path, _ = task_bddl(suite, task_id)
    spec = load_spec(path)
    env = make_env(path, cameras=cameras)
    reset_to(env, task_init_states(suite, task_id)[init])
    return env, spec, path, run_expert(env, spec, max_steps=max_steps)
