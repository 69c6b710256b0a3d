"""Measures Algorithm 3's wall time and peak memory against the dataset size (shown in docs/performance.md).

Cost curves of Algorithm 3 against the dataset size N (default 100k, 200k, 400k and 1M rows, D4RL's size):
wall time and peak memory of the ERM fit (per epoch), one E-step (simulation, ratio fit, weighted re-fit) and
10,000 M-step iterations, as a table, a log-log plot and fitted log-log slopes.

Data: whole episodes of ``--datasets`` (``wme.data.load``; hopper medium, expert, random, medium-expert,
medium-replay: 1.09M rows in the 200k cache) in that order, up to the last episode boundary <= N; the rows
and parts used are recorded. Settings: ``optimization_preset(--preset)``, ``alpha = --alpha``. Each (size,
phase) runs in its own subprocess (``--child``): it builds the data and the untimed prerequisites (setup),
runs the phase and prints one JSON line for the parent.

* ``erm``: ``wme.models.fit`` with the preset's model, ``epochs_per_chunk = 1`` and a patience that cannot
  stop it: a 1-epoch fit (it compiles the one-epoch chunk), then a timed ``--erm-epochs`` fit reusing it.
  s/epoch = its training loop (``FitHistory.seconds``) / epochs; the whole call and the first fit are
  recorded too. GFLOP/s: matrix products only (2 m k n each, ``flops.ensemble_fit_flops``).
* ``estep``: setup = a 1-epoch ERM model and a fresh SAC actor (the policy's quality does not change the
  cost); then ``--estep-repeats`` E-steps (``algorithm3_throughput.timed_e_step``: the whole ``opt.e_step``
  and its parts ``simulate_sac_state_actions``, ``wme.ratio.fit``, the weighted re-fit; "other" = the rest,
  e.g. the weights on the N rows), the re-fit capped at ``--refit-epochs``. The first includes compilation,
  the LAST is the measurement. The ratio fit keeps the preset's early stopping (its epochs are recorded;
  ``--ratio-epochs`` fixes them), the simulation the preset's sample count (cpu: 50,000 whatever N;
  ``--sim-samples N``: N, as the authors).
* ``mstep``: setup = 1-epoch ERM model, c_hat (1 epoch), b_hat; then ``opt.m_step`` (task=None) for
  ``--mstep-iters`` iterations in chunks of ``--chunk-iters`` (default eval_interval); as in
  ``algorithm3_throughput`` the chunks that compile or precede learning_starts are warm-up, and s per 10k
  iterations = 1e4 x median timed chunk seconds / chunk length. The whole ``m_step`` wall time (compilation,
  warm-up, the NLL of the N rows, the simulated evaluations) is recorded too.

Memory: peak RSS (``VmHWM``, /proc/self/status) during the phase: after the setup the child resets it
(``echo 5 > /proc/self/clear_refs``; ``hwm_reset`` false if that failed), so it holds the resident data, the
JAX runtime and what the phase allocates, not the setup's transients (the RSS at the phase's start is
recorded). ``ru_maxrss`` is recorded, not used: it survives fork + exec, so it is >= the parent's peak.

Output: ``--out`` (JSON: records, machine, date, command; written atomically after each record; records
there are skipped on a rerun unless ``--force``, so a killed run resumes), ``.md`` (table, slopes) and
``.png`` (log-log) beside it. Slope = least squares of log(y) on log(rows); > 1.1 = faster than linear.

    WME_DATA_DIR=/work/cache/d4rl-200k .venv/bin/python benchmarks/performance/cost_curves.py [--sizes 100000 ...]
        [--preset cpu] [--alpha 0.2] [--erm-epochs 3] [--refit-epochs 3] [--mstep-iters 10000] [--force]
    WME_DATA_DIR=/work/cache/d4rl-200k .venv/bin/python benchmarks/performance/cost_curves.py --quick   # functionality check
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import resource
import shlex
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
DEFAULT_OUT = os.path.join(HERE, "results", "cost_curves.json")
DATASETS = ["hopper-medium", "hopper-expert", "hopper-random", "hopper-medium-expert", "hopper-medium-replay"]
PHASES = ("erm", "estep", "mstep")
MARK = "COST_CURVES_RECORD "
SERIES = [("erm", "ERM fit, s/epoch", lambda r: r["seconds_per_epoch"]),
          ("estep", "E-step total", lambda r: r["repeats"][-1]["total"]),
          ("simulation", "E-step: simulation", lambda r: r["repeats"][-1].get("simulation")),
          ("ratio_fit", "E-step: ratio fit", lambda r: r["repeats"][-1].get("ratio_fit")),
          ("weighted_refit", "E-step: re-fit", lambda r: r["repeats"][-1].get("weighted_refit")),
          ("ratio_fit_per_epoch", "E-step: ratio fit, s/epoch", lambda r: r["repeats"][-1]["ratio_seconds_per_epoch"]),
          ("mstep", "M-step, s/10k it.", lambda r: r["seconds_per_10k"])]


def _status(key: str) -> int:
    with open("/proc/self/status") as f:
        return next(int(ln.split()[1]) for ln in f if ln.startswith(key + ":"))  # KiB


def _phase_start(t_start) -> dict:
    """The setup's time, RSS and peak; then the reset of the peak (VmHWM) for the phase."""
    out = {"setup_seconds": time.perf_counter() - t_start, "rss_at_start_mib": _status("VmRSS") / 1024,
           "setup_peak_mib": _status("VmHWM") / 1024, "hwm_reset": True}
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        out["hwm_reset"] = False
    return out


