"""The networks of wme's JAX baselines (FQE, TD3+BC, IQL), built as d3rlpy builds them.

An MLP is a list of layers ``{"w": (fan_in, fan_out), "b": (fan_out,)}``; hidden layers are ReLU, the output
linear. Initialisation is torch's ``nn.Linear`` default: weights and biases uniform in +-1/sqrt(fan_in)
(d3rlpy leaves it at that), so a JAX network starts from the same distribution as d3rlpy's, and a d3rlpy
network's weights can be loaded into one (:func:`from_torch_linear`: torch stores W as (fan_out, fan_in)).
States are standardised as d3rlpy's ``StandardObservationScaler``: (s - mean) / (std + 1e-3), with the
population std of the data's states.
"""

from __future__ import annotations

from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

SCALER_EPS = 1e-3
"""Added to the states' std by the ``standard`` scaler: (s - mean) / (std + eps), d3rlpy's
StandardObservationScaler."""


def torch_linear_init(key, fan_in: int, fan_out: int) -> dict:
    """One torch ``nn.Linear`` layer's default parameters: W (fan_in, fan_out), b (fan_out,), uniform in
    +-1/sqrt(fan_in)."""
    kw, kb = jax.random.split(key)
    lim = 1.0 / np.sqrt(fan_in)
    return {"w": jax.random.uniform(kw, (fan_in, fan_out), jnp.float32, -lim, lim),
            "b": jax.random.uniform(kb, (fan_out,), jnp.float32, -lim, lim)}


def init_mlp(key, sizes: Sequence[int]) -> list:
    """An MLP of widths ``sizes`` = (in, hidden..., out): len(sizes) - 1 layers of :func:`torch_linear_init`."""
    keys = jax.random.split(key, len(sizes) - 1)
    return [torch_linear_init(k, int(a), int(b)) for k, a, b in zip(keys, sizes[:-1], sizes[1:])]


def mlp(params: list, x):
    """The MLP at ``x`` (..., in) -> (..., out): ReLU after every layer but the last."""
    for layer in params[:-1]:
        x = jax.nn.relu(x @ layer["w"] + layer["b"])
    return x @ params[-1]["w"] + params[-1]["b"]


def init_critics(key, obs_dim: int, act_dim: int, hidden_sizes: Sequence[int], n: int) -> list:
    """``n`` Q networks Q(s, a) = MLP(concat(s, a)) -> 1, stacked: every leaf has a leading (n,)."""
    return jax.vmap(lambda k: init_mlp(k, [obs_dim + act_dim, *hidden_sizes, 1]))(jax.random.split(key, n))


def critic_values(params: list, obs, act):
    """(n, ...) values of the ``n`` stacked critics at obs (..., S), act (..., A)."""
    x = jnp.concatenate([obs, act], axis=-1)
    return jax.vmap(lambda p: mlp(p, x)[..., 0])(params)


def standard_scaler(obs: np.ndarray, kind: Optional[str] = "standard") -> tuple[np.ndarray, np.ndarray]:
    """(mean, std + eps) of the states (N, S) for ``kind`` "standard"; (0, 1) for "none" or None."""
    obs = np.asarray(obs, np.float32)
    if kind == "standard":
        return obs.mean(0), obs.std(0) + np.float32(SCALER_EPS)
    if kind in (None, "none"):
        return np.zeros(obs.shape[1], np.float32), np.ones(obs.shape[1], np.float32)
    raise ValueError(f"unknown observation scaler {kind!r}; choose from standard, none")


def from_torch_linear(weight, bias) -> dict:
    """A layer from a torch ``nn.Linear``'s weight (fan_out, fan_in) and bias (fan_out,) (numpy or torch)."""
    w = np.asarray(weight.detach().cpu().numpy() if hasattr(weight, "detach") else weight, np.float32)
    b = np.asarray(bias.detach().cpu().numpy() if hasattr(bias, "detach") else bias, np.float32)
    return {"w": jnp.asarray(w.T), "b": jnp.asarray(b)}


__all__ = ["SCALER_EPS", "critic_values", "from_torch_linear", "init_critics", "init_mlp", "mlp",
           "standard_scaler", "torch_linear_init"]
