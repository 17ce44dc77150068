"""Every record under the given run directories, with the file each row came from and what is duplicated."""

from __future__ import annotations

import dataclasses
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import pandas as pd

from srwm.records import outcomes as R


@dataclass
class RecordStore:
    """Rows as DataFrames (one column per record field + ``record_file``) and the run manifests by run id."""

    rollouts: pd.DataFrame
    validation: pd.DataFrame
    costs: pd.DataFrame
    manifests: dict[str, tuple[R.RunManifest, Path]]
    duplicates: dict[str, list[str]] = field(default_factory=dict)  # run id -> what is duplicated, with files
    roots: tuple[Path, ...] = ()

    def known_runs(self) -> set[str]:
        runs = set(self.manifests)
        for df in (self.rollouts, self.validation, self.costs):
            if len(df):
                runs |= set(df.run_id)
        return runs


def _frame(cls, rows: list, files: list[str]) -> pd.DataFrame:
    cols = [f.name for f in dataclasses.fields(cls)] + ["record_file"]
    if not rows:
        return pd.DataFrame(columns=cols)
    df = pd.DataFrame([dataclasses.asdict(r) for r in rows])
    df["record_file"] = files
    return df[cols]


def _read(paths: list[Path], reader) -> tuple[list, list[str]]:
    rows, files = [], []
    for p in paths:
        got = reader(p)
        rows += got
        files += [str(p)] * len(got)
    return rows, files


def _key_duplicates(df: pd.DataFrame, key: list[str], what: str, dups: dict[str, list[str]]) -> None:
    if not len(df):
        return
    k = df[key].astype(str).agg("|".join, axis=1)
    for _, g in df[k.duplicated(keep=False)].groupby(k[k.duplicated(keep=False)]):
        first = g.iloc[0]
        desc = ", ".join(f"{c}={first[c]}" for c in key[1:])
        dups[first.run_id].append(f"{what} ({desc}) appears {len(g)} times: in {', '.join(sorted(set(g.record_file)))}")


def load_store(run_dirs: Iterable[Path | str]) -> RecordStore:
    """Read and validate every record file under ``run_dirs`` (``RecordError`` names a bad file)."""
    run_dirs = [Path(d) for d in run_dirs]
    found = R.find_records(run_dirs)
    ro, ro_f = _read(found.rollouts, R.read_rollouts)
    va, va_f = _read(found.validation, R.read_validation)
    co, co_f = _read(found.costs, R.read_costs)
    store = RecordStore(_frame(R.RolloutRecord, ro, ro_f), _frame(R.ValidationRecord, va, va_f),
                        _frame(R.TrainCostRecord, co, co_f), {}, roots=tuple(run_dirs))
    dups: dict[str, list[str]] = defaultdict(list)
    by_run: dict[str, list[Path]] = defaultdict(list)
    for p in found.manifests:
        m = R.read_manifest(p)
        by_run[m.run_id].append(p)
        store.manifests.setdefault(m.run_id, (m, p))
    for run, paths in by_run.items():
        if len(paths) > 1:
            dups[run].append(f"run manifest appears {len(paths)} times: {', '.join(map(str, paths))}")
    _key_duplicates(store.rollouts, ["run_id", "variant", "rule", "candidate_id", "K", "mask_condition", "suite",
                                     "task_index", "init_index", "env_seed"], "rollout", dups)
    _key_duplicates(store.validation, ["run_id", "step", "split", "mask_condition"], "validation row", dups)
    _key_duplicates(store.costs, ["run_id", "variant", "repeat"], "cost repeat", dups)
    store.duplicates = dict(dups)
    return store
