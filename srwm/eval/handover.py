"""The policy side of a `policy_rollout` build: a trained checkpoint driving the dataset builder's env.

`PolicyDriver` is what `srwm-label build` hands down to the `policy_rollout` source
(`srwm.datasets.sources.PolicyRolloutSource`; the datasets layer may not import this one): called on the
builder's env, already placed on the episode's sampled placement and settled, it runs the closed loop of
``rollout.run_rollout`` -- the evaluator's own observation, decision rule, safety layer and recorded noise
seeds -- from that state (no second reset, no second wait) until the labeler's hand-over (`stop`) or its step
budget, and reports what it did. Picklable (plain settings; the loaded generator is cached per process).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np


@dataclass
class PolicyDriver:
    checkpoint: str  # resolved path: a training run dir (its selection.json) or a pretrained_model dir
    rule: str = "candidate0"
    K: int = 1
    prefix_steps: int = 8
    noise_scale: float = 1.0
    noise_seed: int = 0
    flow_steps: int = 0
    render_size: int = 0  # 0 = the checkpoint's training image size
    cameras: tuple[str, ...] = ("agentview", "robot0_eye_in_hand")
    # the repair rules' acceptance threshold and calls per replan, from a validation calibration made for the
    # checkpoint whose weights hash `calibrated_sha256` names (checked when the model loads)
    eta: float = float("-inf")
    max_calls: int = 0
    calibrated_sha256: str = ""
    calibration: str = ""  # the file they came from (error messages, the build's records)
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_cache"] = {}  # the model is loaded again in a worker, never pickled
        return d

    def generator(self):
        if "gen" not in self._cache:
            import torch

            from srwm.eval.policy import load_generator
            from srwm.eval.runner import _render_size_of

            torch.set_num_threads(int(os.environ.get("SRWM_EVAL_THREADS", "1")))
            gen = load_generator(self.checkpoint)
            if self.calibrated_sha256 and gen.sha256 != self.calibrated_sha256:
                raise ValueError(f"policy_rollout.calibration {self.calibration}: calibrated for checkpoint "
                                 f"{self.calibrated_sha256[:12]}..., the policy is {self.checkpoint} "
                                 f"({gen.sha256[:12]}...)")
            if self.prefix_steps > gen.config.chunk_len:
                raise ValueError(f"policy_rollout.prefix_steps {self.prefix_steps} > the model's H={gen.config.chunk_len}")
            self._cache["gen"] = gen
            self._cache["size"] = self.render_size or _render_size_of(gen)
        return self._cache["gen"]

    def rule_of(self):
        from srwm.eval.rules import REPLAN_RULES, Rule

        if self.rule == "candidate0":
            return Rule("candidate0", 0)
        if self.rule in ("random", *REPLAN_RULES):
            return Rule(self.rule)
        raise ValueError(f"policy rule {self.rule!r}: one of candidate0, random, {', '.join(REPLAN_RULES)}")

    def __call__(self, env, spec, task, job, max_steps: int, stop) -> dict:
        """Drive `env` from its current state for at most `max_steps` control steps (`stop()` after each);
        `task`: the build's TaskJob (suite, task id, benchmark language), `job`: the EpisodeJob."""
        from srwm.eval.observe import Observer
        from srwm.eval.rollout import RolloutSettings, TaskEnv, run_rollout
        from srwm.eval.rules import rule_eta
        from srwm.labeling.sim.env import unwrap_env

        gen = self.generator()
        size = self._cache["size"]
        observer = Observer(env, spec, self.cameras, size)
        S = len(unwrap_env(env).sim.get_state().flatten())
        te = TaskEnv(env, spec, task.suite or "", int(task.task_id or 0), task.language, spec.task_name,
                     np.zeros((0, S)), observer)
        st = RolloutSettings(K=self.K, prefix_steps=self.prefix_steps, step_limit=int(max_steps), wait_steps=0,
                             flow_steps=self.flow_steps, noise_scale=self.noise_scale, noise_seed=self.noise_seed,
                             eta=rule_eta(self.rule, self.eta),
                             max_calls=self.max_calls)
        res = run_rollout(te, gen, self.rule_of(), None, int(job.placement_seed), int(job.seed), st,
                          placement_seed=int(job.placement_seed), reset=False, stop=stop)
        return dict(checkpoint=self.checkpoint, checkpoint_sha256=gen.sha256, variant=gen.variant, rule=self.rule,
                    success=bool(res.success), steps=int(res.steps), replans=len(res.replans),
                    generation_calls=int(res.generation_calls), render_size=int(size),
                    # the chunks it executed: first control step, steps executed, origin (k<i> | resample<i> |
                    # repair<i> | fallback:<kind>, ``rollout.ReplanLog``): where a near_miss negative starts
                    chunks=[dict(step=int(r.step), executed=int(r.executed), origin=r.origin) for r in res.replans],
                    noise_seed=self.noise_seed, noise_scale=self.noise_scale, K=self.K,
                    **(dict(eta=self.eta, max_calls=self.max_calls, calibration=self.calibration)
                       if self.calibration else {}))


