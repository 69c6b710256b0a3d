"""Fixed feature maps for the logistic-regression density ratio (method.md [M8]).

  "linear": phi(x) = x_norm                                  (F = D; the paper's choice)
  "rbf":    phi_k(x) = exp(-||x_norm - c_k||^2 / (2 sigma^2)) (F = K centres)
  "rff":    phi_m(x) = sqrt(2) cos(x_norm . omega_m + b_m),  omega_m ~ N(0, I / sigma^2),
            b_m ~ U[0, 2 pi)                                   (F = M random Fourier features)
x_norm is x standardised by a Normalizer fitted on the pooled samples (identity when
``standardize=False``). Every feature has unit scale (RBF in [0, 1], RFF with unit variance)
so one L2 strength ``l2`` means the same for all maps. RFF approximates the Gaussian kernel
k(x, y) = exp(-||x - y||^2 / (2 sigma^2)) ~= (1/M) phi(x) . phi(y).
"""

from __future__ import annotations

from typing import Optional

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from wme.data.normalizer import Normalizer
from wme.types import Array, PRNGKey


@flax.struct.dataclass
class FeatureMap:
    """normalizer (D,); centers (K, D) for rbf; omega (D, M), phase (M,) for rff; bandwidth ()."""

    normalizer: Normalizer
    bandwidth: jnp.ndarray
    centers: Optional[jnp.ndarray] = None
    omega: Optional[jnp.ndarray] = None
    phase: Optional[jnp.ndarray] = None
    kind: str = flax.struct.field(pytree_node=False, default="linear")

    @property
    def num_features(self) -> int:
        if self.kind == "linear":
            return int(self.normalizer.mean.shape[0])
        if self.kind == "rbf":
            return int(self.centers.shape[0])
        return int(self.omega.shape[1])


def fit_normalizer(x_pooled: np.ndarray, standardize: bool) -> Normalizer:
    """Normalizer on the pooled samples (N, D), or the identity."""
    if standardize:
        return Normalizer.fit(x_pooled)
    return Normalizer.identity(x_pooled.shape[1])


def median_distance(x: Array, key: PRNGKey, max_samples: int = 1000) -> float:
    """Median of the pairwise Euclidean distances among up to ``max_samples`` rows of x (N, D).

    The usual bandwidth heuristic. Falls back to 1.0 when all sampled rows coincide.
    """
    x = jnp.asarray(x, jnp.float32)
    n = x.shape[0]
    if n > max_samples:
        x = x[jax.random.choice(key, n, (max_samples,), replace=False)]
        n = max_samples
    d2 = jnp.sum((x[:, None, :] - x[None, :, :]) ** 2, axis=-1)
    iu = np.triu_indices(n, k=1)
    med = float(jnp.sqrt(jnp.median(d2[iu])))
    return med if med > 1e-12 else 1.0


def make_feature_map(kind: str, x_pooled: np.ndarray, key: PRNGKey, *, standardize: bool,
                     n_centers: int = 100, n_fourier: int = 100,
                     bandwidth: Optional[float] = None, median_subsample: int = 1000) -> FeatureMap:
    """Build a FeatureMap from the pooled samples x_pooled (N, D).

    rbf centres: a random subset (without replacement) of min(n_centers, N) pooled samples;
    bandwidth None -> median pairwise distance of the normalised pooled samples.
    """
    if kind not in ("linear", "rbf", "rff"):
        raise ValueError(f"unknown feature map {kind!r}; choose linear, rbf or rff")
    norm = fit_normalizer(x_pooled, standardize)
    xn = norm.normalize(jnp.asarray(x_pooled, jnp.float32))
    k_med, k_c, k_w, k_b = jax.random.split(key, 4)
    if kind == "linear":
        return FeatureMap(normalizer=norm, bandwidth=jnp.float32(1.0), kind="linear")
    bw = bandwidth if bandwidth is not None else median_distance(xn, k_med, median_subsample)
    bw = jnp.float32(bw)
    n, d = xn.shape
    if kind == "rbf":
        k = min(n_centers, n)
        idx = jax.random.choice(k_c, n, (k,), replace=False)
        return FeatureMap(normalizer=norm, bandwidth=bw, centers=xn[idx], kind="rbf")
    omega = jax.random.normal(k_w, (d, n_fourier), jnp.float32) / bw
    phase = jax.random.uniform(k_b, (n_fourier,), jnp.float32, 0.0, 2.0 * jnp.pi)
    return FeatureMap(normalizer=norm, bandwidth=bw, omega=omega, phase=phase, kind="rff")


def gaussian_kernel(x: Array, centers: Array, sigma) -> Array:
    """x (n, D), centers (K, D) -> (n, K) exp(-||x - c||^2 / (2 sigma^2))."""
    d2 = (
        jnp.sum(x**2, axis=1)[:, None]
        + jnp.sum(centers**2, axis=1)[None, :]
        - 2.0 * x @ centers.T
    )
    return jnp.exp(-jnp.maximum(d2, 0.0) / (2.0 * sigma**2))


def apply_features(fmap: FeatureMap, x: Array) -> Array:
    """x (n, D) raw inputs -> (n, F) features (normalisation included)."""
    xn = fmap.normalizer.normalize(x)
    if fmap.kind == "linear":
        return xn
    if fmap.kind == "rbf":
        return gaussian_kernel(xn, fmap.centers, fmap.bandwidth)
    return jnp.sqrt(2.0) * jnp.cos(xn @ fmap.omega + fmap.phase)
