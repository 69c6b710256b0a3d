"""The weighted loop of model-based policy evaluation (Algorithm 2, and Algorithm 1 with the LSDG term;
method.md [M10]): per checkpoint theta_i the Monte-Carlo estimate of eta_{P_theta_i}^pi, the weights
w_i^alpha from a density ratio d_theta_i^pi / d^D at the offline (s, a), the weighted loss L_hat(theta_i),
and the weighted re-fit that gives theta_{i+1}."""

from __future__ import annotations

import dataclasses
import time
from typing import TYPE_CHECKING, Callable, Optional

import jax
import numpy as np
from tqdm.auto import tqdm

from wme import models as wmodels
from wme import ratio as wratio
from wme.algorithms.full_surrogate import full_proximal_coefficient, lsdg_linear_coef
from wme.algorithms.model_rollouts import model_return_stats, simulate_state_actions
from wme.types import InitialStateFn, Policy, TerminationFn

if TYPE_CHECKING:
    from wme.algorithms.evaluation import EvaluationConfig


def _weighted_loss(model, data, w) -> tuple[float, float]:
    """(L_hat with weights w, unweighted NLL), averaged over elites."""
    elites = np.asarray(model.elites)
    lw = wmodels.evaluate_nll(model, data, w)[elites].mean()
    l1 = wmodels.evaluate_nll(model, data)[elites].mean()
    return float(lw), float(l1)


