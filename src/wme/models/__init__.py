"""Probabilistic dynamics ensemble (method.md [M7]): config, network, losses, fitting, sampling."""

from wme.models.config import (
    EnsembleConfig,
    model_preset,
    mopo_model_config,
    paper_d4rl_model_config,
    pendulum_model_config,
)
from wme.models.ensemble import (
    EnsembleModel,
    dataset_disagreement,
    elite_disagreement,
    init_ensemble,
    load_model,
    log_prob,
    make_step_fn,
    member_log_prob_fn,
    mixture_log_prob,
    elite_mean_log_prob,
    per_sample_grads,
    predict,
    replace_member_params,
    save_model,
    step,
)
from wme.models.fit import FitHistory, evaluate_nll, fit
from wme.models.losses import gaussian_nll, weighted_mean

__all__ = [
    "EnsembleConfig", "EnsembleModel", "FitHistory", "dataset_disagreement", "elite_disagreement", "elite_mean_log_prob", "evaluate_nll", "fit",
    "gaussian_nll", "init_ensemble", "load_model", "log_prob", "make_step_fn", "member_log_prob_fn",
    "mixture_log_prob", "model_preset", "mopo_model_config", "paper_d4rl_model_config",
    "pendulum_model_config", "per_sample_grads", "predict", "replace_member_params", "save_model",
    "step", "weighted_mean",
]
