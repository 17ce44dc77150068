"""Builds and evaluation sweeps as datatrove pipelines on a local, Slurm or Ray executor.

A job (a dataset build, an evaluation sweep) is a list of **stages**; a stage is one datatrove pipeline run
over ``tasks`` ranks, and a rank works through a contiguous block of **shards** (``shard_block``). Every
stage keeps its own datatrove folder ``LOGGING_DIR/<stage>/`` (``completions/``, ``logs/``, ``stats/``):

- **resume**: datatrove's ``skip_completed`` skips a rank whose ``completions/<rank>`` marker exists, so a
  relaunch runs only the ranks that were killed or failed;
- **faults**: ``run_shards`` retries a raising shard ``retries`` times in its rank, then writes
  ``failures/<rank>.json`` naming it and goes on with the rank's other shards (a raising rank would make
  datatrove's local pool terminate its healthy siblings). A rank with a failure file is not done:
  ``clear_failed`` removes its completion marker before the stage runs again, and the next stage's steps
  refuse to start while the stage before it has one (``require_complete``).

Local and Ray run the stages one after the other from this process (Ray: ``ray.init`` on the cluster in
``RAY_ADDRESS``, else a one-machine Ray with ``workers`` CPUs) and stop at the first incomplete stage.
Slurm submits every stage as a job array with an ``afterok`` dependency on the stage before it and
returns; the last stage's step then finishes the job on the cluster.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Sequence

EXECUTORS = ("local", "slurm", "ray")
FAILURES = "failures"


class ShardsIncomplete(RuntimeError):
    """A stage whose ranks did not all finish: names the failed shards (with their reasons) and the ranks
    that never completed (killed)."""

    def __init__(self, stage: str, failures: list[dict], incomplete: list[int]):
        self.stage, self.failures, self.incomplete = stage, failures, incomplete
        names = [f"shard {f['shard']} failed {f['attempts']} times: {f['reason']}" for f in failures]
        killed = sorted(set(incomplete) - {f["rank"] for f in failures})
        msg = f"stage {stage!r}: " + "; ".join(names + ([f"ranks {killed} did not finish"] if killed else []))
        super().__init__(msg)


@dataclass
class ExecutorSpec:
    """Which datatrove executor runs the stages, and its resources. ``tasks`` None: one rank per shard."""

    kind: str = "local"
    workers: int = 1  # ranks running at once (local processes, Ray tasks, Slurm array throttle)
    tasks: int | None = None
    logging_dir: str | None = None
    retries: int = 2  # a raising shard is run again this many times before it is named as failed
    cpus_per_task: int = 1
    mem_per_cpu_gb: float = 2.0
    gpus_per_task: float = 0  # Ray: fractional shares one GPU between shards (0.25: four a GPU)
    # Slurm (SlurmPipelineExecutor): partition and time are required there
    partition: str | None = None
    time: str = "24:00:00"
    qos: str = "normal"
    venv_path: str | None = None  # `source`d in every job; default: this interpreter's venv
    env_command: str | None = None
    sbatch_args: dict = field(default_factory=dict)
    job_name: str = "srwm"
    ray_address: str | None = None  # default: RAY_ADDRESS, else a local Ray with `workers` CPUs

    def __post_init__(self):
        if self.kind not in EXECUTORS:
            raise ValueError(f"executor {self.kind!r}: one of {', '.join(EXECUTORS)}")
        if self.workers < 1 or (self.tasks is not None and self.tasks < 1) or self.retries < 0:
            raise ValueError(f"workers {self.workers}, tasks {self.tasks}, retries {self.retries}: workers and "
                             "tasks >= 1, retries >= 0")
        if self.kind == "slurm" and not self.partition:
            raise ValueError("--executor slurm needs a partition (--slurm-partition)")

    def ranks(self, n_shards: int) -> int:
        """Ranks of a stage of ``n_shards`` shards: ``tasks`` (at most one a shard), default one a shard."""
        return max(1, min(self.tasks or n_shards, n_shards))

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class Stage:
    """One datatrove pipeline: ``steps`` run for every rank in ``range(tasks)``."""

    name: str
    steps: list
    tasks: int
    workers: int | None = None  # None: the spec's
    gpus: bool = True  # False: the stage asks for no GPU (a merge)


def shard_block(n_shards: int, tasks: int, rank: int) -> range:
    """The shards of ``rank``: contiguous blocks in shard order, so that the parts of consecutive ranks
    concatenate in shard order (what the merge of a build relies on)."""
    return range(rank * n_shards // tasks, (rank + 1) * n_shards // tasks)


def stage_dir(logging_dir: str | Path, stage: str) -> Path:
    return Path(logging_dir) / stage


def run_shards(logging_dir: str | Path, stage: str, rank: int, shards: Sequence, fn: Callable, retries: int,
               name: Callable = str, log=None, fatal: tuple = ()) -> list:
    """``fn(shard)`` for every shard of this rank; a shard that raises runs again up to ``retries`` times, then
    is written to ``<stage>/failures/<rank>.json`` and the rank goes on. -> the shards that failed.

    ``fatal`` exceptions (a configuration error that every attempt would meet) are raised at once, and
    KeyboardInterrupt / SystemExit are not caught: an interrupted shard is a killed one, resumed later."""
    failed = []
    for shard in shards:
        for attempt in range(retries + 1):
            try:
                fn(shard)
                break
            except fatal:
                raise
            except Exception as ex:  # noqa: BLE001 -- recorded with its traceback, the rank goes on
                reason = f"{type(ex).__name__}: {ex}"
                if log:
                    log(f"{stage} shard {name(shard)} attempt {attempt + 1}/{retries + 1} failed: {reason}")
                if attempt == retries:
                    failed.append(dict(shard=name(shard), rank=rank,
                                       attempts=retries + 1, reason=reason, traceback=traceback.format_exc()))
    path = stage_dir(logging_dir, stage) / FAILURES / f"{rank:05d}.json"
    if failed:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(failed, indent=1))
        os.replace(tmp, path)
    elif path.exists():
        path.unlink()
    return failed


def read_failures(logging_dir: str | Path, stage: str) -> list[dict]:
    d = stage_dir(logging_dir, stage) / FAILURES
    return [f for p in sorted(d.glob("*.json")) for f in json.loads(p.read_text())] if d.is_dir() else []


def completed_ranks(logging_dir: str | Path, stage: str) -> set[int]:
    d = stage_dir(logging_dir, stage) / "completions"
    return {int(p.name) for p in d.iterdir() if p.name.isdigit()} if d.is_dir() else set()


def clear_failed(logging_dir: str | Path, stage: str) -> list[int]:
    """Ranks with a failure file lose their completion marker (and the file), so the next launch runs them
    again. -> those ranks."""
    d = stage_dir(logging_dir, stage)
    ranks = []
    for p in sorted((d / FAILURES).glob("*.json")) if (d / FAILURES).is_dir() else []:
        rank = int(p.stem)
        (d / "completions" / f"{rank:05d}").unlink(missing_ok=True)
        p.unlink()
        ranks.append(rank)
    return ranks


def require_complete(logging_dir: str | Path, stage: str, tasks: int) -> None:
    """Raise ShardsIncomplete unless every rank of ``stage`` finished without a failed shard."""
    failures = read_failures(logging_dir, stage)
    incomplete = sorted(set(range(tasks)) - completed_ranks(logging_dir, stage))
    if failures or incomplete:
        raise ShardsIncomplete(stage, failures, incomplete)


def reset(logging_dir: str | Path, stages: Sequence[str]) -> None:
    """Forget every marker of these stages (a fresh build or sweep, not a resume)."""
    for s in stages:
        shutil.rmtree(stage_dir(logging_dir, s), ignore_errors=True)


def _venv() -> str | None:
    activate = Path(os.environ.get("VIRTUAL_ENV") or Path(os.sys.executable).parent.parent) / "bin" / "activate"
    return str(activate) if activate.is_file() else None


def make_executor(spec: ExecutorSpec, stage: Stage, logging_dir: str | Path, depends=None):
    """The datatrove executor of one stage."""
    workers = stage.workers or spec.workers
    folder = str(stage_dir(logging_dir, stage.name))
    gpus = spec.gpus_per_task if stage.gpus else 0
    if spec.kind == "local":
        from datatrove.executor import LocalPipelineExecutor

        # spawn, not forkserver/fork: EGL, MuJoCo and torch state must not be inherited by a worker
        return LocalPipelineExecutor(stage.steps, tasks=stage.tasks, workers=min(workers, stage.tasks),
                                     logging_dir=folder, start_method="spawn")
    if spec.kind == "ray":
        from datatrove.executor import RayPipelineExecutor

        return RayPipelineExecutor(stage.steps, tasks=stage.tasks, workers=min(workers, stage.tasks),
                                   logging_dir=folder, cpus_per_task=spec.cpus_per_task,
                                   mem_per_cpu_gb=spec.mem_per_cpu_gb, gpus_per_task=gpus)
    from datatrove.executor import SlurmPipelineExecutor

    return SlurmPipelineExecutor(  # sbatch takes whole GB and whole GPUs
        stage.steps, tasks=stage.tasks, time=spec.time, partition=spec.partition, workers=workers,
        cpus_per_task=spec.cpus_per_task, mem_per_cpu_gb=math.ceil(spec.mem_per_cpu_gb), gpus_per_task=math.ceil(gpus),
        job_name=f"{spec.job_name}-{stage.name}", qos=spec.qos, venv_path=spec.venv_path or _venv(),
        env_command=spec.env_command, sbatch_args=dict(spec.sbatch_args), logging_dir=folder, depends=depends)


def _init_ray(spec: ExecutorSpec) -> None:
    import ray

    if ray.is_initialized():
        return
    address = spec.ray_address or os.environ.get("RAY_ADDRESS")
    if address:
        ray.init(address=address, log_to_driver=True)
    else:  # one machine: as many CPUs as workers, nothing else started (no dashboard)
        ray.init(num_cpus=spec.workers * spec.cpus_per_task, include_dashboard=False, log_to_driver=True)


def run_stages(spec: ExecutorSpec, stages: list[Stage], logging_dir: str | Path) -> dict:
    """Run ``stages`` in order. Local / Ray: blocking; raises ShardsIncomplete at the first stage that did
    not finish (its failed shards cleared for the next launch). Slurm: submits the chain and returns.
    -> {"submitted": bool, "stages": {name: {"tasks", "wall_s" (local / Ray) | "job_id" (Slurm)}}}."""
    for st in stages:
        cleared = clear_failed(logging_dir, st.name)
        if cleared:
            print(f"srwm: {st.name}: running ranks {cleared} again (they had failed shards)")
    report = {"submitted": spec.kind == "slurm", "stages": {}}
    if spec.kind == "slurm":
        chain = []
        for st in stages:
            chain.append(make_executor(spec, st, logging_dir, depends=chain[-1] if chain else None))
        chain[-1].run()  # sbatch: launches its dependencies first, each `afterok` on the one before
        for st, ex in zip(stages, chain):
            report["stages"][st.name] = dict(tasks=st.tasks, job_id=ex.job_id)
        return report
    if spec.kind == "ray":
        _init_ray(spec)
    for st in stages:
        t0 = time.perf_counter()
        make_executor(spec, st, logging_dir).run()
        require_complete(logging_dir, st.name, st.tasks)
        report["stages"][st.name] = dict(tasks=st.tasks, wall_s=round(time.perf_counter() - t0, 2))
    return report


__all__ = ["ExecutorSpec", "Stage", "ShardsIncomplete", "EXECUTORS", "shard_block", "run_shards", "run_stages",
           "read_failures", "clear_failed", "completed_ranks", "require_complete", "reset", "make_executor"]
