"""Human-readable summaries of datasets (used by ``wme data info PATH``)."""

from __future__ import annotations

import numpy as np

from wme.data.dataset import Dataset
from wme.data.validation import DatasetValidationError


def summarize(dataset: Dataset) -> dict:
    """Plain-Python statistics of a dataset.

    Keys: size, obs_dim, act_dim, episodes, return_mean / return_std / return_min /
    return_max (undiscounted episode returns), length_mean / length_min / length_max,
    terminals, timeouts (flag counts), reward_min, reward_max, obs_min, obs_max
    (lists of S per-dimension extremes), obs_range_min / obs_range_max (overall),
    metadata.
    """
    returns = dataset.episode_returns().astype(np.float64)
    lengths = dataset.episode_lengths()
    obs_min = dataset.observations.min(axis=0)
    obs_max = dataset.observations.max(axis=0)
    return {
        "size": dataset.size,
        "obs_dim": dataset.obs_dim,
        "act_dim": dataset.act_dim,
        "episodes": dataset.num_episodes,
        "return_mean": float(returns.mean()),
        "return_std": float(returns.std()),
        "return_min": float(returns.min()),
        "return_max": float(returns.max()),
        "length_mean": float(lengths.mean()),
        "length_min": int(lengths.min()),
        "length_max": int(lengths.max()),
        "terminals": int(dataset.terminals.sum()),
        "timeouts": int(dataset.timeouts.sum()),
        "reward_min": float(dataset.rewards.min()),
        "reward_max": float(dataset.rewards.max()),
        "obs_min": [float(v) for v in obs_min],
        "obs_max": [float(v) for v in obs_max],
        "obs_range_min": float(obs_min.min()),
        "obs_range_max": float(obs_max.max()),
        "metadata": dict(dataset.metadata),
    }


def format_summary(d: dict) -> str:
    """Multi-line text of a :func:`summarize` dict."""
    lines = [
        f"transitions : {d['size']}",
        f"obs_dim     : {d['obs_dim']}",
        f"act_dim     : {d['act_dim']}",
        f"episodes    : {d['episodes']}",
        f"return      : mean {d['return_mean']:.4g}  std {d['return_std']:.4g}  "
        f"min {d['return_min']:.4g}  max {d['return_max']:.4g}",
        f"ep. length  : mean {d['length_mean']:.4g}  min {d['length_min']}  max {d['length_max']}",
        f"flags       : {d['terminals']} terminals, {d['timeouts']} timeouts",
        f"reward      : min {d['reward_min']:.4g}  max {d['reward_max']:.4g}",
        f"observation : min {d['obs_range_min']:.4g}  max {d['obs_range_max']:.4g} (over all dims)",
    ]
    meta = d.get("metadata") or {}
    drv = meta.get("next_observations_derived")
    if isinstance(drv, dict):
        timeouts = int(drv.get("dropped_timeout_rows", 0))
        lines.append(
            f"dropped     : {drv['dropped_rows']} of {drv['rows_in_file']} rows: the file has no next_observations, "
            f"so each row's next observation is the next row's observation (D4RL's rule) and the last row, which "
            f"has none, is dropped" + (f", as are {timeouts} time-out rows" if timeouts > 0 else ""))
    for k in sorted(meta):
        if k == "next_observations_derived":
            continue
        if k == "concatenated_from":
            lines.append(f"meta.{k}: {len(meta[k])} parts")
            continue
        lines.append(f"meta.{k}: {meta[k]}")
    return "\n".join(lines)


def inspect_path(path) -> str:
    """Load ``path`` (anything :func:`wme.data.load` accepts) and return its summary text.

    Never raises for a bad dataset: validation errors are returned as a
    "validation problems" list, a missing dataset as "not found".
    """
    return inspect_path_status(path)[0]


def inspect_path_status(path) -> tuple[str, bool]:
    """(:func:`inspect_path`'s text, whether the dataset loaded without problems)."""
    from wme.data.loaders import load

    try:
        data = load(path)
    except FileNotFoundError as exc:
        return f"{path}: not found ({exc})", False
    except DatasetValidationError as exc:
        return f"{path}: validation problems ({len(exc.problems)}):\n" + "\n".join(
            f"  - {p}" for p in exc.problems
        ), False
    except ValueError as exc:
        return f"{path}: validation problems (1):\n  - {exc}", False
    return f"{path}\n" + format_summary(summarize(data)), True
