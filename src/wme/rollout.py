"""Rollouts of a policy in a model: the restart chain of d_P^pi, Monte-Carlo returns,
and MOPO-style branched rollouts (method.md [M2], [M9], [M10] step 1; experiments.md [E0] "Simulated data",
"Divergence").

Conventions (see :mod:`wme.types`):

- ``policy(obs (B, S), key) -> action (B, A)``;
- ``step_fn(obs (B, S), action (B, A), key) -> (next_obs (B, S), reward (B,))``;
- ``init_fn(key, n) -> obs (n, S)`` samples rho;
- ``termination_fn(obs, action, next_obs) -> done (B,) bool`` (optional).

A step *diverges* when the action, the next state or the reward has a non-finite
entry, when ``next_obs`` leaves the state box ``low <= s <= high`` in some coordinate
(``state_bounds=(low, high)``, arrays of shape (S,), intersected with
``|s| <= max_abs_state``), or (if given) when ``|reward| > max_abs_reward``. A diverged step
ends the episode / forces a restart; its stored ``next_obs`` is set to the current ``obs``
and its reward to 0 (experiments.md [E0]).

The data-relative box (the default of every routine that has a dataset: model-based
evaluation, the OPE benchmark, Algorithm 3) is :func:`divergence_bounds`: the data's
per-dimension range widened by ``factor`` (default :data:`DEFAULT_DIVERGENCE_FACTOR` = 1)
times that range on each side. The functions here default to ``state_bounds=None``: only
non-finite values and ``|s| > max_abs_state`` (1e10) diverge.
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

import warnings

import jax
import jax.numpy as jnp
import numpy as np

from wme.types import Array, InitialStateFn, Policy, PRNGKey, StepFn, TerminationFn

#: Burn-in default: the smallest n with gamma^n <= BURN_IN_TV, at most MAX_BURN_IN.
BURN_IN_TV = 1e-3
MAX_BURN_IN = 5000

#: Default widening factor f of :func:`divergence_bounds`.
DEFAULT_DIVERGENCE_FACTOR = 1.0
#: Default floor of the per-dimension width in :func:`divergence_bounds` (absolute, state units).
DIVERGENCE_MIN_WIDTH = 1.0
#: :func:`warn_if_diverged` warns above this fraction of diverged model episodes.
DIVERGED_WARN_FRACTION = 0.05


def divergence_bounds(
    observations,
    factor: float | None = DEFAULT_DIVERGENCE_FACTOR,
    *,
    next_observations=None,
    min_width: float = DIVERGENCE_MIN_WIDTH,
) -> tuple[np.ndarray, np.ndarray]:
    """The data-relative state box of the divergence rule: (low (S,), high (S,)) float32.

    With m_j, M_j the minimum and maximum of dimension j over ``observations`` (N, S) and
    ``next_observations`` (N', S) (if given) and the width w_j = max(M_j - m_j, min_width),
      low_j = m_j - f w_j,   high_j = M_j + f w_j.
    A model step whose next state leaves [low, high] in some coordinate diverges: the episode
    ends there and that step's reward is not counted (module docstring).

    Why f = 1 (the default): the box is then three times as wide as the data in every
    dimension. A state one whole data range beyond what was ever observed has no data support,
    so the model is extrapolating there; a policy better or worse than the behaviour one still
    fits (e.g. a forward velocity up to twice the data's fastest), while a model that blows up
    grows geometrically and leaves the box within a few steps, long before its rewards reach
    the 1e8 scale the old |s| > 1e10 rule allowed (HalfCheetah OPE estimates of -3e8).
    The width floor (default 1.0, below the range of every non-constant dimension of the
    MuJoCo and pendulum data) keeps a constant dimension of the data from diverging at the
    first step: a model's small per-step noise there (std ~exp(-5) for a log-variance at
    MOPO's bound of -10) random-walks ~0.2 over 1000 steps.

    ``factor=None`` returns the unbounded box (-inf, +inf): only non-finite states and
    ``|s| > max_abs_state`` then diverge (the behaviour before this rule).
    """
    obs = np.asarray(observations, np.float64)
    if obs.ndim != 2 or obs.shape[0] == 0:
        raise ValueError(f"observations must have shape (N, S) with N >= 1, got {obs.shape}")
    if next_observations is not None:
        nxt = np.asarray(next_observations, np.float64)
        if nxt.ndim != 2 or nxt.shape[1] != obs.shape[1]:
            raise ValueError(f"next_observations must have shape (N, {obs.shape[1]}), got {nxt.shape}")
        obs = np.concatenate([obs, nxt], axis=0)
    if factor is None:
        inf = np.full(obs.shape[1], np.inf, np.float32)
        return -inf, inf
    if not (isinstance(factor, (int, float, np.number)) and np.isfinite(factor) and factor >= 0):
        raise ValueError(f"divergence factor must be a finite number >= 0 or None, got {factor!r}")
    if not (isinstance(min_width, (int, float, np.number)) and np.isfinite(min_width) and min_width > 0):
        raise ValueError(f"min_width must be a finite number > 0, got {min_width!r}")
    if not np.isfinite(obs).all():
        raise ValueError("observations contain non-finite values; the data box of the divergence rule "
                         "needs finite data (clean the dataset or pass factor=None)")
    lo, hi = obs.min(axis=0), obs.max(axis=0)
    width = np.maximum(hi - lo, float(min_width))
    return (lo - factor * width).astype(np.float32), (hi + factor * width).astype(np.float32)


def diverged_fraction(diverged) -> float:
    """Fraction of True entries of a bool array of per-episode divergence flags (0.0 if empty)."""
    d = np.asarray(diverged, bool)
    return float(d.mean()) if d.size else 0.0


def warn_if_diverged(fraction: float, what: str, factor: float | None, how: str,
                     threshold: float = DIVERGED_WARN_FRACTION) -> bool:
    """``warnings.warn`` (RuntimeWarning) when more than ``threshold`` (default 5 %) of model
    episodes diverged; returns whether it warned. ``what`` names the episodes, ``how`` says how
    to change the rule (e.g. the config field)."""
    if fraction is None or not fraction > threshold:
        return False
    rule = ("non-finite or |s| > max_abs_state" if factor is None else
            f"non-finite, or a state outside the data's per-dimension range widened by "
            f"factor={factor:g} x that range on each side")
    warnings.warn(
        f"{fraction:.1%} of {what} diverged (warning above {threshold:.0%}; divergence rule: {rule}). "
        f"A diverged episode ends there and earns no further reward, so the model's estimates are "
        f"unreliable there. Change the rule with {how}.",
        RuntimeWarning, stacklevel=3,
    )
    return True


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


def _state_box(state_bounds, max_abs_state):
    """(low, high) float32 of the divergence box: ``state_bounds`` (arrays of shape (S,) or ())
    intersected with [-max_abs_state, max_abs_state]; traced values are fine."""
    m = jnp.asarray(max_abs_state, jnp.float32)
    if jnp.ndim(m) != 0:
        raise ValueError(f"max_abs_state must be a scalar, got shape {jnp.shape(m)}")
    if state_bounds is None:
        return -m, m
    try:
        low, high = state_bounds
    except (TypeError, ValueError):
        raise ValueError("state_bounds must be a pair (low, high) of arrays of shape (S,)") from None
    low, high = jnp.asarray(low, jnp.float32), jnp.asarray(high, jnp.float32)
    if low.ndim > 1 or low.shape != high.shape:
        raise ValueError(f"state_bounds must be two arrays of the same shape (S,), got {low.shape} and {high.shape}")
    return jnp.maximum(low, -m), jnp.minimum(high, m)


def _model_step(step_fn, policy, termination_fn, obs, key, low, high, max_abs_reward):
    """One step of (pi, P) from obs (B, S) with divergence / termination detection; a next state
    with some coordinate j outside [low_j, high_j] (low, high of shape (S,) or ()) diverges."""
    if jnp.ndim(low) == 1 and jnp.shape(low)[0] != obs.shape[-1]:
        raise ValueError(f"state_bounds have {jnp.shape(low)[0]} dimensions but the states have {obs.shape[-1]}")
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
        | jnp.any((next_obs < low) | (next_obs > high), axis=-1)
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
    key, gamma, low, high, max_abs_reward, *,
    step_fn, policy, init_fn, termination_fn, num_chains, num_steps, burn_in,
):
    k_init, k_burn, k_rec = jax.random.split(key, 3)
    obs0 = init_fn(k_init, num_chains)

    def transition(obs, key):
        k_step, k_coin, k_rho = jax.random.split(key, 3)
        st = _model_step(step_fn, policy, termination_fn, obs, k_step, low, high, max_abs_reward)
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
    state_bounds: tuple[Array, Array] | None = None,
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
      max_abs_state: divergence threshold on |next_obs| (applies with state_bounds too).
      max_abs_reward: divergence threshold on |reward| (None: no threshold).
      state_bounds: (low (S,), high (S,)): a next state outside the box diverges
        (e.g. :func:`divergence_bounds` of the data); None: only max_abs_state.

    Returns:
      :class:`ChainSamples` with arrays of leading shape (T, C). Consecutive recorded
      steps are correlated (on average a chain restarts every 1/(1-gamma) steps).
    """
    burn_in = _check_gamma(gamma, burn_in)
    _check_positive(num_chains=num_chains, num_steps=num_steps)
    if int(burn_in) != burn_in or burn_in < 0:
        raise ValueError(f"burn_in must be a non-negative integer, got {burn_in!r}")
    return _restart_chain(
        key, gamma, *_state_box(state_bounds, max_abs_state),
        jnp.inf if max_abs_reward is None else max_abs_reward,
        step_fn=step_fn, policy=policy, init_fn=init_fn, termination_fn=termination_fn,
        num_chains=int(num_chains), num_steps=int(num_steps), burn_in=int(burn_in),
    )


@functools.partial(
    jax.jit, static_argnames=("step_fn", "policy", "init_fn", "termination_fn", "horizon", "num_episodes"),
)
def _discounted_returns(
    key, gamma, low, high, max_abs_reward, *,
    step_fn, policy, init_fn, termination_fn, horizon, num_episodes,
):
    k_init, k_run = jax.random.split(key)
    obs0 = init_fn(k_init, num_episodes)
    zeros = jnp.zeros((num_episodes,), obs0.dtype)
    false = jnp.zeros((num_episodes,), bool)

    def body(carry, _):
        obs, alive, ret, undiscounted, discount, length, term, div, key = carry
        key, sub = jax.random.split(key)
        st = _model_step(step_fn, policy, termination_fn, obs, sub, low, high, max_abs_reward)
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
    state_bounds: tuple[Array, Array] | None = None,
) -> tuple[Array, dict]:
    """Monte-Carlo discounted returns sum_{t<horizon} gamma^t r_t of episodes from rho.

    An episode stops accumulating after the step on which it terminates (that step's
    reward counts) or diverges (that step's reward does not count; divergence rule: module
    docstring, ``state_bounds`` / ``max_abs_state`` / ``max_abs_reward`` as in
    :func:`restart_chain`). The truncation bias is at most gamma^horizon max|r| / (1-gamma).

    Returns:
      returns: (num_episodes,) discounted returns.
      info: dict of (num_episodes,) arrays: ``lengths`` (counted steps), ``terminated``,
        ``diverged`` (bool) and ``undiscounted_returns``.
    """
    _check_gamma(gamma, 0)
    _check_positive(horizon=horizon, num_episodes=num_episodes)
    return _discounted_returns(
        key, gamma, *_state_box(state_bounds, max_abs_state),
        jnp.inf if max_abs_reward is None else max_abs_reward,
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
    state_bounds: tuple[Array, Array] | None = None,
) -> tuple[Array, Array]:
    """(mean, standard error) of :func:`discounted_returns`, an estimate of eta_P^pi."""
    if num_episodes < 2:
        raise ValueError(f"num_episodes must be >= 2 for a standard error, got {num_episodes}")
    returns, _ = discounted_returns(
        key, step_fn, policy, init_fn, gamma=gamma, horizon=horizon,
        num_episodes=num_episodes, termination_fn=termination_fn,
        max_abs_state=max_abs_state, max_abs_reward=max_abs_reward, state_bounds=state_bounds,
    )
    return jnp.mean(returns), jnp.std(returns, ddof=1) / jnp.sqrt(num_episodes)


@functools.partial(jax.jit, static_argnames=("step_fn", "policy", "termination_fn", "horizon"))
def _branched_rollout(key, start_obs, low, high, max_abs_reward, *,
                      step_fn, policy, termination_fn, horizon):
    def body(carry, _):
        obs, alive, key = carry
        key, sub = jax.random.split(key)
        st = _model_step(step_fn, policy, termination_fn, obs, sub, low, high, max_abs_reward)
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
    state_bounds: tuple[Array, Array] | None = None,
) -> Rollout:
    """MOPO-style h-step rollouts of (pi, P) from given states ``start_obs (B, S)``
    (divergence: ``state_bounds`` / ``max_abs_state`` / ``max_abs_reward`` as in :func:`restart_chain`).

    Returns a :class:`Rollout` with leading axes (horizon, B). After a rollout
    terminates or diverges its state is frozen and ``valid`` is False; the step that
    terminates is valid (``terminals`` True), the step that diverges is not.
    """
    _check_positive(horizon=horizon)
    start_obs = jnp.asarray(start_obs)
    if start_obs.ndim != 2:
        raise ValueError(f"start_obs must have shape (B, S), got {start_obs.shape}")
    return _branched_rollout(
        key, start_obs, *_state_box(state_bounds, max_abs_state),
        jnp.inf if max_abs_reward is None else max_abs_reward,
        step_fn=step_fn, policy=policy, termination_fn=termination_fn, horizon=int(horizon),
    )


__all__ = [
    "BURN_IN_TV",
    "ChainSamples",
    "DEFAULT_DIVERGENCE_FACTOR",
    "DIVERGED_WARN_FRACTION",
    "DIVERGENCE_MIN_WIDTH",
    "MAX_BURN_IN",
    "Rollout",
    "branched_rollout",
    "default_burn_in",
    "discounted_returns",
    "diverged_fraction",
    "divergence_bounds",
    "restart_chain",
    "return_estimate",
    "warn_if_diverged",
]
