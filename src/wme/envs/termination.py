"""Termination rules of the benchmark tasks, as pure JAX functions on observations.

Used by model rollouts (method.md [M12] / 4.0 "Simulated data", "M-step"): a simulated
episode ends when the task's termination rule fires on the predicted next state.
Every rule has the :data:`wme.types.TerminationFn` signature
``termination_fn(obs (..., S), action (..., A), next_obs (..., S)) -> done (...) bool``
and additionally reports ``done = True`` whenever ``next_obs`` has a non-finite entry.

The MuJoCo rules reproduce gymnasium's v5 defaults with
``exclude_current_positions_from_observation=True`` (the observation starts at the
torso height ``z = qpos[1]``, followed by the torso angle ``qpos[2]``):

- Hopper-v5:  healthy iff ``all(-100 < next_obs[1:] < 100)`` and ``next_obs[0] > 0.7``
  and ``-0.2 < next_obs[1] < 0.2``.
- Walker2d-v5: healthy iff ``0.8 < next_obs[0] < 2.0`` and ``-1 < next_obs[1] < 1``.
- HalfCheetah-v5 and the pendulum never terminate.

``done = not healthy``. Known deviation: gymnasium applies Hopper's state range to
the *unclipped* joint velocities, while the observation (and hence this rule) clips
velocities to [-10, 10]; the two disagree only when |qvel| > 100, which does not
happen in practice.
"""

from __future__ import annotations

import re

import jax.numpy as jnp

from wme.types import Array, TerminationFn


def _non_finite(next_obs: Array) -> Array:
    """(..., S) -> (...) bool: True where any coordinate is NaN or infinite."""
    return ~jnp.all(jnp.isfinite(next_obs), axis=-1)


def hopper_termination(obs: Array, action: Array, next_obs: Array) -> Array:
    """Hopper-v5 termination on ``next_obs (..., 11)`` -> ``(...)`` bool."""
    del obs, action
    z = next_obs[..., 0]
    angle = next_obs[..., 1]
    rest = next_obs[..., 1:]
    healthy_state = jnp.all((rest > -100.0) & (rest < 100.0), axis=-1)
    healthy = healthy_state & (z > 0.7) & (angle > -0.2) & (angle < 0.2)
    return ~healthy | _non_finite(next_obs)


def walker2d_termination(obs: Array, action: Array, next_obs: Array) -> Array:
    """Walker2d-v5 termination on ``next_obs (..., 17)`` -> ``(...)`` bool."""
    del obs, action
    z = next_obs[..., 0]
    angle = next_obs[..., 1]
    healthy = (z > 0.8) & (z < 2.0) & (angle > -1.0) & (angle < 1.0)
    return ~healthy | _non_finite(next_obs)


def never_terminate(obs: Array, action: Array, next_obs: Array) -> Array:
    """HalfCheetah / pendulum: never terminates; ``done`` only for non-finite ``next_obs``."""
    del obs, action
    return _non_finite(next_obs)


_RULES: dict[str, TerminationFn] = {
    "hopper": hopper_termination,
    "walker2d": walker2d_termination,
    "halfcheetah": never_terminate,
    "pendulum": never_terminate,
}
_ALIASES = {"walker": "walker2d", "half_cheetah": "halfcheetah", "cheetah": "halfcheetah"}


def canonical_task_name(task: str) -> str:
    """Map names such as ``"Hopper-v5"``, ``"hopper-medium-replay-v2"``,
    ``"mujoco/walker2d/expert-v0"`` or ``"Pendulum-v1"`` to a known task key.

    Raises:
      ValueError: when no component of ``task`` names a known task.
    """
    if not isinstance(task, str) or not task:
        raise ValueError(f"task must be a non-empty string, got {task!r}")
    tokens = [t for t in re.split(r"[-/\s]+", task.strip().lower()) if t]
    for token in tokens:
        token = _ALIASES.get(token, token)
        if token in _RULES:
            return token
    raise ValueError(
        f"unknown task {task!r}: no termination rule for it; known tasks are "
        f"{sorted(_RULES)} (names like 'Hopper-v5' or 'hopper-medium-v2' also work)"
    )


def get_termination_fn(task: str) -> TerminationFn:
    """Termination rule ``(obs, action, next_obs) -> done (...) bool`` of ``task``.

    ``task`` is case-insensitive and may carry a version or dataset suffix
    (``"Hopper-v5"``, ``"hopper-medium"``, ``"halfcheetah-medium-expert-v2"``).

    Raises:
      ValueError: for an unknown task (the message lists the known ones).
    """
    return _RULES[canonical_task_name(task)]


__all__ = [
    "canonical_task_name",
    "get_termination_fn",
    "hopper_termination",
    "never_terminate",
    "walker2d_termination",
]
