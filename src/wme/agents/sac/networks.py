"""SAC networks: a tanh-squashed Gaussian actor and twin Q critics (Haarnoja et al., 2018).

Shapes: B = batch, S = observation dim, A = action dim. ``precision`` "bf16" computes the
hidden-to-hidden matrix products in bfloat16 with float32 accumulation (``wme.precision``); the first
hidden layer and the output layer stay float32, and parameter names and shapes do not depend on it.
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from wme.precision import dense, hidden_precisions

LOG_STD_MIN = -5.0
LOG_STD_MAX = 2.0


class MLP(nn.Module):
    """x (B, I) -> (B, out_dim): relu hidden layers ``hidden_sizes``, a linear float32 output layer."""

    hidden_sizes: Sequence[int]
    out_dim: int
    precision: str = "float32"

    @nn.compact
    def __call__(self, x):
        precs = hidden_precisions(len(self.hidden_sizes), self.precision)
        for i, (width, prec) in enumerate(zip(self.hidden_sizes, precs)):
            x = nn.relu(dense(width, prec, name=f"hidden_{i}")(x))
        return nn.Dense(self.out_dim, name="out")(x)


class TanhGaussianActor(nn.Module):
    """obs (B, S) -> (mean (B, A), log_std (B, A)) of the pre-tanh Gaussian.

    log_std is squashed into [LOG_STD_MIN, LOG_STD_MAX] with a tanh (as in SpinningUp /
    CleanRL), so the policy's entropy stays bounded.
    """

    hidden_sizes: Sequence[int]
    action_dim: int
    precision: str = "float32"

    @nn.compact
    def __call__(self, obs):
        out = MLP(self.hidden_sizes, 2 * self.action_dim, self.precision, name="mlp")(obs)
        mean, raw = jnp.split(out, 2, axis=-1)
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (jnp.tanh(raw) + 1.0)
        return mean, log_std


class TwinCritic(nn.Module):
    """(obs (B, S), act (B, A)) -> Q (2, B): two independent Q networks (vmapped)."""

    hidden_sizes: Sequence[int]
    num_critics: int = 2
    precision: str = "float32"

    @nn.compact
    def __call__(self, obs, act):
        x = jnp.concatenate([obs, act], axis=-1)
        ensemble = nn.vmap(
            MLP,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=self.num_critics,
        )
        return ensemble(self.hidden_sizes, 1, self.precision, name="q")(x)[..., 0]


def sample_tanh_gaussian(mean, log_std, key, action_scale, action_bias):
    """Reparameterised sample a = scale * tanh(u) + bias, u ~ N(mean, std^2), and log pi(a|s).

    log pi(a|s) = sum_i [ log N(u_i; mean_i, std_i) - log(scale_i (1 - tanh(u_i)^2)) ]
    (change of variables; the tanh Jacobian term uses the stable form
    log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u))).

    Returns (action (B, A), log_prob (B,)).
    """
    std = jnp.exp(log_std)
    eps = jax.random.normal(key, mean.shape, mean.dtype)
    u = mean + std * eps
    log_normal = -0.5 * eps**2 - log_std - 0.5 * jnp.log(2.0 * jnp.pi)
    log_det = 2.0 * (jnp.log(2.0) - u - jax.nn.softplus(-2.0 * u)) + jnp.log(action_scale)
    action = action_scale * jnp.tanh(u) + action_bias
    return action, jnp.sum(log_normal - log_det, axis=-1)
