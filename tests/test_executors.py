"""srwm.executors on datatrove's real executors (no simulator): a raising shard is retried, then named, and a
relaunch runs only its rank (local, and Slurm through a one-machine sbatch stand-in); shard blocks and a build's
parts keep the single build's order."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from srwm.datasets.build_plan import EpisodeJob, TaskJob
from srwm.datasets.build_write import SPLIT_ORDER
from srwm.datasets.shards import BuildPlan
from executor_steps import After, Work
from srwm.executors import ExecutorSpec, ShardsIncomplete, Stage, completed_ranks, read_failures, run_stages, shard_block

HERE = Path(__file__).resolve().parent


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


def test_slurm_chain_submits_afterok_arrays_and_resubmits_only_the_failed_rank(tmp_path, monkeypatch):
    """datatrove's SlurmPipelineExecutor as it is, with `tests/slurm_stub/` standing in for sbatch / srun /
    scontrol on one machine (the array tasks run when submitted): the real launch scripts, pickled executors
    and `launch_pickled_pipeline` runs of each array task."""
    monkeypatch.setenv("PATH", f"{HERE / 'slurm_stub'}{os.pathsep}{os.environ['PATH']}")
    monkeypatch.setenv("SLURM_STUB_STATE", str(tmp_path / "slurm.json"))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(HERE), str(HERE.parent), os.environ.get("PYTHONPATH", "")]))
    logs = tmp_path / "logs"
    (tmp_path / "broken").touch()
    spec = ExecutorSpec("slurm", workers=2, retries=1, partition="debug", mem_per_cpu_gb=1.5)
    stages = [Stage("work", [Work(str(tmp_path), str(logs))], 3), Stage("after", [After(str(tmp_path), str(logs))], 1)]
    report = run_stages(spec, stages, logs)
    assert report["submitted"] and [s["tasks"] for s in report["stages"].values()] == [3, 1]
    script = (logs / "work" / "launch_script.slurm").read_text()
    assert "#SBATCH --array=0-2%2" in script and "#SBATCH --partition=debug" in script and "--mem-per-cpu=2G" in script
    assert [f["shard"] for f in read_failures(logs, "work")] == ["1"]
    assert not (tmp_path / "after.txt").exists()  # the stage after it refused to start

    (tmp_path / "broken").unlink()
    run_stages(spec, stages, logs)
    assert json.loads((logs / "work" / "ranks_to_run.json").read_text()) == [1]  # only the failed rank
    assert completed_ranks(logs, "work") == {0, 1, 2} and (tmp_path / "after.txt").read_text() == "done"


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


def test_fatal_errors_are_raised_at_once_and_not_recorded(tmp_path):
    from srwm.executors import run_shards

    calls = []

    def fn(s):
        calls.append(s)
        raise ValueError("a configuration error every attempt meets")

    with pytest.raises(ValueError, match="configuration"):
        run_shards(tmp_path, "st", 0, [0, 1], fn, retries=2, fatal=(ValueError,))
    assert calls == [0] and not (tmp_path / "st" / "failures").exists()
