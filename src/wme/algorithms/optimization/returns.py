"""Evaluating a policy during Algorithm 3: the real return in the gymnasium task and the simulated
return in the model (the two curves of the paper's Fig. 2), the latter both with the predicted reward
r_hat and with the penalised reward r_tilde the M-step trains on."""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp
import numpy as np

from wme import models as wmodels
from wme import rollout as wrollout
from wme.agents.sac import SACSpec, make_policy
from wme.algorithms.optimization.config import OptimizationConfig
from wme.algorithms.optimization.penalty import _clipped_penalty
from wme.rollout import uniform_start_sampler
from wme.models import error_model as werr


@functools.lru_cache(maxsize=16)
def _sim_eval_fn(spec: SACSpec, num_episodes: int, horizon: int, termination_fn, deterministic: bool, reward_fn=None):
    """Jitted model episodes of the SAC actor that sum r_hat and r_tilde over the same steps. The keys
    and the divergence / termination rule are those of ``wme.rollout.discounted_returns`` (its
    ``undiscounted_returns`` equal ``returns`` here)."""

    @jax.jit
    def run(model, actor_params, error_model, coef, init_obs, key, low, high, max_abs_state, reward_clip):
        step_fn = wmodels.make_step_fn(model, reward_fn=reward_fn)
        policy = make_policy(spec, actor_params, deterministic=deterministic)
        low = jnp.maximum(low, -max_abs_state)
        high = jnp.minimum(high, max_abs_state)
        k_init, k_run = jax.random.split(key)
        obs0 = uniform_start_sampler(init_obs)(k_init, num_episodes)
        zeros = jnp.zeros((num_episodes,), obs0.dtype)
        false = jnp.zeros((num_episodes,), bool)

        def body(carry, _):
            obs, alive, ret, pret, length, div, key = carry
            key, sub = jax.random.split(key)
            k_pi, k_step = jax.random.split(sub)
            action = policy(obs, k_pi)
            st = wrollout.checked_step(step_fn, termination_fn, obs, action, k_step, low, high, reward_clip)
            if error_model is None:
                pen = st.reward
            else:
                pen = _clipped_penalty(st.reward, werr.error_penalty(error_model, obs, st.action), coef, reward_clip)
            counted = alive & ~st.diverged
            ret = ret + jnp.where(counted, st.reward, 0.0)
            pret = pret + jnp.where(counted, pen, 0.0)
            length = length + counted.astype(jnp.int32)
            div = div | (alive & st.diverged)
            alive_next = alive & ~st.terminated & ~st.diverged
            obs = jnp.where(alive_next[:, None], st.next_obs, obs)
            return (obs, alive_next, ret, pret, length, div, key), None

        init = (obs0, ~false, zeros, zeros, jnp.zeros((num_episodes,), jnp.int32), false, k_run)
        (_, _, ret, pret, length, div, _), _ = jax.lax.scan(body, init, None, length=horizon)
        return ret, pret, length, div

    return run


def simulated_evaluation(key, model, actor_params, spec, init_obs, config: OptimizationConfig, *, error_model=None,
                         coef: float = 0.0, termination_fn=None, reward_clip=np.inf, state_bounds=None,
                         reward_fn=None) -> dict:
    """``config.sim_eval_episodes`` model episodes of the actor (deterministic with
    ``config.deterministic_eval``) from init_obs rows, at most eval_max_episode_steps steps each: numpy
    dict of (n,) arrays ``returns`` (undiscounted sum of the predicted reward r_hat), ``penalized_returns``
    (sum over the same steps of r_tilde = clip(r_hat - coef (c_hat - h_min), +-reward_clip), the reward
    the M-step trains on; = returns without ``error_model``), ``lengths`` and ``diverged`` (bool).

    An episode ends, without that step's reward, when it diverges: ``state_bounds`` = (low (S,), high (S,))
    (:func:`m_step` passes :func:`data_state_bounds`; None: no box), |s| > config.max_abs_state or
    |r_hat| > reward_clip. Since a counted step has |r_hat| <= reward_clip, r_tilde <= r_hat wherever the
    penalty coef (c_hat - h_min) is >= 0, so penalized_returns <= returns for a penalty >= 0."""
    fn = _sim_eval_fn(spec, int(config.sim_eval_episodes), int(config.eval_max_episode_steps), termination_fn,
                      bool(config.deterministic_eval), reward_fn)
    init_obs = jnp.asarray(init_obs, jnp.float32)
    low, high = wrollout.state_bound_arrays(state_bounds, init_obs.shape[1])
    r, pr, lengths, div = fn(model, actor_params, error_model, jnp.float32(coef), init_obs, key, low, high,
                             jnp.float32(config.max_abs_state), jnp.float32(reward_clip))
    return {"returns": np.asarray(r), "penalized_returns": np.asarray(pr), "lengths": np.asarray(lengths),
            "diverged": np.asarray(div)}


def simulated_returns(key, model, actor_params, spec, init_obs, config: OptimizationConfig, *, termination_fn=None,
                      reward_clip=np.inf, state_bounds=None, return_diverged: bool = False, reward_fn=None):
    """Undiscounted predicted-reward returns of ``config.sim_eval_episodes`` model episodes from
    init_obs rows (at most eval_max_episode_steps steps): (n,) numpy; with ``return_diverged`` the pair
    (returns (n,), diverged (n,) bool). :func:`simulated_evaluation` without a penalty."""
    ev = simulated_evaluation(key, model, actor_params, spec, init_obs, config, termination_fn=termination_fn,
                              reward_clip=reward_clip, state_bounds=state_bounds, reward_fn=reward_fn)
    return (ev["returns"], ev["diverged"]) if return_diverged else ev["returns"]


def real_returns(task: str, actor_params, spec: SACSpec, config: OptimizationConfig, episodes: int, seed: int) -> dict:
    """``wme.eval.evaluate_policy_returns`` in the gymnasium task (:func:`~wme.algorithms.optimization.tasks.gym_id`)."""
    from wme.algorithms.optimization.tasks import gym_id
    from wme.eval import evaluate_policy_returns

    policy = make_policy(spec, actor_params, deterministic=config.deterministic_eval)
    return evaluate_policy_returns(gym_id(task), policy, episodes=int(episodes), seed=int(seed),
                                   gamma=float(config.gamma), max_episode_steps=int(config.eval_max_episode_steps))


def plot_curves(curve: list, path: str, title: str = "") -> str:
    """Fig. 2: real return and simulated return (r_hat) against M-step steps (one M-step's ``curve``),
    with the penalised simulated return (r_tilde, the reward SAC trains on) where the points have it,
    as a PNG (written to a temporary name, then renamed)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.5, 3.6))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    steps = [p["step"] for p in curve]
    sim = [p["simulated_return"] for p in curve]
    real = [np.nan if p.get("real_return") is None else p["real_return"] for p in curve]
    ax.plot(steps, real, "o-", color="tab:blue", label="real return")
    ax.plot(steps, sim, "s--", color="tab:orange", label="simulated return (model, r_hat)")
    if any(p.get("simulated_penalized_return") is not None for p in curve):
        pen = [np.nan if p.get("simulated_penalized_return") is None else p["simulated_penalized_return"]
               for p in curve]
        ax.plot(steps, pen, "^:", color="tab:red", label="penalised simulated return (r_tilde)")
    ax.set_xlabel("SAC steps in the M-step")
    ax.set_ylabel("undiscounted return")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    from wme.rundir import atomic_path

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, bbox_inches="tight", format="png")
    return path
