"""Measures S pendulum M-steps vmapped in one program against one after another (shown in docs/performance.md).

Seeds in one compiled program: S pendulum M-steps one after the other (``m_step`` per seed) against the
same S in one vmapped program (``m_step_seeds``), in one process, with the same inputs; the speed-up and the
largest difference of the resulting SAC parameters.

    .venv/bin/python benchmarks/performance/mstep_seeds.py [--seeds 10] [--steps 4000] [--repeats 2] [--out FILE]
    .venv/bin/python benchmarks/performance/mstep_seeds.py --quick     # a functionality check (seconds; not a measurement)

Settings: ``wme bench pendulum-control``'s quick preset (SAC 2 x 64, 8 model episodes in parallel, the
pendulum study's 1 x 8 tanh model with the known reward), ``--steps`` M-step iterations each, evaluations
every ``--steps / 2`` (real and simulated, per seed in both variants). Each variant is run once to compile,
then timed ``--repeats`` times, the two variants alternating (best of each reported). Models and c_hat are fitted once per seed beforehand.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from machine_peak import write_result  # noqa: E402

from wme.agents.sac import init_state, make_spec  # noqa: E402
from wme.algorithms.optimization import tasks  # noqa: E402
from wme.algorithms.optimization.mstep import m_step  # noqa: E402
from wme.algorithms.optimization.mstep_seeds import m_step_seeds  # noqa: E402
from wme.bench.pendulum_control import pendulum_control_preset  # noqa: E402
from wme.envs.pendulum import generate_offline_dataset  # noqa: E402
from wme import models as wmodels  # noqa: E402
from wme.models import error_model as werr  # noqa: E402


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--quick", action="store_true", help="2 seeds, 200 steps, 1 repeat: checks the script only")
    p.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "mstep_seeds.json"))
    a = p.parse_args(argv)
    if a.quick:
        a.seeds, a.steps, a.repeats = 2, 200, 1
    base = pendulum_control_preset("quick").optimization
    cfg = dataclasses.replace(base, mstep_steps=a.steps, eval_interval=max(1, a.steps // 2),
                              learning_starts=min(base.learning_starts, a.steps // 4))
    spec = make_spec(2, *tasks.action_bounds("pendulum"), cfg.sac)
    reward_fn = tasks.known_reward_fn("pendulum")
    datas, models, ems, states, keys = [], [], [], [], []
    for s in range(a.seeds):
        d = generate_offline_dataset(seed=s, num_episodes=5)
        m, _ = wmodels.fit(jax.random.PRNGKey(s), d, dataclasses.replace(cfg.model, max_epochs=200))
        em, _ = werr.fit_error_model(jax.random.PRNGKey(100 + s), d.inputs(), werr.dataset_nll(m, d), cfg.error_model)
        datas.append(d), models.append(m), ems.append(em)
        states.append(init_state(jax.random.PRNGKey(200 + s), spec)), keys.append(jax.random.PRNGKey(300 + s))
    coefs, clips, evals = [1e-3] * a.seeds, [10.0] * a.seeds, list(range(a.seeds))
    kw = dict(termination_fn=None, reward_fn=reward_fn, uniform_warmup=True)

    def sequential():
        return [m_step(keys[i], states[i], spec, models[i], ems[i], coefs[i], datas[i], "pendulum", cfg,
                       reward_clip=clips[i], eval_seed=evals[i], **kw) for i in range(a.seeds)]

    def batched():
        return m_step_seeds(keys, states, spec, models, ems, coefs, datas, "pendulum", cfg, reward_clips=clips,
                            eval_seeds=evals, **kw)

    def scan_seconds(name, res):
        # the jitted chunks alone (model rollouts + SAC updates), without the per-seed evaluations between them
        if name == "batched":
            return sum(p["chunk_seconds"] for p in res[0].curve)
        return sum(p["chunk_seconds"] for r in res for p in r.curve)

    variants = (("sequential", sequential), ("batched", batched))
    times = {name: float("inf") for name, _ in variants}
    chunk_times = dict(times)
    results = {name: fn() for name, fn in variants}  # compiles both
    for _ in range(a.repeats):  # interleaved, so that the machine's drift hits both variants alike
        for name, fn in variants:
            t0 = time.perf_counter()
            results[name] = fn()
            times[name] = min(times[name], time.perf_counter() - t0)
            chunk_times[name] = min(chunk_times[name], scan_seconds(name, results[name]))
    for name, _ in variants:
        print(f"{name:>10}: {times[name]:7.2f} s for {a.seeds} seeds x {a.steps} iterations "
              f"({chunk_times[name]:.2f} s of it in the jitted chunks)")
    diff = max(float(np.max(np.abs(np.asarray(x) - np.asarray(y))))
               for r, q in zip(results["sequential"], results["batched"])
               for x, y in zip(jax.tree_util.tree_leaves(r.sac_state), jax.tree_util.tree_leaves(q.sac_state)))
    speedup = times["sequential"] / times["batched"]
    chunk_speedup = chunk_times["sequential"] / chunk_times["batched"]
    print(f"speed-up {speedup:.2f}x (jitted chunks alone {chunk_speedup:.2f}x); largest SAC parameter difference "
          f"{diff:.2e}")
    m = cfg.model
    write_result(a.out, {"seeds": a.seeds, "steps": a.steps, "repeats": a.repeats, "quick": a.quick,
                         "seconds": times, "chunk_seconds": chunk_times, "speedup": speedup,
                         "chunk_speedup": chunk_speedup, "max_param_abs_diff": diff,
                         "settings": f"pendulum-control quick preset: SAC {'x'.join(map(str, cfg.sac.hidden_sizes))}, "
                                     f"{cfg.num_envs} envs, {m.num_members} x {'x'.join(map(str, m.hidden_sizes))} "
                                     f"{m.activation} model, known reward"})


if __name__ == "__main__":
    main()
