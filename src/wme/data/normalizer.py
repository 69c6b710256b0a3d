"""Per-dimension affine normaliser: x_norm = (x - mean) / std.

A flax.struct pytree so it can be closed over or passed into jitted code.
"""

from __future__ import annotations

import flax.struct
import jax.numpy as jnp
import numpy as np


@flax.struct.dataclass
class Normalizer:
    """mean, std: arrays of shape (D,). std is floored at ``eps`` when fitted."""

    mean: jnp.ndarray
    std: jnp.ndarray

    @classmethod
    def fit(cls, x, eps: float = 1e-6) -> "Normalizer":
        """Fit on data x of shape (N, D)."""
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[0] == 0:
            raise ValueError(f"Normalizer.fit expects a non-empty (N, D) array, got shape {x.shape}")
        mean = x.mean(axis=0)
        std = np.maximum(x.std(axis=0), eps)
        return cls(mean=jnp.asarray(mean, jnp.float32), std=jnp.asarray(std, jnp.float32))

    @classmethod
    def identity(cls, dim: int) -> "Normalizer":
        return cls(mean=jnp.zeros((dim,), jnp.float32), std=jnp.ones((dim,), jnp.float32))

    def normalize(self, x):
        return (x - self.mean) / self.std

    def denormalize(self, x):
        return x * self.std + self.mean
