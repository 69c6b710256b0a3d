"""Measures Algorithm 3's throughput: the M-step's SAC updates/s with model rollouts, and one E-step (shown in docs/performance.md).

Algorithm 3 (SPEC 3.6) throughput: the M-step's fused model-rollout + SAC loop and one E-step.

For an optimisation preset (``wme.algorithms.optimization.optimization_preset``) on an offline
dataset (``wme.data.load``), with the library's own entry points and nothing re-implemented:

1. ERM fit ``wme.models.fit(key, data, preset.model)`` (theta_1, iteration 0 of ``optimize``),
   timed; then c_hat (``wme.models.error_model.fit_error_model`` on the per-sample NLL) and b_hat
   with unit weights, timed separately (they only supply the M-step's penalised reward).
2. M-step: ``m_step`` itself with ``task=None`` (no real-environment evaluation), the preset's
   settings except ``mstep_steps`` / ``eval_interval``, which set the number and length of its
   jitted chunks (the same ``_chunk_fn(_static_for(...), length)`` that ``optimize`` runs: one
   iteration = ``num_envs`` model steps + ``updates_per_iteration`` SAC updates on minibatches
   half offline, half rollout buffer). Chunks that compile the function or contain iterations
   before ``learning_starts`` are warm-up; the timed chunks are the rest, each timed as m_step
   times it (``chunk_seconds``: the chunk call plus fetching its statistics; the simulated-return
   evaluation between chunks is excluded). Reported: SAC gradient steps/s, iterations/s, ms per
   iteration, model transitions/s (best and median over the timed chunks).
3. E-step: ``e_step(...)`` from the ERM model with the policy left by step 2: simulation of
   d^pi_theta, density-ratio fit, weighted warm-started re-fit. Its wall time is reported with a
   breakdown measured by timing wrappers around the three calls e_step makes
   (``simulate_sac_state_actions``, ``wme.ratio.fit``, ``wme.models.fit``). The first repeat
   includes compilation, as in a real run (the paper runs one E-step).
4. Matmul throughput (``benchmarks/performance/flops.py``; matrix products only, float32) in GFLOP/s and as a
   fraction of the machine's float32 peak (``benchmarks/performance/results/machine_peak.json`` via ``--peak``, else
   a quick in-process estimate):
   - M-step chunk: length * upi * sac_update(B) + rows * (Fa + E F_model + F_err)(1 row), where
     sac_update = 4 Fa - Fa1 + 2 (6 Fc - Fc1) (``flops.sac_update_flops``) and rows = the model transitions
     the chunk computes (num_envs per iteration in episodes mode; branch_batch_size * branch_horizon per
     rollout round in branched mode): the actor's action, ALL E ensemble members forward, c_hat forward.
   - ERM fit: epochs * (steps_per_epoch * E (3 F - F1) + E F(holdout)) + E F(holdout)
     (``flops.ensemble_fit_flops``); its time includes compilation, so its rate is a lower bound.
   - E-step weighted re-fit: the same formula with the re-fit's epochs and rows. The simulation, the
     ratio fit, c_hat and b_hat are not counted.

    WME_DATA_DIR=... .venv/bin/python benchmarks/performance/algorithm3_throughput.py [--preset cpu]
        [--dataset hopper-medium] [--max-rows 50000] [--chunk-iters N] [--chunks 3]
    WME_DATA_DIR=... .venv/bin/python benchmarks/performance/algorithm3_throughput.py --quick   # functionality check
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import shlex
import sys
import time

import jax
import numpy as np

from wme import models as wmodels
from wme.agents.sac import init_state, make_spec
from wme.algorithms import optimization as opt
from wme.algorithms.optimization import estep as opt_estep
from wme.algorithms.optimization import loop as opt_loop
from wme.algorithms.optimization.penalty import penalty_scale
from wme.eval.scores import task_action_bounds
from wme.envs.termination import get_termination_fn
from wme.models import error_model as werr

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import flops as bflops  # noqa: E402  (benchmarks/performance/flops.py)
import machine_peak  # noqa: E402  (benchmarks/performance/machine_peak.py)


def subsample_episodes(data, max_rows: int, seed: int):
    """Whole episodes of ``data`` in a random order (numpy Generator(seed)) while their total rows
    stay <= max_rows (at least one episode). Returns ``data`` itself when it already fits."""
    if max_rows is None or data.size <= max_rows:
        return data
    if max_rows < 2:
        raise ValueError(f"--max-rows must be >= 2, got {max_rows}")
    order = np.random.default_rng(seed).permutation(data.num_episodes)
    lengths = data.episode_lengths()[order]
    keep = order[np.cumsum(lengths) <= max_rows]
    if keep.size == 0:
        keep = order[:1]
    return data.select_episodes(keep)


def _block(out):
    for leaf in jax.tree_util.tree_leaves(out):
        if isinstance(leaf, jax.Array):
            leaf.block_until_ready()
    return out


class _TimedModule:
    """Stands in for a module inside wme.algorithms.optimization.estep: every attribute is the module's,
    except ``name``, which is wrapped to add its wall time (until its outputs are ready) to ``times``."""

    def __init__(self, module, name, times, label):
        self._module, self._name = module, name
        self._fn = _timed(getattr(module, name), times, label)

    def __getattr__(self, attr):
        return self._fn if attr == self._name else getattr(self._module, attr)


def _timed(fn, times, label):
    def wrapper(*a, **kw):
        t0 = time.perf_counter()
        out = _block(fn(*a, **kw))
        times[label] = times.get(label, 0.0) + time.perf_counter() - t0
        return out

    return wrapper


def timed_e_step(*args, **kwargs):
    """``opt.e_step(*args, **kwargs)`` with its wall time and the time of its three parts."""
    times: dict = {}
    saved = (opt_estep.simulate_sac_state_actions, opt_estep.wratio, opt_estep.wmodels)
    opt_estep.simulate_sac_state_actions = _timed(saved[0], times, "simulation")
    opt_estep.wratio = _TimedModule(saved[1], "fit", times, "ratio_fit")
    opt_estep.wmodels = _TimedModule(saved[2], "fit", times, "weighted_refit")
    try:
        t0 = time.perf_counter()
        res = opt.e_step(*args, **kwargs)
        _block(res.model)
        times["total"] = time.perf_counter() - t0
    finally:
        opt_estep.simulate_sac_state_actions, opt_estep.wratio, opt_estep.wmodels = saved
    times["other"] = times["total"] - sum(times.get(k, 0.0) for k in ("simulation", "ratio_fit", "weighted_refit"))
    return res, times


def with_precision(cfg, precision: str):
    """``cfg`` with ``precision`` on the ensemble, c_hat, the density-ratio MLP and SAC."""
    return dataclasses.replace(
        cfg, model=dataclasses.replace(cfg.model, precision=precision),
        error_model=dataclasses.replace(cfg.error_model, precision=precision),
        ratio=dataclasses.replace(cfg.ratio, precision=precision),
        sac=dataclasses.replace(cfg.sac, precision=precision))


def time_rollout_round(key, model, spec, actor_params, data, cfg, termination_fn, repeats: int) -> dict:
    """Wall time of one branched rollout round as the M-step runs it: ``branch_batch_size`` start states
    drawn from the data, ``branch_horizon`` steps of (SAC policy, ensemble) each, jitted; the first call
    compiles, the best and median of ``repeats`` later calls are reported."""
    from wme.agents.sac import make_policy
    from wme.rollout import branched_rollout

    obs = jax.numpy.asarray(data.observations)
    n, h = int(cfg.branch_batch_size), int(cfg.branch_horizon)

    @jax.jit
    def one_round(params, actor, k):
        k_s, k_r = jax.random.split(k)
        starts = obs[jax.random.randint(k_s, (n,), 0, obs.shape[0])]
        ro = branched_rollout(k_r, wmodels.make_step_fn(model.replace(params=params)), make_policy(spec, actor),
                              starts, horizon=h, termination_fn=termination_fn)
        return ro.next_obs, ro.rewards

    t0 = time.perf_counter()
    _block(one_round(model.params, actor_params, key))
    first = time.perf_counter() - t0
    secs = []
    for r in range(repeats):
        t0 = time.perf_counter()
        _block(one_round(model.params, actor_params, jax.random.fold_in(key, r + 1)))
        secs.append(time.perf_counter() - t0)
    return {"model_steps": n * h, "start_states": n, "horizon": h, "first_call_seconds_incl_compilation": first,
            "seconds_best": min(secs), "seconds_median": float(np.median(secs)),
            "model_steps_per_second_best": n * h / min(secs)}


def command_line() -> str:
    env = f"WME_DATA_DIR={shlex.quote(os.environ['WME_DATA_DIR'])} " if os.environ.get("WME_DATA_DIR") else ""
    return env + " ".join(shlex.quote(a) for a in [sys.executable, *sys.argv])


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="cpu", choices=sorted(opt.PRESETS), help="optimization_preset name")
    p.add_argument("--dataset", default="hopper-medium", help="name or path for wme.data.load")
    p.add_argument("--max-rows", type=int, default=None,
                   help="keep random whole episodes with at most this many rows in total (default: all rows)")
    p.add_argument("--chunk-iters", type=int, default=None,
                   help="M-step iterations per jitted chunk (default: the preset's eval_interval)")
    p.add_argument("--chunks", type=int, default=3, help="timed M-step chunks (after the warm-up chunks)")
    p.add_argument("--alpha", type=float, default=0.2,
                   help="the E-step weight power (default 0.2: alpha = 0 skips the E-step, so it has nothing to time)")
    p.add_argument("--estep-repeats", type=int, default=1,
                   help="E-steps timed (the first includes compilation; later ones reuse the compiled code)")
    p.add_argument("--mopo", action="store_true",
                   help="the MOPO settings of the peers' comparison table: 7 x (4 x 200) ensemble with batch 256 "
                        "(mopo_model_config), branched rollouts of 50,000 x 5 steps every 1,000 iterations into a "
                        "1.25M-row buffer (5 rounds, MOPO's model_retain_epochs), "
                        "chunks of 1,000 iterations (the preset's SAC: 2 x 256, batch 256)")
    p.add_argument("--precision", default=None, choices=["float32", "bf16"],
                   help="matmul precision of the ensemble, c_hat, the ratio MLP and SAC (default: the preset's)")
    p.add_argument("--rollout-repeats", type=int, default=3,
                   help="timed rounds of branch_batch_size x branch_horizon model steps (after a compiling one)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, help="also write the results to this JSON file")
    p.add_argument("--peak", default=machine_peak.DEFAULT_OUT,
                   help="machine_peak.py JSON with the float32 peak (if missing: a quick in-process estimate)")
    p.add_argument("--quick", action="store_true",
                   help="functionality check: --preset smoke --chunks 1, and --max-rows 2000 --chunk-iters 20 "
                        "unless given; the numbers are not a measurement")
    args = p.parse_args()
    if args.quick:
        args.preset, args.chunks = "smoke", 1
        args.max_rows = args.max_rows or 2000
        args.chunk_iters = args.chunk_iters or 20
    if args.chunks < 1 or args.estep_repeats < 1:
        p.error("--chunks and --estep-repeats must be >= 1")
    if args.chunk_iters is not None and args.chunk_iters < 1:
        p.error("--chunk-iters must be >= 1")

    if args.alpha <= 0:
        raise SystemExit("--alpha must be > 0: alpha = 0 keeps the ERM model and runs no E-step to time")
    over = {"alpha": args.alpha}
    if args.mopo:
        over.update(model=wmodels.mopo_model_config(max_epochs=opt.optimization_preset(args.preset).model.max_epochs),
                    rollout_mode="branched", branch_every=1000, buffer_size=1_250_000, halt_factor=None)
        args.chunk_iters = args.chunk_iters or 1000
    base = opt.optimization_preset(args.preset, **over)
    if args.precision:
        base = with_precision(base, args.precision)
    full, name = opt_loop._resolve_data(args.dataset)
    data = subsample_episodes(full, args.max_rows, args.seed)
    task = opt_loop.resolve_task(None, data.metadata, name)
    termination_fn = get_termination_fn(task) if base.use_termination else None
    low, high = task_action_bounds(task)
    spec = make_spec(data.obs_dim, low, high, dataclasses.replace(base.sac, gamma=float(base.gamma)))
    reward_clip = base.reward_clip_factor * max(float(np.max(np.abs(data.rewards))), 1e-6)
    init_obs = data.initial_observations

    # M-step chunking: the preset's static settings (same compiled chunk function as optimize),
    # warm-up chunks = the compiling one and any that contain iterations before learning_starts.
    length = int(args.chunk_iters or base.eval_interval)
    warm = max(1, math.ceil(base.learning_starts / length))
    cfg = dataclasses.replace(base, eval_interval=length, mstep_steps=(warm + args.chunks) * length)

    k_model, k_c, k_init, k_m, k_e = jax.random.split(jax.random.PRNGKey(args.seed), 5)

    # ---- 1. ERM fit, c_hat, b_hat (iteration 0 of optimize)
    t0 = time.perf_counter()
    model, hist = wmodels.fit(k_model, data, cfg.model)
    _block(model)
    erm_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    nll = werr.dataset_nll(model, data)
    h_min = werr.h_hat_min(nll)
    b = penalty_scale(cfg.penalty_formula, cfg.bprime, nll)
    em, einfo = werr.fit_error_model(k_c, data.inputs(), nll, cfg.error_model)
    _block(em)
    err_s = time.perf_counter() - t0
    coef = opt.penalty_coefficient(b if cfg.penalty_coef is None else float(cfg.penalty_coef), cfg.gamma,
                                   cfg.resolved_penalty_one_minus_gamma)

    # ---- 2. M-step chunks
    mr = opt.m_step(k_m, init_state(k_init, spec), spec, model, em, coef, data, None, cfg,
                    termination_fn=termination_fn, reward_clip=reward_clip, progress=False)
    timed = mr.curve[warm:]
    full_updates = [pt["updates"] == length for pt in timed]
    if not all(full_updates):
        raise RuntimeError(f"timed chunks did not update every iteration: {[pt['updates'] for pt in timed]}")
    upi = int(cfg.updates_per_iteration)
    secs = np.array([pt["chunk_seconds"] for pt in timed])
    trans = np.array([pt["transitions"] for pt in timed])
    best, med = float(secs.min()), float(np.median(secs))
    mstep = {
        "chunk_iterations": length, "warmup_chunks": warm, "timed_chunks": len(timed),
        "warmup_chunk_seconds": [pt["chunk_seconds"] for pt in mr.curve[:warm]],
        "chunk_seconds": secs.tolist(),
        "sac_steps_per_second_best": length * upi / best, "sac_steps_per_second_median": length * upi / med,
        "iterations_per_second_best": length / best, "ms_per_iteration_best": 1e3 * best / length,
        "ms_per_iteration_median": 1e3 * med / length,
        "model_transitions_per_second_median": float(np.median(trans / secs)),
        "updates_per_iteration": upi, "sac_batch": int(spec.config.batch_size),
        "rollout_mode": cfg.rollout_mode, "num_envs": int(cfg.num_envs),
        "projected_mstep_seconds": base.mstep_steps * med / length,
    }

    # ---- 2b. one rollout round of branch_batch_size x branch_horizon model steps (the M-step's policy)
    rollout_round = time_rollout_round(jax.random.fold_in(k_m, 7), model, spec, mr.sac_state.actor_params, data, cfg,
                                       termination_fn, args.rollout_repeats)

    # ---- 3. E-step from the ERM model with the M-step's policy
    esteps = []
    for r in range(args.estep_repeats):
        es, times = timed_e_step(jax.random.fold_in(k_e, r), model, mr.sac_state.actor_params, spec, data, init_obs,
                                 cfg, termination_fn=termination_fn, reward_clip=reward_clip)
        esteps.append({**times, "refit_epochs": int(es.history.epochs), "ess_fraction": es.info["ess_fraction"],
                       "num_sim_samples": es.info["num_sim_samples"], "_history": es.history})

    # ---- 4. matmul FLOPs and the fraction of the machine's float32 peak
    S, A = int(data.obs_dim), int(spec.action_dim)
    mcfg = cfg.model
    mkw = dict(learn_reward=bool(mcfg.learn_reward), state_independent_logvar=bool(mcfg.state_independent_logvar))
    chunk_flops = []
    for j in range(len(timed)):
        rows = bflops.mstep_rows_in_chunk(cfg.rollout_mode, (warm + j) * length, length, num_envs=cfg.num_envs,
                                          branch_every=cfg.branch_every, branch_batch_size=cfg.branch_batch_size,
                                          branch_horizon=cfg.branch_horizon)
        chunk_flops.append(bflops.mstep_chunk_flops(
            length=length, updates_per_iteration=upi, sac_batch=int(spec.config.batch_size), rows=rows, obs_dim=S,
            act_dim=A, sac_hidden=spec.config.hidden_sizes, model_members=mcfg.num_members,
            model_hidden=mcfg.hidden_sizes, error_hidden=cfg.error_model.hidden_sizes, **mkw))
    chunk_gflops = [bflops.gflops(f["total"], t) for f, t in zip(chunk_flops, secs)]
    erm_flops = bflops.ensemble_fit_flops(mcfg.num_members, mcfg.batch_size, S, A, mcfg.hidden_sizes,
                                          epochs=hist.epochs, num_train=hist.num_train,
                                          num_holdout=hist.num_holdout, **mkw)
    rcfg = opt_estep.refit_model_config(cfg, model.config)
    for e in esteps:
        h = e.pop("_history")
        e["refit_flops"] = bflops.ensemble_fit_flops(rcfg.num_members, rcfg.batch_size, S, A, rcfg.hidden_sizes,
                                                     epochs=h.epochs, num_train=h.num_train,
                                                     num_holdout=h.num_holdout, **mkw)
        e["refit_gflops"] = (bflops.gflops(e["refit_flops"], e["weighted_refit"])
                             if e.get("weighted_refit") else None)
    peak, peak_source, _ = machine_peak.resolve_peak("float32", args.peak)
    flops_res = {
        "counted": "matrix products only (2 m k n each), float32; see benchmarks/performance/flops.py",
        "sac_update": chunk_flops[0]["sac_update_each"],
        "mstep_chunk_flops": [f["total"] for f in chunk_flops],
        "mstep_chunk_model_transition_flops": [f["model_transitions"] for f in chunk_flops],
        "mstep_gflops_best": max(chunk_gflops), "mstep_gflops_median": float(np.median(chunk_gflops)),
        "erm_fit_flops": erm_flops, "erm_fit_gflops_incl_compilation": bflops.gflops(erm_flops, erm_s),
        "peak_float32_gflops": peak, "peak_source": peak_source,
        "mstep_fraction_of_peak_best": max(chunk_gflops) / peak,
        "mstep_fraction_of_peak_median": float(np.median(chunk_gflops)) / peak,
        "erm_fit_fraction_of_peak_incl_compilation": bflops.gflops(erm_flops, erm_s) / peak,
    }

    dev = jax.devices()[0]
    res = {
        "device": f"{dev.platform} ({getattr(dev, 'device_kind', '')}; host {platform.processor() or platform.machine()}, "
                  f"{os.cpu_count()} cpus)",
        "jax": jax.__version__, "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "preset": args.preset, "alpha": float(cfg.alpha), "dataset": name, "task": task,
        "rows": data.size, "rows_full": full.size, "episodes": data.num_episodes,
        "erm_fit": {"seconds": erm_s, "epochs": int(hist.epochs), "max_epochs": int(cfg.model.max_epochs),
                    "members": int(cfg.model.num_members), "hidden": list(cfg.model.hidden_sizes)},
        "error_model_and_bhat": {"seconds": err_s, "epochs": int(einfo.epochs), "b_hat": float(b), "h_min": h_min},
        "precision": cfg.model.precision, "mopo_settings": bool(args.mopo),
        "mstep": mstep, "rollout_round": rollout_round, "estep": esteps, "flops": flops_res, "command": command_line(),
    }

    m = mstep
    print(f"device: {res['device']}, jax {jax.__version__}")
    print(f"preset: {args.preset}{' with MOPO settings' if args.mopo else ''} (alpha {cfg.alpha}, precision "
          f"{cfg.model.precision})  dataset: {name} ({task}), {data.size} rows / "
          f"{data.num_episodes} episodes (of {full.size} rows)")
    print(f"ERM fit        : {erm_s:8.2f} s  ({hist.epochs}/{cfg.model.max_epochs} epochs, "
          f"{cfg.model.num_members} x {list(cfg.model.hidden_sizes)}, incl. compilation)")
    print(f"c_hat + b_hat  : {err_s:8.2f} s  ({einfo.epochs} epochs; b_hat {b:.4g})")
    print(f"M-step         : {m['timed_chunks']} chunks x {length} iterations timed after {warm} warm-up chunk(s) "
          f"({', '.join(f'{s:.2f}' for s in m['warmup_chunk_seconds'])} s); {cfg.rollout_mode} rollouts, "
          f"{cfg.num_envs} env(s), {upi} update(s)/iteration, SAC batch {spec.config.batch_size}")
    print(f"  SAC steps/s incl. rollouts: best {m['sac_steps_per_second_best']:9.1f}   "
          f"median {m['sac_steps_per_second_median']:9.1f}")
    print(f"  ms / iteration            : best {m['ms_per_iteration_best']:9.3f}   "
          f"median {m['ms_per_iteration_median']:9.3f}")
    print(f"  model transitions/s       : median {m['model_transitions_per_second_median']:9.1f}")
    print(f"  => one M-step of {base.mstep_steps} iterations: ~{m['projected_mstep_seconds']:.0f} s "
          "(chunks only, without evaluations)")
    rr = rollout_round
    print(f"rollout round  : {rr['start_states']} x {rr['horizon']} = {rr['model_steps']} model steps: best "
          f"{rr['seconds_best']:.3f} s, median {rr['seconds_median']:.3f} s "
          f"({rr['model_steps_per_second_best']:,.0f} steps/s; first call {rr['first_call_seconds_incl_compilation']:.2f} s)")
    for r, e in enumerate(esteps):
        tag = "incl. compilation" if r == 0 else "compiled"
        print(f"E-step #{r}      : {e['total']:8.2f} s  ({tag}) = simulation {e.get('simulation', 0.0):.2f} "
              f"({e['num_sim_samples']} samples) + ratio fit {e.get('ratio_fit', 0.0):.2f} + weighted re-fit "
              f"{e.get('weighted_refit', 0.0):.2f} ({e['refit_epochs']} epochs) + other {e['other']:.2f}; "
              f"ESS {e['ess_fraction']:.3f}")
    fr = flops_res
    print(f"matmul FLOPs (benchmarks/performance/flops.py; products only): SAC update {fr['sac_update'] / 1e9:.4f} GFLOP, "
          f"M-step chunk {fr['mstep_chunk_flops'][0] / 1e9:.2f} GFLOP (of which model transitions "
          f"{fr['mstep_chunk_model_transition_flops'][0] / 1e9:.3f}), ERM fit {erm_flops / 1e9:.1f} GFLOP")
    print(f"peak: {peak_source}")
    print(f"  M-step GFLOP/s            : best {fr['mstep_gflops_best']:9.2f} ({100 * fr['mstep_fraction_of_peak_best']:.1f} % "
          f"of peak)   median {fr['mstep_gflops_median']:9.2f} ({100 * fr['mstep_fraction_of_peak_median']:.1f} %)")
    print(f"  ERM fit GFLOP/s           : {fr['erm_fit_gflops_incl_compilation']:9.2f} "
          f"({100 * fr['erm_fit_fraction_of_peak_incl_compilation']:.1f} % of peak; incl. compilation)")
    for r, e in enumerate(esteps):
        if e.get("refit_gflops"):
            print(f"  E-step #{r} re-fit GFLOP/s : {e['refit_gflops']:9.2f} ({100 * e['refit_gflops'] / peak:.1f} % of "
                  f"peak; {e['refit_flops'] / 1e9:.1f} GFLOP{', incl. compilation' if r == 0 else ''})")
    if args.quick:
        print("(--quick: a functionality check; these numbers are not a measurement)")
    print(f"command: {res['command']}")
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2, default=float)


if __name__ == "__main__":
    main()
