"""A policy in a fitted ensemble: restart-chain samples of d_theta^pi (method.md [M2]) and
Monte-Carlo returns, jitted once per policy function (a :class:`wme.types.ParametricPolicy`'s
parameters are traced, so new parameters do not recompile), with the divergence box of
``wme.rollout`` passed as traced arrays."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from wme import models as wmodels
from wme import rollout as wrollout
from wme.types import ParametricPolicy


@functools.lru_cache(maxsize=None)
def _closed_apply(policy):
    """``apply(params, obs, key)`` for a plain policy callable (params unused)."""
    return lambda params, obs, key: policy(obs, key)


def split_policy(policy):
    """(static apply, traced params) of a policy: see :class:`wme.types.ParametricPolicy`."""
    if isinstance(policy, ParametricPolicy):
        return policy.apply, policy.params
    return _closed_apply(policy), None


def _box_args(model, state_bounds, max_abs_state):
    """(low (S,), high (S,), max_abs_state ()) float32 arrays of the divergence rule, passed to the
    jitted rollouts as traced values (a new dataset's bounds do not recompile); None: (-inf, inf)."""
    low, high = wrollout.state_bound_arrays(state_bounds, model.obs_dim)
    return low, high, jnp.float32(max_abs_state)


@functools.partial(
    jax.jit, static_argnames=("policy_apply", "init_fn", "reward_fn", "termination_fn", "gamma", "num_chains", "num_steps", "burn_in")
)
def _simulate_jit(model, key, policy_params, low, high, max_abs_state, *, policy_apply, init_fn, reward_fn,
                  termination_fn, gamma, num_chains, num_steps, burn_in):
    step_fn = wmodels.make_step_fn(model, reward_fn=reward_fn)
    return wrollout.restart_chain(
        key, step_fn, ParametricPolicy(policy_apply, policy_params), init_fn, gamma=gamma, num_chains=num_chains,
        num_steps=num_steps, burn_in=burn_in, termination_fn=termination_fn, max_abs_state=max_abs_state,
        state_bounds=(low, high),
    )


def _simulate(model, key, *, policy, state_bounds=None, max_abs_state=1e10, **kw):
    apply, params = split_policy(policy)
    return _simulate_jit(model, key, params, *_box_args(model, state_bounds, max_abs_state), policy_apply=apply, **kw)


@functools.partial(
    jax.jit, static_argnames=("policy_apply", "init_fn", "reward_fn", "termination_fn", "gamma", "horizon", "num_episodes")
)
def _mc_returns_jit(model, key, policy_params, low, high, max_abs_state, *, policy_apply, init_fn, reward_fn,
                    termination_fn, gamma, horizon, num_episodes):
    """(discounted returns (n,), diverged (n,) bool) of n model episodes."""
    step_fn = wmodels.make_step_fn(model, reward_fn=reward_fn)
    returns, info = wrollout.discounted_returns(
        key, step_fn, ParametricPolicy(policy_apply, policy_params), init_fn, gamma=gamma, horizon=horizon,
        num_episodes=num_episodes, termination_fn=termination_fn, max_abs_state=max_abs_state,
        state_bounds=(low, high),
    )
    return returns, info["diverged"]


def _mc_returns(model, key, *, policy, state_bounds=None, max_abs_state=1e10, **kw):
    apply, params = split_policy(policy)
    return _mc_returns_jit(model, key, params, *_box_args(model, state_bounds, max_abs_state), policy_apply=apply,
                           **kw)


def model_return_stats(model, key, policy, init_fn, *, gamma, horizon, num_episodes, reward_fn=None,
                       termination_fn=None, max_abs_state=1e10, state_bounds=None) -> dict:
    """Monte-Carlo eta_{P_theta}^pi of ``num_episodes`` model episodes: dict with estimate (mean of the
    discounted returns), standard_error and diverged_fraction (fraction of episodes ended by the
    divergence rule: ``state_bounds`` = (low (S,), high (S,)), e.g. :func:`wme.rollout.divergence_bounds`
    of the data, and |s| > max_abs_state; None: only the latter)."""
    r, div = _mc_returns(model, key, policy=policy, init_fn=init_fn, reward_fn=reward_fn,
                         termination_fn=termination_fn, gamma=gamma, horizon=horizon,
                         num_episodes=num_episodes, max_abs_state=max_abs_state, state_bounds=state_bounds)
    r = np.asarray(r)
    return {"estimate": float(r.mean()), "standard_error": float(r.std(ddof=1) / np.sqrt(len(r))),
            "diverged_fraction": wrollout.diverged_fraction(div)}


def model_return(model, key, policy, init_fn, *, gamma, horizon, num_episodes, reward_fn=None,
                 termination_fn=None, max_abs_state=1e10, state_bounds=None) -> tuple[float, float]:
    """Monte-Carlo eta_{P_theta}^pi: (mean, standard error) of :func:`model_return_stats`."""
    st = model_return_stats(model, key, policy, init_fn, gamma=gamma, horizon=horizon, num_episodes=num_episodes,
                            reward_fn=reward_fn, termination_fn=termination_fn, max_abs_state=max_abs_state,
                            state_bounds=state_bounds)
    return st["estimate"], st["standard_error"]


def simulate_state_actions(model, key, policy, init_fn, *, gamma, num_samples, burn_in=None,
                           reward_fn=None, termination_fn=None, max_abs_state=1e10, state_bounds=None,
                           num_chains=None, stride: int = 1) -> np.ndarray:
    """num_samples (s, a) pairs ~ d_{P_theta}^pi after burn-in: (n, S+A).

    ``num_chains`` None (or >= num_samples): one sample per restart chain (num_samples independent
    chains). A number C: C chains, each recorded every ``stride`` steps for ceil(n / C) samples
    (T = (ceil(n / C) - 1) stride + 1 recorded steps): every sample is still a draw of d (up to TV
    gamma^burn_in), samples of one chain are correlated, and the cost falls from n (burn_in + 1) to
    C (burn_in + T) model steps. A diverged step (``state_bounds`` (low (S,), high (S,)) or
    |s| > max_abs_state) restarts its chain."""
    burn = wrollout.default_burn_in(gamma) if burn_in is None else int(burn_in)
    n = int(num_samples)
    if int(stride) < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    chains = n if num_chains is None else max(1, min(int(num_chains), n))
    per_chain = -(-n // chains)
    steps = (per_chain - 1) * int(stride) + 1
    cs = _simulate(model, key, policy=policy, init_fn=init_fn, reward_fn=reward_fn, termination_fn=termination_fn,
                   gamma=gamma, num_chains=chains, num_steps=steps, burn_in=burn, max_abs_state=max_abs_state,
                   state_bounds=state_bounds)
    obs, act = np.asarray(cs.obs[::int(stride)]), np.asarray(cs.actions[::int(stride)])  # (per_chain, C, .)
    x = np.concatenate([obs, act], axis=-1).reshape(-1, obs.shape[-1] + act.shape[-1])
    return x[:n]
