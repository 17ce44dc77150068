"""Temporal ensembling of overlapping action chunks (ACT, Zhao et al. 2023; MINERVA).

A chunk of H actions is predicted at every replan but only a prefix is executed, so the
unexecuted tail of earlier chunks still covers the steps the new chunk starts with. With
ensembling on, each executed action is the weighted mean of every stored prediction for that
control step, weights ``exp(-m * i)`` with i = 0 the oldest prediction (ACT's convention: m = 0
is a plain mean, m > 0 trusts older predictions more, m < 0 newer ones). Off by default:
the paper executes the chosen chunk's prefix as it is.
"""

from __future__ import annotations

import numpy as np


class TemporalEnsemble:
    """Predictions per control step, from the chunks chosen at past replans."""

    def __init__(self, m: float = 0.0):
        self.m = m
        self.chunks: list[tuple[int, np.ndarray]] = []  # (step predicted at, (H, A) chunk), oldest first

    def add(self, step: int, chunk: np.ndarray) -> None:
        """Store the chunk chosen at control `step` (its row h predicts step + h); drop chunks
        that end before `step`."""
        self.chunks = [(s, c) for s, c in self.chunks if s + len(c) > step]
        self.chunks.append((step, np.asarray(chunk, dtype=np.float64)))

    def actions(self, step: int, n: int) -> np.ndarray:
        """(n, A) ensembled actions for control steps step .. step + n - 1; every step must be
        covered by the newest chunk."""
        if not self.chunks:
            raise ValueError(f"step {step} is not covered by the newest chunk (none stored)")
        newest, chunk = self.chunks[-1]
        end = newest + len(chunk)  # the newest chunk covers newest .. end - 1
        if step < newest or step + n > end:
            raise ValueError(f"step {step if step < newest else end} is not covered by the newest chunk")
        out = []
        for t in range(step, step + n):
            preds = [c[t - s] for s, c in self.chunks if s <= t < s + len(c)]
            w = np.exp(-self.m * np.arange(len(preds)))
            out.append((w[:, None] * np.stack(preds)).sum(0) / w.sum())
        return np.stack(out)


__all__ = ["TemporalEnsemble"]
