"""Logistic-regression density ratio on fixed features (method.md [M8]; the paper's choice).

logit(x) = phi(x) . w + b, phi from ``features.py`` ("linear" = raw normalised inputs, "rbf",
"rff"). The loss is convex: class-weighted binary cross-entropy from logits plus
(l2/2) ||w||^2, minimised by full-batch L-BFGS (optax.lbfgs with zoom line search) inside a
jitted ``lax.scan`` of ``max_iter`` iterations; parameters are frozen once the gradient norm
drops below ``tol`` (or if an update turned non-finite).
"""

from __future__ import annotations

from functools import partial
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax

from wme.early_stopping import tree_select
from wme.ratio.base import (
    RatioConfig,
    RatioEstimator,
    class_weights,
    classifier_loss,
    prior_log_offset,
)
from wme.ratio.features import FeatureMap, apply_features, make_feature_map
from wme.types import Array, PRNGKey

FEATURE_KIND = {"logistic": "linear", "rbf": "rbf", "rff": "rff"}


def init_params(num_features: int) -> dict:
    """Zero weights: logit 0, i.e. the estimator starts at w = 1 (ERM)."""
    return {"w": jnp.zeros((num_features,), jnp.float32), "b": jnp.zeros((), jnp.float32)}


def linear_logits(params: dict, phi: Array) -> Array:
    """phi (n, F) -> (n,) phi . w + b."""
    return phi @ params["w"] + params["b"]


def logistic_loss(params: dict, phi_ref: Array, phi_target: Array, *, l2: float,
                  w_ref: float = 0.5, w_target: float = 0.5):
    """Regularised logistic-regression loss (method.md [M8]) -> (scalar, metrics).

    params {"w": (F,), "b": ()}; phi_ref (n_r, F) features of the offline samples (label 0);
    phi_target (n_t, F) features of the simulated samples (label 1).
    loss = w_ref mean softplus(f_ref) + w_target mean softplus(-f_target) + (l2/2) ||w||^2.
    """
    bce = classifier_loss(linear_logits(params, phi_ref), linear_logits(params, phi_target),
                          w_ref=w_ref, w_target=w_target)
    reg = 0.5 * l2 * jnp.sum(params["w"] ** 2)
    return bce + reg, {"bce": bce, "l2": reg}


# optax >= 0.2.5 names it tree_norm; older versions only have tree_l2_norm
_tree_norm = getattr(optax.tree_utils, "tree_norm", None) or optax.tree_utils.tree_l2_norm


def _all_finite(tree) -> Array:
    leaves = jax.tree_util.tree_leaves(tree)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(leaf)) for leaf in leaves]))


@partial(jax.jit, static_argnames=("max_iter",))
def _lbfgs_fit(params0, phi_ref, phi_target, l2, w_ref, w_target, tol, *, max_iter: int):
    """Minimise ``logistic_loss`` from params0 -> (params, losses (max_iter,), gnorms, done)."""

    def fun(p):
        return logistic_loss(p, phi_ref, phi_target, l2=l2, w_ref=w_ref, w_target=w_target)[0]

    opt = optax.lbfgs()
    value_and_grad = optax.value_and_grad_from_state(fun)

    def step(carry, _):
        params, state, done = carry
        value, grad = value_and_grad(params, state=state)
        gnorm = _tree_norm(grad)
        stop = done | (gnorm < tol)
        updates, new_state = opt.update(grad, state, params, value=value, grad=grad, value_fn=fun)
        new_params = optax.apply_updates(params, updates)
        bad = ~_all_finite(new_params)
        freeze = stop | bad
        params = tree_select(freeze, params, new_params)
        state = tree_select(freeze, state, new_state)
        return (params, state, freeze), (value, gnorm, freeze)

    state0 = opt.init(params0)
    (params, _, done), (losses, gnorms, frozen) = jax.lax.scan(
        step, (params0, state0, jnp.array(False)), None, length=max_iter
    )
    return params, losses, gnorms, frozen


@jax.jit
def _score(params: dict, fmap: FeatureMap, x: Array) -> Array:
    """x (n, D) -> (n,) logit."""
    return linear_logits(params, apply_features(fmap, x))


def fit_logistic(method: str, x_ref: np.ndarray, x_target: np.ndarray, config: RatioConfig,
                 key: PRNGKey, init: Optional[RatioEstimator] = None) -> RatioEstimator:
    """Fit logistic regression on fixed features; ``method`` in {"logistic", "rbf", "rff"}.

    x_ref (N_D, D), x_target (N_S, D) validated float32 arrays. With ``init`` the feature map
    (normaliser, centres / frequencies, bandwidth) and the parameters of ``init`` are reused,
    so L-BFGS starts where the previous fit ended.
    """
    kind = FEATURE_KIND[method]
    if init is not None:
        fmap, params0 = init.features, init.params
    else:
        bandwidth = config.rbf_bandwidth if kind == "rbf" else config.rff_bandwidth
        fmap = make_feature_map(
            kind, np.concatenate([x_ref, x_target]), key, standardize=config.standardize,
            n_centers=config.n_centers, n_fourier=config.n_fourier, bandwidth=bandwidth,
            median_subsample=config.median_subsample,
        )
        params0 = init_params(fmap.num_features)
    n_r, n_t = x_ref.shape[0], x_target.shape[0]
    w_ref, w_target = class_weights(n_r, n_t, config.balance_classes)
    phi_r = apply_features(fmap, jnp.asarray(x_ref))
    phi_t = apply_features(fmap, jnp.asarray(x_target))
    params, losses, gnorms, frozen = _lbfgs_fit(
        params0, phi_r, phi_t, jnp.float32(config.l2), jnp.float32(w_ref), jnp.float32(w_target),
        jnp.float32(config.tol), max_iter=config.max_iter,
    )
    frozen = np.asarray(frozen)
    # iterations actually taken: the loss is recorded up to and including the first frozen one
    n_used = int(np.argmax(frozen)) + 1 if frozen.any() else config.max_iter
    history = {
        "loss": [float(v) for v in np.asarray(losses)[:n_used]],
        "grad_norm": [float(v) for v in np.asarray(gnorms)[:n_used]],
        "final_loss": [float(logistic_loss(params, phi_r, phi_t, l2=config.l2, w_ref=w_ref,
                                           w_target=w_target)[0])],
        "converged": [bool(frozen.any())],
    }
    return RatioEstimator(
        method=method, config=config, params=params, features=fmap,
        log_offset=prior_log_offset(n_r, n_t, config.balance_classes), history=history,
        n_ref=n_r, n_target=n_t, dim=x_ref.shape[1], score_fn=_score,
    )
