"""Stage 3 of a sharded build (``shards.MergeParts``): the parts' datasets merged into the output.

The parts are complete datasets in the single build's episode order (``BuildPlan.parts``), so:

- LeRobot data, videos, episode metadata and tasks: ``lerobot.datasets.aggregate_datasets`` over the
  parts in order (it re-indexes episodes, frames, tasks and the per-episode index statistics);
- ``meta/stats.json``: recomputed from the merged per-episode statistics, folded in episode order with
  ``aggregate_stats`` exactly as LeRobot's writer folds them while recording (the aggregation's own
  stats.json combines the parts' filtered files instead);
- srwm's records: the parts' ``records.json`` concatenated, dataset episodes renumbered; from them
  ``meta/srwm_episodes.jsonl``, ``meta/srwm.json`` (splits, build summary naming every shard),
  ``meta/srwm_tasks.jsonl`` and ``provenance.mcap`` are written as the single build writes them;
- scenes: each part's ``meta/srwm_scenes/episode_<i>.npz`` under its merged episode number;
- ``negatives.parquet``: the cached per-task tables mapped through the merged episode map
  (``merge_tables``, the single build's own function, so rows keep its order).

All of it is written in ``<stage>/merged`` and renamed onto the output; then the stage is removed.
"""

from __future__ import annotations

import json
import os
import shutil
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from srwm.datasets import build_write
from srwm.datasets.build_plan import BuildError
from srwm.datasets.build_summary import build_summary, input_hashes
from srwm.datasets.provenance import write_provenance
from srwm.labeling.negatives import merge_tables
from srwm.labeling.sim.scene import read_scene, save_scene, scene_path


def _renumber(records: list[dict], offset: int) -> list[dict]:
    """A part's records with dataset episodes (and their scene paths) moved up by `offset`."""
    out = []
    for r in records:
        r = dict(r)
        if r["dataset_episode"] is not None:
            r["dataset_episode"] += offset
            if r.get("scene"):
                r["scene"] = str(scene_path(Path("."), r["dataset_episode"]))
        out.append(r)
    return out


def _copy_scenes(src_root: Path, dst_root: Path, records: list[dict], offset: int) -> None:
    """The part's scene files under their merged episode numbers (the file's own `dataset_episode` too)."""
    for r in records:
        if r["dataset_episode"] is None or not r.get("scene"):
            continue
        n = r["dataset_episode"]
        sc = read_scene(scene_path(src_root, n - offset))
        model = dict(model_xml=sc.model_xml, body_pos=sc.body_pos, body_quat=sc.body_quat)
        save_scene(scene_path(dst_root, n), model, sc.states, sc.ctrl, sc.warmstart, {**sc.info, "dataset_episode": n})


@contextmanager
def _typed_data_files(schema):
    """LeRobot 0.6.1's ``aggregate_data`` moves data files through pandas (``pd.read_parquet``, ``pd.concat``,
    ``pa.Table.from_pandas``). With ``datasets`` imported, pyarrow reads a multi-dimensional feature (our
    ``action.substeps`` and binding boxes, HF ``Array2D``) as HF's pandas extension dtype, which
    ``from_pandas`` refuses ("Did not pass numpy.dtype object") and ``pd.concat`` cannot compare. While
    aggregating, HF's array extension types are unregistered from pyarrow (pandas then sees plain nested
    lists), and the data-file writer casts each table back to the parts' own arrow schema (extension types
    and HF metadata included): the table the recording writer wrote. Both are restored afterwards."""
    import datasets.features.features as hff
    import lerobot.datasets.aggregate as agg
    import pyarrow as pa
    from lerobot.datasets.io_utils import write_table_one_row_group_per_episode

    def typed(df, path):
        write_table_one_row_group_per_episode(pa.Table.from_pandas(df, preserve_index=False)
                                              .select(schema.names).cast(schema), path)

    types = [hff.Array2DExtensionType, hff.Array3DExtensionType, hff.Array4DExtensionType, hff.Array5DExtensionType]
    for t in types:
        pa.unregister_extension_type(f"{t.__module__}.{t.__name__}")
    orig = agg.to_parquet_one_row_group_per_episode
    agg.to_parquet_one_row_group_per_episode = typed
    try:
        yield
    finally:
        agg.to_parquet_one_row_group_per_episode = orig
        for nd, t in enumerate(types, start=2):
            pa.register_extension_type(t(tuple(range(1, nd + 1)), "int64"))  # as `datasets` does at import


def read_episodes(root: Path):
    """LeRobot's ``io_utils.load_episodes`` (meta/episodes without its ``stats/`` columns, as a ``datasets.Dataset``)
    read with pyarrow into memory: the same rows, columns and features (``Features.from_arrow_schema`` of the
    parquet schema, as HF's parquet builder infers them). LeRobot's own reads every column through HF's
    parquet builder, which converts all of them (610 ``stats/`` columns of 627 in a smoke build) into an Arrow
    cache under ~/.cache/huggingface before dropping them: CPU seconds a part that the merge spent once for
    every part (``aggregate_datasets`` loads each part's metadata)."""
    import datasets
    import pyarrow as pa
    import pyarrow.parquet as pq

    paths = sorted((Path(root) / "meta" / "episodes").glob("*/*.parquet"))
    if not paths:
        raise FileNotFoundError(f"Provided directory does not contain any parquet file: {Path(root) / 'meta' / 'episodes'}")
    cols = [n for n in pq.read_schema(paths[0]).names if not n.startswith("stats/")]
    table = pa.concat_tables([pq.read_table(p, columns=cols) for p in paths])
    return datasets.Dataset(datasets.table.InMemoryTable(table))


