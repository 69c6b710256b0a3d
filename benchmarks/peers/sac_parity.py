"""Measures wme's SAC against Stable-Baselines3's on MuJoCo: returns and environment steps per second (shown in docs/results.md, peers).

SAC parity: wme's SAC and Stable-Baselines3's SAC side by side on gymnasium MuJoCo tasks.

Both implementations get the same settings: hidden sizes (actor and each of the twin
critics), batch size, learning rates (3e-4 for actor, critics and the entropy
temperature), tau 0.005, gamma 0.99, automatic entropy tuning with target -|A| and
initial temperature 1, ``learning_starts`` uniform-random steps, then ``update_every``
environment steps followed by ``update_every`` gradient steps (update ratio 1;
SB3: ``train_freq=update_every, gradient_steps=update_every``), and the same number of
environment steps. Evaluation is identical for both: every ``eval_every`` steps, the
deterministic policy for ``eval_episodes`` episodes in a fresh environment reset with
seeds ``10_000 + seed + i`` (wme's ``run_episodes``).

Each (implementation, env, seed) cell runs in its own process pinned to one CPU thread
(XLA and torch), and writes ``cells/<impl>-<env>-seed<s>.json``; re-running skips
finished cells. The report (``report.json``, ``report.md``, ``curves.png``) gives per env
and implementation: final and best evaluated return (mean +- std over seeds) and
environment steps per second of training (evaluation time excluded).

    pip install -c constraints.txt -e ".[bench]"     # stable-baselines3 + torch (CPU)
    python benchmarks/peers/sac_parity.py --out /work/runs/sac-parity --workers 2
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import subprocess
import sys
import time
from pathlib import Path

SINGLE_THREAD_ENV = {
    "XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1",
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
}


def cell_name(impl: str, env_id: str, seed: int) -> str:
    return f"{impl}-{env_id}-seed{seed}"


def _evaluate(act, env_id: str, episodes: int, seed: int) -> dict:
    import gymnasium as gym

    from wme.eval.returns import run_episodes

    env = gym.make(env_id, max_episode_steps=1000)
    try:
        return run_episodes(env, lambda obs, i, t: act(obs), episodes, 10_000 + seed)
    finally:
        env.close()


def _wme_config(args, env_id: str, seed: int, **over):
    """wme's OnlineConfig with the shared settings (``over`` replaces budget / evaluation fields)."""
    from wme.agents.sac import SACConfig
    from wme.agents.sac.online import OnlineConfig

    kw = dict(env_id=env_id, total_steps=args.steps, learning_starts=args.learning_starts,
              update_every=args.update_every, eval_every=args.eval_every, eval_episodes=args.eval_episodes,
              seed=seed, sac=SACConfig(hidden_sizes=tuple(args.hidden), batch_size=args.batch))
    kw.update(over)
    return OnlineConfig(**kw)


def _sb3_model(args, env, seed: int, buffer_size: int):
    """Stable-Baselines3's SAC with the shared settings, on one CPU thread."""
    import torch
    from stable_baselines3 import SAC

    torch.set_num_threads(1)
    return SAC("MlpPolicy", env, learning_rate=3e-4, buffer_size=buffer_size, learning_starts=args.learning_starts,
               batch_size=args.batch, tau=0.005, gamma=0.99, train_freq=args.update_every,
               gradient_steps=args.update_every, ent_coef="auto_1.0", target_entropy="auto",
               policy_kwargs=dict(net_arch=list(args.hidden)), seed=seed, device="cpu", verbose=0)


def run_wme(args, env_id: str, seed: int, out: Path) -> dict:
    from wme.agents.sac.online import train_online

    cfg = _wme_config(args, env_id, seed)
    run_dir = out / "runs" / cell_name("wme", env_id, seed)
    summary = train_online(cfg, str(run_dir), progress=False)
    with open(run_dir / "metrics.jsonl") as f:
        rows = [json.loads(line) for line in f if line.strip()]
    curve = [{"step": r["step"], "return": r["eval_return"], "std": r["eval_return_std"]} for r in rows]
    eval_s = sum(r.get("eval_time_s", 0.0) for r in rows)
    return {"curve": curve, "wall_s": summary["wall_time_s"], "train_s": summary["wall_time_s"] - eval_s,
            "run_dir": str(run_dir)}


