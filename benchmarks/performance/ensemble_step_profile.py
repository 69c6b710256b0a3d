"""Measures where one ensemble training step spends its time against the batched-matmul rate (shown in docs/performance.md).

Where one training step of the dynamics ensemble spends its time, against the float32 batched-matmul
rate of its own layer shape, all measured in ONE process with the pieces interleaved (medians of rounds).

Setting: ``mopo_model_config`` (7 members of 4 x 200 SiLU, batch 256 per member, learned reward), Hopper
sizes (S = 11, A = 3, D = 12), float32. FLOPs per step (matrix products only, ``flops.ensemble_train_step_flops``):
E (3 F - F_1) = 1.362 GFLOP. The reference rate R is a ``lax.fori_loop`` of the hidden-layer product
(E, B, H) @ (E, H, H) -> (E, B, H) (machine_peak.py's same-shape case); a piece's "fraction" is
step FLOPs / (its seconds per step) / R.

Pieces, each one jitted ``lax.scan`` of ``--steps`` steps (so no host work between steps unless said):
  products    the step's matrix products alone: per layer the forward z = h W, the input gradient
              dh = g W^T (all layers but the first) and the weight gradient dW = h^T g, on the step's shapes
  forward     the loss (forward pass, Gaussian NLL, bound penalty) of every member
  grad        value_and_grad of that loss
  step        grad + Adam with coupled L2 (wme.models.objective's optimiser), batches given
  step_gather step with the minibatch rows gathered from the (N, I) training arrays by index
  fit_epoch   ``wme.early_stopping.run_chunk`` on ``wme.models.objective.ensemble_loop``: one real epoch of
              ``wme.models.fit`` (per-member permutations, gathers, steps, the hold-out evaluation), per step
  fit         ``wme.models.fit`` itself, ``--fit-epochs`` epochs, per step (includes the host loop over chunks)
  fit_bf16    the same fit with ``precision="bf16"`` (the default before ``"auto"``; on a CPU without native
              bfloat16 its products are converted back to float32), against the same float32 rate

The shares of the step's time: products / step, (grad - forward-products) and so on are printed as the
differences of the pieces' medians.

    .venv/bin/python benchmarks/performance/ensemble_step_profile.py [--rows 100000] [--steps 100]
        [--rounds 5] [--json benchmarks/performance/results/ensemble_step_profile.json]
    .venv/bin/python benchmarks/performance/ensemble_step_profile.py --quick   # functionality check
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import platform
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from wme import models
from wme.early_stopping import StoppingState, gradient_step, run_chunk
from wme.models.config import mopo_model_config
from wme.models.objective import _objective, ensemble_loop

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
import flops as bflops  # noqa: E402  (benchmarks/flops.py)

S, A, D = 11, 3, 12


def matmul_rate_fn(E, B, H, T):
    """Jitted T-fold loop of the (E, B, H) @ (E, H, H) product (as machine_peak.py's same-shape case)."""
    a = jax.random.normal(jax.random.PRNGKey(1), (4, E, B, H), jnp.float32)
    b = jax.random.normal(jax.random.PRNGKey(2), (E, H, H), jnp.float32) / np.sqrt(H)

    @jax.jit
    def run(a, b):
        def body(i, acc):
            return acc + jnp.matmul(jax.lax.dynamic_index_in_dim(a, i % 4, 0, keepdims=False), b)

        return jax.lax.fori_loop(0, T, body, jnp.zeros((E, B, H), jnp.float32))

    return lambda: run(a, b)


def products_fn(E, B, widths, T):
    """Jitted T-fold loop of one step's matrix products only (forward, dh for layers > 0, dW), widths the
    layer sizes [I, h_1, ..., 2D]."""
    key = jax.random.PRNGKey(3)
    hs = [jax.random.normal(jax.random.fold_in(key, i), (E, B, w), jnp.float32) for i, w in enumerate(widths)]
    ws = [jax.random.normal(jax.random.fold_in(key, 100 + i), (E, i_, o), jnp.float32) / np.sqrt(i_)
          for i, (i_, o) in enumerate(zip(widths[:-1], widths[1:]))]

    @jax.jit
    def run(hs, ws):
        # every product's whole output feeds the next step's operands (a 1e-9 perturbation), so XLA can
        # neither drop nor slice any of them (a scalar read of one element lets it shrink the product)
        def body(carry, _):
            dhs, dws = carry
            new_h = [jnp.zeros_like(h) for h in hs]
            new_w = []
            for l, w in enumerate(ws):
                h, g, w = hs[l] + dhs[l], hs[l + 1], w + dws[l]
                new_h[l + 1] = new_h[l + 1] + 1e-9 * jnp.einsum("ebi,eio->ebo", h, w)
                new_w.append(1e-9 * jnp.einsum("ebi,ebo->eio", h, g))
                if l > 0:
                    new_h[l] = new_h[l] + 1e-9 * jnp.einsum("ebo,eio->ebi", g, w)
            return (new_h, new_w), None

        init = ([jnp.zeros_like(h) for h in hs], [jnp.zeros_like(w) for w in ws])
        (dhs, dws), _ = jax.lax.scan(body, init, None, length=T)
        return sum(jnp.sum(d) for d in dhs) + sum(jnp.sum(d) for d in dws)

    return lambda: run(hs, ws)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rows", type=int, default=100_000, help="synthetic Hopper-shaped training rows")
    p.add_argument("--steps", type=int, default=100, help="steps per timed call")
    p.add_argument("--rounds", type=int, default=5, help="interleaved rounds (medians reported)")
    p.add_argument("--fit-epochs", type=int, default=1)
    p.add_argument("--pieces", nargs="+", default=None, help="a subset of the pieces (matmul always runs)")
    p.add_argument("--json", default=None)
    p.add_argument("--quick", action="store_true")
    args = p.parse_args()
    if args.quick:
        args.rows, args.steps, args.rounds = 4000, 3, 1

    cfg = mopo_model_config(precision="float32", max_epochs=args.fit_epochs, patience=10**6, epochs_per_chunk=1)
    E, B, H = cfg.num_members, cfg.batch_size, cfg.hidden_sizes[0]
    T = args.steps
    widths = [S + A, *cfg.hidden_sizes, 2 * (D)]
    step_flops = bflops.ensemble_train_step_flops(E, B, S, A, list(cfg.hidden_sizes))

    sys.path.insert(0, os.path.dirname(HERE))
    from ensemble_epoch import synthetic  # benchmarks/ensemble_epoch.py

    data = synthetic(args.rows)
    model = models.init_ensemble(jax.random.PRNGKey(0), S, A, cfg)
    total_loss, _, opt = _objective(cfg, S + A, D, False)
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(args.rows, S + A)).astype(np.float32))
    y = jnp.asarray(rng.normal(size=(args.rows, D)).astype(np.float32))
    w = jnp.ones((args.rows,), jnp.float32)
    idx = jnp.asarray(rng.integers(0, args.rows, size=(T, E, B)), jnp.int32)
    xb, yb, wb = x[idx], y[idx], w[idx]
    params, opt_state = model.params, opt.init(model.params)

    @jax.jit
    def forward(params, xb, yb, wb):
        return jax.lax.scan(lambda c, b: (c + total_loss(params, *b)[0], None), 0.0, (xb, yb, wb))[0]

    @jax.jit
    def grad(params, xb, yb, wb):
        def body(c, b):
            g = jax.grad(lambda p: total_loss(p, *b)[0])(params)
            return c + sum(jnp.sum(l[..., :1]) for l in jax.tree_util.tree_leaves(g)), None
        return jax.lax.scan(body, 0.0, (xb, yb, wb))[0]

    @jax.jit
    def step(params, opt_state, xb, yb, wb):
        def body(c, b):
            p, s, _ = gradient_step(total_loss, opt, *c, *b)
            return (p, s), None
        return jax.lax.scan(body, (params, opt_state), (xb, yb, wb))[0]

    @jax.jit
    def step_gather(params, opt_state, idx):
        def body(c, ib):
            p, s, _ = gradient_step(total_loss, opt, *c, x[ib], y[ib], w[ib])
            return (p, s), None
        return jax.lax.scan(body, (params, opt_state), idx)[0]

    # one real epoch of wme.models.fit's loop (hold-out 5% here, as fit's default split would be capped)
    from wme.models.objective import FitData
    n_ho = min(cfg.max_holdout, int(0.1 * args.rows))
    fd = FitData(x[n_ho:], y[n_ho:], w[n_ho:], x[:n_ho], y[:n_ho], w[:n_ho], None)
    loop = ensemble_loop(cfg, S + A, D, False, True)
    steps_per_epoch = (args.rows - n_ho) // B
    init_score = loop.score(params, fd)
    state = StoppingState(params, opt_state, jax.random.PRNGKey(5), params, init_score,
                          jnp.zeros((E,), jnp.int32), jnp.array(0, jnp.int32), jnp.array(False))

    def fit_epoch():
        s = dataclasses.replace if False else None  # noqa: F841
        return run_chunk(state, fd, jnp.int32(10**6), jnp.int32(10**6), loop=loop, length=1)

    def fit_call(c=cfg):
        return models.fit(jax.random.PRNGKey(0), data, c)[1].epochs

    cfg16 = dataclasses.replace(cfg, precision="bf16")

    pieces = {
        "matmul": (matmul_rate_fn(E, B, H, T), T),
        "products": (products_fn(E, B, widths, T), T),
        "forward": (lambda: forward(params, xb, yb, wb), T),
        "grad": (lambda: grad(params, xb, yb, wb), T),
        "step": (lambda: step(params, opt_state, xb, yb, wb), T),
        "step_gather": (lambda: step_gather(params, opt_state, idx), T),
        "fit_epoch": (fit_epoch, steps_per_epoch),
        "fit": (fit_call, steps_per_epoch * args.fit_epochs),
        "fit_bf16": (lambda: fit_call(cfg16), steps_per_epoch * args.fit_epochs),
    }
    if args.pieces:
        pieces = {k: v for k, v in pieces.items() if k == "matmul" or k in args.pieces}
    for name, (fn, _) in pieces.items():  # compile
        jax.block_until_ready(fn())
    times = {k: [] for k in pieces}
    loads = []
    for r in range(args.rounds):
        loads.append(os.getloadavg()[0])
        for name, (fn, n) in pieces.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            times[name].append((time.perf_counter() - t0) / n)
    med = {k: float(np.median(v)) for k, v in times.items()}
    rate = 2 * E * B * H * H / med["matmul"] / 1e9
    out = {"rate_same_shape_gflops": rate, "step_flops": step_flops, "steps": T, "rounds": args.rounds,
           "loadavg_1min": loads, "seconds_per_step_median": med, "seconds_per_step_all": times,
           "fraction_of_same_shape_rate": {k: step_flops / med[k] / 1e9 / rate for k in med if k != "matmul"},
           "jax": jax.__version__, "machine": platform.processor() or platform.machine(), "rows": args.rows,
           "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="minutes"),
           "command": " ".join(["python"] + sys.argv)}
    print(f"same-shape float32 rate R = {rate:.1f} GFLOP/s (median of {args.rounds}); load {loads}")
    for k in med:
        frac = "" if k == "matmul" else f"  fraction of R {out['fraction_of_same_shape_rate'][k]:.3f}"
        print(f"  {k:12s} {1e3 * med[k]:8.2f} ms/step{frac}")
    if not {"products", "grad", "step", "step_gather", "fit_epoch", "fit"} <= set(med):
        shares = {}
    else:
        shares = None
    s = med.get("step_gather")
    shares = shares if shares is not None else {"products": med["products"], "elementwise+loss (grad - products)": med["grad"] - med["products"],
              "optimiser (step - grad)": med["step"] - med["grad"],
              "gathers (step_gather - step)": med["step_gather"] - med["step"],
              "epoch bookkeeping (fit_epoch - step_gather)": med["fit_epoch"] - s,
              "host loop and set-up (fit - fit_epoch)": med["fit"] - med["fit_epoch"]}
    out["shares_seconds_per_step"] = shares
    print("shares of one fit step (differences of medians, ms):")
    for k, v in shares.items():
        print(f"  {k:45s} {1e3 * v:8.2f}  ({100 * v / med['fit']:5.1f} %)")
    out["loadavg_after"] = os.getloadavg()[0]
    if args.quick:
        print("(--quick: a functionality check; these numbers are not a measurement)")
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
