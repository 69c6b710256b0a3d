"""Measures the regret of policy-selection rules over a run's snapshots (shown in docs/selection.md).

Per `wme train` run (wme.bench.selection), the real score of the snapshot chosen by the last snapshot,
wme's weighted-model OPE (alpha 0.2), ERM and FQE against the best snapshot in hindsight.

    WME_DATA_DIR=/work/cache/d4rl-200k python benchmarks/ope/selection.py --runs RUN [RUN ...] \
        --rules wme erm fqe --preset cpu --out /work/runs/iss35/selection

Writes OUT/selection.json (every run's choices, estimates, Spearman, compute), OUT/selection.md (regret mean
± std over runs per dataset, paired differences with Student-t intervals) and OUT/selection.png (every run's
regret per rule). Re-running resumes (the model and
every estimate are cached under OUT/<run>/).
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import shlex
import sys


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", nargs="+", required=True, help="wme train run directories (with snapshots/)")
    p.add_argument("--rules", nargs="+", default=["wme", "erm", "fqe"], choices=["wme", "erm", "fqe"])
    p.add_argument("--preset", default="cpu", choices=["smoke", "cpu"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--every", type=int, default=1, help="candidates: every N-th snapshot of a run, the last one "
                   "included (the same set for every rule and the oracle)")
    p.add_argument("--out", default="runs/selection")
    p.add_argument("--progress", action=argparse.BooleanOptionalAction, default=False)
    a = p.parse_args(argv)
    import jax

    from wme.bench.common import cpu_model
    from wme.bench.selection import report_markdown, run_benchmark

    meta = {"command": shlex.join(["python", "benchmarks/ope/selection.py", *(sys.argv[1:] if argv is None else argv)]),
            "machine": f"{cpu_model()} ({os.cpu_count()} cores), {platform.platform()}, jax {jax.__version__}",
            "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")}
    res = run_benchmark(a.runs, a.rules, a.preset, a.out, seed=a.seed, progress=a.progress, meta=meta, every=a.every)
    sys.stdout.write(report_markdown(res["summary"], res["runs"], meta))
    return 0


if __name__ == "__main__":
    sys.exit(main())
