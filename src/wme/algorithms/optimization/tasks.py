"""The tasks Algorithm 3 runs on, in one place: the D4RL MuJoCo tasks (hopper, walker2d, halfcheetah; their
gymnasium ids, action boxes, termination rules and D4RL normalised scores) and the paper's pendulum
(``wme/Pendulum-v0``, torque box +-2.5, never terminates, no normalised score, and a known reward
r(s) = -(1 - exp(-th^2)) that a model with ``learn_reward=False``, the pendulum study's, uses instead of
r_hat)."""

from __future__ import annotations

import os
from typing import Callable, Optional

import numpy as np

MUJOCO_TASKS = ("halfcheetah", "hopper", "walker2d")
TASKS = MUJOCO_TASKS + ("pendulum",)


def resolve_task(task: Optional[str], metadata: dict, name: str) -> str:
    """``task`` if given, else the dataset's metadata ``task``, else its name: 'hopper-medium' / 'Hopper-v5'
    / 'pendulum' -> the canonical task (ValueError naming the known ones otherwise)."""
    cand = task or metadata.get("task") or name
    key = os.path.basename(str(cand)).lower().split("-")[0]
    if key not in TASKS:
        raise ValueError(f"cannot tell the task of dataset {name!r} (got {cand!r}); pass task= one of {list(TASKS)}")
    return key


def gym_id(task: str) -> str:
    """The gymnasium id of the real task (the pendulum's is registered by ``wme.envs.pendulum``)."""
    if task == "pendulum":
        from wme.envs.pendulum import ENV_ID

        return ENV_ID
    from wme.eval import GYM_IDS

    return GYM_IDS[task]


def action_bounds(task: str) -> tuple[np.ndarray, np.ndarray]:
    """(low (A,), high (A,)) float32 action box of the task."""
    from wme.model_env.from_run import task_action_bounds

    return task_action_bounds(task)


def known_reward_fn(task: str) -> Optional[Callable]:
    """The task's reward ``(obs (B, S), action (B, A)) -> (B,)`` where wme has it in closed form (the
    pendulum), else None (a model must then learn the reward)."""
    if task == "pendulum":
        from wme.envs.pendulum import pendulum_reward

        return pendulum_reward
    return None


def start_observations(task: str, data, rule: str = "data") -> np.ndarray:
    """(M, S) float32 start states of model episodes: ``rule="data"``: the dataset's episode starts
    (``data.initial_observations``); ``rule="task"``: :data:`~wme.envs.start_states.TASK_START_SAMPLES` draws
    (key PRNGKey(0)) from the task's start distribution where wme has it (pendulum: (pi, 0) + N(0, 0.5^2)
    per coordinate; :func:`wme.envs.start_states.task_start_states`); ValueError for a task without one."""
    if rule == "data":
        return np.asarray(data.initial_observations, np.float32)
    if rule != "task":
        raise ValueError(f"start_states must be 'data' or 'task', got {rule!r}")
    from wme.envs.start_states import task_start_states

    obs = task_start_states(task)
    if obs is None:
        raise ValueError(f"start_states='task' needs a task whose start distribution wme knows (pendulum); {task} "
                         "has none: use start_states='data' (the dataset's episode starts)")
    if obs.shape[1] != data.obs_dim:
        raise ValueError(f"the {task} start states have dim {obs.shape[1]}, the dataset's observations {data.obs_dim}")
    return obs


def normalized_score(task: str, undiscounted_return) -> Optional[float]:
    """D4RL's normalised score for the MuJoCo tasks; None for the pendulum (no reference returns)."""
    if task not in MUJOCO_TASKS:
        return None
    from wme.eval.scores import normalized_score as d4rl_score

    return float(d4rl_score(task, undiscounted_return))


__all__ = ["MUJOCO_TASKS", "TASKS", "action_bounds", "gym_id", "known_reward_fn",
           "normalized_score", "resolve_task", "start_observations"]
