"""srwm.executors on datatrove's real local executor (no simulator): a raising shard is retried, then named,
and a relaunch runs only its rank; shard blocks and a build's parts keep the single build's order."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from datatrove.pipeline.base import PipelineStep

from srwm.datasets.build_plan import EpisodeJob, TaskJob
from srwm.datasets.build_write import SPLIT_ORDER
from srwm.datasets.shards import BuildPlan
from srwm.executors import ExecutorSpec, ShardsIncomplete, Stage, completed_ranks, run_shards, run_stages, shard_block


class Work(PipelineStep):
    """Shard s of rank s appends s to runs.txt; shard 1 raises while `broken` exists, shard 2 on its first run."""

    type, name = "test", "work"

    def __init__(self, folder: str, logs: str):
        super().__init__()
        self.folder, self.logs = Path(folder), logs

    def shard(self, s: int) -> None:
        with open(self.folder / "runs.txt", "a") as f:
            f.write(f"{s}\n")
        if s == 1 and (self.folder / "broken").exists():
            raise RuntimeError("shard 1 is broken")
        if s == 2 and self.runs().count(2) == 1:
            raise OSError("a transient error")

    def runs(self) -> list[int]:
        p = self.folder / "runs.txt"
        return [int(x) for x in p.read_text().split()] if p.exists() else []

    def run(self, data=None, rank: int = 0, world_size: int = 1):
        run_shards(self.logs, "work", rank, [rank], self.shard, retries=1)
        return iter(())


def test_failed_shard_is_named_and_a_relaunch_runs_only_its_rank(tmp_path):
    logs = tmp_path / "logs"
    (tmp_path / "broken").touch()
    step = Work(str(tmp_path), str(logs))
    spec = ExecutorSpec(workers=1, retries=1)
    with pytest.raises(ShardsIncomplete) as e:
        run_stages(spec, [Stage("work", [step], 3)], logs)
    (f,) = e.value.failures
    assert f["shard"] == "1" and f["attempts"] == 2 and "shard 1 is broken" in f["reason"], f
    assert "shard 1 failed 2 times" in str(e.value)
    assert step.runs() == [0, 1, 1, 2, 2]  # shard 1: first run + 1 retry; shard 2 succeeded on its retry
    assert json.loads((logs / "work" / "failures" / "00001.json").read_text())[0]["traceback"]

    (tmp_path / "broken").unlink()
    run_stages(spec, [Stage("work", [step], 3)], logs)  # ranks 0 and 2 are skipped by their markers
    assert step.runs() == [0, 1, 1, 2, 2, 1]
    assert completed_ranks(logs, "work") == {0, 1, 2} and not list((logs / "work" / "failures").glob("*.json"))


@pytest.mark.parametrize("n", [1, 2, 5, 7])
def test_shard_blocks_cover_every_shard_once_in_order(n):
    for tasks in range(1, n + 1):
        blocks = [list(shard_block(n, tasks, r)) for r in range(tasks)]
        assert sum(blocks, []) == list(range(n)) and all(blocks), (n, tasks, blocks)


def _jobs() -> list[TaskJob]:
    """3 tasks: train and val placements and a deviation pool (train) after them, as plan_build numbers them."""
    jobs, ep = [], 0
    for t in range(3):
        j = TaskJob(t, "libero_object", t, f"t{t}.bddl", "", "lang", "{}")
        for split, seed, source in [("train", 0, "expert"), ("train", 1, "expert"), ("val", 9, "expert"),
                                    ("train", 50, "deviation")]:
            j.episodes.append(EpisodeJob(ep, None, split, ep, 0, placement="sampled", placement_seed=seed,
                                         source=source))
            ep += 1
        jobs.append(j)
    return jobs


@pytest.mark.parametrize("tasks", [1, 2, 3])
def test_parts_concatenate_in_the_single_build_episode_order(tasks):
    jobs = _jobs()
    plan = BuildPlan(None, jobs, "stage", "out", tasks, "logs", 0, {})
    merged = []
    for _, part_jobs in plan.parts():
        eps = sorted((e for j in part_jobs for e in j.episodes), key=lambda e: (SPLIT_ORDER.index(e.split), e.index))
        merged += [e.index for e in eps]  # write_dataset's order inside a part
    single = sorted((e for j in jobs for e in j.episodes), key=lambda e: (SPLIT_ORDER.index(e.split), e.index))
    assert merged == [e.index for e in single]
    names = [n for n, _ in plan.parts()]
    assert names == (["all_00000"] if tasks == 1 else
                     [f"train_{r:05d}" for r in range(tasks)] + [f"val_{r:05d}" for r in range(tasks)])
    assert [s.units for s in plan.shards][0] == {"train/expert": [0, 1], "val/expert": [9], "train/deviation": [50]}
