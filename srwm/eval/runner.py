"""A registered run: every (checkpoint, task, init, seed, rule) rollout, in parallel processes, resumable.

Layout of a run directory:
  run_manifest.json / run_manifest.mcap   what was registered (records.RunManifest; MCAP copy with
                                          the run config attached and one message per rollout)
  rollouts/<key>.rollouts.parquet         one RolloutRecord per rollout (records.write_rollouts)
  logs/<key>.npz                          simulator states, actions, replan log (labels_after reads it)
  videos/<key>.mp4                        with --video

A rollout is done when its record file exists (written atomically after its log), so
``--resume`` skips exactly the finished ones and never writes a row twice.
Jobs are grouped per (checkpoint, task): a worker builds the env and loads the model
once per group.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from srwm.atomic import atomic_path
from srwm.records import outcomes as R
from srwm.eval.protocol import RunConfig, load_calibration
from srwm.eval.rules import Rule, expand_rules, rule_eta
from srwm.timebase import TimeBase

RUNS_SUBDIR, LOGS_SUBDIR, VIDEOS_SUBDIR = "rollouts", "logs", "videos"


@dataclass(frozen=True)
class Job:
    checkpoint: str
    task: int
    init: int
    seed: int
    rule: Rule
    init_kind: str = "official"
    split: str = "test"

    @property
    def key(self) -> str:
        r = self.rule.name + ("" if self.rule.stream is None or self.rule.name == "candidate0" else str(self.rule.stream))
        return f"{self.checkpoint}__{self.split}_t{self.task:02d}_i{self.init:03d}_s{self.seed}__{r}"


def hardware() -> str:
    return f"cpu:{platform.processor() or platform.machine()} x{os.cpu_count()}"


def generator_settings(cfg: RunConfig, cal, ck_name: str) -> dict:
    """eta, max calls, best fixed id of one checkpoint (from the calibration; defaults without one)."""
    d = cfg.decision
    if cal is None:
        return dict(eta=float("-inf"), max_calls=d.K, best_fixed_id=None, cal_split=None)
    ck = next(c for c in cfg.checkpoints if c.name == ck_name)
    g = cal.generators[ck.calibration or ck.name]
    return dict(eta=g.eta, max_calls=g.max_generation_calls, best_fixed_id=g.best_fixed_id, cal_split=cal.split)


def plan_jobs(cfg: RunConfig, cal, rules=None) -> tuple[list[Job], dict[str, dict[str, Rule]]]:
    """Every rollout of the run (-> jobs, derived best-fixed rules per checkpoint); `rules`: only the
    rollouts these registered rule names need (a stage of the run, ``parallel.evaluate``)."""
    names = [r for r in cfg.decision.rules if rules is None or r in rules]
    jobs, derived = [], {}
    for ck in cfg.checkpoints:
        s = generator_settings(cfg, cal, ck.name)
        expanded, der = expand_rules(names, cfg.decision.K, s["best_fixed_id"])
        derived[ck.name] = der
        for task in cfg.tasks:
            for init, kind, split in cfg.units():
                for seed in cfg.seeds:
                    jobs += [Job(ck.name, task, init, seed, r, init_kind=kind, split=split) for r in expanded]
    return jobs, derived


def rollout_record(cfg: RunConfig, job: Job, gen, te, res, st, s: dict, mask: str) -> R.RolloutRecord:
    J = gen.config.num_segments
    flagged = next((rp for rp in res.replans if rp.first_violation < J), None)
    lat = [rp.model_ms for rp in res.replans[1:]] or [rp.model_ms for rp in res.replans]
    eff = [rp.effective for rp in res.replans if rp.effective is not None]
    rule = job.rule
    uses_eta = rule.name in ("full_resampling", "suffix_repair")
    return R.RolloutRecord(
        run_id=cfg.name, checkpoint_sha256=gen.sha256, variant=gen.variant, rule=rule.name, K=st.K,
        suite=cfg.suite, task_index=job.task, task_name=te.task_name, init_index=job.init, env_seed=job.seed,
        success=bool(res.success), steps=int(res.steps), step_limit=st.step_limit,
        generation_calls=int(res.generation_calls),
        call_budget=int(st.max_calls or st.K) if uses_eta else 0,  # records: 0 = no extra calls allowed
        replans=len(res.replans), candidate_id=rule.stream, candidate_noise_seeds=tuple(res.seeds_first),
        init_kind=job.init_kind, split=job.split, wait_steps=st.wait_steps, clips=res.safety.clips,
        fallbacks=res.safety.fallbacks, safe_stops=res.safety.safe_stops,
        repairs=sum(rp.repaired for rp in res.replans), stale_observations=res.safety.stale,
        first_violation_segment=None if flagged is None else int(flagged.first_violation),
        first_violation_step=None if flagged is None else int(flagged.step),
        **R.latency_summary(lat), effective_candidates=float(np.mean(eff)) if eff else None,
        hardware=hardware(), mask_condition=mask, checkpoint_selection_split=gen.selection_split,
        threshold_selection_split=s["cal_split"] if uses_eta else None, fixed_id_selection_split=None,
        wall_time_s=float(res.wall_s))


def _atomic_npz(path: Path, **arrays) -> None:
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez_compressed(tmp, **arrays)


def write_log(path: Path, job: Job, res, te, timings: dict, time_base: TimeBase) -> None:
    replans = [dataclasses.asdict(rp) for rp in res.replans]
    events = [dataclasses.asdict(e) for e in res.safety.events]
    meta = dict(job=job.key, suite=te.suite, task=job.task, init=job.init, seed=job.seed, rule=job.rule.name,
                stream=job.rule.stream, success=res.success, steps=res.steps, timings=timings, time_base=time_base.to_dict(),
                distance_to_official=timings.pop("distance_to_official", None))
    from srwm.labeling.sim.scene import body_poses

    # the fixtures' poses of this rollout's reset live in the model, not in `states`: the
    # labels after the run (labels_after) put them back before reading the states
    body_pos, body_quat = body_poses(te.env)
    _atomic_npz(path, states=res.states, actions=res.actions, replans=np.array(json.dumps(replans)),
                events=np.array(json.dumps(events)), meta=np.array(json.dumps(meta)),
                body_pos=body_pos, body_quat=body_quat)


def run_group(args) -> list[str]:
    """Worker: every job of one (checkpoint, task) group. Returns the keys it finished.

    ``envs``: None in a worker process (the env is made and closed here), or a dict the
    caller owns and closes, so one process can reuse a task's env across groups and runs."""
    cfg, cal, ck_name, task, jobs, out, video, queue, envs = args
    import torch

    torch.set_num_threads(int(os.environ.get("SRWM_EVAL_THREADS", "1")))
    from srwm.eval.rollout import RolloutSettings, TaskEnv, run_rollout

    gen = load_entry(cfg, ck_name)
    _check_generator(cfg, gen)
    p = cfg.protocol
    size = p.render_size or _render_size_of(gen)
    env_key = (cfg.suite, task, size, tuple(p.cameras), p.fast_render, p.mask_condition, p.mask_corruption)
    te = envs.get(env_key) if envs is not None else None
    if te is None:
        te = TaskEnv.make(cfg.suite, task, size, p.cameras, p.fast_render, p.mask_condition, p.mask_corruption)
        if envs is not None:  # a caller-owned cache (single process): the caller closes them
            envs[env_key] = te
    s = generator_settings(cfg, cal, ck_name)
    d = cfg.decision
    done = []
    try:
        for job in jobs:
            st = RolloutSettings(K=d.K, prefix_steps=gen.prefix_steps or d.prefix_steps, step_limit=cfg.step_limit,
                                 wait_steps=p.wait_steps, flow_steps=d.flow_steps, noise_seed=d.noise_seed,
                                 noise_scale=d.noise_scale,
                                 eta=rule_eta(job.rule.name, s["eta"]),
                                 max_calls=s["max_calls"], fallback=d.fallback, delta_dup=d.delta_dup,
                                 gripper=p.gripper, gripper_threshold=p.gripper_threshold,
                                 temporal_ensemble=d.temporal_ensemble, ensemble_m=d.ensemble_m)
            sampled = job.init_kind == "sampled"  # then job.init is the placement seed
            res = run_rollout(te, gen, job.rule, None if sampled else te.init_states[job.init], job.init, job.seed,
                              st, placement_seed=job.init if sampled else None)
            rec = rollout_record(cfg, job, gen, te, res, st, s, p.mask_condition)
            timings = dict(render_s=res.render_s, model_s=res.model_s, physics_s=res.physics_s, wall_s=res.wall_s,
                           renders=te.observer.renders)
            if sampled:
                timings["distance_to_official"] = te.distance_to_official(res.start_state)
            write_log(Path(out) / LOGS_SUBDIR / f"{job.key}.npz", job, res, te, timings, gen.config.time_base)
            if video:
                from srwm.eval.video import write_video

                write_video(Path(out) / VIDEOS_SUBDIR / f"{job.key}.mp4", te, res.states)
            R.write_rollouts(Path(out) / RUNS_SUBDIR / f"{job.key}{R.ROLLOUTS_SUFFIX}", [rec])
            done.append(job.key)
            if queue is not None:
                queue.put((job.key, bool(res.success)))
    finally:
        if envs is None:
            te.close()
    return done


