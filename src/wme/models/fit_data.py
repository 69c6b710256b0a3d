"""The rows of an ensemble fit: validated (x, y, w) arrays and their train / hold-out split (host numpy).

x = [s, a] (N, S + A) model inputs, y (N, D) targets ((r, s' - s), or s' - s when the reward is
known), w (N,) per-row weights of the weighted likelihood (all ones for ERM). Everything here
runs on the host before any training (see :func:`wme.models.fit`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from wme.early_stopping import holdout_split
from wme.models.config import EnsembleConfig
from wme.models.network import make_targets, model_inputs


def dataset_arrays(data):
    """(obs (N, S), actions (N, A), next_obs (N, S), rewards (N,)) float32 numpy arrays from a
    Dataset-like object; refuses a missing field or fields of different row counts."""
    try:
        obs = np.asarray(data.observations, np.float32)
        act = np.asarray(data.actions, np.float32)
        nxt = np.asarray(data.next_observations, np.float32)
        rew = np.asarray(data.rewards, np.float32).reshape(-1)
    except AttributeError as e:
        raise TypeError(
            "fit expects a wme.data.Dataset (or an object with observations, actions, "
            f"next_observations and rewards arrays): {e}"
        ) from None
    n = obs.shape[0]
    for name, arr in (("actions", act), ("next_observations", nxt), ("rewards", rew)):
        if arr.shape[0] != n:
            raise ValueError(f"{name} has {arr.shape[0]} rows but observations has {n}")
    return obs, act, nxt, rew


def check_weights(weights, n, name="weights"):
    """(N,) float32 per-row weights: None -> ones; refuses wrong shapes or row counts, non-finite or
    negative entries, and weights that are all zero (the weighted loss would be identically 0)."""
    if weights is None:
        return np.ones((n,), np.float32)
    w = np.asarray(weights, np.float32)
    if w.ndim == 2 and w.shape[1] == 1:
        w = w[:, 0]
    if w.ndim != 1:
        raise ValueError(f"{name} must have shape (N,) (one weight per row), got shape {w.shape}")
    if w.shape[0] != n:
        raise ValueError(f"{name} has {w.shape[0]} rows but the dataset has {n}")
    if not np.all(np.isfinite(w)):
        bad = np.nonzero(~np.isfinite(w))[0]
        raise ValueError(f"{name} contain {bad.size} non-finite values (first at row {bad[0]})")
    if np.any(w < 0):
        raise ValueError(f"{name} must be non-negative (min {w.min():.3g} at row {int(np.argmin(w))})")
    if not np.any(w > 0):
        raise ValueError(f"{name} are all zero: the weighted loss would be identically 0 (nothing to fit)")
    return w


@dataclasses.dataclass(frozen=True)
class FitRows:
    """The training rows (x_tr, y_tr, w_tr) and the hold-out rows (x_ho, y_ho, w_ho) of a fit, in
    original units; obs_dim S, act_dim A of the data."""

    x_tr: np.ndarray
    y_tr: np.ndarray
    w_tr: np.ndarray
    x_ho: np.ndarray
    y_ho: np.ndarray
    w_ho: np.ndarray
    obs_dim: int
    act_dim: int


def split_rows(key, data, config: EnsembleConfig, weights=None, holdout=None, holdout_weights=None) -> FitRows:
    """Validate ``data`` (and ``weights``) and split it into training and hold-out rows.

    With ``holdout`` (a separate Dataset, weighted by ``holdout_weights``) all of ``data`` trains;
    otherwise a random (``key``) min(max_holdout, round(N * holdout_fraction)) rows (at least one
    when holdout_fraction > 0) are held out and the weights travel with their rows; with
    holdout_fraction = 0 the hold-out criterion is taken on the training rows.
    """
    obs, act, nxt, rew = dataset_arrays(data)
    n = obs.shape[0]
    if n < 2:
        raise ValueError(f"need at least 2 transitions to fit a model, got {n}")
    w = check_weights(weights, n)
    for name, arr in (("observations", obs), ("actions", act), ("next_observations", nxt), ("rewards", rew)):
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} contain non-finite values; clean the dataset first")
    x_all = model_inputs(obs, act)
    y_all = make_targets(config, obs, nxt, rew)
    dims = dict(obs_dim=obs.shape[1], act_dim=act.shape[1])
    if holdout is not None:
        h_obs, h_act, h_nxt, h_rew = dataset_arrays(holdout)
        x_ho = model_inputs(h_obs, h_act)
        w_ho = check_weights(holdout_weights, x_ho.shape[0], "holdout_weights")
        return FitRows(x_all, y_all, w, x_ho, make_targets(config, h_obs, h_nxt, h_rew), w_ho, **dims)
    tr, ho = holdout_split(key, n, config.holdout_fraction, max_rows=config.max_holdout)
    n_ho = ho.size
    x_tr, y_tr, w_tr = x_all[tr], y_all[tr], w[tr]
    if n_ho == 0:  # no hold-out: select on the training rows
        return FitRows(x_tr, y_tr, w_tr, x_tr, y_tr, w_tr, **dims)
    if weights is not None and not np.any(w_tr > 0):
        raise ValueError(f"weights are zero on all {tr.size} training rows (the other {n_ho} rows "
                         f"are held out); the weighted loss would be identically 0")
    if weights is not None and not np.any(w[ho] > 0):
        raise ValueError(f"weights are zero on all {n_ho} held-out rows (holdout_fraction="
                         f"{config.holdout_fraction}): early stopping would see a constant loss; pass "
                         f"holdout= or config.holdout_fraction=0")
    return FitRows(x_tr, y_tr, w_tr, x_all[ho], y_all[ho], w[ho], **dims)
