"""Tables from a registered spec and a record store: every cell, the checks across cells, the paired tests."""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import combinations

import numpy as np

from srwm.records import outcomes as R
from srwm.eval.tables.cells import PARTIAL_OK, Cell, Problem, check_runs, rollout_cell, select_rows
from srwm.eval.tables.specs import ColumnSpec, RowSpec, TableSpec
from srwm.eval.tables.stats import Paired, mean_std, paired_comparison, wilson
from srwm.eval.tables.store import RecordStore

AVERAGE = "average"


@dataclass
class Comparison:
    a: str
    b: str
    col: str
    result: Paired | None
    problem: str | None = None


@dataclass
class Table:
    spec: TableSpec
    columns: list[tuple[str, str]]  # (id, label)
    cells: dict[tuple[str, str], Cell]
    comparisons: list[Comparison] = field(default_factory=list)
    problems: list[Problem] = field(default_factory=list)  # all, cells' and cross-cell

    @property
    def id(self) -> str:
        return self.spec.table

    def refusals(self, partial: bool) -> list[Problem]:
        """What stops the table: everything, or with ``partial`` everything but missing cells."""
        return [p for p in self.problems if not (partial and p.kind in PARTIAL_OK)]

    def counts(self) -> dict[str, int]:
        units = {u for c in self.cells.values() for u in c.units if len(u) == 4}  # rollout units only
        runs = {r for c in self.cells.values() for r in c.runs}
        per_cell = [c.counts["rollouts"] for c in self.cells.values() if c.counts.get("rollouts")]
        return {"tasks": len({u[:2] for u in units}), "inits": len({u[:3] for u in units}),
                "seeds": len({u[3] for u in units}), "rollouts_min": min(per_cell, default=0),
                "rollouts_max": max(per_cell, default=0), "runs": len(runs)}


def _fmt_rate(cell: Cell, outcomes: dict) -> None:
    rate = wilson(sum(outcomes.values()), len(outcomes))
    cell.value = rate.pct
    cell.text = f"{rate.pct:.1f} [{rate.lo:.1f}, {rate.hi:.1f}]"
    cell.extra.update(successes=rate.successes, n=rate.n, lo=rate.lo, hi=rate.hi)


def _success_cell(spec: TableSpec, row: RowSpec, col: ColumnSpec, store: RecordStore) -> Cell:
    cell = Cell(spec.table, row.id, col.id)
    rollout_cell(cell, store, spec.selection(row, col))
    if not cell.problems and cell.outcomes:
        _fmt_rate(cell, cell.outcomes)
    return cell


def _validation_cell(spec: TableSpec, row: RowSpec, col: ColumnSpec, store: RecordStore) -> Cell:
    cell = Cell(spec.table, row.id, col.id)
    sel = spec.selection(row, col)
    runs = check_runs(cell, store, sel.runs, need_manifest=False)
    df = store.validation
    values, seeds, files, ckpts = [], {}, set(), set()
    for run in runs:
        g = df[(df.run_id == run) & (df.split == sel.split) & (df.mask_condition == sel.mask_condition)]
        if sel.variant:
            other = g[g.variant != sel.variant]
            if len(other):
                cell.problem(run, "mismatch", f"validation rows of variant {other.variant.iloc[0]!r}, "
                                              f"the spec expects {sel.variant!r}")
        if not len(g):
            cell.problem(run, "missing", f"no validation rows on split {sel.split!r} with mask "
                                         f"{sel.mask_condition!r}")
            continue
        pick = g[g.selected.astype(bool)] if sel.pick == "selected" else g[g.step == g.step.max()]
        if len(pick) != 1:
            cell.problem(run, "missing" if not len(pick) else "duplicated",
                         f"{len(pick)} validation rows marked selected (one is needed)")
            continue
        r = pick.iloc[0]
        v = r[col.metric]
        if v is None or (isinstance(v, float) and np.isnan(v)):
            cell.problem(run, "missing", f"{col.metric} is not recorded (step {r.step}, {r.record_file})")
            continue
        if int(r.seed) in seeds:
            cell.problem(run, "duplicated", f"seed {r.seed} is also run {seeds[int(r.seed)]!r}")
            continue
        seeds[int(r.seed)] = run
        values.append(float(v) * col.scale)
        files.add(r.record_file)
        if r.checkpoint_sha256:
            ckpts.add(r.checkpoint_sha256)
    if sel.seeds and not cell.problems and set(seeds) != set(sel.seeds):
        cell.problem(",".join(runs), "mismatch", f"runs cover training seeds {sorted(seeds)}, the spec registers "
                                                 f"{sorted(sel.seeds)}")
    cell.runs, cell.files, cell.checkpoints = tuple(runs), tuple(sorted(files)), tuple(sorted(ckpts))
    cell.counts = {"seeds": len(seeds)}
    cell.units = frozenset(("seed", s) for s in seeds)
    if values and not cell.problems:
        mean, std = mean_std(values)
        cell.value = mean
        cell.text = col.fmt.format(mean) + (f" ± {col.fmt.format(std)}" if std is not None else "")
        cell.extra.update(std=std, n_seeds=len(values), values=values)
    return cell


