"""Statistics of the tables, from scipy (paper appendix "Statistical Reporting").

The unit is a rollout grouped by (task, init): paired comparisons resample (task, init) groups jointly for the
two rules (a rule's seeds on one init are averaged first, so seeds never count as independent inits).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats

Unit = tuple  # (..., task index, init index, env seed): everything but the last element names the group


@dataclass(frozen=True)
class Rate:
    """A success rate in percent with its 95% Wilson interval over ``n`` rollouts."""

    successes: int
    n: int
    pct: float
    lo: float
    hi: float


def wilson(successes: int, n: int, confidence: float = 0.95) -> Rate:
    """Success rate and Wilson score interval (``scipy.stats.binomtest(...).proportion_ci``), in percent."""
    if n <= 0:
        raise ValueError("a success rate needs at least one rollout")
    ci = stats.binomtest(int(successes), int(n)).proportion_ci(confidence_level=confidence, method="wilson")
    return Rate(int(successes), int(n), 100.0 * successes / n, 100.0 * ci.low, 100.0 * ci.high)


@dataclass(frozen=True)
class Paired:
    """A paired difference ``a - b`` in percentage points on the same units.

    ``lo, hi``: percentile 95% paired-bootstrap interval over (task, init) groups; ``n01``/``n10``: discordant
    units (a fails, b succeeds / a succeeds, b fails); ``p_mcnemar``: exact two-sided McNemar p-value;
    ``w_lo, w_hi``: Newcombe's Wilson-score interval for a paired difference (over rollouts), which, unlike the
    bootstrap, does not collapse to a point when no unit is discordant (all-zero rules: +-Wilson upper bound).
    """

    diff_pp: float
    lo: float
    hi: float
    n_groups: int
    n_units: int
    n10: int
    n01: int
    p_mcnemar: float
    w_lo: float = float("nan")
    w_hi: float = float("nan")


def paired_comparison(a: dict[Unit, bool], b: dict[Unit, bool], *, n_resamples: int = 9999,
                      confidence: float = 0.95, seed: int = 0) -> Paired:
    """Compare two rules rollout-by-rollout. ``a`` and ``b`` must hold the same units (the caller checks)."""
    if set(a) != set(b):
        raise ValueError("paired comparison over different units")
    units = sorted(a)
    ya = np.array([float(a[u]) for u in units])
    yb = np.array([float(b[u]) for u in units])
    groups = sorted({u[:-1] for u in units})
    gi = {g: k for k, g in enumerate(groups)}
    idx = np.array([gi[u[:-1]] for u in units])
    count = np.bincount(idx, minlength=len(groups))
    ga = np.bincount(idx, weights=ya, minlength=len(groups)) / count  # per-init mean over seeds
    gb = np.bincount(idx, weights=yb, minlength=len(groups)) / count
    diff = 100.0 * float(ya.mean() - yb.mean())
    if len(groups) > 1 and np.ptp(ga - gb) > 0:
        res = stats.bootstrap((ga, gb), lambda x, y, axis=-1: x.mean(axis) - y.mean(axis), paired=True,
                              vectorized=True, n_resamples=n_resamples, confidence_level=confidence,
                              method="percentile", rng=np.random.default_rng(seed))
        lo, hi = 100.0 * float(res.confidence_interval.low), 100.0 * float(res.confidence_interval.high)
    else:  # every resample gives the same difference: the interval is that point
        d = 100.0 * float((ga - gb).mean())
        lo = hi = d
    n10 = int(((ya == 1) & (yb == 0)).sum())
    n01 = int(((ya == 0) & (yb == 1)).sum())
    p = float(stats.binomtest(n10, n10 + n01, 0.5).pvalue) if n10 + n01 else 1.0
    n11 = int(((ya == 1) & (yb == 1)).sum())
    w_lo, w_hi = newcombe_paired(n11, n10, n01, len(units) - n11 - n10 - n01, confidence)
    return Paired(diff, lo, hi, len(groups), len(units), n10, n01, p, w_lo, w_hi)


def newcombe_paired(n11: int, n10: int, n01: int, n00: int, confidence: float = 0.95) -> tuple[float, float]:
    """Newcombe (1998, method 10) interval for p_a - p_b of paired binary outcomes, in percentage points.

    n11 both succeed, n10 only a, n01 only b, n00 neither. Wilson intervals of both margins combined with the
    phi correlation of the 2x2 table (phi = 0 when a margin is constant)."""
    n = n11 + n10 + n01 + n00
    if n <= 0:
        raise ValueError("a paired interval needs at least one unit")
    pa, pb = (n11 + n10) / n, (n11 + n01) / n
    (la, ua), (lb, ub) = [(r.lo / 100.0, r.hi / 100.0) for r in (wilson(n11 + n10, n, confidence),
                                                                wilson(n11 + n01, n, confidence))]
    den = float(n11 + n10) * (n01 + n00) * (n11 + n01) * (n10 + n00)
    phi = (n11 * n00 - n10 * n01) / np.sqrt(den) if den > 0 else 0.0
    d = pa - pb
    lo = d - np.sqrt(max((pa - la) ** 2 - 2 * phi * (pa - la) * (ub - pb) + (ub - pb) ** 2, 0.0))
    hi = d + np.sqrt(max((ua - pa) ** 2 - 2 * phi * (ua - pa) * (pb - lb) + (pb - lb) ** 2, 0.0))
    return 100.0 * float(max(lo, -1.0)), 100.0 * float(min(hi, 1.0))


def mean_std(values: list[float]) -> tuple[float, float | None]:
    """Mean and sample standard deviation (ddof=1; None for a single value)."""
    a = np.asarray(values, dtype=float)
    return float(a.mean()), (float(a.std(ddof=1)) if len(a) > 1 else None)