def _render_size_of(gen) -> int:
    info = gen.info or {}
    for k in ("image_size", "dataset_image_size"):
        if info.get(k):
            return int(info[k])
    return int(gen.config.backbone.image_size)


def load_entry(cfg: RunConfig, ck_name: str):
    """The Generator of the run's checkpoint entry `ck_name` (``eval.policy.load_generator``)."""
    from srwm.eval.policy import load_generator

    ck = next(c for c in cfg.checkpoints if c.name == ck_name)
    return load_generator(cfg.resolve(ck.path), cameras=tuple(cfg.protocol.cameras), fps=ck.fps)


def _check_generator(cfg: RunConfig, gen) -> None:
    H, J = gen.config.chunk_len, gen.config.num_segments
    if gen.prefix_steps is None and cfg.decision.prefix_steps > H:  # else the generator's own cadence
        raise ValueError(f"{cfg.path}: decision.prefix_steps {cfg.decision.prefix_steps} > the model's H={H}")
    if H % J:
        raise ValueError(f"model H={H} not divisible by J={J}")


def derived_records(out: Path, derived: dict[str, dict[str, Rule]], cal, cfg: RunConfig) -> int:
    """best_fixed rows: the fixed stream chosen on validation, copied from its rollout's row."""
    n = 0
    for ck, der in derived.items():
        if "best_fixed" not in der:
            continue
        rule = der["best_fixed"]
        for task in cfg.tasks:
            for init, kind, split in cfg.units():
                for seed in cfg.seeds:
                    src = Job(ck, task, init, seed, rule, init_kind=kind, split=split)
                    f = out / RUNS_SUBDIR / f"{src.key}{R.ROLLOUTS_SUFFIX}"
                    if not f.exists():
                        continue
                    (row,) = R.read_rollouts(f)
                    row = dataclasses.replace(row, rule=R.BEST_FIXED, candidate_id=rule.stream,
                                              fixed_id_selection_split=cal.split if cal else None)
                    dst = Job(ck, task, init, seed, Rule("best_fixed"), init_kind=kind, split=split)
                    R.write_rollouts(out / RUNS_SUBDIR / f"{dst.key}{R.ROLLOUTS_SUFFIX}", [row])
                    n += 1
    return n


