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
    out = dict(source_episodes=len(src),
                failed_source_episodes=sum(1 for r in src.values() if _source_failed(r)),
                retries=sum(r.get("retries", 0) for r in src.values()),
                retried_then_succeeded=sum(1 for r in src.values() if r.get("retries") and r.get("success")),
                failure_reasons=sorted({f["reason"] for r in src.values() for f in r.get("failures", [])}),
                failed_by_task=_failed_by_task(src.values()),
                negatives=negatives)
    rollouts = _handovers_by_task(src.values())
    if rollouts:  # only builds with policy rollouts carry the entry (earlier summaries read as they did)
        out["handovers_by_task"] = rollouts
    return out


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


def _handovers_by_task(src) -> list[dict]:
    """Per suite task with policy rollouts: every attempt (a failed one was retried under the next seed) with
    its hand-over -- how many were handed over, why, how many the policy itself solved, how many the expert
    recovered (finished after the hand-over) and how many it could not finish (never kept as positives)."""
    out: dict[tuple, dict] = {}
    for r in src:
        if r["episode"].get("source") != "policy_rollout":
            continue
        t = out.setdefault((r["suite"], r["task_id"]), dict(
            suite=r["suite"], task_id=r["task_id"], language=r["language"], episodes=0, kept=0, attempts=0,
            handovers=0, by_reason={}, policy_solved=0, recovered=0, failed=0, failure_reasons=set()))
        t["episodes"] += 1
        attempts = [(f.get("handover"), f["reason"]) for f in r.get("failures", [])]
        if not _source_failed(r):
            t["kept"] += 1
            attempts.append(((r.get("source_info") or {}).get("handover"), None))
        for h, reason in attempts:
            t["attempts"] += 1
            if h is not None:
                t["handovers"] += 1
                t["by_reason"][h["reason"]] = t["by_reason"].get(h["reason"], 0) + 1
                t["policy_solved"] += bool(h.get("policy_success"))
                t["recovered"] += bool(h.get("recovered"))
            if reason is not None:
                t["failed"] += 1
                t["failure_reasons"].add(reason)
    return [{**t, "by_reason": dict(sorted(t["by_reason"].items())), "failure_reasons": sorted(t["failure_reasons"])}
            for _, t in sorted(out.items())]


def input_hashes(m: Manifest, jobs) -> dict:
    return dict(
        manifest_file=sha256_file(m.path) if m.path else None,
        manifest=m.hash(),
        bddl={os.path.basename(j.bddl_path): sha256_file(j.bddl_path) for j in jobs},
        init_states={os.path.basename(j.init_states_path): sha256_file(j.init_states_path) for j in jobs
                     if j.init_states_path},
        hdf5={os.path.basename(p): sha256_file(m.resolve(p)) for p in m.hdf5.paths},
    )