def build_data(size: int, names):
    """Whole episodes of ``names`` in order, stopping before the episode that would pass ``size`` rows."""
    from wme.algorithms.optimization import loop as opt_loop
    from wme.data import Dataset

    parts, used, total = [], [], 0
    for name in names:
        d, label = opt_loop._resolve_data(name)
        m = d.num_episodes
        k = int(np.searchsorted(total + np.cumsum(d.episode_lengths()), size, side="right"))
        if k:
            d = d if k == m else d.select_episodes(np.arange(k))
            parts.append(d)
            used.append({"dataset": label, "rows": d.size, "episodes": d.num_episodes})
            total += d.size
        if k < m:
            break
    if not parts:
        raise SystemExit(f"no whole episode of {names[0]} fits in {size} rows")
    return (parts[0] if len(parts) == 1 else Dataset.concatenate(parts)), used


def run_child(s: dict) -> dict:
    import dataclasses

    import jax

    import algorithm3_throughput as a3
    from wme import models as wmodels
    from wme.agents.sac import init_state, make_spec
    from wme.algorithms import optimization as opt
    from wme.algorithms.optimization import loop as opt_loop
    from wme.algorithms.optimization.penalty import penalty_scale
    from wme.envs.termination import get_termination_fn
    from wme.eval.scores import task_action_bounds
    from wme.models import error_model as werr

    t_start = time.perf_counter()
    data, used = build_data(s["size"], s["datasets"])
    over = {"alpha": s["alpha"], "refit_max_epochs": s["refit_epochs"]}
    base = opt.optimization_preset(s["preset"], **over)
    if s["sim_samples"] != "preset":
        over["num_sim_samples"] = data.size if s["sim_samples"] == "N" else int(s["sim_samples"])
    if s["ratio_epochs"]:
        over["ratio"] = dataclasses.replace(base.ratio, max_epochs=s["ratio_epochs"], patience=s["ratio_epochs"] + 1)
    cfg = opt.optimization_preset(s["preset"], **over)
    cfg = a3.with_precision(cfg, s["precision"]) if s.get("precision") else cfg
    task = opt_loop.resolve_task(None, data.metadata, used[0]["dataset"])
    term = get_termination_fn(task) if cfg.use_termination else None
    low, high = task_action_bounds(task)
    spec = make_spec(data.obs_dim, low, high, dataclasses.replace(cfg.sac, gamma=float(cfg.gamma)))
    clip = cfg.reward_clip_factor * max(float(np.max(np.abs(data.rewards))), 1e-6)
    k_model, k_init, k_c, k_phase = jax.random.split(jax.random.PRNGKey(s["seed"]), 4)
    mcfg = cfg.model
    fkw = dict(learn_reward=bool(mcfg.learn_reward), state_independent_logvar=bool(mcfg.state_independent_logvar))
    S, A = data.obs_dim, data.act_dim
    rec, phase = {}, s["phase"]

    def fit_gflops(m, h, seconds):
        return a3.bflops.gflops(a3.bflops.ensemble_fit_flops(m.num_members, m.batch_size, S, A, m.hidden_sizes,
                                epochs=h.epochs, num_train=h.num_train, num_holdout=h.num_holdout, **fkw), seconds)

    if phase == "erm":
        ecfg = dataclasses.replace(mcfg, epochs_per_chunk=1, patience=s["erm_epochs"] + 1)
        start = _phase_start(t_start)
        t0 = time.perf_counter()
        a3._block(wmodels.fit(k_model, data, ecfg, max_epochs=1)[0])
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        model, hist = wmodels.fit(k_model, data, ecfg, max_epochs=s["erm_epochs"])
        a3._block(model)
        wall = time.perf_counter() - t0
        if hist.epochs != s["erm_epochs"]:
            raise RuntimeError(f"the timed ERM fit ran {hist.epochs} epochs, not {s['erm_epochs']}")
        rec = {"first_fit_seconds_incl_compilation": first, "timed_fit_wall_seconds": wall,
               "timed_fit_train_seconds": float(hist.seconds), "epochs": int(hist.epochs),
               "seconds_per_epoch": float(hist.seconds) / hist.epochs, "num_train": hist.num_train,
               "num_holdout": hist.num_holdout, "gflops_per_second": fit_gflops(ecfg, hist, hist.seconds)}
    elif phase == "estep":
        model, _ = wmodels.fit(k_model, data, mcfg, max_epochs=1)
        actor = init_state(k_init, spec).actor_params
        a3._block(model)
        start = _phase_start(t_start)
        reps = []
        rcfg = opt.refit_model_config(cfg, model.config)
        for r in range(s["estep_repeats"]):
            es, times = a3.timed_e_step(jax.random.fold_in(k_phase, r), model, actor, spec, data,
                                        data.initial_observations, cfg, termination_fn=term, reward_clip=clip)
            ratio_epochs = len(es.ratio.history["train_loss"])
            reps.append({**times, "refit_epochs": int(es.history.epochs), "ratio_epochs": ratio_epochs,
                         "ratio_seconds_per_epoch": times["ratio_fit"] / max(ratio_epochs, 1),
                         "refit_seconds_per_epoch": times["weighted_refit"] / max(int(es.history.epochs), 1),
                         "refit_gflops_per_second": fit_gflops(rcfg, es.history, times["weighted_refit"]),
                         "num_sim_samples": es.info["num_sim_samples"], "ess_fraction": es.info["ess_fraction"],
                         "includes_compilation": r == 0})
        rec = {"repeats": reps, "measured": "the last repeat"}
    else:
        length = int(s["chunk_iters"] or cfg.eval_interval)
        warm = max(1, math.ceil(cfg.learning_starts / length))
        if s["mstep_iters"] <= warm * length:
            raise SystemExit(f"--mstep-iters {s['mstep_iters']} leaves no timed chunk after {warm} warm-up chunk(s) "
                             f"of {length} (learning_starts {cfg.learning_starts})")
        cfg = dataclasses.replace(cfg, eval_interval=length, mstep_steps=int(s["mstep_iters"]))
        model, _ = wmodels.fit(k_model, data, mcfg, max_epochs=1)
        nll = werr.dataset_nll(model, data)
        b = penalty_scale(cfg.penalty_formula, cfg.bprime, nll)
        em, _ = werr.fit_error_model(k_c, data.inputs(), nll, dataclasses.replace(cfg.error_model, max_epochs=1))
        coef = opt.penalty_coefficient(b if cfg.penalty_coef is None else float(cfg.penalty_coef), cfg.gamma,
                                       cfg.resolved_penalty_one_minus_gamma)
        sac = init_state(k_init, spec)
        a3._block((model, em, sac))
        start = _phase_start(t_start)
        t0 = time.perf_counter()
        mr = opt.m_step(k_phase, sac, spec, model, em, coef, data, None, cfg, termination_fn=term,
                        reward_clip=clip, progress=False)
        a3._block(mr.sac_state)
        wall = time.perf_counter() - t0
        secs = [p["chunk_seconds"] for p in mr.curve[warm:]]
        if any(p["updates"] != length for p in mr.curve[warm:]):
            raise RuntimeError("a timed M-step chunk did not update every iteration")
        rec = {"iterations": int(s["mstep_iters"]), "chunk_iterations": length, "warmup_chunks": warm,
               "chunk_seconds": [p["chunk_seconds"] for p in mr.curve],
               "eval_seconds": [p["eval_seconds"] for p in mr.curve],
               "seconds_per_10k": 1e4 * float(np.median(secs)) / length, "wall_seconds": wall,
               "m_step_seconds": mr.seconds, "updates_per_iteration": int(cfg.updates_per_iteration)}
    rec.update(start, size=s["size"], phase=phase, rows=data.size, episodes=data.num_episodes, parts=used,
               peak_mib=_status("VmHWM") / 1024,
               ru_maxrss_mib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
               child_seconds=time.perf_counter() - t_start, machine=a3.machine_peak.machine_info())
    return rec


