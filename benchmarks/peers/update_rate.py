"""Measures the peers' training updates per second, the cost of a `wme bench peers` grid (shown in docs/peers.md).

Updates per second of the ``wme bench peers`` peers on a wme dataset, per backend (d3rlpy's implementation
on one torch thread; wme's JAX one, the jitted scan), in one job: the cost of a 240,000-update cell and of
the 5-seed x 3-dataset grid in core-hours.

    WME_DATA_DIR=/work/cache/d4rl-200k python benchmarks/peers/update_rate.py --dataset hopper-medium \
        --algos td3bc iql --backends d3rlpy jax --updates 1000 --out benchmarks/peers/results/update_rate.json

Per backend and peer: the cell's own trainer (:func:`wme.bench.peers.trainers.make_trainer`, its
``train(n)``) for ``--updates`` updates after one warm-up call of the same length (d3rlpy: 50 updates; jax:
the compilation); wall time and process CPU time (the rate on a core of its own when other jobs share the
cores) are both recorded. Run it with the other jobs paused and one core (``taskset -c 0``).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import time

from wme.bench.common import machine_info
from wme.bench.peers.trainers import make_trainer
from wme.data import load


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", default="hopper-medium")
    ap.add_argument("--algos", nargs="+", default=["td3bc", "iql"])
    ap.add_argument("--backends", nargs="+", default=["d3rlpy", "jax"])
    ap.add_argument("--updates", type=int, default=1000)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    data = load(args.dataset)
    rows = {}
    for backend in args.backends:
        for name in args.algos:
            trainer = make_trainer(backend, name, data, 240_000, 1)
            trainer.train(50 if backend == "d3rlpy" else args.updates)
            t0, c0 = time.perf_counter(), time.process_time()
            trainer.train(args.updates)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            row = {"updates": args.updates, "wall_seconds": wall, "cpu_seconds": cpu,
                   "updates_per_second": args.updates / wall, "updates_per_cpu_second": args.updates / cpu,
                   "core_hours_per_240k_cell": 240_000 / (args.updates / cpu) / 3600}
            rows[f"{backend} {name}"] = row
            print(f"{backend} {name}: {row['updates_per_second']:.1f} updates/s wall, "
                  f"{row['updates_per_cpu_second']:.1f} per CPU second "
                  f"-> {row['core_hours_per_240k_cell']:.2f} core-hours per 240k-update cell", flush=True)
    for name in args.algos:
        if f"jax {name}" in rows and f"d3rlpy {name}" in rows:
            rows[f"jax over d3rlpy {name}"] = (rows[f"jax {name}"]["updates_per_cpu_second"]
                                               / rows[f"d3rlpy {name}"]["updates_per_cpu_second"])
    rec = {"dataset": args.dataset, "rows": rows, "machine": machine_info(), "loadavg_1min": os.getloadavg()[0],
           "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
           "command": "python benchmarks/peers/update_rate.py " + " ".join(
               f"--{k} {' '.join(map(str, v)) if isinstance(v, list) else v}" for k, v in vars(args).items() if v)}
    if args.out:
        with open(args.out, "w") as f:
            json.dump(rec, f, indent=2)


if __name__ == "__main__":
    main()