#: largest |qpos| difference between the builder's placed env and a record's first state, and along the replay
RECORD_TOL = 1e-6


@dataclass
class RecordDriver:
    """The policy side of a `policy_rollout` build from an `srwm-eval` run's records (`policy_rollout.records`):
    instead of driving a checkpoint live, it executes a recorded rollout's own actions (`logs/<key>.npz`: the
    evaluator's executed control steps, after its safety layer) from the same sampled placement, until the
    hand-over. So a failed closed-loop validation or training-placement rollout becomes deviation, repair and
    near_miss data without running the model again. Only `rule`'s rollouts from sampled placements, in the
    build's own split, are read (``datasets.manifest`` refuses the rest); the replay checks every state against
    the record. The recorded actions pass through the builder's float32 store before they execute
    (``sources.handover.Recorder``); tests/test_policy_rollout_sim.py finds the replay within RECORD_TOL."""

    records: str  # resolved srwm-eval run directory
    rule: str = "candidate0"
    _index: dict = field(default_factory=dict, repr=False, compare=False)

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_index"] = {}
        return d

    def record(self, suite: str, task: int, placement_seed: int):
        """(the rollout record, its log file) of (suite, task, placement) under `rule`: one a placement (the
        manifest checked the records; two checkpoints' rollouts of one placement are refused here too)."""
        from pathlib import Path

        from srwm.eval.runner import LOGS_SUBDIR
        from srwm.records import outcomes as R

        if not self._index:
            root = Path(self.records)
            for f in sorted((root / "rollouts").glob(f"*{R.ROLLOUTS_SUFFIX}")):
                for r in R.read_rollouts(f):
                    if r.rule != self.rule or r.init_kind != "sampled":
                        continue
                    k = (r.suite, r.task_index, r.init_index)
                    if k in self._index:
                        raise ValueError(f"policy_rollout.records {root}: two {self.rule} rollouts of {r.suite} "
                                         f"task {r.task_index} from placement {r.init_index} (one checkpoint a run)")
                    self._index[k] = (r, root / LOGS_SUBDIR / (f.name[:-len(R.ROLLOUTS_SUFFIX)] + ".npz"))
        try:
            return self._index[(suite, int(task), int(placement_seed))]
        except KeyError:
            raise ValueError(f"policy_rollout.records {self.records}: no {self.rule} rollout of {suite} task {task} "
                             f"from sampled placement {placement_seed}") from None

    def __call__(self, env, spec, task, job, max_steps: int, stop) -> dict:
        import json

        from srwm.labeling.sim.env import unwrap_env

        rec, key = self.record(task.suite or "", int(task.task_id or 0), int(job.placement_seed))
        if not key.is_file():
            raise ValueError(f"{key}: the record's rollout log is missing (srwm-eval writes one a rollout)")
        with np.load(key) as z:
            states, actions = z["states"], z["actions"]
            replans = json.loads(str(z["replans"]))
        sim = unwrap_env(env).sim
        nq = sim.model.nq

        def off(t: int) -> float:  # the env's qpos against the record's state t
            return float(np.abs(sim.get_state().flatten()[1:1 + nq] - states[t][1:1 + nq]).max())

        err0 = off(0)
        if err0 > RECORD_TOL:
            raise ValueError(f"{key}: the build's placement {job.placement_seed} differs from the record's first "
                             f"state by {err0:.2e} (> {RECORD_TOL}): not the rollout's start")
        n, err = 0, 0.0
        for a in actions[:max_steps]:
            env.step(a)
            n += 1
            err = max(err, off(n))
            if stop():
                break
        # the chunks the record executed before the hand-over: a near_miss anchor's candidates
        chunks = [dict(step=int(r["step"]), executed=int(min(r["executed"], n - r["step"])), origin=r["origin"])
                  for r in replans if r["step"] < n]
        return dict(records=self.records, record=key.name, checkpoint_sha256=rec.checkpoint_sha256,
                    variant=rec.variant, rule=self.rule, success=bool(rec.success and n == rec.steps), steps=n,
                    replans=len(chunks), recorded_steps=int(rec.steps), recorded_success=bool(rec.success),
                    max_state_error=err, chunks=chunks)


def policy_driver(m) -> PolicyDriver | RecordDriver:
    """The driver of a `policy_rollout` manifest's [policy_rollout] table (checkpoint or records resolved like
    the manifest's other files)."""
    p = m.policy_rollout
    if p.records:
        return RecordDriver(m.resolve(p.records), p.rule)
    cal = {}
    if p.calibration:  # the repair rules' (the manifest refuses it for the others)
        from srwm.eval.protocol import load_calibration

        path = m.resolve(p.calibration)
        g = load_calibration(path).generators[p.calibration_generator]
        cal = dict(eta=g.eta, max_calls=g.max_generation_calls, calibrated_sha256=g.checkpoint_sha256, calibration=path)
    return PolicyDriver(m.resolve(p.checkpoint), p.rule, p.K, p.prefix_steps, p.noise_scale, p.noise_seed,
                        p.flow_steps, p.render_size, tuple(p.cameras), **cal)


__all__ = ["RECORD_TOL", "PolicyDriver", "RecordDriver", "policy_driver"]
