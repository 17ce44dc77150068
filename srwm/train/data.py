"""Training data of a run: train / val ``TrainingWindows``, the pool-mixing sampler, global batches.

A global batch is ``batch_size x num_processes`` consecutive draws of the sampler;
rank r takes its r-th slice, so the data order depends only on (seed, window table),
not on the number of processes, and resuming at a (epoch, position) reproduces it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Subset

from srwm.datasets.sampler import PoolSchedule, WindowSampler
from srwm.datasets.windows import TrainingWindows, WindowConfig, WindowError, collate_windows

from .config import TrainConfig


def data_manifest_hashes(roots) -> dict:
    """{dataset root name: {"manifest": name, "manifest_hash": ..., "srwm_meta_sha256": ...}} from meta/srwm.json."""
    out = {}
    for r in map(Path, roots):
        meta = r / "meta" / "srwm.json"
        if not meta.is_file():
            raise FileNotFoundError(f"{r}: no meta/srwm.json (not a dataset built by srwm-label build)")
        text = meta.read_bytes()
        d = json.loads(text)
        out[d.get("repo_id", r.name)] = {"manifest": d.get("manifest"), "manifest_hash": d.get("manifest_hash"),
                                         "srwm_meta_sha256": hashlib.sha256(text).hexdigest()}
    return out


@dataclass
class RunData:
    train: TrainingWindows
    val: TrainingWindows | None
    sampler: WindowSampler
    batch_size: int
    world: int
    num_workers: int
    val_max_windows: int | None
    seed: int
    _epoch: int = 0
    _val_has_negative: np.ndarray | None = None

    def __post_init__(self):
        if self.val is not None:
            self._val_has_negative = np.asarray(self.val.anchor_table()["has_negative"], dtype=bool)

    @property
    def vocabulary(self):
        return self.train.vocabulary

    @property
    def norm_stats(self) -> dict:
        return self.train.norm_stats

    def epoch_batches(self, rank: int):
        """The rest of the current epoch as (indices, WindowBatch) of this rank -> (iterable, position)."""
        self._epoch, start = self.sampler.epoch, self.sampler.position
        order = list(iter(self.sampler))  # runs the epoch's order out: the sampler moves to the next epoch
        b, g = self.batch_size, self.batch_size * self.world
        batches = [order[i + rank * b: i + (rank + 1) * b] for i in range(0, len(order) - g + 1, g)]
        if not batches and start == 0:
            raise WindowError(f"an epoch has {len(order)} windows, fewer than one global batch of {g}")
        loader = DataLoader(self.train, batch_sampler=batches, collate_fn=collate_windows,
                            num_workers=self.num_workers, persistent_workers=False)
        return zip(batches, loader), start

    def sampler_state(self, consumed: int | None) -> dict:
        """Sampler state after ``consumed`` draws of the current epoch (None: the epoch is done)."""
        st = self.sampler.state_dict()
        if consumed is not None:
            st.update(epoch=self._epoch, position=int(consumed))
        return st

    def val_loader(self):
        """A fixed, seeded subset of at most ``val_max_windows`` validation windows, spread over the split."""
        ds = self.val
        if self.val_max_windows is not None and len(ds) > self.val_max_windows:
            # every window with a registered ranking pair first (they are few), then a seeded sample
            rng = np.random.default_rng(self.seed)
            neg = np.flatnonzero(self._val_has_negative)
            rest = np.setdiff1d(np.arange(len(ds)), neg)
            n_rest = max(self.val_max_windows - len(neg), 0)
            pick = np.concatenate([neg[: self.val_max_windows], rng.choice(rest, min(n_rest, len(rest)), replace=False)])
            ds = Subset(ds, sorted(pick.tolist()))
        return DataLoader(ds, batch_size=self.batch_size, shuffle=False, collate_fn=collate_windows,
                          num_workers=self.num_workers)


def load_data(cfg: TrainConfig, model_cfg, world: int = 1, progress: bool = True) -> RunData:
    if not cfg.data:
        raise ValueError("no training data: give --data DATASET... or `data = [...]` in the train config")
    for r in cfg.data:
        if not Path(r).is_dir():
            raise FileNotFoundError(f"{r}: no such dataset directory")
    wcfg = WindowConfig.from_model_config(model_cfg, progress=progress)
    train = TrainingWindows(cfg.data, dataclasses.replace(wcfg, demos_per_task=cfg.demos_per_task), "train")
    try:
        val = TrainingWindows(cfg.data, wcfg, cfg.val_split, vocabulary=train.vocabulary)
    except WindowError as e:
        if progress:
            print(f"warning: no validation windows ({e}); checkpoints cannot be accepted")
        val = None
    schedule = PoolSchedule(**cfg.pool_schedule) if cfg.pool_schedule else None
    sampler = WindowSampler(train.anchor_table(), cfg.batch_size * world, seed=cfg.seed, schedule=schedule,
                            segment_cap=cfg.segment_cap, negative_fraction=cfg.negative_fraction,
                            epoch_len=cfg.epoch_len)
    torch.manual_seed(cfg.seed)
    return RunData(train, val, sampler, cfg.batch_size, world, cfg.num_workers, cfg.val_max_windows, cfg.seed)
