"""An evaluation sweep as datatrove stages (``srwm.executors``): rollouts in shards, then one finishing step.

A **shard** is (checkpoint, task, init slice, rule set): the rollouts of one generator on one task from a
contiguous slice of its starts (official inits or sampled placement seeds), under every rule of the run
config, so that paired cells (the rules on one init) finish together. ``--tasks N`` ranks each take a
contiguous block of shards; a rank runs its shards one after another, and each shard makes its own env and
loads its own policy in the rank's process (``runner.run_group``): no policy object is shared between
threads or processes (LeRobot's ``max_parallel_tasks`` bug gives 0% success that way). Records are written
per rollout through ``srwm.records.outcomes`` exactly as before, so ``srwm-tables`` reads the union.

Resume: a rank's datatrove completion marker (``RUN_DIR/datatrove/<stage>/completions``) is trusted only
while every record of its block is on disk (``forget_ranks_missing_records``); a rank that runs skips the
rollouts whose record exists. A shard that raises is retried ``retries`` times, then named in
``datatrove/<stage>/failures/`` and in the error, and handed (``name_failed_shards``: checkpoint, task, init
slice, rules, attempts, the exception text) to ``run_sweep``'s ``on_incomplete``, which srwm-eval uses to name
it in the run manifest; nothing else of the run is lost. On Slurm the finishing stage hands them over.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from datatrove.pipeline.base import PipelineStep

from srwm.executors import (FAILURES, ExecutorSpec, ShardsIncomplete, Stage, completed_ranks, reset, run_shards,
                            run_stages, shard_block, stage_dir)
from srwm.records import outcomes as R
from srwm.eval.runner import RUNS_SUBDIR, Job, run_group

LOGGING_SUBDIR = "datatrove"


@dataclass(frozen=True)
class EvalShard:
    index: int
    checkpoint: str
    task: int
    inits: tuple[int, ...]
    jobs: tuple[Job, ...]

    @property
    def name(self) -> str:
        return f"{self.index:04d} ({self.checkpoint} task {self.task} inits {self.inits[0]}-{self.inits[-1]})"

    def to_dict(self) -> dict:
        return dict(shard=self.index, checkpoint=self.checkpoint, task=self.task, inits=list(self.inits),
                    rules=sorted({j.rule.name + ("" if j.rule.stream is None else f":{j.rule.stream}")
                                  for j in self.jobs}), rollouts=len(self.jobs))


def plan_shards(jobs: list[Job], inits_per_shard: int | None = None) -> list[EvalShard]:
    """Jobs -> shards, task-major (the generators of one task finish together), then checkpoint in config
    order, then init slices of ``inits_per_shard`` starts (default: all of the task's)."""
    groups: dict[tuple[str, int], list[Job]] = {}
    for j in jobs:
        groups.setdefault((j.checkpoint, j.task), []).append(j)
    order = {ck: i for i, ck in enumerate(dict.fromkeys(j.checkpoint for j in jobs))}
    shards = []
    for ck, task in sorted(groups, key=lambda k: (k[1], order[k[0]])):
        js = groups[(ck, task)]
        inits = list(dict.fromkeys(j.init for j in js))
        step = inits_per_shard or len(inits)
        for a in range(0, len(inits), step):
            mine = set(inits[a:a + step])
            shards.append(EvalShard(len(shards), ck, task, tuple(inits[a:a + step]),
                                    tuple(j for j in js if j.init in mine)))
    return shards


def has_record(out: Path, job: Job) -> bool:
    return (Path(out) / RUNS_SUBDIR / f"{job.key}{R.ROLLOUTS_SUFFIX}").exists()


class ProcessLocal:
    """A value that stays in this process. datatrove's one-worker local executor deep-copies the pipeline for
    every rank in this process: a copy shares the value (live simulators are not copied). A pickle (a pool
    worker, Ray, Slurm) carries None: another process makes its own. datatrove's executor.json shows its repr."""

    def __init__(self, value=None):
        self.value = value

    def __deepcopy__(self, memo):
        return self

    def __reduce__(self):
        return ProcessLocal, (None,)

    def __repr__(self) -> str:
        return f"ProcessLocal({type(self.value).__name__})"


class EvalShards(PipelineStep):
    """The rollouts of a rank's block of shards (each shard: its env, its policy, its missing rollouts)."""

    type = "srwm eval"
    name = "rollout shards"

    def __init__(self, cfg, cal, shards: list[EvalShard], out: str, video: bool, tasks: int, logging_dir: str,
                 stage: str, retries: int, envs: dict | None = None):
        super().__init__()
        self.cfg, self.cal, self.shards, self.out, self.video = cfg, cal, shards, out, video
        self.tasks, self.logging_dir, self.stage, self.retries = tasks, logging_dir, stage, retries
        self.envs = ProcessLocal(envs)  # a caller-owned env cache: only ever used in the caller's own process

    def block(self, rank: int) -> list[EvalShard]:
        return [self.shards[i] for i in shard_block(len(self.shards), self.tasks, rank)]

    def run_shard(self, shard: EvalShard) -> None:
        todo = [j for j in shard.jobs if not has_record(self.out, j)]
        if todo:
            run_group((self.cfg, self.cal, shard.checkpoint, shard.task, todo, self.out, self.video, None,
                       self.envs.value))

    def run(self, data=None, rank: int = 0, world_size: int = 1):
        run_shards(self.logging_dir, self.stage, rank, self.block(rank), self.run_shard, self.retries,
                   name=lambda s: s.name, log=print)
        return iter(())


class CallOnce(PipelineStep):
    """A one-rank stage that calls ``fn(*args)`` (a module-level function: it is pickled by reference), after
    checking that the stage before it finished. When it did not, ``on_incomplete`` (a function and its
    arguments) is called first with the named failures (``name_failed_shards`` of ``shards``): on Slurm this
    stage is the first to see them."""

    type = "srwm eval"
    name = "finish run"

    def __init__(self, fn: Callable, args: tuple, logging_dir: str, after: str, after_tasks: int, retries: int,
                 shards: list[EvalShard] = (), on_incomplete: tuple[Callable, tuple] | None = None):
        super().__init__()
        self.fn, self.args = fn, args
        self.logging_dir, self.after, self.after_tasks, self.retries = logging_dir, after, after_tasks, retries
        self.shards, self.on_incomplete = list(shards), on_incomplete

    def run(self, data=None, rank: int = 0, world_size: int = 1):
        from srwm.executors import require_complete

        try:
            require_complete(self.logging_dir, self.after, self.after_tasks)
        except ShardsIncomplete as e:
            if self.on_incomplete is not None:
                fn, args = self.on_incomplete
                fn(*args, name_failed_shards(e, self.shards, self.after_tasks, self.logging_dir))
            raise
        run_shards(self.logging_dir, "finish", rank, [self.fn.__name__], lambda _: self.fn(*self.args),
                   self.retries, log=print)
        return iter(())


def name_failed_shards(e: ShardsIncomplete, shards: list[EvalShard], tasks: int, logging_dir: str | Path) -> list[dict]:
    """What a ShardsIncomplete names, one entry a shard as the run manifest records it: the stage, the shard's
    plan entry (index, checkpoint, task, init slice, rules, rollouts), its rank, ``attempts`` and ``retries``
    (spent after the first), ``reason`` (the exception text) and ``failure_file`` (with the traceback). The
    shards of a rank that never finished (killed) are named with ``attempts`` None; a failure of the finishing
    step has no plan entry (``shard`` is its step's name)."""
    by_name = {s.name: s for s in shards}
    out = []
    for f in e.failures:
        s = by_name.get(f["shard"])
        out.append(dict(s.to_dict() if s else {"shard": f["shard"]}, stage=e.stage, rank=f["rank"],
                        attempts=f["attempts"], retries=f["attempts"] - 1, reason=f["reason"],
                        failure_file=str(stage_dir(logging_dir, e.stage) / FAILURES / f"{f['rank']:05d}.json")))
    failed = {f["rank"] for f in e.failures}
    for rank in (r for r in e.incomplete if r not in failed):
        why = f"rank {rank} did not finish (killed, or lost with its node); no failure was recorded"
        block = [shards[i].to_dict() for i in shard_block(len(shards), tasks, rank)] if e.stage != "finish" else []
        for d in block or [{"shard": e.stage}]:
            out.append(dict(d, stage=e.stage, rank=rank, attempts=None, retries=None, reason=why, failure_file=None))
    return out


def forget_ranks_missing_records(logging_dir: Path, stage: str, step: EvalShards) -> list[int]:
    """A completed rank whose block lacks a record (deleted, or written by a run that was then cut short) is
    not complete: drop its marker so it runs again. -> those ranks."""
    dropped = []
    for rank in sorted(completed_ranks(logging_dir, stage)):
        if rank >= step.tasks or any(not has_record(step.out, j) for s in step.block(rank) for j in s.jobs):
            (stage_dir(logging_dir, stage) / "completions" / f"{rank:05d}").unlink(missing_ok=True)
            dropped.append(rank)
    return dropped


def run_sweep(cfg, cal, jobs: list[Job], out: Path, spec: ExecutorSpec, video: bool = False,
              envs: dict | None = None, stage: str = "rollouts", inits_per_shard: int | None = None,
              finish: tuple[Callable, tuple] | None = None,
              on_incomplete: tuple[Callable, tuple] | None = None) -> dict:
    """Run every job of ``jobs`` that has no record in ``out`` through datatrove, then ``finish`` (a function
    and its arguments) as a one-rank stage. -> ``run_stages``' report, plus the shard plan.

    A stage that does not finish raises ``ShardsIncomplete``; before that, ``on_incomplete`` (a module-level
    function and its first arguments) is called with the failures ``name_failed_shards`` names."""
    out = Path(out)
    shards = plan_shards(jobs, inits_per_shard)
    # one local worker: one rank, in this process (it may hold the caller's envs); else one rank a shard
    tasks = spec.ranks(len(shards)) if spec.tasks or spec.kind != "local" or spec.workers > 1 else 1
    logs = Path(spec.logging_dir) if spec.logging_dir else out / LOGGING_SUBDIR
    plan = dict(stage=stage, tasks=tasks, shards=[s.to_dict() for s in shards], executor=spec.to_dict())
    plan_file = stage_dir(logs, stage) / "plan.json"
    if not plan_file.exists() or {k: v for k, v in json.loads(plan_file.read_text()).items() if k != "executor"} \
            != {k: v for k, v in plan.items() if k != "executor"}:
        reset(logs, [stage, "finish"])  # another shard layout: old markers name other ranks
    step = EvalShards(cfg, cal, shards, str(out.resolve()), video, tasks, str(logs.resolve()), stage, spec.retries,
                      envs if spec.kind == "local" and tasks == 1 else None)
    forget_ranks_missing_records(logs, stage, step)
    plan_file.parent.mkdir(parents=True, exist_ok=True)
    plan_file.write_text(json.dumps(plan, indent=1))
    stages = [Stage(stage, [step], tasks)]
    if finish is not None:
        (stage_dir(logs, "finish") / "completions" / "00000").unlink(missing_ok=True)  # finishing is redone
        stages.append(Stage("finish", [CallOnce(finish[0], finish[1], str(logs.resolve()), stage, tasks,
                                                spec.retries, shards, on_incomplete)], 1, workers=1, gpus=False))
    try:
        report = run_stages(spec, stages, logs)
    except ShardsIncomplete as e:
        if on_incomplete is not None:
            fn, args = on_incomplete
            fn(*args, name_failed_shards(e, shards, tasks, logs.resolve()))
        raise
    return {**report, "shards": len(shards), "tasks": tasks, "logging_dir": str(logs)}


__all__ = ["EvalShard", "EvalShards", "CallOnce", "plan_shards", "run_sweep", "name_failed_shards", "LOGGING_SUBDIR"]
