"""Algorithms: model-based policy evaluation (ERM, Algorithms 1 and 2) and, in the subpackage
``wme.algorithms.optimization``, policy optimisation (Algorithm 3)."""

from wme.algorithms.evaluation import METHODS, EvaluationConfig, EvaluationResult, evaluate
from wme.algorithms.model_rollouts import model_return, simulate_state_actions

__all__ = ["METHODS", "EvaluationConfig", "EvaluationResult", "evaluate", "model_return", "simulate_state_actions"]
