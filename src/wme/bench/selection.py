"""The selection benchmark: how good is the policy each rule picks among a ``wme train`` run's snapshots?

Per run (a run directory with ``snapshots/``, :mod:`wme.algorithms.optimization.snapshots`), the candidates
are its K snapshots and each rule chooses one:

- ``last``: the last snapshot (what ``wme train`` returned before ``--select``);
- ``wme``: the highest weighted-model estimate (Algorithm 2, alpha 0.2; :func:`wme.selection.select_policy`);
- ``erm``: the highest ERM-model estimate (alpha 0);
- ``fqe``: the highest FQE estimate (d3rlpy; optional extra);
- ``oracle``: the highest real score in hindsight, from the real evaluations the run recorded at every
  evaluation point (``real_normalized``, ``eval_episodes`` episodes each).

regret(rule) = oracle's recorded score - the chosen snapshot's recorded score (normalised score points, >= 0;
both from the same recorded evaluations, so the oracle's max over noisy evaluations is optimistic: the
regret of a perfect estimator is not 0 but the winner's curse of those evaluations). Per dataset: mean and
std over runs, the paired differences between rules with Student-t intervals
(:func:`wme.bench.stats.paired_difference`), and per run the Spearman rank correlation of each estimate with
the recorded real scores over the snapshots (:func:`wme.bench.ope.metrics.spearman`). The cost of one
selection (model fit plus K estimates) is recorded per method. With runs of several datasets, the same summary
over all of them together (:func:`pooled`) is a last row of each table.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from wme.algorithms.optimization.snapshots import list_snapshots
from wme.bench.ope.metrics import spearman
from wme.bench.stats import paired_difference

RULES = {"wme": ("simplified", 0.2), "erm": ("erm", 0.0), "fqe": ("fqe", 0.0)}
"""The estimator rules: name -> (select_policy method, alpha)."""
PAIRS = (("wme", "last"), ("wme", "fqe"), ("wme", "erm"), ("erm", "last"), ("fqe", "last"))
"""Paired regret differences reported (a - b: negative = a chooses better)."""


def _fit_seconds(sel, model_dir) -> float:
    """The ERM fit's duration behind ``sel``: measured now, or as recorded when the shared model was fitted."""
    if sel.model_fit_seconds or model_dir is None or not (Path(model_dir) / "fit_seconds.json").is_file():
        return sel.model_fit_seconds
    return float(json.loads((Path(model_dir) / "fit_seconds.json").read_text())["seconds"])


def run_selection(run_dir, rules: Sequence[str], preset: str, out, seed: int = 0, progress: bool = False,
                  dataset=None, every: int = 1, model_dir=None) -> dict:
    """Every rule's choice on one run: {run, dataset, alpha, seed, snapshots: [...], oracle, rules: {rule: {chosen,
    score, regret, spearman, estimates, seconds, model_fit_seconds}}}; the selections cached in ``out``.
    ``every``: the candidates are every ``every``-th snapshot, the last one included (2: the snapshots at
    2, 4, ... evaluation intervals), for every rule and the oracle alike. ``model_dir``: the ERM model's cache
    (default ``out/model``; :func:`run_benchmark` shares one per dataset and seed between the runs)."""
    from wme.selection import select_policy

    run_dir = Path(run_dir)
    summary = json.loads((run_dir / "summary.json").read_text())
    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise ValueError(f"every must be a positive integer, got {every!r}")
    snaps = list_snapshots(run_dir)
    if not snaps:
        raise ValueError(f"{run_dir} has no snapshots/ (trained before wme kept them)")
    snaps = [s for j, s in enumerate(snaps) if (len(snaps) - 1 - j) % every == 0]
    real = [s["real_normalized"] for s in snaps]
    if any(r is None for r in real):
        raise ValueError(f"{run_dir}: some snapshots have no recorded real evaluation (task without one)")
    names = [s["name"] for s in snaps]
    best = int(np.argmax(real))
    rec = {"run": str(run_dir), "dataset": summary["dataset"], "alpha": summary["alpha"], "seed": summary["seed"],
           "every": every,
           "snapshots": [{"name": s["name"], "real_normalized": s["real_normalized"]} for s in snaps],
           "oracle": {"chosen": names[best], "score": real[best]},
           "rules": {"last": {"chosen": names[-1], "score": real[-1], "regret": real[best] - real[-1]}}}
    for rule in rules:
        if rule == "last":
            continue
        method, alpha = RULES[rule]
        t0 = time.perf_counter()
        sel = select_policy(dataset or summary["dataset"], [s["path"] for s in snaps], method, alpha=alpha,
                            preset=preset, seed=seed, out=Path(out), task=summary["task"], progress=progress,
                            model_dir=model_dir)
        by_src = {Path(r["source"]).name: r for r in sel.ranking}
        est = [by_src[n]["estimate"] for n in names]
        j = names.index(Path(sel.ranking[0]["source"]).name)
        rec["rules"][rule] = {"chosen": names[j], "score": real[j], "regret": real[best] - real[j],
                              "spearman": spearman(est, real), "estimates": est,
                              "standard_errors": [by_src[n]["standard_error"] for n in names],
                              "model_fit_seconds": _fit_seconds(sel, model_dir),
                              "estimate_seconds": float(sum(by_src[n]["seconds"] for n in names)),
                              "call_seconds": time.perf_counter() - t0}
    return rec


