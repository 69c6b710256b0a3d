"""Where do the pendulum models' simulated futures go? (issue 3 diagnosis)

For every seed and method of a finished pendulum study directory, draw d^pi_theta in the
selected model (restart chain, as the weights use) and report the share of simulated states
near th = 0 (the only cost-free upright, the real future), near the other uprights th = +-2pi
(physically upright, but the reward -(1 - exp(-th^2)) is ~ -1 there), and hanging (th ~ +-pi,
+-3pi), beside the study's estimate. Usage:

    .venv/bin/python benchmarks/pendulum_failure_modes.py runs/pendulum-quick [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

from wme import envs
from wme import models as wmodels
from wme.algorithms.model_rollouts import simulate_state_actions
from wme.bench.pendulum import make_target_policy
from wme.bench.common import machine_info
from wme.jsonio import write_json_atomic


def regions(theta: np.ndarray) -> dict:
    """Shares of angles within 1 rad of 0, of +-2pi, of an odd multiple of pi, and elsewhere."""
    near = lambda c: np.abs(theta - c) <= 1.0
    up0 = near(0.0)
    up2 = near(2 * np.pi) | near(-2 * np.pi)
    down = near(np.pi) | near(-np.pi) | near(3 * np.pi) | near(-3 * np.pi)
    return {"upright_0": float(up0.mean()), "upright_2pi": float(up2.mean()), "hanging": float(down.mean()),
            "other": float((~(up0 | up2 | down)).mean())}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("study_dir")
    p.add_argument("--samples", type=int, default=2000)
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    part = Path(a.study_dir) / "partial"
    policy = make_target_policy(0.0)
    rows = []
    for js in sorted(part.glob("seed*_*.json")):
        if js.name.startswith("study") or js.stem.endswith("true_return"):
            continue
        rec = json.loads(js.read_text())
        model = wmodels.load_model(str(part / f"{js.stem}_model"))
        # the same draw (key 7) for every model
        x = simulate_state_actions(model, jax.random.PRNGKey(7), policy, envs.evaluation_initial_states,
                                   gamma=0.99, num_samples=a.samples, reward_fn=envs.pendulum_reward)
        r = {"seed": rec["seed"], "method": rec["method"], "estimate": rec["estimate"], **regions(np.asarray(x[:, 0]))}
        rows.append(r)
        print(f"seed {r['seed']} {r['method']:10s} est {r['estimate']:7.1f}  near 0: {r['upright_0']:.2f}  "
              f"near +-2pi: {r['upright_2pi']:.2f}  hanging: {r['hanging']:.2f}  other: {r['other']:.2f}", flush=True)
    if a.json:
        write_json_atomic(a.json, {"command": " ".join(sys.argv), "machine": machine_info(),
                                   "date": time.strftime("%Y-%m-%dT%H:%MZ", time.gmtime()),
                                   "sampler_seed": 7, "samples_per_model": a.samples, "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
