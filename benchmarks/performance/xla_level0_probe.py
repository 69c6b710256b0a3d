"""The vmapped M-step's NaN at XLA's lowest LLVM optimisation level, isolated (docs/experiments.md).

The test suite compiles at ``--xla_backend_optimization_level=0`` for speed (tests/conftest.py). At that level
the M-step chunk vmapped over seeds (``wme.algorithms.optimization.mstep_seeds``) turns some of SAC's actor
parameters to NaN; at every other level, and per seed without the vmap, it stays finite. This script shows
where, in child processes (XLA's flags are per process):

1. ``find`` at level 0: Algorithm 3 for seeds 0 and 1 on a small pendulum dataset (the smoke settings of
   tests/test_optimize_seeds.py), each vmapped chunk checked; at the first chunk whose actor comes out
   non-finite, the chunk is re-run one iteration at a time from its input state to find the first failing
   iteration, and that iteration's input state is saved.
2. ``replay`` at levels 0, 1, 2 and XLA's default: that one iteration from the saved state, three ways: the
   vmapped program jitted (as the library runs it), each seed's program jitted alone, and the vmapped
   program op by op (``jax.disable_jit``). Printed: the number of non-finite entries of the new carry, and the
   seconds XLA takes to compile the vmapped program at that level (no persistent cache).

The same state gives NaN only in the jitted vmapped program at level 0; its op-by-op run and the per-seed
programs at level 0 are finite, as is every program at the other levels. The optimised HLO is the same at
every level (its sha256 is recorded per level: the flag selects LLVM's passes only), so the difference is in
XLA's CPU code generation at -O0, not in the library's arithmetic. About 4 minutes on one core (the op-by-op
runs are most of it).

    .venv/bin/python benchmarks/performance/xla_level0_probe.py [--out probe.json]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import pickle
import subprocess
import sys
import tempfile
import time

LEVELS = ("0", "1", "2", "default")


def _config():
    from wme import models as wmodels
    from wme.algorithms import optimization as O

    return O.optimization_preset("smoke", gamma=0.99, model=wmodels.pendulum_model_config(max_epochs=5),
                                 max_episode_steps=50, eval_max_episode_steps=50, divergence_factor=None,
                                 mstep_steps=60, eval_interval=30, learning_starts=10, start_states="task")


def _nonfinite(tree) -> int:
    import jax
    import numpy as np

    return sum(int((~np.isfinite(np.asarray(x))).sum()) for x in jax.tree_util.tree_leaves(tree)
               if np.issubdtype(np.asarray(x).dtype, np.floating))


def _find(state_path: str) -> dict:
    """Level 0: the first chunk and iteration whose vmapped M-step program returns a non-finite actor."""
    import jax

    from wme.algorithms.optimization import mstep_seeds as MS
    from wme.algorithms.optimization.mstep import _chunk_fn
    from wme.algorithms.optimization.seeds import optimize_seeds
    from wme.envs.pendulum import generate_offline_dataset

    found: dict = {}
    original = MS._batched_chunk_fn
    chunks = [0]

    class _Found(Exception):
        pass

    def checked(static, length):
        run = original(static, length)

        def call(carry, inp):
            out = run(carry, inp)
            chunks[0] += 1
            if _nonfinite(out[0].sac.actor_params):
                one = jax.jit(jax.vmap(_chunk_fn(static, 1)))
                c = carry
                for k in range(length):
                    new, _ = one(c, inp)
                    if _nonfinite(new):
                        with open(state_path, "wb") as f:
                            pickle.dump({"carry": jax.device_get(c), "inp": jax.device_get(inp), "static": static}, f)
                        found.update(chunk=chunks[0], chunk_length=length, iteration_in_chunk=k,
                                     global_iteration=int(jax.device_get(c.it)[0]))
                        raise _Found
                    c = new
                found.update(chunk=chunks[0], chunk_length=length, iteration_in_chunk=None)
                raise _Found
            return out
        return call

    MS._batched_chunk_fn = checked
    try:
        optimize_seeds((0, 1), generate_offline_dataset(seed=0, num_episodes=2), _config(), alphas=(0.0,),
                       task="pendulum", log=lambda m: None)
    except _Found:
        return {"nan": True, **found}
    return {"nan": False, "chunks": chunks[0]}


def _replay(state_path: str) -> dict:
    """One M-step iteration from the saved state: vmapped jit, per-seed jit, vmapped op by op."""
    import jax

    from wme.algorithms.optimization.mstep import _chunk_fn
    from wme.algorithms.optimization.mstep_seeds import tree_index

    with open(state_path, "rb") as f:
        s = pickle.load(f)
    step = _chunk_fn(s["static"], 1)
    carry, inp = s["carry"], s["inp"]
    lowered = jax.jit(jax.vmap(step)).lower(carry, inp)
    t0 = time.perf_counter()
    compiled = lowered.compile()
    res = {"compile_seconds": time.perf_counter() - t0, "vmapped_jit": _nonfinite(compiled(carry, inp)[0]),
           "optimised_hlo_sha256": hashlib.sha256(compiled.as_text().encode()).hexdigest()}
    n = jax.tree_util.tree_leaves(carry)[0].shape[0]
    res["per_seed_jit"] = [_nonfinite(jax.jit(step)(tree_index(carry, i), tree_index(inp, i))[0]) for i in range(n)]
    with jax.disable_jit():
        res["vmapped_op_by_op"] = _nonfinite(jax.vmap(step)(carry, inp)[0])
    return res


def _child(mode: str, level: str, state_path: str) -> dict:
    env = dict(os.environ)
    flags = [f for f in env.get("XLA_FLAGS", "").split() if "xla_backend_optimization_level" not in f]
    if level != "default":
        flags.append(f"--xla_backend_optimization_level={level}")
    env["XLA_FLAGS"] = " ".join(flags)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    out = subprocess.run([sys.executable, __file__, "--child", mode, "--state", state_path], env=env,
                         check=True, capture_output=True, text=True, timeout=1200)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=None, help="write the findings as JSON here")
    p.add_argument("--child", choices=("find", "replay"), default=None, help=argparse.SUPPRESS)
    p.add_argument("--state", default=None, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.child:
        print(json.dumps(_find(a.state) if a.child == "find" else _replay(a.state)))
        return 0
    with tempfile.TemporaryDirectory(prefix="wme-level0-") as tmp:
        state = os.path.join(tmp, "state.pkl")
        report = {"find_level0": _child("find", "0", state)}
        print("level 0, Algorithm 3 vmapped over seeds 0 and 1:", report["find_level0"], flush=True)
        if report["find_level0"]["nan"] and report["find_level0"]["iteration_in_chunk"] is not None:
            report["replay"] = {}
            for level in LEVELS:
                report["replay"][level] = _child("replay", level, state)
                print(f"level {level}: non-finite entries after one iteration from that state:",
                      report["replay"][level], flush=True)
    import datetime

    import jax

    from wme.bench.common import machine_info

    report.update(jax=jax.__version__, command="python " + " ".join(sys.argv),
                  date=datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%MZ"),
                  machine=machine_info())
    if a.out:
        with open(a.out, "w") as f:
            json.dump(report, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
