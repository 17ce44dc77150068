"""PNG figures from built tables: success bars by rule per suite, the K-sweep curve, the decision ladder.

Only cells that passed every check are drawn; a missing cell leaves a gap and is named in the figure's note.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, never a window
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from srwm.atomic import atomic_path
from srwm.eval.tables.build import AVERAGE, Table  # noqa: E402


def _err(cells) -> np.ndarray:
    """(2, N) asymmetric error bars from each cell's [lo, hi] (0 where the cell has none)."""
    lo = [c.value - c.extra["lo"] if c.ok and "lo" in c.extra else 0.0 for c in cells]
    hi = [c.extra["hi"] - c.value if c.ok and "hi" in c.extra else 0.0 for c in cells]
    return np.array([lo, hi])


def _save(fig, path: Path, missing: list[str]) -> Path:
    if missing:
        fig.text(0.01, 0.01, "missing: " + "; ".join(missing)[:300], fontsize=6, color="crimson")
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def success_bars(table: Table, path: Path) -> Path:
    """Per column (suite), one bar per row (generator / rule) with its 95% Wilson interval."""
    cols = [(cid, lab) for cid, lab in table.columns if cid != AVERAGE]
    rows = table.spec.rows
    fig, ax = plt.subplots(figsize=(max(6, 1.6 * len(cols) + 0.3 * len(rows)), 4))
    width = 0.8 / max(len(rows), 1)
    x = np.arange(len(cols))
    missing = []
    for i, r in enumerate(rows):
        cells = [table.cells[(r.id, cid)] for cid, _ in cols]
        vals = [c.value if c.ok else np.nan for c in cells]
        missing += [c.id for c in cells if not c.ok]
        ax.bar(x + (i - (len(rows) - 1) / 2) * width, vals, width, yerr=_err(cells), capsize=2,
               label=" / ".join(r.label), color=plt.cm.tab20(i % 20))
    ax.set_xticks(x, [lab for _, lab in cols])
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 100)
    ax.set_title(f"Table {table.id}: {table.spec.title}", fontsize=9)
    ax.legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    return _save(fig, path, missing)


def ksweep_curve(table: Table, path: Path) -> Path:
    """Selected@K and Oracle@K against K, with intervals; the gap between them is Regret@K."""
    rows = table.spec.rows
    ks = [table.spec.selection(r, table.spec.columns[0]).K for r in rows]
    fig, ax = plt.subplots(figsize=(5, 3.5))
    missing = []
    for cid, label, style in (("selected", "Selected@K", "o-"), ("oracle", "Oracle@K", "s--")):
        cells = [table.cells[(r.id, cid)] for r in rows]
        missing += [c.id for c in cells if not c.ok]
        vals = [c.value if c.ok else np.nan for c in cells]
        ax.errorbar(ks, vals, yerr=_err(cells), fmt=style, capsize=3, label=label)
    ax.set_xscale("log", base=2)
    ax.set_xticks(ks, [str(k) for k in ks])
    ax.set_xlabel("K (candidates)")
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=8)
    ax.set_title(f"{table.spec.title}", fontsize=9)
    return _save(fig, path, missing)


def ladder(table: Table, path: Path) -> Path:
    """The registered ladder rows (e.g. Candidate 0 -> selector -> suffix repair), one line per column."""
    rows = [table.spec.row(r) for r in table.spec.ladder]
    fig, ax = plt.subplots(figsize=(5.5, 3.5))
    missing = []
    x = np.arange(len(rows))
    for cid, lab in table.columns:
        cells = [table.cells[(r.id, cid)] for r in rows]
        missing += [c.id for c in cells if not c.ok and cid != AVERAGE]
        vals = [c.value if c.ok else np.nan for c in cells]
        if cid == AVERAGE:
            ax.plot(x, vals, "k-o", lw=2, label=lab)
        else:
            ax.errorbar(x, vals, yerr=_err(cells), fmt="o-", capsize=2, alpha=0.8, label=lab)
    ax.set_xticks(x, [r.label[-1] for r in rows], fontsize=8)
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=7)
    ax.set_title("Candidate 0 → selector → repair", fontsize=9)
    return _save(fig, path, missing)


def figures_for(table: Table, out_dir: Path) -> list[Path]:
    """The figures a table has (by kind and spec)."""
    out_dir = Path(out_dir)
    paths = []
    stem = f"table{table.id}"
    if table.spec.kind == "ksweep":
        paths.append(ksweep_curve(table, out_dir / f"{stem}_ksweep.png"))
    elif table.spec.kind == "success":
        paths.append(success_bars(table, out_dir / f"{stem}_bars.png"))
        if table.spec.ladder:
            paths.append(ladder(table, out_dir / f"{stem}_ladder.png"))
    return paths
