"""The `Expert`: a closed-loop scripted expert on a live LIBERO env, and the helpers that
roll it (`run_expert`, `solve_task`).

It is a `Scene` (queries), a `Control` (moves, the action filter) and a `Fixtures` reader;
its plan comes from `planner.plan_order`, and each step runs the skill of its kind
(`skills/`). Every skill re-reads the scene each step, so an expert constructed on any state
-- after an injected deviation, at a policy's hand-over -- re-plans from there: satisfied leaves
(and open fixtures) are skipped, and before the plan the hand is read (`_take_over_hand`): an
object held where its leaf already holds is let go, one whose step may come now is carried on
to its goal first, any other is set down on the table before the plan starts.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from srwm.labeling.sim.env import unwrap_env
from srwm.labeling.sources import geometry as geo
from srwm.labeling.sources.expert.config import CLOSE, OPEN, ExpertConfig
from srwm.labeling.sources.expert.control import Control
from srwm.labeling.sources.expert.errors import LeafFailed, one_failure_type
from srwm.labeling.sources.expert.fixtures import Fixtures
from srwm.labeling.sources.expert.planner import Step, dependencies, plan_order
from srwm.labeling.sources.expert.scene import Scene
from srwm.labeling.sources.expert.skills import fixture, pick_place, set_down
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
        self.inner = unwrap_env(env)
        self.sim = self.inner.sim
        self.spec = spec
        self.cfg = config or ExpertConfig()
        self.robot = self.inner.robots[0]
        self.log: list[str] = []
        self.steps = self.resolve_implicit(plan_order(spec, ordered=self.cfg.order_leaves))
        self.prev = np.zeros(7)
        self.prev[6] = OPEN if self.gripper_opening() > 0.03 else CLOSE
        self.clouds: dict = {}
        self.init_frames()
        self.current: Step | None = None
        self.failed = False
        self.failure: str | None = None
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

    def _achieve(self, st: Step):
        """Run the step's skill until its leaf holds, at most `max_attempts` times; LeafFailed
        (with the last reason) when it still does not."""
        reason = None
        for attempt in range(self.cfg.max_attempts):
            try:
                if self.step_satisfied(st):
                    return
                self.log.append(f"start {st.describe()} (attempt {attempt + 1})")
                fn = SKILLS.get(st.kind)
                if fn is None:
                    raise LeafFailed(f"no skill for {st.kind}")
                yield from fn(self, st)
            except LeafFailed as e:
                reason = str(e)
                self.log.append(reason)
        if self.step_satisfied(st):
            return
        yield from self.wait_still()  # a released object may still be settling into place
        if not self.step_satisfied(st):
            raise LeafFailed(f"{st.describe()} not achieved after {self.cfg.max_attempts} attempts"
                             + (f": {reason}" if reason else ""))

    def _undone(self, done: list[Step]) -> list[Step]:
        """Steps already achieved whose leaf no longer holds (a later skill undid it), each with
        the implicit steps planned right before it that no longer hold either (the drawer a
        bowl went into, shut again)."""
        out = []
        for st in done:
            if st.leaf is None or self.step_satisfied(st):
                continue
            k = self.steps.index(st)
            pre = []
            while k > 0 and self.steps[k - 1].implicit:
                k -= 1
                if not self.step_satisfied(self.steps[k]):
                    pre.insert(0, self.steps[k])
            out += [p for p in pre if p not in out] + [st]
        return out

    def _take_over_hand(self, queue: list[Step]):
        """An expert that starts with an object in the hand (someone else reached this state): let it go
        in place when its leaf already holds; carry it on first when its step has nothing left to wait
        for (`dependencies`, and the implicit opens planned right before it); else set it down on the
        table. Returns the queue, the carried-on step first."""
        name = set_down.held_object(self)
        if name is None:
            return queue
        mine = [st for st in queue if st.kind == "pick_place" and st.target == name]
        pending = [st for st in mine if not self.step_satisfied(st)]
        with one_failure_type(f"taking over with {name} in the hand"):
            if mine and not pending:
                self.log.append(f"holding {name} where its leaf holds: released in place")
                yield from set_down.release_in_place(self)
                return queue
            if pending:
                st = pending[0]
                k = self.steps.index(st)
                pre = [self.steps[j] for j in dependencies(self.spec, self.steps)[k]]
                while k > 0 and self.steps[k - 1].implicit:
                    k -= 1
                    pre.append(self.steps[k])
                if all(self.step_satisfied(p) for p in pre):
                    self.log.append(f"holding {name}: carried on to {st.describe()} first")
                    return [st] + [q for q in queue if q is not st]
            yield from set_down.set_down(self, name)
        return queue

    def _run(self):
        """The plan, step by step; after each step the earlier leaves are re-checked and one a
        later step undid is redone (at most `max_redos` times each)."""
        yield from self.wait_still()
        queue, done, redos = list(self.steps), [], {}
        queue = yield from self._take_over_hand(queue)

        def redo(undone: list[Step], by: str) -> list[Step]:
            for u in undone:
                if u in done:
                    done.remove(u)
                if u.leaf is None:  # an implicit step goes with its leaf's redo
                    continue
                redos[id(u)] = redos.get(id(u), 0) + 1
                if redos[id(u)] > self.cfg.max_redos:
                    raise LeafFailed(f"{u.describe()} undone again after {self.cfg.max_redos} redos (last by {by})")
                self.log.append(f"redo {u.describe()}: undone by {by}")
            return undone

        while True:
            while queue:
                st = queue.pop(0)
                self.current = st
                with one_failure_type(st.describe()):
                    yield from self._achieve(st)
                done.append(st)
                if st.implicit:  # a precondition of the next step may undo an earlier leaf on purpose
                    continue
                undone = redo(self._undone([d for d in done if d is not st]), st.describe())
                queue = undone + [q for q in queue if q not in undone]
            self.current = None
            if self.success():
                return
            yield from self.wait_still()
            if self.success():
                return
            queue = redo(self._undone(done), "settling")
            if not queue:
                false = [lf for lf in self.spec.goal_leaves if not self.leaf_true(lf)]
                raise LeafFailed("plan done but the goal is not reached"
                                 + (f"; false: {', '.join(f'{lf.predicate}({lf.target})' for lf in false)}" if false else ""))

    def act(self) -> np.ndarray:
        """Next action. After success, `post_success_steps` hold actions, then done -- as LIBERO's
        own demonstrations end, possibly with the object still in the hand: some regions only
        count it as placed while held (the caddy compartment's box starts 3 mm above its floor).
        A failed plan raises LeafFailed (its message is the reason; `failure` keeps it)."""
        if self.success():
            self._after_success += 1
            if self._after_success > self.cfg.post_success_steps:
                self.done = True
            return self.action(self.eef_pos(), None, self.prev[6], self.cfg.v_fine)
        self._after_success = 0
        try:
            return next(self._gen)
        except StopIteration:  # the plan returns only on success: the goal was reached meanwhile
            self.done = True
            self.failed = not self.success()
            return self.action(self.eef_pos(), None, self.prev[6], self.cfg.v_fine)
        except LeafFailed as e:
            self.done = self.failed = True
            self.failure = str(e)
            self.log.append(f"failed: {e}")
            raise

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
    """Roll the expert from the env's current state until done or max_steps (then the episode
    is returned unsuccessful, its log saying so). A skill failure or a leaf the expert has no
    skill for raises LeafFailed, its message the reason and `.episode` the partial Episode."""
    ex = Expert(env, spec, config)
    max_steps = max_steps or ex.cfg.max_steps
    actions, states = [], []
    inner = ex.inner

    def episode() -> Episode:
        if record_states:
            states.append(inner.sim.get_state().flatten())
        return Episode(
            actions=np.array(actions).reshape(-1, 7), states=np.array(states) if record_states else np.zeros((0,)),
            success=ex.success(), length=len(actions), log=ex.log,
        )

    for t in range(max_steps):
        if record_states:
            states.append(inner.sim.get_state().flatten())
        try:
            a = ex.act()
        except LeafFailed as e:
            if record_states:
                states.pop()
            e.episode = episode()
            raise
        if ex.done:
            if record_states:
                states.pop()
            break
        env.step(a)
        actions.append(a)
        if on_step is not None:
            on_step(t, a)
    else:
        if not ex.success():
            ex.log.append(f"step limit: {max_steps} steps without success (at {ex.current and ex.current.describe()})")
    return episode()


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
