"""Algorithms: model-based policy evaluation (ERM, Algorithms 1 and 2)."""

from wme.algorithms.evaluation import (
    METHODS,
    EvaluationConfig,
    EvaluationResult,
    evaluate,
    model_return,
    simulate_state_actions,
)

__all__ = ["METHODS", "EvaluationConfig", "EvaluationResult", "evaluate", "model_return", "simulate_state_actions"]