def run_sb3(args, env_id: str, seed: int, out: Path) -> dict:
    import gymnasium as gym
    import numpy as np
    import stable_baselines3
    import torch

    env = gym.make(env_id, max_episode_steps=1000)
    model = _sb3_model(args, env, seed, args.steps)

    def act(obs):
        return model.predict(np.asarray(obs, np.float32), deterministic=True)[0]

    curve, train_s = [], 0.0
    t0 = time.perf_counter()
    ev = _evaluate(act, env_id, args.eval_episodes, seed)
    curve.append({"step": 0, "return": ev["mean"], "std": ev["std"]})
    done = 0
    while done < args.steps:
        n = min(args.eval_every, args.steps - done)
        t = time.perf_counter()
        model.learn(n, reset_num_timesteps=(done == 0), progress_bar=False)
        train_s += time.perf_counter() - t
        done += n
        ev = _evaluate(act, env_id, args.eval_episodes, seed)
        curve.append({"step": done, "return": ev["mean"], "std": ev["std"]})
    return {"curve": curve, "wall_s": time.perf_counter() - t0, "train_s": train_s,
            "versions": {"stable_baselines3": stable_baselines3.__version__, "torch": torch.__version__}}


RUNNERS = {"wme": run_wme, "sb3": run_sb3}


