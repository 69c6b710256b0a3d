"""The start distributions wme knows in closed form, as a fixed sample: the paper's pendulum ((pi, 0) +
N(0, 0.5^2) per coordinate, its evaluation start). The D4RL MuJoCo tasks have none here (their model
episodes start from the dataset's episode starts, which are draws of the environment's reset)."""

from __future__ import annotations

from typing import Optional

import numpy as np

TASK_START_SAMPLES = 1000
"""States drawn (key PRNGKey(0)) from a task's start distribution."""


def task_start_states(task: str, n: int = TASK_START_SAMPLES) -> Optional[np.ndarray]:
    """(n, S) float32 draws (key PRNGKey(0)) from ``task``'s start distribution where wme has it (the
    pendulum: :func:`wme.envs.pendulum.evaluation_initial_states`), else None."""
    if task != "pendulum":
        return None
    import jax

    from wme.envs.pendulum import evaluation_initial_states

    return np.asarray(evaluation_initial_states(jax.random.PRNGKey(0), int(n)), np.float32)


__all__ = ["TASK_START_SAMPLES", "task_start_states"]
