"""Measures the time of one epoch of the authors-preset ensemble fit (shown in docs/experiments.md).

How long one ERM epoch of ``--preset authors``'s ensemble (7 members of 6 x 256 SiLU, batch 512, float32) takes
on a dataset: ``wme.models.fit`` with ``max_epochs`` 1 and then 3 (each call compiles; the difference of the two
calls over 2 epochs is the per-epoch time). The preset caps every fit at 200 epochs, so 200 x that is the
longest a fit can take.

    WME_DATA_DIR=... python benchmarks/d4rl/authors_epoch_time.py [--dataset walker2d-medium-expert] [--json OUT]
"""

import argparse
import dataclasses
import datetime
import json
import time

import jax

from wme import data as wdata
from wme import models as wmodels
from wme.algorithms.optimization.config import optimization_preset


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", default="walker2d-medium-expert")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    cfg = optimization_preset("authors")
    data = wdata.load(args.dataset)
    secs = {}
    for epochs in (1, 3):
        t0 = time.perf_counter()
        wmodels.fit(jax.random.PRNGKey(0), data, dataclasses.replace(cfg.model, max_epochs=epochs))
        secs[epochs] = time.perf_counter() - t0
        print(f"{epochs} epoch(s): {secs[epochs]:.1f} s (compilation included)", flush=True)
    per_epoch = (secs[3] - secs[1]) / 2
    cap = cfg.model.max_epochs
    print(f"{data.size} rows: {per_epoch:.1f} s per epoch; the {cap}-epoch cap = {cap * per_epoch / 3600:.2f} h")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"dataset": args.dataset, "rows": int(data.size), "seconds": secs, "seconds_per_epoch": per_epoch,
                       "max_epochs": cap, "jax": jax.__version__,
                       "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="minutes")}, f, indent=1)


if __name__ == "__main__":
    main()
