"""Unconstrained least-squares importance fitting (uLSIF; Kanamori, Hido & Sugiyama 2009).

A second density-ratio estimator behind the method.md [M8] interface. Model
    r(x) = sum_l alpha_l K(x, c_l),  K(x, c) = exp(-||x - c||^2 / (2 sigma^2)),
with centres c_l a random subset of the (normalised) target samples: numerator = target
(simulated), denominator = ref (offline). With Phi_r (n_r, b) = K(x_ref, C) and
psi_t (n_t, b) = K(x_target, C):
    H = Phi_r^T Phi_r / n_r,  h = mean_j psi_t[j],
    alpha = max(0, (H + lambda I)^{-1} h)                         (closed form, then clipped).

(sigma, lambda) is chosen by the closed-form leave-one-out score derived here. Pair the first
n = min(n_r, n_t) ref and target rows (after a random shuffle) and leave out pair i:
    H^(i) + lambda I = (M - phi_i phi_i^T) / (n_r - 1),  M = Phi_r^T Phi_r + lambda (n_r - 1) I,
    h^(i) = (n_t h - psi_i) / (n_t - 1).
Sherman-Morrison with A = M^{-1}, u_i = A h^(i), v_i = A phi_i, d_i = phi_i . v_i:
    alpha^(i) = max(0, (n_r - 1) [u_i + v_i (phi_i . u_i) / (1 - d_i)]),
and the held-out score (the uLSIF objective on the left-out pair, up to a constant) is
    LOO = mean_i [ (phi_i . alpha^(i))^2 / 2 - psi_i . alpha^(i) ].
The estimated ratio is floored at ``ulsif_floor`` before its log is taken.
"""

from __future__ import annotations

from functools import partial
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from wme.ratio.base import RatioConfig, RatioEstimator
from wme.ratio.features import fit_normalizer, gaussian_kernel, median_distance
from wme.types import Array, PRNGKey


def ulsif_solve(phi_ref: Array, psi_target: Array, lam) -> Array:
    """phi_ref (n_r, b), psi_target (n_t, b), lambda -> alpha (b,) = max(0, (H + lam I)^-1 h)."""
    n_r, b = phi_ref.shape
    H = phi_ref.T @ phi_ref / n_r
    h = jnp.mean(psi_target, axis=0)
    return jnp.maximum(jnp.linalg.solve(H + lam * jnp.eye(b, dtype=H.dtype), h), 0.0)


def ulsif_loo_score(phi_ref: Array, psi_target: Array, lam, n_pairs: int) -> Array:
    """Closed-form leave-one-out uLSIF score (module docstring) -> scalar (lower is better).

    phi_ref (n_r, b), psi_target (n_t, b); pairs are rows 0..n_pairs-1 of both.
    """
    n_r, b = phi_ref.shape
    n_t = psi_target.shape[0]
    M = phi_ref.T @ phi_ref + lam * (n_r - 1) * jnp.eye(b, dtype=phi_ref.dtype)
    h = jnp.mean(psi_target, axis=0)
    P = phi_ref[:n_pairs].T      # (b, n) left-out ref rows
    Q = psi_target[:n_pairs].T   # (b, n) left-out target rows
    Hh = (n_t * h[:, None] - Q) / (n_t - 1)  # (b, n) columns h^(i)
    U = jnp.linalg.solve(M, Hh)
    V = jnp.linalg.solve(M, P)
    d = jnp.sum(P * V, axis=0)
    c = jnp.sum(P * U, axis=0)
    alpha = jnp.maximum((n_r - 1) * (U + V * (c / (1.0 - d))[None, :]), 0.0)
    r_ref = jnp.sum(P * alpha, axis=0)
    r_tgt = jnp.sum(Q * alpha, axis=0)
    return jnp.mean(0.5 * r_ref**2 - r_tgt)


