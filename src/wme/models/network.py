"""One member of the probabilistic dynamics model: a Gaussian MLP with soft-bounded log-variance, and
the arrays it maps: the input x = [s, a] and the target y = (r, s' - s) (shared by c_hat's input)."""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax.numpy as jnp
import numpy as np

from wme.precision import dense, hidden_precisions

ACTIVATIONS = {
    "tanh": nn.tanh,
    "relu": nn.relu,
    "silu": nn.silu,
    "swish": nn.silu,
    "elu": nn.elu,
    "gelu": nn.gelu,
}


def get_activation(name: str):
    try:
        return ACTIVATIONS[name]
    except KeyError:
        raise ValueError(f"unknown activation {name!r}; choose one of {sorted(ACTIVATIONS)}") from None


class GaussianMLP(nn.Module):
    """x (B, I) -> (mean (B, D), logvar (B, D), max_logvar (D,), min_logvar (D,)).

    logvar = max - softplus(max - raw); logvar = min + softplus(logvar - min)  (PETS/MBPO soft bounds,
    with learned max/min vectors). With ``state_independent_logvar`` the raw log-variance is a
    learned vector (the authors' pendulum model) broadcast over the batch. ``precision`` "bf16":
    hidden-to-hidden products in bfloat16 with float32 accumulation (``wme.precision``).
    """

    out_dim: int
    hidden_sizes: Sequence[int]
    activation: str = "silu"
    state_independent_logvar: bool = False
    max_logvar_init: float = 0.5
    min_logvar_init: float = -10.0
    precision: str = "float32"

    @nn.compact
    def __call__(self, x):
        act = get_activation(self.activation)
        h = x
        for i, (width, prec) in enumerate(zip(self.hidden_sizes, hidden_precisions(len(self.hidden_sizes), self.precision))):
            h = act(dense(width, prec, name=f"hidden_{i}")(h))
        if self.state_independent_logvar:
            mean = nn.Dense(self.out_dim, name="mean")(h)
            raw = self.param("logvar", nn.initializers.zeros, (self.out_dim,))
            raw = jnp.broadcast_to(raw, mean.shape)
        else:
            out = nn.Dense(2 * self.out_dim, name="mean_logvar")(h)
            mean, raw = jnp.split(out, 2, axis=-1)
        max_lv = self.param(
            "max_logvar", nn.initializers.constant(self.max_logvar_init), (self.out_dim,)
        )
        min_lv = self.param(
            "min_logvar", nn.initializers.constant(self.min_logvar_init), (self.out_dim,)
        )
        logvar = max_lv - nn.softplus(max_lv - raw)
        logvar = min_lv + nn.softplus(logvar - min_lv)
        return mean, logvar, max_lv, min_lv


def _xp(*arrays):
    """numpy when every array is a numpy array (host-side data preparation stays on the host), else jnp."""
    return np if all(isinstance(a, np.ndarray) for a in arrays) else jnp


def model_inputs(obs, actions):
    """The model input x = [s, a]: obs (..., S), actions (..., A) -> (..., S + A), concatenated on the
    last axis (numpy in -> numpy out; jax arrays or tracers -> jax)."""
    return _xp(obs, actions).concatenate([obs, actions], axis=-1)


def make_targets(model_or_config, obs, next_obs, rewards=None):
    """Targets (B, D): (r, s' - s) when the reward is learned, else s' - s (numpy in -> numpy out).

    model_or_config: an EnsembleModel or EnsembleConfig (only ``learn_reward`` is read).
    """
    config = getattr(model_or_config, "config", model_or_config)
    delta = next_obs - obs
    if config.learn_reward:
        if rewards is None:
            raise ValueError("this model learns the reward: pass rewards to log_prob / fit")
        xp = _xp(delta, rewards)
        return xp.concatenate([xp.reshape(rewards, (-1, 1)), delta], axis=-1)
    return delta
