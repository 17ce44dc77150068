"""Validation rows through the shared record schema (``srwm.records.outcomes``, contract 4).

``RUN/validation.validation.parquet`` holds one row per validated checkpoint; the
``selected`` flag marks the row of the checkpoint acceptance currently selects, so
the file is rewritten (atomically) after each validation.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from srwm.records.outcomes import ValidationRecord, read_validation, write_validation

from .config import TrainConfig

VALIDATION_FILE = "validation.validation.parquet"


def record_variant(cfg: TrainConfig) -> str:
    """The model variant, with the Table 4 switch when it is not the full objective."""
    return cfg.variant if cfg.table4 == "full" else f"{cfg.variant}+{cfg.table4}"


def write_validation_row(run_dir: Path, cfg: TrainConfig, step: int, epoch: int, metrics: dict, sha256: str,
                         selected_step: int | None = None) -> Path:
    path = Path(run_dir) / VALIDATION_FILE
    rows = [r for r in read_validation(path) if r.step != step] if path.exists() else []
    fields = {f.name for f in dataclasses.fields(ValidationRecord)}
    vals = {k: v for k, v in metrics.items() if k in fields}
    rows.append(ValidationRecord(run_id=Path(run_dir).resolve().name, variant=record_variant(cfg), seed=cfg.seed,
                                 step=step, epoch=epoch, split=cfg.val_split, checkpoint_sha256=sha256, **vals))
    rows = [dataclasses.replace(r, selected=(r.step == selected_step)) for r in sorted(rows, key=lambda r: r.step)]
    return write_validation(path, rows)
