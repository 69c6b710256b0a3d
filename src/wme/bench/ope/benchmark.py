"""Running the OPE benchmark end to end (:func:`run_ope_benchmark`): the inputs of every dataset, every
(dataset, seed) cell (locally or on Ray), the per-method DOPE metrics over seeds, and ``summary.json``,
``report.md`` and ``scatter.png`` (package docstring)."""

from __future__ import annotations

import dataclasses
import datetime
import shlex
import sys
import time
from pathlib import Path
from typing import Optional

import numpy as np

from wme import rollout as wrollout
from wme.bench.common import _clean, _write_json, machine_info
from wme.bench.ope.cells import _run_ray, _Runner
from wme.bench.ope.config import OPEConfig
from wme.bench.ope.metrics import _diverged_mean, _mean_std, ope_metrics
from wme.bench.ope.report import format_report, plot_scatter

_METRICS = ("abs_error", "abs_error_normalized", "spearman", "regret_at_1", "diverged_fraction")
"""The per-seed numbers summarised (mean, std over seeds) per dataset and method."""


def _check_arguments(cfg: OPEConfig, backend: str) -> None:
    if backend not in ("local", "ray"):
        raise ValueError(f"backend must be local or ray, got {backend!r}")
    for m in cfg.methods:
        if m not in ("erm", "simplified"):
            raise ValueError(f"OPE methods are erm and simplified (Algorithm 1 is limited to tiny models), got {m!r}")
    f = cfg.divergence_factor
    if f is not None and not (isinstance(f, (int, float)) and np.isfinite(f) and f >= 0):
        raise ValueError(f"divergence_factor must be a finite number >= 0 or None, got {f!r}")


def _dataset_jobs(runner: _Runner, cfg: OPEConfig) -> list[tuple]:
    """(name, task, path, card, target policies, their true returns) per dataset, built when missing."""
    from wme.data.names import parse_name

    jobs = []
    for name in cfg.datasets:
        task, _ = parse_name(name)
        path, card = runner.dataset(name)
        pols = runner.policies(card)
        trues = [runner.true_return(name, task, p) for p in pols]
        jobs.append((name, task, path, card, pols, trues))
    return jobs


def _run_local(runner: _Runner, cfg: OPEConfig, jobs) -> dict:
    """Every (dataset, seed) cell in turn in this process: {(dataset, seed): record}."""
    from wme.data import load

    seed_records = {}
    for name, task, path, card, pols, trues in jobs:
        data = load(path)
        for s in cfg.seeds:
            seed_records[(name, s)] = runner.seed_run(name, task, data, pols, s)
    return seed_records


def _method_summary(cfg: OPEConfig, name: str, method: str, true_vals: list, seed_records: dict) -> dict:
    """One method on one dataset: the DOPE metrics per seed, their mean / std over seeds, the estimates."""
    per_seed = []
    ests = []
    for s in cfg.seeds:
        e = seed_records[(name, s)]["estimates"][method]
        ests.append(e)
        per_seed.append(dict(ope_metrics(e, true_vals), diverged_fraction=_diverged_mean(seed_records[(name, s)], method)))
    return {**{k: _mean_std([p[k] for p in per_seed]) for k in _METRICS}, "estimates": ests, "per_seed": per_seed}


def _dataset_summary(cfg: OPEConfig, job: tuple, seed_records: dict) -> dict:
    name, task, path, card, pols, trues = job
    true_vals = [t["true_return"] for t in trues]
    methods = {m: _method_summary(cfg, name, m, true_vals, seed_records) for m in cfg.method_names()}
    return {
        "task": task, "card": {k: card.get(k) for k in ("size", "episodes", "return_mean", "normalized_score_mean")},
        "policies": [{"name": p["name"], "step": p["step"], "eval_return": p["eval_return"], **t}
                     for p, t in zip(pols, trues)],
        "true_returns": true_vals, "methods": methods,
        "seconds_per_seed": [seed_records[(name, s)]["seconds"] for s in cfg.seeds],
    }


def run_ope_benchmark(cfg: OPEConfig, out_dir: str, *, progress: bool = True, backend: str = "local",
                      ray_address: Optional[str] = None, command: Optional[str] = None) -> dict:
    """Run the grid; write summary.json, report.md and scatter.png in ``out_dir``; return the summary."""
    _check_arguments(cfg, backend)
    out = Path(out_dir)
    runner = _Runner(cfg, out, progress)
    t0 = time.perf_counter()
    summary = {"config": _clean(dataclasses.asdict(cfg)), "datasets": {}, "machine": machine_info(),
               "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
               "command": command or "wme " + " ".join(shlex.quote(a) for a in sys.argv[1:])}
    jobs = _dataset_jobs(runner, cfg)
    if backend == "ray":
        seed_records = _run_ray(cfg, out, jobs, ray_address)
    else:
        seed_records = _run_local(runner, cfg, jobs)
    for job in jobs:
        name = job[0]
        summary["datasets"][name] = _dataset_summary(cfg, job, seed_records)
        for m, md in summary["datasets"][name]["methods"].items():  # here: the warning names our caller
            wrollout.warn_if_diverged(md["diverged_fraction"]["mean"],
                                      f"the {name} {m} model episodes (mean over seeds and policies)",
                                      cfg.divergence_factor, "OPEConfig.divergence_factor / wme bench ope "
                                      "--divergence-factor (larger widens the box; none: only non-finite / |s| > 1e10)")
    summary["wall_time_s"] = time.perf_counter() - t0
    _write_json(out / "summary.json", summary)
    (out / "report.md").write_text(format_report(summary))
    plot_scatter(summary, str(out / "scatter.png"))
    return summary


__all__ = ["run_ope_benchmark"]
