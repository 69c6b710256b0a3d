"""The restart chain of d_P^pi (method.md [M2]): samples of the discounted state-action distribution
by restarting from rho with probability 1 - gamma at every step."""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from wme.rollout.divergence import _divergence_args, _model_step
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
      step_fn: see the module docstring (static).
      policy: see the module docstring (static).
      init_fn: see the module docstring (static).
      termination_fn: see the module docstring (static).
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
        key, gamma, *_divergence_args(state_bounds, max_abs_state, max_abs_reward),
        step_fn=step_fn, policy=policy, init_fn=init_fn, termination_fn=termination_fn,
        num_chains=int(num_chains), num_steps=int(num_steps), burn_in=int(burn_in),
    )
