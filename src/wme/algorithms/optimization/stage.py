"""The model stage of one iteration of Algorithm 3 (method.md [M12]): the ERM fit (iteration 0) or the
E-step (iterations i >= 1), then c_hat, h_min and b_hat. One home for it: :func:`~wme.algorithms.optimization.
loop.optimize` (one seed, crash-safe run directory) and :func:`~wme.algorithms.optimization.seeds.optimize_seeds`
(several seeds, M-steps vmapped) both call :func:`model_stage`."""

from __future__ import annotations

import dataclasses
import time
from typing import Any, Optional

import numpy as np

from wme import models as wmodels
from wme.agents.sac import SACSpec
from wme.algorithms.optimization.config import OptimizationConfig
from wme.algorithms.optimization.estep import e_step, estimate_weights
from wme.algorithms.optimization.penalty import b_hat_authors, b_hat_paper, penalty_coefficient, penalty_scale
from wme.models import error_model as werr
from wme.models.ensemble import EnsembleModel
from wme.models.error_model import ErrorModel


def penalty_size(rewards, nll, coef: float, h_min: float, reward_clip: float) -> dict:
    """The penalty's size on the offline rows: ``offline_penalty_mean`` = mean_n |r_tilde_n - r_n| with
    r_tilde_n = clip(r_n - coef (nll_n - h_min), +-reward_clip) (what the penalised offline rows of the
    M-step lose, whether or not ``penalise_offline_rows`` is on), ``reward_abs_mean`` = mean_n |r_n| and
    ``penalty_relative`` = their ratio."""
    r = np.asarray(rewards, np.float64)
    r_tilde = np.clip(r - float(coef) * (np.asarray(nll, np.float64) - float(h_min)), -reward_clip, reward_clip)
    pen = float(np.mean(np.abs(r_tilde - r)))
    mean_abs = float(np.mean(np.abs(r)))
    return {"offline_penalty_mean": pen, "reward_abs_mean": mean_abs, "penalty_relative": pen / max(mean_abs, 1e-12)}


def first_members_as_elites(model: EnsembleModel) -> EnsembleModel:
    """``model`` with elites 0 .. num_elites - 1 (``OptimizationConfig.reload_elites="first"``: the authors'
    code saves no elite indices, so a reloaded model uses its first num_elites members)."""
    import jax.numpy as jnp

    k = int(model.config.num_elites)
    return model.replace(elites=jnp.arange(k, dtype=jnp.int32))


@dataclasses.dataclass
class StageResult:
    """What :func:`model_stage` returns: ``stage`` (the JSON-able record: h_min, weighted_loss, b_hat and
    both formulas, penalty_coef, penalty size, the fit and weight diagnostics, seconds), the model
    theta_{i+1}, the error model c_hat, the ratio estimator (None before the first E-step), the E-step
    weights (None at iteration 0) and the weights of b_hat (None at iteration 0)."""

    stage: dict
    model: EnsembleModel
    error_model: ErrorModel
    ratio: Any
    weights: Optional[np.ndarray]
    bhat_weights: Optional[np.ndarray]


