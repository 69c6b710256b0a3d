"""The divergence rule of model rollouts (package docstring): the data-relative state box, the
diverged fractions and their warning, and one model step with divergence and termination detection."""

from __future__ import annotations

import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from wme.types import Array

#: Default widening factor f of :func:`divergence_bounds`.
DEFAULT_DIVERGENCE_FACTOR = 1.0
#: Default floor of the per-dimension width in :func:`divergence_bounds` (absolute, state units).
DIVERGENCE_MIN_WIDTH = 1.0
#: :func:`warn_if_diverged` warns above this fraction of diverged model episodes.
DIVERGED_WARN_FRACTION = 0.05


def divergence_bounds(
    observations,
    factor: float | None = DEFAULT_DIVERGENCE_FACTOR,
    *,
    next_observations=None,
    min_width: float = DIVERGENCE_MIN_WIDTH,
) -> tuple[np.ndarray, np.ndarray]:
    """The data-relative state box of the divergence rule: (low (S,), high (S,)) float32.

    With m_j, M_j the minimum and maximum of dimension j over ``observations`` (N, S) and
    ``next_observations`` (N', S) (if given) and the width w_j = max(M_j - m_j, min_width),
      low_j = m_j - f w_j,   high_j = M_j + f w_j.
    A model step whose next state leaves [low, high] in some coordinate diverges: the episode
    ends there and that step's reward is not counted (module docstring).

    Why f = 1 (the default): the box is then three times as wide as the data in every
    dimension. A state one whole data range beyond what was ever observed has no data support,
    so the model is extrapolating there; a policy better or worse than the behaviour one still
    fits (e.g. a forward velocity up to twice the data's fastest), while a model that blows up
    grows geometrically and leaves the box within a few steps, long before its rewards reach
    the 1e8 scale the old |s| > 1e10 rule allowed (HalfCheetah OPE estimates of -3e8).
    The width floor (default 1.0, below the range of every non-constant dimension of the
    MuJoCo and pendulum data) keeps a constant dimension of the data from diverging at the
    first step: a model's small per-step noise there (std ~exp(-5) for a log-variance at
    MOPO's bound of -10) random-walks ~0.2 over 1000 steps.

    ``factor=None`` returns the unbounded box (-inf, +inf): only non-finite states and
    ``|s| > max_abs_state`` then diverge (the behaviour before this rule).
    """
    obs = np.asarray(observations, np.float64)
    if obs.ndim != 2 or obs.shape[0] == 0:
        raise ValueError(f"observations must have shape (N, S) with N >= 1, got {obs.shape}")
    if next_observations is not None:
        nxt = np.asarray(next_observations, np.float64)
        if nxt.ndim != 2 or nxt.shape[1] != obs.shape[1]:
            raise ValueError(f"next_observations must have shape (N, {obs.shape[1]}), got {nxt.shape}")
        obs = np.concatenate([obs, nxt], axis=0)
    if factor is None:
        inf = np.full(obs.shape[1], np.inf, np.float32)
        return -inf, inf
    if not (isinstance(factor, (int, float, np.number)) and np.isfinite(factor) and factor >= 0):
        raise ValueError(f"divergence factor must be a finite number >= 0 or None, got {factor!r}")
    if not (isinstance(min_width, (int, float, np.number)) and np.isfinite(min_width) and min_width > 0):
        raise ValueError(f"min_width must be a finite number > 0, got {min_width!r}")
    if not np.isfinite(obs).all():
        raise ValueError("observations contain non-finite values; the data box of the divergence rule "
                         "needs finite data (clean the dataset or pass factor=None)")
    lo, hi = obs.min(axis=0), obs.max(axis=0)
    width = np.maximum(hi - lo, float(min_width))
    return (lo - factor * width).astype(np.float32), (hi + factor * width).astype(np.float32)


def diverged_fraction(diverged) -> float:
    """Fraction of True entries of a bool array of per-episode divergence flags (0.0 if empty)."""
    d = np.asarray(diverged, bool)
    return float(d.mean()) if d.size else 0.0


def warn_if_diverged(fraction: float, what: str, factor: float | None, how: str,
                     threshold: float = DIVERGED_WARN_FRACTION) -> bool:
    """``warnings.warn`` (RuntimeWarning) when more than ``threshold`` (default 5 %) of model
    episodes diverged; returns whether it warned. ``what`` names the episodes, ``how`` says how
    to change the rule (e.g. the config field)."""
    if fraction is None or not fraction > threshold:
        return False
    rule = ("non-finite or |s| > max_abs_state" if factor is None else
            f"non-finite, or a state outside the data's per-dimension range widened by "
            f"factor={factor:g} x that range on each side")
    warnings.warn(
        f"{fraction:.1%} of {what} diverged (warning above {threshold:.0%}; divergence rule: {rule}). "
        f"A diverged episode ends there and earns no further reward, so the model's estimates are "
        f"unreliable there. Change the rule with {how}.",
        RuntimeWarning, stacklevel=3,
    )
    return True


