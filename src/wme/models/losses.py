"""Per-sample Gaussian negative log-likelihoods and the weighted model loss (method.md [M7], paper Eq. 2/7).

Losses return per-sample values; weighting and reduction are explicit at the call site.
"""

from __future__ import annotations

import jax.numpy as jnp

LOG_2PI = float(jnp.log(2.0 * jnp.pi))


def gaussian_nll(mean: jnp.ndarray, logvar: jnp.ndarray, target: jnp.ndarray) -> jnp.ndarray:
    """Per-sample NLL of a diagonal Gaussian.

    Args:
      mean: (..., D).
      logvar: (..., D).
      target: (..., D).
    Returns:
      (...,) = 0.5 * sum_d [ (target - mean)^2 exp(-logvar) + logvar + log(2 pi) ].
    """
    if mean.shape != target.shape or logvar.shape[-1] != mean.shape[-1]:
        raise ValueError(
            f"gaussian_nll shapes disagree: mean {mean.shape}, logvar {logvar.shape}, target {target.shape}"
        )
    sq = jnp.square(target - mean) * jnp.exp(-logvar)
    return 0.5 * jnp.sum(sq + logvar + LOG_2PI, axis=-1)


def weighted_mean(values, weights=None):
    """(1/B) sum_b w_b v_b for per-sample values (..., B); weights None means all ones (ERM)."""
    if weights is None:
        return jnp.mean(values, axis=-1)
    if weights.shape[-1] != values.shape[-1]:
        raise ValueError(f"weights {weights.shape} do not match per-sample values {values.shape}")
    return jnp.mean(weights * values, axis=-1)


def logvar_bound_penalty(max_logvar, min_logvar, coef):
    """coef * (sum max_logvar - sum min_logvar) over the last axis: keeps the soft bounds tight."""
    return coef * (jnp.sum(max_logvar, axis=-1) - jnp.sum(min_logvar, axis=-1))
