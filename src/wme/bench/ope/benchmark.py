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
from wme.bench.ope.config import OPE_METHODS, OPEConfig
from wme.bench.ope.metrics import _diverged_mean, _mean_std, ope_metrics
from wme.bench.ope.report import format_report, plot_scatter
from wme.bench.stats import paired_difference

_METRICS = ("abs_error", "abs_error_normalized", "median_abs_error", "spearman", "regret_at_1", "diverged_fraction")
"""The per-seed numbers summarised (mean, std over seeds) per dataset and method."""


def _check_arguments(cfg: OPEConfig, backend: str) -> None:
    if backend not in ("local", "ray"):
        raise ValueError(f"backend must be local or ray, got {backend!r}")
    for m in cfg.methods:
        if m not in OPE_METHODS:
            raise ValueError(f"OPE methods are {', '.join(OPE_METHODS)} (Algorithm 1 is limited to tiny models), "
                             f"got {m!r}")
    if "fqe" in cfg.methods and cfg.fqe.backend == "d3rlpy":  # before any work: the optional extra must be there
        from wme.baselines.fqe import _import_d3rlpy

        try:
            _import_d3rlpy()
        except ImportError as e:
            raise ImportError(f"{e}; or leave fqe out of --methods") from None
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
        trues = runner.true_returns(name, task, pols)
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


def _se_over_range(trues: list[dict]):
    """max over the target policies of (standard error of the true return) / (range of the true returns)."""
    vals = [t["true_return"] for t in trues]
    ses = [t.get("true_return_se") for t in trues]
    rng = max(vals) - min(vals)
    return None if rng <= 0 or any(s is None for s in ses) else float(max(ses) / rng)


def _versus(methods: dict, m: str) -> dict:
    """Method ``m`` against FQE on one dataset: paired per-seed differences (m - FQE) of the absolute error
    and of Spearman with 95 % t-intervals, and whether m's means are lower / higher."""
    out = {k: paired_difference([p[k] for p in methods[m]["per_seed"]], [p[k] for p in methods["fqe"]["per_seed"]])
           for k in ("abs_error", "spearman")}
    out["lower_abs_error"] = methods[m]["abs_error"]["mean"] < methods["fqe"]["abs_error"]["mean"]
    ws, fs = methods[m]["spearman"]["mean"], methods["fqe"]["spearman"]["mean"]
    out["higher_spearman"] = None if ws is None or fs is None else ws > fs
    out["goal_met"] = bool(out["lower_abs_error"] and out["higher_spearman"])
    return out


def versus_fqe(dataset_summary: dict) -> Optional[dict]:
    """The OPE benchmark's goal on one dataset: does the best weighted method (lowest mean absolute error among
    ``simplified_alpha*``, chosen on these same seeds, which favours it) have a lower absolute error and a
    higher Spearman than FQE? ``per_alpha`` holds every weighted method against FQE. None without FQE or
    a weighted method."""
    methods = dataset_summary["methods"]
    weighted = [m for m in methods if m.startswith("simplified_alpha")]
    if "fqe" not in methods or not weighted:
        return None
    best = min(weighted, key=lambda m: methods[m]["abs_error"]["mean"])
    per = {m: _versus(methods, m) for m in weighted}
    return {"best_weighted": best, **per[best], "per_alpha": per}


def _method_summary(cfg: OPEConfig, name: str, method: str, true_vals: list, seed_records: dict) -> dict:
    """One method on one dataset: the DOPE metrics per seed, their mean / std over seeds, the estimates."""
    per_seed = []
    ests = []
    for s in cfg.seeds:
        e = seed_records[(name, s)]["estimates"][method]
        ests.append(e)
        per_seed.append(dict(ope_metrics(e, true_vals), diverged_fraction=_diverged_mean(seed_records[(name, s)], method)))
    secs = []
    for s in cfg.seeds:  # Algorithm 2's time includes the ERM fit it starts from
        rec = seed_records[(name, s)]
        own = rec.get("method_seconds", {}).get(method)
        fit = rec.get("erm_fit_seconds", 0.0) if method.startswith("simplified") else 0.0
        secs.append(None if own is None else float(np.sum(own)) + float(fit or 0.0))
    seconds = _mean_std(secs)
    if method == "fqe":
        changes = [d.get("last_tenth_change") for s in cfg.seeds for d in seed_records[(name, s)]["diagnostics"]["fqe"]]
        changes = [c for c in changes if c is not None]
        outside = [d.get("outside_value_bounds") for s in cfg.seeds for d in seed_records[(name, s)]["diagnostics"]["fqe"]]
        extra = {"last_tenth_change": {"mean": float(np.mean(changes)) if changes else None,
                                       "max": float(np.max(changes)) if changes else None},
                 "outside_value_bounds": {"count": int(sum(bool(o) for o in outside if o is not None)),
                                          "of": int(sum(o is not None for o in outside))}}
    else:
        extra = {}
    return {**{k: _mean_std([p[k] for p in per_seed]) for k in _METRICS}, "seconds": seconds, "estimates": ests,
            "per_seed": per_seed, **extra}


def _dataset_summary(cfg: OPEConfig, job: tuple, seed_records: dict) -> dict:
    name, task, path, card, pols, trues = job
    true_vals = [t["true_return"] for t in trues]
    methods = {m: _method_summary(cfg, name, m, true_vals, seed_records) for m in cfg.method_names()}
    return {
        "task": task, "card": {k: card.get(k) for k in ("size", "episodes", "return_mean", "normalized_score_mean")},
        "policies": [{"name": p["name"], "step": p["step"], "eval_return": p["eval_return"], "source": p.get("source"),
                      **{k: v for k, v in t.items() if k not in ("discounted_returns", "undiscounted_returns")}}
                     for p, t in zip(pols, trues)],
        "true_returns": true_vals, "methods": methods,
        "seconds_per_seed": [seed_records[(name, s)]["seconds"] for s in cfg.seeds],
        "true_se_over_range_max": _se_over_range(trues),
    }


def aggregate_iqm(summary: dict) -> dict:
    """Per method: the interquartile mean over every (dataset, seed) of the absolute error over the range of
    the true returns and of Spearman, with stratified bootstrap intervals (runs resampled within each
    dataset; :func:`wme.bench.stats.iqm_stratified_bootstrap`)."""
    from wme.bench.stats import iqm_stratified_bootstrap

    methods = list(dict.fromkeys(m for d in summary["datasets"].values() for m in d["methods"]))
    out = {}
    for m in methods:
        per = {name: d["methods"][m]["per_seed"] for name, d in summary["datasets"].items() if m in d["methods"]}
        out[m] = {k: iqm_stratified_bootstrap({n: [p.get(k) for p in ps] for n, ps in per.items()})
                  for k in ("abs_error_normalized", "spearman")}
    return out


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
        summary["datasets"][name]["versus_fqe"] = versus_fqe(summary["datasets"][name])
    wins = [d["versus_fqe"]["goal_met"] for d in summary["datasets"].values() if d.get("versus_fqe")]
    if wins:
        summary["goal_vs_fqe"] = {"datasets_won": int(sum(wins)), "datasets": len(wins), "met": sum(wins) >= 2}
    summary["aggregate"] = aggregate_iqm(summary)
    summary["wall_time_s"] = time.perf_counter() - t0
    _write_json(out / "summary.json", summary)
    (out / "report.md").write_text(format_report(summary))
    plot_scatter(summary, str(out / "scatter.png"))
    return summary


__all__ = ["aggregate_iqm", "run_ope_benchmark", "versus_fqe"]
