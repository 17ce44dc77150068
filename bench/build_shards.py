"""Sharded local build (datatrove, one rank a task, N workers) vs the single-process build of the same manifest,
same run.

    python bench/build_shards.py [--manifest M] [--workers 2] [--max-ratio 0.8]

single   `build_dataset` with one local worker: one rank generates every task in turn and writes one dataset.
sharded  `build_dataset` with `--tasks <manifest tasks> --workers N`: the tasks' ranks in N processes, each
         writing its part datasets, then the merge (LeRobot's `aggregate_datasets` + srwm's meta).

Both are timed end to end from a cold start (plan, envs, expert, labels, rendering, negatives, encoding, and
for the sharded build the worker start-up and the merge), in wall and in CPU seconds (this process and its
workers): CPU / wall is the cores a build kept busy, so a sharded build that shows about one core busy ran
beside other work on a two-core machine, and its ratio says little about sharding. The ratio is sharded / single wall time; the bench
exits 1 when it is above --max-ratio (default 0.8: two workers must save at least a fifth of the wall time on
a two-task manifest). It also checks that both builds hold the same frames (every data column equal).
Default manifest: smoke.toml with libero_spatial tasks 0 and 1 (one episode each, 64x64).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
ROOT = Path(__file__).resolve().parents[1]


def _frames(root: Path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    return pa.concat_tables([pq.read_table(p) for p in sorted((root / "data").rglob("*.parquet"))]).sort_by("index")


def _cpu() -> float:
    """CPU seconds of this process and of its finished children (the build's worker processes)."""
    import resource

    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def _timed_build(m, out: Path, spec) -> tuple[float, float, str]:
    """-> (wall seconds, CPU seconds of this process and its workers, the build's own line of stage wall times)."""
    from srwm.datasets.writer import build_dataset

    lines = []
    t0, c0 = time.perf_counter(), _cpu()
    build_dataset(m, out, executor=spec, log=lines.append)
    return time.perf_counter() - t0, _cpu() - c0, lines[-1].split(": ", 2)[-1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--manifest", default=None, help="default: smoke.toml with libero_spatial tasks 0 and 1")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--max-ratio", type=float, default=0.8, help="largest sharded / single wall-time ratio")
    args = ap.parse_args(argv)

    import lerobot.datasets.lerobot_dataset  # noqa: F401  heavy imports outside both clocks
    import libero.libero.envs  # noqa: F401

    from srwm.datasets.build_plan import plan_build
    from srwm.datasets.manifest import load_manifest
    from srwm.executors import ExecutorSpec

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        path = args.manifest
        if path is None:
            path = tmp / "two.toml"
            path.write_text((ROOT / "data_manifests" / "smoke.toml").read_text()
                            .replace("indices = [0]", "indices = [0, 1]"))
        m = load_manifest(path)
        n = len(plan_build(m))  # shards: one a task
        single, cpu1, st1 = _timed_build(m, tmp / "single", ExecutorSpec(workers=1))
        sharded, cpun, stn = _timed_build(m, tmp / "sharded", ExecutorSpec(workers=args.workers, tasks=n))
        a, b = _frames(tmp / "single"), _frames(tmp / "sharded")
        same = a.schema.names == b.schema.names and all(a.column(c).equals(b.column(c)) for c in a.schema.names)
    ratio = sharded / single
    ok = same and ratio <= args.max_ratio
    print(f"manifest {m.name}: {n} tasks, {a.num_rows} frames; {os.cpu_count()} cpus, load average "
          f"{os.getloadavg()[0]:.2f} at the end")
    print(f"single    wall {single:7.1f} s   cpu {cpu1:6.1f} s, {cpu1 / single:.2f} cores busy   (1 local worker, 1 rank, "
          f"one dataset written: {st1})")
    print(f"sharded   wall {sharded:7.1f} s   cpu {cpun:6.1f} s, {cpun / sharded:.2f} cores busy   ({n} ranks on "
          f"{args.workers} local workers, parts + merge: {stn})")
    print(f"ratio     {ratio:.3f}   sharded / single wall (target <= {args.max_ratio:g}: "
          f"{'met' if ratio <= args.max_ratio else 'MISSED'}); frames equal: {same}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
