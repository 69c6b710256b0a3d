"""Extended LSDG (method.md [M9]) and the Algorithm-1 local surrogate (method.md [M10] / 3.5).

The public names of :mod:`~wme.lsdg.estimator` (which has no ``__all__`` of its own), :mod:`~wme.lsdg.features`
and :mod:`~wme.lsdg.surrogate`; this list is the package's API."""

from wme.lsdg.estimator import (
    ZEstimate,
    centre,
    estimate_omega,
    estimate_z,
    estimate_z_from_transitions,
    evaluate_z,
    lsdg_moments,
    per_sample_grads,
    solve_omega,
)
from wme.lsdg.features import FeatureMap, one_hot_features, polynomial_features, rbf_grid_features
from wme.lsdg.surrogate import (
    flatten_log_prob_fn,
    local_surrogate_loss,
    local_surrogate_loss_from_term,
    surrogate_linear_term,
    weighted_nll,
)

__all__ = [
    "FeatureMap",
    "ZEstimate",
    "centre",
    "estimate_omega",
    "estimate_z",
    "estimate_z_from_transitions",
    "evaluate_z",
    "flatten_log_prob_fn",
    "local_surrogate_loss",
    "local_surrogate_loss_from_term",
    "lsdg_moments",
    "one_hot_features",
    "per_sample_grads",
    "polynomial_features",
    "rbf_grid_features",
    "solve_omega",
    "surrogate_linear_term",
    "weighted_nll",
]