@contextmanager
def _episodes_in_memory():
    """While aggregating, LeRobot's metadata reads each part's episodes with ``read_episodes``."""
    import lerobot.datasets.dataset_metadata as dm

    orig = dm.load_episodes
    dm.load_episodes = read_episodes
    try:
        yield
    finally:
        dm.load_episodes = orig


def recompute_stats(root: Path) -> None:
    """meta/stats.json from meta/episodes' per-episode statistics, folded in episode order the way
    ``LeRobotDatasetMetadata.save_episode`` folds them. Equal to the recording writer's to float32 round-off
    (it folds the float32 episode statistics it computed; these are their float64 copies on disk)."""
    import pyarrow.parquet as pq
    from lerobot.datasets.compute_stats import aggregate_stats
    from lerobot.datasets.io_utils import write_stats

    rows = [r for p in sorted((root / "meta" / "episodes").rglob("*.parquet")) for r in pq.read_table(p).to_pylist()]
    rows.sort(key=lambda r: r["episode_index"])
    stats = None
    for r in rows:
        ep: dict[str, dict] = {}
        for k, v in r.items():
            if k.startswith("stats/") and v is not None:
                _, feat, stat = k.split("/", 2)
                ep.setdefault(feat, {})[stat] = np.asarray(v)
        stats = ep if stats is None else aggregate_stats([stats, ep])
    if stats is not None:
        write_stats(stats, root)


def merge_parts(plan) -> Path:
    """Merge `plan`'s parts (``shards.BuildPlan``) into ``plan.out``. -> the output path."""
    from lerobot.datasets.aggregate import aggregate_datasets

    out, stage = Path(plan.out), Path(plan.stage)
    if out.exists():
        raise BuildError(f"{out} already exists")
    parts = plan.parts()
    missing = [name for name, _ in parts if not (plan.parts_dir / name / "records.json").exists()]
    if missing:
        raise BuildError(f"{stage}: parts {missing} were never written; nothing merged")
    if len(parts) == 1:  # one rank wrote everything: its part is the build
        root = plan.parts_dir / parts[0][0] / "dataset"
        if not root.exists():
            raise BuildError(f"{plan.m.path}: no episode to write (all dropped?)")
        os.replace(root, out)
        shutil.rmtree(stage)
        return out
    records, sources, offset = [], [], 0  # sources: (part dataset, its first merged episode, its records)
    for name, _ in parts:
        part = plan.parts_dir / name
        recs = _renumber(json.loads((part / "records.json").read_text()), offset)
        n = sum(r["dataset_episode"] is not None for r in recs)
        if n:
            sources.append((part / "dataset", offset, recs))
        records += recs
        offset += n
    if not sources:
        raise BuildError(f"{plan.m.path}: no episode to write (all dropped?)")
    roots = [src for src, _, _ in sources]
    merged = stage / "merged"
    shutil.rmtree(merged, ignore_errors=True)
    build_write.quiet_libav()
    import pyarrow.parquet as pq

    schema = pq.read_schema(next((roots[0] / "data").rglob("*.parquet")))
    with _typed_data_files(schema), _episodes_in_memory():
        aggregate_datasets([plan.repo_id] * len(roots), plan.repo_id, roots=roots, aggr_root=merged)
    for src, base, recs in sources:
        _copy_scenes(src, merged, recs, base)
    ep_map = {(r["episode"]["index"], r.get("window_index", 0)): (r["dataset_episode"], r["window"]["frame_start"])
              for r in records if r["dataset_episode"] is not None}
    neg = merge_tables([plan.cache / f"negatives_task_{j.task_index:04d}.parquet" for j in plan.jobs], ep_map,
                       merged / "negatives.parquet")
    parts_kept = sum(json.loads((root / "meta" / "srwm.json").read_text())["build"]["negatives"]["kept"]
                     for root in roots)
    if neg["kept"] != parts_kept:  # the parts and the merge read the same cache: a mismatch is a bug
        raise BuildError(f"{stage}: merged {neg['kept']} negatives, the parts hold {parts_kept}")
    recompute_stats(merged)
    build = {**build_summary(records, neg), **plan.build_info(plan.jobs)}
    hashes = input_hashes(plan.m, plan.jobs)
    build_write._write_meta(plan.m, plan.jobs, records, merged, plan.repo_id, hashes, build)
    write_provenance(merged / "provenance.mcap", plan.m, records, hashes, build)
    os.replace(merged, out)
    shutil.rmtree(stage)
    return out


__all__ = ["merge_parts", "read_episodes", "recompute_stats"]
