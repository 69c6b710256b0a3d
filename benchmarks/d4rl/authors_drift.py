"""Measures whether a better-trained model is less exploitable (shown in docs/experiments.md).

Is a better-trained model less exploitable? ERM models of two settings, no M-step, probed with fixed policies.

For each model setting (``--settings``: the model of an Algorithm 3 preset, e.g. ``cpu`` and ``authors``) an
ERM fit of the dataset with that preset's ``model`` config and the key of ``wme train --seed S``'s iteration 0
(so it is the model that run's first M-step would see), then for each fixed policy (``--policies``: the
shipped behaviour / target policies under ``wme/datasets/policies/<task>/``):

* real return: mean undiscounted return of ``--episodes`` real episodes of the deterministic policy;
* model return: mean undiscounted predicted return r_hat of ``--episodes`` model episodes (random elite and
  Gaussian sample per step, as SAC's rollouts) from the dataset's episode starts, ended by the task's
  termination rule or divergence (non-finite, |s| > 1e10, |r_hat| > 10 max|r|: the authors' rule, for every
  setting), at most 1000 steps; and its ratio to the real return;
* the k-step state drift (``--k``, 100 by default): from every 7th state of ``--steps`` real steps of the
  policy, the elite-mean model rolled k steps with the same policy against the real state k steps later of
  the same episode: mean |error| of the torso height (dim 0), angle (dim 1) and forward velocity (dim 8), and
  the RMS over all dimensions of the error in units of the data's per-dimension std.

    WME_DATA_DIR=/work/cache/d4rl-200k PYTHONPATH=src .venv/bin/python benchmarks/d4rl/authors_drift.py \
        --dataset walker2d-medium-expert --settings cpu authors --seed 1 --out /work/runs/iss33/drift

Fitted models are kept under ``--out/<setting>/`` (a re-run reuses them); the figures go to
``--out/drift.json`` and stdout.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from importlib import resources
from pathlib import Path

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np

from wme import models as wmodels
from wme.agents.sac.agent import load_policy
from wme.algorithms.optimization import optimization_preset
from wme.algorithms.optimization.returns import real_returns, simulated_evaluation
from wme.algorithms.optimization.tasks import normalized_score, resolve_task, start_observations
from wme.data import load
from wme.data.collect import collect
from wme.envs.termination import get_termination_fn

ENV_IDS = {"hopper": "Hopper-v5", "walker2d": "Walker2d-v5", "halfcheetah": "HalfCheetah-v5"}


def erm_model(setting: str, data, seed: int, out: Path, max_epochs=None, run_dir=None):
    """(model, fit record) of the ERM fit of ``setting``'s model config, key as optimize's iteration 0; with
    ``run_dir`` (a ``wme train`` run of that preset and seed): its iteration-0 model, not refitted."""
    if run_dir is not None:
        stage = json.loads((Path(run_dir) / "iter0" / "stage" / "stage.json").read_text())
        return wmodels.load_model(str(Path(run_dir) / "iter0" / "stage" / "model")), {**stage["fit"], "run_dir": str(run_dir)}
    cfg = optimization_preset(setting)
    mcfg = cfg.model if max_epochs is None else dataclasses.replace(cfg.model, max_epochs=int(max_epochs))
    path, rec = out / setting / "model", out / setting / "fit.json"
    if path.exists() and rec.is_file():
        return wmodels.load_model(str(path)), json.loads(rec.read_text())
    k_model = jax.random.split(jax.random.split(jax.random.PRNGKey(seed), cfg.num_iterations + 1)[0], 5)[0]
    t0 = time.perf_counter()
    model, hist = wmodels.fit(k_model, data, mcfg, progress=False, desc=f"ERM {setting}")
    fit = {**hist.to_dict(), "wall_seconds": time.perf_counter() - t0, "max_epochs": mcfg.max_epochs,
           "stopping": mcfg.stopping, "holdout_last": np.asarray(hist.holdout_loss[-1]).tolist()}
    (out / setting).mkdir(parents=True, exist_ok=True)
    wmodels.save_model(model, str(path))
    rec.write_text(json.dumps(fit, indent=1))
    return model, fit


def elite_mean_step(model, obs, actions):
    mean, _ = wmodels.predict(model, obs, actions)
    mu = mean[jnp.asarray(model.elites)].mean(0)
    return obs + mu[:, 1:]


def drift(model, policy, real, k: int, std: np.ndarray) -> dict:
    ends = (real.terminals | real.timeouts).astype(int)
    episode = np.cumsum(np.concatenate([[0], ends[:-1]]))
    idx = np.array([i for i in range(0, real.size - k, 7) if episode[i + k] == episode[i]], int)
    if idx.size == 0:
        return {"k": k, "starts": 0}
    o = jnp.asarray(real.observations[idx])
    step = jax.jit(lambda o: elite_mean_step(model, o, policy(o)))
    for _ in range(k):
        o = step(o)
    pred, true = np.asarray(o), real.observations[idx + k]
    err = np.abs(pred - true)
    finite = np.all(np.isfinite(pred), 1)
    return {"k": k, "starts": int(idx.size), "finite": int(finite.sum()),
            "height_abs_error": float(err[finite, 0].mean()), "angle_abs_error": float(err[finite, 1].mean()),
            "xvel_abs_error": float(err[finite, 8].mean()),
            "rms_error_in_data_std": float(np.sqrt(np.mean((err[finite] / std) ** 2))),
            "real_height": float(true[:, 0].mean()), "model_height": float(pred[finite, 0].mean())}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", default="walker2d-medium-expert")
    p.add_argument("--settings", nargs="+", default=["cpu", "authors"])
    p.add_argument("--policies", nargs="+", default=["medium", "expert", "targets/seed0-450000_step_00100000"])
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--k", type=int, default=100)
    p.add_argument("--max-epochs", type=int, default=None, help="epoch cap of every ERM fit (default: the preset's)")
    p.add_argument("--model-from", nargs="*", default=[], metavar="SETTING=RUN_DIR",
                   help="take SETTING's ERM model from a finished iteration 0 of a run of that preset and --seed")
    p.add_argument("--out", default="runs/authors_drift")
    args = p.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    data = load(args.dataset)
    task = resolve_task(None, data.metadata, args.dataset)
    term = get_termination_fn(task)
    init_obs = start_observations(task, data, "data")
    reward_clip = 10.0 * float(np.max(np.abs(data.rewards)))
    std = np.std(data.observations, 0) + 1e-6
    root = resources.files("wme.datasets") / "policies" / task
    res = {"dataset": args.dataset, "task": task, "seed": args.seed, "episodes": args.episodes, "k": args.k,
           "jax": jax.__version__, "settings": {}}
    runs = dict(x.split("=", 1) for x in args.model_from)
    old = json.loads((out / "drift.json").read_text()) if (out / "drift.json").is_file() else {}
    res["settings"].update({k: v for k, v in old.get("settings", {}).items() if k not in args.settings})
    for setting in args.settings:
        model, fit = erm_model(setting, data, args.seed, out, args.max_epochs, runs.get(setting))
        cfg = dataclasses.replace(optimization_preset(setting), sim_eval_episodes=args.episodes,
                                  divergence_factor=None)
        rows = {}
        for name in args.policies:
            pol, spec, params, _ = load_policy(str(root / name), deterministic=True)
            real = real_returns(task, params, spec, cfg, args.episodes, 1000 + args.seed)
            sim = simulated_evaluation(jax.random.PRNGKey(args.seed), model, params, spec, init_obs, cfg,
                                       termination_fn=term, reward_clip=reward_clip)
            key = jax.random.PRNGKey(0)
            policy = lambda o: pol(o, key)  # noqa: E731  (deterministic)
            traj = collect(gym.make(ENV_IDS[task]), lambda o, rng: np.asarray(policy(jnp.asarray(o[None], jnp.float32)))[0],
                           args.steps, seed=args.seed)
            rows[name] = {"real_return": float(real["mean"]), "real_normalized": normalized_score(task, real["mean"]),
                          "model_return": float(np.mean(sim["returns"])),
                          "model_normalized": normalized_score(task, float(np.mean(sim["returns"]))),
                          "model_length": float(np.mean(sim["lengths"])), "model_diverged": int(np.sum(sim["diverged"])),
                          "drift": drift(model, policy, traj, args.k, std)}
            r, d = rows[name], rows[name]["drift"]
            print(f"{setting:>8} {name:<38} real {r['real_return']:8.1f}  model {r['model_return']:8.1f} "
                  f"(len {r['model_length']:.0f}, diverged {r['model_diverged']})  k={args.k}: |dh| "
                  f"{d.get('height_abs_error', float('nan')):.3f} |dangle| {d.get('angle_abs_error', float('nan')):.3f} "
                  f"|dxvel| {d.get('xvel_abs_error', float('nan')):.3f} rms/std {d.get('rms_error_in_data_std', float('nan')):.3f}"
                  f" ({d.get('finite', 0)}/{d['starts']} finite)", flush=True)
        res["settings"][setting] = {"fit": fit, "policies": rows}
        (out / "drift.json").write_text(json.dumps(res, indent=1))
    print(f"wrote {out / 'drift.json'}")


if __name__ == "__main__":
    main()
