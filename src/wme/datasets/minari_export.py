"""Export a wme dataset as a Minari dataset (``minari.create_dataset_from_buffers``).

Each episode becomes one ``minari.data_collector.EpisodeBuffer`` with T + 1
observations (the rows' observations plus the last row's next observation), T actions,
rewards, terminations and truncations. The dataset id is ``wme/<name>-v0``; it is
written under ``root`` (``MINARI_DATASETS_PATH`` for the call) or under Minari's own
default root, and ``minari.load_dataset(id)`` opens it (with the same
``MINARI_DATASETS_PATH``). It is first written whole under a hidden staging root beside it
(``.tmp-minari-*``, which Minari does not list) and then put in place by one directory swap
(``wme.rundir.install_dir``): a kill at any moment leaves the old dataset or the new one.
"""

from __future__ import annotations

import os
import shutil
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

    from minari.storage.datasets_root_dir import get_dataset_path

    from wme.rundir import install_dir, unique_dir

    task = card["task"]
    old = os.environ.get("MINARI_DATASETS_PATH")
    if root is not None:
        os.environ["MINARI_DATASETS_PATH"] = str(Path(root).resolve())
    dataset_id = minari_id(name)
    final_root = get_dataset_path()  # (MINARI_DATASETS_PATH, or Minari's default root)
    staging = unique_dir(final_root, ".tmp-minari-")
    os.environ["MINARI_DATASETS_PATH"] = str(staging)
    try:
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
        staged = Path(ds.spec.data_path).parent
        final = final_root / staged.relative_to(staging)
        for meta in staged.parent.iterdir():  # a namespace's metadata file, if Minari wrote one
            if meta.is_file() and not (final.parent / meta.name).exists():
                final.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(meta, final.parent / meta.name)
        return install_dir(staged, final)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old
