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


def dataset_task(metadata: dict, name) -> Optional[str]:
    """The task a dataset says it is from, or None: its metadata's ``task``, its environment id
    (``env_id``: 'Hopper-v5'; a Minari dataset's environment spec), its Minari id
    ('mujoco/hopper/medium-v0'), its name ('hopper-medium'), in that order."""
    cands = [metadata.get("task"), metadata.get("env_id"), metadata.get("minari_id"), metadata.get("name")]
    if name is not None and not isinstance(name, (dict, list)):
        cands.append(str(name))
    for c in cands:
        if not isinstance(c, str) or not c:
            continue
        for part in [os.path.basename(c)] + c.replace("\\", "/").split("/"):
            key = part.lower().split("-")[0]
            if key in TASKS:
                return key
    return None


def resolve_task(task: Optional[str], metadata: dict, name: str) -> str:
    """The canonical task of a run on a dataset: ``task`` if given, else the dataset's
    (:func:`dataset_task`). A ``task`` that contradicts the dataset's metadata (its ``task`` or
    environment id) is refused, naming both; ValueError naming the known tasks when neither tells."""
    from wme.suggest import did_you_mean

    own = dataset_task({k: metadata.get(k) for k in ("task", "env_id", "minari_id")}, None)
    if task is not None:
        key = os.path.basename(str(task)).lower().split("-")[0]
        if key not in TASKS:
            raise ValueError(f"unknown task {task!r}{did_you_mean(key, TASKS)}; choose one of {list(TASKS)}")
        if own is not None and own != key:
            src = metadata.get("env_id") or metadata.get("task") or metadata.get("minari_id")
            raise ValueError(f"task {task!r} contradicts dataset {name!r}, whose metadata says {own} ({src}); "
                             f"leave --task out or give --task {own}")
        return key
    found = own or dataset_task(metadata, name)
    if found is None:
        raise ValueError(f"cannot tell the task of dataset {name!r}; pass task= one of {list(TASKS)}")
    return found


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


def reference_returns(metadata: dict) -> Optional[tuple[float, float]]:
    """(random, expert) reference returns a dataset carries (a Minari dataset's ``ref_min_score`` /
    ``ref_max_score``), or None."""
    lo, hi = metadata.get("ref_min_score"), metadata.get("ref_max_score")
    if lo is None or hi is None:
        return None
    lo, hi = float(lo), float(hi)
    if not (np.isfinite(lo) and np.isfinite(hi) and hi != lo):
        return None
    return lo, hi


def normalized_score(task: str, undiscounted_return, reference: Optional[tuple[float, float]] = None) -> Optional[float]:
    """100 (R - R_random) / (R_expert - R_random): with the dataset's own reference returns where it has
    them (``reference``, :func:`reference_returns`), else D4RL's for the MuJoCo tasks; None for the
    pendulum without references."""
    if reference is not None:
        lo, hi = reference
        return float(100.0 * (float(undiscounted_return) - lo) / (hi - lo))
    if task not in MUJOCO_TASKS:
        return None
    from wme.eval.scores import normalized_score as d4rl_score

    return float(d4rl_score(task, undiscounted_return))
