"""Saving and loading model-like objects as ``<dir>/<name>.json`` (config, sizes) plus
``<dir>/<name>.msgpack`` (the array state): one place for the dynamics ensemble and c_hat."""

from __future__ import annotations

import dataclasses
import json
import os

import flax.serialization
import jax
import jax.numpy as jnp


def write_model_files(path: str, config_file: str, meta: dict, state_file: str, state) -> None:
    """``meta`` (with a dataclass under "config") as JSON and ``state`` (a pytree) as msgpack."""
    os.makedirs(path, exist_ok=True)
    meta = dict(meta)
    if dataclasses.is_dataclass(meta.get("config")):
        meta["config"] = dataclasses.asdict(meta["config"])
    with open(os.path.join(path, config_file), "w") as f:
        json.dump(meta, f, indent=2)
    with open(os.path.join(path, state_file), "wb") as f:
        f.write(flax.serialization.to_bytes(jax.device_get(state)))


def read_model_meta(path: str, config_file: str, what: str, config_cls) -> tuple[dict, object]:
    """(meta dict, config instance) written by :func:`write_model_files`; FileNotFoundError if absent."""
    cfg_path = os.path.join(path, config_file)
    if not os.path.isfile(cfg_path):
        raise FileNotFoundError(f"no saved {what} at {path!r} (expected {cfg_path})")
    from wme.checked_io import CorruptFileError, read_json_file

    meta = read_json_file(cfg_path, f"the config of a saved {what}")
    try:
        cfg = dict(meta["config"])
        cfg["hidden_sizes"] = tuple(cfg["hidden_sizes"])
        return meta, config_cls(**cfg)
    except (KeyError, TypeError, ValueError) as e:
        raise CorruptFileError(f"{cfg_path}: not the config of a saved {what} ({type(e).__name__}: {e})") from None


def read_model_state(path: str, state_file: str, template_state) -> dict:
    """The msgpack state restored onto ``template_state``'s structure, leaves as jnp arrays."""
    from wme.checked_io import restore_msgpack

    state = restore_msgpack(os.path.join(path, state_file), template_state, f"the state of the model in {path}")
    return jax.tree_util.tree_map(jnp.asarray, state)
