"""Measures Algorithm 1 against Algorithm 2 in a pendulum study (shown in docs/experiments.md).

The reading of a pendulum study directory for Algorithm 1 against Algorithm 2: per method the estimate, the
mean absolute error, the seeds that escaped (within 5 of the true return), the paired difference of the absolute
error to Algorithm 2 with a Student-t 95 % interval, the median ||grad L_hat|| and ||grad (L_hat + R)|| of the
returned model under fresh weights and the mean L_hat there (the study's stationarity records), and the goal:
Algorithm 1 (full, from Algorithm 2) no worse than Algorithm 2 by more than 1 on every seed, and both at most a
quarter of ERM's mean absolute error.

    python benchmarks/pendulum/algorithm1_report.py RUN_DIR [--json OUT] [--md OUT]

RUN_DIR is a `wme evaluate pendulum --out` directory, finished or partial (the per-(seed, method) records in
RUN_DIR/partial are read; a method is reported on the seeds every reported method has finished)."""

from __future__ import annotations

import argparse
import glob
import json
import os
import re

import numpy as np
from scipy import stats

LABELS = {"erm": "ERM", "simplified": "Algorithm 2 (simplified)", "full": "Algorithm 1, descent from Algorithm 2 (new)",
          "full_from_erm": "Algorithm 1, descent from ERM (the old Algorithm 1 row)",
          "full_authors": "Algorithm 1, authors' variant", "full_weighted_fit": "Algorithm 1, weighted-fit centre"}
ORDER = list(LABELS)


def t_interval(d: np.ndarray) -> tuple[float, float, float]:
    """(mean, low, high) of the Student-t 95 % interval of the mean of d (n - 1 degrees of freedom)."""
    m = float(d.mean())
    if d.size < 2:
        return m, float("nan"), float("nan")
    h = float(stats.t.ppf(0.975, d.size - 1) * d.std(ddof=1) / np.sqrt(d.size))
    return m, m - h, m + h


def read(run_dir: str, methods=None) -> dict:
    with open(os.path.join(run_dir, "partial", "true_return.json")) as f:
        true = float(json.load(f)["mean"])
    recs: dict[str, dict[int, dict]] = {}
    for path in glob.glob(os.path.join(run_dir, "partial", "seed*_*.json")):
        m = re.match(r"seed(\d+)_(.+)\.json$", os.path.basename(path))
        if m and (methods is None or m.group(2) in methods):
            with open(path) as f:
                recs.setdefault(m.group(2), {})[int(m.group(1))] = json.load(f)
    names = [m for m in ORDER if m in recs]
    seeds = sorted(set.intersection(*(set(recs[m]) for m in names))) if names else []
    err = {m: np.abs(np.array([recs[m][s]["estimate"] for s in seeds]) - true) for m in names}
    out = {"run_dir": run_dir, "true_return": true, "seeds": seeds, "methods": {}}
    for m in names:
        est = np.array([recs[m][s]["estimate"] for s in seeds])
        st = [recs[m][s].get("stationarity") or {} for s in seeds]
        g = lambda k: [float(x.get(k, np.nan)) for x in st]  # noqa: E731
        row = {"label": LABELS[m], "estimates": est.tolist(), "abs_errors": err[m].tolist(),
               "estimate_mean": float(est.mean()), "estimate_std": float(est.std(ddof=1)) if est.size > 1 else 0.0,
               "abs_error_mean": float(err[m].mean()), "escaped": int(np.sum(err[m] <= 5.0)),
               "grad_norm_median": float(np.median(g("grad_norm_unregularised"))),
               "grad_norm_regularised_median": float(np.median(g("grad_norm"))),
               "weighted_loss_mean": float(np.mean(g("weighted_loss"))),
               "seconds_mean": float(np.mean([recs[m][s]["seconds"] for s in seeds]))}
        if m == "full":
            row["descent_steps_accepted"] = [sum(1 for h in recs[m][s]["history"] if h.get("accepted")) for s in seeds]
            row["descent_stops"] = [recs[m][s]["history"][-1].get("descent_stop") for s in seeds]
        if "simplified" in err:
            mean, lo, hi = t_interval(err[m] - err["simplified"])
            row["abs_error_minus_alg2"] = {"mean": mean, "t95": [lo, hi], "per_seed": (err[m] - err["simplified"]).tolist()}
        out["methods"][m] = row
    if {"erm", "simplified", "full"} <= set(err):
        d = err["full"] - err["simplified"]
        quarter = err["erm"].mean() / 4
        out["goal"] = {"max_excess_over_alg2": float(d.max()), "no_seed_worse_by_more_than_1": bool(np.all(d <= 1.0)),
                       "quarter_of_erm": float(quarter),
                       "alg2_within_quarter": bool(err["simplified"].mean() <= quarter),
                       "alg1_within_quarter": bool(err["full"].mean() <= quarter)}
        out["goal"]["met"] = bool(out["goal"]["no_seed_worse_by_more_than_1"] and out["goal"]["alg2_within_quarter"]
                                  and out["goal"]["alg1_within_quarter"])
    return out


def markdown(out: dict) -> str:
    lines = [f"True return {out['true_return']:.2f}; seeds {out['seeds']}.", "",
             "| method | estimate (mean +- std) | mean abs. error | escaped | abs. error - Alg 2 (Student-t 95 %) | "
             "median ‖grad L_hat‖ (‖grad (L_hat + R)‖) | mean L_hat |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    n = len(out["seeds"])
    for r in out["methods"].values():
        d = r.get("abs_error_minus_alg2")
        ci = f"{d['mean']:+.1f} [{d['t95'][0]:+.1f}, {d['t95'][1]:+.1f}]" if d else "-"
        lines.append(f"| {r['label']} | {r['estimate_mean']:.2f} +- {r['estimate_std']:.2f} | {r['abs_error_mean']:.1f} | "
                     f"{r['escaped']}/{n} | {ci} | {r['grad_norm_median']:.2f} ({r['grad_norm_regularised_median']:.2f}) | "
                     f"{r['weighted_loss_mean']:.3f} |")
    g = out.get("goal")
    if g:
        lines += ["", f"Goal: Algorithm 1 (from Algorithm 2) at most 1 worse than Algorithm 2 on every seed: "
                      f"{'met' if g['no_seed_worse_by_more_than_1'] else 'missed'} (largest excess {g['max_excess_over_alg2']:+.2f}); "
                      f"a quarter of ERM's error is {g['quarter_of_erm']:.1f}: Algorithm 2 "
                      f"{'within' if g['alg2_within_quarter'] else 'above'}, Algorithm 1 "
                      f"{'within' if g['alg1_within_quarter'] else 'above'}; overall {'met' if g['met'] else 'missed'}."]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir")
    ap.add_argument("--methods", nargs="+", default=None)
    ap.add_argument("--json", default=None)
    ap.add_argument("--md", default=None)
    a = ap.parse_args()
    out = read(a.run_dir, a.methods)
    text = markdown(out)
    print(text)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=2)
    if a.md:
        with open(a.md, "w") as f:
            f.write(text)


if __name__ == "__main__":
    main()
