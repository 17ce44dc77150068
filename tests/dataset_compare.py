"""What "the same dataset" means for two builds of one manifest (a sharded build against the single-process one).

``differences(a, b)`` -> a list of readable differences (empty when equal):
- every data column, frame for frame (labels, masks, actions, states, sim states, indices, timestamps), exactly;
- every camera frame as LeRobot decodes it, within codec error (``image_tol``, on [0, 1] floats);
- ``meta/episodes`` (lengths, tasks, frame ranges, per-episode statistics), ``meta/tasks``, ``info.json``;
- ``meta/stats.json`` to float32 round-off (LeRobot's writer folds float32 episode statistics, the merge their
  float64 copies in ``meta/episodes``);
- srwm's meta: ``srwm.json`` (without the build's ``executor`` entry: ranks and workers differ by design),
  ``srwm_tasks.jsonl``, ``srwm_episodes.jsonl``, every scene file, ``negatives.parquet`` (row for row, outcomes
  included) and ``provenance.mcap`` (its episode messages, its provenance record, its shards).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

# video-file layout: where an episode's frames sit inside the (re-packed) mp4 files
_LAYOUT = ("videos/", "data/chunk_index", "data/file_index", "meta/episodes/")


def _data(root: Path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    t = pa.concat_tables([pq.read_table(p) for p in sorted((root / "data").rglob("*.parquet"))])
    return t.sort_by("index")


def _episodes(root: Path) -> list[dict]:
    import pyarrow.parquet as pq

    rows = [r for p in sorted((root / "meta" / "episodes").rglob("*.parquet")) for r in pq.read_table(p).to_pylist()]
    return sorted(rows, key=lambda r: r["episode_index"])


def _jsonl(p: Path) -> list[dict]:
    return [json.loads(line) for line in p.read_text().splitlines()]


def _close(a, b, rtol=1e-6) -> bool:
    return np.allclose(np.asarray(a, float), np.asarray(b, float), rtol=rtol, atol=1e-12)


def _compare_frames(a: Path, b: Path, image_tol: float, out: list[str]) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    da, db = LeRobotDataset("srwm/a", root=a), LeRobotDataset("srwm/b", root=b)
    if (da.num_episodes, da.num_frames) != (db.num_episodes, db.num_frames):
        out.append(f"episodes/frames {da.num_episodes}/{da.num_frames} != {db.num_episodes}/{db.num_frames}")
        return
    worst = 0.0
    for i in range(da.num_frames):
        fa, fb = da[i], db[i]
        for k in da.meta.camera_keys:
            worst = max(worst, float((fa[k] - fb[k]).abs().max()))
    if worst > image_tol:
        out.append(f"camera frames differ by up to {worst:.4f} > {image_tol}")


def _compare_meta(a: Path, b: Path, out: list[str]) -> None:
    ia, ib = (json.loads((r / "meta" / "info.json").read_text()) for r in (a, b))
    if ia != ib:
        keys = sorted(k for k in ia.keys() | ib.keys() if ia.get(k) != ib.get(k))
        out.append(f"info.json differs in {keys}")
    ea, eb = _episodes(a), _episodes(b)
    if len(ea) != len(eb):
        out.append(f"meta/episodes: {len(ea)} != {len(eb)} rows")
    for ra, rb in zip(ea, eb):
        for k in ra.keys() | rb.keys():
            if k.startswith(_LAYOUT):
                continue
            va, vb = ra.get(k), rb.get(k)
            if va != vb and not (k.startswith("stats/") and va is not None and vb is not None and _close(va, vb)):
                out.append(f"meta/episodes episode {ra['episode_index']}: {k} {va} != {vb}")
    sa, sb = (json.loads((r / "meta" / "stats.json").read_text()) for r in (a, b))
    if sa.keys() != sb.keys():
        out.append(f"stats.json features {sorted(sa.keys() ^ sb.keys())}")
    for f in sa.keys() & sb.keys():
        for st in sa[f].keys() | sb[f].keys():
            if st not in sa[f] or st not in sb[f] or not _close(sa[f][st], sb[f][st]):
                out.append(f"stats.json {f}.{st} differs")


def _compare_srwm(a: Path, b: Path, out: list[str]) -> None:
    import pyarrow.parquet as pq

    from srwm.datasets.provenance import read_provenance
    from srwm.labeling.sim.scene import load_episode_scene

    ja, jb = (json.loads((r / "meta" / "srwm.json").read_text()) for r in (a, b))
    for j in (ja, jb):
        j["build"].pop("executor", None)
    if ja != jb:
        out.append(f"srwm.json differs in {sorted(k for k in ja.keys() | jb.keys() if ja.get(k) != jb.get(k))}")
    if _jsonl(a / "meta" / "srwm_tasks.jsonl") != _jsonl(b / "meta" / "srwm_tasks.jsonl"):
        out.append("srwm_tasks.jsonl differs")
    # an episode's generation wall time ("seconds") is the one value two runs of one build never share
    ea, eb = ([{k: v for k, v in r.items() if k != "seconds"} for r in _jsonl(x / "meta" / "srwm_episodes.jsonl")]
              for x in (a, b))
    if ea != eb:
        out.append("srwm_episodes.jsonl differs")
    na, nb = (pq.read_table(r / "negatives.parquet") for r in (a, b))
    if not na.equals(nb):
        out.append(f"negatives.parquet differs ({na.num_rows} / {nb.num_rows} rows)")
    for e in range(len(_episodes(a))):
        sa, sb = load_episode_scene(a, e), load_episode_scene(b, e)
        same = sa.info == sb.info and sa.model_xml == sb.model_xml and all(
            np.array_equal(getattr(sa, k), getattr(sb, k)) for k in ("body_pos", "body_quat", "states", "ctrl",
                                                                      "warmstart"))
        if not same:
            out.append(f"scene of episode {e} differs")
    pa_, pb = (read_provenance(r / "provenance.mcap") for r in (a, b))
    if pa_["episodes"] != pb["episodes"]:
        out.append("provenance episode messages differ")
    for rec in ("srwm.provenance", "srwm.shards"):
        if pa_["metadata"].get(rec) != pb["metadata"].get(rec):
            out.append(f"provenance record {rec} differs")


def differences(a: Path, b: Path, image_tol: float = 0.02) -> list[str]:
    a, b = Path(a), Path(b)
    out: list[str] = []
    ta, tb = _data(a), _data(b)
    if ta.schema.names != tb.schema.names:
        out.append(f"data columns {ta.schema.names} != {tb.schema.names}")
    else:
        out += [f"data column {c} differs" for c in ta.schema.names if not ta.column(c).equals(tb.column(c))]
    _compare_frames(a, b, image_tol, out)
    _compare_meta(a, b, out)
    _compare_srwm(a, b, out)
    return out
