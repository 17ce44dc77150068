"""Build one LeRobot v3 dataset from a data manifest (DESIGN §5–§7).

    plan_build(manifest)                      every task resolved and parsed before anything is written
    build_dataset(manifest, out, executor=)   the staged build as datatrove stages (this module: the orchestrator)

Stages (``srwm.datasets.shards``), all under a staging folder beside the output (`.<name>.partial/`),
each a datatrove pipeline on the local, Slurm or Ray executor (``srwm.executors``):
1. generate (``build_generate``), one shard (a task of the manifest) at a time per rank: the source steps
   the physics, the labels are computed at the 20 Hz control rate from the stored states, the cameras are
   rendered only at the dataset fps from restored states, and hard negatives are executed from stored
   states. Each episode lands atomically in `cache/` as one .npz, each task's negatives as one .parquet.
   Episodes start from LIBERO's sampler under their seed (or an official init state); a failed or raising
   source episode is retried under the next seed and recorded, never written as a positive. Negatives run
   in their own episode's scene.
2. write (``build_write``): each rank's shards as complete LeRobot v3 datasets (`LeRobotDataset.create /
   add_frame / save_episode / finalize`, train episodes first, then val, `info.json` `splits`, plus
   `negatives.parquet`, `meta/srwm_*.json(l)`, one scene file per episode (`meta/srwm_scenes/`, see
   `srwm.labeling.sim.scene`) and `provenance.mcap`; `stats.json` keeps continuous features only). With one
   rank (the default for one local worker) that is the whole dataset, as the single-process build wrote it.
3. merge (``build_merge``): the parts through `lerobot.datasets.aggregate_datasets` plus srwm's own meta,
   renamed to the output path. Until then nothing exists there.

`--resume` reuses the stage: datatrove's completion markers (in the logging folder, default
`.<name>.datatrove/` beside the output) skip finished ranks, and a rank skips the episodes, shards and parts
already on disk. Without `--resume` both folders start empty.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from srwm.datasets.build_plan import BuildError, plan_build
from srwm.datasets.manifest import Manifest
from srwm.datasets.shards import STAGES, BuildPlan, GenerateShards, MergeParts, WriteParts, plan_shards
from srwm.executors import ExecutorSpec, Stage, reset, run_stages


def staging_dir(out: Path) -> Path:
    return out.parent / f".{out.name}.partial"


def logging_dir(out: Path) -> Path:
    """Default datatrove folder of a build (completion markers, per-rank logs and stats)."""
    return out.parent / f".{out.name}.datatrove"


def _prepare_stage(m: Manifest, stage: Path, logs: Path, tasks: int, resume: bool, log) -> None:
    """A fresh stage (and no markers), or the stage of an interrupted build of the same manifest. A resume
    with another rank count keeps the cache (shards are ranks-independent) and forgets ranks and parts."""
    stamp = stage / "manifest.json"
    if stage.exists():
        if not resume:
            shutil.rmtree(stage)
        elif not stamp.exists() or json.loads(stamp.read_text())["hash"] != m.hash():
            raise BuildError(f"{stage}: a partial build of a different manifest; remove it or drop --resume")
    elif resume:
        log(f"srwm-label: nothing to resume at {stage}; building from scratch")
    ranks = stage / "ranks.json"
    if not resume or not ranks.exists() or json.loads(ranks.read_text())["tasks"] != tasks:
        reset(logs, STAGES)
        shutil.rmtree(stage / "parts", ignore_errors=True)
    (stage / "cache").mkdir(parents=True, exist_ok=True)
    stamp.write_text(json.dumps({"hash": m.hash(), "manifest": m.to_dict()}))
    ranks.write_text(json.dumps({"tasks": tasks}))


def build_dataset(m: Manifest, out: str | Path, workers: int = 1, resume: bool = False, log=print,
                  executor: ExecutorSpec | None = None, policy=None) -> Path | dict:
    """Build `m` into `out` (see module docstring). Returns the output path; with Slurm (the stages are
    submitted, not run) the submission report instead. `workers`: local processes when no `executor` is
    given. Raises `ShardsIncomplete` naming the shards that failed (after their retries) or never finished;
    nothing is merged then, and `resume=True` runs only those. `policy`: the policy driver a
    `policy_rollout` manifest needs (``srwm.eval.handover.policy_driver(m)``; `srwm-label build` passes it)."""
    out = Path(out)
    if out.exists():
        raise BuildError(f"{out} already exists; remove it or pass another --out")
    spec = executor or ExecutorSpec(workers=workers)
    jobs = plan_build(m, policy)  # all validation before anything is written
    n = len(plan_shards(jobs))
    # one local worker: one rank writes the whole dataset (no parts to merge); else one rank a shard
    tasks = spec.ranks(n) if spec.tasks or spec.kind != "local" or spec.workers > 1 else 1
    stage = staging_dir(out)
    logs = Path(spec.logging_dir) if spec.logging_dir else logging_dir(out)
    _prepare_stage(m, stage, logs, tasks, resume, log)
    plan = BuildPlan(m, jobs, str(stage.resolve()), str(out.resolve()), tasks, str(logs.resolve()), spec.retries,
                     dict(kind=spec.kind, workers=spec.workers), policy)
    # locally the write stage runs its ranks in this process: writing is a small part of a build (7.5 of 243 s
    # on the two-task smoke build) and a spawned worker's imports cost more than a second writer saves
    write_workers = 1 if spec.kind == "local" else None
    report = run_stages(spec, [Stage("generate", [GenerateShards(plan)], tasks),
                               Stage("write", [WriteParts(plan)], tasks, workers=write_workers),
                               Stage("merge", [MergeParts(plan)], 1, workers=1, gpus=False)], logs)
    if report["submitted"]:
        return report
    log(f"srwm-label: {m.name}: " + ", ".join(f"{name} {st['tasks']} rank(s) {st['wall_s']:.1f} s"
                                          for name, st in report["stages"].items()))
    return out


__all__ = ["build_dataset", "staging_dir", "logging_dir"]
