"""Monte-Carlo discounted returns of a policy in a model (episodes ended by termination,
divergence or the horizon)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from wme.rollout.chains import _check_gamma, _check_positive
from wme.rollout.divergence import _divergence_args, _model_step
from wme.types import Array, InitialStateFn, Policy, PRNGKey, StepFn, TerminationFn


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
        key, gamma, *_divergence_args(state_bounds, max_abs_state, max_abs_reward),
        step_fn=step_fn, policy=policy, init_fn=init_fn, termination_fn=termination_fn,
        horizon=int(horizon), num_episodes=int(num_episodes),
    )


def return_estimate(
    key: PRNGKey, step_fn: StepFn, policy: Policy, init_fn: InitialStateFn, *, num_episodes: int, **rollout_kwargs,
) -> tuple[Array, Array]:
    """(mean, standard error) of :func:`discounted_returns`, an estimate of eta_P^pi:
    mean_i R_i and std_i(R_i; ddof 1) / sqrt(num_episodes) over the ``num_episodes`` returns R_i.
    ``rollout_kwargs`` (gamma, horizon, termination_fn and the divergence rule) go to :func:`discounted_returns`."""
    if num_episodes < 2:
        raise ValueError(f"num_episodes must be >= 2 for a standard error, got {num_episodes}")
    returns, _ = discounted_returns(key, step_fn, policy, init_fn, num_episodes=num_episodes, **rollout_kwargs)
    return jnp.mean(returns), jnp.std(returns, ddof=1) / jnp.sqrt(num_episodes)
