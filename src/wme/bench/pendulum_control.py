"""Policy optimisation on the paper's pendulum (``wme bench pendulum-control``): Algorithm 3 on random-torque
offline data (docs/experiments.md [E0]: 5 episodes of 200 steps, the ``paper`` preset; the ``quick`` preset: 10),
the pendulum study's model family (``paper``: one hidden layer of 8 tanh units; ``quick``: 2 x 64), the known
reward r(s) = -(1 - exp(-th^2)), the study's density ratio (MLP 2 x 16), SAC sized for the task, model
episodes from the task's start distribution; each final policy evaluated in the real pendulum by the paper's true value (discounted
return, gamma 0.99, 200 steps, starts around the hanging position: :func:`wme.envs.pendulum.true_return`),
beside the swing-up controller (about -13.97) and a uniformly random policy.

The question it answers (docs/method.md [M12], docs/experiments.md [E2]): does alpha > 0 (the weighted
E-step) learn better policies than alpha = 0? Per alpha: the real returns of the final policies per seed, mean, std, and the paired difference
to alpha = 0 over the same seeds (same data, same iteration 0: the ERM stage and first M-step, computed once
per seed and copied into the other alphas' runs) with a bootstrap 95 % interval.

Output in ``out``: ``runs/seed<s>_alpha<a>/`` (each an Algorithm 3 run directory: resumable, killed runs go
on where they stopped), ``cells/seed<s>_alpha<a>.json`` (the finished cell), ``summary.json``, ``report.md``
and ``learning_curves.png`` (the real return during the M-steps, mean over seeds per alpha).
"""

from __future__ import annotations

import dataclasses
import datetime
import math
import shlex
import sys
import time
from pathlib import Path
from typing import Optional

import numpy as np

from wme import models as wmodels
from wme import ratio as wratio
from wme.agents.sac import SACConfig
from wme.algorithms.optimization import OptimizationConfig, optimization_preset
from wme.bench.common import _clean, _read_json, _write_json, machine_info
from wme.bench.stats import paired_bootstrap
from wme.models.error_model import ErrorModelConfig


QUICK_MODEL_HIDDEN = (64, 64)
"""The ``quick`` preset's model: the study's (tanh, state-independent variance, Adam 5e-4, batch 32) with two
hidden layers of 64 units instead of one of 8: the 8-unit model cannot follow sin(th) over the logs' angle
range [-4pi, 4pi], and the policies learned in it scored like a random policy in 4 of 5 probe runs (docs/
experiments.md [E2b] has the numbers)."""
QUICK_MODEL_PATIENCE = 100
"""Early-stopping patience of the ``quick`` model (the study's: 20 epochs). With 20 a 2 x 64 fit on 10 episodes
stopped on a plateau in 1 of 3 probe seeds (held-out NLL 0.94 at epoch 146; with 100: -0.07 at epoch 660)."""


def _pendulum_optimization(**kw) -> OptimizationConfig:
    """Algorithm 3 for the pendulum (the ``quick`` scale): the study's model family with 2 x 64 hidden units
    (:data:`QUICK_MODEL_HIDDEN`) and the study's ratio, c_hat 2 x 32, SAC 2 x 64 with automatic temperature,
    8 model episodes of 200 steps in parallel started from the task's start distribution ((pi, 0) + N(0,
    0.5^2): ``start_states="task"``, not the random logs' episode starts), two M-steps of 10,000 iterations,
    gamma 0.99 (the task's), the study's divergence rule (None: only non-finite / |s| > 1e10)."""
    base = dict(
        gamma=0.99,
        model=wmodels.pendulum_model_config(max_epochs=5_000, hidden_sizes=QUICK_MODEL_HIDDEN,
                                            patience=QUICK_MODEL_PATIENCE),
        refit_max_epochs=1_000,
        ratio=wratio.pendulum_ratio_config(max_epochs=1_000), num_sim_samples=1_000, sim_num_chains=100,
        error_model=ErrorModelConfig(hidden_sizes=(32, 32), learning_rate=1e-3, batch_size=64, max_epochs=500,
                                     precision="float32"),
        sac=SACConfig(hidden_sizes=(64, 64), actor_lr=1e-3, critic_lr=1e-3, alpha_lr=1e-3, batch_size=128,
                      init_alpha=0.2, auto_alpha=True),
        num_envs=8, max_episode_steps=200, mstep_steps=10_000, learning_starts=1_000, eval_interval=2_000,
        buffer_size=100_000, eval_episodes=5, sim_eval_episodes=5, final_eval_episodes=10,
        eval_max_episode_steps=200, divergence_factor=None, start_states="task",
    )
    base.update(kw)
    return optimization_preset("paper", **base)


