"""Registered table expectations (``data_manifests/tables/*.toml``): which runs fill which cell.

A table is never inferred from the records on disk: its spec names every row, every column, the run id of
every cell and the registered tasks, test inits and seeds. A cell's selection is resolved from the most
specific level that sets a field: row ``runs`` > row > column > table.

Kinds:
- ``success`` (Tables 1, 5, 6): each cell is the closed-loop success of one run/variant/rule on one suite;
- ``metrics`` (Tables 3, 4): columns read a validation metric (``source = "validation"``) or rollout success;
- ``cost`` (Table 7): parameter counts, memory and latency from cost records, mean ± std over repeats;
- ``ksweep``: Selected@K, Oracle@K, Regret@K and effective coverage for each K.
"""

from __future__ import annotations


from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from srwm.confio import check_keys, read_toml
from srwm.records.outcomes import MASK_CONDITIONS, RULES

ORACLE = "oracle"  # derived rule: max over fixed streams k < K per unit
KINDS = ("success", "metrics", "cost", "ksweep")
VALIDATION_METRICS = ("role_error", "shuffle_gap", "rank_acc", "binding_acc", "relation_auroc",
                      "phase_macro_f1", "fm_action_error")
COST_METRICS = ("params_total", "params_trainable", "peak_train_memory_gb", "train_step_ms", "generation_ms",
                "scoring_ms")
KSWEEP_METRICS = ("selected", "oracle", "regret", "effective")
_SELECT_FIELDS = ("variant", "rule", "candidate_id", "mask_condition", "K", "suite", "tasks", "inits", "seeds",
                  "split", "pick", "oracle_K")


_TABLE_KEYS = ("kind", "table", "title", "caption", "label_headers", "columns", "rows", "comparisons", "compare",
               "average", "ladder", "repeats", "bootstrap_resamples", "random_seed", *_SELECT_FIELDS)
_COLUMN_KEYS = ("id", "label", "source", "metric", "fmt", "scale", "lower_is_better", *_SELECT_FIELDS)
_ROW_KEYS = ("id", "label", "group", "run", "runs", *_SELECT_FIELDS)
_COMPARISON_KEYS = ("a", "b", "axis")


class SpecError(ValueError):
    """A table spec that cannot be read; the message names the file and the field."""


@dataclass(frozen=True)
class Selection:
    """What one cell reads: these runs' records with these fields, over these registered units."""

    runs: tuple[str, ...]
    variant: str | None
    rule: str | None
    candidate_id: int | None
    mask_condition: str
    K: int | None
    suites: tuple[str, ...]
    tasks: dict[str, tuple[int, ...]]  # suite -> registered task indices
    inits: dict[str, tuple[int, ...]]  # suite -> registered official init indices (every task of the suite)
    seeds: tuple[int, ...]
    split: str  # the split the records must be on: "test" for rollouts, "val" for validation metrics
    pick: str = "selected"  # validation row of a run: the one marked selected, or the last step
    oracle_K: int | None = None  # Oracle@K reads fixed streams k < K from records sampled at this K

    def task_inits(self, suite: str, task: int) -> tuple[int, ...]:
        return self.inits.get(f"{suite}/{task}", self.inits.get(suite, ()))

    def units(self) -> set[tuple[str, int, int, int]]:
        """The registered (suite, task, init, env seed) units of this cell."""
        return {(s, t, i, e) for s in self.suites for t in self.tasks.get(s, ()) for i in self.task_inits(s, t)
                for e in self.seeds}


@dataclass(frozen=True)
class ColumnSpec:
    id: str
    label: str
    source: str = "rollouts"  # rollouts | validation | costs
    metric: str = "success"
    fmt: str = "{:.1f}"
    scale: float = 1.0  # e.g. 100 for fractions shown in percent
    lower_is_better: bool = False
    fields: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class RowSpec:
    id: str
    label: tuple[str, ...]
    group: int
    runs: dict[str, tuple[str, ...]]  # column id, else column source, else "*" -> run ids
    fields: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class TableSpec:
    path: Path
    table: str
    kind: str
    title: str
    caption: str
    label_headers: tuple[str, ...]
    columns: tuple[ColumnSpec, ...]
    rows: tuple[RowSpec, ...]
    fields: dict[str, Any]
    compare: str = "column"  # cells compared (same units required): along a column, a row, or the whole table
    average: bool = False  # add an Average column (mean of the suite rates)
    # paired comparisons (axis, a, b): axis "rows" compares rows a and b in every column, "columns" compares
    # columns a and b in every row
    comparisons: tuple[tuple[str, str, str], ...] = ()
    ladder: tuple[str, ...] = ()  # row ids drawn as the Candidate 0 -> selector -> repair ladder
    repeats: int | None = None
    bootstrap_resamples: int = 9999
    random_seed: int = 0

    def row(self, row_id: str) -> RowSpec:
        for r in self.rows:
            if r.id == row_id:
                return r
        raise KeyError(row_id)

    def selection(self, row: RowSpec, col: ColumnSpec) -> Selection:
        """The resolved selection of cell (row, col)."""
        merged = {**self.fields, **col.fields, **row.fields}
        runs = row.runs.get(col.id, row.runs.get(col.source, row.runs.get("*", ())))
        suite = merged.get("suite")
        suites = tuple(suite) if isinstance(suite, list) else ((suite,) if suite else ())
        tasks_all, inits_all = merged.get("tasks", {}), merged.get("inits", {})
        tasks = _per_suite(tasks_all, suites)
        inits = _per_suite(inits_all, suites)  # "<suite>/<task>" keys override a suite's list for that task
        return Selection(runs=tuple(runs), variant=merged.get("variant"), rule=merged.get("rule"),
                         candidate_id=merged.get("candidate_id"),
                         mask_condition=merged.get("mask_condition", "none"), K=merged.get("K"),
                         suites=suites, tasks=tasks, inits=inits, seeds=tuple(merged.get("seeds", ())),
                         split=merged.get("split", "val" if col.source == "validation" else "test"),
                         pick=merged.get("pick", "selected"), oracle_K=merged.get("oracle_K"))


