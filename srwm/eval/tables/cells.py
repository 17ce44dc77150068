"""One cell from the records: select a cell's rows, check them fail-closed, and keep where they came from.

Every check that can refuse a cell is here, as a ``Problem`` naming table, cell and run:

- ``missing``      an expected run, rollout, stream, repeat or metric has no record, or the run's manifest names a
                   failed shard of the cell (only this kind may be shown as a marked gap with ``--partial``);
- ``duplicated``   a run whose manifest, rollouts, validation rows or cost repeats appear more than once;
- ``test-selected`` a checkpoint, threshold or fixed id chosen on test inits (or a best fixed id whose
                   selection split is not recorded);
- ``unregistered`` test rollouts on units that the table spec or the run's manifest did not register, or on
                   sampled placements instead of the official init states;
- ``mismatch``     compared cells on different inits/seeds/noise seeds, or records that disagree with the
                   run's manifest (checkpoint hash) or with each other (parameter counts);
- ``budget``       more generation calls than the registered budget, or compared repair/resampling rows under
                   different budgets;
- ``hardware``     mixed hardware or precision within Table 7.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import pandas as pd

from srwm.records import outcomes as R
from srwm.eval.tables.specs import ORACLE, Selection
from srwm.eval.tables.store import RecordStore

PARTIAL_OK = ("missing",)


@dataclass(frozen=True)
class Problem:
    table: str
    cell: str
    run: str | None
    kind: str
    message: str

    def __str__(self) -> str:
        run = f", run {self.run!r}" if self.run else ""
        return f"table {self.table}, cell [{self.cell}]{run}: {self.kind}: {self.message}"


@dataclass
class Cell:
    """A computed cell: value (None when refused or missing), its text and what it came from."""

    table: str
    row: str
    col: str
    value: float | None = None
    text: str = ""
    extra: dict[str, Any] = field(default_factory=dict)  # lo/hi/std/n... for the CSV and the trace map
    runs: tuple[str, ...] = ()
    checkpoints: tuple[str, ...] = ()
    files: tuple[str, ...] = ()
    counts: dict[str, int] = field(default_factory=dict)  # tasks, inits, seeds, rollouts
    outcomes: dict[tuple, bool] = field(default_factory=dict)  # unit -> success (rollout cells)
    noise: dict[tuple, tuple] = field(default_factory=dict)  # unit -> candidate noise seeds
    units: frozenset = frozenset()  # the registered units this cell is compared on
    variant: str | None = None
    rule: str | None = None
    budgets: frozenset = frozenset()
    problems: list[Problem] = field(default_factory=list)

    @property
    def id(self) -> str:
        return f"{self.row} / {self.col}"

    def problem(self, run: str | None, kind: str, message: str) -> None:
        self.problems.append(Problem(self.table, self.id, run, kind, message))

    @property
    def ok(self) -> bool:
        return not self.problems and self.value is not None


def _units_text(units, limit: int = 4) -> str:
    units = sorted(units)
    shown = ", ".join(f"{s} task {t} init {i} seed {e}" for s, t, i, e in units[:limit])
    return shown + (f" and {len(units) - limit} more" if len(units) > limit else "")


def _units(df: pd.DataFrame) -> list[tuple[str, int, int, int]]:
    """(suite, task, init, env seed) of each row."""
    return [(s, int(t), int(i), int(e)) for s, t, i, e in zip(df.suite, df.task_index, df.init_index, df.env_seed)]


def check_runs(cell: Cell, store: RecordStore, runs: tuple[str, ...], need_manifest: bool) -> list[str]:
    """The runs of a cell that exist and are not duplicated; problems for the others."""
    good = []
    if not runs:
        cell.problem(None, "missing", "the table spec names no run for this cell")
    known = store.known_runs()
    for run in runs:
        if run not in known:
            roots = ", ".join(map(str, store.roots)) or "(no run dirs)"
            cell.problem(run, "missing", f"no records of this run under {roots}")
            continue
        if run in store.duplicates:
            for d in store.duplicates[run]:
                cell.problem(run, "duplicated", d)
            continue
        if need_manifest and run not in store.manifests:
            cell.problem(run, "missing", "the run has records but no run_manifest.json (its registration)")
            continue
        good.append(run)
    return good


def select_rows(df: pd.DataFrame, sel: Selection, runs: list[str]) -> pd.DataFrame:
    # validation rollouts (split "val", sampled placements) may sit in the same run dir: a test table reads
    # only split "test"; whether those are all on official inits is checked after
    m = (df.run_id.isin(runs) & (df.mask_condition == sel.mask_condition) & df.suite.isin(sel.suites)
         & (df.split == sel.split))
    if sel.variant:
        m &= df.variant == sel.variant
    if sel.rule == ORACLE:
        k_rec = sel.oracle_K or sel.K
        m &= df.rule.isin([R.FIXED, R.CANDIDATE0])
        if k_rec is not None:
            m &= df.K == k_rec
        ids = df.candidate_id.where(df.rule != R.CANDIDATE0, 0)
        m &= ids.notna() & (ids < (sel.K or 0))
    else:
        m &= df.rule == sel.rule
        if sel.K is not None:
            m &= df.K == sel.K
        if sel.candidate_id is not None:
            m &= df.candidate_id == sel.candidate_id
    return df[m]


def _check_rollout_rows(cell: Cell, store: RecordStore, sel: Selection, rows: pd.DataFrame) -> None:
    registered = sel.units()
    for run, g in rows.groupby("run_id"):
        wrong = g[(g.init_kind != "official") & (sel.split == "test")]
        if len(wrong):
            r = wrong.iloc[0]
            cell.problem(run, "unregistered", f"{len(wrong)} test rollout(s) on {r.init_kind} placements, not the "
                                              f"official init states (e.g. task {r.task_index} init "
                                              f"{r.init_index}, {r.record_file})")
        for col in ("checkpoint_selection_split", "threshold_selection_split", "fixed_id_selection_split"):
            bad = g[g[col] == "test"]
            if len(bad):
                what = col.removesuffix("_selection_split").replace("_", " ")
                cell.problem(run, "test-selected", f"its {what} was selected on test inits ({col}='test' in "
                                                   f"{bad.record_file.iloc[0]})")
        if sel.rule == R.BEST_FIXED and g.fixed_id_selection_split.isna().any():
            cell.problem(run, "test-selected", "best fixed id without a recorded selection split "
                                               "(fixed_id_selection_split is null)")
        over = g[(g.call_budget > 0) & (g.generation_calls > g.call_budget * g.replans)]
        if len(over):
            r = over.iloc[0]
            cell.problem(run, "budget", f"{len(over)} rollout(s) exceed the registered budget of {r.call_budget} "
                                        f"calls per replan (e.g. {r.generation_calls} calls in {r.replans} replans, "
                                        f"task {r.task_index} init {r.init_index})")
        man = store.manifests[run][0]
        for variant, sha in g.groupby("variant").checkpoint_sha256.unique().items():
            reg = man.checkpoints.get(variant)
            if reg is not None and any(s != reg for s in sha):
                cell.problem(run, "mismatch", f"records of variant {variant!r} carry checkpoint "
                                              f"{', '.join(s[:12] for s in sha)} but the manifest registered {reg[:12]}")
        units = set(_units(g))
        extra = {u for u in units if u not in registered}
        if extra:
            cell.problem(run, "unregistered", f"rollouts on units the table spec does not register: "
                                              f"{_units_text(extra)}")
        if man.init_indices:
            unreg = {u for u in units if u[2] not in man.init_indices.get(str(u[1]), [])}
            if unreg:
                cell.problem(run, "unregistered", f"rollouts on inits the run's manifest did not register: "
                                                  f"{_units_text(unreg)}")


_STREAMS = (R.CANDIDATE0, R.FIXED)  # what Oracle@K and the derived best fixed rows are read from


def failed_shards(cell: Cell, man: R.RunManifest, sel: Selection) -> None:
    """A ``missing`` problem for each shard the run's manifest names as failed that holds rollouts of this cell
    (its variant, a task of the cell's suite, one of its rules; a failed finishing step: every cell): srwm-eval
    gave up on it, so the cell's records are incomplete until a relaunch (``srwm-eval run --resume``) finishes it."""
    want = {sel.rule} | (set(_STREAMS) if sel.rule in (ORACLE, R.BEST_FIXED) else set())
    for f in man.failed_shards:
        rules = {r.split(":")[0] for r in f.get("rules", ())}
        if f.get("checkpoint") is not None and not (
                (sel.variant is None or f.get("variant") in (None, sel.variant))
                and man.suite in sel.suites and f.get("task") in sel.tasks.get(man.suite, ())
                and (not rules or rules & want)):
            continue
        what = (f"{f['checkpoint']} task {f['task']} inits {f['inits'][0]}-{f['inits'][-1]}, "
                if f.get("checkpoint") is not None else "")
        tries = f"after {f['attempts']} attempt(s)" if f["attempts"] is not None else "never finished"
        cell.problem(man.run_id, "missing", f"the run's manifest names failed shard {f['shard']} ({what}{f['stage']} "
                                            f"stage), {tries}: {f['reason']}; rerun it with srwm-eval run --resume")


def rollout_cell(cell: Cell, store: RecordStore, sel: Selection) -> None:
    """Fill ``cell.outcomes`` (unit -> success) from the rollouts of ``sel``; problems for whatever is wrong."""
    cell.variant, cell.rule = sel.variant, sel.rule
    cell.units = frozenset(sel.units())
    for s in sel.suites:
        if not sel.tasks.get(s) or not all(sel.task_inits(s, t) for t in sel.tasks[s]):
            cell.problem(None, "missing", f"the table spec registers no tasks or inits for suite {s!r}")
    if not sel.seeds:
        cell.problem(None, "missing", "the table spec registers no env seeds")
    if not sel.suites:
        cell.problem(None, "missing", "the table spec names no suite for this cell")
    runs = check_runs(cell, store, sel.runs, need_manifest=True)
    if not runs or cell.problems:
        return
    for run in runs:
        failed_shards(cell, store.manifests[run][0], sel)
    df = store.rollouts
    rows = select_rows(df, sel, runs) if len(df) else df
    for run in runs:
        if not (rows.run_id == run).any():
            cell.problem(run, "missing", f"no rollouts with variant={sel.variant}, rule={sel.rule}, K={sel.K}, "
                                         f"mask={sel.mask_condition}, split={sel.split}, suite in {list(sel.suites)}")
    if not len(rows):
        return
    _check_rollout_rows(cell, store, sel, rows)
    cell.runs = tuple(sorted(set(rows.run_id)))
    cell.checkpoints = tuple(sorted(set(rows.checkpoint_sha256)))
    cell.files = tuple(sorted(set(rows.record_file)))
    cell.budgets = frozenset(int(b) for b in rows.call_budget)
    outcomes: dict[tuple, bool] = {}
    if sel.rule == ORACLE:
        streams: dict[tuple, dict[int, bool]] = {}
        for u, rule, cid, y, noise in zip(_units(rows), rows.rule, rows.candidate_id, rows.success,
                                          rows.candidate_noise_seeds):
            k = 0 if rule == R.CANDIDATE0 else int(cid)
            if rule == R.CANDIDATE0 and k in streams.get(u, {}):
                continue  # fixed stream 0 recorded too: it is the same stream
            streams.setdefault(u, {})[k] = bool(y)
            cell.noise[u] = tuple(noise)
        short: dict[tuple[int, ...], list[tuple]] = {}  # lacking streams -> units (one line per set, not per unit)
        for u, s in streams.items():
            lacking = tuple(k for k in range(sel.K) if k not in s)
            if lacking:
                short.setdefault(lacking, []).append(u)
            else:
                outcomes[u] = any(s.values())
        for lacking, us in sorted(short.items()):
            cell.problem(cell.runs[0], "missing", f"Oracle@{sel.K} lacks fixed stream(s) {list(lacking)} on "
                                                  f"{len(us)} unit(s): {_units_text(us)}")
    else:
        for u, y, noise in zip(_units(rows), rows.success, rows.candidate_noise_seeds):
            outcomes[u] = bool(y)
            cell.noise[u] = tuple(noise)
    lacking = cell.units - set(outcomes)
    if lacking:
        cell.problem(",".join(cell.runs), "missing", f"{len(lacking)} of {len(cell.units)} registered rollouts "
                                                     f"have no record: {_units_text(lacking)}")
    cell.outcomes = {u: v for u, v in outcomes.items() if u in cell.units}
    cell.counts = {"tasks": len({u[:2] for u in cell.units}), "inits": len({u[:3] for u in cell.units}),
                   "seeds": len({u[3] for u in cell.units}), "rollouts": len(cell.units)}
