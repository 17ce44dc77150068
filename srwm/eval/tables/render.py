"""A built table as Markdown (terminal-readable), LaTeX (booktabs), CSV (one row per cell) and its trace map."""

from __future__ import annotations

import csv
import io
import json
import re

from srwm.eval.tables.build import AVERAGE, Table


def _n(k: int, noun: str) -> str:
    return f"{k} {noun}{'' if k == 1 else 's'}"


def meaning(table: Table) -> str:
    """What every number and ± of the table means, with the counts it rests on (caption text)."""
    spec, n = table.spec, table.counts()
    if spec.kind == "cost":
        reps = max((c.counts.get("repeats", 0) for c in table.cells.values()), default=0)
        hw = sorted({f for c in table.cells.values() for f in c.extra.get("hardware", [])})
        return (f"Mean ± sample std over {reps} repetitions per model ({n['runs']} runs){'; ' + ', '.join(hw) if hw else ''}; "
                "parameters counted from the checkpoint; n/a: the model has no such part.")
    if spec.kind == "metrics" and all(c.source == "validation" for c in spec.columns):
        seeds = max((c.counts.get("seeds", 0) for c in table.cells.values()), default=0)
        return f"Mean ± sample std (ddof 1) over {seeds} training seeds per row ({n['runs']} runs), validation split."
    lo, hi = n["rollouts_min"], n["rollouts_max"]
    per_cell = f"{lo}" if lo == hi else f"{lo}-{hi}"
    text = (f"Success in % over rollouts, [lo, hi]: 95% Wilson interval per cell; {_n(n['tasks'], 'task')}, "
            f"{_n(n['inits'], '(task, init) pair')}, {_n(n['seeds'], 'env seed')}, {per_cell} rollouts per cell "
            f"(Oracle@K: per (task, init, seed), any of K fixed streams), {_n(n['runs'], 'run')}.")
    if spec.kind == "metrics":
        seeds = max((c.counts.get("seeds", 0) for c in table.cells.values() if "n_seeds" in c.extra), default=0)
        text += f" Validation metrics: mean ± sample std over {seeds} training seeds."
    if spec.kind == "ksweep":
        text += " Regret@K = Oracle@K - Selected@K in points, [lo, hi]: 95% paired bootstrap over (task, init)."
    if spec.average:
        text += " Average: mean of the column rates."
    return text


def _notes(table: Table, partial: bool) -> tuple[dict[tuple[str, str], str], list[str]]:
    """Cell text (a footnote mark where a cell has no value) and the footnotes; cells failing for the same
    reasons share one footnote that names them all."""
    texts, keys, cells_of = {}, {}, {}
    for key, cell in table.cells.items():
        if cell.text and not cell.problems:
            texts[key] = cell.text
            continue
        reasons = tuple(dict.fromkeys((p.run, p.kind, p.message) for p in cell.problems)) or ((None, "missing", "no value"),)
        n = keys.setdefault(reasons, len(keys) + 1)
        cells_of.setdefault(n, []).append(cell.id)
        texts[key] = f"MISSING [{n}]" if partial else f"REFUSED [{n}]"
    notes = []
    for reasons, n in keys.items():
        why = "; ".join(f"{f'run {r!r}: ' if r else ''}{k}: {m}" for r, k, m in reasons)
        notes.append(f"table {table.id}, cell(s) {', '.join(f'[{c}]' for c in cells_of[n])}: {why}")
    return texts, notes


def comparison_lines(table: Table) -> list[str]:
    out = []
    for c in table.comparisons:
        if c.result is None:
            out.append(f"[{c.a}] vs [{c.b}]: not computed ({c.problem})")
            continue
        r = c.result
        out.append(f"[{c.a}] - [{c.b}]: {r.diff_pp:+.1f} pp, 95% paired bootstrap [{r.lo:+.1f}, "
                   f"{r.hi:+.1f}] over {r.n_groups} (task, init) groups / {r.n_units} rollouts; Newcombe paired "
                   f"Wilson [{r.w_lo:+.1f}, {r.w_hi:+.1f}]; exact McNemar "
                   f"p = {r.p_mcnemar:.3g} (discordant {r.n10} vs {r.n01})")
    return out


def _grid(table: Table, texts: dict) -> tuple[list[str], list[list[str]], list[int]]:
    spec = table.spec
    header = [*spec.label_headers, *(label for _, label in table.columns)]
    rows, groups = [], []
    for r in spec.rows:
        rows.append([*r.label, *(texts.get((r.id, cid), "") for cid, _ in table.columns)])
        groups.append(r.group)
    return header, rows, groups


