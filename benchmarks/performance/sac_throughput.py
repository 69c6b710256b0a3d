"""Measures SAC updates per second, fused in one `lax.scan` against one call per update (shown in docs/performance.md).

SAC gradient steps per second: updates fused in one ``lax.scan`` call versus one jitted
call per update (the same update and the same in-graph minibatch sampling in both).

Hopper sizes (S=11, A=3), actor and twin critics of 256 x 256, batch 256, a replay buffer
of 100k random rows held on the device. Prints both rates and their ratio, and the matmul throughput
of each in GFLOP/s and as a fraction of the machine's float32 peak.

FLOPs per update (``flops.sac_update_flops``, matrix products only; Fa / Fc = actor / one critic forward
on B rows, Fa1 / Fc1 their first layers, C = 2 critics):
    critic loss: actor fwd on s' (Fa) + target critics fwd (C Fc) + critics fwd+bwd on (s, a) (C (3 Fc - Fc1))
    actor loss : actor fwd+bwd (3 Fa - Fa1) + critics fwd on (s, a_pi) (C Fc) + their input gradients (C Fc)
    total      = 4 Fa - Fa1 + C (6 Fc - Fc1)      (0.564 GFLOP for the defaults)
The peak is the float32 one of ``benchmarks/performance/results/machine_peak.json`` (``--peak``) if present, else a
quick in-process estimate (``machine_peak.resolve_peak``).

    .venv/bin/python benchmarks/performance/sac_throughput.py [--steps 1000] [--repeats 3]
    .venv/bin/python benchmarks/performance/sac_throughput.py --quick    # functionality check, not a measurement
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import jax
import jax.numpy as jnp

from wme.agents.sac import SACConfig, init_state, make_spec, make_train_steps, make_update

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import flops as bflops  # noqa: E402  (benchmarks/performance/flops.py)
import machine_peak  # noqa: E402  (benchmarks/performance/machine_peak.py)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=1000, help="gradient steps timed per variant and repeat")
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    machine_peak.add_rate_arguments(p)
    p.add_argument("--quick", action="store_true",
                   help="functionality check: --steps 5 --repeats 1 (numbers are not a measurement)")
    args = p.parse_args()
    if args.quick:
        args.steps, args.repeats = 5, 1

    S, A, N = 11, 3, 100_000
    spec = make_spec(S, [-1.0] * A, [1.0] * A, SACConfig(hidden_sizes=tuple(args.hidden), batch_size=args.batch,
                                                      precision=args.precision))
    ks = jax.random.split(jax.random.PRNGKey(0), 5)
    data = {
        "observations": jax.random.normal(ks[0], (N, S)),
        "actions": jax.random.uniform(ks[1], (N, A), minval=-1, maxval=1),
        "rewards": jax.random.normal(ks[2], (N,)),
        "next_observations": jax.random.normal(ks[3], (N, S)),
        "dones": (jax.random.uniform(ks[4], (N,)) < 0.01).astype(jnp.float32),
    }

    def sample_fn(key, d):
        idx = jax.random.randint(key, (args.batch,), 0, N)
        return jax.tree_util.tree_map(lambda x: x[idx], d)

    update = make_update(spec)

    @jax.jit
    def one_step(state, d, key):
        k_sample, k_update = jax.random.split(key)
        return update(state, sample_fn(k_sample, d), k_update)

    fused = make_train_steps(spec, sample_fn, args.steps)
    state = init_state(jax.random.PRNGKey(1), spec)
    key = jax.random.PRNGKey(2)

    # compile both
    s, _ = one_step(state, data, key)
    jax.block_until_ready(s)
    s, _ = fused(state, data, key)
    jax.block_until_ready(s)

    loop_rates, scan_rates = [], []
    for r in range(args.repeats):
        keys = jax.random.split(jax.random.fold_in(key, r), args.steps)
        s = state
        t0 = time.perf_counter()
        for k in keys:
            s, _ = one_step(s, data, k)
        jax.block_until_ready(s)
        loop_rates.append(args.steps / (time.perf_counter() - t0))
        t0 = time.perf_counter()
        s, _ = fused(state, data, jax.random.fold_in(key, r))
        jax.block_until_ready(s)
        scan_rates.append(args.steps / (time.perf_counter() - t0))
    loop, scan = max(loop_rates), max(scan_rates)
    print(f"device: {jax.devices()[0].platform} ({platform.processor() or platform.machine()}), jax {jax.__version__}")
    print(f"SAC 2x{args.hidden} critics + actor, batch {args.batch}, precision {args.precision}, {args.steps} steps x {args.repeats} repeats (best)")
    print(f"one jitted call per step : {loop:8.1f} steps/s")
    print(f"lax.scan-fused steps     : {scan:8.1f} steps/s")
    print(f"ratio scan / per-step    : {scan / loop:8.2f}x")

    # matmul throughput against the machine's float32 peak (the networks are float32)
    f = bflops.sac_update_flops(S, A, args.hidden, args.batch)
    peak, source, shape_rate = machine_peak.peak_with_shape_rate(args.peak, args.hidden, batch=2, m=args.batch)
    h = args.hidden
    print(f"FLOPs per update: {f['total'] / 1e9:.4f} GFLOP (matmuls only: 4Fa - Fa1 + 2(6Fc - Fc1); "
          f"flops.sac_update_flops)")
    print(f"peak: {source}")
    if shape_rate:
        print(f"same-shape rate: 2x{args.batch}x{h[0]}x{h[0]} twin-critic hidden-layer product, float32, same file")
    print(bflops.rate_line("one jitted call per step", f["total"], 1.0 / loop, peak, shape_rate))
    print(bflops.rate_line("lax.scan-fused steps    ", f["total"], 1.0 / scan, peak, shape_rate))
    if args.quick:
        print("(--quick: a functionality check; these numbers are not a measurement)")
    if args.json:
        machine_peak.write_result(args.json, {
            "precision": args.precision, "hidden": h, "batch": args.batch, "steps": args.steps,
            "repeats": args.repeats, "per_step_jit_updates_per_second": loop, "scan_fused_updates_per_second": scan,
            "flops_per_update": f["total"], "peak_float32": peak, "peak_source": source,
            "scan_fused_fraction_of_peak": f["total"] * scan / 1e9 / peak})


if __name__ == "__main__":
    main()
