"""Statistics of the benchmark reports, all from :mod:`scipy.stats`:

- paired comparisons over seeds: the per-seed difference d_i = a_i - b_i of two methods' numbers, its
  mean, standard deviation and a 95 % interval: Student-t, mean -+ t_{n-1} s / sqrt(n)
  (``scipy.stats.ttest_1samp(...).confidence_interval``, :func:`paired_difference`), or percentile
  bootstrap (``scipy.stats.bootstrap``, :func:`paired_bootstrap`); the exact sign-flip (paired
  randomisation) test of a zero mean difference (``scipy.stats.permutation_test`` with
  ``permutation_type="samples"``, :func:`sign_flip_p`);
- aggregates over several datasets (Agarwal et al., NeurIPS 2021, "rliable"): the interquartile mean
  IQM = the mean of the middle 50 % of all runs' scores pooled over the datasets
  (``scipy.stats.trim_mean(x, 0.25)``), with a stratified bootstrap interval (runs resampled with
  replacement within each dataset; :func:`iqm_stratified_bootstrap`).
"""

from __future__ import annotations

from typing import Mapping, Optional, Sequence

import numpy as np
from scipy import stats


def paired_difference(a: Sequence[Optional[float]], b: Sequence[Optional[float]], level: float = 0.95) -> dict:
    """d_i = a_i - b_i over the seeds where both are numbers: ``mean``, ``std`` (ddof 1), ``n``, ``ci``
    = mean -+ t_{(1+level)/2, n-1} std / sqrt(n) (None below 2 pairs), ``per_seed`` (the d_i)."""
    if len(a) != len(b):
        raise ValueError(f"paired values need equal lengths, got {len(a)} and {len(b)}")
    d = np.array([x - y for x, y in zip(a, b) if x is not None and y is not None], np.float64)
    out = {"n": int(d.size), "per_seed": d.tolist(), "mean": float(d.mean()) if d.size else None,
           "std": float(d.std(ddof=1)) if d.size > 1 else None, "ci": None, "level": level}
    if d.size > 1:
        if d.std() == 0:  # scipy's interval is undefined (nan) for a constant difference: it is the point
            out["ci"] = [out["mean"], out["mean"]]
        else:
            ci = stats.ttest_1samp(d, 0.0).confidence_interval(confidence_level=level)
            out["ci"] = [float(ci.low), float(ci.high)]
    return out


def paired_bootstrap(a: Sequence[float], b: Sequence[float], level: float = 0.95, reps: int = 10_000,
                     seed: int = 0) -> dict:
    """d_i = a_i - b_i (paired by position): ``mean``, ``std`` (ddof 1), ``n``, ``ci`` = the percentile
    bootstrap interval of the mean of d (``scipy.stats.bootstrap``: ``reps`` resamples of the n pairs with
    replacement, generator seeded by ``seed``; None below 2 pairs), ``per_seed`` (the d_i)."""
    if len(a) != len(b) or len(a) < 1:
        raise ValueError(f"paired values need equal, non-zero lengths, got {len(a)} and {len(b)}")
    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    if not np.all(np.isfinite(d)):
        raise ValueError("paired values must be finite numbers")
    ci = None
    if d.size > 1:
        res = stats.bootstrap((d,), np.mean, n_resamples=int(reps), confidence_level=level, method="percentile",
                              vectorized=True, rng=np.random.default_rng(seed))
        ci = [float(res.confidence_interval.low), float(res.confidence_interval.high)]
    return {"n": int(d.size), "per_seed": d.tolist(), "mean": float(d.mean()),
            "std": float(d.std(ddof=1)) if d.size > 1 else None, "ci": ci, "level": level,
            "method": f"percentile bootstrap, {int(reps)} resamples"}


def sign_flip_p(d: Sequence[float], max_exact: int = 20, reps: int = 100_000, seed: int = 0) -> Optional[float]:
    """Two-sided p-value of the paired randomisation (sign-flip) test of H0: the d_i are symmetric about 0
    (Fisher's test for paired data): the fraction of the 2^n sign vectors e in {-1, +1}^n with
    |mean(e d)| >= |mean(d)| (``scipy.stats.permutation_test``, ``permutation_type="samples"``: all of them
    for n <= ``max_exact``, else ``reps`` random ones seeded by ``seed``). None without pairs. With n pairs
    the smallest possible p is 2 / 2^n (0.0625 for 5)."""
    x = np.asarray(d, np.float64)
    if x.size == 0:
        return None
    if not np.all(np.isfinite(x)):
        raise ValueError("paired differences must be finite numbers")
    if x.size == 1 or not np.any(x):  # one pair: both signs give |mean| = |d|
        return 1.0
    n_resamples = np.inf if x.size <= max_exact else int(reps)
    res = stats.permutation_test((x,), lambda v, axis=-1: np.mean(v, axis=axis), permutation_type="samples",
                                 n_resamples=n_resamples, alternative="two-sided", vectorized=True,
                                 rng=np.random.default_rng(seed))
    return float(res.pvalue)


def interquartile_mean(scores) -> Optional[float]:
    """IQM: the mean of the middle 50 % of the scores (``scipy.stats.trim_mean(x, 0.25)``, 25 % cut at each
    end); None without finite scores."""
    x = np.asarray([v for v in np.ravel(np.asarray(scores, dtype=object)) if v is not None], np.float64)
    x = x[np.isfinite(x)]
    return float(stats.trim_mean(x, 0.25)) if x.size else None


def iqm_stratified_bootstrap(scores_by_dataset: Mapping[str, Sequence[Optional[float]]], level: float = 0.95,
                             reps: int = 2_000, seed: int = 0) -> dict:
    """The interquartile mean of every run's score pooled over the datasets, with its stratified
    percentile bootstrap interval (rliable's aggregate: each resample draws, within every dataset, as many
    runs as it has, with replacement, and takes the IQM of the pooled draw). ``scores_by_dataset``: dataset
    -> its runs' scores (None / non-finite left out). Returns ``iqm``, ``ci`` (None below 2 runs in every
    dataset), ``n_runs``, ``n_datasets``, ``level``, ``method``."""
    groups = []
    for v in scores_by_dataset.values():
        x = np.asarray([s for s in v if s is not None], np.float64)
        x = x[np.isfinite(x)]
        if x.size:
            groups.append(x)
    out = {"iqm": None, "ci": None, "n_runs": int(sum(g.size for g in groups)), "n_datasets": len(groups),
           "level": level, "method": f"stratified percentile bootstrap, {int(reps)} resamples"}
    if not groups:
        return out
    out["iqm"] = float(stats.trim_mean(np.concatenate(groups), 0.25))
    if any(g.size > 1 for g in groups):
        rng = np.random.default_rng(seed)
        draws = np.concatenate([g[rng.integers(0, g.size, size=(int(reps), g.size))] for g in groups], axis=1)
        iqms = stats.trim_mean(draws, 0.25, axis=1)
        out["ci"] = [float(q) for q in np.quantile(iqms, [0.5 - level / 2, 0.5 + level / 2])]
    return out


__all__ = ["interquartile_mean", "iqm_stratified_bootstrap", "paired_bootstrap", "paired_difference", "sign_flip_p"]
