"""The candidate policies of offline policy selection, from what a user has on disk or in hand.

A candidate is a named JAX-traceable policy ``(obs (..., S), key) -> action (..., A)``. :func:`resolve_candidates`
accepts, in any mix:

- a wme policy directory (``sac_spec.json`` + ``policy.msgpack``: a ``wme train`` snapshot or ``policy/``, a
  behaviour run's checkpoint): loaded deterministic;
- a ``wme train`` run directory: each of its ``snapshots/`` (:mod:`wme.algorithms.optimization.snapshots`);
- a directory of policy directories (a behaviour run's ``checkpoints/``): each of them;
- a d3rlpy saved model (a ``.d3`` file of ``algo.save``): its ``predict`` (greedy action), called from JAX
  through ``jax.pure_callback`` (needs the optional extra ``wme[fqe]``);
- a Python callable, or a ``{name: callable}`` dict.

Every candidate is called once on a few dataset states before any fit: one whose observation size
(from its spec) or action shape does not match the data is refused with its name.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from wme.algorithms.optimization.snapshots import SNAPSHOTS, list_snapshots


@dataclasses.dataclass
class Candidate:
    """One policy to rank: ``name`` (unique within a selection), ``policy`` ``(obs, key) -> action``,
    ``source`` (its path, or "callable") and ``info`` (what its directory records, e.g. a snapshot's step
    and real evaluation)."""

    name: str
    policy: Callable
    source: str
    info: dict = dataclasses.field(default_factory=dict)


def _is_policy_dir(p: Path) -> bool:
    return (p / "sac_spec.json").is_file() and (p / "policy.msgpack").is_file()


def _from_policy_dir(path: Path, name: str, data) -> Candidate:
    from wme.agents.sac import load_policy

    pol, spec, _, info = load_policy(os.fspath(path), deterministic=True)
    if spec.obs_dim != data.obs_dim or spec.action_dim != data.act_dim:
        raise ValueError(f"candidate {name!r} ({path}) takes {spec.obs_dim} observations and gives {spec.action_dim} "
                         f"actions, but the dataset has {data.obs_dim} and {data.act_dim}")
    return Candidate(name, pol, os.fspath(path), dict(info))


def d3rlpy_policy(path, obs_dim: Optional[int] = None, act_dim: Optional[int] = None) -> tuple[Callable, int, int]:
    """(policy, obs size, action size) of the d3rlpy model saved at ``path`` (``algo.save``): the greedy
    ``algo.predict`` as a JAX-traceable ``(obs, key) -> action`` (a host callback; the key is unused)."""
    from wme.baselines.fqe import _import_d3rlpy

    d3rlpy, _ = _import_d3rlpy()
    algo = d3rlpy.load_learnable(os.fspath(path), device="cpu:0")
    s = int(np.prod(algo.impl.observation_shape))
    a = int(algo.impl.action_size)

    def host(obs):
        obs = np.asarray(obs, np.float32)
        act = algo.predict(obs.reshape(-1, s))
        return np.asarray(act, np.float32).reshape(obs.shape[:-1] + (a,))

    def policy(obs, key=None):
        out = jax.ShapeDtypeStruct(tuple(obs.shape[:-1]) + (a,), jnp.float32)
        return jax.pure_callback(host, out, obs, vmap_method="broadcast_all")

    return policy, s, a


def _from_d3rlpy(path: Path, name: str, data) -> Candidate:
    pol, s, a = d3rlpy_policy(path)
    if s != data.obs_dim or a != data.act_dim:
        raise ValueError(f"candidate {name!r} ({path}, a d3rlpy model) takes {s} observations and gives {a} actions, "
                         f"but the dataset has {data.obs_dim} and {data.act_dim}")
    return Candidate(name, pol, os.fspath(path), {"kind": "d3rlpy"})


def _check_callable(c: Candidate, data) -> Candidate:
    """Call ``c.policy`` once on four dataset states: the action shape must be (4, A)."""
    obs = jnp.asarray(np.asarray(data.observations[:4], np.float32))
    try:
        act = np.asarray(c.policy(obs, jax.random.PRNGKey(0)))
    except Exception as e:  # noqa: BLE001 - the candidate's own error, named
        raise ValueError(f"candidate {c.name!r} fails on the dataset's observations of size {data.obs_dim}: "
                         f"{type(e).__name__}: {e}") from None
    if act.shape != (obs.shape[0], data.act_dim):
        raise ValueError(f"candidate {c.name!r} gives actions of shape {act.shape[1:]} for the dataset's "
                         f"observations, but the dataset's actions have shape ({data.act_dim},)")
    return c


def _expand_path(p: Path) -> list[tuple[str, Path]]:
    """(name, path) of the policies a path holds: itself, a run's snapshots, or a directory's policy dirs."""
    if p.is_file():
        return [(p.stem, p)]
    if not p.is_dir():
        raise FileNotFoundError(f"no candidate policy at {p} (not a file or directory)")
    if _is_policy_dir(p):
        return [(p.name, p)]
    if (p / SNAPSHOTS).is_dir():
        snaps = list_snapshots(p)
        return [(f"{p.name}/{s['name']}", Path(s["path"])) for s in snaps]
    subs = sorted(q for q in p.iterdir() if q.is_dir() and _is_policy_dir(q))
    if subs:
        return [(f"{p.name}/{q.name}", q) for q in subs]
    raise ValueError(f"{p} holds no policy: not a policy directory (sac_spec.json, policy.msgpack), not a wme train run "
                     f"with {SNAPSHOTS}/, and no policy directories inside")


def resolve_candidates(candidates, data) -> list[Candidate]:
    """The named, shape-checked :class:`Candidate` list of ``candidates`` (a path, callable, dict or a list of
    them; module docstring) for ``data``. ValueError for no candidates, duplicate names or a shape mismatch."""
    if isinstance(candidates, (str, os.PathLike, dict)) or callable(candidates):
        candidates = [candidates]
    out: list[Candidate] = []
    for j, c in enumerate(candidates):
        if isinstance(c, Candidate):
            out.append(_check_callable(c, data))
        elif isinstance(c, dict):
            out += [_check_callable(Candidate(str(k), v, "callable"), data) for k, v in c.items()]
        elif callable(c):
            name = getattr(c, "__name__", None) or f"callable{j}"
            out.append(_check_callable(Candidate(f"{name}" if name != "<lambda>" else f"callable{j}", c, "callable"),
                                       data))
        elif isinstance(c, (str, os.PathLike)):
            for name, p in _expand_path(Path(c)):
                cand = _from_d3rlpy(p, name, data) if p.is_file() else _from_policy_dir(p, name, data)
                out.append(_check_callable(cand, data))
        else:
            raise ValueError(f"a candidate must be a path, a callable or a dict of callables, got {type(c).__name__}")
    if not out:
        raise ValueError("no candidate policies (a run directory without snapshots holds none)")
    names = [c.name for c in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"candidate names must be unique; repeated: {dup}")
    return out


__all__ = ["Candidate", "d3rlpy_policy", "resolve_candidates"]
