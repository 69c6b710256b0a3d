"""The DOPE metrics (Fu et al., ICLR 2021, Sec. 5) of one seed's estimates against the true returns, and
their aggregation over seeds: mean absolute error (also over the range of the true returns), Spearman
rank correlation (scipy.stats) and regret@1; beside them the median absolute error over the policies, which one finite
estimate gone astray (FQE's divergence on a policy far from the data) cannot dominate when there are at
least 3 policies."""

from __future__ import annotations

from typing import Optional

import numpy as np
from scipy import stats


def ope_metrics(estimates, true_returns) -> dict:
    """DOPE metrics of estimates (K,) against true returns (K,)."""
    est = np.asarray(estimates, np.float64)
    tru = np.asarray(true_returns, np.float64)
    if est.shape != tru.shape or est.ndim != 1 or est.size < 2:
        raise ValueError(f"need matching 1-D arrays of at least 2 policies, got {est.shape} and {tru.shape}")
    rng = float(tru.max() - tru.min())
    abs_err = float(np.mean(np.abs(est - tru)))
    med_err = float(np.median(np.abs(est - tru)))
    regret = float(tru.max() - tru[int(np.argmax(est))])
    return {
        "abs_error": abs_err,
        "abs_error_normalized": abs_err / rng if rng > 0 else None,
        "median_abs_error": med_err,
        "spearman": spearman(est, tru),
        "regret_at_1": regret / rng if rng > 0 else None,
        "regret_at_1_raw": regret,
    }


def value_bounds(rewards, gamma: float) -> tuple[float, float]:
    """[min(0, min_n r_n), max(0, max_n r_n)] / (1 - gamma): no policy's discounted value under rewards in
    the data's range can lie outside it, whatever its episodes' lengths (sum_{t<T} gamma^t r_t with r_t in
    [a, b] lies in [min(0, a), max(0, b)] / (1 - gamma) for every T, since an episode may end (a terminal,
    the horizon) after any step)."""
    r = np.asarray(rewards, np.float64)
    if r.size == 0 or not np.all(np.isfinite(r)) or not 0.0 < gamma < 1.0:
        raise ValueError("value_bounds needs finite rewards and gamma in (0, 1)")
    return min(0.0, float(r.min())) / (1.0 - gamma), max(0.0, float(r.max())) / (1.0 - gamma)


def spearman(a, b) -> Optional[float]:
    """Spearman rank correlation (``scipy.stats.spearmanr``: the Pearson correlation of average ranks); None
    if a side is constant."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if np.all(a == a[0]) or np.all(b == b[0]):
        return None
    return float(stats.spearmanr(a, b).statistic)


def _diverged_mean(record: dict, method: str) -> Optional[float]:
    """Mean over the target policies of the diverged fraction of ``method``'s model episodes in one
    seed record (None for records written before the count existed)."""
    vals = [d.get("diverged_fraction") for d in record["diagnostics"][method]]
    return None if any(v is None for v in vals) or not vals else float(np.mean(vals))


def _mean_std(values):
    vals = [v for v in values if v is not None]
    if not vals:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": float(np.mean(vals)), "std": float(np.std(vals)), "n": len(vals)}


__all__ = ["ope_metrics", "spearman", "value_bounds"]
