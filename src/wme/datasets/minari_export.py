"""Export a wme dataset as a Minari dataset (``minari.create_dataset_from_buffers``).

Each episode becomes one ``minari.data_collector.EpisodeBuffer`` with T + 1
observations (the rows' observations plus the last row's next observation), T actions,
rewards, terminations and truncations. The dataset id is ``wme/<name>-v0``; it is
written under ``root`` (``MINARI_DATASETS_PATH`` for the call) or under Minari's own
default root, and ``minari.load_dataset(id)`` opens it (with the same
``MINARI_DATASETS_PATH``).
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np

from wme.data.dataset import Dataset


def minari_id(name: str) -> str:
    return f"wme/{name}-v0"


def episode_buffers(data: Dataset) -> list:
    from minari.data_collector import EpisodeBuffer

    ends = np.nonzero(data.episode_ends)[0]
    starts = np.concatenate([[0], ends[:-1] + 1])
    out = []
    for i, (a, b) in enumerate(zip(starts, ends + 1)):
        obs = np.concatenate([data.observations[a:b], data.next_observations[b - 1:b]])
        trunc = np.array(data.timeouts[a:b])
        trunc[-1] |= not data.terminals[b - 1]  # every episode ends in a flag
        out.append(EpisodeBuffer(id=i, observations=obs, actions=data.actions[a:b], rewards=data.rewards[a:b],
                                 terminations=data.terminals[a:b], truncations=trunc))
    return out


def write_minari(data: Dataset, name: str, card: dict, root=None) -> Path:
    """Write ``data`` as the Minari dataset ``wme/<name>-v0``; returns its directory."""
    import gymnasium as gym
    import minari

    from wme.eval.scores import GYM_IDS, REFERENCE_RETURNS

    task = card["task"]
    old = os.environ.get("MINARI_DATASETS_PATH")
    if root is not None:
        os.environ["MINARI_DATASETS_PATH"] = str(Path(root).resolve())
    try:
        dataset_id = minari_id(name)
        try:
            minari.delete_dataset(dataset_id)
        except Exception:  # noqa: BLE001 - nothing to replace
            pass
        env = gym.make(GYM_IDS[task], max_episode_steps=1000)
        try:
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message=".*(code_permalink|author_email|eval_env)", category=UserWarning)
                ds = minari.create_dataset_from_buffers(
                    dataset_id, episode_buffers(data), env=env,
                    algorithm_name="SAC behaviour policy (wme D4RL protocol)", author="wme",
                    ref_min_score=REFERENCE_RETURNS[task]["random"], ref_max_score=REFERENCE_RETURNS[task]["expert"],
                    description=f"{name}: built by `{card['command']}`; "
                                f"normalised score {card['normalized_score_mean']:.1f}",
                )
        finally:
            env.close()
        return Path(ds.spec.data_path).parent
    finally:
        if root is not None:
            if old is None:
                os.environ.pop("MINARI_DATASETS_PATH", None)
            else:
                os.environ["MINARI_DATASETS_PATH"] = old
