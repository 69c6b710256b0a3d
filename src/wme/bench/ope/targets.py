"""The OPE benchmark's shipped target-policy set (DOPE-sized: 11 policies per task, Fu et al., ICLR 2021).

The targets are checkpoints of the shipped behaviour runs (``wme data behaviour TASK``, the runs whose
random / medium / expert checkpoints :mod:`wme.datasets.behaviour` ships). They are chosen by
:func:`spread_over_values` so that their discounted returns spread over the whole range the run reached,
not over its ranks (checkpoints of one run crowd near the plateau): every checkpoint is first screened by
a few real episodes (:func:`screen_checkpoints`), then ``k`` evenly spaced levels between the lowest and
the highest screened value each take the nearest checkpoint not yet taken.

On disk (in the package, next to the behaviour policies)::

    datasets/policies/<task>/targets/targets.json     the set: entries, screening values, sha256s, command
    datasets/policies/<task>/targets/<step_name>/     policy.msgpack + sac_spec.json (wme.agents.sac)

``benchmarks/ope/ope_policy_set.py`` writes them from the behaviour runs; :func:`shipped_targets` reads them
(checking every file's sha256).
"""

from __future__ import annotations

import datetime
import json
import shutil
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from wme.datasets.behaviour import shipped_root
from wme.rundir import sha256_file

TARGETS_DIR = "targets"
TARGETS_FILE = "targets.json"
POLICY_FILES = ("policy.msgpack", "sac_spec.json")


def spread_over_values(values: Sequence[float], k: int) -> list[int]:
    """Indices of ``k`` distinct candidates whose values spread over [min, max] of ``values``.

    Level i = min + i (max - min) / (k - 1), i = 0..k-1, takes the candidate nearest to it among those
    not yet taken (ties: the lower index). Returned in increasing order of value (ties: index).
    """
    v = np.asarray(values, np.float64)
    if v.ndim != 1 or not np.all(np.isfinite(v)):
        raise ValueError(f"values must be a 1-D array of finite numbers, got shape {v.shape}")
    if not 2 <= k <= v.size:
        raise ValueError(f"need 2 <= k <= {v.size} (the number of candidates), got k={k}")
    levels = np.linspace(v.min(), v.max(), k)
    free = np.ones(v.size, bool)
    chosen = []
    for level in levels:
        dist = np.where(free, np.abs(v - level), np.inf)
        i = int(np.argmin(dist))
        free[i] = False
        chosen.append(i)
    return sorted(chosen, key=lambda i: (v[i], i))


def run_label(run_dir) -> str:
    """``seed<S>-<steps>`` of a behaviour run (its config.json): the prefix of its targets' names."""
    on = json.loads((Path(run_dir) / "config.json").read_text())["online"]
    return f"seed{on['seed']}-{on['total_steps']}"


def screen_checkpoints(run_dirs, task: str, *, episodes: int = 5, gamma: float = 0.99, seed: int = 777,
                       horizon: int = 1000, cache: Optional[Path] = None, progress: bool = True) -> list[dict]:
    """Every checkpoint of the behaviour runs ``run_dirs`` (one or several) with its discounted return over
    ``episodes`` real episodes (deterministic actions), named ``<run_label>_<checkpoint>``. With ``cache``
    (a JSON file) finished checkpoints are kept and skipped."""
    from tqdm.auto import tqdm

    from wme.agents.sac import load_policy
    from wme.eval import GYM_IDS, evaluate_policy_returns
    from wme.jsonio import write_json_atomic

    runs = [Path(run_dirs)] if isinstance(run_dirs, (str, Path)) else [Path(r) for r in run_dirs]
    done = json.loads(cache.read_text()) if cache is not None and cache.exists() else {}
    from wme.checked_io import read_checkpoint_index

    todo = [(r, c) for r in runs for c in read_checkpoint_index(r)]
    out = []
    for run_dir, c in tqdm(todo, desc=f"screening {task} checkpoints", disable=not progress):
        name = f"{run_label(run_dir)}_{c['name']}"
        if name not in done:
            policy = load_policy(str(run_dir / "checkpoints" / c["name"]), deterministic=True)[0]
            ev = evaluate_policy_returns(GYM_IDS[task], policy, episodes=episodes, seed=seed, gamma=gamma,
                                         max_episode_steps=horizon)
            done[name] = {"name": name, "run": run_dir.name, "checkpoint": c["name"], "step": int(c["step"]),
                          "screen_value": ev["discounted_mean"], "screen_values": list(ev["discounted_returns"]),
                          "screen_return": ev["mean"]}
            if cache is not None:
                write_json_atomic(cache, done)
        out.append(done[name])
    return out


def export_target_set(runs_root, task: str, screened: list[dict], k: int = 11, dest_root=None, *,
                      screen_settings: Optional[dict] = None, command: Optional[str] = None) -> Path:
    """Copy the ``k`` spread checkpoints of ``screened`` (their runs under ``runs_root``) to
    ``<dest_root>/<task>/targets`` and write its ``targets.json``; returns that directory (replaced if
    present)."""
    idx = spread_over_values([s["screen_value"] for s in screened], k)
    dest = Path(dest_root or shipped_root()) / task / TARGETS_DIR
    if dest.exists():
        shutil.rmtree(dest)
    dest.mkdir(parents=True)
    entries = []
    for i in idx:
        s = screened[i]
        shutil.copytree(Path(runs_root) / s["run"] / "checkpoints" / s["checkpoint"], dest / s["name"])
        files = {f: sha256_file(dest / s["name"] / f) for f in POLICY_FILES}
        entries.append({k_: s[k_] for k_ in ("name", "run", "checkpoint", "step", "screen_value", "screen_return")}
                       | {"files": files})
    doc = {"task": task, "k": k, "source_runs": sorted({s["run"] for s in screened}), "command": command,
           "rule": "k evenly spaced levels over [min, max] of the screened discounted returns; each takes the "
                   "nearest checkpoint not yet taken (wme.bench.ope.targets.spread_over_values)",
           "screen": screen_settings or {}, "candidates": len(screened),
           "written": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="minutes"),
           "targets": entries}
    (dest / TARGETS_FILE).write_text(json.dumps(doc, indent=1))
    return dest


def shipped_targets(task: str) -> list[dict]:
    """The shipped target set of ``task``: its entries (``name``, ``step``, ``screen_value``, ...) each with
    ``path`` (the policy directory) and ``eval_return`` (the screening return); every file's sha256 is
    checked against ``targets.json``."""
    from wme.checked_io import checked_file_name, read_json_file

    root = shipped_root() / task / TARGETS_DIR
    path = root / TARGETS_FILE
    if not path.is_file():
        raise FileNotFoundError(f"no shipped OPE target set for {task!r} at {root} "
                                f"(write one with benchmarks/ope/ope_policy_set.py)")
    doc = read_json_file(path, "an OPE target-policy set")
    out = []
    for e in doc["targets"]:
        checked_file_name(e.get("name"), path)
        for f, want in e["files"].items():
            checked_file_name(f, path)
            fp = root / e["name"] / f
            if not fp.is_file():
                raise FileNotFoundError(f"{fp}: this file of the shipped {task} target set is missing")
            if sha256_file(fp) != want:
                raise ValueError(f"{fp}: sha256 does not match {path} (corrupt or replaced)")
        out.append(dict(e, path=str(root / e["name"]), eval_return=e["screen_return"]))
    return out


__all__ = ["export_target_set", "run_label", "screen_checkpoints", "shipped_targets", "spread_over_values"]
