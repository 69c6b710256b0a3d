"""Rollouts of a policy in a model: the restart chain of d_P^pi, Monte-Carlo returns,
and MOPO-style branched rollouts (method.md [M2], [M9], [M10] step 1; experiments.md [E0] "Simulated data",
"Divergence").

Conventions (see :mod:`wme.types`):

- ``policy(obs (B, S), key) -> action (B, A)``;
- ``step_fn(obs (B, S), action (B, A), key) -> (next_obs (B, S), reward (B,))``;
- ``init_fn(key, n) -> obs (n, S)`` samples rho;
- ``termination_fn(obs, action, next_obs) -> done (B,) bool`` (optional).

A step *diverges* when the action, the next state or the reward has a non-finite
entry, when ``|next_obs| > max_abs_state`` in some coordinate, or (if given) when
``|reward| > max_abs_reward``. A diverged step ends the episode / forces a restart;
its stored ``next_obs`` is set to the current ``obs`` and its reward to 0 (experiments.md [E0]).
``terminated`` and ``diverged`` are exclusive: a diverged step is never reported as
terminated. A terminated step keeps its (finite) reached ``next_obs`` and reward.

Every function is jitted with the callables (and sizes) as static arguments, so pass
the *same* callable objects between calls to reuse the compilation. For a model whose
parameters change (the learned ensemble), close over the parameters inside an outer
``jax.jit`` instead of building a new closure per call, e.g.::

    @jax.jit
    def simulate(params, key):
        return restart_chain(key, functools.partial(model_step, params), policy,
                             init_fn, gamma=0.99, num_chains=200, num_steps=5,
                             burn_in=700)

(inside a trace ``gamma`` may be a tracer, in which case ``burn_in`` must be given).
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from wme.types import Array, InitialStateFn, Policy, PRNGKey, StepFn, TerminationFn

#: Burn-in default: the smallest n with gamma^n <= BURN_IN_TV, at most MAX_BURN_IN.
BURN_IN_TV = 1e-3
MAX_BURN_IN = 5000


def _flatten_leading(tree):
    """Merge the two leading axes (T, C, ...) -> (T*C, ...) of every field."""
    return type(tree)(*(x.reshape((x.shape[0] * x.shape[1],) + x.shape[2:]) for x in tree))


class ChainSamples(NamedTuple):
    """Recorded steps of the restart chain; every field has leading axes (T, C).

    Pairs for extended LSDG (method.md [M9]): ``phi(obs)`` and ``phi(chain_next_obs)`` with
    ``delta = continued``; g(s, a, s') is evaluated on ``(obs, actions, next_obs)`` and
    only used where ``continued`` (there ``next_obs == chain_next_obs``).
    """

    obs: Array
    """(T, C, S) chain state s_t; its marginal is d_P^pi up to TV gamma^burn_in."""
    actions: Array
    """(T, C, A) a_t ~ pi(.|s_t)."""
    rewards: Array
    """(T, C) reward of the model step (0 where diverged)."""
    next_obs: Array
    """(T, C, S) state reached by the model step, before any restart (= obs where diverged)."""
    continued: Array
    """(T, C) bool, delta_{t+1}: True iff the next chain state is ``next_obs`` (no restart)."""
    terminated: Array
    """(T, C) bool: the termination rule fired on this step (forces a restart)."""
    diverged: Array
    """(T, C) bool: the step diverged (forces a restart)."""
    chain_next_obs: Array
    """(T, C, S) next chain state s_{t+1}: ``next_obs`` if continued else a fresh draw from rho."""

    def flatten(self) -> "ChainSamples":
        """Same fields with the (T, C) axes merged into one axis of length T*C."""
        return _flatten_leading(self)


class Rollout(NamedTuple):
    """Branched rollouts; every field has leading axes (H, B)."""

    obs: Array
    """(H, B, S) state at step h."""
    actions: Array
    """(H, B, A) action at step h."""
    rewards: Array
    """(H, B) reward (0 where diverged)."""
    next_obs: Array
    """(H, B, S) reached state (= obs where diverged)."""
    terminals: Array
    """(H, B) bool: the termination rule fired on this (valid) step."""
    valid: Array
    """(H, B) bool: the transition is real, i.e. the rollout had neither terminated nor
    diverged before step h and step h itself did not diverge."""
    diverged: Array
    """(H, B) bool: step h diverged (only flagged while the rollout was alive)."""

    def flatten(self) -> "Rollout":
        """Same fields with the (H, B) axes merged; select with ``valid``."""
        return _flatten_leading(self)


class _Step(NamedTuple):
    action: Array
    next_obs: Array
    reward: Array
    terminated: Array
    diverged: Array


def _model_step(step_fn, policy, termination_fn, obs, key, max_abs_state, max_abs_reward):
    """One step of (pi, P) from obs (B, S) with divergence / termination detection."""
    k_pi, k_step = jax.random.split(key)
    action = policy(obs, k_pi)
    next_obs, reward = step_fn(obs, action, k_step)
    next_obs = next_obs.astype(obs.dtype)
    reward = jnp.reshape(reward, obs.shape[:1]).astype(obs.dtype)
    act2 = action.reshape(action.shape[0], -1)
    diverged = (
        ~jnp.all(jnp.isfinite(next_obs), axis=-1)
        | ~jnp.all(jnp.isfinite(act2), axis=-1)
        | ~jnp.isfinite(reward)
        | jnp.any(jnp.abs(next_obs) > max_abs_state, axis=-1)
        | (jnp.abs(reward) > max_abs_reward)
    )
    if termination_fn is None:
        terminated = jnp.zeros_like(diverged)
    else:
        terminated = jnp.reshape(termination_fn(obs, action, next_obs), diverged.shape)
        terminated = terminated.astype(bool) & ~diverged
    next_obs = jnp.where(diverged[:, None], obs, next_obs)
    reward = jnp.where(diverged, jnp.zeros_like(reward), reward)
    return _Step(action, next_obs, reward, terminated, diverged)


def default_burn_in(gamma: float, tv: float = BURN_IN_TV, cap: int = MAX_BURN_IN) -> int:
    """Smallest n with gamma^n <= tv, capped at ``cap``.

    The chain started from rho is within total variation gamma^n of d after n steps:
    couple it with a stationary copy that shares the restart coins and the rho draws;
    both coincide after the first coin restart, which has happened within n steps
    except with probability gamma^n.
    """
    gamma = float(gamma)
    if gamma <= 0.0:
        return 0
    return int(min(cap, math.ceil(math.log(tv) / math.log(gamma))))


def _check_gamma(gamma, burn_in):
    try:
        g = float(gamma)
    except (TypeError, jax.errors.ConcretizationTypeError):
        if burn_in is None:
            raise ValueError(
                "gamma is traced (restart_chain called inside jit with a traced gamma); "
                "pass burn_in explicitly or make gamma a Python float"
            ) from None
        return burn_in
    if not 0.0 <= g < 1.0:
        raise ValueError(f"gamma must lie in [0, 1), got {g}")
    return default_burn_in(g) if burn_in is None else burn_in


def _check_positive(**kwargs):
    for name, value in kwargs.items():
        if int(value) != value or value <= 0:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")


@functools.partial(
    jax.jit,
    static_argnames=(
        "step_fn", "policy", "init_fn", "termination_fn", "num_chains", "num_steps", "burn_in",
    ),
)
def _restart_chain(
    key, gamma, max_abs_state, max_abs_reward, *,
    step_fn, policy, init_fn, termination_fn, num_chains, num_steps, burn_in,
):
    k_init, k_burn, k_rec = jax.random.split(key, 3)
    obs0 = init_fn(k_init, num_chains)

    def transition(obs, key):
        k_step, k_coin, k_rho = jax.random.split(key, 3)
        st = _model_step(step_fn, policy, termination_fn, obs, k_step, max_abs_state, max_abs_reward)
        coin = jax.random.bernoulli(k_coin, gamma, (num_chains,))
        continued = coin & ~st.terminated & ~st.diverged
        fresh = init_fn(k_rho, num_chains).astype(obs.dtype)
        chain_next = jnp.where(continued[:, None], st.next_obs, fresh)
        rec = ChainSamples(
            obs=obs, actions=st.action, rewards=st.reward, next_obs=st.next_obs,
            continued=continued, terminated=st.terminated, diverged=st.diverged,
            chain_next_obs=chain_next,
        )
        return chain_next, rec

    def burn_body(carry, _):
        obs, key = carry
        key, sub = jax.random.split(key)
        nxt, _ = transition(obs, sub)
        return (nxt, key), None

    def rec_body(carry, _):
        obs, key = carry
        key, sub = jax.random.split(key)
        nxt, rec = transition(obs, sub)
        return (nxt, key), rec

    (obs, _), _ = jax.lax.scan(burn_body, (obs0, k_burn), None, length=burn_in)
    _, samples = jax.lax.scan(rec_body, (obs, k_rec), None, length=num_steps)
    return samples


def restart_chain(
    key: PRNGKey,
    step_fn: StepFn,
    policy: Policy,
    init_fn: InitialStateFn,
    *,
    gamma: float,
    num_chains: int,
    num_steps: int,
    burn_in: int | None = None,
    termination_fn: TerminationFn | None = None,
    max_abs_state: float = 1e10,
    max_abs_reward: float | None = None,
) -> ChainSamples:
    """Sample (s, a) from the discounted distribution d_P^pi by the restart chain
    (method.md [M2], [M9]).

    ``num_chains`` parallel chains start from rho. At every step each chain takes a
    step of (pi, P) and then, with probability gamma, moves to the reached state;
    with probability 1-gamma it restarts from rho. A termination or divergence also
    forces a restart. The stationary law of the chain state is d_P^pi (for a task with
    terminations: the normalised sum_t gamma^t Pr(s_t = s, not yet terminated)).
    After ``burn_in`` unrecorded steps, ``num_steps`` steps are recorded.

    Args:
      key: PRNG key.
      step_fn, policy, init_fn, termination_fn: see the module docstring (static).
      gamma: discount factor in [0, 1).
      num_chains: C, number of parallel chains.
      num_steps: T, number of recorded steps per chain.
      burn_in: unrecorded steps; default :func:`default_burn_in` (smallest n with
        gamma^n <= 1e-3, at most 5000). The TV distance between the law of each
        recorded state and d is at most gamma^burn_in.
      max_abs_state: divergence threshold on |next_obs|.
      max_abs_reward: divergence threshold on |reward| (None: no threshold).

    Returns:
      :class:`ChainSamples` with arrays of leading shape (T, C). Consecutive recorded
      steps are correlated (on average a chain restarts every 1/(1-gamma) steps).
    """
    burn_in = _check_gamma(gamma, burn_in)
    _check_positive(num_chains=num_chains, num_steps=num_steps)
    if int(burn_in) != burn_in or burn_in < 0:
        raise ValueError(f"burn_in must be a non-negative integer, got {burn_in!r}")
    return _restart_chain(
        key, gamma, max_abs_state, jnp.inf if max_abs_reward is None else max_abs_reward,
        step_fn=step_fn, policy=policy, init_fn=init_fn, termination_fn=termination_fn,
        num_chains=int(num_chains), num_steps=int(num_steps), burn_in=int(burn_in),
    )


@functools.partial(
    jax.jit, static_argnames=("step_fn", "policy", "init_fn", "termination_fn", "horizon", "num_episodes"),
)
def _discounted_returns(
    key, gamma, max_abs_state, max_abs_reward, *,
    step_fn, policy, init_fn, termination_fn, horizon, num_episodes,
):
    k_init, k_run = jax.random.split(key)
    obs0 = init_fn(k_init, num_episodes)
    zeros = jnp.zeros((num_episodes,), obs0.dtype)
    false = jnp.zeros((num_episodes,), bool)

    def body(carry, _):
        obs, alive, ret, undiscounted, discount, length, term, div, key = carry
        key, sub = jax.random.split(key)
        st = _model_step(step_fn, policy, termination_fn, obs, sub, max_abs_state, max_abs_reward)
        counted = alive & ~st.diverged
        ret = ret + jnp.where(counted, discount * st.reward, 0.0)
        undiscounted = undiscounted + jnp.where(counted, st.reward, 0.0)
        length = length + counted.astype(jnp.int32)
        term = term | (alive & st.terminated)
        div = div | (alive & st.diverged)
        alive_next = alive & ~st.terminated & ~st.diverged
        obs = jnp.where(alive_next[:, None], st.next_obs, obs)
        return (obs, alive_next, ret, undiscounted, discount * gamma, length, term, div, key), None

    init = (obs0, ~false, zeros, zeros, jnp.asarray(1.0, obs0.dtype),
            jnp.zeros((num_episodes,), jnp.int32), false, false, k_run)
    (_, _, ret, undiscounted, _, length, term, div, _), _ = jax.lax.scan(
        body, init, None, length=horizon
    )
    info = {"lengths": length, "terminated": term, "diverged": div,
            "undiscounted_returns": undiscounted}
    return ret, info


def discounted_returns(
    key: PRNGKey,
    step_fn: StepFn,
    policy: Policy,
    init_fn: InitialStateFn,
    *,
    gamma: float,
    horizon: int,
    num_episodes: int,
    termination_fn: TerminationFn | None = None,
    max_abs_state: float = 1e10,
    max_abs_reward: float | None = None,
) -> tuple[Array, dict]:
    """Monte-Carlo discounted returns sum_{t<horizon} gamma^t r_t of episodes from rho.

    An episode stops accumulating after the step on which it terminates (that step's
    reward counts) or diverges (that step's reward does not count). The truncation
    bias is at most gamma^horizon max|r| / (1-gamma).

    Returns:
      returns: (num_episodes,) discounted returns.
      info: dict of (num_episodes,) arrays: ``lengths`` (counted steps), ``terminated``,
        ``diverged`` (bool) and ``undiscounted_returns``.
    """
    _check_gamma(gamma, 0)
    _check_positive(horizon=horizon, num_episodes=num_episodes)
    return _discounted_returns(
        key, gamma, max_abs_state, jnp.inf if max_abs_reward is None else max_abs_reward,
        step_fn=step_fn, policy=policy, init_fn=init_fn, termination_fn=termination_fn,
        horizon=int(horizon), num_episodes=int(num_episodes),
    )


def return_estimate(
    key: PRNGKey,
    step_fn: StepFn,
    policy: Policy,
    init_fn: InitialStateFn,
    *,
    gamma: float,
    horizon: int,
    num_episodes: int,
    termination_fn: TerminationFn | None = None,
    max_abs_state: float = 1e10,
    max_abs_reward: float | None = None,
) -> tuple[Array, Array]:
    """(mean, standard error) of :func:`discounted_returns`, an estimate of eta_P^pi."""
    if num_episodes < 2:
        raise ValueError(f"num_episodes must be >= 2 for a standard error, got {num_episodes}")
    returns, _ = discounted_returns(
        key, step_fn, policy, init_fn, gamma=gamma, horizon=horizon,
        num_episodes=num_episodes, termination_fn=termination_fn,
        max_abs_state=max_abs_state, max_abs_reward=max_abs_reward,
    )
    return jnp.mean(returns), jnp.std(returns, ddof=1) / jnp.sqrt(num_episodes)


@functools.partial(jax.jit, static_argnames=("step_fn", "policy", "termination_fn", "horizon"))
def _branched_rollout(key, start_obs, max_abs_state, max_abs_reward, *,
                      step_fn, policy, termination_fn, horizon):
    def body(carry, _):
        obs, alive, key = carry
        key, sub = jax.random.split(key)
        st = _model_step(step_fn, policy, termination_fn, obs, sub, max_abs_state, max_abs_reward)
        rec = Rollout(
            obs=obs, actions=st.action, rewards=st.reward, next_obs=st.next_obs,
            terminals=alive & st.terminated, valid=alive & ~st.diverged,
            diverged=alive & st.diverged,
        )
        alive_next = alive & ~st.terminated & ~st.diverged
        obs = jnp.where(alive_next[:, None], st.next_obs, obs)
        return (obs, alive_next, key), rec

    alive0 = jnp.ones(start_obs.shape[:1], bool)
    _, rollout = jax.lax.scan(body, (start_obs, alive0, key), None, length=horizon)
    return rollout


def branched_rollout(
    key: PRNGKey,
    step_fn: StepFn,
    policy: Policy,
    start_obs: Array,
    *,
    horizon: int,
    termination_fn: TerminationFn | None = None,
    max_abs_state: float = 1e10,
    max_abs_reward: float | None = None,
) -> Rollout:
    """MOPO-style h-step rollouts of (pi, P) from given states ``start_obs (B, S)``.

    Returns a :class:`Rollout` with leading axes (horizon, B). After a rollout
    terminates or diverges its state is frozen and ``valid`` is False; the step that
    terminates is valid (``terminals`` True), the step that diverges is not.
    """
    _check_positive(horizon=horizon)
    start_obs = jnp.asarray(start_obs)
    if start_obs.ndim != 2:
        raise ValueError(f"start_obs must have shape (B, S), got {start_obs.shape}")
    return _branched_rollout(
        key, start_obs, max_abs_state, jnp.inf if max_abs_reward is None else max_abs_reward,
        step_fn=step_fn, policy=policy, termination_fn=termination_fn, horizon=int(horizon),
    )


__all__ = [
    "BURN_IN_TV",
    "ChainSamples",
    "MAX_BURN_IN",
    "Rollout",
    "branched_rollout",
    "default_burn_in",
    "discounted_returns",
    "restart_chain",
    "return_estimate",
]
