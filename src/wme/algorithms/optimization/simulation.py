"""Simulating d^pi_theta for Algorithm 3 (method.md [M12]): restart chains of the SAC actor in the model
from the data's episode starts, and the data-relative divergence box of those rollouts."""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from wme import models as wmodels
from wme import rollout as wrollout
from wme.agents.sac import SACSpec, make_policy
from wme.algorithms.optimization.config import OptimizationConfig
from wme.models.ensemble import EnsembleModel


"""init_fn(key, n) drawing rows of init_obs (M, S) uniformly (the empirical rho); the name mstep.py,
returns.py and the tests import."""


def data_state_bounds(data, config: OptimizationConfig) -> tuple[jax.Array, jax.Array]:
    """(low (S,), high (S,)) float32 of the data-relative divergence rule of ``data``'s model rollouts:
    ``wme.rollout.divergence_bounds(observations, config.divergence_factor, next_observations=...)``
    ((-inf, inf) when the factor is None); passed to the jitted rollouts as traced arrays."""
    low, high = wrollout.divergence_bounds(data.observations, config.divergence_factor,
                                           next_observations=data.next_observations)
    return jnp.asarray(low), jnp.asarray(high)


@functools.partial(jax.jit, static_argnames=("spec", "termination_fn", "gamma", "num_chains", "num_steps", "burn_in",
                                             "reward_fn"))
def _simulate(model, actor_params, init_obs, key, low, high, max_abs_state, max_abs_reward, *, spec, termination_fn,
              gamma, num_chains, num_steps, burn_in, reward_fn=None):
    cs = wrollout.restart_chain(
        key, wmodels.make_step_fn(model, reward_fn=reward_fn), make_policy(spec, actor_params), wrollout.uniform_start_sampler(init_obs), gamma=gamma,
        num_chains=num_chains, num_steps=num_steps, burn_in=burn_in, termination_fn=termination_fn,
        max_abs_state=max_abs_state, max_abs_reward=max_abs_reward, state_bounds=(low, high))
    flat = cs.flatten()
    return jnp.concatenate([flat.obs, flat.actions], axis=1)


def simulate_sac_state_actions(key, model: EnsembleModel, actor_params, spec: SACSpec, init_obs,
                               config: OptimizationConfig, *, num_samples: int, termination_fn=None,
                               reward_clip: float = np.inf, state_bounds=None, reward_fn=None) -> np.ndarray:
    """(num_samples, S + A) samples of d^pi_theta for Algorithm 3's E-step: ``config.sim_num_chains``
    restart chains of the stochastic SAC actor (``spec``, ``actor_params``) in the model (its learned
    reward) from rows of ``init_obs`` (M, S) (method.md [M2]), after ``config.sim_burn_in`` steps, each
    chain recorded for ceil(num_samples / chains) consecutive steps (correlated samples) until
    num_samples are collected. ``init_obs`` and the bounds are traced: a new dataset does not recompile.

    Not :func:`wme.algorithms.model_rollouts.simulate_state_actions` (policy evaluation): that one takes
    any policy, a static ``init_fn`` and a known ``reward_fn``, has no reward bound and records exactly
    one sample per chain (num_samples independent chains).

    A diverged step restarts its chain: ``state_bounds`` = (low (S,), high (S,)) of the divergence
    rule (:func:`estimate_weights` passes :func:`data_state_bounds` of the data; None: only
    non-finite states, |s| > config.max_abs_state and |r_hat| > reward_clip)."""
    burn = wrollout.default_burn_in(config.gamma) if config.sim_burn_in is None else int(config.sim_burn_in)
    chains = int(min(config.sim_num_chains, num_samples))
    steps = int(math.ceil(num_samples / chains))
    init_obs = jnp.asarray(init_obs, jnp.float32)
    low, high = wrollout.state_bound_arrays(state_bounds, init_obs.shape[1])
    x = _simulate(model, actor_params, init_obs, key, low, high, jnp.float32(config.max_abs_state),
                  jnp.float32(reward_clip), spec=spec, termination_fn=termination_fn, gamma=float(config.gamma),
                  num_chains=chains, num_steps=steps, burn_in=burn, reward_fn=reward_fn)
    return np.asarray(x)[:num_samples]


"""The former name of :func:`simulate_sac_state_actions` (estep.py and ``wme.algorithms.optimization``
import it)."""