def run_cell(args, impl: str, env_id: str, seed: int) -> None:
    out = Path(args.out)
    path = out / "cells" / f"{cell_name(impl, env_id, seed)}.json"
    res = RUNNERS[impl](args, env_id, seed, out)
    res.update({"impl": impl, "env_id": env_id, "seed": seed, "steps": args.steps,
                "finished_at": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")})
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(res, indent=1))
    os.replace(tmp, path)


def _cell_argv(args, impl, env_id, seed) -> list[str]:
    return [sys.executable, os.path.abspath(__file__), "--cell", impl, env_id, str(seed),
            "--out", args.out, "--steps", str(args.steps), "--hidden", *map(str, args.hidden),
            "--batch", str(args.batch), "--learning-starts", str(args.learning_starts),
            "--update-every", str(args.update_every), "--eval-every", str(args.eval_every),
            "--eval-episodes", str(args.eval_episodes)]


def run_grid(args) -> None:
    """Runs the missing cells, ``args.workers`` processes at a time, each on one thread."""
    out = Path(args.out)
    todo = [(i, e, s) for e in args.envs for s in args.seeds for i in args.impls
            if not (out / "cells" / f"{cell_name(i, e, s)}.json").is_file()]
    env = dict(os.environ, **SINGLE_THREAD_ENV)
    running: list[tuple[subprocess.Popen, str]] = []
    t0 = time.perf_counter()
    (out / "logs").mkdir(parents=True, exist_ok=True)
    while todo or running:
        while todo and len(running) < args.workers:
            cell = todo.pop(0)
            name = cell_name(*cell)
            log = open(out / "logs" / f"{name}.log", "w")
            running.append((subprocess.Popen(_cell_argv(args, *cell), env=env, stdout=log, stderr=log), name))
            print(f"[{time.perf_counter() - t0:7.0f}s] started {name}", flush=True)
        time.sleep(2.0)
        for p, name in list(running):
            if p.poll() is not None:
                running.remove((p, name))
                status = "done" if p.returncode == 0 else f"FAILED (exit {p.returncode}, see logs/{name}.log)"
                print(f"[{time.perf_counter() - t0:7.0f}s] {name} {status}", flush=True)


def _cells(cells, impl, env_id, args) -> list[dict]:
    """The finished cells of (impl, env) with at least ``args.steps`` steps, their curves cut at
    ``args.steps``. Training up to step T does not depend on the run's total length (constant
    learning rates, a replay buffer that has not wrapped), so the first T steps of a longer run
    are the same computation as a run of T steps."""
    out = []
    for c in cells:
        if c["impl"] == impl and c["env_id"] == env_id and c["seed"] in args.seeds and c["steps"] >= args.steps:
            out.append(dict(c, curve=[p for p in c["curve"] if p["step"] <= args.steps]))
    return out


def _mean_std(xs):
    import numpy as np

    a = np.asarray(xs, float)
    return float(a.mean()), float(a.std(ddof=1)) if len(a) > 1 else 0.0


def report(args) -> dict:
    import platform

    out = Path(args.out)
    cells = [json.loads(p.read_text()) for p in sorted((out / "cells").glob("*.json"))]
    rows = []
    for env_id in args.envs:
        for impl in args.impls:
            cs = _cells(cells, impl, env_id, args)
            if not cs:
                continue
            final = [c["curve"][-1]["return"] for c in cs]
            best = [max(p["return"] for p in c["curve"]) for c in cs]
            sps = [c["steps"] / c["train_s"] for c in cs]
            rows.append({"env_id": env_id, "impl": impl, "seeds": sorted(c["seed"] for c in cs),
                         "final": _mean_std(final), "best": _mean_std(best), "steps_per_s": _mean_std(sps),
                         "final_per_seed": final, "best_per_seed": best})
    meta = {"command": " ".join([os.path.basename(sys.executable), *sys.argv]),
            "settings": {k: getattr(args, k) for k in ("steps", "hidden", "batch", "learning_starts",
                                                       "update_every", "eval_every", "eval_episodes")},
            "machine": f"{platform.machine()} {os.cpu_count()}-core CPU, one thread per cell",
            "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="minutes"),
            "finished_cells": [c.get("finished_at") for c in cells]}
    for c in cells:
        if "versions" in c:
            meta["versions"] = c["versions"]
            break
    rep = {"meta": meta, "rows": rows}
    (out / "report.json").write_text(json.dumps(rep, indent=1))
    lines = [f"| env | impl | seeds | final return at {args.steps:,} steps | best return | env steps/s (wall, training) |",
             "| --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['env_id']} | {r['impl']} | {len(r['seeds'])} | {r['final'][0]:.0f} +- {r['final'][1]:.0f} "
                     f"| {r['best'][0]:.0f} +- {r['best'][1]:.0f} | {r['steps_per_s'][0]:.0f} |")
    table = "\n".join(lines)
    (out / "report.md").write_text(f"`{meta['command']}`\n\n{meta['machine']}, {meta['date']}\n\n{table}\n")
    print(table)
    _plot(cells, args, out / "curves.png")
    return rep


def _plot(cells, args, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(1, len(args.envs), figsize=(5 * len(args.envs), 3.6), squeeze=False)
    for ax, env_id in zip(axes[0], args.envs):
        for impl, colour in zip(args.impls, ("C0", "C1", "C2")):
            cs = _cells(cells, impl, env_id, args)
            if not cs:
                continue
            n = min(len(c["curve"]) for c in cs)
            steps = np.array([p["step"] for p in cs[0]["curve"][:n]])
            ret = np.array([[p["return"] for p in c["curve"][:n]] for c in cs])
            ax.plot(steps, ret.mean(0), color=colour, label=f"{impl} ({len(cs)} seeds)")
            ax.fill_between(steps, ret.min(0), ret.max(0), color=colour, alpha=0.2)
        ax.set_title(env_id)
        ax.set_xlabel("environment steps")
        ax.set_ylabel("evaluated return (deterministic)")
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def throughput(args) -> list[dict]:
    """Environment steps per second of training, both implementations in this one process, one
    after the other: ``learning_starts`` random steps, 5,000 warm-up steps (compilation), then
    5,000 timed steps (one update per step, evaluation excluded)."""
    import gymnasium as gym

    out = []
    for env_id in args.envs:
        # wme: evaluation points at the boundaries; time between the last two minus its evaluation
        from wme.agents.sac.online import train_online

        run = Path(args.out) / "throughput" / f"wme-{env_id}"
        if run.exists():
            import shutil

            shutil.rmtree(run)
        # evaluation points at learning_starts + 5,000 and + 10,000: the last 5,000 steps are timed
        cfg = _wme_config(args, env_id, 0, total_steps=args.learning_starts + 10_000,
                          eval_every=args.learning_starts + 5_000, eval_episodes=1)
        train_online(cfg, str(run), progress=False)
        rows = [json.loads(line) for line in open(run / "metrics.jsonl")]
        dt = rows[-1]["time_s"] - rows[-2]["time_s"] - rows[-1]["eval_time_s"]
        out.append({"impl": "wme", "env_id": env_id, "steps_per_s": (rows[-1]["step"] - rows[-2]["step"]) / dt})
        # SB3
        env = gym.make(env_id, max_episode_steps=1000)
        model = _sb3_model(args, env, 0, args.learning_starts + 10_000)
        model.learn(args.learning_starts + 5_000)
        t = time.perf_counter()
        model.learn(5_000, reset_num_timesteps=False)
        out.append({"impl": "sb3", "env_id": env_id, "steps_per_s": 5_000 / (time.perf_counter() - t)})
        print(out[-2], out[-1], flush=True)
    path = Path(args.out) / "throughput.json"
    path.write_text(json.dumps({"date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="minutes"),
                                "rows": out}, indent=1))
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="output directory (re-running resumes finished cells)")
    p.add_argument("--envs", nargs="+", default=["Hopper-v5", "Walker2d-v5"])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--impls", nargs="+", default=["wme", "sb3"], choices=sorted(RUNNERS))
    p.add_argument("--steps", type=int, default=100_000, help="environment steps per run")
    p.add_argument("--hidden", type=int, nargs="+", default=[128, 128])
    p.add_argument("--batch", type=int, default=128)
    p.add_argument("--learning-starts", type=int, default=5_000)
    p.add_argument("--update-every", type=int, default=50)
    p.add_argument("--eval-every", type=int, default=10_000)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--workers", type=int, default=2, help="cells run at once (one CPU thread each)")
    p.add_argument("--report-only", action="store_true")
    p.add_argument("--throughput", action="store_true",
                   help="only measure training steps/s of both implementations in this process, one after the other")
    p.add_argument("--cell", nargs=3, metavar=("IMPL", "ENV", "SEED"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.cell:
        run_cell(args, args.cell[0], args.cell[1], int(args.cell[2]))
        return
    if args.throughput:
        throughput(args)
        return
    if not args.report_only:
        run_grid(args)
    report(args)


if __name__ == "__main__":
    main()
