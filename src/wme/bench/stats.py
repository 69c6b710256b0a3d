"""Paired comparisons over seeds for the benchmark reports: the per-seed difference of two methods' numbers,
its mean, standard deviation and a 95 % interval: Student-t (n - 1 degrees of freedom, :func:`paired_difference`)
or percentile bootstrap (:func:`paired_bootstrap`); and the exact sign-flip test of a zero mean difference
(:func:`sign_flip_p`)."""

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


def sign_flip_p(d: Sequence[float], max_exact: int = 20, reps: int = 100_000, seed: int = 0) -> Optional[float]:
    """Two-sided p-value of the paired randomisation (sign-flip) test of H0: the d_i are symmetric about 0
    (Fisher's test for paired data): the fraction of the 2^n sign vectors e in {-1, +1}^n with
    |mean(e d)| >= |mean(d)| (all of them for n <= ``max_exact``, else ``reps`` random ones, numpy's generator
    seeded by ``seed``). None without pairs. With n pairs the smallest possible p is 2 / 2^n (0.0625 for 5)."""
    x = np.asarray(d, np.float64)
    if x.size == 0:
        return None
    if not np.all(np.isfinite(x)):
        raise ValueError("paired differences must be finite numbers")
    if x.size <= max_exact:
        signs = 1 - 2 * ((np.arange(2 ** x.size)[:, None] >> np.arange(x.size)[None]) & 1)
    else:
        signs = np.random.default_rng(seed).choice([-1.0, 1.0], size=(int(reps), x.size))
    stat = np.abs(signs @ x) / x.size
    return float(np.mean(stat >= abs(x.mean()) * (1 - 1e-12)))


__all__ = ["paired_bootstrap", "paired_difference", "sign_flip_p"]
