"""Measures precision auto against float32 and bf16 in one process (shown in docs/performance.md).

``precision="auto"`` against ``"float32"`` and ``"bf16"`` on this machine, in ONE process, interleaved.

Each round runs every piece once per precision (the order rotated from round to round); the report gives
per piece and precision the median rate over rounds and the ratios auto / float32 and auto / bf16, beside the
1-minute load average at each round (the machine may be shared). What "auto" resolved to is recorded.

  ensemble  ``wme.models.fit`` of ``mopo_model_config`` (7 x 4 x 200, batch 256) on ``--rows`` Hopper-shaped rows,
            ``--epochs`` epochs (patience off), training rows/s (compiled once before the rounds)
  ratio     ``wme.ratio.mlp.fit_mlp`` with ``d4rl_ratio_config`` (4 x 256 tanh, batch 512), 2 x ``--rows`` rows of
            dim 14, ``--epochs`` epochs, rows/s
  sac       ``wme.agents.sac.make_train_steps`` (2 x 256 actor and critics, batch 256, sampling in the graph),
            ``--sac-steps`` updates in one call, updates/s
  mstep     ``wme.algorithms.optimization.m_step`` with the MOPO settings of ``algorithm3_throughput.py --mopo``
            (branched rollouts of 50,000 x 5 every 1,000 updates), the precision on the ensemble, c_hat, the
            ratio MLP and SAC; one warm-up chunk and one timed chunk of ``--mstep-iters`` iterations, SAC updates/s

    WME_DATA_DIR=... .venv/bin/python benchmarks/performance/precision_auto.py [--rounds 3]
        [--json benchmarks/performance/results/precision_auto.json]
    .venv/bin/python benchmarks/performance/precision_auto.py --quick     # functionality check
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from wme import models as wmodels
from wme.agents.sac import SACConfig, init_state, make_spec, make_train_steps
from wme.precision import native_bf16, resolve_precision
from wme.ratio.base import d4rl_ratio_config
from wme.ratio.mlp import fit_mlp

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
from ensemble_epoch import synthetic  # noqa: E402  (benchmarks/ensemble_epoch.py)

PRECISIONS = ("float32", "bf16", "auto")


def ensemble_piece(rows: int, epochs: int, precision: str, data=None):
    """rows/s of ``wme.models.fit`` (``data``, default synthetic Hopper-shaped rows)."""
    data = synthetic(rows) if data is None else data
    cfg = wmodels.mopo_model_config(precision=precision, max_epochs=epochs, patience=10**6, epochs_per_chunk=1)

    def run():
        t0 = time.perf_counter()
        _, hist = wmodels.fit(jax.random.PRNGKey(0), data, cfg)
        return hist.num_train * hist.epochs / (time.perf_counter() - t0)

    return run


def ratio_piece(rows: int, epochs: int, precision: str):
    rng = np.random.default_rng(0)
    xr = rng.normal(size=(rows, 14)).astype(np.float32)
    xt = (rng.normal(size=(rows, 14)) + 0.3).astype(np.float32)
    cfg = d4rl_ratio_config(precision=precision, max_epochs=epochs, patience=10**6, epochs_per_chunk=1)

    def run():
        t0 = time.perf_counter()
        fit_mlp(xr, xt, cfg, jax.random.PRNGKey(0))
        return 2 * rows * (1 - cfg.holdout_fraction) * epochs / (time.perf_counter() - t0)

    return run


def sac_piece(steps: int, precision: str):
    S, A, N, B = 11, 3, 100_000, 256
    spec = make_spec(S, [-1.0] * A, [1.0] * A, SACConfig(hidden_sizes=(256, 256), batch_size=B, precision=precision))
    ks = jax.random.split(jax.random.PRNGKey(0), 5)
    data = {"observations": jax.random.normal(ks[0], (N, S)),
            "actions": jax.random.uniform(ks[1], (N, A), minval=-1, maxval=1),
            "rewards": jax.random.normal(ks[2], (N,)), "next_observations": jax.random.normal(ks[3], (N, S)),
            "dones": (jax.random.uniform(ks[4], (N,)) < 0.01).astype(jnp.float32)}

    def sample_fn(key, d):
        idx = jax.random.randint(key, (B,), 0, N)
        return jax.tree_util.tree_map(lambda x: x[idx], d)

    fused = make_train_steps(spec, sample_fn, steps)
    state = init_state(jax.random.PRNGKey(1), spec)

    def run(r=[0]):
        r[0] += 1
        t0 = time.perf_counter()
        jax.block_until_ready(fused(state, data, jax.random.PRNGKey(r[0]))[0])
        return steps / (time.perf_counter() - t0)

    return run


def mstep_piece(iters: int, precision: str, max_rows: int, rollout_repeats: int = 0, mopo: bool = True):
    """SAC updates/s of the timed chunk of ``m_step`` (MOPO settings; ``mopo=False``: the ``cpu`` preset as it
    is); with ``rollout_repeats`` also returns ``rollout()``: the seconds of one rollout round
    (``algorithm3_throughput.time_rollout_round``, MOPO settings only)."""
    from wme.algorithms import optimization as opt
    from wme.algorithms.optimization import loop as opt_loop
    from wme.algorithms.optimization.penalty import penalty_scale
    from wme.envs.termination import get_termination_fn
    from wme.eval.scores import task_action_bounds
    from wme.models import error_model as werr
    import algorithm3_throughput as a3  # benchmarks/algorithm3_throughput.py

    if mopo:
        base = opt.optimization_preset("cpu", alpha=0.2, model=wmodels.mopo_model_config(max_epochs=1),
                                       rollout_mode="branched", branch_every=1000, buffer_size=1_250_000,
                                       halt_factor=None)
    else:
        cpu = opt.optimization_preset("cpu", alpha=0.2)
        base = dataclasses.replace(cpu, model=dataclasses.replace(cpu.model, max_epochs=1))
    base = a3.with_precision(base, precision)
    full, name = opt_loop._resolve_data("hopper-medium")
    data = a3.subsample_episodes(full, max_rows, 0)
    task = opt_loop.resolve_task(None, data.metadata, name)
    low, high = task_action_bounds(task)
    spec = make_spec(data.obs_dim, low, high, dataclasses.replace(base.sac, gamma=float(base.gamma)))
    reward_clip = base.reward_clip_factor * max(float(np.max(np.abs(data.rewards))), 1e-6)
    warm = max(1, -(-base.learning_starts // iters))
    cfg = dataclasses.replace(base, eval_interval=iters, mstep_steps=(warm + 1) * iters)
    model, _ = wmodels.fit(jax.random.PRNGKey(1), data, cfg.model)
    nll = werr.dataset_nll(model, data)
    b = penalty_scale(cfg.penalty_formula, cfg.bprime, nll)
    em, _ = werr.fit_error_model(jax.random.PRNGKey(2), data.inputs(), nll, cfg.error_model)
    coef = opt.penalty_coefficient(b, cfg.gamma, cfg.resolved_penalty_one_minus_gamma)
    term = get_termination_fn(task)
    upi = int(cfg.updates_per_iteration)

    def rollout():
        actor = init_state(jax.random.PRNGKey(4), spec).actor_params
        return a3.time_rollout_round(jax.random.PRNGKey(5), model, spec, actor, data, cfg, term, rollout_repeats)

    def run():
        mr = opt.m_step(jax.random.PRNGKey(3), init_state(jax.random.PRNGKey(4), spec), spec, model, em, coef, data,
                        None, cfg, termination_fn=term, reward_clip=reward_clip, progress=False)
        return iters * upi / mr.curve[-1]["chunk_seconds"]

    return (run, rollout) if rollout_repeats else run


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pieces", nargs="+", default=["ensemble", "ratio", "sac", "mstep"],
                   choices=["ensemble", "ratio", "sac", "mstep"])
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--rows", type=int, default=20_000)
    p.add_argument("--epochs", type=int, default=2)
    p.add_argument("--sac-steps", type=int, default=300)
    p.add_argument("--mstep-iters", type=int, default=1000, help="iterations of the timed M-step chunk")
    p.add_argument("--mstep-rows", type=int, default=100_000)
    p.add_argument("--json", default=None)
    p.add_argument("--quick", action="store_true")
    args = p.parse_args()
    if args.quick:
        args.rounds, args.rows, args.epochs, args.sac_steps, args.mstep_iters, args.mstep_rows = 1, 2000, 1, 5, 20, 3000
    makers = {"ensemble": lambda pr: ensemble_piece(args.rows, args.epochs, pr),
              "ratio": lambda pr: ratio_piece(args.rows, args.epochs, pr),
              "sac": lambda pr: sac_piece(args.sac_steps, pr),
              "mstep": lambda pr: mstep_piece(args.mstep_iters, pr, args.mstep_rows)}
    runs = {(k, pr): makers[k](pr) for k in args.pieces for pr in PRECISIONS}
    for fn in runs.values():  # compile (and warm) every piece once
        fn()
    rates = {key: [] for key in runs}
    loads = []
    for r in range(args.rounds):
        loads.append(os.getloadavg()[0])
        order = PRECISIONS[r % 3:] + PRECISIONS[: r % 3]
        for k in args.pieces:
            for pr in order:
                rates[(k, pr)].append(runs[(k, pr)]())
        print(f"round {r + 1}/{args.rounds} done, load {loads[-1]:.1f}", flush=True)
    med = {key: float(np.median(v)) for key, v in rates.items()}
    unit = {"ensemble": "rows/s", "ratio": "rows/s", "sac": "updates/s", "mstep": "SAC updates/s"}
    lines = [f"auto resolves to {resolve_precision('auto')} here (native bfloat16: {native_bf16()}); "
             f"{args.rounds} rounds, load {', '.join(f'{x:.1f}' for x in loads)}",
             "| piece | float32 | bf16 | auto | auto / float32 | auto / bf16 |", "| --- | --- | --- | --- | --- | --- |"]
    table = {}
    for k in args.pieces:
        f32, b16, au = (med[(k, pr)] for pr in PRECISIONS)
        table[k] = {"unit": unit[k], "median": {pr: med[(k, pr)] for pr in PRECISIONS},
                    "all": {pr: rates[(k, pr)] for pr in PRECISIONS},
                    "auto_over_float32": au / f32, "auto_over_bf16": au / b16}
        lines.append(f"| {k} ({unit[k]}) | {f32:,.0f} | {b16:,.0f} | {au:,.0f} | {au / f32:.2f} | {au / b16:.2f} |")
    text = "\n".join(lines)
    print(text)
    if args.quick:
        print("(--quick: a functionality check; these numbers are not a measurement)")
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump({"resolved_auto": resolve_precision("auto"), "native_bf16": bool(native_bf16()),
                       "rounds": args.rounds, "loadavg_1min": loads, "pieces": table, "table": text,
                       "args": vars(args), "jax": jax.__version__, "machine": platform.processor(),
                       "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="minutes")}, f, indent=1)


if __name__ == "__main__":
    main()
