"""D4RL normalised scores (experiments.md [E2]).

normalized_score = 100 * (return - random_ref) / (expert_ref - random_ref), with the
reference returns of D4RL (Fu et al., 2020; ``REF_MIN_SCORE`` / ``REF_MAX_SCORE`` in
d4rl/infos.py, the same for the v0, v1 and v2 MuJoCo datasets).
"""

from __future__ import annotations

import functools

import numpy as np

REFERENCE_RETURNS: dict[str, dict[str, float]] = {
    "halfcheetah": {"random": -280.178953, "expert": 12135.0},
    "hopper": {"random": -20.272305, "expert": 3234.3},
    "walker2d": {"random": 1.629008, "expert": 4592.3},
}

GYM_IDS = {"halfcheetah": "HalfCheetah-v5", "hopper": "Hopper-v5", "walker2d": "Walker2d-v5"}


@functools.lru_cache(maxsize=None)
def _gym_bounds(env_id: str) -> tuple[tuple, tuple]:
    import gymnasium as gym

    env = gym.make(env_id)
    try:
        return tuple(np.asarray(env.action_space.low).tolist()), tuple(np.asarray(env.action_space.high).tolist())
    finally:
        env.close()


def task_action_bounds(task: str) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) of the gymnasium action space of a D4RL task ("hopper", "walker2d", "halfcheetah")."""
    low, high = _gym_bounds(GYM_IDS[task])
    return np.asarray(low, np.float32), np.asarray(high, np.float32)


def task_of(name: str) -> str:
    """'hopper-medium-expert' / 'Hopper-v5' / 'hopper' -> 'hopper'."""
    key = name.lower().split("-")[0]
    if key not in REFERENCE_RETURNS:
        raise ValueError(f"no D4RL reference returns for {name!r}; known tasks: {sorted(REFERENCE_RETURNS)}")
    return key


def normalized_score(task: str, undiscounted_return):
    """D4RL-normalised score of an (array of) undiscounted episode return(s)."""
    ref = REFERENCE_RETURNS[task_of(task)]
    value = 100.0 * (np.asarray(undiscounted_return, np.float64) - ref["random"]) / (ref["expert"] - ref["random"])
    return float(value) if np.ndim(value) == 0 else value


def d4rl_dataset_scores() -> dict[str, float]:
    """{dataset name: D4RL's own approximate data score} (``reference/d4rl_dataset_scores.json``)."""
    import json
    from pathlib import Path

    path = Path(__file__).with_name("reference") / "d4rl_dataset_scores.json"
    return dict(json.loads(path.read_text())["scores"])
