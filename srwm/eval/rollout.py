"""One closed-loop LIBERO rollout: receding-horizon control from an init state.

Per replan (paper appendix, Algorithm "Closed-loop selection and suffix repair"):
observe (both cameras as the dataset stores them, `observation.state`, the task
language; history frames one segment apart) -> encode Z_t -> sample the rule's
candidates from their recorded noise seeds -> predict J-segment rollouts and score
them -> choose (``rules.decide``; resampling / suffix repair within the call budget)
-> the safety layer -> execute the registered prefix of 20 Hz control actions ->
re-observe. Frames are rendered only at the steps a replan reads. The simulator
state after every control step is kept so the rollout can be labeled afterwards
(``labels_after``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from srwm.eval.ensemble import TemporalEnsemble
from srwm.eval.observe import History, Observer, model_inputs
from srwm.eval.rules import Candidate, Rule, decide, first_pass, noise_seed, rule_rng
from srwm.eval.safety import SafetyLayer
from srwm.labeling.sim.env import NOOP_ACTION, flat_state, reset_to


@dataclass(frozen=True)
class RolloutSettings:
    K: int
    prefix_steps: int
    step_limit: int
    wait_steps: int = 10
    flow_steps: int = 0  # 0 = the model's default
    noise_scale: float = 1.0  # the FM sampler's initial noise scale (1 = the paper's)
    noise_seed: int = 0
    eta: float = float("-inf")
    max_calls: int = 0  # per replan; 0 = K (no extra calls)
    fallback: str = "safe_stop"
    delta_dup: float = 0.05
    gripper: str = "continuous"  # or "sign" / "hysteresis" (see SafetyLayer)
    gripper_threshold: float = 0.5
    temporal_ensemble: bool = False  # execute the mean of overlapping chunks' predictions (eval.ensemble)
    ensemble_m: float = 0.0  # its weights exp(-m i), i = 0 the oldest prediction


@dataclass
class TaskEnv:
    """A LIBERO env of one task with the dataset's renderer, reused across its rollouts."""

    env: object
    spec: object
    suite: str
    task: int
    language: str
    task_name: str
    init_states: np.ndarray
    observer: Observer

    @classmethod
    def make(cls, suite: str, task: int, render_size: int, cameras, fast_render: bool = True,
             mask_condition: str = "none", corruption: float = 0.3) -> "TaskEnv":
        from srwm.labeling.bddl import parse_bddl
        from srwm.labeling.fixtures import resolve_fixture_joints
        from srwm.labeling.sim.env import load_init_states, task_ref
        from srwm.labeling.sim.render import make_build_env

        ref = task_ref(suite, task)
        spec = resolve_fixture_joints(parse_bddl(ref.bddl_path))
        env = make_build_env(ref.bddl_path, render_size, list(cameras), fast_render)
        obs = Observer(env, spec, cameras, render_size, mask_condition, corruption=corruption)
        return cls(env, spec, suite, task, ref.language, spec.task_name, load_init_states(ref), obs)

    def close(self) -> None:
        self.env.close()

    def distance_to_official(self, state: np.ndarray) -> float:
        """Smallest L2 distance of a state to any official init state of this task."""
        n = min(len(state), self.init_states.shape[1])
        return float(np.linalg.norm(self.init_states[:, :n] - state[None, :n], axis=1).min())

    def success(self) -> bool:
        return bool(self.env.env._check_success())


@dataclass
class ReplanLog:
    step: int
    origin: str  # executed chunk: k<i> | resample<i> | repair<i> | fallback:<kind>
    calls: int
    accepted: bool
    repaired: bool
    score: float | None
    violation: int | None  # earliest predicted violated segment of the chosen chunk (J = none)
    first_violation: int  # of the first-pass choice (before any repair)
    executed: int  # control steps executed
    model_ms: float
    effective: float | None = None  # distinct candidates after the delta_dup collapse
    render_ms: float = 0.0  # renders during this cycle (the next replan's frames; see run_rollout)
    physics_ms: float = 0.0  # simulating the steps it executed
    heads: dict = field(default_factory=dict)  # chosen chunk: per-boundary probabilities (lists)


@dataclass
class RolloutResult:
    success: bool
    steps: int
    replans: list[ReplanLog]
    states: np.ndarray  # (steps + 1, S) float64 simulator state at control steps 0..steps
    actions: np.ndarray  # (steps, 7) executed
    seeds_first: tuple[int, ...]  # the K candidate noise seeds of replan 0
    start_state: np.ndarray  # (S,) the placement before the wait steps
    safety: SafetyLayer
    render_s: float
    model_s: float
    physics_s: float
    wall_s: float

    @property
    def generation_calls(self) -> int:
        return sum(r.calls for r in self.replans)


def _head_summary(heads: dict, i: int) -> dict:
    """Probabilities of candidate i (B = 1) at every boundary, as lists for the log."""
    import torch

    out = {}
    for k in ("establish", "preserve", "grasp", "contact", "conjunction"):
        out[k] = torch.sigmoid(heads[k][0, i]).tolist()
    out["phase"] = heads["phase"][0, i].argmax(-1).tolist()
    out["phase_valid"] = torch.sigmoid(heads["phase_valid"][0, i]).tolist()
    return out