def _cost_cells(spec: TableSpec, store: RecordStore) -> dict[tuple[str, str], Cell]:
    cells: dict[tuple[str, str], Cell] = {}
    df = store.costs
    first_hw: tuple[str, str, str] | None = None  # (hardware, precision, row)
    first_proto: tuple[tuple, str] | None = None  # ((train batch, infer batch, warm-up, K), row)
    for row in spec.rows:
        probe = Cell(spec.table, row.id, "*")
        sel = spec.selection(row, spec.columns[0])
        runs = check_runs(probe, store, sel.runs, need_manifest=False)
        g = df[df.run_id.isin(runs)] if len(df) else df
        if sel.variant and len(g):
            g = g[g.variant == sel.variant]
        if runs and not len(g):
            probe.problem(runs[0], "missing", f"no cost records of variant {sel.variant!r}")
        if spec.repeats and len(g) and len(g) != spec.repeats:
            probe.problem(runs[0], "missing", f"{len(g)} repeats recorded, the spec registers {spec.repeats}")
        for hw, prec in set(zip(g.hardware, g.precision)):
            if first_hw is None:
                first_hw = (hw, prec, row.id)
            elif (hw, prec) != first_hw[:2]:
                probe.problem(",".join(runs), "hardware", f"measured on {hw} ({prec}) but row {first_hw[2]!r} "
                                                          f"on {first_hw[0]} ({first_hw[1]})")
        for proto in set(zip(g.train_batch_size, g.infer_batch_size, g.warmup_replans, g.K)):
            if first_proto is None:
                first_proto = (proto, row.id)
            elif proto != first_proto[0]:
                names = "train batch, infer batch, warm-up replans, K"
                probe.problem(",".join(runs), "mismatch", f"measured with ({names}) = {proto} but row "
                                                          f"{first_proto[1]!r} with {first_proto[0]}")
        for col in spec.columns:
            cell = Cell(spec.table, row.id, col.id, runs=tuple(runs), files=tuple(sorted(set(g.record_file))),
                        checkpoints=tuple(sorted({h for h in g.checkpoint_sha256 if h})) if len(g) else ())
            cell.problems = [Problem(p.table, cell.id, p.run, p.kind, p.message) for p in probe.problems]
            cell.counts = {"repeats": len(g)}
            cell.extra["hardware"] = sorted({f"{h} ({p})" for h, p in zip(g.hardware, g.precision)})
            vals = list(g[col.metric]) if len(g) else []
            present = [v for v in vals if v is not None and not (isinstance(v, float) and np.isnan(v))]
            if col.metric.startswith("params"):
                if len(set(present)) > 1:
                    cell.problem(",".join(runs), "mismatch", f"{col.metric} differs between repeats: {sorted(set(present))}")
                elif present and not cell.problems:
                    cell.value = float(present[0]) * col.scale
                    cell.text = col.fmt.format(cell.value)
            elif vals and not present and not cell.problems:
                cell.text, cell.extra["na"] = "n/a", True  # the model has no such part (e.g. no generator)
            elif len(present) != len(vals):
                cell.problem(",".join(runs), "missing", f"{col.metric} recorded in {len(present)} of {len(vals)} repeats")
            elif present and not cell.problems:
                mean, std = mean_std([float(v) * col.scale for v in present])
                cell.value = mean
                cell.text = col.fmt.format(mean) + (f" ± {col.fmt.format(std)}" if std is not None else "")
                cell.extra.update(std=std, n=len(present))
            cells[(row.id, col.id)] = cell
    return cells


