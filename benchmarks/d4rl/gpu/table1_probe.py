"""Measures Table 1 (Algorithm 3, paper preset) on one GPU within a time budget, seeds vmapped (results go to docs/results.md when run).

Table 1 on one GPU: Algorithm 3 with the ``paper`` preset, or the largest part of it that fits a time
budget, for one dataset, both alphas and several seeds, the seeds' M-steps vmapped
(:func:`wme.algorithms.optimization.seeds.optimize_seeds`); results and timings in one JSON file.

What is scaled to fit ``--budget-s`` (default 480 s of the device's 10-minute limit) and nothing else: the
M-step length. After loading (or building) the dataset, a calibration M-step (a freshly initialised model
of the preset's architecture, 2 chunks of ``--calibration-steps`` iterations, all seeds vmapped) measures
the vmapped M-step's rate; its second chunk (compiled already) sets

    mstep_steps = min(paper's 500,000, floor(rate x mstep_share x remaining budget / (1 + alphas) / chunk) x chunk)

(1 + alphas M-steps: iteration 0's is shared by the alphas), at least one chunk. The ERM fit's epoch cap
(``--erm-max-epochs``, default the preset's) and every other setting are the preset's. The JSON records the
fraction of the paper's M-step that ran, the calibration, wall seconds per phase and per-seed scores.

    python benchmarks/d4rl/gpu/table1_probe.py [--dataset hopper-medium] [--alphas 0 0.2] [--seeds 1 2 3]
        [--budget-s 480] [--out table1_probe.json]
    python benchmarks/d4rl/gpu/table1_probe.py --tiny --out /tmp/t.json   # CPU check of the logic (smoke preset;
                                                                     # needs the smoke datasets in $WME_DATA_DIR)

``benchmarks/d4rl/gpu/table1_probe.sh`` is the device-machine entry point (installs carried wheels, then runs this).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import platform
import time

import jax
import numpy as np

PAPER_MSTEP_STEPS = 500_000


def _load_or_build(name: str, size: int, build: bool):
    from wme.data import load

    try:
        return load(name), "loaded"
    except FileNotFoundError:
        if not build:
            raise
    from wme.datasets import build_dataset

    t0 = time.perf_counter()
    build_dataset(name, size=size, progress=False)
    return load(name), f"built here ({time.perf_counter() - t0:.0f} s, size {size})"


def calibrate(data, config, seeds, task: str, steps: int) -> dict:
    """Rate of the vmapped M-step (seed-iterations per second over all seeds) on a fresh model of
    ``config.model``'s architecture and a c_hat fitted for one epoch on its NLL: the second of two chunks
    of ``steps`` iterations (the first compiles)."""
    from wme import models as wmodels
    from wme.agents.sac import init_state, make_spec
    from wme.algorithms.optimization import tasks
    from wme.algorithms.optimization.mstep_seeds import m_step_seeds
    from wme.envs.termination import get_termination_fn
    from wme.models import error_model as werr

    cfg = dataclasses.replace(config, mstep_steps=2 * steps, eval_interval=steps, eval_episodes=1,
                              sim_eval_episodes=1, learning_starts=min(config.learning_starts, steps // 2))
    low, high = tasks.action_bounds(task)
    spec = make_spec(data.obs_dim, low, high, dataclasses.replace(cfg.sac, gamma=float(cfg.gamma)))
    model = wmodels.fit(jax.random.PRNGKey(0), data, dataclasses.replace(cfg.model, max_epochs=0))[0]
    nll = werr.dataset_nll(model, data)
    em, _ = werr.fit_error_model(jax.random.PRNGKey(1), data.inputs(), nll,
                                 dataclasses.replace(cfg.error_model, max_epochs=1))
    n = len(seeds)
    clip = cfg.reward_clip_factor * max(float(np.max(np.abs(data.rewards))), 1e-6)
    res = m_step_seeds([jax.random.PRNGKey(100 + i) for i in range(n)],
                       [init_state(jax.random.PRNGKey(200 + i), spec) for i in range(n)], spec, [model] * n, [em] * n,
                       [1e-3] * n, [data] * n, task, cfg, reward_clips=[clip] * n, eval_seeds=list(range(n)),
                       termination_fn=get_termination_fn(task) if cfg.use_termination else None)
    first, second = res[0].curve[0]["chunk_seconds"], res[0].curve[1]["chunk_seconds"]
    return {"steps_per_chunk": steps, "seeds": n, "first_chunk_seconds_incl_compilation": first,
            "second_chunk_seconds": second, "seed_iterations_per_second": n * steps / second,
            "iterations_per_second_per_seed": steps / second}


def plan_mstep_steps(rate_per_seed: float, remaining_s: float, share: float, n_alphas: int, chunk: int,
                     cap: int = PAPER_MSTEP_STEPS) -> int:
    """The M-step length that fits: floor(rate x share x remaining / (1 + n_alphas) / chunk) x chunk, between
    one chunk and ``cap`` (rate_per_seed: iterations per second of the vmapped M-step, i.e. of every seed)."""
    fit = rate_per_seed * share * max(remaining_s, 0.0) / (1 + n_alphas)
    return int(min(cap, max(chunk, (fit // chunk) * chunk)))


def _device() -> dict:
    d = jax.devices()[0]
    return {"backend": jax.default_backend(), "device": str(d), "device_kind": getattr(d, "device_kind", None),
            "jax": jax.__version__, "host": platform.node(), "cpu_count": os.cpu_count()}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset", default="hopper-medium")
    p.add_argument("--size", type=int, default=200_000, help="rows, if the dataset must be built here")
    p.add_argument("--alphas", type=float, nargs="+", default=[0.0, 0.2])
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    p.add_argument("--preset", default="paper")
    p.add_argument("--budget-s", type=float, default=480.0, help="wall seconds the whole probe should take")
    p.add_argument("--mstep-share", type=float, default=0.6,
                   help="share of the budget left after calibration given to the M-steps (the rest: model stages, "
                        "evaluations)")
    p.add_argument("--mstep-steps", type=int, default=None, help="fix the M-step length (skips the calibration)")
    p.add_argument("--calibration-steps", type=int, default=2000)
    p.add_argument("--erm-max-epochs", type=int, default=None, help="cap the ERM fit's epochs (default: the preset's)")
    p.add_argument("--tiny", action="store_true",
                   help="CPU check of the script: smoke preset, seeds 0 1, 60-iteration M-steps, no building")
    p.add_argument("--calibrate", action="store_true", help="with --tiny: calibrate and plan the M-steps anyway")
    p.add_argument("--out", default="table1_probe.json")
    a = p.parse_args(argv)
    t_start = time.perf_counter()
    from wme.algorithms.optimization import optimization_preset
    from wme.algorithms.optimization.seeds import optimize_seeds
    from wme.algorithms.optimization.tasks import resolve_task
    from wme.jsonio import write_json_atomic

    if a.tiny:
        a.preset, a.seeds = "smoke", [0, 1]
        a.mstep_steps = None if a.calibrate else 60
    cfg = optimization_preset(a.preset)
    if a.erm_max_epochs is not None:
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, max_epochs=int(a.erm_max_epochs)))
    data, how = _load_or_build(a.dataset, a.size, build=not a.tiny)
    task = resolve_task(None, data.metadata, a.dataset)
    print(f"{a.dataset}: {data.size} rows ({how}); device {_device()['device']}", flush=True)
    record = {"script": "benchmarks/d4rl/gpu/table1_probe.py", "argv": list(argv) if argv is not None else None,
              "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
              "machine": _device(), "dataset": a.dataset, "dataset_rows": int(data.size), "dataset_source": how,
              "preset": a.preset, "alphas": a.alphas, "seeds": a.seeds, "budget_s": a.budget_s}
    chunk = int(cfg.eval_interval)
    if a.mstep_steps is None:
        cal = calibrate(data, cfg, a.seeds, task, a.calibration_steps)
        remaining = a.budget_s - (time.perf_counter() - t_start)
        steps = plan_mstep_steps(cal["iterations_per_second_per_seed"], remaining, a.mstep_share, len(a.alphas), chunk)
        record["calibration"] = dict(cal, remaining_budget_s=remaining)
        print(f"calibration: {cal['iterations_per_second_per_seed']:.0f} iterations/s per seed "
              f"({len(a.seeds)} seeds vmapped); M-steps of {steps} iterations", flush=True)
    else:
        steps = int(a.mstep_steps)
    cfg = dataclasses.replace(cfg, mstep_steps=steps, eval_interval=min(chunk, steps),
                              learning_starts=min(cfg.learning_starts, steps // 2))
    record.update(mstep_steps=steps, paper_fraction_of_mstep=steps / PAPER_MSTEP_STEPS, config=cfg.to_dict())
    t0 = time.perf_counter()
    res = optimize_seeds(a.seeds, data, cfg, alphas=a.alphas, task=task)
    record["seconds_algorithm3"] = time.perf_counter() - t0
    record["timings"] = {"iteration0": res["timings"], **{al: v["timings"] for al, v in res["alphas"].items()}}
    table = {}
    for al, v in res["alphas"].items():
        scores = [s["normalized_score"] if s["normalized_score"] is not None else s["return_mean"]
                  for s in v["summaries"]]
        table[al] = {"per_seed": dict(zip(map(str, a.seeds), scores)), "mean": float(np.mean(scores)),
                     "std": float(np.std(scores, ddof=1)) if len(scores) > 1 else 0.0}
    if len(a.alphas) > 1:
        for al in list(res["alphas"])[1:]:
            diff = [table[al]["per_seed"][str(s)] - table[f"{a.alphas[0]:g}"]["per_seed"][str(s)] for s in a.seeds]
            table[al]["paired_difference_to_first_alpha"] = {"per_seed": diff, "mean": float(np.mean(diff))}
    record["scores"] = table
    record["summaries"] = res["alphas"]
    record["seconds_total"] = time.perf_counter() - t_start
    write_json_atomic(a.out, json.loads(json.dumps(record, default=float)))
    for al, t in table.items():
        print(f"alpha {al}: {t['mean']:.2f} +- {t['std']:.2f}  per seed {t['per_seed']}")
    print(f"wrote {a.out} ({record['seconds_total']:.0f} s)")
    return record


if __name__ == "__main__":
    main()