def _per_suite(v, suites: tuple[str, ...]) -> dict[str, tuple[int, ...]]:
    """A list (every suite) or a table keyed by suite (or "<suite>/<task>"), kept for ``suites``."""
    if isinstance(v, list):
        return {s: tuple(v) for s in suites}
    return {k: tuple(x) for k, x in v.items() if k.split("/")[0] in suites}


def _fields(where: str, d: dict) -> dict[str, Any]:
    out = {k: d[k] for k in _SELECT_FIELDS if k in d}
    if "rule" in out and out["rule"] not in (*RULES, ORACLE):
        raise SpecError(f"{where}.rule: {out['rule']!r} is not one of {', '.join((*RULES, ORACLE))}")
    if "mask_condition" in out and out["mask_condition"] not in MASK_CONDITIONS:
        raise SpecError(f"{where}.mask_condition: {out['mask_condition']!r} is not one of "
                        f"{', '.join(MASK_CONDITIONS)}")
    for k in ("K", "candidate_id", "oracle_K"):
        if k in out and not isinstance(out[k], int):
            raise SpecError(f"{where}.{k}: an integer is expected, got {out[k]!r}")
    for k in ("tasks", "inits"):
        v = out.get(k)
        if v is not None and not isinstance(v, (list, dict)):
            raise SpecError(f"{where}.{k}: a list or a suite -> list table is expected")
        for lst in (v.values() if isinstance(v, dict) else [v] if v is not None else []):
            if not isinstance(lst, list) or not all(isinstance(i, int) for i in lst):
                raise SpecError(f"{where}.{k}: lists of integers are expected")
            if len(set(lst)) != len(lst):
                raise SpecError(f"{where}.{k}: a registered list repeats an index")
    if "pick" in out and out["pick"] not in ("selected", "last"):
        raise SpecError(f"{where}.pick: {out['pick']!r} is not one of selected, last")
    if "split" in out and out["split"] not in ("train", "val", "test"):
        raise SpecError(f"{where}.split: {out['split']!r} is not one of train, val, test")
    if "seeds" in out and (not isinstance(out["seeds"], list) or len(set(out["seeds"])) != len(out["seeds"])):
        raise SpecError(f"{where}.seeds: a list of distinct integers is expected")
    return out


def _runs(where: str, row: dict) -> dict[str, tuple[str, ...]]:
    runs: dict[str, tuple[str, ...]] = {}
    if "run" in row:
        runs["*"] = (row["run"],) if isinstance(row["run"], str) else tuple(row["run"])
    for k, v in row.get("runs", {}).items():
        runs[k] = (v,) if isinstance(v, str) else tuple(v)
    for k, v in runs.items():
        if not v or not all(isinstance(r, str) and r for r in v):
            raise SpecError(f"{where}.runs.{k}: run ids (non-empty strings) are expected")
    if not runs:
        raise SpecError(f"{where}: names no run (set `run` or `runs`)")
    return runs


