"""The evaluation protocol of ``wme train``, applied to a peer's policy.

:func:`optimize` (``wme train``) evaluates its policy in the real task after every ``eval_interval`` M-step
iterations (and at the end of each M-step): ``eval_episodes`` episodes, deterministic actions, episode i reset
with env seed ``10,000 + seed + i``; and once at the end: ``final_eval_episodes`` episodes with env seeds
``20,000 + seed + i``, the run's score. Its M-steps continue one policy (``warm_start_policy``), so evaluation
k of M-step j comes after ``j * mstep_steps + step_k`` updates in all. :func:`wme_protocol` reads these
numbers from a ``wme train`` preset, so a peer run with it is evaluated on the same episodes at the same
update counts; :func:`evaluate_actions` runs them with ``wme.eval``'s episode loop and D4RL normalisation.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Optional

import numpy as np

EVAL_SEED_OFFSET = 10_000
"""Env seed of the evaluations during training: 10,000 + the run's seed (wme.algorithms.optimization.loop)."""
FINAL_SEED_OFFSET = 20_000
"""Env seed of the final evaluation: 20,000 + the run's seed."""


@dataclasses.dataclass(frozen=True)
class EvalProtocol:
    """When and how a run is evaluated (all counts are updates of the policy since its start)."""

    eval_steps: tuple[int, ...]
    """update counts of the evaluations during training (increasing; the last is the run's length)"""
    eval_episodes: int
    """real episodes per evaluation during training"""
    final_episodes: int
    """real episodes of the final evaluation (the run's score)"""
    max_episode_steps: int
    """time limit of an evaluation episode"""
    deterministic: bool
    """evaluate the mean (deterministic) action"""
    last_block_start: int
    """evaluations at update counts above this are the last M-step's (their mean: the report's last-evaluations
    mean)"""

    @property
    def total_updates(self) -> int:
        return int(self.eval_steps[-1])

    def seeds(self, seed: int) -> dict:
        """The env seeds of run ``seed``: {"eval": 10,000 + seed, "final": 20,000 + seed}."""
        return {"eval": EVAL_SEED_OFFSET + int(seed), "final": FINAL_SEED_OFFSET + int(seed)}


def mstep_eval_steps(mstep_steps: int, eval_interval: int) -> list[int]:
    """The steps within one M-step after which :func:`~wme.algorithms.optimization.mstep.m_step` evaluates:
    every ``eval_interval`` and at its end (its chunks are min(eval_interval, steps left) long)."""
    out, done = [], 0
    while done < mstep_steps:
        done += min(int(eval_interval), int(mstep_steps) - done)
        out.append(done)
    return out


def wme_protocol(preset: str, steps: Optional[int] = None) -> EvalProtocol:
    """The evaluation protocol of ``wme train --preset PRESET``.

    ``steps`` None (or the preset's num_iterations x mstep_steps): wme's own evaluation points; another value:
    every eval_interval updates and at ``steps`` (the last M-step's block: the last mstep_steps updates)."""
    from wme.algorithms.optimization import optimization_preset

    cfg = optimization_preset(preset)
    if not cfg.warm_start_policy:
        raise ValueError(f"preset {preset!r} restarts the policy in every M-step: its evaluation points are not "
                         "one run's update counts")
    total = int(cfg.num_iterations) * int(cfg.mstep_steps)
    if steps is None or int(steps) == total:
        per = mstep_eval_steps(cfg.mstep_steps, cfg.eval_interval)
        points = [j * int(cfg.mstep_steps) + p for j in range(int(cfg.num_iterations)) for p in per]
        last = (int(cfg.num_iterations) - 1) * int(cfg.mstep_steps)
    else:
        if int(steps) < 1:
            raise ValueError(f"steps must be a positive number of updates, got {steps}")
        points = mstep_eval_steps(int(steps), cfg.eval_interval)
        last = max(0, int(steps) - int(cfg.mstep_steps))
    return EvalProtocol(eval_steps=tuple(points), eval_episodes=int(cfg.eval_episodes),
                        final_episodes=int(cfg.final_eval_episodes), max_episode_steps=int(cfg.eval_max_episode_steps),
                        deterministic=bool(cfg.deterministic_eval), last_block_start=int(last))


def evaluate_actions(task: str, act: Callable[[np.ndarray], np.ndarray], episodes: int, seed: int,
                     max_episode_steps: int) -> dict:
    """``episodes`` real episodes of ``act(obs (S,) float32) -> action (A,)`` in the task's gymnasium env
    (:func:`wme.eval.run_episodes`: episode i reset with env seed ``seed + i``), as ``wme train`` evaluates:
    its dict plus ``normalized_mean`` (D4RL). An action that is not finite or leaves the action box raises
    ValueError (MuJoCo would clamp it but charge the control cost of the unclipped action)."""
    import gymnasium as gym

    from wme.algorithms.optimization.tasks import action_bounds, gym_id, normalized_score
    from wme.eval import run_episodes

    low, high = action_bounds(task)

    def checked(obs, _episode, _t):
        a = np.asarray(act(np.asarray(obs, np.float32)), np.float32)
        if a.shape != low.shape or not np.all(np.isfinite(a)) or np.any(a < low - 1e-5) or np.any(a > high + 1e-5):
            raise ValueError(f"the peer's action {a} is not a finite action of shape {low.shape} in the box "
                             f"[{low.min():g}, {high.max():g}]")
        return a

    env = gym.make(gym_id(task), max_episode_steps=int(max_episode_steps))
    try:
        out = run_episodes(env, checked, episodes, seed, gamma=0.99)
    finally:
        env.close()
    out["normalized_mean"] = normalized_score(task, out["mean"])
    out["seed"] = int(seed)
    return out


__all__ = ["EVAL_SEED_OFFSET", "EvalProtocol", "FINAL_SEED_OFFSET", "evaluate_actions", "mstep_eval_steps",
           "wme_protocol"]
