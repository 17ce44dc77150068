"""Build one LeRobot v3 dataset from a data manifest (DESIGN §5–§7).

    plan_build(manifest)          every task resolved and parsed before anything is written (build_plan)
    build_dataset(manifest, out)  staged build: generate -> write -> rename (this module: the orchestrator)

Stages, all under a staging folder beside the output (`.<name>.partial/`):
1. generate (`build_generate`) (per task, optionally in worker processes): the source steps the physics,
   the labels are computed at the 20 Hz control rate from the stored states, the
   cameras are rendered only at the dataset fps from restored states, and hard
   negatives are executed from stored states. Each episode lands atomically in
   `cache/` as one .npz, each task's negatives as one .parquet: `--resume` reuses them.
   Episodes start from LIBERO's sampler under their seed (or an official init state);
   a failed or raising source episode is retried under the next seed and recorded,
   never written as a positive. Negatives run in their own episode's scene.
2. write (`build_write`): `LeRobotDataset.create / add_frame / save_episode / finalize` into
   `staging/dataset`, train episodes first, then val (`info.json` `splits`), plus
   `negatives.parquet`, `meta/srwm_*.json(l)`, one scene file per episode
   (`meta/srwm_scenes/`, see `srwm.labeling.sim.scene`) and `provenance.mcap`;
   `stats.json` keeps continuous features only.
3. rename `staging/dataset` -> the output path. Until then nothing exists there.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from tqdm import tqdm

from srwm.datasets.build_generate import generate_task
from srwm.datasets.build_plan import BuildError, plan_build
from srwm.datasets.build_summary import build_summary, input_hashes
from srwm.datasets.build_write import _write_meta, write_dataset
from srwm.datasets.manifest import Manifest
from srwm.datasets.provenance import write_provenance
from srwm.labeling.negatives import merge_tables


def _stop_workers(ex: ProcessPoolExecutor) -> None:
    """Terminate a pool's workers (each runs a whole task, minutes) and drop queued tasks. Finished
    episodes are already in the cache, so `--resume` picks up from them."""
    procs = list((getattr(ex, "_processes", None) or {}).values())  # terminate_workers() is Python 3.14+
    ex.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        p.terminate()
    for p in procs:
        p.join(10)


def _worker(args):
    m, job, cache = args
    generate_task(m, job, Path(cache))
    return job.task_index



def staging_dir(out: Path) -> Path:
    return out.parent / f".{out.name}.partial"


def build_dataset(m: Manifest, out: str | Path, workers: int = 1, resume: bool = False, log=print) -> Path:
    """Build `m` into `out` (see module docstring). Returns the output path."""
    out = Path(out)
    if out.exists():
        raise BuildError(f"{out} already exists; remove it or pass another --out")
    jobs = plan_build(m)  # all validation before anything is written
    stage = staging_dir(out)
    stamp = stage / "manifest.json"
    if stage.exists():
        if not resume:
            shutil.rmtree(stage)
        elif not stamp.exists() or json.loads(stamp.read_text())["hash"] != m.hash():
            raise BuildError(f"{stage}: a partial build of a different manifest; remove it or drop --resume")
    elif resume:
        log(f"srwm-label: nothing to resume at {stage}; building from scratch")
    cache = stage / "cache"
    cache.mkdir(parents=True, exist_ok=True)
    stamp.write_text(json.dumps({"hash": m.hash(), "manifest": m.to_dict()}))
    n_eps = sum(len(j.episodes) for j in jobs)
    with tqdm(total=n_eps, desc=f"generate {m.name}", unit="ep") as bar:
        if workers > 1 and len(jobs) > 1:
            ex = ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=mp.get_context("spawn"))
            try:
                for ti in ex.map(_worker, [(m, j, str(cache)) for j in jobs]):
                    bar.update(len(jobs[ti].episodes))
            except BaseException:  # interrupted or a worker failed: stop the others now, not after their task
                _stop_workers(ex)
                raise
            ex.shutdown()
        else:
            for j in jobs:
                generate_task(m, j, cache, progress=bar.update)
    repo_id = f"srwm/{m.name}"
    root = stage / "dataset"
    if root.exists():  # a write stage that was interrupted: redo it from the cache
        shutil.rmtree(root)
    records = write_dataset(m, jobs, cache, root, repo_id)
    hashes = input_hashes(m, jobs)
    ep_map = {(r["episode"]["index"], r.get("window_index", 0)): (r["dataset_episode"], r["window"]["frame_start"])
              for r in records if r["dataset_episode"] is not None}
    neg = merge_tables([cache / f"negatives_task_{j.task_index:04d}.parquet" for j in jobs], ep_map,
                       root / "negatives.parquet")
    build = build_summary(records, neg)
    _write_meta(m, jobs, records, root, repo_id, hashes, build)
    write_provenance(root / "provenance.mcap", m, records, hashes, build)
    os.replace(root, out)
    shutil.rmtree(stage)
    return out


__all__ = ["build_dataset", "staging_dir"]