class ReplanModel:
    """The model calls of one replan, every FM chunk counted."""

    def __init__(self, gen, st: RolloutSettings):
        self.gen, self.st = gen, st
        self.model = gen.model
        self.steps = st.flow_steps or None

    def first(self, inputs, seeds: list[int]):
        import torch

        self.leaf_mask = inputs.leaf_mask
        with torch.no_grad():
            enc = self.model.encode(inputs)
            s = torch.tensor([seeds], dtype=torch.long)
            cands = self.model.generate(enc, len(seeds), self.steps, s, noise_scale=self.st.noise_scale)
            sel, heads, _ = self.model.score(enc, cands, self.leaf_mask)
        return enc, cands, sel, heads

    def regenerate(self, enc, kind: str, anchor_chunk, jstar: int, seed: int):
        import torch

        with torch.no_grad():
            s = torch.tensor([[seed]], dtype=torch.long)
            if kind == "full":
                chunk = self.model.generate(enc, 1, self.steps, s, noise_scale=self.st.noise_scale)
            else:
                chunk = self.model.repair(enc, anchor_chunk[None], torch.tensor([jstar]), 1, self.steps, s,
                                          noise_scale=self.st.noise_scale)
            sel, heads, _ = self.model.score(enc, chunk, self.leaf_mask)
        return chunk[0, 0], sel, heads


@dataclass
class _Replan:
    """What one replan chose: the chunk to execute (through the safety layer) and its log entry."""

    chunk: np.ndarray  # (n, 7) control actions
    n_exec: int  # the registered prefix, cut at the step limit: what the next replan's frames assume
    log: ReplanLog


def _replan(task_env: TaskEnv, gen, rule: Rule, settings: RolloutSettings, replanner: ReplanModel,
            safety: SafetyLayer, rng, inputs, step: int, replan_index: int, init_index: int, env_seed: int,
            ensemble: TemporalEnsemble | None = None) -> _Replan:
    """One decision (``rules.decide``, the rule's candidates and its resampling / repair calls within the
    budget) from this replan's model inputs, and the prefix the safety layer lets through (with
    `ensemble`, the chosen chunk joins the overlapping predictions and their mean is executed)."""
    from srwm.eval.diagnostics import effective_count

    J, max_calls = gen.config.num_segments, settings.max_calls or settings.K

    def seed_of(k: int) -> int:
        return noise_seed(settings.noise_seed, task_env.task, init_index, env_seed, replan_index, k)

    started = time.perf_counter()
    if gen.replay is not None:
        gen.replay.seek(step)
    first_ids = first_pass(rule, settings.K, rng)
    encoding, candidates, selection, heads = replanner.first(inputs, [seed_of(k) for k in first_ids])
    first = [Candidate(("first", i), float(selection.scores[0, i]), int(selection.violation_segment[0, i]), f"k{k}")
             for i, k in enumerate(first_ids)]
    made = {("first", i): (candidates[0, i], heads, i) for i in range(len(first_ids))}  # handle -> chunk, heads, row

    def regenerate(kind, anchor, jstar, i):
        chunk, sel2, heads2 = replanner.regenerate(encoding, kind, made[anchor.handle][0], jstar,
                                                   seed_of(settings.K + i))
        made[(kind, i)] = (chunk, heads2, 0)
        return Candidate((kind, i), float(sel2.scores[0, 0]), int(sel2.violation_segment[0, 0]),
                         ("resample" if kind == "full" else "repair") + str(i))

    decision = decide(rule, first, J, settings.eta, max(max_calls, len(first_ids)), regenerate)
    elapsed = time.perf_counter() - started
    n_exec = min(settings.prefix_steps, settings.step_limit - step)
    best_first = max(first, key=lambda c: c.score) if len(first) > 1 else first[0]
    if decision.chosen is None:
        prior = candidates[0, 0].numpy() if 0 in first_ids else None
        chunk = safety.on_rejected(step, n_exec, prior)
        origin, summary = f"fallback:{safety.fallback if prior is not None else 'safe_stop'}", {}
    else:
        chosen, chosen_heads, row = made[decision.chosen.handle]
        if ensemble is not None:
            ensemble.add(step, chosen.numpy())
        prefix = chosen.numpy()[:n_exec] if ensemble is None else ensemble.actions(step, n_exec)
        chunk = safety.filter(prefix, step)
        origin, summary = decision.chosen.origin, _head_summary(chosen_heads, row)
    norm = (gen.norm_stats or {}).get("action")
    eff = effective_count(candidates[0].numpy(), norm, settings.delta_dup) if len(first_ids) > 1 else None
    log = ReplanLog(step, origin, decision.calls, decision.accepted, decision.repaired,
                    None if decision.chosen is None else decision.chosen.score, decision.first_violation,
                    best_first.violation, 0, elapsed * 1e3, eff, heads=summary)
    return _Replan(chunk, n_exec, log)


