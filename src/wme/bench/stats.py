"""Paired comparisons over seeds for the benchmark reports: the per-seed difference of two methods' numbers,
its mean, standard deviation and a 95 % interval: Student-t (n - 1 degrees of freedom, :func:`paired_difference`)
or percentile bootstrap (:func:`paired_bootstrap`)."""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np


def paired_difference(a: Sequence[Optional[float]], b: Sequence[Optional[float]], level: float = 0.95) -> dict:
    """d_i = a_i - b_i over the seeds where both are numbers: ``mean``, ``std`` (ddof 1), ``n``, ``ci``
    = mean -+ t_{(1+level)/2, n-1} std / sqrt(n) (None below 2 pairs), ``per_seed`` (the d_i)."""
    from scipy import stats

    if len(a) != len(b):
        raise ValueError(f"paired values need equal lengths, got {len(a)} and {len(b)}")
    d = np.array([x - y for x, y in zip(a, b) if x is not None and y is not None], np.float64)
    out = {"n": int(d.size), "per_seed": d.tolist(), "mean": float(d.mean()) if d.size else None,
           "std": float(d.std(ddof=1)) if d.size > 1 else None, "ci": None, "level": level}
    if d.size > 1:
        half = float(stats.t.ppf(0.5 + level / 2, d.size - 1) * d.std(ddof=1) / np.sqrt(d.size))
        out["ci"] = [out["mean"] - half, out["mean"] + half]
    return out


def paired_bootstrap(a: Sequence[float], b: Sequence[float], level: float = 0.95, reps: int = 10_000,
                     seed: int = 0) -> dict:
    """d_i = a_i - b_i (paired by position): ``mean``, ``std`` (ddof 1), ``n``, ``ci`` = the percentile
    bootstrap interval of the mean of d (``reps`` resamples of the n pairs with replacement, numpy's
    generator seeded by ``seed``; None below 2 pairs), ``per_seed`` (the d_i)."""
    if len(a) != len(b) or len(a) < 1:
        raise ValueError(f"paired values need equal, non-zero lengths, got {len(a)} and {len(b)}")
    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    if not np.all(np.isfinite(d)):
        raise ValueError("paired values must be finite numbers")
    ci = None
    if d.size > 1:
        rng = np.random.default_rng(seed)
        means = d[rng.integers(0, d.size, size=(int(reps), d.size))].mean(axis=1)
        ci = [float(q) for q in np.quantile(means, [0.5 - level / 2, 0.5 + level / 2])]
    return {"n": int(d.size), "per_seed": d.tolist(), "mean": float(d.mean()),
            "std": float(d.std(ddof=1)) if d.size > 1 else None, "ci": ci, "level": level,
            "method": f"percentile bootstrap, {int(reps)} resamples"}


__all__ = ["paired_bootstrap", "paired_difference"]