def _row(rs: list[dict], rules: Sequence[str]) -> dict:
    """The summary of the runs ``rs``: regret mean / std / n per rule, paired differences, mean Spearman, cost."""
    row = {"runs": len(rs), "regret": {}, "paired": {}, "spearman": {}, "cost_seconds": {}}
    for rule in ["last", *[q for q in rules if q != "last"]]:
        reg = [r["rules"][rule]["regret"] for r in rs if rule in r["rules"]]
        row["regret"][rule] = {"mean": float(np.mean(reg)) if reg else None,
                               "std": float(np.std(reg, ddof=1)) if len(reg) > 1 else None, "n": len(reg),
                               "per_run": reg}
        sp = [r["rules"][rule].get("spearman") for r in rs if rule in r["rules"]]
        sp = [s for s in sp if s is not None]
        if rule != "last":
            row["spearman"][rule] = {"mean": float(np.mean(sp)) if sp else None, "per_run": sp}
            cost = [r["rules"][rule]["model_fit_seconds"] + r["rules"][rule]["estimate_seconds"] for r in rs
                    if rule in r["rules"]]
            row["cost_seconds"][rule] = float(np.mean(cost)) if cost else None
    for a, b in PAIRS:
        if a in row["regret"] and b in row["regret"]:
            ra = [r["rules"][a]["regret"] if a in r["rules"] else None for r in rs]
            rb = [r["rules"][b]["regret"] if b in r["rules"] else None for r in rs]
            row["paired"][f"{a}-{b}"] = paired_difference(ra, rb)
    return row


def summarize(records: list[dict], rules: Sequence[str]) -> dict:
    """Per dataset: regret mean / std / n per rule, paired differences (:data:`PAIRS`), mean Spearman."""
    return {ds: _row([r for r in records if r["dataset"] == ds], rules)
            for ds in sorted({r["dataset"] for r in records})}


def pooled(records: list[dict], rules: Sequence[str]) -> Optional[dict]:
    """The same summary over the runs of every dataset together (None with fewer than two datasets): each run
    one paired observation, so the paired differences' n is the number of runs of all datasets. A coarser
    question than the per-dataset rows (the datasets' regrets differ in scale), with more runs to decide it."""
    if len({r["dataset"] for r in records}) < 2:
        return None
    return _row(records, rules)


def _f(x, spec=".1f") -> str:
    return "—" if x is None else format(x, spec)


POOLED = "all datasets (pooled)"
"""The label of the :func:`pooled` rows in selection.md."""


