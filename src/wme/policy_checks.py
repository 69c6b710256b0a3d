"""Early checks of user-supplied settings and policies, before the expensive work starts.

- :func:`check_alpha_gamma`: the weight power alpha (finite, >= 0) and the discount gamma (in (0, 1)).
- :func:`check_policy_actions`: call a policy once on a few states and refuse actions of the
  wrong shape, non-finite actions and actions outside the task's action bounds (up to a small
  float tolerance). Out-of-bound actions are refused, not clipped: a model fitted on in-bound
  data would be queried outside its data, and a real MuJoCo env clamps the control but charges
  the control cost of the unclipped action, so either estimate would be of another policy.
  A D4RL task's bounds are :func:`wme.eval.scores.task_action_bounds`.
"""

from __future__ import annotations

import math
from typing import Optional

import jax
import numpy as np

BOUNDS_RTOL = 1e-5

DEFAULT_ALPHA = 0.2
"""The weight power w^alpha a Python call uses when none is given (``wme.train``, ``wme.evaluate_policy``):
the paper's 0.2. The command line asks for it (``wme train --alpha``); grids list theirs (``--alphas``)."""
"""Actions may exceed the bounds by this fraction of max(1, |bound|) (float round-off of tanh * scale)."""


def check_alpha_gamma(alpha, gamma) -> tuple[float, float]:
    """(float(alpha), float(gamma)) after checking alpha is finite and >= 0 and 0 < gamma < 1."""
    try:
        a = float(alpha)
    except (TypeError, ValueError):
        raise ValueError(f"alpha must be a number >= 0, got {alpha!r}") from None
    if not (math.isfinite(a) and a >= 0.0):
        raise ValueError(f"alpha must be finite and >= 0 (0 = ERM, 1 = full weighting), got {alpha!r}")
    try:
        g = float(gamma)
    except (TypeError, ValueError):
        raise ValueError(f"gamma must be a number in (0, 1), got {gamma!r}") from None
    if not 0.0 < g < 1.0:
        raise ValueError(f"gamma must be in (0, 1), got {gamma!r}")
    return a, g


def probe_states(observations, num: int = 8) -> np.ndarray:
    """``num`` rows of ``observations`` (N, S), evenly spread over the N rows (all rows when N <= num)."""
    obs = np.asarray(observations, np.float32)
    if obs.ndim != 2 or obs.shape[0] == 0:
        raise ValueError(f"need observations of shape (N, S) with N >= 1 to probe the policy, got {obs.shape}")
    idx = np.unique(np.linspace(0, obs.shape[0] - 1, min(int(num), obs.shape[0])).round().astype(int))
    return obs[idx]


def _fmt(v: np.ndarray) -> str:
    v = np.asarray(v, np.float64).reshape(-1)
    if v.size and np.all(v == v[0]):
        return f"{v[0]:g}"
    return "[" + ", ".join(f"{x:g}" for x in v) + "]"


def check_policy_actions(policy, obs, action_dim: int, bounds=None, *, name: Optional[str] = None,
                         key=None) -> np.ndarray:
    """Call ``policy(obs, key)`` once and check its actions; returns them as a numpy array.

    obs: (B, S) states (the policy must return (B, A)) or one state (S,) (it must return (A,)).
    action_dim: A. bounds: optional (low, high), scalars or (A,) arrays; actions beyond them by
    more than ``BOUNDS_RTOL * max(1, |bound|)`` are refused. name: the task, for the message.
    Raises ValueError naming the shape, the non-finite count or the largest |action|.
    """
    obs = np.asarray(obs, np.float32)
    expected = obs.shape[:-1] + (int(action_dim),)
    a = np.asarray(policy(obs, jax.random.PRNGKey(0) if key is None else key))
    where = f"{obs.shape[0]} dataset states" if obs.ndim == 2 else "one state"
    if a.shape != expected:
        raise ValueError(f"policy returns actions of shape {a.shape}, expected {expected} (probed on {where} "
                         f"of shape {obs.shape})")
    a = a.astype(np.float64)
    bad = ~np.isfinite(a)
    if bad.any():
        raise ValueError(f"policy returns non-finite actions (NaN or inf) on {where}: {int(bad.sum())} of "
                         f"{a.size} entries")
    if bounds is not None:
        low = np.broadcast_to(np.asarray(bounds[0], np.float64), expected[-1:])
        high = np.broadcast_to(np.asarray(bounds[1], np.float64), expected[-1:])
        tol = BOUNDS_RTOL * np.maximum(1.0, np.maximum(np.abs(low), np.abs(high)))
        if np.any(a < low - tol) or np.any(a > high + tol):
            of = f" of {name}" if name else ""
            raise ValueError(f"policy actions leave the action bounds [{_fmt(low)}, {_fmt(high)}]{of} "
                             f"(max |a| = {np.max(np.abs(a)):.4g} on {where})")
    return a
