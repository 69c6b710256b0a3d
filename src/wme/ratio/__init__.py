"""Density-ratio weights w(x) = p_target(x) / p_ref(x) (method.md [M8]).

    est = wme.ratio.fit(x_ref, x_target, method="logistic")
    w = wme.ratio.compute_weights(est, x_ref, alpha=0.2)   # clipped, powered, mean 1

Methods: "logistic" (logistic regression on the raw normalised inputs: the paper's choice),
"rbf" / "rff" (logistic regression on RBF / random Fourier features), "mlp" (MLP classifier:
the authors' code), "ulsif" (uLSIF, closed form with leave-one-out model selection).
See ``wme.ratio.base`` for the class-prior convention of log_weights.
"""

from __future__ import annotations

from typing import Optional

import jax

from wme.ratio.base import (
    METHODS,
    RatioMethod,
    RatioConfig,
    RatioEstimator,
    check_samples,
    class_weights,
    classifier_loss,
    clip_log_weights,
    compute_weights,
    d4rl_ratio_config,
    effective_sample_size,
    make_config,
    normalize_weights,
    pendulum_ratio_config,
    power_weights,
    prior_log_offset,
)
from wme.ratio.io import load_estimator, save_estimator
from wme.ratio.features import FeatureMap, apply_features, make_feature_map, median_distance
from wme.ratio.logistic import fit_logistic, logistic_loss
from wme.ratio.mlp import MLPClassifier, fit_mlp
from wme.ratio.ulsif import fit_ulsif, ulsif_loo_score, ulsif_solve
from wme.types import PRNGKey

__all__ = [
    "METHODS",
    "RatioMethod",
    "FeatureMap",
    "MLPClassifier",
    "RatioConfig",
    "RatioEstimator",
    "apply_features",
    "class_weights",
    "classifier_loss",
    "clip_log_weights",
    "compute_weights",
    "d4rl_ratio_config",
    "effective_sample_size",
    "fit",
    "load_estimator",
    "logistic_loss",
    "make_config",
    "make_feature_map",
    "median_distance",
    "normalize_weights",
    "pendulum_ratio_config",
    "power_weights",
    "prior_log_offset",
    "ulsif_loo_score",
    "save_estimator",
    "ulsif_solve",
]

# fields whose change makes a warm start's parameters meaningless
_ARCH_FIELDS = {
    "logistic": (),
    "rbf": (),
    "rff": (),
    "mlp": ("hidden_sizes", "activation"),
    "ulsif": (),
}


def fit(x_ref, x_target, method: RatioMethod = "mlp", *, key: Optional[PRNGKey] = None,
        seed: int = 0, config: Optional[RatioConfig] = None,
        init: Optional[RatioEstimator] = None, **overrides) -> RatioEstimator:
    """Fit a density-ratio estimator of p_target / p_ref (method.md [M8]).

    x_ref: (N_D, D) offline samples (label 0); x_target: (N_S, D) simulated samples (label 1);
    numpy or jax float arrays, both with N >= 2 finite rows.
    method: one of METHODS. key: PRNG key (default jax.random.PRNGKey(seed)).
    config: a RatioConfig (default RatioConfig()); ``**overrides`` replace its fields.
    init: an estimator previously fitted with the same method -> warm start: its
        parameters AND its fixed feature state (normaliser, centres, frequencies) are reused,
        so the optimiser starts exactly where that fit ended (the paper warm-starts the ratio
        at each EM iteration). Ignored by "ulsif" (closed form).
    Returns a RatioEstimator with .log_weights(x), .weights(x), .params, .history.
    """
    if method not in METHODS:
        raise ValueError(f"unknown density-ratio method {method!r}; valid methods: {list(METHODS)}")
    config = make_config(config, **overrides)
    x_ref, x_target = check_samples(x_ref, x_target)
    if init is not None:
        if not isinstance(init, RatioEstimator):
            raise ValueError(f"init must be a fitted RatioEstimator, got {type(init).__name__}")
        if init.method != method:
            raise ValueError(
                f"init was fitted with method {init.method!r}, cannot warm-start {method!r}"
            )
        if init.dim != x_ref.shape[1]:
            raise ValueError(
                f"init was fitted on dimension {init.dim}, the samples have {x_ref.shape[1]}"
            )
        for name in _ARCH_FIELDS[method]:
            if getattr(init.config, name) != getattr(config, name):
                raise ValueError(
                    f"init has {name}={getattr(init.config, name)!r} but config has "
                    f"{getattr(config, name)!r}; warm start needs the same architecture"
                )
    if key is None:
        key = jax.random.PRNGKey(seed)
    if method in ("logistic", "rbf", "rff"):
        return fit_logistic(method, x_ref, x_target, config, key, init)
    if method == "mlp":
        return fit_mlp(x_ref, x_target, config, key, init)
    return fit_ulsif(x_ref, x_target, config, key, init)
