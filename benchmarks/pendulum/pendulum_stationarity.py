"""Measures how close each pendulum method's models are to a stationary point of L_hat (shown in docs/experiments.md, Algorithm 1 as a descent method).

The stationarity reading of a pendulum study directory: per method the estimate, the absolute error, the seeds
that escaped (within 5 of the true return), the paired difference of the absolute error to Algorithm 2 with a
bootstrap 95 % interval, and the stationarity figures of the returned models (||grad (L_hat + R)|| and L_hat under
fresh weights, from the study's records).

    python benchmarks/pendulum/pendulum_stationarity.py RUN_DIR [--json OUT]

RUN_DIR is a `wme evaluate pendulum --out` directory (finished or partial: the per-(seed, method) records in
RUN_DIR/partial are read)."""

from __future__ import annotations

import argparse
import glob
import json
import os
import re

import numpy as np


def _bootstrap_mean_ci(x: np.ndarray, reps: int = 10_000, seed: int = 0) -> tuple[float, float]:
    rng = np.random.default_rng(seed)
    means = rng.choice(x, size=(reps, x.size), replace=True).mean(axis=1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def read(run_dir: str) -> dict:
    with open(os.path.join(run_dir, "partial", "true_return.json")) as f:
        tr = json.load(f)
    true = float(tr.get("true_return", tr.get("mean")))
    recs: dict[str, dict[int, dict]] = {}
    for path in glob.glob(os.path.join(run_dir, "partial", "seed*_*.json")):
        m = re.match(r"seed(\d+)_(.+)\.json$", os.path.basename(path))
        with open(path) as f:
            recs.setdefault(m.group(2), {})[int(m.group(1))] = json.load(f)
    seeds = sorted(set.intersection(*(set(v) for v in recs.values()))) if recs else []
    out = {"run_dir": run_dir, "true_return": true, "seeds": seeds, "methods": {}}
    for name, by_seed in sorted(recs.items()):
        est = np.array([by_seed[s]["estimate"] for s in seeds])
        err = np.abs(est - true)
        st = [by_seed[s].get("stationarity", {}) for s in seeds]
        row = {"estimates": est.tolist(), "estimate_mean": float(est.mean()), "estimate_std": float(est.std(ddof=1)),
               "abs_error_mean": float(err.mean()), "escaped": int(np.sum(err <= 5.0)),
               "grad_norm_mean": float(np.mean([s.get("grad_norm", np.nan) for s in st])),
               "grad_norm_median": float(np.median([s.get("grad_norm", np.nan) for s in st])),
               "weighted_loss_mean": float(np.mean([s.get("weighted_loss", np.nan) for s in st]))}
        out["methods"][name] = row
    if "simplified" in recs:
        ref = np.abs(np.array([recs["simplified"][s]["estimate"] for s in seeds]) - true)
        for name in out["methods"]:
            d = np.abs(np.array([recs[name][s]["estimate"] for s in seeds]) - true) - ref
            lo, hi = _bootstrap_mean_ci(d)
            out["methods"][name]["abs_error_minus_alg2"] = {"mean": float(d.mean()), "ci95": [lo, hi]}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    out = read(a.run_dir)
    print(f"{a.run_dir}: true {out['true_return']:.2f}, seeds {out['seeds']}")
    print("| method | estimate (mean +- std) | mean abs. error | escaped | abs. error - Alg 2 (95% CI) | "
          "median grad norm | mean L_hat |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for name, r in out["methods"].items():
        d = r.get("abs_error_minus_alg2", {})
        ci = f"{d['mean']:+.1f} [{d['ci95'][0]:+.1f}, {d['ci95'][1]:+.1f}]" if d else "-"
        print(f"| {name} | {r['estimate_mean']:.2f} +- {r['estimate_std']:.2f} | {r['abs_error_mean']:.1f} | "
              f"{r['escaped']}/{len(out['seeds'])} | {ci} | {r['grad_norm_median']:.2f} | {r['weighted_loss_mean']:.3f} |")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
