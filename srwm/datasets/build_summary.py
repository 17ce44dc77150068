"""What a build dropped, retried and hashed: the summary ``inspect`` and the provenance read."""

from __future__ import annotations

import os

from srwm.confio import sha256_file
from srwm.datasets.manifest import Manifest


def build_summary(records: list[dict], negatives: dict) -> dict:
    """What the build dropped and retried (for `inspect` and the provenance)."""
    src = {}
    for r in records:  # one entry per source episode (its windows share the record's episode)
        src.setdefault(r["episode"]["index"], r)
    return dict(source_episodes=len(src),
                failed_source_episodes=sum(1 for r in src.values() if _source_failed(r)),
                retries=sum(r.get("retries", 0) for r in src.values()),
                retried_then_succeeded=sum(1 for r in src.values() if r.get("retries") and r.get("success")),
                failure_reasons=sorted({f["reason"] for r in src.values() for f in r.get("failures", [])}),
                failed_by_task=_failed_by_task(src.values()),
                negatives=negatives)


def _source_failed(r: dict) -> bool:
    """A source episode that produced nothing (dropped before any step was kept)."""
    return bool(r.get("dropped")) and not r.get("steps")


def _failed_by_task(src) -> list[dict]:
    """Per suite task with a dropped source episode: how many of its source episodes were dropped, and why."""
    out: dict[tuple, dict] = {}
    for r in src:
        t = out.setdefault((r["suite"], r["task_id"]), dict(suite=r["suite"], task_id=r["task_id"],
                                                            language=r["language"], failed=0, of=0, reasons=set()))
        t["of"] += 1
        if _source_failed(r):
            t["failed"] += 1
            t["reasons"].update(f["reason"] for f in r.get("failures", []))
    return [{**t, "reasons": sorted(t["reasons"])} for _, t in sorted(out.items()) if t["failed"]]


def input_hashes(m: Manifest, jobs) -> dict:
    return dict(
        manifest_file=sha256_file(m.path) if m.path else None,
        manifest=m.hash(),
        bddl={os.path.basename(j.bddl_path): sha256_file(j.bddl_path) for j in jobs},
        init_states={os.path.basename(j.init_states_path): sha256_file(j.init_states_path) for j in jobs
                     if j.init_states_path},
        hdf5={os.path.basename(p): sha256_file(m.resolve(p)) for p in m.hdf5.paths},
    )


