"""Measures each OPE method's error against each target policy's distance from the data (shown in docs/results.md, off-policy evaluation).

Where each OPE method goes wrong: per target policy, its distance from the data (how far its actions on
the dataset's states are from the logged ones) beside each method's absolute error, from a finished
``wme bench ope`` run.

    WME_DATA_DIR=... python benchmarks/ope/ope_error_vs_distance.py --run RUN_DIR \
        [--out benchmarks/ope/results/ope_cpu11_error_vs_distance]

Distance of a policy pi on a dataset: the root-mean-square over the dataset's rows and action dimensions of
pi(s_n) - a_n (deterministic actions, the action box [-1, 1]). Per dataset the table lists every policy's
distance, true value and each method's absolute error (mean over seeds), and the Spearman correlation of
distance and error per method (does a method's error grow as the policy leaves the data?). Writes
``<out>.json`` and ``<out>.md``; reads the run's ``summary.json`` and the shipped target policies.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

import jax
import numpy as np

from wme.agents.sac import load_policy
from wme.bench.common import machine_info
from wme.bench.ope.metrics import spearman
from wme.bench.ope.targets import shipped_targets
from wme.data import load


def policy_distance(policy_dir: str, data) -> float:
    """RMS over rows and action dimensions of pi(s_n) - a_n (deterministic pi)."""
    policy = load_policy(policy_dir, deterministic=True)[0]
    act = np.asarray(policy(data.observations, jax.random.PRNGKey(0)))
    return float(np.sqrt(np.mean((act - data.actions) ** 2)))


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", required=True, help="a finished wme bench ope output directory")
    p.add_argument("--out", default=str(Path(__file__).parent / "results" / "ope_cpu11_error_vs_distance"))
    args = p.parse_args(argv)
    summary = json.loads((Path(args.run) / "summary.json").read_text())
    out = {"command": "python benchmarks/ope/ope_error_vs_distance.py " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:])),
           "run": summary.get("command"), "machine": machine_info(), "datasets": {}}
    lines = ["# OPE error against the target policy's distance from the data", "",
             f"- from: `{summary.get('command')}` ({summary.get('date')})",
             "- distance: RMS of pi(s_n) - a_n over the dataset's rows (deterministic pi; actions in [-1, 1]); "
             "errors: |estimate - true| per policy, mean over seeds", ""]
    for name, d in summary["datasets"].items():
        data = load(name)
        paths = {t["name"]: t["path"] for t in shipped_targets(d["task"])}
        pols = [q["name"] for q in d["policies"]]
        dist = [policy_distance(paths[q], data) for q in pols]
        tru = np.asarray(d["true_returns"], np.float64)
        errs = {m: np.abs(np.asarray(md["estimates"], np.float64) - tru[None]).mean(axis=0).tolist()
                for m, md in d["methods"].items()}
        rho = {m: spearman(dist, e) for m, e in errs.items()}
        out["datasets"][name] = {"policies": pols, "distance": dist, "true_returns": tru.tolist(), "abs_error": errs,
                                 "spearman_distance_error": rho}
        methods = list(errs)
        lines += [f"## {name}", "", "| policy | distance | true | " + " | ".join(f"{m} abs error" for m in methods) + " |",
                  "|---|---|---|" + "---|" * len(methods)]
        for j in np.argsort(dist):
            lines.append(f"| {pols[j]} | {dist[j]:.3f} | {tru[j]:.1f} | "
                         + " | ".join(f"{errs[m][j]:.1f}" for m in methods) + " |")
        lines += ["", "Spearman(distance, abs error): " + ", ".join(
            f"{m} {'n/a' if r is None else f'{r:+.2f}'}" for m, r in rho.items()), ""]
    Path(args.out + ".json").write_text(json.dumps(out, indent=2))
    Path(args.out + ".md").write_text("\n".join(lines))
    print("\n".join(lines))
    return out


if __name__ == "__main__":
    main()
