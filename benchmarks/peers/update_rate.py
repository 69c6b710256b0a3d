"""Measures the peers' training updates per second, the cost of a `wme bench peers` grid (shown in docs/peers.md).

Updates per second of the ``wme bench peers`` peers (d3rlpy, one torch thread) on a wme dataset: the cost of
a 240,000-update cell and of the 5-seed x 3-dataset grid in core-hours.

    WME_DATA_DIR=/work/cache/d4rl-200k python benchmarks/peers/update_rate.py --dataset hopper-medium \
        --algos td3bc iql --updates 500 --out benchmarks/peers/results/update_rate.json

Per peer: the same training loop as a cell (:func:`wme.bench.peers.cell.build_peer`, ``UniformSampler``,
``algo.update``) for ``--updates`` updates after 50 warm-up updates; wall time and process CPU time (the rate
on a core of its own when other jobs share the cores) are both recorded.
"""

from __future__ import annotations

import argparse
import datetime
import json
import time

from wme.bench.common import machine_info
from wme.bench.peers.algos import PEER_SETTINGS, import_peers
from wme.bench.peers.cell import UniformSampler, build_peer
from wme.data import load


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", default="hopper-medium")
    ap.add_argument("--algos", nargs="+", default=["td3bc", "iql"])
    ap.add_argument("--updates", type=int, default=500)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    d3rlpy, torch = import_peers()
    torch.set_num_threads(1)
    data = load(args.dataset)
    rows = {}
    for name in args.algos:
        d3rlpy.seed(1)
        algo = build_peer(name, data, 240_000)
        sampler = UniformSampler(data, PEER_SETTINGS[name]["batch_size"])
        for _ in range(50):
            algo.update(sampler.sample(d3rlpy))
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(args.updates):
            algo.update(sampler.sample(d3rlpy))
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        rows[name] = {"updates": args.updates, "wall_seconds": wall, "cpu_seconds": cpu,
                      "updates_per_second": args.updates / wall, "updates_per_cpu_second": args.updates / cpu,
                      "core_hours_per_240k_cell": 240_000 / (args.updates / cpu) / 3600}
        print(f"{name}: {rows[name]['updates_per_second']:.1f} updates/s wall, "
              f"{rows[name]['updates_per_cpu_second']:.1f} per CPU second "
              f"-> {rows[name]['core_hours_per_240k_cell']:.2f} core-hours per 240k-update cell", flush=True)
    rec = {"dataset": args.dataset, "rows": rows, "torch_threads": torch.get_num_threads(),
           "d3rlpy": d3rlpy.__version__, "torch": torch.__version__, "machine": machine_info(),
           "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
           "command": "python benchmarks/peers/update_rate.py " + " ".join(
               f"--{k} {' '.join(map(str, v)) if isinstance(v, list) else v}" for k, v in vars(args).items() if v)}
    if args.out:
        with open(args.out, "w") as f:
            json.dump(rec, f, indent=2)


if __name__ == "__main__":
    main()
