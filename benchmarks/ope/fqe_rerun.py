"""Measures whether wme's OPE still beats FQE with FQE at its strongest: the OPE table's FQE rows re-run beside its model-based rows (shown in docs/results.md).

The OPE table (``wme bench ope``, its summary.json) keeps its model-based rows (ERM, Algorithm 2); its FQE rows
are re-run with FQE's current defaults (standardised states, 100,000 steps; ``wme bench ope --methods fqe``
into another directory, one summary.json per dataset or one for all). Per dataset this script checks that
both summaries hold the same target policies with true values that agree within their standard errors
(3 x the larger SE, or 2 % of the values' range), then sets the re-run FQE beside the table's rows: per-seed
absolute error and Spearman, and the paired differences (Algorithm 2 minus FQE, seed by seed: the same seed
index, the same data subsample) with Student-t 95 % intervals.

    python benchmarks/ope/fqe_rerun.py --table benchmarks/ope/results/ope_cpu11_summary.json \\
        --fqe /work/runs/ope-fqe-hopper-medium/summary.json --out benchmarks/ope/results/ope_fqe_rerun
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import shlex
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
METRICS = ("abs_error", "median_abs_error", "spearman", "regret_at_1")


def _per_seed(method: dict, key: str) -> list:
    return [None if s.get(key) is None else float(s[key]) for s in method["per_seed"]]


def _check_same_policies(ds: str, old: dict, new: dict) -> float:
    """Largest |true value difference| between the two summaries; ValueError when the policies or values differ."""
    a = {p["name"]: p for p in old["policies"]}
    b = {p["name"]: p for p in new["policies"]}
    if set(a) != set(b):
        raise ValueError(f"{ds}: the two summaries hold other target policies ({sorted(set(a) ^ set(b))})")
    span = max(p["true_return"] for p in a.values()) - min(p["true_return"] for p in a.values())
    worst = 0.0
    for name in a:
        d = abs(a[name]["true_return"] - b[name]["true_return"])
        tol = max(3 * max(a[name].get("true_return_se", 0.0), b[name].get("true_return_se", 0.0)), 0.02 * span)
        if d > tol:
            raise ValueError(f"{ds}: the true value of {name} differs by {d:.2f} (> {tol:.2f}) between the summaries")
        worst = max(worst, d)
    return worst


def compare(table: dict, reruns: list[dict]) -> dict:
    """Per dataset of the re-runs: the table's rows, the re-run FQE row, the paired differences."""
    from wme.bench.stats import paired_difference

    out = {}
    for new_sum in reruns:
        for ds, new in new_sum["datasets"].items():
            if ds not in table["datasets"]:
                raise ValueError(f"{ds} is not in the OPE table")
            old = table["datasets"][ds]
            worst = _check_same_policies(ds, old, new)
            rows = {m: {k: _per_seed(v, k) for k in METRICS} for m, v in old["methods"].items()}
            rows["fqe (re-run)"] = {k: _per_seed(new["methods"]["fqe"], k) for k in METRICS}
            paired = {}
            for m in [m for m in old["methods"] if m.startswith("simplified")]:
                paired[f"{m} - fqe (re-run)"] = {k: paired_difference(rows[m][k], rows["fqe (re-run)"][k])
                                                 for k in ("abs_error", "spearman")}
            out[ds] = {"rows": rows, "paired": paired, "true_value_max_difference": worst,
                       "fqe_config": new_sum["config"]["fqe"]}
    return out


def _stat(v) -> str:
    v = [x for x in v if x is not None]
    if not v:
        return "-"
    return f"{np.mean(v):,.2f} ± {np.std(v, ddof=1):,.2f}" if len(v) > 1 else f"{v[0]:,.2f}"


def markdown(res: dict, meta: dict) -> str:
    lines = ["# The OPE table's FQE rows re-run with FQE at its strongest", "",
             f"Command: `{meta['command']}`; date {meta['date']}. Rows: mean ± std (ddof 1) over seeds (Spearman and errors "
             "over the target policies, per seed); the table's FQE is d3rlpy's defaults (raw states, 30,000 "
             "steps), the re-run's is FQE's settings below.", ""]
    for ds, r in res.items():
        cfg = r["fqe_config"]
        lines += [f"## {ds}", "", f"Re-run FQE: {cfg.get('backend', 'd3rlpy')} backend, {cfg['n_steps']:,} steps, "
                  f"observation scaler {cfg['observation_scaler']}; true values agree within "
                  f"{r['true_value_max_difference']:.2f}.", "",
                  "| method | " + " | ".join(METRICS) + " |", "|---|" + "---|" * len(METRICS)]
        for m, v in r["rows"].items():
            lines.append(f"| {m} | " + " | ".join(_stat(v[k]) for k in METRICS) + " |")
        lines.append("")
        for name, d in r["paired"].items():
            for k, p in d.items():
                ci = "-" if p["ci"] is None else f"[{p['ci'][0]:+,.2f}, {p['ci'][1]:+,.2f}]"
                lines.append(f"- {name}, {k}: {p['mean']:+,.2f} {ci} (n = {p['n']})")
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--table", default=os.path.join(HERE, "results", "ope_cpu11_summary.json"))
    p.add_argument("--fqe", nargs="+", required=True, help="summary.json files of `wme bench ope --methods fqe`")
    p.add_argument("--out", default=None, help="prefix of OUT.json and OUT.md (default: print only)")
    a = p.parse_args(argv)
    with open(a.table) as f:
        table = json.load(f)
    reruns = []
    for path in a.fqe:
        with open(path) as f:
            reruns.append(json.load(f))
    res = compare(table, reruns)
    meta = {"command": shlex.join(["python", "benchmarks/ope/fqe_rerun.py", *(sys.argv[1:] if argv is None else argv)]),
            "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")}
    md = markdown(res, meta)
    sys.stdout.write(md)
    if a.out:
        with open(a.out + ".json", "w") as f:
            json.dump({"meta": meta, "datasets": res}, f, indent=1)
        with open(a.out + ".md", "w") as f:
            f.write(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