def slope(xs, ys):
    pts = [(math.log(x), math.log(y)) for x, y in zip(xs, ys) if y and y > 0]
    return float(np.polyfit(*zip(*pts), 1)[0]) if len(pts) >= 2 else None


def series(res):
    """{key: (label, [rows], [seconds])} from the records, and the same for peak memory per phase."""
    recs = sorted(res["records"].values(), key=lambda r: r["rows"])
    t = {k: (lab, [r["rows"] for r in recs if r["phase"] == ph], [f(r) for r in recs if r["phase"] == ph])
         for k, lab, f in SERIES for ph in [k if k in PHASES else "estep"]}
    m = {ph: (ph, [r["rows"] for r in recs if r["phase"] == ph], [r["peak_mib"] for r in recs if r["phase"] == ph])
         for ph in PHASES}
    return t, m


def write_outputs(res, out):
    base = os.path.splitext(out)[0]
    t, m = series(res)
    res["slopes"] = {"time": {k: slope(xs, ys) for k, (_, xs, ys) in t.items()},
                     "peak_memory": {k: slope(xs, ys) for k, (_, xs, ys) in m.items()}}
    _atomic_json(res, out)
    by = {}
    for r in res["records"].values():
        by.setdefault(r["size"], {})[r["phase"]] = r
    f = lambda v, p=".2f": "-" if v is None else format(v, p)  # noqa: E731
    mem = lambda r: f"{r['peak_mib']:.0f} ({r['rss_at_start_mib']:.0f})" if r else "-"  # noqa: E731
    title = " (--quick: a FUNCTIONALITY CHECK, not a measurement)" if res["quick"] else ""
    mach = res["machine"]
    lines = [f"# Cost curves vs dataset size{title}", "",
             f"`{res['command']}` ({res['date']}; {mach.get('cpu_model')}, {mach.get('usable_cpus')} usable cpus, "
             f"jax {mach.get('jax')}). Settings: `{json.dumps(res['settings'])}`.", "",
             "Times exclude compilation (E-step: the last of the repeats; M-step: warm-up chunks excluded). Peak = "
             "VmHWM during the phase (MiB, resident data and JAX runtime included; in brackets: the RSS at its "
             "start). Rows: whole episodes of " + ", ".join(res["settings"]["datasets"]) + " in that order.", "",
             "| size | rows | ERM s/epoch | ERM peak MiB | E-step s (sim + ratio + re-fit + other) | ratio epochs | "
             "E-step peak MiB | M-step s / 10k it. | M-step peak MiB |", "|" + "---|" * 9]
    for size in sorted(by):
        e, es, ms = by[size].get("erm", {}), by[size].get("estep"), by[size].get("mstep", {})
        last = es["repeats"][-1] if es else {}
        parts = (f"{f(last.get('total'))} ({f(last.get('simulation'))} + {f(last.get('ratio_fit'))} + "
                 f"{f(last.get('weighted_refit'))} + {f(last.get('other'))})") if es else "-"
        rows = next(r["rows"] for r in by[size].values())
        lines.append(f"| {size:,} | {rows:,} | {f(e.get('seconds_per_epoch'))} | {mem(e)} | {parts} | "
                     f"{last.get('ratio_epochs', '-')} | {mem(es)} | {f(ms.get('seconds_per_10k'))} | {mem(ms)} |")
    lines += ["", "Log-log slopes (least squares of log y on log rows; 1 = linear):", ""]
    for kind, d in res["slopes"].items():
        for k, v in d.items():
            verdict = "-" if v is None else ("grows faster than linearly" if v > 1.1 else "linear or slower")
            lines.append(f"- {kind} {k}: {f(v)} ({verdict})")
    _atomic_write("\n".join(lines) + "\n", base + ".md")
    plot(t, m, base + ".png", res["quick"])
    return base + ".md", base + ".png"


