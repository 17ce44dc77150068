"""Stage 0 of a build (``writer.build_dataset``): every task of a manifest resolved and checked (BDDL
parse, fixture joints, init-state indices, stored demos) into TaskJobs of EpisodeJobs, before anything
is written."""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from srwm.datasets import schema
from srwm.datasets.manifest import Manifest
from srwm.datasets.sources import SourceUnavailable, make_source
from srwm.labeling.bddl import parse_bddl
from srwm.labeling.fixtures import resolve_fixture_joints
from srwm.labeling.sim.env import (
    TaskRef,
    init_states_for_bddl,
    load_init_states,
    task_ref,
)
from srwm.labeling.sources.hdf5 import DemoFormatError, read_demo_file
from srwm.labeling.taskspec import TaskSpec


class BuildError(RuntimeError):
    pass


@dataclass
class EpisodeJob:
    index: int  # global, in manifest order
    init_index: int | None  # official init-state index / demo index; None for a sampled placement
    split: str
    seed: int  # the episode's RNG seed (action noise, deviations; env.seed before an official init)
    k: int  # repeat of this init state / placement seed
    demo: tuple[str, str] | None = None  # source "hdf5": (file, demo group name)
    placement: str = "official"  # "sampled" | "official" | "demo"
    placement_seed: int | None = None  # sampled: LIBERO's sampler seed (after retries: the one used)
    source: str = "expert"  # the source adapter of this episode (the manifest's, or "deviation")
    attempt: int = 0  # retries before this one (sampled placements: seed + RETRY_SEED_STRIDE * attempt)
    variant: int = 0  # running count of this source's episodes in the manifest (deviation kinds cycle by it)


@dataclass
class TaskJob:
    task_index: int
    suite: str | None
    task_id: int | None
    bddl_path: str
    init_states_path: str
    language: str  # the benchmark's task language (`task.language`): the frames' `task`
    spec_json: str
    episodes: list[EpisodeJob] = field(default_factory=list)
    bddl_language: str = ""  # the BDDL's own (:language ...)

    @property
    def spec(self):
        return TaskSpec.from_json(self.spec_json)


def _load_init_states(path: str) -> np.ndarray:
    if path.endswith(".npz"):
        with np.load(path) as z:
            return np.asarray(z["states"], dtype=np.float64)
    return load_init_states(TaskRef("", 0, "", path, ""))


def plan_build(m: Manifest, policy=None) -> list[TaskJob]:
    """Resolve and check every task (BDDL parse, fixture joints, init-state indices). `policy`: the policy
    driver of a `policy_rollout` manifest (``sources.make_source``)."""
    try:
        make_source(m, policy=policy)  # an unavailable source fails here, before anything is written
    except SourceUnavailable as e:
        raise BuildError(str(e)) from None
    refs = []
    for sel in m.tasks:
        if sel.suite is not None:
            for i in sel.indices:
                try:
                    r = task_ref(sel.suite, i)
                except (KeyError, IndexError) as e:
                    raise BuildError(f"{m.path}: no task {i} in suite {sel.suite!r} ({e})") from None
                refs.append((sel.suite, i, r.bddl_path, r.init_states_path, r.language))
        else:
            bddl = m.resolve(sel.bddl)
            init = m.resolve(sel.init_states) if sel.init_states else None
            if init is None:
                try:
                    init = init_states_for_bddl(bddl)
                except FileNotFoundError as e:
                    if m.source != "hdf5" and m.placement != "sampled":  # demos / samplers need none
                        raise BuildError(f"{m.path}: {e}; give tasks.init_states") from None
                    init = ""
            refs.append((None, None, bddl, init, None))
    demos = _demo_files(m, [r[2] for r in refs]) if m.source == "hdf5" else {}
    jobs, ep = [], 0
    per_source: dict[str, int] = {}
    for ti, (suite, tid, bddl, init, language) in enumerate(refs):
        spec = resolve_fixture_joints(parse_bddl(bddl))  # raises UnsupportedPredicate / BDDLError
        if spec.n_leaves > schema.MAX_LEAVES:
            raise BuildError(f"{bddl}: {spec.n_leaves} goal leaves > schema MAX_LEAVES={schema.MAX_LEAVES}")
        job = TaskJob(ti, suite, tid, bddl, init, language or spec.language, spec.to_json(),
                      bddl_language=spec.language)
        if m.source == "hdf5":
            for path, names in demos.get(ti, []):
                for split, i in m.init_splits():
                    if not 0 <= i < len(names):
                        raise BuildError(f"{m.path}: demo index {i} ({split}) out of range: {path} has "
                                         f"{len(names)} demos")
                    job.episodes.append(EpisodeJob(ep, i, split, m.seed + 1000 * ep, 0, demo=(path, names[i]),
                                                   placement="demo", source="hdf5"))
                    ep += 1
            jobs.append(job)
            continue
        n_init = len(_load_init_states(init)) if init else 0
        if m.placement == "official" or m.splits.test:
            for split, i in ([(s, i) for s, i in m.init_splits()] if m.placement == "official" else []) + \
                    [("test", i) for i in m.splits.test]:
                if not 0 <= i < n_init:
                    raise BuildError(f"{m.path}: init index {i} ({split}) out of range: {init} has {n_init}")
        pools = [(split, i, m.source) for split, i in m.init_splits()]
        pools += [(m.deviation.split, s, "deviation") for s in m.deviation.seeds]
        for split, i, source in pools:
            sampled = m.placement == "sampled" or source == "deviation" and m.source != "deviation"
            for k in range(m.episodes.per_init):
                job.episodes.append(EpisodeJob(
                    ep, None if sampled else i, split, m.seed + 1000 * ep + k, k,
                    placement="sampled" if sampled else "official", placement_seed=i if sampled else None,
                    source=source, variant=per_source.get(source, 0)))
                per_source[source] = per_source.get(source, 0) + 1
                ep += 1
        jobs.append(job)
    return jobs


def _demo_files(m: Manifest, bddls: list[str]) -> dict[int, list[tuple[str, list[str]]]]:
    """task index -> [(hdf5 path, demo names in order)], matched by the file's BDDL name."""
    by_name = {}
    for ti, b in enumerate(bddls):
        by_name.setdefault(os.path.basename(b), ti)
    out: dict[int, list] = {}
    for p in map(m.resolve, m.hdf5.paths):
        try:
            f = read_demo_file(p, load_obs=False)
        except DemoFormatError as e:
            raise BuildError(f"{m.path}: {e}") from None
        name = os.path.basename(f.bddl_file_name or "")
        if name not in by_name:
            raise BuildError(f"{m.path}: {p} records BDDL {name or '(none)'!r}, which is no task of the "
                             f"manifest ({', '.join(sorted(by_name))})")
        out.setdefault(by_name[name], []).append((p, [e.name for e in f.episodes]))
    for ti, b in enumerate(bddls):
        if ti not in out:
            raise BuildError(f"{m.path}: no [hdf5] file records the BDDL of task {ti} ({os.path.basename(b)})")
    return out