@partial(jax.jit, static_argnames=("n_pairs",))
def _loo_grid(xr, xt, centers, sigma, lambdas, *, n_pairs: int):
    """LOO scores for one sigma and a vector of lambdas (L,) -> (L,)."""
    phi = gaussian_kernel(xr, centers, sigma)
    psi = gaussian_kernel(xt, centers, sigma)
    # lax.map, not vmap: the vmapped (batched) LAPACK solve sometimes never returned on the CPU
    # backend (all threads asleep; JAX 0.10.2, 2026-12-14); one solve per lambda in a loop does.
    return jax.lax.map(lambda lam: ulsif_loo_score(phi, psi, lam, n_pairs), lambdas)


@jax.jit
def _solve(xr, xt, centers, sigma, lam):
    return ulsif_solve(gaussian_kernel(xr, centers, sigma), gaussian_kernel(xt, centers, sigma),
                       lam)


@jax.jit
def _score(params: dict, features: dict, x: Array) -> Array:
    """x (n, D) -> (n,) log max(r(x), floor)."""
    xn = features["normalizer"].normalize(x)
    r = gaussian_kernel(xn, features["centers"], params["sigma"]) @ params["alpha"]
    return jnp.log(jnp.maximum(r, features["floor"]))


def fit_ulsif(x_ref: np.ndarray, x_target: np.ndarray, config: RatioConfig, key: PRNGKey,
              init: Optional[RatioEstimator] = None) -> RatioEstimator:
    """Fit uLSIF with LOO selection of (sigma, lambda). x_ref (N_D, D), x_target (N_S, D).

    ``init`` is accepted for interface uniformity but unused (the fit is closed-form).
    history: "sigma", "lambda", "loo_score" over the grid (row-major in sigma).
    params: {"alpha": (b,), "sigma": (), "lambda": ()}.
    """
    del init
    k_c, k_med, k_pr, k_pt = jax.random.split(key, 4)
    normalizer = fit_normalizer(np.concatenate([x_ref, x_target]), config.standardize)
    xr = normalizer.normalize(jnp.asarray(x_ref))
    xt = normalizer.normalize(jnp.asarray(x_target))
    # shuffle so the LOO pairs (first rows of each) are not ordered trajectories
    xr = xr[jax.random.permutation(k_pr, xr.shape[0])]
    xt = xt[jax.random.permutation(k_pt, xt.shape[0])]
    n_t = xt.shape[0]
    b = min(config.ulsif_n_centers, n_t)
    centers = xt[jax.random.choice(k_c, n_t, (b,), replace=False)]
    med = median_distance(jnp.concatenate([xr, xt]), k_med, config.median_subsample)
    lambdas = jnp.asarray(config.ulsif_lambdas, jnp.float32)
    n_pairs = min(xr.shape[0], n_t)
    sig_hist, lam_hist, score_hist = [], [], []
    for scale in config.ulsif_sigma_scales:
        sigma = float(scale) * med
        scores = np.asarray(_loo_grid(xr, xt, centers, jnp.float32(sigma), lambdas, n_pairs=n_pairs))
        for lam, s in zip(config.ulsif_lambdas, scores):
            sig_hist.append(sigma)
            lam_hist.append(float(lam))
            score_hist.append(float(s) if np.isfinite(s) else float("inf"))
    best = int(np.argmin(score_hist))
    sigma, lam = sig_hist[best], lam_hist[best]
    alpha = _solve(xr, xt, centers, jnp.float32(sigma), jnp.float32(lam))
    params = {"alpha": alpha, "sigma": jnp.float32(sigma), "lambda": jnp.float32(lam)}
    features = {"normalizer": normalizer, "centers": centers,
                "floor": jnp.float32(config.ulsif_floor)}
    history = {"sigma": sig_hist, "lambda": lam_hist, "loo_score": score_hist}
    return RatioEstimator(
        method="ulsif", config=config, params=params, features=features, log_offset=0.0,
        history=history, n_ref=x_ref.shape[0], n_target=x_target.shape[0], dim=x_ref.shape[1],
        score_fn=_score,
    )
