"""Algorithm 1's pieces for a one-member neural model (method.md [M9], [M10]; paper Eq. 5): the linear
coefficient c_i of the local surrogate from the extended-LSDG estimate z_i of grad_theta ln d_theta^pi,
the proximal coefficient rho_i of its trust region in weight space, the flat weighted NLL with the
regulariser the fits minimise, and :class:`FullDescent`, the callbacks with which
:func:`wme.algorithms.algorithm1_descent.algorithm1_descent` descends L_hat (``full_scheme="descent"``
of :func:`wme.algorithms.evaluation.evaluate`).

Flat parameters: theta (P,) is ``ravel_pytree`` of the member's parameters (``wmodels.member_log_prob_fn``),
the space in which ``wmodels.fit``'s linear and proximal terms act.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from wme import lsdg as wlsdg
from wme import models as wmodels
from wme import rollout as wrollout
from wme.algorithms.algorithm1_descent import LocalInfo, paired_decrease
from wme.algorithms.model_rollouts import _simulate
from wme.early_stopping import kernel_mask


def lsdg_flat_coef(model, key, data, w, policy, init_fn, cfg, reward_fn, termination_fn, state_bounds=None):
    """Algorithm 1 step 3: z_i at the offline states by extended LSDG (``cfg.lsdg_num_chains`` restart chains
    of ``cfg.lsdg_num_steps`` recorded steps in ``model``, features ``cfg.lsdg_features``), then c_i of
    :func:`lsdg_coefficient` with the weights w (N,). Returns (c_i (P,) flat, dlogw = alpha rms_w[(z_n - zbar) . c_i],
    the input of :func:`full_proximal_coefficient`)."""
    theta, _, fn = wmodels.member_log_prob_fn(model, 0)
    cs = _simulate(model, key, policy=policy, init_fn=init_fn, reward_fn=reward_fn, termination_fn=termination_fn,
                   gamma=cfg.gamma, num_chains=cfg.lsdg_num_chains, num_steps=cfg.lsdg_num_steps,
                   burn_in=wrollout.default_burn_in(cfg.gamma) if cfg.sim_burn_in is None else cfg.sim_burn_in,
                   max_abs_state=cfg.max_abs_state, state_bounds=state_bounds)
    flat = cs.flatten()
    states = np.asarray(flat.obs)
    if cfg.lsdg_features == "rbf":
        lo, hi = np.percentile(states, 1, axis=0), np.percentile(states, 99, axis=0)
        feature_fn = wlsdg.rbf_grid_features(lo, hi, cfg.lsdg_rbf_per_dim)
    elif cfg.lsdg_features == "polynomial":
        feature_fn = wlsdg.polynomial_features(2, state_dim=model.obs_dim)
    else:
        raise ValueError(f"unknown lsdg_features {cfg.lsdg_features!r}; choose rbf or polynomial")
    z_est = wlsdg.estimate_z_from_transitions(
        lambda th, batch: fn(th, batch[0], batch[1], batch[2], None), theta, feature_fn,
        flat.obs, flat.actions, flat.next_obs, flat.chain_next_obs, flat.continued, ridge=cfg.lsdg_ridge,
    )
    obs = jnp.asarray(data.observations)
    z = wlsdg.evaluate_z(z_est, feature_fn, obs)  # (N, P)
    lp_i = fn(theta, obs, jnp.asarray(data.actions), jnp.asarray(data.next_observations), None)
    wj = jnp.asarray(w)
    c = lsdg_coefficient(wj, lp_i, z, cfg.alpha)
    # predicted change of log w~ per unit step along c: alpha (z_n - zbar) . c  (rms under w~)
    zc = (z - (wj @ z / obs.shape[0])[None, :]) @ c
    dlogw = cfg.alpha * float(jnp.sqrt(jnp.mean(wj * zc**2)))
    return c, dlogw


def lsdg_linear_coef(model, key, data, w, policy, init_fn, cfg, reward_fn, termination_fn, state_bounds=None):
    """:func:`lsdg_flat_coef` with c_i stacked like model.params (E = 1), the ``linear_coef`` of
    ``wmodels.fit``: returns (coef pytree, ||c_i||, dlogw)."""
    c, dlogw = lsdg_flat_coef(model, key, data, w, policy, init_fn, cfg, reward_fn, termination_fn, state_bounds)
    return stacked_coef(model, c), float(jnp.linalg.norm(c)), dlogw


def stacked_coef(model, c):
    """The flat c (P,) as a pytree like ``model.params`` (leading member axis E = 1)."""
    _, unravel = ravel_pytree(model.member_params(0))
    return jax.tree_util.tree_map(lambda x: x[None], unravel(c))


def full_proximal_coefficient(rho_min: float, dlogw_per_step: float, max_change: float) -> float:
    """rho of Algorithm 1's proximal term for this iteration: the larger of ``rho_min`` and the
    rho at which the linearised z-step Delta theta ~ c / rho changes log w~ by ``max_change``
    (rms over the weighted offline sample): rho = dlogw_per_step / max_change, where
    ``dlogw_per_step`` = alpha * rms_w~[(z_n - zbar) . c]. The linearisation of w in theta is only
    valid for small weight changes, so the trust region is set in weight space, not in theta."""
    if max_change is None or max_change <= 0:
        return float(rho_min)
    return float(max(rho_min, dlogw_per_step / max_change))


def lsdg_coefficient(w, log_p, z, alpha: float = 1.0):
    """Linear coefficient c (P,) of Algorithm 1's surrogate: the gradient of
    L_hat(theta) = -(1/N) sum_n w~_theta,n ln P_theta_i,n through the weights is -c.

    The weights of L_hat are SELF-NORMALISED, w~_n = w_n^alpha / mean_m w_m^alpha (method.md [M8]), and
    grad w^alpha = alpha w^alpha z (method.md [M9]), so
      grad w~_n = alpha w~_n (z_n - zbar),   zbar = (1/N) sum_m w~_m z_m,
      c = (alpha/N) sum_n w~_n ln P_theta_i,n (z_n - zbar).
    (zbar -> E_d[z] = 0 for exact w and z, but not on the sample: without it c picks up
    -L_hat * zbar, which grows with L_hat.)

    Args: w (N,) normalised weights w~; log_p (N,) ln P_theta_i(s'_n|s_n,a_n); z (N, P) z_i(s_n).
    """
    n = w.shape[0]
    if log_p.shape != (n,) or z.ndim != 2 or z.shape[0] != n:
        raise ValueError(f"need w (N,), log_p (N,), z (N, P); got {w.shape}, {log_p.shape}, {z.shape}")
    zbar = w @ z / n
    return alpha * (w * log_p) @ (z - zbar[None, :]) / n


def flat_weighted_nll(model, data, fit_config):
    """The objective of the weighted re-fits on flat parameters. Returns (theta (P,), weighted_nll, terms,
    regulariser) with

        terms(theta, w) (N,)     = -w_n ln P_theta(s'_n|s_n,a_n)                (original units),
        regulariser(theta) ()    = logvar_bound_coef (sum max_logvar - sum min_logvar)
                                   + (lambda / 2) ||kernels||^2,  lambda = effective_weight_decay
        weighted_nll(theta, w) () = mean_n terms_n + regulariser(theta).

    The regulariser is what ``wmodels.fit`` adds to the weighted NLL (the log-variance bound penalty in
    the loss, the coupled L2 weight decay of its Adam on the dense kernels), so a re-fit minimises
    weighted_nll (up to the constant mean(w) sum log std of the target normaliser) and the descent's
    predicted decreases refer to the objective the fits actually decrease."""
    theta, unravel, fn = wmodels.member_log_prob_fn(model, 0)
    obs, act, nxt = (jnp.asarray(np.asarray(a, np.float32)) for a in
                     (data.observations, data.actions, data.next_observations))
    params = unravel(theta)
    mask = ravel_pytree(jax.tree_util.tree_map(lambda m, p: jnp.full(p.shape, float(m), p.dtype),
                                               kernel_mask(params), params))[0]
    from wme.models.objective import effective_weight_decay

    coef, decay = float(fit_config.logvar_bound_coef), effective_weight_decay(fit_config, model.target_dim)

    def regulariser(th):
        p = unravel(th)
        return coef * (jnp.sum(p["max_logvar"]) - jnp.sum(p["min_logvar"])) + 0.5 * decay * jnp.sum(mask * th**2)

    def terms(th, w):
        return -w * fn(th, obs, act, nxt, None)

    def weighted_nll(th, w):
        return jnp.mean(terms(th, w)) + regulariser(th)

    return theta, weighted_nll, terms, regulariser


def _tag(theta) -> bytes:
    return np.asarray(theta).tobytes()


class FullDescent:
    """The :class:`~wme.algorithms.algorithm1_descent.WeightedLossProblem` callbacks (and the surrogate
    minimiser, rho floor and common-random-number objective pair) of Algorithm 1's descent on
    L_hat + R for the one-member model of ``loop`` (a :class:`wme.algorithms.weighted_loop.WeightedLoop`).

    keys (K+1, 2): per checkpoint j = 0..K, split into (eval, sim, ratio, lsdg, fit) keys as the weighted
    loop's checkpoints. theta_0's weights use keys[0]'s (sim, ratio) without a ratio warm start (the same
    draws as Algorithm 2's checkpoint 0); the comparison of theta_{j-1} with a candidate of step j
    re-estimates L_hat at BOTH with keys[j]'s (sim, ratio) and the ratio warm-started from theta_{j-1}'s
    estimator (common random numbers); an accepted candidate keeps the weights of that comparison, and its
    z-term uses keys[j]'s lsdg key. The surrogate fits of step j use fold_in(keys[j-1]'s fit key, attempt).
    """

    def __init__(self, loop, base_model, keys):
        self.loop, self.base, self.keys = loop, base_model, keys
        self.cfg = loop.cfg
        self.theta0, self.weighted_nll, self.terms, self.regulariser = flat_weighted_nll(
            base_model, loop.data, loop.refit_cfg)
        self._terms = jax.jit(self.terms)
        self._reg = jax.jit(self.regulariser)
        self.grad_nll = jax.jit(jax.grad(self.weighted_nll))
        self.grad_reg = jax.jit(jax.grad(self.regulariser))
        self.cur = None  # the current iterate: tag, index, theta, w, ratio, info, dlogw, fit_epochs
        self.cand = None  # the last candidate compared: tag, w, ratio
        self.prev_fit_epochs = []  # epochs of the surrogate fits tried from the previous iterate
        self._ref = {}  # (tag of theta_i, j, replicate) -> terms of theta_i under step j's keys

    def checkpoint_keys(self, j: int):
        """(eval, sim, ratio, lsdg, fit) keys of checkpoint / step j."""
        if j >= len(self.keys):
            raise ValueError(f"step {j} exceeds the {len(self.keys) - 1} iterations the keys were drawn for")
        return jax.random.split(self.keys[j], 5)

    def model_at(self, theta):
        return wmodels.replace_member_params(self.base, 0, jnp.asarray(theta))

    def _weights(self, theta, j, warm, replicate=0):
        _, k_sim, k_ratio, _, _ = self.checkpoint_keys(j)
        if replicate:
            k_sim, k_ratio = jax.random.fold_in(k_sim, replicate), jax.random.fold_in(k_ratio, replicate)
        w, est = self.loop.simulated_weights(self.model_at(theta), k_sim, k_ratio, warm)
        return jnp.asarray(w), est

    def weights_and_z(self, theta) -> LocalInfo:
        """(w (N,), c (P,)) at theta: theta_0, the current iterate (memoised) or the candidate just
        accepted (its comparison's weights reused, a new z-term)."""
        tag = _tag(theta)
        if self.cur is not None and tag == self.cur["tag"]:
            return self.cur["info"]
        if self.cand is not None and tag == self.cand["tag"]:
            index, w, est = self.cur["index"] + 1, self.cand["w"], self.cand["ratio"]
        elif self.cur is None:
            index = 0
            w, est = self._weights(theta, 0, None)
        else:
            raise ValueError("weights_and_z: theta is neither the current iterate nor the last candidate")
        loop = self.loop
        c, dlogw = lsdg_flat_coef(self.model_at(theta), self.checkpoint_keys(index)[3], loop.data, w, loop.policy,
                                  loop.init_fn, self.cfg, loop.reward_fn, loop.termination_fn, state_bounds=loop.bounds)
        info = LocalInfo(w, c)
        self.prev_fit_epochs = self.cur["fit_epochs"] if self.cur is not None else []
        self.cur = dict(tag=tag, index=index, theta=jnp.asarray(theta), w=w, ratio=est, info=info, dlogw=dlogw,
                        fit_epochs=[])
        self.cand, self._ref = None, {}
        return info

    def objective(self, theta) -> float:
        """L_hat(theta) + R(theta) with the weights of :meth:`weights_and_z` (theta_0 only)."""
        return float(self.weighted_nll(jnp.asarray(theta), self.weights_and_z(theta).weights))

    def rho_floor(self, theta, info) -> float:
        """The weight-space trust region of :func:`full_proximal_coefficient` at the current iterate."""
        cfg = self.cfg
        return full_proximal_coefficient(cfg.full_proximal, self.cur["dlogw"], cfg.full_max_log_weight_change)

    def surrogate_minimiser(self, theta_i, info, rho):
        """argmin S_i(theta) + (rho/2)||theta - theta_i||^2 by ``wmodels.fit`` warm-started at theta_i
        (its proximal term is centred at the warm start), ``full_refit_max_epochs`` epochs at most."""
        cfg, loop, cur = self.cfg, self.loop, self.cur
        k_fit = jax.random.fold_in(self.checkpoint_keys(cur["index"])[4], len(cur["fit_epochs"]))
        init = self.model_at(theta_i)
        epochs = cfg.full_refit_max_epochs if cfg.full_refit_max_epochs is not None else cfg.refit_max_epochs
        fitted, hist = wmodels.fit(k_fit, loop.data, loop.refit_cfg, weights=np.asarray(info.weights), init=init,
                                   linear_coef=stacked_coef(init, info.linear_term), proximal=float(rho),
                                   max_epochs=epochs)
        cur["fit_epochs"].append(int(hist.epochs))
        return ravel_pytree(fitted.member_params(0))[0]

    def _ref_terms(self, j, replicate):
        cur = self.cur
        k = (cur["tag"], j, replicate)
        if k not in self._ref:
            w, _ = self._weights(cur["theta"], j, cur["ratio"], replicate)
            self._ref[k] = self._terms(cur["theta"], w)
        return self._ref[k]

    def objective_pair(self, theta_i, theta_c):
        """(L_hat(theta_i) + R, L_hat(theta_c) + R, margin) re-estimated with common random numbers (class doc)
        over R = full_descent_noise_replicates independent (simulation, ratio-fit) key pairs (replicate r: step
        j's keys folded with r; both sides of a replicate share its keys): the means over the replicates and
        the margin of :func:`wme.algorithms.algorithm1_descent.paired_decrease` (full_descent_confidence,
        full_descent_noise_factor), so a candidate is accepted only on a measured decrease. An accepted
        candidate keeps the mean of its replicates' weights (renormalised to mean 1)."""
        cfg, cur = self.cfg, self.cur
        if _tag(theta_i) != cur["tag"]:
            raise ValueError("objective_pair: theta_i is not the current iterate")
        j = cur["index"] + 1
        theta_c = jnp.asarray(theta_c)
        reg_i, reg_c = float(self._reg(cur["theta"])), float(self._reg(theta_c))
        ref_vals, cand_vals, ws, est0 = [], [], [], None
        for r in range(max(1, int(cfg.full_descent_noise_replicates))):
            t_i = self._ref_terms(j, r)
            w_c, est_c = self._weights(theta_c, j, cur["ratio"], r)
            t_c = self._terms(theta_c, w_c)
            ref_vals.append(float(np.mean(np.asarray(t_i, np.float64))) + reg_i)
            cand_vals.append(float(np.mean(np.asarray(t_c, np.float64))) + reg_c)
            ws.append(np.asarray(w_c, np.float64))
            est0 = est_c if est0 is None else est0
        w_mean = np.mean(ws, axis=0)
        self.cand = dict(tag=_tag(theta_c), w=jnp.asarray((w_mean / w_mean.mean()).astype(np.float32)), ratio=est0)
        return paired_decrease(ref_vals, cand_vals, confidence=cfg.full_descent_confidence,
                               factor=cfg.full_descent_noise_factor)

    def gradients(self, theta, info):
        """(g (P,), g_L (P,)): g = grad (L_hat + R) = grad weighted_nll(theta, w) - c and g_L = g - grad R."""
        theta = jnp.asarray(theta)
        g = self.grad_nll(theta, info.weights) - info.linear_term
        return g, g - self.grad_reg(theta)


__all__ = ["FullDescent", "flat_weighted_nll", "full_proximal_coefficient", "lsdg_coefficient", "lsdg_flat_coef",
           "lsdg_linear_coef", "stacked_coef"]
