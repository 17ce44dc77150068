"""A build as datatrove stages over shards (``writer.build_dataset`` runs them; ``srwm.executors``).

A **shard** is one task of the manifest: its suite and task, every placement seed / init index of its
splits, and its deviation pool. It is the smallest unit whose output does not depend on the others:
negatives substitute trajectories of the same task (``cross_trajectory``), so a shard smaller than a task
would change them. ``--tasks N`` ranks each take a contiguous block of shards (``shard_block``).

Stages, all under the staging folder ``.<name>.partial/`` beside the output:

1. ``generate`` (N ranks): each shard's episodes and negatives into ``cache/`` (``build_generate``, as
   before: one .npz an episode, written atomically), then ``cache/shard_<s>.json``, the shard's done
   marker with its widest simulator state.
2. ``write`` (N ranks): each rank writes its block as complete datasets (LeRobot v3 + scenes + negatives +
   ``meta/srwm*`` + provenance), one per split (``parts/<split>_<rank>/dataset``, with the records they
   came from in ``records.json``), so that the parts concatenate in the single build's episode order
   (train episodes first, then val, each in manifest order). ``observation.sim_state`` is padded to the
   whole build's widest state, read from every shard marker: the reason this is a stage of its own.
   One rank writes the whole build as one dataset (``parts/all_00000``), exactly the single-process build.
3. ``merge`` (1 rank, ``build_merge``): ``lerobot.datasets.aggregate_datasets`` over the parts in order,
   then srwm's own meta, recomputed statistics, one provenance naming every shard; written under the stage
   and renamed to the output; the stage is removed.

Every part and the merge are written in a temporary folder and renamed, so a killed rank leaves only
complete files; datatrove's completion markers (``LOGGING_DIR/<stage>/completions``) make a relaunch run
only the ranks that did not finish, and a rank redoes only what its shards' files do not hold.

``build_write`` is imported where the write stage uses it, not here: it imports LeRobot and torch, which a
spawned generate worker never uses (importing this module with it took 7.2 CPU seconds, 5.5 of them LeRobot's;
without it this module, build_generate and LIBERO's envs take 1.1).
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass, field, replace
from pathlib import Path

from datatrove.pipeline.base import PipelineStep

from srwm.atomic import atomic_write_text
from srwm.datasets import build_generate
from srwm.datasets.build_plan import BuildError, TaskJob
from srwm.datasets.build_summary import build_summary, input_hashes
from srwm.datasets.manifest import Manifest
from srwm.datasets.provenance import write_provenance
from srwm.executors import require_complete, run_shards, shard_block
from srwm.labeling.negatives import merge_tables

STAGES = ("generate", "write", "merge")


@dataclass(frozen=True)
class Shard:
    """One task of the manifest: what it builds (the registered unit of a sharded build)."""

    index: int
    task_index: int
    suite: str | None
    task_id: int | None
    bddl: str
    episodes: tuple[int, ...]  # global episode indices (EpisodeJob.index)
    units: dict = field(default_factory=dict)  # "<split>/<source>" -> placement seeds | init | demo indices

    @property
    def name(self) -> str:
        what = f"{self.suite} {self.task_id}" if self.suite is not None else self.bddl
        return f"{self.index:04d} ({what})"

    def to_dict(self) -> dict:
        return dict(shard=self.index, task_index=self.task_index, suite=self.suite, task_id=self.task_id,
                    bddl=self.bddl, episodes=list(self.episodes), units=self.units)


def plan_shards(jobs: list[TaskJob]) -> list[Shard]:
    out = []
    for j in jobs:
        units: dict[str, list] = {}
        for e in j.episodes:
            unit = e.placement_seed if e.placement == "sampled" else e.init_index
            units.setdefault(f"{e.split}/{e.source}", [])
            if unit not in units[f"{e.split}/{e.source}"]:
                units[f"{e.split}/{e.source}"].append(unit)
        out.append(Shard(j.task_index, j.task_index, j.suite, j.task_id, os.path.basename(j.bddl_path),
                         tuple(e.index for e in j.episodes), units))
    return out


@dataclass
class BuildPlan:
    """Everything a rank of any stage needs (pickled to the workers: plain values only)."""

    m: Manifest
    jobs: list[TaskJob]
    stage: str  # the staging folder
    out: str
    tasks: int  # ranks of the generate and write stages
    logging_dir: str
    retries: int
    executor: dict  # what ran it, for the build summary
    policy: object = None  # the policy driver of a policy_rollout manifest (pickled by reference to its class)

    @property
    def shards(self) -> list[Shard]:
        return plan_shards(self.jobs)

    @property
    def cache(self) -> Path:
        return Path(self.stage) / "cache"

    @property
    def parts_dir(self) -> Path:
        return Path(self.stage) / "parts"

    @property
    def repo_id(self) -> str:
        return f"srwm/{self.m.name}"

    def block(self, rank: int) -> list[Shard]:
        shards = self.shards
        return [shards[i] for i in shard_block(len(shards), self.tasks, rank)]

    def parts(self) -> list[tuple[str, list[TaskJob]]]:
        """(part name, its TaskJobs restricted to the part's episodes), in merge order."""
        from srwm.datasets import build_write

        if self.tasks == 1:
            return [("all_00000", self.jobs)]
        out = []
        for split in build_write.SPLIT_ORDER:
            for rank in range(self.tasks):
                jobs = [replace(self.jobs[s.index], episodes=[e for e in self.jobs[s.index].episodes
                                                              if e.split == split]) for s in self.block(rank)]
                if any(j.episodes for j in jobs):
                    out.append((f"{split}_{rank:05d}", jobs))
        return out

    def build_info(self, jobs: list[TaskJob]) -> dict:
        """The build summary's `executor` and `shards` entries of a dataset of `jobs`."""
        shards = {s.index: s for s in self.shards}
        return dict(executor=dict(self.executor, tasks=self.tasks, retries=self.retries),
                    shards=[shards[j.task_index].to_dict() for j in jobs])

    # -- stage 1 ------------------------------------------------------------------------------------
    def shard_marker(self, shard: Shard) -> Path:
        return self.cache / f"shard_{shard.index:04d}.json"

    def generate(self, shard: Shard, progress=None) -> None:
        job = self.jobs[shard.index]
        if self.shard_marker(shard).exists():
            if progress:
                progress(len(job.episodes))
            return
        build_generate.generate_task(self.m, job, self.cache, progress=progress, policy=self.policy)
        dim = build_generate.sim_state_dim(self.cache, [job])
        atomic_write_text(self.shard_marker(shard), json.dumps(dict(shard.to_dict(), state_dim=dim)))

    # -- stage 2 ------------------------------------------------------------------------------------
    def state_dim(self) -> int:
        dims = [json.loads(self.shard_marker(s).read_text())["state_dim"] for s in self.shards]
        dims = [d for d in dims if d is not None]
        if not dims:
            raise BuildError(f"{self.m.path}: no episode to write (all dropped?)")
        return max(dims)

    def write(self, rank: int) -> None:
        """The parts of `rank`'s block (each skipped when a finished copy exists)."""
        mine = {s.index for s in self.block(rank)}
        S = self.state_dim()
        for name, jobs in self.parts():
            if {j.task_index for j in jobs} <= mine and not (self.parts_dir / name / "records.json").exists():
                self.write_part(name, jobs, S)

    def write_part(self, name: str, jobs: list[TaskJob], state_dim: int) -> Path:
        """One complete dataset of `jobs`' episodes at parts/<name>/dataset (+ records.json), via a
        temporary folder renamed into place. A part whose episodes were all dropped has records only."""
        from srwm.datasets import build_write

        tmp = self.parts_dir / f".{name}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        root = tmp / "dataset"
        records = build_write.write_dataset(self.m, jobs, self.cache, root, self.repo_id, state_dim=state_dim)
        if any(r["dataset_episode"] is not None for r in records):
            ep_map = {(r["episode"]["index"], r.get("window_index", 0)): (r["dataset_episode"],
                                                                           r["window"]["frame_start"])
                      for r in records if r["dataset_episode"] is not None}
            neg = merge_tables([self.cache / f"negatives_task_{j.task_index:04d}.parquet" for j in jobs], ep_map,
                               root / "negatives.parquet")
            build = {**build_summary(records, neg), **self.build_info(jobs)}
            hashes = input_hashes(self.m, jobs)
            build_write._write_meta(self.m, jobs, records, root, self.repo_id, hashes, build)
            write_provenance(root / "provenance.mcap", self.m, records, hashes, build)
        else:
            shutil.rmtree(root)
        atomic_write_text(tmp / "records.json", json.dumps(records, default=build_generate._json_default))
        dst = self.parts_dir / name
        shutil.rmtree(dst, ignore_errors=True)
        os.replace(tmp, dst)
        return dst


class _BuildStep(PipelineStep):
    type = "srwm build"

    def __init__(self, plan: BuildPlan):
        super().__init__()
        self.plan = plan


class GenerateShards(_BuildStep):
    """Stage 1: every shard of the rank's block into the cache."""

    name = "generate shards"

    def run(self, data=None, rank: int = 0, world_size: int = 1):
        from tqdm import tqdm

        p = self.plan
        block = p.block(rank)
        with tqdm(total=sum(len(s.episodes) for s in block), desc=f"generate {p.m.name} rank {rank}", unit="ep") as bar:
            run_shards(p.logging_dir, "generate", rank, block, lambda s: p.generate(s, bar.update), p.retries,
                       name=lambda s: s.name, log=print, fatal=(BuildError,))
        return iter(())


class WriteParts(_BuildStep):
    """Stage 2: the rank's block written as complete part datasets (needs every shard generated)."""

    name = "write parts"

    def run(self, data=None, rank: int = 0, world_size: int = 1):
        p = self.plan
        require_complete(p.logging_dir, "generate", p.tasks)  # Slurm: `afterok` alone does not see failures
        block = p.block(rank)
        run_shards(p.logging_dir, "write", rank, [rank], p.write, p.retries, log=print, fatal=(BuildError,),
                   name=lambda r: f"parts of rank {r} (shards {block[0].index}-{block[-1].index})")
        return iter(())


class MergeParts(_BuildStep):
    """Stage 3 (one rank): the parts aggregated into the output (``build_merge``)."""

    name = "merge parts"

    def run(self, data=None, rank: int = 0, world_size: int = 1):
        from srwm.datasets.build_merge import merge_parts

        p = self.plan
        require_complete(p.logging_dir, "write", p.tasks)
        run_shards(p.logging_dir, "merge", rank, [p.out], lambda _: merge_parts(p), p.retries, log=print,
                   fatal=(BuildError,), name=lambda out: f"merge into {out}")
        return iter(())


__all__ = ["Shard", "BuildPlan", "plan_shards", "GenerateShards", "WriteParts", "MergeParts", "STAGES"]
