"""Table 1 of what some eval runs registered, when no table spec file is given (the main job's short run).

The expectation comes from each run's ``run_manifest.json`` -- what srwm-eval registered from the run config
before the run (suite, tasks, test inits per task, env seeds, rules, K, checkpoints) -- never from the
rollout files found beside it, so a rollout that did not happen is reported missing, not silently dropped.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

from srwm.records import outcomes as R
from srwm.eval.tables.specs import ORACLE, TableSpec, table_spec_from_dict

GENERATORS = {"srwm": "SR-WM role-conditioned FM", "lewm_fm": "LeWM latent + FM",
              "instance_slots_fm": "Instance slots + FM", "lerobot_diffusion": "LeRobot Diffusion Policy",
              "lerobot_act": "LeRobot ACT"}
RULE_LABELS = {R.CANDIDATE0: "Candidate 0", R.RANDOM: "Random@{K}", R.BEST_FIXED: "Best fixed ID (validation)",
               R.SELECTOR: "Semantic selector", R.FULL_RESAMPLING: "+ full resampling",
               R.SUFFIX_REPAIR: "+ suffix repair", ORACLE: "Oracle@{K}"}
SELECTOR_LABELS = {"lewm_fm": "Monolithic selector", "instance_slots_fm": "Instance-slot selector"}
SUITE_LABELS = {"libero_object": "Object", "libero_spatial": "Spatial", "libero_goal": "Goal",
                "libero_10": "LIBERO-10", "libero_90": "LIBERO-90"}
RULE_ORDER = (R.CANDIDATE0, R.RANDOM, R.BEST_FIXED, R.SELECTOR, R.FULL_RESAMPLING, R.SUFFIX_REPAIR, ORACLE)


def _main_k(ks: tuple[int, ...]) -> int:
    return 4 if 4 in ks else ks[0]


def table1_spec_from_manifests(manifests: Iterable[tuple[R.RunManifest, Path]]) -> TableSpec:
    """A Table 1 spec with one column per registered suite and one row per registered (variant, rule)."""
    manifests = [(m, p) for m, p in manifests if m.kind == "eval"]
    if not manifests:
        raise ValueError("no eval run manifest (run_manifest.json with kind 'eval') under the given run dirs")
    by_suite: dict[str, tuple[R.RunManifest, Path]] = {}  # the first run of each suite (its units)
    by_cell: dict[tuple[str, str], tuple[R.RunManifest, Path]] = {}  # (suite, variant) -> run
    for m, p in manifests:
        if not m.suite:
            raise ValueError(f"{p}: suite: the manifest registers no suite")
        if not m.K or not m.tasks or not m.env_seeds or not m.rules or not m.checkpoints:
            raise ValueError(f"{p}: the manifest must register K, tasks, env_seeds, rules and checkpoints")
        by_suite.setdefault(m.suite, (m, p))
        for v in m.checkpoints:
            if (m.suite, v) in by_cell:
                other = by_cell[(m.suite, v)]
                raise ValueError(f"{p}: variant {v!r} on {m.suite!r} is also run {other[0].run_id!r} ({other[1]}); "
                                 f"give one run per (suite, variant)")
            by_cell[(m.suite, v)] = (m, p)
    first = manifests[0][0]
    K = _main_k(first.K)
    rows = []
    variants = sorted({v for _, v in by_cell}, key=lambda v: (v == "srwm", v))
    for group, variant in enumerate(variants):
        mine = [m for (s, v), (m, _) in by_cell.items() if v == variant]
        registered = {r for m in mine for r in m.rules}
        rules = [r for r in RULE_ORDER if r in registered or (r == ORACLE and R.FIXED in registered)]
        for rule in rules:
            label = SELECTOR_LABELS.get(variant, RULE_LABELS[rule]) if rule == R.SELECTOR else RULE_LABELS[rule]
            rows.append({"label": [GENERATORS.get(variant, variant), label.format(K=K)], "variant": variant,
                         "rule": rule, "group": group + (len(variants) if rule == ORACLE else 0),
                         "runs": {s: by_cell[(s, variant)][0].run_id for s in by_suite if (s, variant) in by_cell}})
    rows.sort(key=lambda r: r["group"])
    inits = {}
    for s, (m, _) in by_suite.items():
        for t in m.tasks:
            inits[f"{s}/{t}"] = list(m.init_indices.get(str(t), []))
    for (s, v), (m, p) in by_cell.items():
        ref = by_suite[s][0]
        if (m.tasks, m.init_indices, m.env_seeds) != (ref.tasks, ref.init_indices, ref.env_seeds):
            raise ValueError(f"{p}: run {m.run_id!r} registers other tasks/inits/env seeds than run {ref.run_id!r} "
                             f"on {s!r}; compared rows must share them")
    ids = {" | ".join(r["label"]): r for r in rows}
    rid = {(r["variant"], r["rule"]): i for i, r in ids.items()}
    comparisons = [{"a": rid[(v, a)], "b": rid[(v, b)]} for v in variants
                   for a, b in ((R.SELECTOR, R.RANDOM), (R.SELECTOR, R.CANDIDATE0),
                                (R.SUFFIX_REPAIR, R.CANDIDATE0), (R.SUFFIX_REPAIR, R.RANDOM),
                                (R.SUFFIX_REPAIR, R.FULL_RESAMPLING), (ORACLE, R.CANDIDATE0))
                   if (v, a) in rid and (v, b) in rid]
    # generation and coverage across generators on the same (task, init, seed): SR-WM vs each baseline
    comparisons += [{"a": rid[("srwm", r)], "b": rid[(v, r)]} for v in variants if v != "srwm"
                    for r in (R.CANDIDATE0, ORACLE) if ("srwm", r) in rid and (v, r) in rid]
    data = {"table": "1", "kind": "success", "title": "Rollout success (%) by generator and decision rule",
            "caption": "From the runs' registered configs " + ", ".join(str(p) for _, p in manifests) + ".",
            "label_headers": ["Generator / State", "Decision Rule"], "K": K,
            "mask_condition": first.mask_conditions[0] if first.mask_conditions else "none",
            "suite": None, "seeds": list(first.env_seeds),
            "tasks": {s: list(m.tasks) for s, (m, _) in by_suite.items()}, "inits": inits,
            "columns": [{"id": s, "label": SUITE_LABELS.get(s, s), "suite": s} for s in by_suite],
            "average": len(by_suite) > 1, "rows": rows, "comparisons": comparisons,
            "ladder": [rid[("srwm", r)] for r in (R.CANDIDATE0, R.SELECTOR, R.SUFFIX_REPAIR) if ("srwm", r) in rid]}
    data = {k: v for k, v in data.items() if v is not None}
    return table_spec_from_dict(data, manifests[0][1].parent / "<registered run config>")
