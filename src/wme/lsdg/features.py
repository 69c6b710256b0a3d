"""State features phi(s) for the linear LSDG approximation z(s) ~ Omega^T phi(s) (method.md [M9]).

Every constructor returns a :class:`FeatureMap`, a callable ``phi(obs (B, S)) -> (B, K)``
with ``num_features = K``. The feature space should contain the constant function
(RBF grid and polynomial features include a constant 1; one-hot features span it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from wme.types import Array

#: Largest RBF grid :func:`rbf_grid_features` builds (num_per_dim ** S bumps).
MAX_RBF_CENTRES = 100_000


@dataclass(frozen=True, eq=False)
class FeatureMap:
    """A feature map ``obs (B, S) -> (B, K)``; hashable by identity (usable as a static jit arg)."""

    fn: Callable[[Array], Array]
    """The map itself."""
    num_features: int
    """K, the number of features."""
    name: str = "features"
    """A short description for logs."""

    def __call__(self, obs: Array) -> Array:
        return self.fn(obs)


def rbf_grid_features(
    low: Sequence[float] | Array,
    high: Sequence[float] | Array,
    num_per_dim: int | Sequence[int],
    bandwidth: float | Sequence[float] | Array | None = None,
) -> FeatureMap:
    """Gaussian bumps on a regular grid plus a constant feature.

    phi(s) = [1, exp(-0.5 * sum_i ((s_i - c_ki) / h_i)^2) for every grid centre c_k].

    Args:
      low, high: (S,) grid bounds per state dimension.
      num_per_dim: points per dimension (an int for all, or one per dimension).
      bandwidth: (S,) or scalar widths h; default the grid spacing per dimension
        (``high - low`` where a dimension has a single point).

    Returns:
      FeatureMap with K = 1 + prod(num_per_dim).
    """
    low = np.asarray(low, np.float64).reshape(-1)
    high = np.asarray(high, np.float64).reshape(-1)
    if low.shape != high.shape or np.any(high <= low):
        raise ValueError(f"need low < high elementwise with equal shapes, got low={low}, high={high}")
    dim = low.size
    counts = np.broadcast_to(np.asarray(num_per_dim, int), (dim,))
    if np.any(counts < 1):
        raise ValueError(f"num_per_dim must be >= 1, got {num_per_dim}")
    total = int(np.prod(counts))
    if total > MAX_RBF_CENTRES:
        raise ValueError(
            f"RBF grid with {total} centres ({list(counts)} per dimension) is too large "
            f"(limit {MAX_RBF_CENTRES}); use fewer points per dimension or other features"
        )
    axes = [np.linspace(lo, hi, n) if n > 1 else np.array([(lo + hi) / 2]) for lo, hi, n in
            zip(low, high, counts)]
    centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, dim)
    if bandwidth is None:
        width = np.where(counts > 1, (high - low) / np.maximum(counts - 1, 1), high - low)
    else:
        width = np.broadcast_to(np.asarray(bandwidth, np.float64), (dim,))
        if np.any(width <= 0):
            raise ValueError(f"bandwidth must be positive, got {bandwidth}")
    centres_j = jnp.asarray(centres, jnp.float32)
    inv_w = jnp.asarray(1.0 / width, jnp.float32)

    def fn(obs):
        diff = (obs[:, None, :] - centres_j.astype(obs.dtype)) * inv_w.astype(obs.dtype)
        bumps = jnp.exp(-0.5 * jnp.sum(diff**2, axis=-1))
        return jnp.concatenate([jnp.ones_like(bumps[:, :1]), bumps], axis=-1)

    return FeatureMap(fn, 1 + total, f"rbf_grid{tuple(int(c) for c in counts)}")


def polynomial_features(
    degree: int = 2,
    *,
    shift: Sequence[float] | Array | None = None,
    scale: Sequence[float] | Array | None = None,
    state_dim: int | None = None,
) -> FeatureMap:
    """Per-dimension powers with a constant: [1, x, x^2, ..., x^degree] with
    x = (s - shift) / scale; ordered [1, all x, all x^2, ...] (for degree 2 and the
    pendulum: [1, th, thdot, th^2, thdot^2], the authors' features, experiments.md [E0]).

    ``num_features`` is 1 + degree * S; it is known when ``state_dim`` (or ``shift`` /
    ``scale``) is given, otherwise it is reported as -1 until called.
    """
    if degree < 1:
        raise ValueError(f"degree must be >= 1, got {degree}")
    shift_j = None if shift is None else jnp.asarray(shift, jnp.float32).reshape(-1)
    scale_j = None if scale is None else jnp.asarray(scale, jnp.float32).reshape(-1)
    for arr in (shift_j, scale_j):
        if arr is not None and state_dim is None:
            state_dim = int(arr.size)

    def fn(obs):
        x = obs
        if shift_j is not None:
            x = x - shift_j.astype(obs.dtype)
        if scale_j is not None:
            x = x / scale_j.astype(obs.dtype)
        powers = [x**p for p in range(1, degree + 1)]
        return jnp.concatenate([jnp.ones_like(x[:, :1])] + powers, axis=-1)

    k = -1 if state_dim is None else 1 + degree * int(state_dim)
    return FeatureMap(fn, k, f"polynomial{degree}")


def one_hot_features(n: int) -> FeatureMap:
    """One-hot of an integer state index stored as a float in ``obs[:, 0]`` -> (B, n)
    (the tabular encoding of :mod:`wme.envs.tabular`)."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")

    def fn(obs):
        return jax.nn.one_hot(jnp.round(obs[:, 0]).astype(jnp.int32), n, dtype=obs.dtype)

    return FeatureMap(fn, int(n), f"one_hot{n}")


__all__ = ["FeatureMap", "MAX_RBF_CENTRES", "one_hot_features", "polynomial_features", "rbf_grid_features"]
