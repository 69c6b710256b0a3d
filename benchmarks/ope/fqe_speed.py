"""Measures FQE's gradient steps per second, wme's JAX backend against d3rlpy's, in one job (shown in docs/choices.md).

    WME_DATA_DIR=/work/cache/d4rl-200k python benchmarks/ope/fqe_speed.py --dataset hopper-medium \
        --steps 3000 --policies 1 8 --out benchmarks/ope/results/fqe_speed_hopper-medium.json

Both backends fit FQE with the same settings (``FQEConfig()`` but ``--steps``) on the OPE benchmark's cpu
subsample of the dataset (whole episodes to 20,000 rows, seed 0), for the shipped behaviour policy of the
dataset (deterministic); the JAX backend also for K copies of it at once (one compiled program). Rates are
steps per second per policy after a warm-up fit of the same shape (compilation excluded), torch on one thread.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import shlex
import sys
import time


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", default="hopper-medium")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--policies", type=int, nargs="+", default=[1, 8], help="K for the JAX backend")
    p.add_argument("--out", default="runs/fqe_speed.json")
    a = p.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import jax

    from wme.agents.sac import load_policy
    from wme.baselines.fqe import FQEConfig, fqe_evaluate
    from wme.baselines.fqe_jax import fqe_evaluate_batch
    from wme.bench.common import _write_json, cpu_model
    from wme.bench.ope.cells import subsample_episodes
    from wme.data import load
    from wme.data.names import parse_name
    from wme.datasets.behaviour import shipped_policy

    task, kind = parse_name(a.dataset)
    data = subsample_episodes(load(a.dataset), 20_000, 0)
    pol = load_policy(str(shipped_policy(task, kind)[0]), deterministic=True)[0]
    cfg = FQEConfig(n_steps=a.steps, torch_threads=1)
    res = {"jax": {}, "d3rlpy": None}
    for k in a.policies:
        fqe_evaluate_batch(data, [pol] * k, config=cfg)  # warm-up: compiles the program of this K
        t = time.perf_counter()
        fqe_evaluate_batch(data, [pol] * k, config=cfg, seed=1)
        dt = time.perf_counter() - t
        res["jax"][str(k)] = {"seconds": dt, "steps_per_second_per_policy": a.steps * k / dt}
    d3 = FQEConfig(n_steps=a.steps, torch_threads=1, backend="d3rlpy")
    fqe_evaluate(data, pol, config=FQEConfig(n_steps=200, torch_threads=1, backend="d3rlpy"))  # warm-up
    t = time.perf_counter()
    fqe_evaluate(data, pol, config=d3, seed=1)
    dt = time.perf_counter() - t
    res["d3rlpy"] = {"seconds": dt, "steps_per_second_per_policy": a.steps / dt}
    res["jax_over_d3rlpy"] = {k: v["steps_per_second_per_policy"] / res["d3rlpy"]["steps_per_second_per_policy"]
                              for k, v in res["jax"].items()}
    res["meta"] = {"command": shlex.join(["python", "benchmarks/ope/fqe_speed.py", *(sys.argv[1:] if argv is None
                                                                                    else argv)]),
                   "machine": f"{cpu_model()} ({os.cpu_count()} cores), {platform.platform()}, jax {jax.__version__}",
                   "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
                   "dataset": a.dataset, "rows": data.size, "loadavg_1min": os.getloadavg()[0]}
    _write_json(a.out, res)
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
