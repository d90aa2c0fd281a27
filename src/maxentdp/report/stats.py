"""The statistics of the report: the IQM over seeds with its percentile-bootstrap CI, and the mean curve over
seeds evaluated at different steps."""

from __future__ import annotations

import warnings

import numpy as np

NAN = float("nan")


def iqm(x, axis=-1):
    """Interquartile mean: the 25%-trimmed mean (``scipy.stats.trim_mean(x, 0.25)``)."""
    from scipy.stats import trim_mean

    return trim_mean(x, 0.25, axis=axis)


def iqm_ci(x, n_resamples: int = 2000) -> tuple[float, float]:
    """95% percentile-bootstrap CI of the IQM over seeds (NaN for one seed, the value if all agree)."""
    x = np.asarray(x, dtype=np.float64)
    if len(x) < 2:
        return NAN, NAN
    if np.all(x == x[0]):
        return float(x[0]), float(x[0])
    from scipy.stats import bootstrap

    kw = dict(n_resamples=n_resamples, method="percentile", confidence_level=0.95, vectorized=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            res = bootstrap((x,), iqm, rng=np.random.default_rng(0), **kw)
        except TypeError:  # scipy < 1.15 has no rng=
            res = bootstrap((x,), iqm, random_state=np.random.default_rng(0), **kw)
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def mean_curve(series: list[tuple[np.ndarray, np.ndarray]]):
    """Mean and sample std over seeds of curves with possibly different steps.

    Each seed is interpolated linearly onto the union of all seeds' steps, restricted to the range
    every seed covers (no extrapolation). Returns ``(steps, mean, std)`` (std 0 for one seed) or None.
    """
    series = [(s, v) for s, v in series if len(s)]
    if not series:
        return None
    lo, hi = max(s[0] for s, _ in series), min(s[-1] for s, _ in series)
    grid = np.unique(np.concatenate([s for s, _ in series]))
    grid = grid[(grid >= lo) & (grid <= hi)]
    if not len(grid):
        return None
    y = np.stack([np.interp(grid, s, v) for s, v in series])
    std = y.std(axis=0, ddof=1) if len(series) > 1 else np.zeros(len(grid))
    return grid, y.mean(axis=0), std