@dataclasses.dataclass(frozen=True)
class PendulumControlConfig:
    """Settings of ``wme bench pendulum-control`` (defaults: the ``quick`` preset)."""

    alphas: tuple[float, ...] = (0.0, 0.2, 1.0)
    """powers of the weight in the E-step; 0 (the MOPO-like baseline) is the reference of the paired differences"""
    seeds: tuple[int, ...] = tuple(range(10))
    """seeds of the offline data and of the runs (the alpha runs of one seed have the same data and the same
    iteration 0, computed once and shared)"""
    num_offline_episodes: int = 10
    """random-torque offline episodes of 200 steps (docs/experiments.md [E0]: 5 (the ``paper`` preset); the
    ``quick`` preset's 10 sit between 5, where 1 of 9 probe runs beat a random policy, and 20, where alpha 0
    came within 3 of the controller on seed 0: where a better model can still matter)"""
    true_return_episodes: int = 100
    """real episodes of the true value of each final policy"""
    optimization: OptimizationConfig = _pendulum_optimization()
    """Algorithm 3's settings (alpha is set per cell)"""

    def __post_init__(self):
        if not self.alphas or any(not (math.isfinite(a) and a >= 0) for a in self.alphas):
            raise ValueError(f"alphas must be finite numbers >= 0, got {list(self.alphas)}")
        if len({_cell_name(0, a) for a in self.alphas}) != len(self.alphas):
            raise ValueError(f"alphas must be distinct (to 6 significant digits), got {list(self.alphas)}")
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds must be distinct and non-empty, got {list(self.seeds)}")
        if self.num_offline_episodes < 1 or self.true_return_episodes < 2:
            raise ValueError("num_offline_episodes must be >= 1 and true_return_episodes >= 2")


def pendulum_control_preset(name: str, **overrides) -> PendulumControlConfig:
    """smoke: seconds (tests; numbers meaningless); quick: 10 seeds at the pendulum scale above (10 offline
    episodes, the 2 x 64 model); paper: 10 seeds on the authors' pendulum data and model (5 episodes, one
    hidden layer of 8 tanh units, the study's epoch caps), M-steps of 50,000 iterations."""
    presets = {
        "smoke": dict(seeds=(0, 1), alphas=(0.0, 0.2), true_return_episodes=10, num_offline_episodes=5,
                      optimization=_pendulum_optimization(
                          model=wmodels.pendulum_model_config(max_epochs=30), refit_max_epochs=5,
                          ratio=wratio.pendulum_ratio_config(max_epochs=10), num_sim_samples=200, sim_num_chains=40,
                          sim_burn_in=20, error_model=ErrorModelConfig(hidden_sizes=(16,), max_epochs=5,
                                                                       precision="float32"),
                          sac=SACConfig(hidden_sizes=(16, 16), batch_size=32), num_envs=4, max_episode_steps=50,
                          mstep_steps=120, learning_starts=20, eval_interval=60, buffer_size=2_000, eval_episodes=1,
                          sim_eval_episodes=2, final_eval_episodes=2, eval_max_episode_steps=50)),
        "quick": dict(),
        "paper": dict(num_offline_episodes=5,
                      optimization=_pendulum_optimization(model=wmodels.pendulum_model_config(), refit_max_epochs=10_000,
                                                          mstep_steps=50_000, eval_interval=5_000)),
    }
    if name not in presets:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(presets)}")
    return PendulumControlConfig(**{**presets[name], **overrides})


def _cell_name(seed: int, alpha: float) -> str:
    return f"seed{seed}_alpha{alpha:g}"


