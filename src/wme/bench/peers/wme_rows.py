"""wme's rows of the peers report: the cells of ``wme bench d4rl`` output directories, checked and read.

A ``wme bench d4rl --out DIR`` directory holds ``grid.json`` (preset, overrides) and
``cells/<dataset>/alpha<a>/seed<s>/`` (``config.json``, ``summary.json`` once finished,
``iter<i>/mstep/mstep.json``). Its configuration is the preset with the overrides; every finished cell must
have been run with it (its run identity, :func:`wme.algorithms.optimization.run_directory.run_identity`, equal
but for alpha), else the directory is refused (ValueError): a cell of another configuration is never mixed
into a row. A ``report.json`` of such a grid is read too (:func:`read_wme_report`: final scores and last M-step
means, without curves or timings). Each (directory, alpha) is one method, labelled by the preset and the fields
that differ from it (e.g. ``wme cpu real_ratio=1 alpha=0``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import numpy as np

from wme.bench.common import _read_json


def _identity(config: dict) -> dict:
    from wme.algorithms.optimization.run_directory import run_identity

    return {k: v for k, v in (run_identity({"config": config}).get("config") or {}).items() if k != "alpha"}


def grid_config(grid: dict) -> dict:
    """The JSON configuration (OptimizationConfig.to_dict(), alpha left out) of a grid.json: its preset with
    its overrides."""
    from wme.algorithms.optimization import optimization_preset

    cfg = optimization_preset(grid["preset"]).to_dict()
    cfg.update(json.loads(json.dumps(grid.get("overrides") or {})))
    return _identity(cfg)


def _differences(cfg: dict, base: dict, prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(cfg) | set(base)):
        a, b = cfg.get(k), base.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _differences(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append(f"{prefix}{k}={a:g}" if isinstance(a, float) else f"{prefix}{k}={a}")
    return out


def method_label(grid: dict) -> str:
    """``wme PRESET`` and the fields that differ from the preset (``wme cpu real_ratio=1``)."""
    from wme.algorithms.optimization import optimization_preset

    diff = _differences(grid_config(grid), _identity(optimization_preset(grid["preset"]).to_dict()))
    return " ".join([f"wme {grid['preset']}"] + diff)


def _mstep_rate(cell: Path, num_iterations: int) -> tuple[Optional[float], float]:
    """(M-step iterations per second over the chunks' training time, the M-steps' wall seconds) of a cell."""
    its, secs, wall = 0, 0.0, 0.0
    for i in range(num_iterations):
        p = cell / f"iter{i}" / "mstep" / "mstep.json"
        if not p.is_file():
            continue
        rec = _read_json(p)
        wall += float(rec.get("seconds") or 0.0)
        prev = 0
        for pt in rec["curve"]:
            n = int(pt["step"]) - prev
            prev = int(pt["step"])
            if pt.get("iterations_per_second"):
                its += n
                secs += n / float(pt["iterations_per_second"])
    return (its / secs if secs > 0 else None), wall


def cell_record(cell: Path, summary: dict, config: dict) -> dict:
    """One finished wme cell as the report reads it: final score, last-M-step mean, the curve against the
    updates since the start (M-step j's step k at j * mstep_steps + k), wall seconds (model stages + M-steps,
    iteration 0 included even when it was copied from another alpha's cell) and M-step iterations per second."""
    from wme.bench.d4rl_report import last_mstep_mean

    cfg = config["config"]
    mstep = int(cfg["mstep_steps"])
    curve = []
    for c in summary.get("curves") or []:
        j = int(c["iteration"])
        curve += [{"step": j * mstep + int(s), "real_normalized": v} for s, v in zip(c["steps"], c["real_normalized"])]
    rate, mstep_wall = _mstep_rate(cell, int(cfg["num_iterations"]))
    stages = sum(float(h.get("seconds") or 0.0) for h in summary.get("history") or [])
    return {"normalized_score": summary["normalized_score"], "return_mean": summary["return_mean"],
            "last_evals_mean": last_mstep_mean(summary), "curve": curve, "seconds": stages + mstep_wall,
            "updates_per_second": rate, "updates": int(cfg["num_iterations"]) * mstep,
            "dataset_sha256": config.get("dataset_sha256"), "dataset": summary.get("dataset")}


def read_wme_grid(out_dir) -> dict:
    """The finished cells of one ``wme bench d4rl`` output directory: ``{"dir", "preset", "label", "config",
    "methods": {"<label> alpha=<a>": {(dataset, seed): cell_record}}}``. ValueError when it has no grid.json,
    or a finished cell was run with another configuration than the grid's (named)."""
    out = Path(out_dir)
    if not (out / "grid.json").is_file():
        raise ValueError(f"{out} is not a `wme bench d4rl` output directory (no grid.json)")
    grid = _read_json(out / "grid.json")
    want = grid_config(grid)
    label = method_label(grid)
    methods: dict = {}
    for alpha_dir in sorted((out / "cells").glob("*/alpha*")):
        alpha = float(alpha_dir.name[len("alpha"):])
        for cell in sorted(alpha_dir.glob("seed*")):
            if not (cell / "summary.json").is_file():
                continue
            config = _read_json(cell / "config.json")
            if _identity(config["config"]) != want:
                diff = _differences(_identity(config["config"]), want)
                raise ValueError(f"{cell} was run with another configuration than {out}/grid.json "
                                 f"({', '.join(diff)}): refused, never mixed")
            summary = _read_json(cell / "summary.json")
            key = f"{label} alpha={alpha:g}"
            methods.setdefault(key, {})[(alpha_dir.parent.name, int(cell.name[len("seed"):]))] = \
                cell_record(cell, summary, config)
    return {"dir": str(out), "preset": grid["preset"], "label": label, "config": want, "methods": methods}


def read_wme_report(path) -> dict:
    """The finished cells of a ``wme bench d4rl`` report.json (e.g. a committed result whose cells are elsewhere),
    in :func:`read_wme_grid`'s form. Its configuration is that of the grid.json beside it when there is one, else
    the report's preset (with its "overrides" where it records them): a report records no other settings, so a
    report without either is taken as the plain preset (``assumed_preset`` True, said in the report). Its cells
    carry no curves, timings or dataset hash: their build is checked by the data's score (mean return, episodes)."""
    from wme.bench.d4rl_report import cells_from_report, last_mstep_mean

    path = Path(path)
    rep = _read_json(path)
    if "rows" not in rep or "preset" not in rep or "alphas" not in rep:
        raise ValueError(f"{path} is not a `wme bench d4rl` report.json")
    beside = path.parent / "grid.json"
    grid = (_read_json(beside) if beside.is_file()
            else {"preset": rep["preset"], "overrides": rep.get("overrides") or {}})
    if grid["preset"] != rep["preset"]:
        raise ValueError(f"{path} (preset {rep['preset']}) and the grid.json beside it (preset {grid['preset']}) "
                         "differ")
    label = method_label(grid)
    methods: dict = {}
    for (ds, alpha, seed), c in cells_from_report(rep).items():
        if "normalized_score" not in c:
            continue
        methods.setdefault(f"{label} alpha={alpha:g}", {})[(ds, int(seed))] = {
            "normalized_score": c["normalized_score"], "return_mean": c["return_mean"],
            "last_evals_mean": last_mstep_mean(c), "curve": [], "seconds": None, "updates_per_second": None,
            "dataset_sha256": None, "data_score": rep["rows"][ds].get("data"), "dataset": ds}
    return {"dir": str(path), "preset": grid["preset"], "label": label, "config": grid_config(grid),
            "methods": methods, "assumed_preset": not beside.is_file() and "overrides" not in rep}


def read_wme_source(path) -> dict:
    """:func:`read_wme_grid` of a directory, :func:`read_wme_report` of a report.json file."""
    return read_wme_report(path) if Path(path).is_file() else read_wme_grid(path)


def curve_mean(curves: list) -> dict:
    """{"steps", "mean", "std", "n"} over runs at the update counts all of them have."""
    if not curves:
        return {"steps": [], "mean": [], "std": [], "n": 0}
    common = set.intersection(*[{p["step"] for p in c if p["real_normalized"] is not None} for c in curves])
    steps = sorted(common)
    vals = np.array([[{p["step"]: p["real_normalized"] for p in c}[s] for s in steps] for c in curves], float)
    return {"steps": steps, "mean": vals.mean(0).tolist() if steps else [],
            "std": vals.std(0).tolist() if steps else [], "n": len(curves)}


__all__ = ["cell_record", "curve_mean", "grid_config", "method_label", "read_wme_grid", "read_wme_report",
           "read_wme_source"]
