"""Evaluating a policy during Algorithm 3: the real return in the gymnasium task and the simulated
return in the model (the two curves of the paper's Fig. 2)."""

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
from wme.algorithms.optimization.simulation import _uniform_rows


@functools.lru_cache(maxsize=16)
def _sim_eval_fn(spec: SACSpec, num_episodes: int, horizon: int, gamma: float, termination_fn, deterministic: bool):
    @jax.jit
    def run(model, actor_params, init_obs, key, low, high, max_abs_state, reward_clip):
        _, info = wrollout.discounted_returns(
            key, wmodels.make_step_fn(model), make_policy(spec, actor_params, deterministic=deterministic),
            _uniform_rows(init_obs), gamma=gamma, horizon=horizon, num_episodes=num_episodes,
            termination_fn=termination_fn, max_abs_state=max_abs_state, max_abs_reward=reward_clip,
            state_bounds=(low, high))
        return info["undiscounted_returns"], info["lengths"], info["diverged"]

    return run


def simulated_returns(key, model, actor_params, spec, init_obs, config: OptimizationConfig, *, termination_fn=None,
                      reward_clip=np.inf, state_bounds=None, return_diverged: bool = False):
    """Undiscounted predicted-reward returns of ``config.sim_eval_episodes`` model episodes from
    init_obs rows (at most eval_max_episode_steps steps): (n,) numpy; with ``return_diverged`` the pair
    (returns (n,), diverged (n,) bool). An episode ends, without that step's reward, when it diverges:
    ``state_bounds`` = (low (S,), high (S,)) (:func:`m_step` passes :func:`data_state_bounds`; None:
    no box), |s| > config.max_abs_state or |r_hat| > reward_clip."""
    fn = _sim_eval_fn(spec, int(config.sim_eval_episodes), int(config.eval_max_episode_steps), float(config.gamma),
                      termination_fn, bool(config.deterministic_eval))
    init_obs = jnp.asarray(init_obs, jnp.float32)
    low, high = wrollout.state_bound_arrays(state_bounds, init_obs.shape[1])
    r, _, div = fn(model, actor_params, init_obs, key, low, high, jnp.float32(config.max_abs_state),
                   jnp.float32(reward_clip))
    return (np.asarray(r), np.asarray(div)) if return_diverged else np.asarray(r)


def real_returns(task: str, actor_params, spec: SACSpec, config: OptimizationConfig, episodes: int, seed: int) -> dict:
    """``wme.eval.evaluate_policy_returns`` in the gymnasium task (GYM_IDS[task])."""
    from wme.eval import GYM_IDS, evaluate_policy_returns

    policy = make_policy(spec, actor_params, deterministic=config.deterministic_eval)
    return evaluate_policy_returns(GYM_IDS[task], policy, episodes=int(episodes), seed=int(seed),
                                   gamma=float(config.gamma), max_episode_steps=int(config.eval_max_episode_steps))


def plot_curves(curve: list, path: str, title: str = "") -> str:
    """Fig. 2: real and simulated return against M-step steps (one M-step's ``curve``) as a PNG
    (written to a temporary name, then renamed)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.5, 3.6))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    steps = [p["step"] for p in curve]
    sim = [p["simulated_return"] for p in curve]
    real = [np.nan if p.get("real_return") is None else p["real_return"] for p in curve]
    ax.plot(steps, real, "o-", color="tab:blue", label="real return")
    ax.plot(steps, sim, "s--", color="tab:orange", label="simulated return (model)")
    ax.set_xlabel("SAC steps in the M-step")
    ax.set_ylabel("undiscounted return")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp.png"
    fig.savefig(tmp, dpi=120, bbox_inches="tight")
    os.replace(tmp, path)
    return path