class CheckedStep(NamedTuple):
    """One checked model step of B states (:func:`checked_step`); every field has leading axis B."""

    action: Array
    """(B, A) the action taken."""
    next_obs: Array
    """(B, S) the reached state (= obs where diverged)."""
    reward: Array
    """(B,) the step's reward (0 where diverged)."""
    terminated: Array
    """(B,) bool: the termination rule fired (never where diverged)."""
    diverged: Array
    """(B,) bool: the step diverged (:func:`step_diverged`)."""


def _state_box(state_bounds, max_abs_state):
    """(low, high) float32 of the divergence box: ``state_bounds`` (arrays of shape (S,) or ())
    intersected with [-max_abs_state, max_abs_state]; traced values are fine."""
    m = jnp.asarray(max_abs_state, jnp.float32)
    if jnp.ndim(m) != 0:
        raise ValueError(f"max_abs_state must be a scalar, got shape {jnp.shape(m)}")
    if state_bounds is None:
        return -m, m
    try:
        low, high = state_bounds
    except (TypeError, ValueError):
        raise ValueError("state_bounds must be a pair (low, high) of arrays of shape (S,)") from None
    low, high = jnp.asarray(low, jnp.float32), jnp.asarray(high, jnp.float32)
    if low.ndim > 1 or low.shape != high.shape:
        raise ValueError(f"state_bounds must be two arrays of the same shape (S,), got {low.shape} and {high.shape}")
    return jnp.maximum(low, -m), jnp.minimum(high, m)


def state_bound_arrays(state_bounds, obs_dim: int):
    """``state_bounds`` = (low, high) as two float32 arrays of shape (obs_dim,) for jitted rollouts
    (traced values: a new dataset's box does not recompile); None: the unbounded box (-inf, inf)."""
    if state_bounds is None:
        inf = jnp.full((obs_dim,), jnp.inf, jnp.float32)
        return -inf, inf
    low, high = (jnp.asarray(b, jnp.float32) for b in state_bounds)
    if low.shape != (obs_dim,) or high.shape != (obs_dim,):
        raise ValueError(f"state_bounds must be two arrays of shape ({obs_dim},), got {low.shape} and {high.shape}")
    return low, high


def step_diverged(next_obs, action, reward, low, high, max_abs_reward):
    """The divergence rule of one model step (package docstring): (...) bool, true where ``next_obs``
    (..., S), ``action`` (..., A) or ``reward`` (...) has a non-finite entry, ``next_obs`` leaves
    [low, high] in some coordinate, or |reward| > max_abs_reward."""
    return (
        ~jnp.all(jnp.isfinite(next_obs), axis=-1)
        | ~jnp.all(jnp.isfinite(action), axis=-1)
        | ~jnp.isfinite(reward)
        | jnp.any((next_obs < low) | (next_obs > high), axis=-1)
        | (jnp.abs(reward) > max_abs_reward)
    )


def _divergence_args(state_bounds, max_abs_state, max_abs_reward):
    """(low, high, max_abs_reward) of the jitted rollouts: the box of :func:`_state_box` and the reward
    threshold (None: inf)."""
    low, high = _state_box(state_bounds, max_abs_state)
    return low, high, jnp.inf if max_abs_reward is None else max_abs_reward


def checked_step(step_fn, termination_fn, obs, action, key, low, high, max_abs_reward) -> CheckedStep:
    """One model step ``step_fn(obs (B, S), action (B, A), key)`` with divergence and termination detection:
    diverged by :func:`step_diverged` (a next state with some coordinate j outside [low_j, high_j], low and
    high of shape (S,) or ()), terminated where ``termination_fn(obs, action, next_obs)`` fires and the step
    did not diverge; a diverged step keeps obs and earns reward 0. ``key`` goes to ``step_fn`` unchanged."""
    if jnp.ndim(low) == 1 and jnp.shape(low)[0] != obs.shape[-1]:
        raise ValueError(f"state_bounds have {jnp.shape(low)[0]} dimensions but the states have {obs.shape[-1]}")
    next_obs, reward = step_fn(obs, action, key)
    next_obs = next_obs.astype(obs.dtype)
    reward = jnp.reshape(reward, obs.shape[:1]).astype(obs.dtype)
    diverged = step_diverged(next_obs, action.reshape(action.shape[0], -1), reward, low, high, max_abs_reward)
    if termination_fn is None:
        terminated = jnp.zeros_like(diverged)
    else:
        terminated = jnp.reshape(termination_fn(obs, action, next_obs), diverged.shape)
        terminated = terminated.astype(bool) & ~diverged
    next_obs = jnp.where(diverged[:, None], obs, next_obs)
    reward = jnp.where(diverged, jnp.zeros_like(reward), reward)
    return CheckedStep(action, next_obs, reward, terminated, diverged)


def _model_step(step_fn, policy, termination_fn, obs, key, low, high, max_abs_reward) -> CheckedStep:
    """One step of (pi, P) from obs (B, S): ``k_pi, k_step = split(key)``, a = policy(obs, k_pi), then
    :func:`checked_step` with k_step."""
    k_pi, k_step = jax.random.split(key)
    action = policy(obs, k_pi)
    return checked_step(step_fn, termination_fn, obs, action, k_step, low, high, max_abs_reward)
