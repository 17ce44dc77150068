"""Metadata, splits and statistics of a built srwm dataset, as `srwm.datasets.windows` reads them.

meta/info.json, meta/srwm.json and meta/srwm_episodes.jsonl (`read_meta`), the recorded time
base H / J checked against the model's (`check_time_base`), LeRobot's episode splits
(`split_episodes`), the frame-table columns a window reads (`read_columns`) and LeRobot's
per-episode statistics aggregated into the norm stats that travel with a checkpoint. `cfg` is
the `srwm.datasets.windows.WindowConfig` (this module sits below it and does not import it).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from srwm.timebase import TimeBase, TimeBaseError


class WindowError(ValueError):
    pass


SCALAR_LABELS = ("active_leaf", "contact", "grasp", "conjunction", "phase", "phase_valid")
LEAF_LABELS = ("predicate", "establish", "preserve", "fixture_state", "fixture_joint")


def read_meta(root: Path) -> dict:
    """meta/info.json, meta/srwm.json, meta/srwm_episodes.jsonl of a built srwm dataset."""
    m = root / "meta"
    out = {}
    for key, name in (("info", "info.json"), ("srwm", "srwm.json")):
        try:
            out[key] = json.loads((m / name).read_text())
        except FileNotFoundError:
            raise WindowError(f"{root}: no meta/{name} (not an srwm-label dataset?)") from None
    try:
        out["episodes"] = [json.loads(l) for l in (m / "srwm_episodes.jsonl").read_text().splitlines() if l.strip()]
    except FileNotFoundError:
        raise WindowError(f"{root}: no meta/srwm_episodes.jsonl (not an srwm-label dataset?)") from None
    if "stride" not in out["srwm"] or "cameras" not in out["srwm"]:
        raise WindowError(f"{root}: meta/srwm.json records no 'stride' / 'cameras'")
    return out


def check_time_base(root: Path, meta: dict, cfg) -> TimeBase:
    """The dataset's time base (``TimeBase.of_dataset``), refused unless the model config's H and J match
    and a segment is a whole number of stored frames."""
    try:
        tb, where = TimeBase.of_dataset(root, meta["srwm"])
    except TimeBaseError as e:
        raise WindowError(str(e)) from None
    if (tb.chunk, tb.segments) != (cfg.chunk_len, cfg.num_segments):
        raise WindowError(f"{root}: dataset H={tb.chunk}, J={tb.segments} control steps ({where}) != model config "
                          f"H={cfg.chunk_len}, J={cfg.num_segments}; rebuild the dataset or use a matching config")
    stride = int(meta["srwm"]["stride"])
    if cfg.segment_len % stride:
        raise WindowError(f"{root}: segment of {cfg.segment_len} control steps is not a whole number of "
                          f"stored frames (stride {stride})")
    if int(meta["srwm"].get("max_leaves", cfg.max_leaves)) != cfg.max_leaves:
        raise WindowError(f"{root}: max_leaves {meta['srwm']['max_leaves']} != model config {cfg.max_leaves}")
    return tb



def _ranges(spec) -> list[int]:
    """LeRobot split value ("0:40", "0:10,20:30" or a list of them) -> episode indices."""
    out = []
    for part in ([spec] if isinstance(spec, str) else list(spec)):
        for r in str(part).split(","):
            a, _, b = r.strip().partition(":")
            out += list(range(int(a), int(b))) if b else [int(a)]
    return out


def split_episodes(root: Path, info: dict, split: str) -> list[int]:
    splits = info.get("splits") or {"train": f"0:{info['total_episodes']}"}
    try:
        sets = {k: set(_ranges(v)) for k, v in splits.items()}
    except ValueError:
        raise WindowError(f"{root}: meta/info.json splits are not episode ranges: {splits}") from None
    mine = sets.get(split, set())
    for k, v in sets.items():
        if k != split and mine & v:
            raise WindowError(f"{root}: episodes {sorted(mine & v)[:5]} are in both splits {split!r} and {k!r}")
    return sorted(mine)


def read_columns(root: Path, ds, cams: list[str]) -> dict[str, np.ndarray]:
    """The frame table's columns a window reads, as numpy ((N, 1) squeezed to (N,))."""
    names = ["index", "episode_index", "frame_index", "task_index", "observation.state", "action.substeps"]
    for k in SCALAR_LABELS + LEAF_LABELS:
        names += [f"label.{k}", f"mask.{k}"]
    for cam in cams:
        for role in ("target", "goal"):
            for g in ("box", "center"):
                names += [f"label.{role}_{g}.{cam}", f"mask.{role}_{g}.{cam}"]
    from srwm.datasets.schema import frame_columns

    have = ds.hf_dataset.column_names
    if "mask.action" in have:  # optional: older builds mark positives in the episode records
        names.append("mask.action")
    missing = [n for n in names if n not in have]
    if missing:
        raise WindowError(f"{root}: the frame table has no feature {missing[0]!r} (missing: {missing})")
    out = {}
    for n, v in frame_columns(ds.hf_dataset, names).items():
        if v.ndim == 2 and v.shape[1] == 1:
            v = v[:, 0]
        out[n] = v.astype(np.float32) if v.dtype == np.float64 else v
    return out


def episode_stats(root: Path, episodes: list[int]) -> list[dict]:
    """LeRobot's per-episode statistics (meta/episodes/*.parquet) of the action substeps and state."""
    import pyarrow.parquet as pq

    want, out = set(episodes), []
    feats = ("action.substeps", "observation.state")
    for f in sorted((root / "meta" / "episodes").rglob("*.parquet")):
        t = pq.read_table(f)
        for r in t.to_pylist():
            if r["episode_index"] not in want:
                continue
            st = {}
            for feat in feats:
                try:
                    st[feat] = {s: np.asarray(r[f"stats/{feat}/{s}"], np.float64).reshape(-1)
                                for s in ("min", "max", "mean", "std", "count")}
                except KeyError:
                    raise WindowError(f"{f}: no per-episode statistics of {feat!r}") from None
            out.append(st)
    if len(out) != len(want):
        raise WindowError(f"{root}: per-episode statistics found for {len(out)} of {len(want)} episodes")
    return out


def aggregate_norm_stats(parts: list[list[dict]]) -> dict:
    """Count-weighted statistics over all episodes -> {"action", "observation.state"} of {mean, std, min, max} lists."""
    from lerobot.datasets.compute_stats import aggregate_stats

    agg = aggregate_stats([s for p in parts for s in p])
    return {name: {s: [float(x) for x in agg[feat][s]] for s in ("mean", "std", "min", "max")}
            for name, feat in (("action", "action.substeps"), ("observation.state", "observation.state"))}
