"""Tiny datatrove steps for tests/test_executors.py, in a module of their own: the Slurm stand-in's array tasks
unpickle them in fresh processes, which then import only this, datatrove and srwm.executors."""

from __future__ import annotations

from pathlib import Path

from datatrove.pipeline.base import PipelineStep

from srwm.executors import require_complete, run_shards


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


class After(PipelineStep):
    """A one-rank stage after `work`: refuses to start unless every rank of `work` finished cleanly."""

    type, name = "test", "after"

    def __init__(self, folder: str, logs: str):
        super().__init__()
        self.folder, self.logs = Path(folder), logs

    def run(self, data=None, rank: int = 0, world_size: int = 1):
        require_complete(self.logs, "work", 3)
        (self.folder / "after.txt").write_text("done")
        return iter(())
