"""Measures the vmapped ensemble's training throughput against a loop over members (shown in docs/performance.md).

Training throughput of the vmapped ensemble versus a loop over separately jitted members.

Hopper sizes (S=11, A=3, reward learned), 7 members of 4 x 200 SiLU, batch 256 per member.
Both variants run the same Adam update on the same data; the baseline calls one jitted
single-member step per member per gradient step (how a per-member PyTorch loop works), the
vmapped variant updates all members in one fused, scanned call. Prints samples/s and the ratio,
and the matmul throughput of each variant in GFLOP/s and as a fraction of the machine's float32 peak.

FLOPs per gradient step (``flops.ensemble_train_step_flops``, matrix products only):
    E * (3 F - F_1),  F = 2 B sum_l i_l o_l over (S+A) -> hidden -> 2D,  F_1 = 2 B (S+A) h_1
(forward + weight gradients + input gradients of every layer but the first, whose input is data);
1.362 GFLOP for the defaults. The peak is the float32 one of ``benchmarks/performance/results/machine_peak.json``
(``--peak``) if present, else a quick in-process estimate (``machine_peak.resolve_peak``).

    .venv/bin/python benchmarks/performance/ensemble_throughput.py [--steps 200] [--members 7]
    .venv/bin/python benchmarks/performance/ensemble_throughput.py --quick    # functionality check, not a measurement
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from wme.models import EnsembleConfig, init_ensemble
from wme.models.fit import _make_steps, make_optimizer
from wme.models.ensemble import _member_forward
from wme.models.losses import gaussian_nll, logvar_bound_penalty

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import flops as bflops  # noqa: E402  (benchmarks/performance/flops.py)
import machine_peak  # noqa: E402  (benchmarks/performance/machine_peak.py)


def scanned_steps(train_step, x, y, w):
    """Jitted ``run(params, opt_state, idx (T, E, B)) -> (params, opt_state)``: T ensemble steps in one
    ``lax.scan``, step t on rows idx[t] (E members x B rows) of x (N, I), y (N, D), w (N,)."""

    @jax.jit
    def run(params, opt_state, idx):
        def body(c, ib):
            p, s = c
            p, s, _ = train_step(p, s, x[ib], y[ib], w[ib])
            return (p, s), None

        return jax.lax.scan(body, (params, opt_state), idx)[0]

    return run


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=200, help="gradient steps timed per variant")
    p.add_argument("--members", type=int, default=7)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--hidden", type=int, nargs="+", default=[200, 200, 200, 200], help="hidden widths")
    machine_peak.add_rate_arguments(p)
    p.add_argument("--quick", action="store_true",
                   help="functionality check: --steps 3 --repeats 1 (numbers are not a measurement)")
    args = p.parse_args()
    if args.quick:
        args.steps, args.repeats = 3, 1

    S, A, D = 11, 3, 12
    E, B, T = args.members, args.batch, args.steps
    cfg = EnsembleConfig(num_members=E, num_elites=min(5, E), hidden_sizes=tuple(args.hidden), activation="silu", batch_size=B,
                         precision=args.precision)
    model = init_ensemble(jax.random.PRNGKey(0), S, A, cfg)
    rng = np.random.default_rng(0)
    N = 20000
    x = jnp.asarray(rng.normal(size=(N, S + A)).astype(np.float32))
    y = jnp.asarray(rng.normal(size=(N, D)).astype(np.float32))
    w = jnp.ones((N,), jnp.float32)
    idx = jnp.asarray(rng.integers(0, N, size=(T, E, B)))

    # --- vmapped + scanned: all members, T steps, one call
    train_step, _, opt = _make_steps(model, cfg, None)

    run_vmapped = scanned_steps(train_step, x, y, w)

    # --- baseline: one jitted single-member step per member per gradient step
    net = model.network()
    member_params = [model.member_params(e) for e in range(E)]
    single_opt = make_optimizer(cfg, member_params[0])

    @jax.jit
    def single_step(p, s, ib):
        def loss(p):
            mean, logvar, mx, mn = _member_forward(net, p, x[ib])
            return jnp.mean(w[ib] * gaussian_nll(mean, logvar, y[ib])) + logvar_bound_penalty(mx, mn, cfg.logvar_bound_coef)

        g = jax.grad(loss)(p)
        u, s = single_opt.update(g, s, p)
        return optax.apply_updates(p, u), s

    def run_loop(ps, ss):
        for t in range(T):
            for e in range(E):
                ps[e], ss[e] = single_step(ps[e], ss[e], idx[t, e])
        return ps, ss

    # warm-up (compile)
    params, opt_state = run_vmapped(model.params, opt.init(model.params), idx)
    jax.block_until_ready(params)
    ps = list(member_params)
    ss = [single_opt.init(p) for p in ps]
    ps[0], ss[0] = single_step(ps[0], ss[0], idx[0, 0])
    jax.block_until_ready(ps[0])

    t_vm, t_loop = [], []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        params, opt_state = run_vmapped(params, opt_state, idx)
        jax.block_until_ready(params)
        t_vm.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        ps, ss = run_loop(ps, ss)
        jax.block_until_ready(ps)
        t_loop.append(time.perf_counter() - t0)
    samples = T * E * B
    vm, lp = samples / min(t_vm), samples / min(t_loop)
    hidden_str = "x".join(map(str, args.hidden))
    print(f"machine: {platform.machine()} {platform.processor() or ''} cpus={jax.local_device_count()} backend={jax.default_backend()} jax={jax.__version__}")
    print(f"config: members={E} hidden={hidden_str} silu batch={B} precision={args.precision} steps={T} (Hopper: S={S}, A={A}, D={D}); best of {args.repeats}")
    print(f"vmapped+scan : {vm:12,.0f} samples/s  ({min(t_vm):.3f} s)")
    print(f"per-member jit loop: {lp:12,.0f} samples/s  ({min(t_loop):.3f} s)")
    print(f"ratio (vmapped / loop): {vm / lp:.2f}x")

    # matmul throughput against the machine's float32 peak (the model is float32)
    step_flops = bflops.ensemble_train_step_flops(E, B, S, A, args.hidden)
    peak, source, shape_rate = machine_peak.peak_with_shape_rate(args.peak, args.hidden, batch=E, m=B)
    h = args.hidden
    print(f"FLOPs per gradient step: {step_flops / 1e9:.4f} GFLOP (matmuls only: E*(3F - F1), "
          f"F = 2*B*sum(in*out) per member; flops.ensemble_train_step_flops)")
    print(f"peak: {source}")
    if shape_rate:
        print(f"same-shape rate: {E}x{B}x{h[0]}x{h[0]} hidden-layer product, float32, from the same file")
    print(bflops.rate_line("vmapped+scan       ", T * step_flops, min(t_vm), peak, shape_rate))
    print(bflops.rate_line("per-member jit loop", T * step_flops, min(t_loop), peak, shape_rate))
    if args.quick:
        print("(--quick: a functionality check; these numbers are not a measurement)")
    if args.json:
        machine_peak.write_result(args.json, {
            "precision": args.precision, "members": E, "hidden": list(args.hidden), "batch": B, "steps": T,
            "repeats": args.repeats, "vmapped_samples_per_second": vm, "loop_samples_per_second": lp,
            "vmapped_rows_per_second": vm / E, "flops_per_step": step_flops, "peak_float32": peak,
            "peak_source": source, "vmapped_fraction_of_peak": step_flops * T / min(t_vm) / 1e9 / peak})


if __name__ == "__main__":
    main()
