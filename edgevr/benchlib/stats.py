"""Medians, percentiles and percentile-bootstrap intervals over interleaved rounds (numpy only, no torch)."""

from __future__ import annotations

import numpy as np

LEVEL = 0.95
N_BOOT = 2000


def median(xs) -> float:
    return float(np.median(np.asarray(xs, dtype=float)))


def pct(xs, q: float) -> float:
    """The q-quantile (0..1), nearest rank (what llama-bench-style tables print)."""
    xs = sorted(xs)
    return float(xs[min(len(xs) - 1, int(round(q * (len(xs) - 1))))])


def bootstrap_ci(xs, level: float = LEVEL, n_boot: int = N_BOOT, seed: int = 0) -> tuple[float, float]:
    """Percentile-bootstrap interval of the median of xs (resampling the rounds with replacement).
    One value gives a zero-width interval: callers flag n < 3 as too few rounds to say anything."""
    x = np.asarray(xs, dtype=float)
    if x.size == 0:
        return float("nan"), float("nan")
    if x.size == 1:
        return float(x[0]), float(x[0])
    rng = np.random.default_rng(seed)
    meds = np.median(x[rng.integers(0, x.size, (n_boot, x.size))], axis=1)
    a = (1 - level) / 2
    return float(np.quantile(meds, a)), float(np.quantile(meds, 1 - a))


def summary(xs, **kw) -> dict:
    """median, 95% interval, relative half-width of the interval and n."""
    m = median(xs)
    lo, hi = bootstrap_ci(xs, **kw)
    return dict(median=m, ci=[lo, hi], rel_halfwidth=(hi - lo) / 2 / abs(m) if m else float("inf"), n=len(xs))


def round_ratios(num: list[float], den: list[float]) -> list[float]:
    """Per-round ratios num[i] / den[i]: both were measured in the same interleaved round, so drift and
    background load between rounds cancel to first order."""
    n = min(len(num), len(den))
    return [num[i] / den[i] for i in range(n) if den[i] > 0]


def delta_ci(a, b, level: float = LEVEL, n_boot: int = N_BOOT, seed: int = 0) -> dict:
    """Relative change of the median from run A to run B (two independent samples): point estimate and a
    percentile-bootstrap interval, resampling A and B separately. +0.10 = B is 10 % slower."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    point = float(np.median(b) / np.median(a) - 1)
    if a.size < 2 or b.size < 2:
        return dict(delta=point, ci=[point, point], n=[int(a.size), int(b.size)])
    rng = np.random.default_rng(seed)
    ma = np.median(a[rng.integers(0, a.size, (n_boot, a.size))], axis=1)
    mb = np.median(b[rng.integers(0, b.size, (n_boot, b.size))], axis=1)
    d = mb / ma - 1
    q = (1 - level) / 2
    return dict(delta=point, ci=[float(np.quantile(d, q)), float(np.quantile(d, 1 - q))],
                n=[int(a.size), int(b.size)])
