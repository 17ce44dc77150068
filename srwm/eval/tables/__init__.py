"""srwm-tables: every paper table regenerated from raw run records, fail-closed and traceable.

``specs`` (registered expectations) -> ``store`` (records read) -> ``cells``/``build`` (values, checks)
-> ``stats`` (scipy) -> ``render`` (md/tex/csv/trace JSON) and ``figures`` (PNG). ``table1_for_runs`` is what the
main job calls to print the Table 1 of its own short evaluation.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

from srwm.atomic import atomic_write_text
from srwm.eval.tables.auto import table1_spec_from_manifests
from srwm.eval.tables.build import Table, build_table
from srwm.eval.tables.cells import Problem
from srwm.eval.tables.figures import figures_for
from srwm.eval.tables.render import to_csv, to_json, to_latex, to_markdown
from srwm.eval.tables.specs import SpecError, TableSpec, default_spec_dir, load_table_spec
from srwm.eval.tables.store import RecordStore, load_store

FORMATS = ("md", "tex", "csv")


class TableRefused(RuntimeError):
    """A table that fails closed. ``problems`` name table, cell and run; ``markdown`` is the marked partial table."""

    def __init__(self, table: Table, problems: list[Problem]):
        self.table, self.problems = table, problems
        self.markdown = to_markdown(table, partial=True)
        super().__init__(f"table {table.id} refused ({len(problems)} problem(s)):\n"
                         + "\n".join(f"  {p}" for p in problems))


def check(table: Table, partial: bool = False) -> Table:
    """``table`` if nothing refuses it (with ``partial``: nothing but missing cells), else ``TableRefused``."""
    refusals = table.refusals(partial)
    if refusals:
        raise TableRefused(table, refusals)
    return table


def write_outputs(table: Table, out_dir: Path | str, formats: Iterable[str] = FORMATS, partial: bool = False,
                  figures: bool = True) -> list[Path]:
    """Write the table in ``formats``, its ``.cells.json`` trace map and its PNGs under ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = f"table{table.id}"
    writers = {"md": lambda: to_markdown(table, partial), "tex": lambda: to_latex(table, partial),
               "csv": lambda: to_csv(table)}
    paths = []
    for fmt in formats:
        if fmt not in writers:
            raise ValueError(f"unknown format {fmt!r}; known: {', '.join(FORMATS)}")
        paths.append(_write_text(out_dir / f"{stem}.{fmt}", writers[fmt]()))
    paths.append(_write_text(out_dir / f"{stem}.cells.json", to_json(table)))
    if figures:
        paths += figures_for(table, out_dir)
    return paths


def _write_text(path: Path, text: str) -> Path:
    return atomic_write_text(path, text)


def table1_for_runs(run_dirs: Iterable[Path | str], spec: Path | str | TableSpec | None = None,
                    partial: bool = False, out_dir: Path | str | None = None) -> str:
    """Table 1 (Markdown) of the eval runs under ``run_dirs``.

    Without ``spec`` the expectation is built from the runs' own registered configs (their run manifests):
    one column per suite, one row per registered (variant, rule), plus Oracle@K when fixed streams were
    registered. Raises ``TableRefused`` (its message names table, cell and run) when a registered row has no
    records or any check fails; with ``partial`` missing cells are marked instead. ``out_dir`` also writes
    md/tex/csv, the cell trace JSON and the PNGs there.
    """
    run_dirs = [Path(d) for d in run_dirs]
    store = load_store(run_dirs)
    if spec is None:
        spec = table1_spec_from_manifests(store.manifests.values())
    elif not isinstance(spec, TableSpec):
        spec = load_table_spec(spec)
    table = check(build_table(spec, store), partial)
    if out_dir is not None:
        write_outputs(table, out_dir, partial=partial)
    return to_markdown(table, partial)


__all__ = ["FORMATS", "RecordStore", "SpecError", "Table", "TableRefused", "TableSpec", "build_table", "check",
           "default_spec_dir", "load_store", "load_table_spec", "table1_for_runs", "table1_spec_from_manifests",
           "write_outputs", "to_markdown", "to_latex", "to_csv", "to_json"]
