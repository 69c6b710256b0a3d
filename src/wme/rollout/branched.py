"""MOPO-style branched rollouts: short model rollouts from offline states (experiments.md [E0])."""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from wme.rollout.chains import _check_positive, _flatten_leading
from wme.rollout.divergence import _divergence_args, _model_step
from wme.types import Array, Policy, PRNGKey, StepFn, TerminationFn


class Rollout(NamedTuple):
    """Branched rollouts; every field has leading axes (H, B)."""

    obs: Array
    """(H, B, S) state at step h."""
    actions: Array
    """(H, B, A) action at step h."""
    rewards: Array
    """(H, B) reward (0 where diverged)."""
    next_obs: Array
    """(H, B, S) reached state (= obs where diverged)."""
    terminals: Array
    """(H, B) bool: the termination rule fired on this (valid) step."""
    valid: Array
    """(H, B) bool: the transition is real, i.e. the rollout had neither terminated nor
    diverged before step h and step h itself did not diverge."""
    diverged: Array
    """(H, B) bool: step h diverged (only flagged while the rollout was alive)."""

    def flatten(self) -> "Rollout":
        """Same fields with the (H, B) axes merged; select with ``valid``."""
        return _flatten_leading(self)


@functools.partial(jax.jit, static_argnames=("step_fn", "policy", "termination_fn", "horizon"))
def _branched_rollout(key, start_obs, low, high, max_abs_reward, *,
                      step_fn, policy, termination_fn, horizon):
    def body(carry, _):
        obs, alive, key = carry
        key, sub = jax.random.split(key)
        st = _model_step(step_fn, policy, termination_fn, obs, sub, low, high, max_abs_reward)
        rec = Rollout(
            obs=obs, actions=st.action, rewards=st.reward, next_obs=st.next_obs,
            terminals=alive & st.terminated, valid=alive & ~st.diverged,
            diverged=alive & st.diverged,
        )
        alive_next = alive & ~st.terminated & ~st.diverged
        obs = jnp.where(alive_next[:, None], st.next_obs, obs)
        return (obs, alive_next, key), rec

    alive0 = jnp.ones(start_obs.shape[:1], bool)
    _, rollout = jax.lax.scan(body, (start_obs, alive0, key), None, length=horizon)
    return rollout


def branched_rollout(
    key: PRNGKey,
    step_fn: StepFn,
    policy: Policy,
    start_obs: Array,
    *,
    horizon: int,
    termination_fn: TerminationFn | None = None,
    max_abs_state: float = 1e10,
    max_abs_reward: float | None = None,
    state_bounds: tuple[Array, Array] | None = None,
) -> Rollout:
    """MOPO-style h-step rollouts of (pi, P) from given states ``start_obs (B, S)``
    (divergence: ``state_bounds`` / ``max_abs_state`` / ``max_abs_reward`` as in :func:`restart_chain`).

    Returns a :class:`Rollout` with leading axes (horizon, B). After a rollout
    terminates or diverges its state is frozen and ``valid`` is False; the step that
    terminates is valid (``terminals`` True), the step that diverges is not.
    """
    _check_positive(horizon=horizon)
    start_obs = jnp.asarray(start_obs)
    if start_obs.ndim != 2:
        raise ValueError(f"start_obs must have shape (B, S), got {start_obs.shape}")
    return _branched_rollout(
        key, start_obs, *_divergence_args(state_bounds, max_abs_state, max_abs_reward),
        step_fn=step_fn, policy=policy, termination_fn=termination_fn, horizon=int(horizon),
    )
