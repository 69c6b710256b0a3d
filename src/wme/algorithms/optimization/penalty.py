"""The penalised reward of the M-step (method.md [M12]):
r_tilde = clip(r_hat - k (c_hat - h_min), +-reward_clip), k = (1 - gamma) b_hat (or b_hat: the authors' code)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def penalty_coefficient(b: float, gamma: float, one_minus_gamma: bool = True) -> float:
    """The factor k of r_tilde = r_hat - k (c_hat - h_min): (1-gamma) b (method.md [M12]) or b (authors' D4RL code)."""
    return float(b) * ((1.0 - float(gamma)) if one_minus_gamma else 1.0)


def penalized_reward(r_hat, c_hat, *, b_hat, h_min, gamma, reward_clip, one_minus_gamma: bool = True):
    """r_tilde = clip(r_hat - (1-gamma) b_hat (c_hat - h_min), -reward_clip, reward_clip) (method.md [M12]).

    r_hat, c_hat: (B,) predicted rewards and error estimates c_hat(s, a). Without
    ``one_minus_gamma`` the factor (1-gamma) is dropped. Works on numpy and JAX arrays.
    """
    k = b_hat * ((1.0 - gamma) if one_minus_gamma else 1.0)
    return _clipped_penalty(r_hat, c_hat - h_min, k, reward_clip)


def _clipped_penalty(r_hat, err, coef, reward_clip):
    """clip(r_hat - coef * err, -reward_clip, reward_clip)."""
    xp = jnp if any(isinstance(v, jax.Array) for v in (r_hat, err, coef, reward_clip)) else np
    return xp.clip(r_hat - coef * err, -reward_clip, reward_clip)