@dataclasses.dataclass(frozen=True)
class WeightedLoop:
    """The checkpoint loop of :func:`wme.algorithms.evaluation.evaluate` with what every checkpoint shares:
    the data and its inputs x_off = (s, a) (N, S+A), the policy and its rollouts' rules (start states,
    reward, termination, divergence box), the evaluation, ratio and re-fit configs. :meth:`run` gives
    theta_0 (ERM) .. theta_K, each scored by L_hat(theta_i) = -(1/N) sum_n w_i,n ln P_theta_i(s'_n|s_n,a_n)."""

    cfg: EvaluationConfig
    data: object
    x_off: np.ndarray
    policy: Policy
    init_fn: InitialStateFn
    reward_fn: Optional[Callable]
    termination_fn: Optional[TerminationFn]
    bounds: tuple
    ratio_config: wratio.RatioConfig
    refit_cfg: wmodels.EnsembleConfig

    def rollout_kw(self) -> dict:
        return dict(reward_fn=self.reward_fn, termination_fn=self.termination_fn,
                    max_abs_state=self.cfg.max_abs_state, state_bounds=self.bounds)

    def estimate(self, model, key) -> dict:
        """The Monte-Carlo eta_{P_theta}^pi of ``model``: estimate, standard_error, diverged_fraction."""
        cfg = self.cfg
        return model_return_stats(model, key, self.policy, self.init_fn, gamma=cfg.gamma, horizon=cfg.eval_horizon,
                                  num_episodes=cfg.eval_episodes, **self.rollout_kw())

    def weights(self, model, k_sim, k_ratio, ratio_est):
        """(w (N,), ratio estimator): w = w_theta^alpha normalised to mean 1 at the offline (s, a), from a
        density ratio fitted between x_off and samples of d^pi_theta (all ones for ERM or alpha = 0)."""
        cfg, n = self.cfg, self.x_off.shape[0]
        if cfg.method == "erm" or cfg.alpha == 0.0:
            # w^0 = 1 exactly: the weighted loss is the ERM loss (no ratio needed)
            return np.ones((n,), np.float32), ratio_est
        x_sim = simulate_state_actions(model, k_sim, self.policy, self.init_fn, gamma=cfg.gamma,
                                       num_samples=cfg.num_sim_samples, burn_in=cfg.sim_burn_in, **self.rollout_kw())
        ratio_est = wratio.fit(self.x_off, x_sim, cfg.ratio_method, key=k_ratio, config=self.ratio_config,
                               init=ratio_est if cfg.ratio_warm_start else None)
        w = np.asarray(wratio.compute_weights(ratio_est, self.x_off, alpha=cfg.alpha,
                                              clip=(-cfg.log_weight_clip, cfg.log_weight_clip)))
        return w, ratio_est

    def refit(self, model, w, k_lsdg, k_fit, row: dict):
        """theta_{i+1}: the weighted re-fit of ``model`` (Algorithm 2), for "full" with the surrogate's
        linear LSDG term and its proximal term (Algorithm 1); diagnostics go to ``row``."""
        cfg = self.cfg
        coef = None
        full = cfg.method == "full"
        if full:
            coef, c_norm, dlogw = lsdg_linear_coef(model, k_lsdg, self.data, w, self.policy, self.init_fn, cfg,
                                                   self.reward_fn, self.termination_fn, state_bounds=self.bounds)
            rho = full_proximal_coefficient(cfg.full_proximal, dlogw, cfg.full_max_log_weight_change)
            row.update(lsdg_coef_norm=c_norm, lsdg_dlogw=dlogw, full_proximal=rho)
        epochs = cfg.full_refit_max_epochs if (full and cfg.full_refit_max_epochs is not None) else cfg.refit_max_epochs
        if full and cfg.full_proximal_centre == "weighted_fit":
            k_fit, k_fit2 = jax.random.split(k_fit)
            model, hist0 = wmodels.fit(k_fit, self.data, self.refit_cfg, weights=w, init=model,
                                       max_epochs=cfg.refit_max_epochs)
            row["wfit_epochs"] = hist0.epochs
            k_fit = k_fit2
        model, hist = wmodels.fit(k_fit, self.data, self.refit_cfg, weights=w, init=model, linear_coef=coef,
                                  proximal=rho if full else 0.0, max_epochs=epochs)
        row["refit_epochs"] = hist.epochs
        return model

    def run(self, key, erm_model, erm_epochs: int, progress: bool) -> tuple[list, list]:
        """Checkpoints theta_0 (ERM) .. theta_K: (history rows, [(model, w)]), one PRNG key per checkpoint
        split into (eval, sim, ratio, lsdg, fit) keys."""
        cfg, n = self.cfg, self.x_off.shape[0]
        model, ratio_est = erm_model, None
        history, checkpoints = [], []
        iters = 0 if cfg.method == "erm" else cfg.num_iterations
        bar = tqdm(total=iters + 1, desc=f"{cfg.method} iterations", disable=not progress, leave=False)
        keys = jax.random.split(key, iters + 1)
        for i in range(iters + 1):
            t0 = time.perf_counter()
            k_eval, k_sim, k_ratio, k_lsdg, k_fit = jax.random.split(keys[i], 5)
            mc = self.estimate(model, k_eval)
            row = {"iteration": i, "estimate": mc["estimate"], "standard_error": mc["standard_error"],
                   "diverged_fraction": mc["diverged_fraction"]}
            w, ratio_est = self.weights(model, k_sim, k_ratio, ratio_est)
            lw, l1 = _weighted_loss(model, self.data, w)
            row.update(weighted_loss=lw, nll=l1, ess=float(wratio.effective_sample_size(w)) / n,
                       max_weight=float(np.max(w)))
            if i == 0:
                row["erm_epochs"] = erm_epochs
            checkpoints.append((model, w))
            if i < iters and cfg.alpha == 0.0:
                # alpha = 0: the E-step objective is the ERM loss the warm start already minimises
                # (and grad w^0 = 0 removes Algorithm 1's z-term): the ERM model is the fixed point.
                row["refit_epochs"] = 0
            elif i < iters:
                model = self.refit(model, w, k_lsdg, k_fit, row)
            row["seconds"] = time.perf_counter() - t0
            history.append(row)
            bar.update(1)
            bar.set_postfix(estimate=f"{mc['estimate']:.2f}", loss=f"{lw:.3f}")
        bar.close()
        return history, checkpoints


__all__ = ["WeightedLoop"]
