"""Extended LSDG: a linear estimate of z_theta(s) = grad_theta ln d_{P_theta}^pi(s)
(method.md [M9], paper Eq. 6; LSTD-style as in Morimura et al. 2010, extended from policy
to model parameters).

Derivation. The discounted state distribution solves
  d(s') = (1-gamma) rho(s') + gamma sum_{s,a} d(s) pi(a|s) P_theta(s'|s,a).
Differentiating in theta (rho and pi do not depend on theta) and writing
d z = grad d, g(s,a,s') = grad_theta ln P_theta(s'|s,a):
  d(s') z(s') = gamma sum_{s,a} d(s) pi(a|s) P_theta(s'|s,a) [ z(s) + g(s,a,s') ].
On the restart chain (:func:`wme.rollout.restart_chain`: with probability gamma a step
of (pi, P_theta), delta = 1; otherwise a restart from rho, delta = 0) the pair
(s, s_next) has s ~ d and s_next ~ d, and the right-hand side divided by d(s') is a
conditional expectation given s_next = s':
  z(s') = E[ delta * (z(s) + g(s, a, s_next)) | s_next = s' ].
So z is the fixed point of a BACKWARD Bellman equation with "reward" delta * g; the
operator z -> E[delta z(s) | s_next] has modulus gamma in L1(d), hence the fixed point
is unique. Summing d z over states gives E_d[z] = grad sum_s d(s) = 0.

Estimator. With z(s) ~ Omega^T phi(s), Omega of shape (K, P), require the Bellman
residual to be orthogonal to the features of s_next (a Galerkin / LSTD(0) projection):
  E[ phi(s_next) (phi(s_next) - delta phi(s))^T ] Omega = E[ phi(s_next) delta g^T ],
i.e. A Omega = B, solved with a ridge (A + ridge I) Omega = B for all P parameters at
once. With one-hot features of a finite state space this is exact in the limit of
many samples. Finally ``centre`` subtracts the sample mean of z over the simulated
next states so that E_d[z] = 0 holds on the sample.

Limitation: with a termination rule the chain also restarts after terminations, whose
rate depends on theta; the extra term rho(s') grad(restart rate) of the derivative is
not modelled (the estimator is exact for tasks that do not terminate, e.g. the
pendulum of experiments.md [E1]; centring absorbs its constant part).

Shapes: M = number of chain pairs, K = features, P = model parameters.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from wme.types import Array, Params


class ZEstimate(NamedTuple):
    """Linear estimate z(s) = phi(s) @ omega - mean_shift."""

    omega: Array
    """(K, P) coefficients."""
    mean_shift: Array
    """(P,) subtracted so that the mean of z over the simulated next states is 0."""

    def apply(self, phi: Array) -> Array:
        """phi (N, K) -> z (N, P)."""
        return phi @ self.omega - self.mean_shift

    def __call__(self, feature_fn: Callable[[Array], Array], states: Array) -> Array:
        """z at arbitrary ``states (N, S)`` -> (N, P)."""
        return self.apply(feature_fn(states))


def evaluate_z(estimate: ZEstimate, feature_fn: Callable[[Array], Array], states: Array) -> Array:
    """z(states) = phi(states) @ Omega - mean_shift, (N, S) -> (N, P)."""
    return estimate.apply(feature_fn(states))


def _check(phi_s, phi_next, delta, g, weights):
    m, k = phi_s.shape
    if phi_next.shape != (m, k):
        raise ValueError(f"phi_s {phi_s.shape} and phi_next {phi_next.shape} must both be (M, K)")
    if delta.shape != (m,):
        raise ValueError(f"delta must have shape (M,) = ({m},), got {delta.shape}")
    if g.ndim != 2 or g.shape[0] != m:
        raise ValueError(f"g must have shape (M, P) with M = {m}, got {g.shape}")
    if weights is not None and weights.shape != (m,):
        raise ValueError(f"weights must have shape (M,) = ({m},), got {weights.shape}")


@jax.jit
def lsdg_moments(
    phi_s: Array, phi_next: Array, delta: Array, g: Array, weights: Array | None = None
) -> tuple[Array, Array, Array]:
    """Sample moments of the LSDG system.

    Args:
      phi_s: (M, K) features of the chain states s_t.
      phi_next: (M, K) features of the next chain states s_{t+1} (restart draws where delta = 0).
      delta: (M,) 1/True where s_{t+1} is a model step from s_t, 0/False for a restart.
      g: (M, P) grad_theta ln P_theta(s_{t+1}|s_t,a_t); rows with delta = 0 are ignored
        (they may hold anything, even NaN).
      weights: optional (M,) non-negative sample weights (default uniform), e.g. exact
        probabilities of an enumerated population.

    Returns:
      A (K, K) = mean phi'(phi' - delta phi)^T, B (K, P) = mean phi' delta g^T,
      phi_bar (K,) = mean phi'.
    """
    _check(phi_s, phi_next, delta, g, weights)
    dt = phi_next.dtype
    delta_b = delta.astype(bool)
    w = jnp.ones(delta.shape, dt) if weights is None else weights.astype(dt)
    w = w / jnp.sum(w)
    deltaf = delta_b.astype(dt)
    g = jnp.where(delta_b[:, None], g.astype(dt), 0.0)
    wphi = phi_next * w[:, None]
    a = wphi.T @ (phi_next - deltaf[:, None] * phi_s)
    b = wphi.T @ g
    return a, b, jnp.sum(wphi, axis=0)


@jax.jit
def solve_omega(a: Array, b: Array, ridge: float = 1e-3) -> Array:
    """Omega (K, P) solving (A + ridge I) Omega = B."""
    return jnp.linalg.solve(a + ridge * jnp.eye(a.shape[0], dtype=a.dtype), b)


@jax.jit
def estimate_z(phi_s: Array, phi_next: Array, delta: Array, g: Array, *, ridge: float = 1e-3,
               weights: Array | None = None) -> ZEstimate:
    """The centred extended-LSDG estimate: Omega (K, P) solving (A + ridge I) Omega = B, with
    A = mean phi(s')(phi(s') - delta phi(s))^T and B = mean phi(s') delta g^T (the module docstring and
    :func:`lsdg_moments` for the arguments), and mean_shift = phi_bar @ Omega, phi_bar = mean phi(s')
    (as :func:`centre`: z has mean 0 over the simulated next states)."""
    a, b, phi_bar = lsdg_moments(phi_s, phi_next, delta, g, weights)
    omega = solve_omega(a, b, ridge)
    return ZEstimate(omega, phi_bar @ omega)


@jax.jit
def estimate_omega(phi_s: Array, phi_next: Array, delta: Array, g: Array, *, ridge: float = 1e-3,
                   weights: Array | None = None) -> Array:
    """Omega (K, P) of :func:`estimate_z`, uncentred."""
    return estimate_z(phi_s, phi_next, delta, g, ridge=ridge, weights=weights).omega


@jax.jit
def centre(omega: Array, phi_next: Array, weights: Array | None = None) -> ZEstimate:
    """ZEstimate whose z has (weighted) mean 0 over the simulated next states ``phi_next (M, K)``."""
    if weights is None:
        phi_bar = jnp.mean(phi_next, axis=0)
    else:
        phi_bar = weights @ phi_next / jnp.sum(weights)
    return ZEstimate(omega, phi_bar @ omega)


def per_sample_grads(
    log_prob_fn: Callable[[Params, Any], Array], params: Params, batch: Any
) -> Array:
    """g (N, P): row n is ravel(grad_params ln P(batch_n)), by vmap of grad.

    ``log_prob_fn(params, batch) -> (N,)`` is batched over the leading axis of every
    leaf of ``batch``; ``P`` is the size of ``ravel_pytree(params)``.
    """

    def one(sample):
        single = jax.tree_util.tree_map(lambda x: x[None], sample)
        grad = jax.grad(lambda p: log_prob_fn(p, single)[0])(params)
        return ravel_pytree(grad)[0]

    return jax.vmap(one)(batch)


@functools.partial(jax.jit, static_argnames=("log_prob_fn", "feature_fn", "chunk_size"))
def _from_transitions(params, obs, actions, next_obs, chain_next_obs, continued, ridge,
                      *, log_prob_fn, feature_fn, chunk_size):
    m = obs.shape[0]
    n_chunks = -(-m // chunk_size)
    idx = jnp.arange(n_chunks * chunk_size) % m
    mask = (jnp.arange(n_chunks * chunk_size) < m).reshape(n_chunks, chunk_size)

    def chunked(x):
        return x[idx].reshape((n_chunks, chunk_size) + x.shape[1:])

    xs = (chunked(obs), chunked(actions), chunked(next_obs), chunked(chain_next_obs),
          chunked(continued.astype(bool)), mask)
    k = feature_fn(obs[:1]).shape[-1]
    p = ravel_pytree(params)[0].size
    dt = obs.dtype

    def body(carry, x):
        a_sum, b_sum, phi_sum = carry
        s, act, s2, s_next, delta, valid = x
        phi_s, phi_n = feature_fn(s), feature_fn(s_next)
        g = per_sample_grads(log_prob_fn, params, (s, act, s2))
        delta = delta & valid
        g = jnp.where(delta[:, None], g, 0.0)
        wphi = phi_n * valid[:, None].astype(dt)
        a_sum = a_sum + wphi.T @ (phi_n - delta[:, None].astype(dt) * phi_s)
        b_sum = b_sum + wphi.T @ g.astype(dt)
        return (a_sum, b_sum, phi_sum + jnp.sum(wphi, axis=0)), None

    init = (jnp.zeros((k, k), dt), jnp.zeros((k, p), dt), jnp.zeros((k,), dt))
    (a_sum, b_sum, phi_sum), _ = jax.lax.scan(body, init, xs)
    omega = solve_omega(a_sum / m, b_sum / m, ridge)
    return ZEstimate(omega, (phi_sum / m) @ omega)


def estimate_z_from_transitions(
    log_prob_fn: Callable[[Params, Any], Array],
    params: Params,
    feature_fn: Callable[[Array], Array],
    obs: Array,
    actions: Array,
    next_obs: Array,
    chain_next_obs: Array,
    continued: Array,
    *,
    ridge: float = 1e-3,
    chunk_size: int = 4096,
) -> ZEstimate:
    """Extended-LSDG z from restart-chain pairs, without materialising the (M, P) gradients.

    Args:
      log_prob_fn: ``log_prob_fn(params, (obs (N,S), actions (N,A), next_obs (N,S))) -> (N,)``
        the model's ln P_theta(s'|s,a) (static: pass the same object to reuse compilation).
      params: model parameters theta_i (any pytree; P = its flattened size).
      feature_fn: ``phi(obs (N, S)) -> (N, K)`` (static).
      obs, actions, next_obs, chain_next_obs, continued: (M, ...) flattened
        :class:`wme.rollout.ChainSamples` fields.
      ridge: ridge added to A.
      chunk_size: pairs processed per scan step (memory ~ chunk_size * P floats).

    Returns:
      ZEstimate, centred on the simulated next states.
    """
    m = obs.shape[0]
    for name, arr in (("actions", actions), ("next_obs", next_obs),
                      ("chain_next_obs", chain_next_obs), ("continued", continued)):
        if arr.shape[0] != m:
            raise ValueError(f"{name} has {arr.shape[0]} rows but obs has {m}; pass flattened chain samples")
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be positive, got {chunk_size}")
    return _from_transitions(
        params, obs, actions, next_obs, chain_next_obs, continued, ridge,
        log_prob_fn=log_prob_fn, feature_fn=feature_fn, chunk_size=int(min(chunk_size, m)),
    )

