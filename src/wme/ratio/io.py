"""Saving and loading a fitted :class:`~wme.ratio.base.RatioEstimator` (one msgpack file).

The file holds the method, the input dimension, the class-prior offset, the sample counts,
the RatioConfig, the trained parameters and the fixed feature state (normaliser, centres,
frequencies): everything a warm start (``wme.ratio.fit(..., init=est)``) reuses, so a
loaded estimator warm-starts a fit exactly as the original would (Algorithm 3 resumes
rely on it). The fit history is kept too. A truncated, garbled or foreign file raises
``wme.checked_io.CorruptFileError`` naming it.
"""

from __future__ import annotations

import dataclasses
import os

import flax.serialization
import jax
import jax.numpy as jnp

from wme.checked_io import CorruptFileError, read_bytes
from wme.data.normalizer import Normalizer
from wme.ratio.base import METHODS, RatioConfig, RatioEstimator
from wme.ratio.features import FeatureMap

_FORMAT = "wme.ratio/1"


def _features_state(method: str, features) -> dict:
    if method == "mlp":
        return {"normalizer": {"mean": features.mean, "std": features.std}}
    if method == "ulsif":
        f = features
        return {"normalizer": {"mean": f["normalizer"].mean, "std": f["normalizer"].std},
                "centers": f["centers"], "floor": f["floor"]}
    f: FeatureMap = features
    out = {"normalizer": {"mean": f.normalizer.mean, "std": f.normalizer.std}, "bandwidth": f.bandwidth,
           "kind": f.kind}
    for name in ("centers", "omega", "phase"):
        if getattr(f, name) is not None:
            out[name] = getattr(f, name)
    return out


def _features_from(method: str, st: dict):
    norm = Normalizer(mean=jnp.asarray(st["normalizer"]["mean"]), std=jnp.asarray(st["normalizer"]["std"]))
    if method == "mlp":
        return norm
    if method == "ulsif":
        return {"normalizer": norm, "centers": jnp.asarray(st["centers"]), "floor": jnp.asarray(st["floor"])}
    opt = {k: jnp.asarray(st[k]) for k in ("centers", "omega", "phase") if k in st}
    return FeatureMap(normalizer=norm, bandwidth=jnp.asarray(st["bandwidth"]), kind=str(st["kind"]), **opt)


def _score_fn(method: str, config: RatioConfig):
    if method == "mlp":
        from wme.ratio.mlp import _make_score

        return _make_score(config)
    if method == "ulsif":
        from wme.ratio.ulsif import _score

        return _score
    from wme.ratio.logistic import _score

    return _score


def save_estimator(est: RatioEstimator, path) -> str:
    """Write ``est`` to ``path`` (a .msgpack file, written whole or not at all). Returns the path."""
    state = {
        "format": _FORMAT, "method": est.method, "dim": int(est.dim), "log_offset": float(est.log_offset),
        "n_ref": int(est.n_ref), "n_target": int(est.n_target),
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(est.config).items()},
        "params": jax.device_get(est.params), "features": jax.device_get(_features_state(est.method, est.features)),
        "history": est.history,
    }
    from wme.rundir import write_bytes_atomic

    path = os.fspath(path)
    write_bytes_atomic(path, flax.serialization.msgpack_serialize(state))
    return path


def load_estimator(path) -> RatioEstimator:
    """The estimator saved by :func:`save_estimator` at ``path``."""
    path, blob = read_bytes(path, "density-ratio estimator")
    try:
        st = flax.serialization.msgpack_restore(blob)
        if not isinstance(st, dict) or st.get("format") != _FORMAT:
            raise ValueError("not a wme density-ratio file")
        method = st["method"]
        if method not in METHODS:
            raise ValueError(f"unknown method {method!r}")
        fields = {f.name for f in dataclasses.fields(RatioConfig)}
        config = RatioConfig(**{k: (tuple(v) if isinstance(v, list) else v)
                                for k, v in st["config"].items() if k in fields})
        params = jax.tree_util.tree_map(jnp.asarray, st["params"])
        features = _features_from(method, st["features"])
        return RatioEstimator(method=method, config=config, params=params, features=features,
                              log_offset=float(st["log_offset"]), history=dict(st.get("history") or {}),
                              n_ref=int(st["n_ref"]), n_target=int(st["n_target"]), dim=int(st["dim"]),
                              score_fn=_score_fn(method, config))
    except CorruptFileError:
        raise
    except Exception as e:  # noqa: BLE001 - msgpack raises many types for bad bytes
        raise CorruptFileError(f"{path}: cannot be read as a density-ratio estimator ({type(e).__name__}: {e}); "
                               "the file is truncated, garbled or of another kind") from None


__all__ = ["load_estimator", "save_estimator"]
