"""Measures FQE against the behaviour policy's own returns, and its convergence curve (shown in docs/selection.md).

    WME_DATA_DIR=/work/cache/d4rl-200k python benchmarks/ope/fqe_check.py --dataset hopper-medium \
        --steps 200000 --scalers none standard --max-transitions 20000 --out runs/fqe_check

The behaviour policy is the shipped checkpoint the dataset was built from (stochastic, as it logged the
data); the rows are the OPE benchmark's cpu subsample (whole episodes to --max-transitions, seed 0).
Writes OUT/<dataset>.json and OUT/<dataset>.png.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import shlex
import sys


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", default="hopper-medium")
    p.add_argument("--steps", type=int, default=100_000)
    p.add_argument("--scalers", nargs="+", default=["none", "standard"], choices=["none", "standard"])
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    p.add_argument("--max-transitions", type=int, default=20_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--backend", default="jax", choices=["jax", "d3rlpy"])
    p.add_argument("--action-samples", type=int, default=16, help="the jax backend's draws of the behaviour "
                   "policy's action per state (d3rlpy draws fresh ones at every update)")
    p.add_argument("--torch-threads", type=int, default=1)
    p.add_argument("--out", default="runs/fqe_check")
    a = p.parse_args(argv)
    import jax

    from wme.agents.sac import load_policy
    from wme.baselines.fqe import FQEConfig
    from wme.bench.common import cpu_model
    from wme.bench.common import _write_json
    from wme.bench.ope.cells import subsample_episodes
    from wme.bench.ope.fqe_check import behaviour_check, plot_curves
    from wme.data import load
    from wme.data.names import parse_name
    from wme.datasets.behaviour import shipped_policy

    task, kind = parse_name(a.dataset)
    data = subsample_episodes(load(a.dataset), a.max_transitions, a.seed)
    pol = load_policy(str(shipped_policy(task, kind)[0]), deterministic=False)[0]
    configs = {f"{s}, {a.steps} steps, {a.backend}": FQEConfig(n_steps=a.steps, observation_scaler=None if s == "none" else s,
                                                  hidden_sizes=tuple(a.hidden), torch_threads=a.torch_threads,
                                                  backend=a.backend)
               for s in a.scalers}
    res = behaviour_check(data, pol, configs, seed=a.seed, action_samples=a.action_samples)
    res["meta"] = {"command": shlex.join(["python", "benchmarks/ope/fqe_check.py", *(sys.argv[1:] if argv is None
                                                                                    else argv)]),
                   "machine": f"{cpu_model()} ({os.cpu_count()} cores), {platform.platform()}, jax {jax.__version__}",
                   "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
                   "dataset": a.dataset, "rows": data.size}
    os.makedirs(a.out, exist_ok=True)
    _write_json(os.path.join(a.out, f"{a.dataset}.json"), res)
    plot_curves(res, os.path.join(a.out, f"{a.dataset}.png"), title=f"{a.dataset}: FQE of the behaviour policy")
    print(json.dumps({k: v for k, v in res.items() if k != "runs"} | {
        "runs": {n: {k: r[k] for k in ("estimate", "gap", "gap_in_se", "curve", "seconds")}
                 for n, r in res["runs"].items()}}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