def _reference_returns(cfg: PendulumControlConfig) -> dict:
    """True values of the swing-up controller and of a uniformly random torque (the same start states as
    every final policy's: key PRNGKey(0))."""
    import jax
    import jax.numpy as jnp

    from wme.envs.pendulum import MAX_TORQUE, true_return
    from wme.envs.pendulum_policy import swing_up_policy

    def random_policy(obs, key):
        return jax.random.uniform(key, obs.shape[:-1] + (1,), jnp.float32, -MAX_TORQUE, MAX_TORQUE)

    key = jax.random.PRNGKey(0)
    ctrl = true_return(swing_up_policy, key, num_episodes=cfg.true_return_episodes)
    rand = true_return(random_policy, key, num_episodes=cfg.true_return_episodes)
    return {"controller": {"mean": ctrl[0], "se": ctrl[1]}, "random": {"mean": rand[0], "se": rand[1]}}


def run_cell(cfg: PendulumControlConfig, out: Path, seed: int, alpha: float, progress: bool = False) -> dict:
    """One (seed, alpha) run: Algorithm 3 on seed's offline data, then the final policy's true value;
    cached in ``cells/``. Iteration 0 (ERM stage and first M-step: alpha-independent) is copied from the
    seed's run with the first of ``cfg.alphas`` when that one has finished it."""
    import jax

    from wme.algorithms.optimization import optimize
    from wme.envs.pendulum import generate_offline_dataset, true_return

    path = out / "cells" / f"{_cell_name(seed, alpha)}.json"
    if path.exists():
        return _read_json(path)
    data = generate_offline_dataset(seed=seed, num_episodes=cfg.num_offline_episodes)
    t0 = time.perf_counter()
    res = optimize(seed, data, task="pendulum", config=dataclasses.replace(cfg.optimization, alpha=float(alpha)),
                   out_dir=str(out / "runs" / _cell_name(seed, alpha)), progress=progress,
                   iteration0_from=None if alpha == cfg.alphas[0] else str(out / "runs" / _cell_name(seed,
                                                                                                     cfg.alphas[0])))
    ret, se, _ = true_return(res.policy(), jax.random.PRNGKey(0), num_episodes=cfg.true_return_episodes)
    if not np.isfinite(ret):
        raise FloatingPointError(f"seed {seed}, alpha {alpha:g}: the final policy's true value is not finite")
    curve = [{"iteration": c["iteration"], "steps": c["steps"], "real_return": c["real_return"]}
             for c in res.summary["curves"]]
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = {"seed": seed, "alpha": float(alpha), "true_return": ret, "true_return_se": se,
           "seconds": time.perf_counter() - t0, "curves": curve, "b_hat": res.summary["b_hat"],
           "penalty_relative": res.summary["penalty_relative"], "iteration0_from": res.summary["iteration0_from"]}
    _write_json(path, rec)
    return rec


def summarize(cfg: PendulumControlConfig, cells: dict, refs: dict) -> dict:
    """Per alpha: returns per seed, mean, std; the paired difference to alpha = 0 (bootstrap 95 %)."""
    out = {}
    base = cells.get(0.0)
    for a in cfg.alphas:
        vals = [cells[a][s]["true_return"] for s in cfg.seeds]
        row = {"returns": vals, "mean": float(np.mean(vals)), "std": float(np.std(vals, ddof=1)) if len(vals) > 1 else None,
               "seconds": float(np.sum([cells[a][s]["seconds"] for s in cfg.seeds]))}
        if base is not None and a != 0.0:
            row["vs_alpha0"] = paired_bootstrap(vals, [base[s]["true_return"] for s in cfg.seeds])
        out[f"{a:g}"] = row
    best = max(out.values(), key=lambda r: r["mean"])["mean"]
    return {"alphas": out, "references": refs, "baseline": 0.0 if base is not None else None,
            "beats_random": all(r["mean"] > refs["random"]["mean"] for r in out.values()),
            "best_mean_gap_to_controller": best - refs["controller"]["mean"]}