def to_markdown(table: Table, partial: bool = False) -> str:
    texts, notes = _notes(table, partial)
    header, rows, _ = _grid(table, texts)
    widths = [max(len(x) for x in col) for col in zip(header, *rows)]
    nlab = len(table.spec.label_headers)

    def line(cells):
        return "| " + " | ".join(c.ljust(w) if i < nlab else c.rjust(w)
                                 for i, (c, w) in enumerate(zip(cells, widths))) + " |"

    sep = "|" + "|".join(("-" * (w + 1) + ":" if i >= nlab else "-" * (w + 2)) for i, w in enumerate(widths)) + "|"
    out = [f"**Table {table.id}: {table.spec.title}**", "", line(header), sep, *map(line, rows), ""]
    out.append(" ".join(x for x in (table.spec.caption, meaning(table)) if x))
    comps = comparison_lines(table)
    if comps:
        out += ["", "Paired comparisons (same inits, seeds and candidate noise):", *(f"- {c}" for c in comps)]
    if notes:
        out += ["", *(f"[{i}] {n}" for i, n in enumerate(notes, 1))]
    return "\n".join(out) + "\n"


_TEX = {"&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_", "{": r"\{", "}": r"\}",
        "~": r"\textasciitilde{}", "^": r"\textasciicircum{}", "\\": r"\textbackslash{}",
        "±": r"$\pm$", "→": r"$\rightarrow$", "≥": r"$\geq$", "δ": r"$\delta$"}


def tex_escape(s: str) -> str:
    return re.sub("|".join(map(re.escape, _TEX)), lambda m: _TEX[m.group()], str(s))


def to_latex(table: Table, partial: bool = False) -> str:
    texts, notes = _notes(table, partial)
    header, rows, groups = _grid(table, texts)
    nlab = len(table.spec.label_headers)
    cols = "l" * nlab + "c" * (len(header) - nlab)
    caption = " ".join(x for x in (table.spec.title + ".", table.spec.caption, meaning(table)) if x)
    out = [r"% srwm-tables; needs \usepackage{booktabs}", r"\begin{table}[t]", r"\centering", rf"\caption{{{tex_escape(caption)}}}",
           rf"\label{{tab:srwm-{re.sub('[^A-Za-z0-9-]', '-', table.id)}}}", r"\small",
           rf"\begin{{tabular}}{{{cols}}}", r"\toprule",
           " & ".join(rf"\textbf{{{tex_escape(h)}}}" for h in header) + r" \\", r"\midrule"]
    prev = groups[0] if groups else 0
    for row, g in zip(rows, groups):
        if g != prev:
            out.append(r"\midrule")
            prev = g
        out.append(" & ".join(tex_escape(c) for c in row) + r" \\")
    out += [r"\bottomrule", r"\end{tabular}"]
    if notes:
        out.append(r"\par\footnotesize " + " ".join(f"[{i}] {tex_escape(n)}" for i, n in enumerate(notes, 1)))
    out.append(r"\end{table}")
    return "\n".join(out) + "\n"


def to_csv(table: Table) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["table", "row", *table.spec.label_headers, "column", "value", "text", "lo", "hi", "std", "n",
                "tasks", "inits", "seeds", "rollouts", "runs", "checkpoints", "problems"])
    labels = dict(table.columns)
    for r in table.spec.rows:
        for cid, _ in table.columns:
            c = table.cells[(r.id, cid)]
            w.writerow([table.id, r.id, *r.label, labels[cid], "" if c.value is None else f"{c.value:.6g}", c.text,
                        c.extra.get("lo", ""), c.extra.get("hi", ""), c.extra.get("std", "") or "",
                        c.extra.get("n", c.extra.get("n_seeds", "")), c.counts.get("tasks", ""),
                        c.counts.get("inits", ""), c.counts.get("seeds", ""), c.counts.get("rollouts", ""),
                        ";".join(c.runs), ";".join(c.checkpoints), " | ".join(str(p) for p in c.problems)])
    return buf.getvalue()


def trace_map(table: Table) -> dict:
    """Every cell -> the run ids, checkpoint hashes and record files it came from (the JSON beside a table)."""
    cells = {}
    for (rid, cid), c in table.cells.items():
        cells[c.id] = {"row": rid, "column": cid, "value": c.value, "text": c.text, "runs": list(c.runs),
                       "checkpoints": list(c.checkpoints), "record_files": list(c.files), "counts": c.counts,
                       "stats": {k: v for k, v in c.extra.items() if k != "values"},
                       "derived_from": [f"{rid} / {x}" for x in c.extra.get("of", [])] if cid == AVERAGE else [],
                       "problems": [str(p) for p in c.problems]}
    return {"table": table.id, "title": table.spec.title, "spec": str(table.spec.path), "meaning": meaning(table),
            "counts": table.counts(), "cells": cells,
            "comparisons": [{"a": c.a, "b": c.b,
                             **({k: getattr(c.result, k) for k in c.result.__dataclass_fields__} if c.result else
                                {"problem": c.problem})} for c in table.comparisons]}


def to_json(table: Table) -> str:
    return json.dumps(trace_map(table), indent=2, sort_keys=False) + "\n"
