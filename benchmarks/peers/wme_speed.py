"""Measures wme's side of the peers speed job, the same four figures as the peers' scripts (results in benchmarks/peers/README.md; their place on the site: docs/performance.md).

wme's side of the peers' job: the same four figures as ``offlinerlkit_speed.py`` and ``unifloral_speed.py``
on the same rows (an ``.npz`` of them for the ensemble; hopper-medium's first 100,000 rows from
``$WME_DATA_DIR`` for the M-step, which needs the dataset's episodes), with the default ``precision="auto"``.

  ensemble  ``wme.models.fit`` (``mopo_model_config``: 7 x 4 x 200, batch 256), rows/s over ``--epochs`` epochs
            after a compiling call (``benchmarks/performance/precision_auto.py``'s piece)
  sac       ``make_train_steps`` 2 x 256, batch 256, sampling in the graph, updates/s
  mstep     ``m_step`` with MOPO settings (branched rollouts 50,000 x 5 every 1,000 updates), SAC updates/s of
            a 1,000-iteration chunk after the warm-up
  rollout   one rollout round, 50,000 x 5 model steps, seconds (``algorithm3_throughput.time_rollout_round``)

    WME_DATA_DIR=... .venv/bin/python benchmarks/peers/wme_speed.py --data rows.npz --json out.json
"""

import argparse
import json
import os
import sys

import jax
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(os.path.dirname(HERE), "performance"))
sys.path.insert(0, os.path.dirname(HERE))
import precision_auto as PA  # noqa: E402  (benchmarks/performance/precision_auto.py)

from wme.data.dataset import Dataset  # noqa: E402
from wme.precision import resolve_precision  # noqa: E402


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True)
    p.add_argument("--parts", nargs="+", default=["ensemble", "sac", "mstep", "rollout"])
    p.add_argument("--epochs", type=int, default=2)
    p.add_argument("--sac-steps", type=int, default=300)
    p.add_argument("--precision", default="auto")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    out = {"peer": "wme", "jax": jax.__version__, "precision": args.precision,
           "resolved_precision": resolve_precision(args.precision), "loadavg": {}}
    if "ensemble" in args.parts:
        d = np.load(args.data)
        n = d["observations"].shape[0]
        data = Dataset(d["observations"], d["actions"], d["rewards"], d["next_observations"], d["terminals"],
                       d["timeouts"])
        run = PA.ensemble_piece(n, args.epochs, args.precision, data=data)
        run()  # compiles
        out["loadavg"]["ensemble"] = os.getloadavg()[0]
        out["ensemble"] = {"rows_per_second": run(), "epochs": args.epochs}
        print("ensemble", out["ensemble"], flush=True)
    if "sac" in args.parts:
        run = PA.sac_piece(args.sac_steps, args.precision)
        run()
        out["loadavg"]["sac"] = os.getloadavg()[0]
        out["sac"] = {"updates_per_second": run(), "steps": args.sac_steps}
        print("sac", out["sac"], flush=True)
    if "mstep" in args.parts or "rollout" in args.parts:
        run, rollout = PA.mstep_piece(1000, args.precision, 100_000, rollout_repeats=3)
        if "rollout" in args.parts:
            out["loadavg"]["rollout"] = os.getloadavg()[0]
            out["rollout"] = rollout()
            print("rollout", out["rollout"], flush=True)
        if "mstep" in args.parts:
            out["loadavg"]["mstep"] = os.getloadavg()[0]
            out["mstep"] = {"updates_per_second": run(), "steps": 1000}
            print("mstep", out["mstep"], flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
