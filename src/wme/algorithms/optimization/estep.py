"""The E-step of Algorithm 3 (method.md [M12], paper Eq. 9): the density-ratio weights
w^alpha of the offline (s, a) under (theta_i, pi_i), and the weighted re-fit of theta warm-started from theta_i."""

from __future__ import annotations

import dataclasses
from typing import Any, Optional

import jax
import numpy as np

from wme import models as wmodels
from wme import ratio as wratio
from wme.agents.sac import SACSpec
from wme.algorithms.optimization.config import OptimizationConfig
from wme.algorithms.optimization.simulation import data_state_bounds, simulate_sac_state_actions
from wme.models.ensemble import EnsembleModel
from wme.rundir import fault_point


def estimate_weights(key, model: EnsembleModel, actor_params, spec: SACSpec, data, init_obs,
                     config: OptimizationConfig, *, termination_fn=None, reward_clip: float = np.inf,
                     ratio_init=None, reward_fn=None) -> tuple[np.ndarray, Any, dict]:
    """w^alpha on the offline rows for (theta, pi) (method.md [M8], 3.6): simulate D_hat(theta, pi), fit the
    ratio d^pi_theta / d^D on (s, a), clip log w, power alpha, renormalise to mean 1.

    Returns (weights (N,), fitted ratio estimator, info). alpha = 0 gives exactly ones (same path).
    ``key`` is split into (simulation key, ratio key). ``reward_fn``: the known reward of a model that
    does not learn it (:func:`~wme.algorithms.optimization.tasks.known_reward_fn`).
    """
    k_sim, k_ratio = jax.random.split(key)
    x_off = data.inputs()
    n_sim = int(config.num_sim_samples or data.size)
    x_sim = simulate_sac_state_actions(k_sim, model, actor_params, spec, init_obs, config, num_samples=n_sim,
                                   termination_fn=termination_fn, reward_clip=reward_clip,
                                   state_bounds=data_state_bounds(data, config), reward_fn=reward_fn)
    est = wratio.fit(x_off, x_sim, config.ratio_method, key=k_ratio, config=config.ratio, init=ratio_init)
    w = np.asarray(wratio.compute_weights(est, x_off, alpha=config.alpha,
                                          clip=(-config.log_weight_clip, config.log_weight_clip)), np.float32)
    info = {"ess_fraction": float(wratio.effective_sample_size(w)) / len(w), "max_weight": float(w.max()),
            "min_weight": float(w.min()), "num_sim_samples": n_sim}
    return w, est, info


def refit_model_config(config: OptimizationConfig, model_config: wmodels.EnsembleConfig) -> wmodels.EnsembleConfig:
    """The ensemble config of the E-step re-fit: ``model_config`` with ``refit_holdout_fraction`` and
    ``refit_stopping`` where they are set."""
    over = {}
    if config.refit_holdout_fraction is not None:
        over["holdout_fraction"] = config.refit_holdout_fraction
    if config.refit_stopping is not None:
        over["stopping"] = config.refit_stopping
    return dataclasses.replace(model_config, **over) if over else model_config


@dataclasses.dataclass
class EStepResult:
    """Output of :func:`e_step`: the re-fitted model theta_{i+1}, the weights w^alpha (N,) of
    (theta_i, pi_i), the ratio estimator, the fit history and diagnostics. ``skipped`` (alpha = 0):
    theta_{i+1} is theta_i itself, the weights are ones, ``ratio`` is the ``ratio_init`` passed in and
    ``history`` is None."""

    model: EnsembleModel
    weights: np.ndarray
    ratio: Any
    history: Optional[wmodels.FitHistory]
    info: dict
    skipped: bool = False


def e_step(key, model: EnsembleModel, actor_params, spec: SACSpec, data, init_obs, config: OptimizationConfig, *,
           termination_fn=None, reward_clip: float = np.inf, ratio_init=None, reward_fn=None) -> EStepResult:
    """E-step of Algorithm 3 (method.md [M12], paper Eq. 9 with a learned reward = the weighted NLL of Eq. 7).

    ``key`` is split into (weights key, fit key): weights = :func:`estimate_weights` of
    (model = theta_i, pi_i); theta_{i+1} = ``wmodels.fit(fit key, data, refit_model_config(config,
    model.config), weights=w, init=model, max_epochs=config.refit_max_epochs)``.

    alpha = 0 skips all of it (no simulation, no ratio fit, no re-fit): w^0 = 1, so the E-step objective
    is the ERM loss theta_i already minimises, and theta_{i+1} = theta_i (the paper's remark; the authors'
    code reloads the ERM model). A warm-started re-fit on a fresh random hold-out would give the
    baseline extra, weakly validated training that alpha > 0 does not get from the same start.
    """
    if config.alpha == 0:
        n = int(data.size)
        info = {"skipped": True, "ess_fraction": 1.0, "max_weight": 1.0, "min_weight": 1.0, "num_sim_samples": 0}
        return EStepResult(model, np.ones(n, np.float32), ratio_init, None, info, skipped=True)
    k_w, k_fit = jax.random.split(key)
    w, est, info = estimate_weights(k_w, model, actor_params, spec, data, init_obs, config,
                                    termination_fn=termination_fn, reward_clip=reward_clip, ratio_init=ratio_init,
                                    reward_fn=reward_fn)
    fault_point("estep")  # between the weights and the weighted re-fit
    new_model, hist = wmodels.fit(k_fit, data, refit_model_config(config, model.config), weights=w, init=model,
                                  max_epochs=config.refit_max_epochs)
    return EStepResult(new_model, w, est, hist, info)