def report_markdown(summary: dict, records: list[dict], meta: dict, pooled_row: Optional[dict] = None) -> str:
    """selection.md: the regret table, the paired differences, Spearman and the cost; with ``pooled_row``
    (:func:`pooled`) a last row of each table over the runs of every dataset."""
    rows = {**summary, **({POOLED: pooled_row} if pooled_row else {})}
    rules = sorted({k for row in summary.values() for k in row["regret"]}, key=lambda k: ["last", "wme", "erm",
                                                                                          "fqe"].index(k))
    lines = ["# Offline policy selection among a run's snapshots", "",
             f"Command: `{meta.get('command', '')}`; machine: {meta.get('machine', '')}; date: {meta.get('date', '')}.",
             "Regret = best snapshot's recorded real normalised score (oracle) - the chosen snapshot's; "
             "mean ± std over runs (seeds).", "",
             "| dataset | runs | K | " + " | ".join(f"regret {r}" for r in rules) + " |",
             "|---|---:|---:|" + "---:|" * len(rules)]
    for ds, row in rows.items():
        ks = sorted({len(r["snapshots"]) for r in records if ds == POOLED or r["dataset"] == ds})
        k = "/".join(str(x) for x in ks)
        cells = [f"{_f(row['regret'][r]['mean'])} ± {_f(row['regret'][r]['std'])}" for r in rules]
        lines.append(f"| {ds} | {row['runs']} | {k} | " + " | ".join(cells) + " |")
    lines += ["", "Paired differences of regret (a - b; negative: a chooses better), 95 % Student-t interval:", "",
              "| dataset | pair | mean | 95 % CI | n |", "|---|---|---:|---|---:|"]
    for ds, row in rows.items():
        for pair, d in row["paired"].items():
            ci = "—" if d["ci"] is None else f"[{d['ci'][0]:+.1f}, {d['ci'][1]:+.1f}]"
            lines.append(f"| {ds} | {pair} | {_f(d['mean'], '+.1f')} | {ci} | {d['n']} |")
    lines += ["", "Spearman of each estimate with the recorded real scores over the snapshots (mean over runs) "
              "and the compute of one selection (model fit + K estimates, seconds, mean over runs):", "",
              "| dataset | " + " | ".join(f"Spearman {r}" for r in rules if r != "last") + " | "
              + " | ".join(f"seconds {r}" for r in rules if r != "last") + " |",
              "|---|" + "---:|" * (2 * (len(rules) - 1))]
    for ds, row in rows.items():
        sp = [_f(row["spearman"][r]["mean"], ".2f") for r in rules if r != "last"]
        cs = [_f(row["cost_seconds"][r], ".0f") for r in rules if r != "last"]
        lines.append(f"| {ds} | " + " | ".join(sp + cs) + " |")
    lines += ["", "The oracle and every chosen score come from the same recorded evaluations (a few episodes per "
              "snapshot), so the oracle is optimistic: even a perfect estimator has a positive regret.", ""]
    return "\n".join(lines)


def run_benchmark(run_dirs: Sequence, rules: Sequence[str] = ("wme", "erm", "fqe"), preset: str = "cpu",
                  out="runs/selection", seed: int = 0, progress: bool = False, meta: Optional[dict] = None,
                  every: int = 1) -> dict:
    """Every run of ``run_dirs`` (each selection cached in ``out/<grand-parent>__<parent>__<run name>/``, e.g.
    ``hopper-medium__alpha0__seed1`` for a ``wme bench d4rl`` cell), summarised; writes
    ``out/selection.json``, ``out/selection.md`` and ``out/selection.png`` (per-run regrets,
    :mod:`wme.bench.selection_plot`). Resumable."""
    from wme.bench.common import _write_json

    bad = [r for r in rules if r not in ("last", *RULES)]
    if bad:
        raise ValueError(f"unknown rules {bad}; choose from last, {', '.join(RULES)}")
    out = Path(out)
    records = []
    for rd in run_dirs:
        rd = Path(rd)
        name = "__".join(p for p in (rd.parent.parent.name, rd.parent.name, rd.name) if p)  # dataset/alpha/seed
        ds = json.loads((rd / "summary.json").read_text())["dataset"]
        records.append(run_selection(rd, rules, preset, out / name, seed=seed, progress=progress, every=every,
                                     model_dir=out / "models" / f"{ds}_seed{seed}"))
    summary, pool = summarize(records, rules), pooled(records, rules)
    meta = dict(meta or {})
    res = {"meta": meta, "preset": preset, "seed": seed, "every": every, "summary": summary, "pooled": pool,
           "runs": records}
    _write_json(out / "selection.json", res)
    (out / "selection.md").write_text(report_markdown(summary, records, meta, pool))
    from wme.bench.selection_plot import plot_regrets

    plot_regrets(summary, str(out / "selection.png"))
    return res


__all__ = ["PAIRS", "POOLED", "RULES", "pooled", "report_markdown", "run_benchmark", "run_selection",
           "summarize"]
