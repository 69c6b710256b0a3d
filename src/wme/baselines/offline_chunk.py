"""The training loop shared by wme's JAX offline RL baselines (TD3+BC, IQL): ``steps`` updates in one compiled
``lax.scan``, each on a minibatch of rows drawn uniformly with replacement from the dataset (as d3rlpy's
replay buffer draws them), and the training state's checkpoint as bytes.

The dataset lives on the device as a dict of arrays with N rows: ``obs`` (N, S) (already scaled),
``actions`` (N, A), ``rewards`` (N,), ``next_obs`` (N, S), ``terminals`` (N,) (1.0: no bootstrap). An update
is a pure function ``update(state, batch, key) -> (state, metrics)`` of one minibatch (the same dict with B
rows); the chunk returns the metrics' means over its updates.
"""

from __future__ import annotations

import functools
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np


def device_rows(data, mean: np.ndarray, std: np.ndarray, reward_scale: float = 1.0) -> dict:
    """A wme Dataset's rows as the device dict above: states scaled by (s - mean) / std, rewards times
    ``reward_scale``."""
    obs = (np.asarray(data.observations, np.float32) - mean) / std
    nxt = (np.asarray(data.next_observations, np.float32) - mean) / std
    return {"obs": jnp.asarray(obs, jnp.float32), "actions": jnp.asarray(data.actions, jnp.float32),
            "rewards": jnp.asarray(np.asarray(data.rewards, np.float32) * np.float32(reward_scale)),
            "next_obs": jnp.asarray(nxt, jnp.float32), "terminals": jnp.asarray(data.terminals, jnp.float32)}


@functools.lru_cache(maxsize=16)
def chunk_fn(update: Callable, batch_size: int, steps: int) -> Callable:
    """Jitted ``(state, rows, key) -> (state, mean metrics)``: ``steps`` updates, minibatch b's row indices
    ~ U{0..N-1}^batch_size and its update key both from ``key`` (split once per use). ``update`` must be
    hashable (a module-level function or a functools.partial of one with hashable arguments)."""

    def run(state, rows, key):
        k_rows, k_upd = jax.random.split(key)
        idx = jax.random.randint(k_rows, (steps, batch_size), 0, rows["obs"].shape[0])
        keys = jax.random.split(k_upd, steps)

        def body(st, xs):
            i, k = xs
            return update(st, {name: v[i] for name, v in rows.items()}, k)

        state, metrics = jax.lax.scan(body, state, (idx, keys))
        return state, jax.tree_util.tree_map(jnp.mean, metrics)

    return jax.jit(run)


def chunk_key(seed: int, first_update: int):
    """The key of the chunk that starts after ``first_update`` updates of run ``seed``: a function of both only,
    so a resumed run draws the same minibatches as an uninterrupted one."""
    return jax.random.fold_in(jax.random.PRNGKey(int(seed)), int(first_update))


def state_bytes(state) -> bytes:
    """The training state (a pytree of arrays, optax states included) as bytes (flax's msgpack)."""
    from flax import serialization

    return serialization.to_bytes(jax.device_get(state))


def state_from_bytes(template, blob: bytes):
    """The state of :func:`state_bytes`, into the structure of ``template`` (a freshly initialised state)."""
    from flax import serialization

    return serialization.from_bytes(template, blob)


__all__ = ["chunk_fn", "chunk_key", "device_rows", "state_bytes", "state_from_bytes"]
