"""Candidate diversity diagnostics: effective coverage after collapsing near-duplicate chunks.

Chunks are normalised with the training action statistics (paper appendix "Candidate
Diversity"), compared by RMS distance over the full horizon, and greedily merged when
closer than the registered ``delta_dup``: the effective count is the number of groups.
"""

from __future__ import annotations

import numpy as np


def normalise(chunks: np.ndarray, action_stats: dict | None) -> np.ndarray:
    """(K, H, A) raw actions -> (K, H, A) z-scored with the training mean / std (identity without stats)."""
    if not action_stats:
        return np.asarray(chunks, dtype=np.float64)
    mean = np.asarray(action_stats["mean"], dtype=np.float64)
    std = np.maximum(np.asarray(action_stats["std"], dtype=np.float64), 1e-6)
    return (np.asarray(chunks, dtype=np.float64) - mean) / std


def pairwise_rms(chunks: np.ndarray) -> np.ndarray:
    """(K, H, A) -> (K, K) RMS distance over every step and dimension."""
    x = chunks.reshape(len(chunks), -1)
    d = x[:, None] - x[None]
    return np.sqrt((d ** 2).mean(-1))


def effective_count(chunks: np.ndarray, action_stats: dict | None, delta_dup: float) -> int:
    """Number of distinct chunks: a chunk within delta_dup of an earlier kept one is its duplicate."""
    d = pairwise_rms(normalise(chunks, action_stats))
    kept: list[int] = []
    for i in range(len(d)):
        if all(d[i, j] >= delta_dup for j in kept):
            kept.append(i)
    return len(kept)


__all__ = ["normalise", "pairwise_rms", "effective_count"]