def _ksweep_cells(spec: TableSpec, store: RecordStore) -> dict[tuple[str, str], Cell]:
    cells = {}
    by_id = {c.id: c for c in spec.columns}
    for row in spec.rows:
        sel_cell = _success_cell(spec, row, by_id["selected"], store)
        ora_cell = _success_cell(spec, row, by_id["oracle"], store)
        cells[(row.id, "selected")], cells[(row.id, "oracle")] = sel_cell, ora_cell
        reg = Cell(spec.table, row.id, "regret", runs=tuple(sorted(set(sel_cell.runs) | set(ora_cell.runs))),
                   checkpoints=tuple(sorted(set(sel_cell.checkpoints) | set(ora_cell.checkpoints))),
                   files=tuple(sorted(set(sel_cell.files) | set(ora_cell.files))), counts=dict(sel_cell.counts),
                   units=sel_cell.units)
        if sel_cell.ok and ora_cell.ok and set(sel_cell.outcomes) == set(ora_cell.outcomes):
            p = paired_comparison(ora_cell.outcomes, sel_cell.outcomes, n_resamples=spec.bootstrap_resamples,
                                  seed=spec.random_seed)
            reg.value, reg.text = p.diff_pp, f"{p.diff_pp:.1f} [{p.lo:.1f}, {p.hi:.1f}]"
            reg.extra.update(lo=p.lo, hi=p.hi)
        else:
            reg.problem(None, "missing", "Regret@K needs both Selected@K and Oracle@K on the same units")
        cells[(row.id, "regret")] = reg
        eff = Cell(spec.table, row.id, "effective", runs=sel_cell.runs, files=sel_cell.files,
                   checkpoints=sel_cell.checkpoints, counts=dict(sel_cell.counts))
        sel = spec.selection(row, by_id["selected"])
        df = store.rollouts
        if sel_cell.ok:
            vals = select_rows(df, sel, list(sel_cell.runs)).effective_candidates  # Selected@K's rows
            if vals.notna().all():
                eff.value = float(vals.mean())
                eff.text = f"{eff.value:.2f}"
            else:
                eff.text, eff.extra["na"] = "n/a", True
        else:
            eff.problem(None, "missing", "needs the Selected@K rollouts")
        cells[(row.id, "effective")] = eff
    return cells


