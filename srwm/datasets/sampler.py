"""The training-window sampler: pools mixed by a schedule, strata balanced, duplicates capped, resumable.

Per draw (paper appendix "Data Pools and Dynamic Resampling"):
1. a pool (expert | deviation | repair) by the scheduled ratio at the draw's optimizer
   step (`PoolSchedule`, a function of the step; pools without windows drop out);
2. with probability `negative_fraction`, a window of that pool that has a ranking
   negative (an executed hard negative whose outcome differs), else a stratum of the pool
   uniformly -- strata are (task, active predicate, phase, fixture event), so rare grasp,
   release and fixture windows are drawn as often as the long static ones;
3. a window of the stratum uniformly, among those none of whose J positive segments has
   already been drawn `segment_cap` times this epoch (the per-epoch duplicate cap).

An epoch's order is a pure function of (seed, epoch, the window table), so
`state_dict()` / `load_state_dict()` (epoch + position) resumes the identical order.
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass, field

import numpy as np
from torch.utils.data import Sampler

POOLS = ("expert", "deviation", "repair")


@dataclass
class PoolSchedule:
    """Pool ratios as a function of the optimizer step: linear from `start` to `end` over `ramp_steps`.

    The default curriculum starts mostly on expert windows and brings in the deviation
    and repair pools as training goes (ratios are renormalised over the pools present).
    """

    start: dict = field(default_factory=lambda: {"expert": 0.8, "deviation": 0.1, "repair": 0.1})
    end: dict = field(default_factory=lambda: {"expert": 0.5, "deviation": 0.25, "repair": 0.25})
    ramp_steps: int = 2000

    def __post_init__(self):
        for d in (self.start, self.end):
            bad = set(d) - set(POOLS)
            if bad or any(v < 0 for v in d.values()):
                raise ValueError(f"PoolSchedule: ratios must be >= 0 over {POOLS}, got {d}")

    def __call__(self, step: int) -> dict[str, float]:
        a = 1.0 if self.ramp_steps <= 0 else min(max(step, 0) / self.ramp_steps, 1.0)
        return {p: (1 - a) * float(self.start.get(p, 0.0)) + a * float(self.end.get(p, 0.0)) for p in POOLS}

    def to_dict(self) -> dict:
        return asdict(self)


class WindowSampler(Sampler[int]):
    """Seeded, stratified, pool-mixing sampler over `TrainingWindows` (indices into it).

    table: `TrainingWindows.anchor_table()` -- per window: pool (str), stratum (int),
    segments (N, J) int keys of its positive segments, has_negative (bool).
    batch_size: only to turn a draw's position into the optimizer step of the schedule.
    epoch_len: draws per epoch (default: the number of windows); an epoch ends early when
    the duplicate cap leaves nothing to draw.

    Resuming: with a prefetching DataLoader the sampler runs ahead of the training loop, so
    pass `consumed` = samples the loop has taken this epoch to `state_dict`.
    """

    def __init__(self, table: dict, batch_size: int, seed: int = 0, schedule: PoolSchedule | None = None,
                 segment_cap: int | None = 8, negative_fraction: float = 0.25, epoch_len: int | None = None):
        self.pool = np.asarray(table["pool"])
        self.stratum = np.asarray(table["stratum"], dtype=np.int64)
        self.segments = np.asarray(table["segments"], dtype=np.int64)
        self.has_negative = np.asarray(table["has_negative"], dtype=bool)
        if not len(self.pool):
            raise ValueError("WindowSampler: no windows to sample")
        self.batch_size = int(batch_size)
        self.seed = int(seed)
        self.schedule = schedule or PoolSchedule()
        self.segment_cap = segment_cap
        self.negative_fraction = float(negative_fraction)
        self.epoch_len = int(epoch_len or len(self.pool))
        self.epoch = 0
        self.position = 0
        self._order_cache: tuple[int, list[int]] | None = None
        h = hashlib.sha256()
        for a in (self.pool.astype(str), self.stratum, self.segments, self.has_negative):
            h.update(np.ascontiguousarray(a).tobytes())
        self.table_hash = h.hexdigest()

    # ---- order ---------------------------------------------------------------------------------
    def _order(self, epoch: int) -> list[int]:
        if self._order_cache is not None and self._order_cache[0] == epoch:
            return self._order_cache[1]
        rng = np.random.default_rng([self.seed, epoch])
        # candidates per (pool, stratum) and per pool with a ranking negative: mutable lists
        strata: dict[str, dict[int, list[int]]] = {}
        negs: dict[str, list[int]] = {}
        for i, (p, s) in enumerate(zip(self.pool, self.stratum)):
            strata.setdefault(str(p), {}).setdefault(int(s), []).append(i)
            if self.has_negative[i]:
                negs.setdefault(str(p), []).append(i)
        seg_keys, seg_inv = np.unique(self.segments, return_inverse=True)
        seg_inv = seg_inv.reshape(self.segments.shape)
        counts = np.zeros(len(seg_keys), dtype=np.int64)
        cap = self.segment_cap
        order: list[int] = []

        def take(cands: list[int]) -> int | None:
            while cands:  # windows over the cap stay over it: drop them for the rest of the epoch
                k = int(rng.integers(len(cands)))
                i = cands[k]
                if cap is None or counts[seg_inv[i]].max() < cap:
                    return i
                cands[k] = cands[-1]
                cands.pop()
            return None

        base = epoch * self.epoch_len
        while len(order) < self.epoch_len and strata:
            ratios = self.schedule((base + len(order)) // max(self.batch_size, 1))
            pools = [p for p in strata if ratios.get(p, 0.0) > 0]
            if not pools and order:
                break  # what is left has no weight at this step: the epoch ends
            if not pools:
                raise ValueError(f"WindowSampler: the schedule gives no weight to the pools present "
                                 f"({sorted(strata)}): {ratios}")
            w = np.array([ratios[p] for p in pools])
            pool = pools[int(rng.choice(len(pools), p=w / w.sum()))]
            got = None
            if negs.get(pool) and rng.random() < self.negative_fraction:
                got = take(negs[pool])
            if got is None:
                ks = sorted(strata[pool])
                while ks and got is None:
                    s = ks[int(rng.integers(len(ks)))]
                    got = take(strata[pool][s])
                    if got is None:
                        del strata[pool][s]
                        ks.remove(s)
                if not strata[pool]:
                    del strata[pool]
            if got is None:
                continue
            if cap is not None:
                np.add.at(counts, seg_inv[got], 1)
            order.append(got)
        self._order_cache = (epoch, order)
        return order

    def __iter__(self):
        order = self._order(self.epoch)
        while self.position < len(order):
            i = order[self.position]
            self.position += 1
            yield i
        self.epoch += 1
        self.position = 0

    def __len__(self) -> int:
        return len(self._order(self.epoch))

    # ---- resume --------------------------------------------------------------------------------
    def _settings(self) -> dict:
        return dict(seed=self.seed, batch_size=self.batch_size, segment_cap=self.segment_cap,
                    negative_fraction=self.negative_fraction, epoch_len=self.epoch_len,
                    schedule=self.schedule.to_dict(), table_hash=self.table_hash)

    def state_dict(self, consumed: int | None = None) -> dict:
        """{epoch, position, settings}; `consumed`: samples the training loop took this epoch."""
        pos = self.position if consumed is None else int(consumed)
        return dict(epoch=self.epoch, position=pos, **self._settings())

    def load_state_dict(self, state: dict) -> None:
        mine = self._settings()
        diff = {k: (state.get(k), v) for k, v in mine.items() if state.get(k) != v}
        if diff:
            raise ValueError(f"WindowSampler.load_state_dict: the saved sampler differs (saved, now): {diff}; "
                             "the resumed order would not be the same")
        self.epoch, self.position = int(state["epoch"]), int(state["position"])


__all__ = ["POOLS", "PoolSchedule", "WindowSampler"]
