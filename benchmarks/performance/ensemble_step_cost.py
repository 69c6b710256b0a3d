"""Measures XLA's own cost analysis of one ensemble training step (shown in docs/performance.md).

XLA's own cost analysis of one training step of the dynamics ensemble: FLOPs, transcendentals and bytes
accessed per step of each piece, from the compiled programs (no timing, so a loaded machine gives the same
answer). What it shows: how far the step is from its matrix products in memory traffic.

Setting: ``mopo_model_config`` (7 x 4 x 200 SiLU, batch 256, learned reward), Hopper sizes, float32. Pieces:
forward (the loss), grad (value_and_grad), step (grad + Adam with coupled L2, ``wme.models.objective``'s
optimiser), adam_only (the optimiser update alone), and the same-shape product (E, B, H) @ (E, H, H) that
``ensemble_step_profile.py`` takes as its rate. flop/byte = FLOPs / bytes accessed.

    .venv/bin/python benchmarks/performance/ensemble_step_cost.py [--json benchmarks/performance/results/ensemble_step_cost.json]
"""

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np

from wme import models
from wme.early_stopping import gradient_step
from wme.models.config import mopo_model_config
from wme.models.objective import _objective

S, A, D = 11, 3, 12


def cost(f, *args) -> dict:
    c = jax.jit(f).lower(*args).compile().cost_analysis()
    c = c[0] if isinstance(c, list) else c
    out = {k.replace(" ", "_"): float(v) for k, v in c.items() if k in ("flops", "transcendentals", "bytes accessed")}
    out["flop_per_byte"] = out["flops"] / out["bytes_accessed"]
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", default=None)
    args = p.parse_args()
    cfg = mopo_model_config(precision="float32")
    E, B, H = cfg.num_members, cfg.batch_size, cfg.hidden_sizes[0]
    model = models.init_ensemble(jax.random.PRNGKey(0), S, A, cfg)
    total_loss, _, opt = _objective(cfg, S + A, D, False)
    xb, yb, wb = jnp.zeros((E, B, S + A)), jnp.zeros((E, B, D)), jnp.ones((E, B))
    params, state = model.params, opt.init(model.params)
    out = {
        "forward": cost(lambda q: total_loss(q, xb, yb, wb)[0], params),
        "grad": cost(lambda q: jax.grad(lambda r: total_loss(r, xb, yb, wb)[0])(q), params),
        "step": cost(lambda q, s: gradient_step(total_loss, opt, q, s, xb, yb, wb)[:2], params, state),
        "adam_only": cost(lambda q, s, g: opt.update(g, s, q), params, state, params),
        "same_shape_product": cost(lambda a, b: a @ b, jnp.zeros((E, B, H)), jnp.zeros((E, H, H))),
        "parameters": int(sum(np.prod(l.shape) for l in jax.tree_util.tree_leaves(params))),
        "jax": jax.__version__,
    }
    print("piece               GFLOP   transcend.   MB accessed   flop/byte")
    for k, v in out.items():
        if isinstance(v, dict):
            print(f"{k:18s} {v['flops'] / 1e9:7.3f} {v.get('transcendentals', 0):12,.0f} "
                  f"{v['bytes_accessed'] / 1e6:12.1f} {v['flop_per_byte']:10.1f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