def run_manifest(cfg: RunConfig, cal, gens: dict[str, str], variants: dict[str, str]) -> R.RunManifest:
    from srwm.datasets.provenance import git_commit, package_versions
    from srwm.eval.rules import noise_seed

    starts = [u[0] for u in cfg.units()]
    seeds = tuple(noise_seed(cfg.decision.noise_seed, cfg.tasks[0], starts[0], cfg.seeds[0], 0, k)
                  for k in range(cfg.decision.K))
    budget = None
    if cal is not None:
        budget = max(g.max_generation_calls for g in cal.generators.values())
    return R.RunManifest(
        run_id=cfg.name, kind="eval", run_config_path=cfg.path, run_config_sha256=cfg.hash(),
        run_config=cfg.to_dict(), checkpoints={variants[k]: v for k, v in gens.items()}, suite=cfg.suite,
        tasks=tuple(cfg.tasks), init_indices={str(t): starts for t in cfg.tasks},
        env_seeds=tuple(cfg.seeds), candidate_noise_seeds=seeds, rules=tuple(cfg.decision.rules),
        K=(cfg.decision.K,), call_budget=budget, step_limit=cfg.step_limit,
        mask_conditions=(cfg.protocol.mask_condition,), package_versions=package_versions(),
        git_commit=git_commit(), hardware=hardware(), created_utc=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))


__all__ = ["Job", "plan_jobs", "run_group", "load_entry", "rollout_record", "derived_records", "run_manifest",
           "hardware", "RUNS_SUBDIR", "LOGS_SUBDIR", "VIDEOS_SUBDIR", "load_calibration"]