def run_rollout(task_env: TaskEnv, gen, rule: Rule, init_state: np.ndarray | None, init_index: int, env_seed: int,
                settings: RolloutSettings, input_hook=None, placement_seed: int | None = None, reset: bool = True,
                stop=None) -> RolloutResult:
    """Run one rollout of `rule` from an official `init_state` (after a reset seeded with `env_seed`),
    or, with init_state None, from LIBERO's sampler under `placement_seed` (fixture poses included,
    as the dataset builder samples them); `input_hook(ModelInputs)` sees every model input.
    `reset=False`: from the env's current state, already placed and settled by the caller (the dataset
    builder's `sample_placement` is the same reset and the same no-op wait), so no reset and no wait steps.
    `stop()`: checked after every executed control step; True ends the rollout there (a policy rollout's
    hand-over to the expert, ``eval.handover``)."""
    t_start = time.perf_counter()
    env, cfg = task_env.env, gen.config
    if settings.prefix_steps > cfg.chunk_len:
        raise ValueError(f"prefix_steps {settings.prefix_steps} > chunk length H={cfg.chunk_len}")
    replanner = ReplanModel(gen, settings)
    safety = SafetyLayer.for_env(env, settings.fallback, settings.gripper, settings.gripper_threshold)
    rng = rule_rng(settings.noise_seed, task_env.task, init_index, env_seed,
                   rule.name if rule.stream is None else f"fixed{rule.stream}")
    history = History(cfg.history, cfg.segment_len)
    ensemble = TemporalEnsemble(settings.ensemble_m) if settings.temporal_ensemble else None
    observer = task_env.observer
    observer.render_seconds = 0.0
    physics = 0.0

    t0 = time.perf_counter()
    if reset and init_state is None:
        if placement_seed is None:
            raise ValueError("run_rollout needs an init_state or a placement_seed")
        reset_to(env, None, settle=0, reset=True, seed=placement_seed)  # = labeling.sim.env.sample_placement
    elif reset:
        reset_to(env, init_state, settle=0, reset=True, seed=env_seed)
    start_state = flat_state(env)
    physics += time.perf_counter() - t0
    gen.begin_rollout(task_env.suite, task_env.task, task_env.language, placement_seed)
    for w in range(settings.wait_steps if reset else 0):  # the no-op wait (the dataset's episodes start after the same settle)
        tp = time.perf_counter()
        env.step(NOOP_ACTION)
        physics += time.perf_counter() - tp
        history.add_action(w - settings.wait_steps, NOOP_ACTION)
    # history before step 0 repeats the step-0 frame with no-op past actions, as the training
    # windows anchored at a rollout's first frames have it (datasets.windows.anchors)
    history.add_obs(observer.observe(0))

    states, actions, replans = [flat_state(env)], [], []
    seeds_first: tuple[int, ...] = tuple(noise_seed(settings.noise_seed, task_env.task, init_index, env_seed, 0, k)
                                         for k in range(settings.K))
    model_s, step, success, replan_index = 0.0, 0, task_env.success(), 0
    render_mark, physics_mark = 0.0, 0.0
    stopped = False
    while step < settings.step_limit and not success and not stopped:
        window, past = history.window(step)
        if window[-1].stale:
            safety.on_stale(step)
        inputs = model_inputs(window, past, task_env.language, gen.vocabulary, cfg, task_env.spec.n_leaves)
        if input_hook is not None:
            input_hook(inputs)
        chosen = _replan(task_env, gen, rule, settings, replanner, safety, rng, inputs, step, replan_index,
                         init_index, env_seed, ensemble)
        model_s += chosen.log.model_ms / 1e3
        replans.append(chosen.log)
        need = set(history.needed_steps(step + chosen.n_exec))
        for a in chosen.chunk:
            tp = time.perf_counter()
            env.step(a)
            physics += time.perf_counter() - tp
            safety.executed(a)
            history.add_action(step, a)
            actions.append(a)
            step += 1
            states.append(flat_state(env))
            success = task_env.success()
            if success:
                break
            if stop is not None and stop():
                stopped = True
                break
            if step in need:
                history.add_obs(observer.observe(step))
        chosen.log.executed = step - chosen.log.step
        # one control cycle: decide, then execute the prefix, rendering on the way the frames the next
        # replan reads (replan 0 also carries the reset, the wait and its first frames); cycles sum to the episode
        chosen.log.render_ms = (observer.render_seconds - render_mark) * 1e3
        chosen.log.physics_ms = (physics - physics_mark) * 1e3
        render_mark, physics_mark = observer.render_seconds, physics
        replan_index += 1
    return RolloutResult(success, step, replans, np.asarray(states), np.asarray(actions).reshape(-1, 7),
                         seeds_first, start_state, safety, observer.render_seconds, model_s, physics,
                         time.perf_counter() - t_start)


__all__ = ["RolloutSettings", "TaskEnv", "ReplanLog", "RolloutResult", "run_rollout"]
