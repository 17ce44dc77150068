"""``srwm-tables RUNS_DIR... [--out DIR] [--format md,tex,csv] [--tables 1,3,4,5,6,7,k-sweep] [--partial]``.

Every requested table is built from its registered spec (``data_manifests/tables/*.toml``, or ``--specs DIR``)
and the records under RUNS_DIR. A table that fails any check is refused: exit 2, each reason on stderr naming
table, cell and run, nothing written for it. ``--partial`` prints and writes tables with missing cells marked
(every other check still refuses). ``--from-runs`` builds Table 1 from the runs' own registered configs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from srwm.records.outcomes import RecordError
from srwm.eval.tables import (FORMATS, SpecError, TableRefused, build_table, check, default_spec_dir, load_store,
                              load_table_spec, table1_spec_from_manifests, to_markdown, write_outputs)

TABLE_IDS = ("1", "3", "4", "5", "6", "7", "k-sweep")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="srwm-tables", description=__doc__.split("\n\n")[1])
    p.add_argument("runs", nargs="+", type=Path, help="run directories holding records (searched recursively)")
    p.add_argument("--out", type=Path, default=Path("outputs/tables"), help="output directory")
    p.add_argument("--format", default="md,tex,csv", help="comma list of md, tex, csv")
    p.add_argument("--tables", default=None, help=f"comma list of {', '.join(TABLE_IDS)} (default: every spec)")
    p.add_argument("--specs", type=Path, default=None, help="table spec directory (default data_manifests/tables)")
    p.add_argument("--partial", action="store_true", help="show tables with missing cells marked")
    p.add_argument("--from-runs", action="store_true",
                   help="Table 1 from the runs' registered configs (run manifests) instead of a spec file")
    p.add_argument("--no-figures", action="store_true", help="skip the PNGs")
    p.add_argument("--quiet", action="store_true", help="do not print the Markdown")
    return p


def _specs(spec_dir: Path, wanted: list[str] | None) -> list:
    if not spec_dir.is_dir():
        raise SpecError(f"{spec_dir}: no table spec directory")
    specs = [load_table_spec(p) for p in sorted(spec_dir.glob("*.toml"))]
    by_id = {}
    for s in specs:
        if s.table in by_id:
            raise SpecError(f"{s.path}: table {s.table!r} is also registered in {by_id[s.table].path}")
        by_id[s.table] = s
    if wanted is None:
        return specs
    missing = [t for t in wanted if t not in by_id]
    if missing:
        raise SpecError(f"{spec_dir}: no registered spec for table(s) {', '.join(missing)} "
                        f"(registered: {', '.join(sorted(by_id))})")
    return [by_id[t] for t in wanted]


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    formats = [f for f in args.format.split(",") if f]
    bad = [f for f in formats if f not in FORMATS]
    if bad:
        print(f"srwm-tables: unknown format(s) {', '.join(bad)}; known: {', '.join(FORMATS)}", file=sys.stderr)
        return 2
    wanted = [t.strip() for t in args.tables.split(",")] if args.tables else None
    try:
        store = load_store(args.runs)
        if args.from_runs:
            if wanted not in (None, ["1"]):
                raise SpecError("--from-runs builds Table 1 only")
            specs = [table1_spec_from_manifests(store.manifests.values())]
        else:
            specs = _specs(args.specs or default_spec_dir(), wanted)
    except (RecordError, SpecError, ValueError) as e:
        print(f"srwm-tables: {e}", file=sys.stderr)
        return 2
    status = 0
    for spec in specs:
        table = build_table(spec, store)
        try:
            check(table, args.partial)
        except TableRefused as e:
            print(f"srwm-tables: {e}", file=sys.stderr)
            status = 2
            continue
        paths = write_outputs(table, args.out, formats, partial=args.partial, figures=not args.no_figures)
        if not args.quiet:
            print(to_markdown(table, args.partial))
        gaps = [p for p in table.problems if p.kind == "missing"]
        note = f" ({len(gaps)} missing-cell reason(s) marked)" if gaps else ""
        print(f"table {table.id}: wrote {', '.join(p.name for p in paths)} to {args.out}{note}", file=sys.stderr)
    return status


if __name__ == "__main__":
    sys.exit(main())