def model_stage(i: int, keys, data, config: OptimizationConfig, spec: SACSpec, *, model: Optional[EnsembleModel],
                error_model: Optional[ErrorModel], actor_params, ratio_init, init_obs, termination_fn,
                reward_clip: float, reward_fn=None, progress: bool = False) -> StageResult:
    """Iteration ``i``'s model stage (method.md [M12]).

    keys: (k_model, k_w, k_c), the first three of iteration i's five keys in :func:`optimize`.
    i = 0: theta_1 = ERM fit of ``data`` (``model``, ``error_model``, ``actor_params`` unused). i >= 1: the
    E-step (:func:`~wme.algorithms.optimization.estep.e_step`) of theta_i = ``model`` and pi_i =
    ``actor_params`` (skipped for alpha = 0: theta and c_hat are kept), then, for alpha > 0 with
    ``recompute_weights``, the weights of (theta_{i+1}, pi_i) for b_hat. Then c_hat on the per-sample NLL of
    theta_{i+1} (kept for alpha = 0 at i >= 1), h_min, b_hat by both formulas and the coefficient k of
    r_tilde = r_hat - k (c_hat - h_min) (``penalty_coef`` of the stage record).
    """
    cfg = config
    k_model, k_w, k_c = keys
    t0 = time.perf_counter()
    stage: dict = {"iteration": i}
    ratio_est = ratio_init
    if i == 0:
        model, hist = wmodels.fit(k_model, data, cfg.model, progress=progress, desc="ERM fit")
        weights = None
        stage["fit"] = hist.to_dict()
    else:
        if cfg.reload_elites == "first":  # the authors' reloaded model theta_i: members 0 .. k-1 as elites
            model = first_members_as_elites(model)
            stage["elites"] = np.asarray(model.elites).tolist()
        prev_nll = werr.dataset_nll(model, data)
        es = e_step(k_model, model, actor_params, spec, data, init_obs, cfg, termination_fn=termination_fn,
                    reward_clip=reward_clip, ratio_init=ratio_est, reward_fn=reward_fn)
        ratio_est = es.ratio
        stage["b_hat_before_estep"] = penalty_scale(cfg.penalty_formula, cfg.bprime, prev_nll, es.weights)
        stage["weighted_loss_before_estep"] = werr.weighted_loss(prev_nll, es.weights)
        stage["estep_weights"] = es.info
        stage["estep_skipped"] = es.skipped
        if es.history is not None:
            stage["fit"] = es.history.to_dict()
        model = es.model
        weights = es.weights
    keep_chat = i > 0 and cfg.alpha == 0  # theta_{i+1} = theta_i: its c_hat too (the authors' code)
    nll = werr.dataset_nll(model, data)
    h_min = werr.h_hat_min(nll)
    if i == 0:
        w_b = None
    elif cfg.alpha == 0:
        w_b = np.ones(data.size, np.float32)  # w^0 = 1 exactly: no simulation, no ratio fit
    elif cfg.recompute_weights:
        w_b, ratio_est, winfo = estimate_weights(k_w, model, actor_params, spec, data, init_obs, cfg,
                                                 termination_fn=termination_fn, reward_clip=reward_clip,
                                                 ratio_init=ratio_est, reward_fn=reward_fn)
        stage["bhat_weights"] = winfo
    else:
        w_b = weights
    loss = werr.weighted_loss(nll, w_b)
    b_paper, b_authors = b_hat_paper(cfg.bprime, nll, w_b), b_hat_authors(cfg.bprime, nll, w_b)
    b = b_paper if cfg.penalty_formula == "paper" else b_authors
    if keep_chat:
        err_info = {"kept_from_iteration": i - 1}
    else:
        error_model, einfo = werr.fit_error_model(k_c, data.inputs(), nll, cfg.error_model)
        err_info = einfo.to_dict()
    b_used = b if cfg.penalty_coef is None else float(cfg.penalty_coef)
    coef = penalty_coefficient(b_used, cfg.gamma, cfg.resolved_penalty_one_minus_gamma)
    stage.update(h_min=h_min, weighted_loss=loss, nll_mean=float(nll.mean()), b_hat=b, b_hat_paper=b_paper,
                 b_hat_authors=b_authors, penalty_formula=cfg.penalty_formula, b_used=b_used, penalty_coef=coef,
                 reward_clip=reward_clip,
                 **penalty_size(data.rewards, nll, coef, float(error_model.h_min), reward_clip),
                 error_model=err_info, seconds=time.perf_counter() - t0)
    return StageResult(stage=stage, model=model, error_model=error_model, ratio=ratio_est, weights=weights,
                       bhat_weights=w_b)


__all__ = ["StageResult", "first_members_as_elites", "model_stage", "penalty_size"]
