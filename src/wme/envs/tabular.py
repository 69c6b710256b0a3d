"""A small tabular MDP toolkit with exact answers (for tests and documentation).

The transition model is a softmax over logits, ``P_theta(s'|s,a) = softmax(theta[s,a])[s']``
with ``theta`` of shape ``(S, A, S)``, so every quantity of method.md [M1]-[M3] and [M9] has a
closed form:

- ``d = (1-gamma) rho^T (I - gamma P_pi)^{-1}``, the discounted state distribution;
- ``z(s) = grad_theta ln d(s)``, by automatic differentiation through the linear solve;
- ``eta = E_d[r] / (1-gamma)``, the expected discounted return.

JAX adapters (:func:`make_step_fn`, :func:`make_init_fn`, :func:`make_policy`) encode
a state (or action) as a float array of shape ``(B, 1)`` holding the integer index,
so the generic rollout code of :mod:`wme.rollout` runs on the tabular MDP unchanged.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from wme.types import Array, InitialStateFn, Policy, PRNGKey, StepFn


@dataclass(frozen=True, eq=False)
class TabularMDP:
    """A finite discounted MDP with a softmax-parameterised transition model.

    Shapes: S = ``n_states``, A = ``n_actions``.
    """

    theta: Array
    """(S, A, S) transition logits; P(s'|s,a) = softmax(theta[s, a])[s']."""
    pi: Array
    """(S, A) policy, rows sum to 1."""
    rho: Array
    """(S,) initial-state distribution."""
    gamma: float
    """Discount factor in [0, 1)."""
    reward: Array
    """(S, A) reward table r(s, a)."""

    def __post_init__(self):
        s, a, s2 = self.theta.shape
        if s != s2:
            raise ValueError(f"theta must have shape (S, A, S), got {self.theta.shape}")
        if self.pi.shape != (s, a) or self.rho.shape != (s,) or self.reward.shape != (s, a):
            raise ValueError(
                f"inconsistent shapes: theta {self.theta.shape}, pi {self.pi.shape} (want {(s, a)}), "
                f"rho {self.rho.shape} (want {(s,)}), reward {self.reward.shape} (want {(s, a)})"
            )
        if not 0.0 <= float(self.gamma) < 1.0:
            raise ValueError(f"gamma must lie in [0, 1), got {self.gamma}")

    @property
    def n_states(self) -> int:
        return int(self.theta.shape[0])

    @property
    def n_actions(self) -> int:
        return int(self.theta.shape[1])

    @property
    def num_params(self) -> int:
        """Number of model parameters P = S * A * S."""
        return int(self.theta.size)

    def state_distribution(self) -> Array:
        """(S,) exact d_P^pi(s)."""
        return discounted_state_distribution(self.theta, self.pi, self.rho, self.gamma)

    def state_action_distribution(self) -> Array:
        """(S, A) exact d_P^pi(s, a) = d(s) pi(a|s)."""
        return self.state_distribution()[:, None] * self.pi

    def expected_return(self) -> Array:
        """Scalar exact eta = E_d[r] / (1 - gamma)."""
        return expected_return(self.theta, self.pi, self.rho, self.gamma, self.reward)

    def step_fn(self) -> StepFn:
        return make_step_fn(self.theta, self.reward)

    def init_fn(self) -> InitialStateFn:
        return make_init_fn(self.rho)

    def policy(self) -> Policy:
        return make_policy(self.pi)


def random_mdp(
    key: PRNGKey,
    n_states: int = 5,
    n_actions: int = 2,
    *,
    gamma: float = 0.9,
    logit_scale: float = 2.0,
) -> TabularMDP:
    """A random :class:`TabularMDP`: theta ~ N(0, logit_scale^2), pi and rho from
    Dirichlet(1), rewards ~ U(-1, 1). Deterministic given ``key``."""
    theta, pi, rho, reward = _random_tables(key, logit_scale, n_states, n_actions)
    return TabularMDP(theta=theta, pi=pi, rho=rho, gamma=gamma, reward=reward)


def _dirichlet_ones(key, shape):
    """Dirichlet(1, ..., 1) draws along the last axis, as normalised Exp(1) variables
    (cheaper to compile than jax.random.dirichlet's gamma sampler)."""
    e = jax.random.exponential(key, shape)
    return e / jnp.sum(e, axis=-1, keepdims=True)


@functools.partial(jax.jit, static_argnames=("n_states", "n_actions"))
def _random_tables(key, logit_scale, n_states, n_actions):
    k_theta, k_pi, k_rho, k_r = jax.random.split(key, 4)
    theta = logit_scale * jax.random.normal(k_theta, (n_states, n_actions, n_states))
    pi = _dirichlet_ones(k_pi, (n_states, n_actions))
    rho = _dirichlet_ones(k_rho, (n_states,))
    reward = jax.random.uniform(k_r, (n_states, n_actions), minval=-1.0, maxval=1.0)
    return theta, pi, rho, reward


def transition_matrix(theta: Array) -> Array:
    """(S, A, S) logits -> (S, A, S) probabilities P(s'|s,a)."""
    return jax.nn.softmax(theta, axis=-1)


def state_transition_under_pi(theta: Array, pi: Array) -> Array:
    """(S, S) matrix P_pi(s'|s) = sum_a pi(a|s) P(s'|s,a)."""
    return jnp.einsum("sa,sat->st", pi, transition_matrix(theta))


@jax.jit
def discounted_state_distribution(theta: Array, pi: Array, rho: Array, gamma: float) -> Array:
    """(S,) exact d(s) = (1-gamma) [rho^T (I - gamma P_pi)^{-1}](s)  (method.md [M1])."""
    p_pi = state_transition_under_pi(theta, pi)
    eye = jnp.eye(p_pi.shape[0], dtype=p_pi.dtype)
    return (1.0 - gamma) * jnp.linalg.solve((eye - gamma * p_pi).T, rho)


@jax.jit
def discounted_state_action_distribution(
    theta: Array, pi: Array, rho: Array, gamma: float
) -> Array:
    """(S, A) exact d(s, a) = d(s) pi(a|s)."""
    return discounted_state_distribution(theta, pi, rho, gamma)[:, None] * pi


@jax.jit
def expected_return(theta: Array, pi: Array, rho: Array, gamma: float, reward: Array) -> Array:
    """Scalar eta = E_{d(s,a)}[r(s,a)] / (1 - gamma)  (method.md [M1])."""
    d_sa = discounted_state_action_distribution(theta, pi, rho, gamma)
    return jnp.sum(d_sa * reward) / (1.0 - gamma)


@jax.jit
def grad_log_d(theta: Array, pi: Array, rho: Array, gamma: float) -> Array:
    """(S, S*A*S) exact Jacobian z(s) = d ln d_theta(s) / d theta (method.md [M9], paper Eq. 6),
    by autodiff through the linear solve; column order is ``theta.reshape(-1)``."""

    def log_d(flat):
        return jnp.log(discounted_state_distribution(flat.reshape(theta.shape), pi, rho, gamma))

    return jax.jacobian(log_d)(theta.reshape(-1))


def log_prob(theta: Array, s: Array, a: Array, s2: Array) -> Array:
    """ln P_theta(s2|s,a) for integer index arrays of any common shape."""
    s, a, s2 = (jnp.asarray(x).astype(jnp.int32) for x in (s, a, s2))
    logp = jax.nn.log_softmax(theta, axis=-1)
    return logp[s, a, s2]


@jax.jit
def per_sample_grad_log_prob(theta: Array, s: Array, a: Array, s2: Array) -> Array:
    """(N, S*A*S) per-sample gradients g_n = grad_theta ln P_theta(s2_n|s_n,a_n) (vmap of grad)."""
    g = jax.vmap(jax.grad(log_prob), in_axes=(None, 0, 0, 0))(theta, s, a, s2)
    return g.reshape(g.shape[0], -1)


def sample_index(key: PRNGKey, probs: Array, shape: tuple[int, ...] | None = None) -> Array:
    """Draw indices from ``probs (..., K)`` (rows sum to 1) by inverse CDF -> int32 ``shape``
    (default ``probs.shape[:-1]``). Same law as ``jax.random.categorical`` on log-probs,
    but much cheaper to compile."""
    shape = probs.shape[:-1] if shape is None else tuple(shape)
    cdf = jnp.cumsum(probs, axis=-1)
    u = jax.random.uniform(key, shape + (1,), dtype=probs.dtype) * cdf[..., -1:]
    return jnp.sum(u >= cdf[..., :-1], axis=-1).astype(jnp.int32)


def _index(x: Array) -> Array:
    """(B, 1) float encoding -> (B,) int32 index."""
    return jnp.round(x[..., 0]).astype(jnp.int32)


def make_step_fn(theta: Array, reward: Array) -> StepFn:
    """StepFn on index-encoded states: ``(obs (B,1), action (B,1), key) -> (next_obs (B,1), reward (B,))``."""
    probs = transition_matrix(jnp.asarray(theta))
    reward = jnp.asarray(reward)

    def step_fn(obs, action, key):
        s, a = _index(obs), _index(action)
        s2 = sample_index(key, probs[s, a])
        return s2.astype(obs.dtype)[:, None], reward[s, a].astype(obs.dtype)

    return step_fn


def make_init_fn(rho: Array) -> InitialStateFn:
    """InitialStateFn ``(key, n) -> (n, 1)`` float-encoded indices drawn from ``rho (S,)``."""
    rho = jnp.asarray(rho)

    def init_fn(key, n):
        return sample_index(key, rho, (n,)).astype(rho.dtype)[:, None]

    return init_fn


def make_policy(pi: Array) -> Policy:
    """Policy ``(obs (B,1), key) -> action (B,1)`` float-encoded, a ~ pi(.|s)."""
    pi = jnp.asarray(pi)

    def policy(obs, key):
        a = sample_index(key, pi[_index(obs)])
        return a.astype(obs.dtype)[:, None]

    return policy


def one_hot_features(n_states: int):
    """Feature map ``obs (B,1) -> (B, n_states)`` one-hot of the encoded index."""

    def feature_fn(obs):
        return jax.nn.one_hot(_index(obs), n_states, dtype=obs.dtype)

    return feature_fn


__all__ = [
    "TabularMDP",
    "discounted_state_action_distribution",
    "discounted_state_distribution",
    "expected_return",
    "grad_log_d",
    "log_prob",
    "make_init_fn",
    "make_policy",
    "make_step_fn",
    "one_hot_features",
    "per_sample_grad_log_prob",
    "random_mdp",
    "sample_index",
    "state_transition_under_pi",
    "transition_matrix",
]
