"""Run logs: training rows as JSONL + CSV, per-batch provenance, validation rows, curves PNG.

    RUN/logs/train.jsonl        one row per logged step: step, epoch, lr, total, every loss term, seconds
    RUN/logs/train.csv          the same rows, fixed columns (the first row's)
    RUN/logs/batches.jsonl      per optimiser step: pools, dataset, episode, frame, source episode of every row
    RUN/logs/val.jsonl          validation metrics (also RUN/validation.validation.parquet via srwm.records.outcomes)
    RUN/logs/val.csv            their scalar fields, fixed columns
    RUN/curves.png              training terms and validation metrics against the step

A resumed run first drops rows beyond its resume step, so the logs read as one run.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

from srwm.atomic import atomic_path, atomic_write_text



class RunLog:
    def __init__(self, run_dir: Path, resume_step: int | None = None):
        self.dir = Path(run_dir) / "logs"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.train = self.dir / "train.jsonl"
        self.csv = self.dir / "train.csv"
        self.batches = self.dir / "batches.jsonl"
        self.val = self.dir / "val.jsonl"
        self.val_csv = self.dir / "val.csv"
        if resume_step is not None:
            for p in (self.train, self.batches, self.val):
                self._truncate(p, resume_step)
            self._rewrite_csv()
        elif any(p.exists() for p in (self.train, self.batches, self.val)):
            for p in (self.train, self.batches, self.val, self.csv, self.val_csv):
                p.unlink(missing_ok=True)

    @staticmethod
    def _truncate(path: Path, step: int) -> None:
        """Keep rows with step <= ``step`` (train / batches) and validation rows of steps <= ``step``."""
        if not path.exists():
            return
        rows = [line for line in path.read_text().splitlines() if line.strip()]
        kept = [r for r in rows if json.loads(r).get("step", 0) <= step]
        atomic_write_text(path, "".join(r + "\n" for r in kept))

    def _rewrite_csv(self) -> None:
        for src, dst in ((self.train, self.csv), (self.val, self.val_csv)):
            dst.unlink(missing_ok=True)
            for r in self.rows(src):
                self._csv_row(r, dst)

    @staticmethod
    def _csv_row(row: dict, path: Path) -> None:
        row = {k: v for k, v in row.items() if v is None or isinstance(v, (int, float, str, bool))}
        new = not path.exists()
        if new:
            columns = list(row)
        else:
            with open(path) as f:
                columns = next(csv.reader(f))
        with open(path, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow(row)

    @staticmethod
    def _append(path: Path, row: dict) -> None:
        with open(path, "a") as f:
            f.write(json.dumps(row, sort_keys=False) + "\n")

    def log_train(self, row: dict) -> None:
        self._append(self.train, row)
        self._csv_row(row, self.csv)

    def log_batch(self, row: dict) -> None:
        self._append(self.batches, row)

    def log_val(self, row: dict) -> None:
        self._append(self.val, row)
        self._csv_row(row, self.val_csv)

    @staticmethod
    def rows(path: Path) -> list[dict]:
        if not path.exists():
            return []
        return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]

    def plot(self, out: Path) -> Path | None:
        """Training terms and validation metrics -> PNG (atomic); None when nothing is logged yet."""
        return plot_curves(self.rows(self.train), self.rows(self.val), Path(out))


def plot_curves(train: list, val: list, out: Path) -> Path | None:
    """Panels: loss groups, loss terms, validation metrics, val FM action error (log) with the lr."""
    if not train:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(21, 4.5))
    steps = [r["step"] for r in train]
    for key in ("total", "group.rep", "group.sem", "group.policy", "group.cf"):
        if key in train[0]:
            axes[0].plot(steps, [r.get(key) for r in train], label=key)
    axes[0].set_yscale("log")
    axes[0].set_title("training loss (groups)")
    terms = [k for k in train[0] if k not in ("step", "epoch", "lr", "seconds", "total", "data_s", "compute_s")
             and not k.startswith(("group.", "cf."))]
    for key in terms:
        axes[1].plot(steps, [r.get(key) for r in train], label=key, lw=0.8)
    axes[1].set_yscale("symlog", linthresh=1e-3)
    axes[1].set_title("training loss terms")
    if val:
        vs = [r["step"] for r in val]
        for key in ("rank_acc", "binding_acc", "relation_auroc", "phase_macro_f1", "shuffle_gap", "role_error"):
            ys = [r.get(key) for r in val]
            if any(y is not None for y in ys):
                axes[2].plot(vs, [float("nan") if y is None else y for y in ys], marker="o", label=key)
        fm = [r.get("fm_action_error") for r in val]
        if any(y is not None for y in fm):
            # log scale: a diverging action head (the acceptance's max_fm_growth) shows as a climb of decades
            axes[3].plot(vs, [float("nan") if y is None else y for y in fm], marker="o", color="C3", label="val fm_action_error")
            axes[3].set_yscale("log")
    if "lr" in train[0]:
        lr_ax = axes[3].twinx()
        lr_ax.plot(steps, [r.get("lr") for r in train], color="C7", lw=0.8)
        lr_ax.set_ylabel("lr", color="C7")
    axes[2].set_title("validation")
    axes[3].set_title("validation FM action error (log) and lr")
    for ax in axes:
        ax.set_xlabel("step")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(out, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=90)
    plt.close(fig)
    return out
