"""Evaluation: D4RL normalised scores and real-environment returns of a policy."""

from wme.eval.returns import evaluate_policy_returns, run_episodes
from wme.eval.scores import GYM_IDS, REFERENCE_RETURNS, normalized_score, task_of

__all__ = ["GYM_IDS", "REFERENCE_RETURNS", "evaluate_policy_returns", "normalized_score", "run_episodes", "task_of"]