def plot(t, m, path, quick):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: E402

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8))
    for ax, d, ylab in ((axes[0], t, "seconds"), (axes[1], m, "peak resident memory (MiB)")):
        for k, (lab, xs, ys) in d.items():
            pts = [(x, y) for x, y in zip(xs, ys) if y and y > 0]
            if pts:
                ax.plot(*zip(*pts), "o-" if k in PHASES else "s--", label=lab)
        allx = sorted({x for _, xs, _ in d.values() for x in xs})
        ref = next((ys for k, (_, xs, ys) in d.items() if ys and ys[0]), None)
        if allx and ref:
            ax.plot(allx, [ref[0] * x / allx[0] for x in allx], "k:", label="slope 1")
        ax.set(xscale="log", yscale="log", xlabel="rows N", ylabel=ylab)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("Cost vs dataset size" + (" (--quick: functionality check)" if quick else ""))
    fig.tight_layout()
    fig.savefig(path + ".tmp.png", dpi=120)
    plt.close(fig)
    os.replace(path + ".tmp.png", path)


def _atomic_write(text, path):
    with open(path + ".tmp", "w") as f:
        f.write(text)
    os.replace(path + ".tmp", path)


def _atomic_json(obj, path):
    _atomic_write(json.dumps(obj, indent=1, default=float), path)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", type=int, nargs="+", default=[100_000, 200_000, 400_000, 1_000_000])
    p.add_argument("--phases", nargs="+", choices=PHASES, default=list(PHASES))
    p.add_argument("--datasets", nargs="+", default=DATASETS, help="names for wme.data.load, taken in this order")
    p.add_argument("--preset", default=None, help="optimization_preset name (default cpu; --quick: smoke)")
    p.add_argument("--alpha", type=float, default=0.2)
    p.add_argument("--erm-epochs", type=int, default=None, help="timed ERM epochs (default 3; --quick: 1)")
    p.add_argument("--refit-epochs", type=int, default=None, help="E-step re-fit epochs (default 3; --quick: 1)")
    p.add_argument("--ratio-epochs", type=int, default=None, help="fix the ratio fit's epochs (default: early stop)")
    p.add_argument("--sim-samples", default="preset", help="simulated samples per E-step: preset, N or a number")
    p.add_argument("--estep-repeats", type=int, default=2, help="E-steps per size; the last is the measurement")
    p.add_argument("--mstep-iters", type=int, default=None, help="M-step iterations (default 10000; --quick: 200)")
    p.add_argument("--chunk-iters", type=int, default=None, help="M-step chunk (default eval_interval; --quick: 50)")
    p.add_argument("--precision", default=None, choices=["float32", "bf16"], help="all networks (default: preset's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help=f"JSON path; .md and .png beside it (default {DEFAULT_OUT})")
    p.add_argument("--force", action="store_true", help="rerun (size, phase) records already in --out")
    p.add_argument("--quick", action="store_true", help="functionality check: sizes 5000 10000, the smoke preset, "
                   "1 ERM / re-fit epoch, 200 M-step iterations in chunks of 50, out in a temp dir")
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        sys.path.insert(0, HERE)
        print(MARK + json.dumps(run_child(json.loads(args.child)), default=float), flush=True)
        return
    q = args.quick
    if q and args.sizes == p.get_default("sizes"):
        args.sizes = [5000, 10000]
    settings = {"preset": args.preset or ("smoke" if q else "cpu"), "alpha": args.alpha, "datasets": args.datasets,
                "erm_epochs": args.erm_epochs or (1 if q else 3), "refit_epochs": args.refit_epochs or (1 if q else 3),
                "ratio_epochs": args.ratio_epochs, "sim_samples": args.sim_samples, "estep_repeats": args.estep_repeats,
                "mstep_iters": args.mstep_iters or (200 if q else 10_000),
                "chunk_iters": args.chunk_iters or (50 if q else None), "seed": args.seed,
                **({"precision": args.precision} if args.precision else {})}
    if min(settings["erm_epochs"], settings["refit_epochs"], settings["estep_repeats"], settings["mstep_iters"]) < 1:
        p.error("epochs, repeats and iterations must be >= 1")
    if args.sim_samples not in ("preset", "N") and not args.sim_samples.isdigit():
        p.error("--sim-samples must be preset, N or a number")
    out = os.path.abspath(args.out or (os.path.join(tempfile.gettempdir(), "wme_cost_curves_quick", "cost_curves.json")
                                       if q else DEFAULT_OUT))
    os.makedirs(os.path.dirname(out), exist_ok=True)
    env = f"WME_DATA_DIR={shlex.quote(os.environ['WME_DATA_DIR'])} " if os.environ.get("WME_DATA_DIR") else ""
    res = {"records": {}}
    if os.path.exists(out) and not args.force:
        with open(out) as f:
            res = json.load(f)
        if res.get("settings") != settings:
            raise SystemExit(f"{out} holds records of other settings ({res.get('settings')}); "
                             "use --force or another --out")
    res.update(settings=settings, quick=q, command=env + " ".join(shlex.quote(a) for a in [sys.executable, *sys.argv]),
               date=datetime.datetime.now().isoformat(timespec="seconds"), machine=res.get("machine", {}))
    res["runs"] = res.get("runs", []) + [{"command": res["command"], "date": res["date"]}]  # one per (re)run
    if q:
        print("--quick: a functionality check at tiny sizes; the numbers are NOT a measurement")
    todo = [(n, ph) for n in args.sizes for ph in args.phases]
    failed = []
    for i, (n, ph) in enumerate(todo, 1):
        key = f"{n}:{ph}"
        if key in res["records"] and not args.force:
            print(f"[{i}/{len(todo)}] size {n:>8} {ph:<5} already in {out}: skipped (--force reruns it)", flush=True)
            continue
        print(f"[{i}/{len(todo)}] size {n:>8} {ph:<5} ...", end=" ", flush=True)
        t0 = time.perf_counter()
        child = json.dumps({**settings, "size": n, "phase": ph})
        cp = subprocess.run([sys.executable, os.path.abspath(__file__), "--child", child], capture_output=True,
                            text=True)
        lines = [ln for ln in cp.stdout.splitlines() if ln.startswith(MARK)]
        if cp.returncode or not lines:
            failed.append(key)
            print(f"FAILED (rc {cp.returncode}) after {time.perf_counter() - t0:.0f} s:\n{cp.stderr[-3000:]}",
                  flush=True)
            continue
        rec = json.loads(lines[-1][len(MARK):])
        res["machine"] = rec.pop("machine")
        res["records"][key] = rec
        _atomic_json(res, out)
        lab, val = next((lab, f(rec)) for k, lab, f in SERIES if k == ph)
        print(f"{rec['rows']} rows: {lab} {val:.2f} s, peak {rec['peak_mib']:.0f} MiB; child "
              f"{time.perf_counter() - t0:.0f} s", flush=True)
    if res["records"]:
        md, png = write_outputs(res, out)
        print(open(md).read())
        print(f"wrote {out}, {md}, {png}")
    if q:
        print("(--quick: a functionality check; these numbers are not a measurement)")
    if failed:
        raise SystemExit(f"failed: {failed} (rerun to retry them; finished records are kept)")


if __name__ == "__main__":
    main()