def _cross_checks(spec: TableSpec, cells: dict[tuple[str, str], Cell]) -> None:
    """Compared cells must share units and candidate noise; repair vs resampling the call budget."""
    groups: dict[str, list[Cell]] = {}
    for (rid, cid), c in cells.items():
        # rollout cells: their registered units; validation cells: the training seeds they did average over
        rollout = len(next(iter(c.units), ())) == 4
        if not c.units or cid in (AVERAGE, "regret", "effective") or (c.problems and not rollout):
            continue
        key = {"column": cid, "row": rid, "table": "*"}[spec.compare]
        groups.setdefault(key, []).append(c)
    for group in groups.values():
        for a, b in combinations(group, 2):
            if a.units != b.units:
                only = sorted(a.units ^ b.units)[:3]
                b.problem(",".join(b.runs), "mismatch", f"compared with [{a.id}] (runs {', '.join(a.runs)}) on "
                                                        f"different inits/seeds, e.g. {only}")
            elif a.variant == b.variant and a.noise and b.noise:
                # same variant, same K: the same candidate streams (different K sample different sets)
                diff = [u for u in a.outcomes if a.noise.get(u) and b.noise.get(u)
                        and len(a.noise[u]) == len(b.noise[u]) and a.noise[u] != b.noise[u]]
                if diff:
                    b.problem(",".join(b.runs), "mismatch", f"candidate noise seeds differ from [{a.id}] on "
                                                            f"{len(diff)} rollouts, e.g. {diff[0]}")
            rules = {a.rule, b.rule}
            if (rules == {R.FULL_RESAMPLING, R.SUFFIX_REPAIR} and a.variant == b.variant and a.budgets and b.budgets
                    and a.budgets != b.budgets):  # same base model: matched maximum generation calls
                b.problem(",".join(b.runs), "budget", f"call budget {sorted(b.budgets)} vs {sorted(a.budgets)} "
                                                      f"of [{a.id}]: repair and resampling need the same budget")


def build_table(spec: TableSpec, store: RecordStore) -> Table:
    """Every cell of ``spec`` from ``store``; problems collected, nothing raised."""
    cells: dict[tuple[str, str], Cell] = {}
    columns = [(c.id, c.label) for c in spec.columns]
    if spec.kind == "cost":
        cells = _cost_cells(spec, store)
    elif spec.kind == "ksweep":
        cells = _ksweep_cells(spec, store)
    else:
        for row in spec.rows:
            for col in spec.columns:
                build = _validation_cell if col.source == "validation" else _success_cell
                cells[(row.id, col.id)] = build(spec, row, col, store)
    _cross_checks(spec, cells)
    if spec.average:
        columns.append((AVERAGE, "Average"))
        for row in spec.rows:
            parts = [cells[(row.id, c.id)] for c in spec.columns]
            avg = Cell(spec.table, row.id, AVERAGE, runs=tuple(sorted({r for p in parts for r in p.runs})),
                       checkpoints=tuple(sorted({h for p in parts for h in p.checkpoints})),
                       files=tuple(sorted({f for p in parts for f in p.files})))
            if all(p.ok for p in parts):
                avg.value = float(np.mean([p.value for p in parts]))
                avg.text = f"{avg.value:.1f}"
                avg.extra["of"] = [p.col for p in parts]
            else:
                avg.problem(None, "missing", "needs every column of its row (missing: "
                                             f"{', '.join(p.col for p in parts if not p.ok)})")
            cells[(row.id, AVERAGE)] = avg
    table = Table(spec, columns, cells)
    for axis, a, b in spec.comparisons:
        pairs = ([((a, c.id), (b, c.id)) for c in spec.columns] if axis == "rows" else
                 [((r.id, a), (r.id, b)) for r in spec.rows])
        for ka, kb in pairs:
            ca, cb = cells.get(ka), cells.get(kb)
            where = ka[1] if axis == "rows" else ka[0]
            if ca and cb and ca.ok and cb.ok and set(ca.outcomes) == set(cb.outcomes):
                table.comparisons.append(Comparison(ca.id, cb.id, where, paired_comparison(
                    ca.outcomes, cb.outcomes, n_resamples=spec.bootstrap_resamples, seed=spec.random_seed)))
            else:
                table.comparisons.append(Comparison(f"{ka[0]} / {ka[1]}", f"{kb[0]} / {kb[1]}", where, None,
                                                    "a cell is missing or refused"))
    seen = set()
    for c in cells.values():
        for p in c.problems:
            if c.col == AVERAGE and p.kind == "missing":
                continue  # an average is missing because a column is: that column says why
            if (p.kind, p.run, p.message, p.cell) not in seen:
                seen.add((p.kind, p.run, p.message, p.cell))
                table.problems.append(p)
    return table
