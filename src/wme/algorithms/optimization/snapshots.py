"""The policy snapshots of a run of Algorithm 3: the actor at every evaluation point of every M-step.

Layout under the run directory::

  snapshots/iter{i}_step{step:08d}/   a policy directory (wme.agents.sac.save_policy: policy.msgpack,
                                      sac_spec.json); its ``info`` holds iteration, step and the
                                      evaluation point's real_return, real_normalized, simulated_return

Each snapshot is published atomically (written under a temporary name, then renamed; a snapshot left by
a run killed before its M-step checkpoint is replaced by the identical one the resumed run writes). A
snapshot is the deterministic actor only (a few hundred kB), the candidates of offline policy selection
(:func:`wme.selection.select_policy`, ``wme train --select ope``) and, through the real evaluations
recorded in ``info``, the hindsight oracle of the selection benchmark.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path
from typing import Optional

from wme.rundir import publish_dir

SNAPSHOTS = "snapshots"
_NAME = re.compile(r"^iter(\d+)_step(\d+)$")
_POINT_KEYS = ("real_return", "real_return_std", "real_normalized", "simulated_return", "simulated_penalized_return")


def snapshot_name(iteration: int, step: int) -> str:
    return f"iter{int(iteration)}_step{int(step):08d}"


def save_snapshot(root, iteration: int, spec, actor_params, point: dict, meta: Optional[dict] = None) -> Path:
    """Publish the actor ``actor_params`` at evaluation ``point`` (a row of the M-step's curve) of M-step
    ``iteration`` as ``root/snapshots/iter{i}_step{step}``; returns its path."""
    from wme.agents.sac import save_policy

    step = int(point["step"])
    info = {**(meta or {}), "iteration": int(iteration), "step": step,
            **{k: point.get(k) for k in _POINT_KEYS}}
    final = Path(root) / SNAPSHOTS / snapshot_name(iteration, step)
    final.parent.mkdir(parents=True, exist_ok=True)
    return publish_dir(final, lambda tmp: save_policy(str(tmp), spec, actor_params, info))


def remove_snapshots(root, from_iteration: int) -> None:
    """Delete the snapshots of M-steps ``from_iteration`` and later (their model stage is redone)."""
    d = Path(root) / SNAPSHOTS
    if not d.is_dir():
        return
    for p in d.iterdir():
        m = _NAME.match(p.name)
        if (m and int(m.group(1)) >= from_iteration) or p.name.startswith(".tmp-"):
            shutil.rmtree(p, ignore_errors=True)


def copy_snapshots(src_root, dst_root, iteration: int) -> int:
    """Copy the snapshots of M-step ``iteration`` of the run in ``src_root`` (a shared iteration 0); returns
    how many were copied."""
    src = Path(src_root) / SNAPSHOTS
    n = 0
    if not src.is_dir():
        return 0
    for p in sorted(src.iterdir()):
        m = _NAME.match(p.name)
        if m and int(m.group(1)) == iteration and (p / "sac_spec.json").is_file():
            dst = Path(dst_root) / SNAPSHOTS / p.name
            dst.parent.mkdir(parents=True, exist_ok=True)
            publish_dir(dst, lambda tmp, p=p: [shutil.copy2(f, tmp / f.name) for f in p.iterdir() if f.is_file()])
            n += 1
    return n


def list_snapshots(run_dir) -> list[dict]:
    """The snapshots of the run in ``run_dir``, in training order (iteration, step): one dict each with
    name, path, iteration, step and the recorded real_return / real_normalized / simulated_return (None
    where the run had no real evaluation). [] when the run has none (a run written before snapshots)."""
    d = Path(run_dir) / SNAPSHOTS
    if not d.is_dir():
        return []
    out = []
    for p in d.iterdir():
        m = _NAME.match(p.name)
        if not m or not (p / "sac_spec.json").is_file():
            continue
        with open(p / "sac_spec.json") as f:
            info = json.load(f).get("info", {})
        out.append({"name": p.name, "path": os.fspath(p), "iteration": int(m.group(1)), "step": int(m.group(2)),
                    **{k: info.get(k) for k in _POINT_KEYS}})
    return sorted(out, key=lambda s: (s["iteration"], s["step"]))


__all__ = ["SNAPSHOTS", "copy_snapshots", "list_snapshots", "remove_snapshots", "save_snapshot", "snapshot_name"]
