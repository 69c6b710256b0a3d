"""The weighted loop of model-based policy evaluation (Algorithm 2, and Algorithm 1 with the LSDG term;
method.md [M10], [M11]): per checkpoint theta_i the Monte-Carlo estimate of eta_{P_theta_i}^pi, the weights
w_i^alpha from a density ratio d_theta_i^pi / d^D at the offline (s, a), the weighted loss L_hat(theta_i),
and the step that gives theta_{i+1}.

Algorithm 1's schemes (``scheme``, EvaluationConfig.full_scheme):

- "descent" (default): :func:`wme.algorithms.algorithm1_descent.algorithm1_descent` on
  L_hat + R (R: the regulariser the fits minimise), with the callbacks of
  :class:`wme.algorithms.full_surrogate.FullDescent`: candidate theta_c = argmin_theta
  S_i(theta) + (rho/2)||theta - theta_i||^2 (one surrogate re-fit warm-started and centred at theta_i),
  accepted when L_hat re-estimated with common random numbers over independent replicate key pairs shows a
  measured decrease (one-sided Student-t bound), else rho *= increase. It starts from Algorithm 2's result
  (full_start="simplified", run first by evaluate) or from ERM (full_start="erm").
  Each accepted iterate is a checkpoint (:meth:`WeightedLoop.run_descent`); its fixed points have
  grad (L_hat + R) = 0.
- "weighted_fit": theta_wfit = Algorithm 2's weighted re-fit, then argmin S_i + (rho/2)||theta - theta_wfit||^2
  (the earlier default; fixed point grad L_hat = -rho (theta* - theta_wfit*), an ablation).
- "previous": one surrogate re-fit centred at theta_i per iteration, always accepted.
- "authors": the weighted NLL re-fit of Algorithm 2 whose early-stopping score is the surrogate
  S_i(theta) + (rho_a/2)||theta - theta_i||^2 (the z-term and proximal term enter the score only, as
  the authors' detached ``p.data`` terms), returning the last epoch's parameters by default.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from wme import models as wmodels
from wme import ratio as wratio
from wme.algorithms.algorithm1_descent import DescentConfig, WeightedLossProblem, algorithm1_descent
from wme.algorithms.full_surrogate import (
    FullDescent,
    flat_weighted_nll,
    full_proximal_coefficient,
    lsdg_flat_coef,
    stacked_coef,
)
from wme.algorithms.model_rollouts import model_return_stats, simulate_state_actions
from wme.types import InitialStateFn, Policy, TerminationFn

FULL_SCHEMES = ("descent", "weighted_fit", "previous", "authors")
"""Algorithm 1's schemes (module doc)."""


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
    reward, termination, divergence box), the evaluation, ratio and re-fit configs, and Algorithm 1's
    resolved ``scheme``. :meth:`run` gives theta_0 (ERM) .. theta_K, each scored by
    L_hat(theta_i) = -(1/N) sum_n w_i,n ln P_theta_i(s'_n|s_n,a_n)."""

    cfg: "wme.algorithms.evaluation.EvaluationConfig"  # not imported: evaluation imports this module
    data: object
    x_off: np.ndarray
    policy: Policy
    init_fn: InitialStateFn
    reward_fn: Optional[Callable]
    termination_fn: Optional[TerminationFn]
    bounds: tuple
    ratio_config: wratio.RatioConfig
    refit_cfg: wmodels.EnsembleConfig
    scheme: str = "descent"

    def rollout_kw(self) -> dict:
        return dict(reward_fn=self.reward_fn, termination_fn=self.termination_fn,
                    max_abs_state=self.cfg.max_abs_state, state_bounds=self.bounds)

    def estimate(self, model, key) -> dict:
        """The Monte-Carlo eta_{P_theta}^pi of ``model``: estimate, standard_error, diverged_fraction."""
        cfg = self.cfg
        return model_return_stats(model, key, self.policy, self.init_fn, gamma=cfg.gamma, horizon=cfg.eval_horizon,
                                  num_episodes=cfg.eval_episodes, **self.rollout_kw())

    def simulated_weights(self, model, k_sim, k_ratio, ratio_est):
        """(w (N,), ratio estimator): w = w_theta^alpha normalised to mean 1 at the offline (s, a), from a
        density ratio fitted (warm-started from ``ratio_est`` when given and ratio_warm_start) between
        x_off and ``num_sim_samples`` draws of d^pi_theta; all ones for alpha = 0."""
        cfg, n = self.cfg, self.x_off.shape[0]
        if cfg.alpha == 0.0:
            # w^0 = 1 exactly: the weighted loss is the ERM loss (no ratio needed)
            return np.ones((n,), np.float32), ratio_est
        x_sim = simulate_state_actions(model, k_sim, self.policy, self.init_fn, gamma=cfg.gamma,
                                       num_samples=cfg.num_sim_samples, burn_in=cfg.sim_burn_in,
                                       num_chains=cfg.sim_num_chains, stride=cfg.sim_stride, **self.rollout_kw())
        ratio_est = wratio.fit(self.x_off, x_sim, cfg.ratio_method, key=k_ratio, config=self.ratio_config,
                               init=ratio_est if cfg.ratio_warm_start else None)
        w = np.asarray(wratio.compute_weights(ratio_est, self.x_off, alpha=cfg.alpha,
                                              clip=(-cfg.log_weight_clip, cfg.log_weight_clip)))
        return w, ratio_est

    def weights(self, model, k_sim, k_ratio, ratio_est):
        """:meth:`simulated_weights`, all ones for ERM."""
        if self.cfg.method == "erm":
            return np.ones((self.x_off.shape[0],), np.float32), ratio_est
        return self.simulated_weights(model, k_sim, k_ratio, ratio_est)

    def _z_term(self, model, w, k_lsdg, row: dict):
        """(c (P,), dlogw) at ``model`` with weights w; ||c||, dlogw and ||grad (L_hat + R)|| go to ``row``."""
        c, dlogw = lsdg_flat_coef(model, k_lsdg, self.data, w, self.policy, self.init_fn, self.cfg, self.reward_fn,
                                  self.termination_fn, state_bounds=self.bounds)
        theta, wnll, _, reg = flat_weighted_nll(model, self.data, self.refit_cfg)
        g = jax.grad(wnll)(theta, jnp.asarray(w)) - c
        row.update(lsdg_coef_norm=float(jnp.linalg.norm(c)), lsdg_dlogw=dlogw, grad_norm=float(jnp.linalg.norm(g)),
                   grad_norm_unregularised=float(jnp.linalg.norm(g - jax.grad(reg)(theta))))
        return c, dlogw

    def refit(self, model, w, k_lsdg, k_fit, row: dict):
        """theta_{i+1}: the weighted re-fit of ``model`` (Algorithm 2); for "full" with the schemes
        weighted_fit / previous / authors (module doc); diagnostics go to ``row``."""
        cfg = self.cfg
        if cfg.method != "full":
            model, hist = wmodels.fit(k_fit, self.data, self.refit_cfg, weights=w, init=model,
                                      max_epochs=cfg.refit_max_epochs)
            row["refit_epochs"] = hist.epochs
            return model
        c, dlogw = self._z_term(model, w, k_lsdg, row)
        coef = stacked_coef(model, c)
        epochs = cfg.full_refit_max_epochs if cfg.full_refit_max_epochs is not None else cfg.refit_max_epochs
        if self.scheme == "authors":
            rho = float(cfg.full_authors_proximal)
            model, hist = wmodels.fit(k_fit, self.data, self.refit_cfg, weights=w, init=model, linear_coef=coef,
                                      proximal=rho, linear_in_loss=False, keep=cfg.full_authors_keep,
                                      max_epochs=epochs)
            row.update(full_proximal=rho, refit_epochs=hist.epochs, refit_best_epoch=int(hist.best_epoch[0]))
            return model
        rho = full_proximal_coefficient(cfg.full_proximal, dlogw, cfg.full_max_log_weight_change)
        row["full_proximal"] = rho
        if self.scheme == "weighted_fit":
            k_fit, k_fit2 = jax.random.split(k_fit)
            model, hist0 = wmodels.fit(k_fit, self.data, self.refit_cfg, weights=w, init=model,
                                       max_epochs=cfg.refit_max_epochs)
            row["wfit_epochs"] = hist0.epochs
            k_fit = k_fit2
        model, hist = wmodels.fit(k_fit, self.data, self.refit_cfg, weights=w, init=model, linear_coef=coef,
                                  proximal=rho, max_epochs=epochs)
        row["refit_epochs"] = hist.epochs
        return model

    def stationarity(self, model, key) -> dict:
        """Stationarity of ``model`` (one member) under fresh weights: the weights from ``num_sim_samples``
        draws and a ratio fitted from scratch (keys split from ``key``), c from LSDG, and
        weighted_loss (L_hat), objective (L_hat + R), grad_norm ||grad (L_hat + R)||,
        grad_norm_unregularised ||grad L_hat||, lsdg_coef_norm ||c||, ess."""
        k_sim, k_ratio, k_lsdg = jax.random.split(key, 3)
        w, _ = self.simulated_weights(model, k_sim, k_ratio, None)
        row = {}
        self._z_term(model, w, k_lsdg, row)
        lw, _ = _weighted_loss(model, self.data, w)
        theta, wnll, _, _ = flat_weighted_nll(model, self.data, self.refit_cfg)
        return dict(weighted_loss=lw, objective=float(wnll(theta, jnp.asarray(w))), grad_norm=row["grad_norm"],
                    grad_norm_unregularised=row["grad_norm_unregularised"], lsdg_coef_norm=row["lsdg_coef_norm"],
                    ess=float(wratio.effective_sample_size(w)) / w.shape[0])

    def _checkpoint_row(self, i, model, w, k_eval) -> dict:
        """The row of checkpoint i: the Monte-Carlo estimate and L_hat with the checkpoint's own weights w."""
        mc = self.estimate(model, k_eval)
        lw, l1 = _weighted_loss(model, self.data, w)
        return {"iteration": i, "estimate": mc["estimate"], "standard_error": mc["standard_error"],
                "diverged_fraction": mc["diverged_fraction"], "weighted_loss": lw, "nll": l1,
                "ess": float(wratio.effective_sample_size(w)) / self.x_off.shape[0], "max_weight": float(np.max(w))}

    def run(self, key, erm_model, erm_epochs: int, progress: bool, eval_key=None) -> tuple[list, list]:
        """Checkpoints theta_0 (ERM) .. theta_K: (history rows, [(model, w)]), one PRNG key per checkpoint
        split into (eval, sim, ratio, lsdg, fit) keys. Algorithm 1's "descent" (alpha > 0): :meth:`run_descent`
        (``eval_key``: its checkpoints' Monte-Carlo key)."""
        cfg = self.cfg
        if cfg.method == "full" and self.scheme == "descent" and cfg.alpha != 0.0:
            return self.run_descent(key, erm_model, erm_epochs, progress, eval_key=eval_key)
        model, ratio_est = erm_model, None
        history, checkpoints = [], []
        iters = 0 if cfg.method == "erm" else cfg.num_iterations
        bar = tqdm(total=iters + 1, desc=f"{cfg.method} iterations", disable=not progress, leave=False)
        keys = jax.random.split(key, iters + 1)
        for i in range(iters + 1):
            t0 = time.perf_counter()
            k_eval, k_sim, k_ratio, k_lsdg, k_fit = jax.random.split(keys[i], 5)
            w, ratio_est = self.weights(model, k_sim, k_ratio, ratio_est)
            row = self._checkpoint_row(i, model, w, k_eval)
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
            bar.set_postfix(estimate=f"{row['estimate']:.2f}", loss=f"{row['weighted_loss']:.3f}")
        bar.close()
        return history, checkpoints

    def descent_config(self, rho0: float) -> DescentConfig:
        """The :class:`DescentConfig` of "descent": rho0, rho_min = full_proximal, the budget
        (num_iterations accepted steps, full_descent_max_backtracks per step), no gradient test."""
        cfg = self.cfg
        return DescentConfig(rho0=rho0, rho_min=cfg.full_proximal, increase=cfg.full_descent_rho_increase,
                             accept_ratio=cfg.full_descent_accept_ratio, noise_tolerance=0.0, grad_tol=0.0,
                             grad_rtol=0.0, resolution=cfg.full_descent_resolution,
                             max_iterations=self.descent_steps(), max_backtracks=cfg.full_descent_max_backtracks)

    def descent_steps(self) -> int:
        """The descent's budget of accepted steps: full_descent_iterations, or num_iterations."""
        cfg = self.cfg
        return int(cfg.num_iterations if cfg.full_descent_iterations is None else cfg.full_descent_iterations)

    def run_descent(self, key, erm_model, erm_epochs: int, progress: bool, eval_key=None) -> tuple[list, list]:
        """Algorithm 1 as a descent on L_hat + R from ``erm_model`` (the ERM fit, or Algorithm 2's result with
        full_start="simplified"; module doc): checkpoint j is the j-th
        accepted iterate (at most :meth:`descent_steps`; fewer when a step runs out of backtracks or hits the
        resolution). Rows: as :meth:`run`'s, plus grad_norm (||g_j||, g_j = grad weighted_nll(theta_j; w_j) - c_j,
        R included), grad_norm_unregularised, lsdg_coef_norm, lsdg_dlogw, rho (of the accepted step; the
        floor at theta_j for the next: rho_floor), backtracks, accepted (False for theta_0),
        descent_objective / descent_reference (L_hat + R at theta_j and at theta_{j-1}, both with step j's
        common random numbers), descent_predicted / descent_actual of the test and descent_tolerance (the margin the
        measured decrease had to clear, :func:`wme.algorithms.algorithm1_descent.paired_decrease`);
        refit_epochs (of the accepted candidate's fit, on the row it started from) and
        descent_fit_epochs (every candidate's); the last row has descent_stop (the driver's reason).
        ``eval_key``: one Monte-Carlo key for every checkpoint (common random numbers; evaluate passes that of
        Algorithm 2's selected checkpoint, so an unmoved start has Algorithm 2's estimate exactly); None: the
        eval key of checkpoint j's keys."""
        cfg = self.cfg
        keys = jax.random.split(key, self.descent_steps() + 1)
        fd = FullDescent(self, erm_model, keys)
        history, checkpoints = [], []
        bar = tqdm(total=self.descent_steps() + 1, desc="full (descent) iterations", disable=not progress, leave=False)
        clock = [time.perf_counter()]
        info0 = fd.weights_and_z(fd.theta0)
        rho0 = fd.rho_floor(fd.theta0, info0)

        def on_accept(h):
            j, cur = h["iteration"], fd.cur
            model = erm_model if j == 0 else fd.model_at(h["theta"])
            w = np.asarray(cur["w"])
            row = self._checkpoint_row(j, model, w, fd.checkpoint_keys(j)[0] if eval_key is None else eval_key)
            g, g_l = fd.gradients(cur["theta"], cur["info"])
            row.update(grad_norm=h["grad_norm"], grad_norm_unregularised=float(jnp.linalg.norm(g_l)),
                       lsdg_coef_norm=float(jnp.linalg.norm(cur["info"].linear_term)), lsdg_dlogw=cur["dlogw"],
                       rho=h["rho"], rho_floor=fd.rho_floor(cur["theta"], cur["info"]), backtracks=h["backtracks"],
                       accepted=j > 0, descent_objective=h["objective"], descent_reference=h["reference"],
                       descent_predicted=h["predicted"], descent_actual=h["actual"],
                       descent_tolerance=h["tolerance"], descent_candidate=h["candidate"],
                       descent_attempts=h.get("attempts"))
            if j == 0:
                row["erm_epochs"] = erm_epochs
            else:  # the fits of step j, tried from theta_{j-1}: on that row, as the other schemes' refit_epochs
                history[-1].update(descent_fit_epochs=list(fd.prev_fit_epochs), refit_epochs=fd.prev_fit_epochs[-1])
            now = time.perf_counter()
            row["seconds"] = now - clock[0]
            clock[0] = now
            history.append(row)
            checkpoints.append((model, w))
            bar.update(1)
            bar.set_postfix(estimate=f"{row['estimate']:.2f}", loss=f"{row['weighted_loss']:.3f}")

        problem = WeightedLossProblem(weighted_nll=fd.weighted_nll, weights_and_z=fd.weights_and_z,
                                      objective=fd.objective)
        res = algorithm1_descent(fd.theta0, problem, fd.surrogate_minimiser, self.descent_config(rho0),
                                 objective_pair=fd.objective_pair, rho_floor=fd.rho_floor, on_accept=on_accept)
        bar.close()
        # the rejected candidates of the step that ended the run (none when the budget was spent)
        history[-1].update(descent_stop=res.reason, descent_fit_epochs=list(fd.cur["fit_epochs"]),
                           descent_final_attempts=res.final_attempts)
        return history, checkpoints


__all__ = ["FULL_SCHEMES", "WeightedLoop"]
