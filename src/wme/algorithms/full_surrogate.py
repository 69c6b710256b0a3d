"""Algorithm 1's extra step (method.md [M9], [M10]; paper Eq. 5): the linear coefficient c_i of the local
surrogate from the extended-LSDG estimate z_i of grad_theta ln d_theta^pi, and the proximal coefficient
rho_i of its trust region in weight space. :func:`wme.algorithms.evaluation.evaluate` (method "full")
calls :func:`lsdg_linear_coef` once per iteration."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from wme import lsdg as wlsdg
from wme import models as wmodels
from wme import rollout as wrollout
from wme.algorithms.model_rollouts import _simulate


def lsdg_linear_coef(model, key, data, w, policy, init_fn, cfg, reward_fn, termination_fn, state_bounds=None):
    """Algorithm 1 step 3: z_i at the offline states by extended LSDG (``cfg.lsdg_num_chains`` restart chains
    of ``cfg.lsdg_num_steps`` recorded steps in ``model``, features ``cfg.lsdg_features``), then c_i of
    :func:`lsdg_coefficient` with the weights w (N,). Returns (c_i stacked like model.params (E = 1),
    ||c_i||, dlogw = alpha rms_w[(z_n - zbar) . c_i], the input of :func:`full_proximal_coefficient`)."""
    theta, unravel, fn = wmodels.member_log_prob_fn(model, 0)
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
    coef = jax.tree_util.tree_map(lambda x: x[None], unravel(c))
    # predicted change of log w~ per unit step along c: alpha (z_n - zbar) . c  (rms under w~)
    zc = (z - (wj @ z / obs.shape[0])[None, :]) @ c
    dlogw = cfg.alpha * float(jnp.sqrt(jnp.mean(wj * zc**2)))
    return coef, float(jnp.linalg.norm(c)), dlogw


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


__all__ = ["full_proximal_coefficient", "lsdg_coefficient", "lsdg_linear_coef"]
