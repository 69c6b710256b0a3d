"""Algorithm 1's local surrogate (method.md [M10], paper Eq. 5) and Algorithm 2's weighted NLL
(method.md [M11], paper Eq. 7), written on a flat parameter vector theta (P,).

``log_prob_fn(theta (P,), batch) -> (N,)`` gives ln P_theta(s'_n|s_n,a_n) for every
sample of ``batch`` (any pytree with leading axis N). :func:`flatten_log_prob_fn`
turns a pytree-parameter model into this form.

Why the surrogate works. L_hat(theta) = -(1/N) sum_n w_theta(s_n,a_n) ln P_theta(s'_n|s_n,a_n)
with w_theta = d_theta / d^D; since pi and d^D do not depend on theta,
grad w_theta(s,a) = w_theta(s,a) z_theta(s) with z = grad ln d_theta (method.md [M9]). Hence
  grad L_hat(theta_i) = -(1/N) sum_n w_n [ grad ln P_theta_i,n + ln P_theta_i,n z_n ],
which is the gradient at theta_i of
  L_i(theta) = -(1/N) sum_n w_n [ ln P_theta,n + (theta - theta_i) . (ln P_theta_i,n z_n) ].
The second term is linear in theta with coefficient c = (1/N) sum_n w_n ln P_theta_i,n z_n
(:func:`surrogate_linear_term`), computed once per outer iteration; a mini-batch
version of L_i uses the full-data c and a mini-batch mean of the first term.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from wme.types import Array, Params

FlatLogProbFn = Callable[[Array, Any], Array]


def flatten_log_prob_fn(
    log_prob_fn: Callable[[Params, Any], Array], params: Params
) -> tuple[FlatLogProbFn, Array, Callable[[Array], Params]]:
    """Flat version of a pytree-parameter log-density.

    Returns ``(flat_fn, theta0, unravel)`` with ``flat_fn(theta (P,), batch) =
    log_prob_fn(unravel(theta), batch)`` and ``theta0 = ravel(params)``.
    """
    theta0, unravel = ravel_pytree(params)

    def flat_fn(theta, batch):
        return log_prob_fn(unravel(theta), batch)

    return flat_fn, theta0, unravel


def _log_probs(log_prob_fn, theta, batch, n_expected=None):
    lp = log_prob_fn(theta, batch)
    if lp.ndim != 1 or (n_expected is not None and lp.shape[0] != n_expected):
        raise ValueError(
            f"log_prob_fn must return per-sample log-probabilities of shape (N,) = ({n_expected},), "
            f"got {lp.shape}"
        )
    return lp


def weighted_nll(log_prob_fn: FlatLogProbFn, theta: Array, batch: Any, weights: Array) -> Array:
    """Scalar -(1/N) sum_n w_n ln P_theta(s'_n|s_n,a_n) (paper Eq. 7 / Algorithm 2;
    with weights = 1 it is the ERM loss). ``weights`` has shape (N,)."""
    lp = _log_probs(log_prob_fn, theta, batch, weights.shape[0])
    return -jnp.mean(weights * lp)


def surrogate_linear_term(
    log_prob_fn: FlatLogProbFn, theta_i: Array, batch: Any, weights: Array, z: Array
) -> Array:
    """c (P,) = (1/N) sum_n w_n ln P_theta_i(s'_n|s_n,a_n) z_n, with z (N, P) = z_i(s_n)."""
    n = weights.shape[0]
    if z.shape != (n, theta_i.shape[0]):
        raise ValueError(f"z must have shape (N, P) = ({n}, {theta_i.shape[0]}), got {z.shape}")
    lp_i = jax.lax.stop_gradient(_log_probs(log_prob_fn, theta_i, batch, n))
    return (weights * lp_i) @ z / n


def local_surrogate_loss_from_term(
    log_prob_fn: FlatLogProbFn, theta: Array, theta_i: Array, batch: Any, weights: Array,
    linear_term: Array,
) -> Array:
    """Scalar L_i(theta) = -(1/N) sum_n w_n ln P_theta,n - (theta - theta_i) . c, with c
    from :func:`surrogate_linear_term` (the form for the inner optimisation loop)."""
    c = jax.lax.stop_gradient(linear_term)
    return weighted_nll(log_prob_fn, theta, batch, weights) - jnp.dot(
        theta - jax.lax.stop_gradient(theta_i), c
    )


def local_surrogate_loss(
    log_prob_fn: FlatLogProbFn, theta: Array, theta_i: Array, batch: Any, weights: Array, z: Array
) -> Array:
    """Scalar local surrogate of paper Eq. 5 (method.md [M10] step 4):
    -(1/N) sum_n w_n [ ln P_theta(s'_n|s_n,a_n) + (theta - theta_i) . (ln P_theta_i(s'_n|s_n,a_n) z_n) ].

    Args:
      log_prob_fn: ``(theta (P,), batch) -> (N,)``.
      theta: (P,) parameters being optimised.
      theta_i: (P,) parameters of the current outer iteration (treated as constant).
      batch: pytree of N offline transitions.
      weights: (N,) w_i,n (e.g. w^alpha normalised to mean 1).
      z: (N, P) z_i(s_n).
    """
    c = surrogate_linear_term(log_prob_fn, theta_i, batch, weights, z)
    return local_surrogate_loss_from_term(log_prob_fn, theta, theta_i, batch, weights, c)


__all__ = [
    "flatten_log_prob_fn",
    "local_surrogate_loss",
    "local_surrogate_loss_from_term",
    "surrogate_linear_term",
    "weighted_nll",
]