def format_report(summary: dict) -> str:
    cfg, res = summary["config"], summary["results"]
    refs = res["references"]
    lines = ["# Policy optimisation on the pendulum (Algorithm 3)", "",
             f"- command: `{summary['command']}`", f"- date: {summary['date']}; machine: {summary['machine']['platform']}, "
             f"{summary['machine']['cpu_count']} CPUs, JAX {summary['machine']['jax']}",
             f"- seeds {cfg['seeds']}; {cfg['num_offline_episodes']} random-torque offline episodes of 200 steps per seed; "
             f"true value: discounted return (gamma 0.99, 200 steps) over {cfg['true_return_episodes']} real episodes",
             f"- swing-up controller {refs['controller']['mean']:.2f} ± {refs['controller']['se']:.2f}; uniformly random "
             f"torque {refs['random']['mean']:.2f} ± {refs['random']['se']:.2f}", f"- wall time {summary['wall_time_s']:.0f} s", "",
             "| alpha | real return (mean ± std over seeds) | paired difference to alpha 0 [bootstrap 95 %] | compute s |",
             "|---|---|---|---|"]
    for a, r in res["alphas"].items():
        d = r.get("vs_alpha0")
        diff = "–" if d is None else f"{d['mean']:+.2f}" + ("" if d["ci"] is None else
                                                             f" [{d['ci'][0]:+.2f}, {d['ci'][1]:+.2f}]")
        std = "n/a" if r["std"] is None else f"{r['std']:.2f}"
        lines.append(f"| {a} | {r['mean']:.2f} ± {std} | {diff} | {r['seconds']:.0f} |")
    gap = res["best_mean_gap_to_controller"]
    lines += ["", f"Every alpha's mean beats the random policy: {res['beats_random']}; the best mean is "
                  f"{abs(gap):.2f} {'below' if gap < 0 else 'above'} the controller's."]
    if res.get("baseline") is None:
        lines += ["", "alpha 0 was not run: no paired differences."]
    return "\n".join(lines) + "\n"


def plot_learning_curves(cfg: PendulumControlConfig, cells: dict, path: str) -> str:
    """Real (undiscounted, 200-step) return during the M-steps, mean ± std over seeds, one line per alpha."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.8))
    steps_per = cfg.optimization.mstep_steps
    lengths = {tuple(len(c["steps"]) for c in cells[a][s]["curves"]) for a in cfg.alphas for s in cfg.seeds}
    if len(lengths) != 1:
        raise ValueError(f"the cells' learning curves differ in length ({sorted(lengths)}); one configuration expected")
    for a in cfg.alphas:
        runs = []
        for s in cfg.seeds:
            xs, ys = [], []
            for c in cells[a][s]["curves"]:
                xs += [c["iteration"] * steps_per + st for st in c["steps"]]
                ys += [np.nan if v is None else v for v in c["real_return"]]
            runs.append(ys)
        y = np.asarray(runs, np.float64)
        m, sd = np.nanmean(y, axis=0), np.nanstd(y, axis=0)
        ax.plot(xs, m, "o-", label=f"alpha {a:g}")
        ax.fill_between(xs, m - sd, m + sd, alpha=0.2)
    ax.set_xlabel("M-step iterations (both M-steps)")
    ax.set_ylabel("real return (200 steps)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def run_pendulum_control(cfg: PendulumControlConfig, out_dir: str, *, progress: bool = True,
                         command: Optional[str] = None) -> dict:
    """Every (seed, alpha) cell (resumable), then ``summary.json``, ``report.md`` and ``learning_curves.png``."""
    from tqdm.auto import tqdm

    out = Path(out_dir)
    (out / "cells").mkdir(parents=True, exist_ok=True)
    fp_path, fp = out / "config.json", _clean({k: v for k, v in dataclasses.asdict(cfg).items()
                                               if k not in ("seeds", "alphas")})
    if fp_path.exists() and _read_json(fp_path) != fp:
        raise ValueError(f"{out} holds results of another pendulum-control configuration; use a new --out or delete it")
    _write_json(fp_path, fp)
    t0 = time.perf_counter()
    todo = [(s, a) for s in cfg.seeds for a in cfg.alphas]
    cells: dict = {a: {} for a in cfg.alphas}
    for s, a in tqdm(todo, desc="pendulum-control cells", disable=not progress):
        cells[a][s] = run_cell(cfg, out, s, a, progress=progress)
    summary = {"config": _clean(dataclasses.asdict(cfg)), "machine": machine_info(),
               "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
               "command": command or "wme " + " ".join(shlex.quote(x) for x in sys.argv[1:]),
               "results": summarize(cfg, cells, _reference_returns(cfg)), "wall_time_s": time.perf_counter() - t0}
    _write_json(out / "summary.json", summary)
    (out / "report.md").write_text(format_report(summary))
    plot_learning_curves(cfg, cells, str(out / "learning_curves.png"))
    return summary


__all__ = ["PendulumControlConfig", "pendulum_control_preset", "run_cell", "run_pendulum_control", "summarize"]