def table_spec_from_dict(data: dict, path: Path | str = "<dict>") -> TableSpec:
    """Validate a parsed spec (what ``load_table_spec`` reads from TOML)."""
    path = Path(path)

    def need(key: str, d: dict = data, where: str = ""):
        if key not in d:
            raise SpecError(f"{path}: {where}{key}: missing")
        return d[key]

    check_keys(data, _TABLE_KEYS, "table", str(path), SpecError)
    for key, allowed in (("columns", _COLUMN_KEYS), ("rows", _ROW_KEYS), ("comparisons", _COMPARISON_KEYS)):
        for i, entry in enumerate(data.get(key, [])):
            check_keys(entry, allowed, f"{key}[{i}]", str(path), SpecError)
    kind = need("kind")
    if kind not in KINDS:
        raise SpecError(f"{path}: kind: {kind!r} is not one of {', '.join(KINDS)}")
    columns = []
    for i, c in enumerate(data.get("columns", [])):
        where = f"{path}: columns[{i}]"
        source = c.get("source", "costs" if kind == "cost" else "rollouts")
        metric = c.get("metric", "success" if source == "rollouts" else None)
        allowed = {"rollouts": ("success", *KSWEEP_METRICS), "validation": VALIDATION_METRICS,
                   "costs": COST_METRICS}.get(source)
        if allowed is None:
            raise SpecError(f"{where}.source: {source!r} is not one of rollouts, validation, costs")
        if metric not in allowed:
            raise SpecError(f"{where}.metric: {metric!r} is not one of {', '.join(allowed)}")
        columns.append(ColumnSpec(id=need("id", c, f"columns[{i}]."), label=c.get("label", c["id"]),
                                  source=source, metric=metric, fmt=c.get("fmt", "{:.1f}"),
                                  scale=float(c.get("scale", 1.0)), lower_is_better=bool(c.get("lower_is_better")),
                                  fields=_fields(where, c)))
    if kind == "ksweep" and not columns:
        columns = [ColumnSpec(id=m, label=lab, metric=m, fields={"rule": ORACLE} if m in ("oracle",) else {})
                   for m, lab in zip(KSWEEP_METRICS, ("Selected@K", "Oracle@K", "Regret@K (pp)", "Eff. coverage"))]
    if not columns:
        raise SpecError(f"{path}: columns: at least one column is needed")
    if len({c.id for c in columns}) != len(columns):
        raise SpecError(f"{path}: columns: column ids repeat")
    rows = []
    for i, r in enumerate(need("rows")):
        where = f"{path}: rows[{i}]"
        label = r.get("label")
        label = (label,) if isinstance(label, str) else tuple(label or ())
        if not label:
            raise SpecError(f"{where}.label: missing")
        rid = r.get("id", " | ".join(label))
        rows.append(RowSpec(id=rid, label=label, group=int(r.get("group", 0)), runs=_runs(where, r),
                            fields=_fields(where, r)))
    if len({r.id for r in rows}) != len(rows):
        raise SpecError(f"{path}: rows: row ids repeat")
    headers = tuple(data.get("label_headers", ("",) * len(rows[0].label)))
    for i, r in enumerate(rows):
        if len(r.label) != len(headers):
            raise SpecError(f"{path}: rows[{i}].label: {len(r.label)} labels for {len(headers)} label_headers")
    comparisons = []
    for i, c in enumerate(data.get("comparisons", [])):
        a, b = need("a", c, f"comparisons[{i}]."), need("b", c, f"comparisons[{i}].")
        axis = c.get("axis", "rows")
        ids = {"rows": {r.id for r in rows}, "columns": {c.id for c in columns}}.get(axis)
        if ids is None:
            raise SpecError(f"{path}: comparisons[{i}].axis: {axis!r} is not one of rows, columns")
        for x in (a, b):
            if x not in ids:
                raise SpecError(f"{path}: comparisons[{i}]: no {axis[:-1]} {x!r}")
        comparisons.append((axis, a, b))
    compare = data.get("compare", "column")
    if compare not in ("column", "row", "table"):
        raise SpecError(f"{path}: compare: {compare!r} is not one of column, row, table")
    ladder = tuple(data.get("ladder", ()))
    for x in ladder:
        if x not in {r.id for r in rows}:
            raise SpecError(f"{path}: ladder: no row {x!r}")
    for i, r in enumerate(rows):
        if kind == "ksweep" and "K" not in r.fields:
            raise SpecError(f"{path}: rows[{i}].K: a K-sweep row needs its K")
    return TableSpec(path=path, table=str(need("table")), kind=kind, title=need("title"),
                     caption=data.get("caption", ""), label_headers=headers, columns=tuple(columns),
                     rows=tuple(rows), fields=_fields(f"{path}: (table)", data), compare=compare,
                     average=bool(data.get("average", False)), comparisons=tuple(comparisons), ladder=ladder,
                     repeats=data.get("repeats"), bootstrap_resamples=int(data.get("bootstrap_resamples", 9999)),
                     random_seed=int(data.get("random_seed", 0)))


def load_table_spec(path: Path | str) -> TableSpec:
    """Read a registered table spec (TOML); errors name the file and the field."""
    path = Path(path)
    return table_spec_from_dict(read_toml(path, "table spec", SpecError), path)


def default_spec_dir() -> Path:
    """``data_manifests/tables`` of the repository this package sits in."""
    return Path(__file__).resolve().parents[3] / "data_manifests" / "tables"
