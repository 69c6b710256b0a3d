"""SAC gradient steps per second: updates fused in one ``lax.scan`` call versus one jitted
call per update (the same update and the same in-graph minibatch sampling in both).

Hopper sizes (S=11, A=3), actor and twin critics of 256 x 256, batch 256, a replay buffer
of 100k random rows held on the device. Prints both rates and their ratio.

    .venv/bin/python benchmarks/sac_throughput.py [--steps 1000] [--repeats 3]
"""

from __future__ import annotations

import argparse
import platform
import time

import jax
import jax.numpy as jnp

from wme.agents.sac import SACConfig, init_state, make_spec, make_train_steps, make_update


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=1000, help="gradient steps timed per variant and repeat")
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    args = p.parse_args()

    S, A, N = 11, 3, 100_000
    spec = make_spec(S, [-1.0] * A, [1.0] * A, SACConfig(hidden_sizes=tuple(args.hidden), batch_size=args.batch))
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
    print(f"SAC 2x{args.hidden} critics + actor, batch {args.batch}, {args.steps} steps x {args.repeats} repeats (best)")
    print(f"one jitted call per step : {loop:8.1f} steps/s")
    print(f"lax.scan-fused steps     : {scan:8.1f} steps/s")
    print(f"ratio scan / per-step    : {scan / loop:8.2f}x")


if __name__ == "__main__":
    main()
